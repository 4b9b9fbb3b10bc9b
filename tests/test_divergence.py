"""Learner divergence: a NaN/inf update is undone whole and counted; too many in a row stop the run."""

from __future__ import annotations

import json
import copy
from dataclasses import replace

import numpy as np
import pytest
import torch

from conftest import assert_same_tree, tiny_config
from vgaifoso_core.metric_schema import undeclared
from vgaifoso_core.checkpoint import load_checkpoint
from vgaifoso_core.config import PPOConfig
from vgaifoso_core.demos import StatesPurpose, load_demo_video, load_expert_states
from vgaifoso_core.discriminator import Discriminator
from vgaifoso_core.divergence import SKIPPED, NonFiniteUpdate, TrainingDiverged, check_finite, gradient_norm
from vgaifoso_core.ppo import PPOBatch, PPOLearner
from vgaifoso_core.trainer import ImitationTrainer


def test_check_finite_and_gradient_norm_by_hand():
    check_finite("fine", torch.tensor(1.5), torch.tensor([0.0, -2.0]))
    for bad in (float("nan"), float("inf"), -float("inf")):
        with pytest.raises(NonFiniteUpdate, match="the loss is not finite"):
            check_finite("the loss", torch.tensor(bad))
    w = torch.nn.Parameter(torch.zeros(2))
    (w * torch.tensor([3.0, 4.0])).sum().backward()
    assert gradient_norm([w]).item() == pytest.approx(5.0)  # sqrt(3^2 + 4^2)


def ppo_batch(rng, t_len=64, n=2, state_dim=3, action_dim=1) -> PPOBatch:
    return PPOBatch(rng.standard_normal((t_len, n, state_dim)), rng.standard_normal((t_len, n, state_dim)),
                    rng.standard_normal((t_len, n, action_dim)), np.full((t_len, n), -1.0), np.zeros((t_len, n)),
                    np.zeros((t_len, n), bool), np.zeros((t_len, n), bool))


def test_ppo_update_with_a_nan_reward_is_undone_whole():
    rng = np.random.default_rng(0)
    learner = PPOLearner(3, 1, PPOConfig(minibatches=4, epochs=2), num_envs=2)
    learner.update(ppo_batch(rng), rng.random((64, 2)), 0.0)  # a good one first: optimizer moments exist
    before = copy.deepcopy(learner.state_dict())
    rewards = rng.random((64, 2))
    rewards[10, 1] = np.nan
    metrics = learner.update(ppo_batch(rng), rewards, 0.1)
    assert metrics[SKIPPED] == 1.0 and "PPO loss is not finite" in metrics["skip_reason"]
    # weights, Adam moments, observation normalizer, return scaler and version: as before
    assert_same_tree(learner.state_dict(), before)
    assert learner.update(ppo_batch(rng), rng.random((64, 2)), 0.2).get(SKIPPED) is None  # and it goes on


def test_discriminator_update_with_a_nan_input_is_undone_whole():
    rng = np.random.default_rng(1)
    d = Discriminator.over_states(2, tiny_config("gaifo").discriminator)
    d.update(rng.standard_normal((128, 4)), rng.standard_normal((128, 4)), rng)
    before = copy.deepcopy(d.state_dict())
    expert = rng.standard_normal((128, 4))
    expert[:, 0] = np.nan  # an inf would be clipped to +-10 by the input normalizer; a NaN passes through
    metrics = d.update(rng.standard_normal((128, 4)), expert, rng)
    assert metrics[SKIPPED] == 1.0
    assert_same_tree(d.state_dict(), before)


@pytest.mark.parametrize("learner, section, skipped_key", [
    ("policy", "ppo", "ppo_update_skipped"),
    ("discriminator", "discriminator", "discriminator_update_skipped"),
    ("observer", "observer", "observer_update_skipped"),
])
def test_a_diverging_learner_stops_the_run_with_the_last_good_checkpoint(learner, section, skipped_key,
                                                                         ip_demos, tmp_path):
    """A learning rate of 1e30 sends the weights to ~1e30 in one Adam step, so the next minibatch's
    loss is inf or NaN: every update of that learner is undone, and after 2 such iterations the run
    stops with a checkpoint whose weights are all finite. No config accepts that rate (config.RANGES caps
    learning rates at 1), so it is set past validation, on the built config: the learner diverges for real."""
    cfg = tiny_config("vgaifo-so", max_consecutive_skipped_updates=2, total_steps=4096, checkpoint_every=100)
    object.__setattr__(cfg, section, replace(getattr(cfg, section), learning_rate=1e30))  # frozen: on purpose
    video = load_demo_video(ip_demos, expect=cfg.env)
    states = load_expert_states(ip_demos, video, StatesPurpose.OBSERVER_ANALYSIS)
    trainer = ImitationTrainer(cfg, video, states, tmp_path, log=lambda _line: None)
    with pytest.raises(TrainingDiverged, match="2 iterations in a row") as info:
        trainer.run()
    assert "--resume" in str(info.value) and str(tmp_path) in str(info.value)
    rows = [line for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert len(rows) == 2 and all(f'"{skipped_key}": 1.0' in row for row in rows)
    assert undeclared(k for row in rows for k in json.loads(row)) == []
    tree = load_checkpoint(tmp_path / "checkpoint.pt")
    assert tree["iteration"] == 2
    leaves = []

    def collect(node):
        if isinstance(node, dict):
            for v in node.values():
                collect(v)
        elif isinstance(node, torch.Tensor) and node.is_floating_point():
            leaves.append(node)
    collect(tree["engine"])
    assert leaves and all(torch.isfinite(t).all() for t in leaves)
