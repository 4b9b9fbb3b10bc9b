import numpy as np

from vgaifoso_core.normalization import ReturnScaler, RunningMeanStd


def test_running_mean_std_matches_numpy_over_batches():
    rng = np.random.default_rng(1)
    data = rng.normal(3.0, 2.0, size=(1000, 3))
    rms = RunningMeanStd((3,), epsilon=0.0)
    for chunk in np.array_split(data, 7):
        rms.update(chunk)
    np.testing.assert_allclose(rms.mean, data.mean(0))
    np.testing.assert_allclose(rms.var, data.var(0))
    z = rms.normalize(data)
    np.testing.assert_allclose(rms.denormalize(z), data)


def test_state_dict_round_trip():
    rms = RunningMeanStd((2,))
    rms.update(np.array([[1.0, 2.0], [3.0, 5.0]]))
    other = RunningMeanStd((2,))
    other.load_state_dict(rms.state_dict())
    np.testing.assert_array_equal(other.mean, rms.mean)
    assert other.count == rms.count


def test_return_scaler_divides_by_std_of_discounted_returns():
    scaler = ReturnScaler(num_envs=1, gamma=0.5)
    rewards = np.array([[1.0], [1.0], [1.0]])
    ended = np.array([[False], [False], [True]])
    out = scaler.scale(rewards, ended)
    seen = np.array([1.0, 1.5, 1.75])  # running discounted returns
    expected_std = np.sqrt(np.var(seen) * 3 / (3 + 1e-4) + 1e-8)  # the prior count 1e-4 barely moves it
    np.testing.assert_allclose(out[:, 0], 1.0 / expected_std, rtol=1e-3)
    assert scaler._ret[0] == 0.0  # reset at the episode end
