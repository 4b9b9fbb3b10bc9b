"""GAE and returns against answers computed by hand."""

import numpy as np
import pytest

from vgaifoso_core.returns import absorbing_value, discounted_returns, gae, normalized_return


def test_gae_single_env_by_hand():
    # T=3, one env, no episode end: deltas d_t = r_t + g V_{t+1} - V_t
    r = np.array([[1.0], [2.0], [3.0]])
    v = np.array([[0.5], [1.0], [1.5]])
    nv = np.array([[1.0], [1.5], [2.0]])
    g, lam = 0.9, 0.8
    d = [1 + 0.9 * 1.0 - 0.5, 2 + 0.9 * 1.5 - 1.0, 3 + 0.9 * 2.0 - 1.5]  # 1.4, 2.35, 3.3
    a2 = d[2]
    a1 = d[1] + g * lam * a2
    a0 = d[0] + g * lam * a1
    adv, ret = gae(r, v, nv, np.zeros_like(r, bool), np.zeros_like(r, bool), g, lam)
    np.testing.assert_allclose(adv[:, 0], [a0, a1, a2])
    np.testing.assert_allclose(ret, adv + v)


def test_gae_termination_cuts_bootstrap_and_recursion():
    r = np.array([[1.0], [1.0]])
    v = np.array([[0.0], [0.0]])
    nv = np.array([[5.0], [7.0]])  # nv[0] is the terminal state's value: must be ignored
    term = np.array([[True], [False]])
    adv, _ = gae(r, v, nv, term, term, 0.5, 1.0)
    # t=1: 1 + 0.5*7 = 4.5 ; t=0: terminal, so just r = 1 and no recursion from t=1
    np.testing.assert_allclose(adv[:, 0], [1.0, 4.5])


def test_gae_truncation_bootstraps_from_final_state_but_cuts_recursion():
    r = np.array([[1.0], [1.0]])
    v = np.array([[0.0], [0.0]])
    nv = np.array([[4.0], [2.0]])
    trunc = np.array([[True], [False]])
    adv, _ = gae(r, v, nv, np.zeros_like(trunc), trunc, 0.5, 1.0)
    np.testing.assert_allclose(adv[:, 0], [1.0 + 0.5 * 4.0, 1.0 + 0.5 * 2.0])


def test_gae_envs_are_independent():
    rng = np.random.default_rng(0)
    r, v, nv = rng.normal(size=(3, 5, 2))
    done = np.zeros((5, 2), bool)
    both, _ = gae(r, v, nv, done, done, 0.99, 0.95)
    for i in range(2):
        alone, _ = gae(r[:, i:i + 1], v[:, i:i + 1], nv[:, i:i + 1], done[:, :1], done[:, :1], 0.99, 0.95)
        np.testing.assert_allclose(both[:, i], alone[:, 0])


def test_discounted_returns_restart_at_episode_end():
    r = np.array([[1.0], [2.0], [3.0], [4.0]])
    ended = np.array([[False], [True], [False], [False]])
    out = discounted_returns(r, ended, 0.5)
    np.testing.assert_allclose(out[:, 0], [1 + 0.5 * 2, 2, 3 + 0.5 * 4, 4])


def test_normalized_return():
    assert normalized_return(5.0, 5.0, 1000.0) == 0.0
    assert normalized_return(1000.0, 5.0, 1000.0) == 1.0
    assert normalized_return(502.5, 5.0, 1000.0) == pytest.approx(0.5)
    with pytest.raises(ValueError, match="undefined"):
        normalized_return(1.0, 3.0, 3.0)


def test_gae_terminal_steps_bootstrap_from_the_absorbing_value_by_hand():
    r = np.array([[1.0], [1.0]])
    v = np.array([[0.0], [0.0]])
    nv = np.array([[5.0], [7.0]])  # nv[0] is the terminal state's value: replaced by the absorbing value
    term = np.array([[True], [False]])
    v_abs = absorbing_value(0.25, 0.5)  # 0.25 / (1 - 0.5) = 0.5
    assert v_abs == 0.5
    adv, _ = gae(r, v, nv, term, term, 0.5, 1.0, terminal_value=v_abs)
    # t=0: 1 + 0.5 * 0.5 = 1.25, still no recursion from t=1; t=1: 1 + 0.5*7 = 4.5
    np.testing.assert_allclose(adv[:, 0], [1.25, 4.5])
    same, _ = gae(r, v, nv, term, term, 0.5, 1.0, terminal_value=0.0)
    np.testing.assert_allclose(same, gae(r, v, nv, term, term, 0.5, 1.0)[0])
