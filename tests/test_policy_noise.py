"""Policy.noisy_action: the mean at scale 0, the training distribution at scale 1, linear in between."""

from __future__ import annotations

import numpy as np
import torch

from vgaifoso_core.config import PPOConfig
from vgaifoso_core.ppo import Policy


def _policy() -> Policy:
    torch.manual_seed(0)
    policy = Policy(3, 2, PPOConfig(init_log_std=-0.5))
    with torch.no_grad():  # a mean far from 0, so that scale 0 cannot pass by accident
        policy.net.actor_mean[-1].bias.copy_(torch.tensor([0.7, -0.3]))
    return policy


def test_scale_zero_is_the_mean_action_and_scale_one_the_training_sample():
    policy, state = _policy(), np.array([0.1, -0.2, 0.3])
    assert np.array_equal(policy.noisy_action(state, 0.0, torch.Generator().manual_seed(1)),
                          policy.deterministic_action(state))
    sampled = policy.act(state[None], torch.Generator().manual_seed(1))[0][0]
    assert np.allclose(policy.noisy_action(state, 1.0, torch.Generator().manual_seed(1)), sampled)


def test_the_offset_from_the_mean_is_scale_times_std_times_the_same_draw():
    policy, state = _policy(), np.array([0.1, -0.2, 0.3])
    mean = policy.deterministic_action(state)
    draw = torch.randn(2, generator=torch.Generator().manual_seed(2)).numpy()
    std = np.exp(-0.5)
    for scale in (0.25, 1.0, 3.0):
        got = policy.noisy_action(state, scale, torch.Generator().manual_seed(2))
        assert np.allclose(got - mean, scale * std * draw, atol=1e-6)
