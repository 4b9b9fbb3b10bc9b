"""PPO on a batch acted by an older policy version (the overlapped schedule): with `ppo.lag_correction`
the update starts from the learner's own policy and weights samples by its probability over the acting
one's; a batch of the current version is updated as before."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import torch

from test_divergence import ppo_batch
from vgaifoso_core.config import PPOConfig
from vgaifoso_core.ppo import PPOBatch, PPOLearner


def learner(lag_correction: bool = True) -> PPOLearner:
    torch.manual_seed(0)
    return PPOLearner(3, 1, PPOConfig(minibatches=4, epochs=2, lag_correction=lag_correction), num_envs=2)


def as_acted_by(ppo: PPOLearner, batch: PPOBatch, version: int | None, log_prob_shift: float = 0.0) -> PPOBatch:
    """`batch` with the log-probs and values the learner's own policy gives it (plus a shift of the
    log-probs: an acting policy that was that much likelier), marked as acted by `version`."""
    t_len, n = batch.states.shape[:2]
    with torch.no_grad():
        obs = ppo.policy.normalize(batch.states.reshape(t_len * n, -1))
        logp, _, values = ppo.policy.net.evaluate(obs, torch.as_tensor(batch.actions.reshape(t_len * n, -1), dtype=torch.float32))
    return replace(batch, log_probs=logp.numpy().astype(np.float64).reshape(t_len, n) + log_prob_shift,
                   values=values.numpy().astype(np.float64).reshape(t_len, n), policy_version=version)


def update(ppo: PPOLearner, batch: PPOBatch, rewards: np.ndarray) -> dict[str, float]:
    return ppo.update(batch, rewards, progress=0.0, generator=torch.Generator().manual_seed(1))


def params(ppo: PPOLearner) -> list[torch.Tensor]:
    return [p.detach().clone() for p in ppo.policy.net.parameters()]


def test_a_lagged_batch_that_the_current_policy_would_have_acted_updates_as_a_current_one():
    rng = np.random.default_rng(0)
    base, rewards = ppo_batch(rng), rng.random((64, 2))
    current, lagged = learner(), learner()
    m_current = update(current, as_acted_by(current, base, None), rewards)
    m_lagged = update(lagged, as_acted_by(lagged, base, lagged.policy.version - 1), rewards)
    assert m_lagged["behaviour_weight_mean"] == 1.0 and "behaviour_weight_mean" not in m_current
    assert all(torch.equal(a, b) for a, b in zip(params(current), params(lagged)))


def test_samples_the_acting_policy_favoured_are_weighted_down_and_the_clip_starts_at_the_learner():
    rng = np.random.default_rng(0)
    base, rewards = ppo_batch(rng), rng.random((64, 2))
    corrected, plain = learner(), learner(lag_correction=False)
    # The acting policy took these actions twice as often as the learner's policy would.
    m = update(corrected, as_acted_by(corrected, base, corrected.policy.version - 1, math.log(2.0)), rewards)
    assert m["behaviour_weight_mean"] == np.float32(0.5).item()
    m_plain = update(plain, as_acted_by(plain, base, plain.policy.version - 1, math.log(2.0)), rewards)
    # Uncorrected, every ratio starts at 0.5, past the clip of 0.2: the first minibatch is all clipped.
    assert m_plain["clip_fraction"] > m["clip_fraction"] and "behaviour_weight_mean" not in m_plain
    assert not all(torch.equal(a, b) for a, b in zip(params(corrected), params(plain)))


def test_without_the_correction_a_lagged_batch_updates_as_before():
    rng = np.random.default_rng(0)
    base, rewards = ppo_batch(rng), rng.random((64, 2))
    a, b = learner(lag_correction=False), learner(lag_correction=False)
    update(a, as_acted_by(a, base, None, 0.3), rewards)
    update(b, as_acted_by(b, base, b.policy.version - 1, 0.3), rewards)
    assert all(torch.equal(x, y) for x, y in zip(params(a), params(b)))
