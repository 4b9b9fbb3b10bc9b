"""PPO's annealed learning rate, and what a larger budget on resume does to it."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from test_divergence import ppo_batch
from vgaifoso_cli.commands import budget_extension_warning
from vgaifoso_core.config import PPOConfig, TrainConfig
from vgaifoso_core.ppo import PPOLearner, annealed_learning_rate


def test_annealed_learning_rate_by_hand():
    assert annealed_learning_rate(3e-4, 0.0) == 3e-4
    assert annealed_learning_rate(3e-4, 0.25) == pytest.approx(2.25e-4)
    assert annealed_learning_rate(3e-4, 1.0) == 0.0
    assert annealed_learning_rate(3e-4, 1.5) == 0.0  # the last iteration may overshoot the budget


def test_the_update_uses_the_annealed_rate_only_when_annealing():
    rng = np.random.default_rng(0)
    for anneal, expected in ((True, 0.75e-3), (False, 1e-3)):
        learner = PPOLearner(3, 1, PPOConfig(learning_rate=1e-3, anneal_lr=anneal, minibatches=4, epochs=1), num_envs=2)
        metrics = learner.update(ppo_batch(rng), rng.random((64, 2)), progress=0.25)
        assert metrics["learning_rate"] == pytest.approx(expected)


def test_a_larger_budget_on_resume_names_the_jump_of_the_rate():
    # 4 envs x 512 steps = 2048 per iteration: 300k steps are 147 iterations, 1M are 489
    old = TrainConfig(total_steps=300_000)
    new = replace(old, total_steps=1_000_000)
    assert (old.num_iterations, new.num_iterations) == (147, 489)
    text = budget_extension_warning(old, new, iteration=147)
    before, after = 0.0, 3e-4 * (1 - 147 / 489)  # 2.098e-4
    assert f"from {before:.3g} to {after:.3g} (70% of its start)" in text
    assert "start a new run" in text
