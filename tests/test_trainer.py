"""The serial trainer: every algorithm runs, runs are seeded, and the two data rules hold in code."""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest
import torch

from conftest import tiny_config
from vgaifoso_core.checkpoint import load_checkpoint
from vgaifoso_core.algorithms import ALGORITHMS
from vgaifoso_core.demos import ExpertStates, StatesPurpose, load_demo_video, load_expert_states
from vgaifoso_core.sweep_spec import RunStatus, run_status
from vgaifoso_core.trainer import METRICS_FILE, ImitationTrainer, load_run_policy


def make_trainer(algo, ip_demos, out, expert_states=None, **changes):
    cfg = tiny_config(algo, **changes)
    video = load_demo_video(ip_demos, expect=cfg.env)
    if expert_states is None and algo in ("gaifo", "vgaifo-so"):
        purpose = StatesPurpose.GAIFO_PRIVILEGED if algo == "gaifo" else StatesPurpose.OBSERVER_ANALYSIS
        expert_states = load_expert_states(ip_demos, video, purpose)
    return ImitationTrainer(cfg, video, expert_states, out, log=lambda _line: None)


def weights(trainer) -> dict[str, torch.Tensor]:
    out = {f"policy.{k}": v.clone() for k, v in trainer.engine.learner.policy.net.state_dict().items()}
    tree = trainer.engine.reward_model.state_dict()
    for part, state in tree.items():
        if isinstance(state, dict) and "network" in state:
            out.update({f"{part}.{k}": v.clone() for k, v in state["network"].items()})
    return out


def assert_same_weights(a, b):
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), f"{k} differs"


@pytest.mark.parametrize("algo", ALGORITHMS)
def test_every_algorithm_runs_and_writes_its_folder(algo, ip_demos, tmp_path):
    summary = make_trainer(algo, ip_demos, tmp_path).run()
    assert summary["env_steps"] == 512 and summary["iterations"] == 2
    rows = [json.loads(line) for line in (tmp_path / METRICS_FILE).read_text().splitlines()]
    assert [r["env_steps"] for r in rows] == [256, 512]
    assert all(np.isfinite(r["normalized_return"]) for r in rows)
    assert all("ppo_policy_loss" in r for r in rows)
    if algo in ("vgaifo-so", "gaifo", "vgaifo"):
        assert 0.0 <= rows[-1]["discriminator_accuracy"] <= 1.0
    if algo == "vgaifo-so":
        assert rows[-1]["observer_l2_error_expert"] > 0 and "observer_loss" in rows[-1]
    policy, cfg, saved = load_run_policy(tmp_path)
    assert cfg.algo == algo and saved["env_steps"] == 512
    assert (tmp_path / "config.toml").is_file() and (tmp_path / "checkpoint.pt").is_file()


class NaNReward(gym.Wrapper):
    """The env's reward replaced by NaN: anything that learns from it would turn NaN or change."""

    def step(self, action):
        obs, _reward, terminated, truncated, info = self.env.step(action)
        return obs, float("nan"), terminated, truncated, info


@pytest.mark.parametrize("algo", ["vgaifo-so", "gaifo", "vgaifo", "tcn"])
def test_true_reward_never_reaches_an_imitator(algo, ip_demos, tmp_path):
    plain = make_trainer(algo, ip_demos, tmp_path / "plain")
    poisoned = make_trainer(algo, ip_demos, tmp_path / "nan")
    for env in poisoned.engine.collector.envs:
        env.env = NaNReward(env.env)
    for t in (plain, poisoned):
        for _ in range(2):
            t._iteration()
    assert_same_weights(weights(plain), weights(poisoned))


def test_expert_states_never_train_vgaifo_so(ip_demos, tmp_path):
    """The privileged states only measure the observer: scrambling them changes that metric and nothing else."""
    video = load_demo_video(ip_demos)
    real = load_expert_states(ip_demos, video, StatesPurpose.OBSERVER_ANALYSIS)
    garbage = ExpertStates(env_id=real.env_id, episode_lengths=real.episode_lengths,
                           states=np.random.default_rng(0).normal(size=real.states.shape) * 100)
    a = make_trainer("vgaifo-so", ip_demos, tmp_path / "a", expert_states=real)
    b = make_trainer("vgaifo-so", ip_demos, tmp_path / "b", expert_states=garbage)
    ma, mb = a._iteration(), b._iteration()
    assert ma["observer_l2_error_expert"] < 5 < mb["observer_l2_error_expert"]
    assert_same_weights(weights(a), weights(b))


def test_same_seed_same_run_other_seed_other_run(ip_demos, tmp_path):
    runs = [make_trainer("vgaifo-so", ip_demos, tmp_path / str(i), seed=s) for i, s in enumerate((5, 5, 6))]
    metrics = [[t._iteration() for _ in range(2)] for t in runs]
    timed = lambda k: k.startswith("time_") or k.endswith("_per_s")  # noqa: E731
    strip = lambda rows: [{k: v for k, v in r.items() if not timed(k)} for r in rows]  # noqa: E731
    assert strip(metrics[0]) == strip(metrics[1])
    assert_same_weights(weights(runs[0]), weights(runs[1]))
    assert strip(metrics[0]) != strip(metrics[2])


def test_gaifo_needs_the_states_file(ip_demos, tmp_path):
    cfg = tiny_config("gaifo")
    with pytest.raises(ValueError, match="true states"):
        ImitationTrainer(cfg, load_demo_video(ip_demos), None, tmp_path, log=lambda _l: None)


def test_restore_continues_counters_weights_and_curve(ip_demos, tmp_path):
    first = make_trainer("gaifo", ip_demos, tmp_path, total_steps=1024)
    with open(tmp_path / METRICS_FILE, "w") as f:
        for _ in range(3):
            f.write(json.dumps(first._iteration()) + "\n")
            if first.iteration == 2:
                first.save()  # the last checkpoint; iteration 3 is logged after it, then the run "dies"
                saved = weights(first)
    second = make_trainer("gaifo", ip_demos, tmp_path, total_steps=1024)
    second.restore(load_checkpoint(tmp_path / "checkpoint.pt"))
    assert (second.iteration, second.engine.env_steps) == (2, 512)
    assert_same_weights(weights(second), saved)
    second.run()
    rows = [json.loads(line) for line in (tmp_path / METRICS_FILE).read_text().splitlines()]
    assert [r["iteration"] for r in rows] == [1, 2, 3, 4] and rows[-1]["env_steps"] == 1024


def test_a_checkpoint_from_before_the_per_role_generators_still_resumes(ip_demos, tmp_path):
    """Runs saved before rollouts, PPO and the observer had generators of their own (their trees lack
    them, and the observer's state is the bare network state) resume with their weights and counters."""
    first = make_trainer("vgaifo-so", ip_demos, tmp_path, total_steps=1024)
    first._iteration()
    first.save()
    tree = load_checkpoint(tmp_path / "checkpoint.pt")
    engine = tree["engine"]
    del engine["rollout_generator"], engine["policy_generator"]
    engine["reward_model"]["observer"] = engine["reward_model"]["observer"]["observer"]
    second = make_trainer("vgaifo-so", ip_demos, tmp_path, total_steps=1024)
    second.restore(tree)
    assert (second.iteration, second.engine.env_steps) == (1, 256)
    assert_same_weights(weights(second), weights(first))
    for name, param in first.engine.reward_model.observer.observer.state_dict()["network"].items():
        assert torch.equal(second.engine.reward_model.observer.observer.state_dict()["network"][name], param)
    second.run()
    assert second.engine.env_steps == 1024


def test_learner_throughput_by_hand():
    from vgaifoso_core.trainer import learner_throughput

    cfg = tiny_config("vgaifo-so")
    ocfg, dcfg, steps = cfg.observer, cfg.discriminator, cfg.batch_steps
    mb = min(dcfg.batch_size, steps)
    got = learner_throughput(cfg, {"time_observer_train_s": 2.0, "time_discriminator_s": 0.5, "discriminator_loss": 0.7,
                                   "time_ppo_s": 4.0, "ppo_policy_loss": 0.0})
    assert got == pytest.approx({
        "observer_samples_per_s": ocfg.epochs * ocfg.minibatches_per_epoch * ocfg.batch_size / 2.0,
        "discriminator_samples_per_s": dcfg.epochs * 2 * (steps // mb) * mb / 0.5,
        "policy_samples_per_s": cfg.ppo.epochs * steps / 4.0,
    })
    # no PPO update in a warm-up iteration, no discriminator for the constant control: no throughput
    assert learner_throughput(cfg, {"time_ppo_s": 4.0, "time_reward_model_update_s": 0.1}) == {}


def test_a_finished_run_trained_on_is_not_complete_until_it_finishes_again(ip_demos, tmp_path):
    """`--resume RUN --total-steps N` on a finished run: stopped on the way, the folder must read as
    interrupted (a sweep resumes it), not complete with the old summary."""
    make_trainer("gaifo", ip_demos, tmp_path, total_steps=512).run()
    assert run_status(tmp_path) is RunStatus.COMPLETE

    def stop(_metrics: dict) -> None:
        raise KeyboardInterrupt

    longer = make_trainer("gaifo", ip_demos, tmp_path, total_steps=2048)
    longer.restore(load_checkpoint(tmp_path / "checkpoint.pt"))
    longer.listeners.append(stop)
    with pytest.raises(KeyboardInterrupt):
        longer.run()
    assert run_status(tmp_path) is RunStatus.INTERRUPTED
