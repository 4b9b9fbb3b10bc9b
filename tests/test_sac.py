"""SAC: losses against hand-computed answers, the replay buffer, determinism, expert files, learning."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from vgaifoso_core.config import ConfigError, EnvConfig, SACConfig, TrainConfig, from_dict, load_toml
from vgaifoso_core.evaluation import random_return
from vgaifoso_demonstrators.experts import load_expert, save_expert, train_expert
from vgaifoso_core.ppo import Policy
from vgaifoso_demonstrators.sac import (
    EnsembleQ,
    ReplayBuffer,
    SACActor,
    SACLearner,
    actor_loss,
    critic_loss,
    critic_target,
    squashed_gaussian_log_prob,
    temperature_loss,
)
from vgaifoso_core.seeding import seed_everything

REPO = Path(__file__).resolve().parents[1]
SAC_CONFIGS = ("InvertedDoublePendulum-v5", "Hopper-v5", "HalfCheetah-v5")


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)


# -- losses ---------------------------------------------------------------------------------------


def test_critic_target_bootstraps_only_where_not_terminated() -> None:
    rewards = torch.tensor([1.0, 2.0, -0.5])
    terminated = torch.tensor([0.0, 1.0, 0.0])
    next_q = torch.tensor([[10.0, 5.0, -2.0], [8.0, 7.0, 3.0]])  # [K=2, B=3]
    next_log_prob = torch.tensor([-1.0, 2.0, 0.4])
    y = critic_target(rewards, terminated, next_q, next_log_prob, alpha=0.5, gamma=0.9)
    # 1 + 0.9 * (min(10, 8) - 0.5 * -1) = 1 + 0.9 * 8.5; terminated: r only; -0.5 + 0.9 * (-2 - 0.2)
    expected = torch.tensor([1.0 + 0.9 * 8.5, 2.0, -0.5 + 0.9 * (-2.2)])
    torch.testing.assert_close(y, expected)
    assert not y.requires_grad


def test_critic_target_without_termination_is_the_soft_bellman_backup() -> None:
    y = critic_target(torch.tensor([0.0]), torch.tensor([0.0]), torch.tensor([[4.0], [6.0]]),
                      torch.tensor([1.0]), alpha=torch.tensor(2.0), gamma=0.5)
    torch.testing.assert_close(y, torch.tensor([0.5 * (4.0 - 2.0)]))


def test_critic_loss_sums_the_mse_of_each_critic() -> None:
    q = torch.tensor([[1.0, 2.0], [3.0, 4.0]], requires_grad=True)
    loss, metrics = critic_loss(q, torch.tensor([1.0, 1.0]))
    assert loss.item() == pytest.approx((0 + 1) / 2 + (4 + 9) / 2)
    assert metrics["q_mean"] == pytest.approx(2.5)
    loss.backward()  # d/dq of mean((q - y)^2) over B=2 is (q - y)
    torch.testing.assert_close(q.grad, torch.tensor([[0.0, 1.0], [2.0, 3.0]]))


def test_actor_loss_uses_the_smaller_critic() -> None:
    loss, _ = actor_loss(torch.tensor([-1.0, 0.0]), torch.tensor([[1.0, 5.0], [2.0, 3.0]]), alpha=0.5)
    assert loss.item() == pytest.approx(((0.5 * -1.0 - 1.0) + (0.0 - 3.0)) / 2)


def _numerical_log_density(a: float, mean: float, std: float, h: float = 1e-6) -> float:
    """log of P(tanh(u) in [a - h, a + h]) / 2h, u ~ N(mean, std), from the normal CDF."""
    cdf = lambda x: 0.5 * (1.0 + math.erf((math.atanh(x) - mean) / (std * math.sqrt(2.0))))  # noqa: E731
    return math.log((cdf(a + h) - cdf(a - h)) / (2 * h))


@pytest.mark.parametrize("u,mean,log_std", [(0.3, 0.1, -0.5), (-1.2, 0.4, 0.2), (2.0, 1.5, -1.0), (0.0, 0.0, 0.0)])
def test_tanh_log_prob_matches_the_numerical_density(u: float, mean: float, log_std: float) -> None:
    got = squashed_gaussian_log_prob(torch.tensor([[mean]], dtype=torch.float64), torch.tensor([[log_std]], dtype=torch.float64),
                                     torch.tensor([[u]], dtype=torch.float64))
    assert got.shape == (1,)
    assert got.item() == pytest.approx(_numerical_log_density(math.tanh(u), mean, math.exp(log_std)), abs=1e-5)


def test_tanh_log_prob_sums_over_dimensions_and_stays_finite_when_saturated() -> None:
    mean, log_std = torch.tensor([[0.1, -0.3]]), torch.tensor([[-0.5, 0.2]])
    u = torch.tensor([[0.3, 0.7]])
    joint = squashed_gaussian_log_prob(mean, log_std, u)
    parts = [squashed_gaussian_log_prob(mean[:, i:i + 1], log_std[:, i:i + 1], u[:, i:i + 1]) for i in range(2)]
    torch.testing.assert_close(joint, parts[0] + parts[1])
    far = squashed_gaussian_log_prob(torch.tensor([[20.0]]), torch.tensor([[0.0]]), torch.tensor([[20.0]]))
    # tanh(20) rounds to 1 in float32, yet log(1 - tanh^2) = 2 (log 2 - 20 - softplus(-40)) is finite
    assert torch.isfinite(far).all()
    assert far.item() == pytest.approx(-0.5 * math.log(2 * math.pi) - 2 * (math.log(2) - 20.0), rel=1e-5)


def test_temperature_loss_value_and_direction() -> None:
    log_alpha = torch.tensor(0.3)
    loss, metrics = temperature_loss(log_alpha, torch.tensor([1.0, 3.0]), target_entropy=-1.0)
    assert loss.item() == pytest.approx(-0.3 * ((1.0 - 1.0) + (3.0 - 1.0)) / 2)
    assert metrics["entropy"] == pytest.approx(-2.0)

    def alpha_after_one_step(log_prob: torch.Tensor) -> float:
        param = torch.tensor(0.0, requires_grad=True)
        opt = torch.optim.SGD([param], lr=0.1)
        loss, _ = temperature_loss(param, log_prob, target_entropy=-1.0)
        opt.zero_grad()
        loss.backward()
        opt.step()
        return param.exp().item()

    assert alpha_after_one_step(torch.tensor([2.0, 2.0])) > 1.0  # entropy -2 below the target -1: alpha grows
    assert alpha_after_one_step(torch.tensor([-1.0, 0.0])) < 1.0  # entropy 0.5 above it: alpha shrinks


def test_temperature_loss_does_not_reach_the_actor() -> None:
    log_prob = torch.tensor([0.5], requires_grad=True)
    loss, _ = temperature_loss(torch.tensor(0.0, requires_grad=True), log_prob, target_entropy=-1.0)
    loss.backward()
    assert log_prob.grad is None


# -- networks -------------------------------------------------------------------------------------


def test_ensemble_q_critics_are_independent_mlps() -> None:
    torch.manual_seed(0)
    q = EnsembleQ(3, 2, (8, 8))
    states, actions = torch.randn(5, 3), torch.rand(5, 2) * 2 - 1
    out = q(states, actions)
    assert out.shape == (2, 5)
    x = torch.cat([states, actions], -1)
    for k in range(2):
        h = x
        for i, (w, b) in enumerate(zip(q.weights, q.biases)):
            h = h @ w[k] + b[k]
            h = torch.relu(h) if i < len(q.weights) - 1 else h
        torch.testing.assert_close(out[k], h.squeeze(-1))
    assert not torch.allclose(out[0], out[1])


def test_actor_scales_to_the_env_bounds() -> None:
    torch.manual_seed(0)
    actor = SACActor(4, 2, np.array([-3.0, 0.0]), np.array([3.0, 1.0]), (16,))
    np.testing.assert_allclose(actor.to_env(np.array([-1.0, 1.0])), [-3.0, 1.0])
    np.testing.assert_allclose(actor.to_env(np.array([0.0, 0.0])), [0.0, 0.5])
    state = np.array([0.1, -0.2, 0.3, 0.4])
    with torch.no_grad():
        mean, _ = actor(torch.tensor(state, dtype=torch.float32)[None])
    np.testing.assert_allclose(actor.deterministic_action(state), actor.to_env(torch.tanh(mean)[0].numpy()), rtol=1e-6)
    actions, log_prob = actor.sample(torch.randn(64, 4), torch.Generator().manual_seed(0))
    assert actions.shape == (64, 2) and log_prob.shape == (64,)
    assert actions.abs().max() <= 1.0


def test_actor_refuses_infinite_bounds() -> None:
    with pytest.raises(ValueError, match="finite action bounds"):
        SACActor(2, 1, np.array([-np.inf]), np.array([np.inf]))


# -- replay buffer --------------------------------------------------------------------------------


def test_replay_buffer_wraps_around_at_capacity() -> None:
    buf = ReplayBuffer(3, state_dim=2, action_dim=1)
    for t in range(5):
        buf.add(np.full(2, t), np.array([t / 10]), float(t), np.full(2, t + 1), terminated=(t == 4))
    assert len(buf) == 3 and buf.added == 5
    np.testing.assert_array_equal(buf.rewards, [3.0, 4.0, 2.0])  # slots 0 and 1 overwritten by t=3, 4
    np.testing.assert_array_equal(buf.next_states[:, 0], [4.0, 5.0, 3.0])
    np.testing.assert_array_equal(buf.terminated, [0.0, 1.0, 0.0])
    batch = buf.sample(64, np.random.default_rng(0))
    assert batch.states.shape == (64, 2) and batch.actions.shape == (64, 1) and batch.next_states.shape == (64, 2)
    assert batch.rewards.shape == (64,) and batch.terminated.shape == (64,)
    assert batch.states.dtype == torch.float32
    assert set(batch.rewards.tolist()) <= {2.0, 3.0, 4.0}
    torch.testing.assert_close(batch.next_states[:, 0], batch.rewards + 1.0)  # rows stay whole
    torch.testing.assert_close(batch.terminated, (batch.rewards == 4.0).float())


def test_replay_buffer_samples_only_what_it_holds() -> None:
    buf = ReplayBuffer(10, 1, 1)
    with pytest.raises(ValueError, match="empty"):
        buf.sample(4, np.random.default_rng(0))
    buf.add(np.ones(1), np.zeros(1), 7.0, np.ones(1), False)
    assert buf.sample(8, np.random.default_rng(0)).rewards.tolist() == [7.0] * 8


# -- determinism ----------------------------------------------------------------------------------


def _learner(seed: int) -> SACLearner:
    seed_everything(seed, 1)
    return SACLearner(3, 2, -np.ones(2), np.ones(2), SACConfig(hidden_sizes=(32, 32), batch_size=16, learning_starts=16), seed=seed)


def _run_learner(seed: int) -> tuple[list[np.ndarray], dict[str, torch.Tensor], list[dict[str, float]]]:
    learner = _learner(seed)
    rng = np.random.default_rng(seed)
    buf = ReplayBuffer(100, 3, 2)
    for _ in range(40):
        buf.add(rng.normal(size=3), rng.uniform(-1, 1, 2), rng.normal(), rng.normal(size=3), rng.random() < 0.1)
    actions = [learner.explore(np.array([0.1, 0.2, 0.3])) for _ in range(3)]
    metrics = [learner.update(buf.sample(16, rng)) for _ in range(5)]
    return actions, learner.actor_weights(), metrics


def test_same_seed_same_actions_and_updates() -> None:
    a1, w1, m1 = _run_learner(3)
    a2, w2, m2 = _run_learner(3)
    for x, y in zip(a1, a2):
        np.testing.assert_array_equal(x, y)
    assert m1 == m2
    for k in w1:
        torch.testing.assert_close(w1[k], w2[k], rtol=0, atol=0)
    a3, w3, _ = _run_learner(4)
    assert not np.array_equal(a1[0], a3[0])


def test_update_moves_targets_by_tau_and_changes_alpha() -> None:
    learner = _learner(0)
    before_target = [p.clone() for p in learner.critic_target.parameters()]
    buf = ReplayBuffer(50, 3, 2)
    rng = np.random.default_rng(0)
    for _ in range(50):
        buf.add(rng.normal(size=3), rng.uniform(-1, 1, 2), 1.0, rng.normal(size=3), False)
    metrics = learner.update(buf.sample(16, rng))
    assert metrics["alpha"] == pytest.approx(1.0)  # the alpha used by this update, before its own step
    assert learner.alpha != pytest.approx(1.0, abs=1e-6)
    for old, new, online in zip(before_target, learner.critic_target.parameters(), learner.critic.parameters()):
        torch.testing.assert_close(new, 0.995 * old + 0.005 * online.detach())
    for p in learner.critic.parameters():
        assert p.requires_grad


# -- expert files ---------------------------------------------------------------------------------


def test_sac_expert_round_trip(tmp_path: Path) -> None:
    env_id = "InvertedPendulum-v5"
    seed_everything(0, 1)
    actor = SACActor(4, 1, np.array([-3.0]), np.array([3.0]), (32, 32))
    save_expert(tmp_path / env_id, actor, {"env": env_id, "algorithm": "sac"})
    expert = load_expert(env_id, root=tmp_path)
    assert isinstance(expert.policy, SACActor)
    assert expert.meta["algorithm"] == "sac"
    rng = np.random.default_rng(0)
    for _ in range(5):
        s = rng.normal(size=4)
        np.testing.assert_array_equal(expert.act(s), actor.deterministic_action(s))
    assert np.all(np.abs(expert.act(rng.normal(size=4) * 100)) <= 3.0)


def test_ppo_expert_round_trip_records_its_algorithm(tmp_path: Path) -> None:
    seed_everything(0, 1)
    policy = Policy(4, 1, TrainConfig().ppo)
    policy.obs_rms.update(np.random.default_rng(0).normal(size=(10, 4)))
    save_expert(tmp_path / "InvertedPendulum-v5", policy, {"env": "InvertedPendulum-v5", "algorithm": "ppo"})
    expert = load_expert("InvertedPendulum-v5", root=tmp_path)
    assert isinstance(expert.policy, Policy)
    s = np.array([0.1, -0.1, 0.2, 0.0])
    np.testing.assert_array_equal(expert.act(s), policy.deterministic_action(s))


def test_shipped_ppo_expert_without_algorithm_field_still_loads() -> None:
    folder = REPO / "experts" / "InvertedPendulum-v5"
    if not (folder / "policy.pt").is_file():
        pytest.skip("no shipped InvertedPendulum-v5 expert")
    from vgaifoso_core.checkpoint import load_checkpoint

    assert "algorithm" not in load_checkpoint(folder / "policy.pt")  # written before SAC existed
    expert = load_expert("InvertedPendulum-v5", root=REPO / "experts")
    assert isinstance(expert.policy, Policy)
    assert expert.act(np.zeros(4)).shape == (1,)


# -- config ---------------------------------------------------------------------------------------


def test_expert_algo_is_validated() -> None:
    assert TrainConfig().expert_algo == "ppo"
    assert from_dict({"expert_algo": "sac", "sac": {"batch_size": 128}}).sac.batch_size == 128
    with pytest.raises(ConfigError, match="expert_algo"):
        from_dict({"expert_algo": "td3"})
    with pytest.raises(ConfigError, match="sac.tau"):
        from_dict({"sac": {"tau": 0.0}})
    with pytest.raises(ConfigError, match="unknown config key 'sac.lr'"):
        from_dict({"sac": {"lr": 1e-3}})


@pytest.mark.parametrize("path", sorted((REPO / "configs" / "experts").glob("*.toml")), ids=lambda p: p.stem)
def test_every_expert_config_loads_for_its_env(path) -> None:
    cfg = load_toml(path)
    assert cfg.env.id == path.stem and cfg.expert_algo in ("ppo", "sac")


@pytest.mark.parametrize("env_id", SAC_CONFIGS)
def test_sac_expert_configs_load(env_id: str) -> None:
    cfg = load_toml(REPO / "configs" / "experts" / f"{env_id}.toml")
    assert cfg.expert_algo == "sac" and cfg.env.id == env_id
    assert cfg.total_steps > cfg.sac.learning_starts
    assert cfg.sac.stop_at_return is not None


# -- learning -------------------------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_sac_beats_random_on_inverted_pendulum(tmp_path: Path) -> None:
    cfg = from_dict({
        "seed": 0, "total_steps": 4000, "eval_episodes": 3, "expert_algo": "sac",
        "env": {"id": "InvertedPendulum-v5", "num_envs": 1},
        "sac": {"learning_starts": 1000, "eval_every_steps": 1000},
    })
    lines: list[str] = []
    meta = train_expert(cfg, tmp_path / "InvertedPendulum-v5", log=lines.append)
    rand = random_return(EnvConfig(id="InvertedPendulum-v5"))
    assert meta["algorithm"] == "sac" and meta["training_steps"] == 4000
    assert meta["mean_return"] > 3 * rand, (meta["mean_return"], rand, lines)
    assert len(lines) == 4 and "eval" in lines[-1]
    saved = json.loads((tmp_path / "InvertedPendulum-v5" / "expert.json").read_text())
    assert saved["algorithm"] == "sac" and saved["config"]["expert_algo"] == "sac"
    expert = load_expert("InvertedPendulum-v5", root=tmp_path)
    assert isinstance(expert.policy, SACActor)
    assert expert.act(np.zeros(4)).shape == (1,)


def test_sac_expert_stops_at_the_return_threshold(tmp_path: Path) -> None:
    cfg = from_dict({
        "seed": 0, "total_steps": 5000, "eval_episodes": 1, "expert_algo": "sac",
        "env": {"id": "InvertedPendulum-v5", "num_envs": 1},
        "sac": {"learning_starts": 256, "batch_size": 32, "hidden_sizes": [16, 16], "eval_every_steps": 300,
                "stop_at_return": -1.0},
    })
    lines: list[str] = []
    meta = train_expert(cfg, tmp_path / "InvertedPendulum-v5", log=lines.append)
    assert meta["training_steps"] == 300 and meta["best_checkpoint_steps"] == 300
    assert "stopping at step 300" in lines[-1]
    assert isinstance(load_expert("InvertedPendulum-v5", root=tmp_path).policy, SACActor)
