"""DAC's absorbing state (option discriminator.absorbing_state): D's inputs by hand, which demo
transitions are terminal, and a run that learns the absorbing reward and hands it to PPO."""

from __future__ import annotations

import copy
import json
from dataclasses import replace

import numpy as np
import pytest
import torch

from conftest import tiny_config
from test_trainer import make_trainer
from vgaifoso_core.metric_schema import undeclared
from vgaifoso_core.imitation import ABSORBING_REWARD_KEY, TransitionInputs, terminal_demo_transitions
from vgaifoso_core.run_folder import METRICS_FILE


def test_without_the_option_inputs_are_the_plain_pairs():
    s, s1 = np.arange(6.0).reshape(3, 2), np.arange(6.0, 12.0).reshape(3, 2)
    rows, train = TransitionInputs(2, absorbing=False).rows(s, s1, np.array([False, True, False]))
    np.testing.assert_array_equal(rows, np.concatenate([s, s1], axis=1))
    assert train is rows


def test_terminal_transitions_lead_to_the_absorbing_state_which_loops():
    inputs = TransitionInputs(2, absorbing=True)
    s = np.array([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]])
    s1 = np.array([[7.0, 8.0], [9.0, 10.0], [11.0, 12.0]])
    rows, train = inputs.rows(s, s1, np.array([False, True, False]))
    np.testing.assert_array_equal(rows, [
        [1, 2, 0, 7, 8, 0],
        [3, 4, 0, 0, 0, 1],    # terminal: the next state is the absorbing one
        [5, 6, 0, 11, 12, 0],
    ])
    np.testing.assert_array_equal(train, np.concatenate([rows, [[0, 0, 1, 0, 0, 1]]]))  # one loop per terminal
    np.testing.assert_array_equal(inputs.absorbing_pair(), [[0, 0, 1, 0, 0, 1]])
    assert inputs.input_dim == 3


def test_demo_episodes_shorter_than_the_time_limit_end_in_termination():
    # frame counts 3 and 5 (2 and 4 steps), time limit 4 steps: the first ended by the task's rule
    np.testing.assert_array_equal(terminal_demo_transitions(np.array([3, 5]), 4),
                                  [False, True, False, False, False, False])
    assert not terminal_demo_transitions(np.array([3, 5]), None).any()  # no time limit: cannot tell, none


@pytest.mark.slow
@pytest.mark.parametrize("algo", ["gaifo", "vgaifo-so"])
def test_a_run_learns_the_absorbing_reward_and_ppo_bootstraps_from_it(algo, ip_demos, tmp_path):
    base = tiny_config(algo)
    cfg_changes = {"discriminator": replace(base.discriminator, absorbing_state=True)}
    with_option = make_trainer(algo, ip_demos, tmp_path / "on", **cfg_changes)
    assert with_option.engine.reward_model.discriminator.input_rms.mean.shape == (2 * (4 + 1),)  # InvertedPendulum: 4 dims + flag
    with_option.run()
    rows = [json.loads(line) for line in (tmp_path / "on" / METRICS_FILE).read_text().splitlines()]
    # a random pendulum policy falls within the batch, so terminal transitions were seen and D rated the loop
    assert all(r[ABSORBING_REWARD_KEY] > 0 for r in rows)
    assert undeclared(k for r in rows for k in r) == []

    probe = make_trainer(algo, ip_demos, tmp_path / "probe").engine
    learner = probe.learner
    rollout = probe.collector.collect(probe.acting, 128)
    assert rollout.batch.terminated.any()
    start = copy.deepcopy(learner.state_dict())

    def value_loss(absorbing_reward):
        learner.load_state_dict(copy.deepcopy(start))
        generator = torch.Generator().manual_seed(0)
        return learner.update(rollout.batch, np.ones((128, 2)), 0.0, generator, absorbing_reward)["value_loss"]

    assert value_loss(0.0) == value_loss(None)  # an absorbing state worth 0 is the default
    assert value_loss(10.0) != value_loss(None)  # the terminal steps' targets changed


def test_the_option_is_refused_for_algorithms_without_a_state_discriminator(ip_demos, tmp_path):
    base = tiny_config("vgaifo")
    with pytest.raises(ValueError, match="absorbing_state"):
        make_trainer("vgaifo", ip_demos, tmp_path, discriminator=replace(base.discriminator, absorbing_state=True))
