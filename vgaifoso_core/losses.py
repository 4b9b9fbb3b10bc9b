"""Losses and rewards as pure functions: tensors in, (loss, metrics) out; each has a closed-form test.

Sign convention, everywhere: the discriminator outputs `logits_imitator_is_high`, i.e.
D = sigmoid(logit) is the probability that a transition is the *imitator's*. The paper's loss is
-(E_imitator[log D] + E_expert[log(1 - D)]), and the imitator's reward is -log D, which is always
positive and grows as the discriminator mistakes the imitator for the expert.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F


def ppo_policy_loss(
    new_log_prob: torch.Tensor, old_log_prob: torch.Tensor, advantages: torch.Tensor, clip_coef: float,
    sample_weight: torch.Tensor | None = None,
) -> tuple[torch.Tensor, dict[str, float]]:
    """Clipped surrogate, to minimize: mean(w max(-A r, -A clip(r, 1-eps, 1+eps))), r = pi_new / pi_old,
    w = `sample_weight` (1 if None): for a batch acted by an older policy, pi_old is the learner's policy
    at the update's start and w its probability over the acting policy's (`behaviour_weights`)."""
    log_ratio = new_log_prob - old_log_prob
    ratio = log_ratio.exp()
    unclipped = -advantages * ratio
    clipped = -advantages * ratio.clamp(1.0 - clip_coef, 1.0 + clip_coef)
    surrogate = torch.max(unclipped, clipped)
    loss = (surrogate if sample_weight is None else sample_weight * surrogate).mean()
    with torch.no_grad():
        approx_kl = ((ratio - 1.0) - log_ratio).mean().item()  # the low-variance k3 estimator
        clip_fraction = ((ratio - 1.0).abs() > clip_coef).float().mean().item()
    return loss, {"approx_kl": approx_kl, "clip_fraction": clip_fraction}


def behaviour_weights(proximal_log_prob: torch.Tensor, acting_log_prob: torch.Tensor, truncate: float = 1.0) -> torch.Tensor:
    """min(pi_proximal / pi_acting, truncate) per sample: the importance weight that turns an expectation
    under the policy that acted into one under the policy the update starts from, truncated (as V-trace
    truncates its weights) so that a rare action of the old policy cannot dominate the batch."""
    return (proximal_log_prob - acting_log_prob).exp().clamp(max=truncate)


def ppo_value_loss(
    new_values: torch.Tensor, old_values: torch.Tensor, targets: torch.Tensor, clip_coef: float | None
) -> torch.Tensor:
    """0.5 * mean squared error; with clip_coef, the max of the plain and the clipped-update errors."""
    unclipped = (new_values - targets) ** 2
    if clip_coef is None:
        return 0.5 * unclipped.mean()
    clipped_values = old_values + (new_values - old_values).clamp(-clip_coef, clip_coef)
    clipped = (clipped_values - targets) ** 2
    return 0.5 * torch.max(unclipped, clipped).mean()


def discriminator_loss(
    logits_imitator_is_high_on_imitator: torch.Tensor,
    logits_imitator_is_high_on_expert: torch.Tensor,
) -> tuple[torch.Tensor, dict[str, float]]:
    """-(E_imitator[log D] + E_expert[log(1 - D)]) with D = sigmoid(logit), each side averaged."""
    on_imitator = logits_imitator_is_high_on_imitator
    on_expert = logits_imitator_is_high_on_expert
    loss_imitator = F.binary_cross_entropy_with_logits(on_imitator, torch.ones_like(on_imitator))
    loss_expert = F.binary_cross_entropy_with_logits(on_expert, torch.zeros_like(on_expert))
    loss = loss_imitator + loss_expert
    with torch.no_grad():
        acc_imitator = (on_imitator > 0).float().mean().item()
        acc_expert = (on_expert < 0).float().mean().item()
        metrics = {
            "accuracy": 0.5 * (acc_imitator + acc_expert),
            "accuracy_imitator": acc_imitator,
            "accuracy_expert": acc_expert,
            "d_imitator_mean": torch.sigmoid(on_imitator).mean().item(),
            "d_expert_mean": torch.sigmoid(on_expert).mean().item(),
        }
    return loss, metrics


def imitation_reward(logits_imitator_is_high: torch.Tensor) -> torch.Tensor:
    """-log D_imitator = softplus(-logit): positive, computed without log(0)."""
    return F.softplus(-logits_imitator_is_high)


def gradient_penalty(
    discriminator: torch.nn.Module, imitator_inputs: torch.Tensor, expert_inputs: torch.Tensor, generator: torch.Generator | None = None
) -> torch.Tensor:
    """E[(||grad_x D(x)|| - 1)^2] at random interpolates of imitator and expert inputs (WGAN-GP form)."""
    shape = (imitator_inputs.shape[0],) + (1,) * (imitator_inputs.dim() - 1)
    alpha = torch.rand(shape, generator=generator, device=imitator_inputs.device, dtype=imitator_inputs.dtype)
    mixed = (alpha * imitator_inputs + (1.0 - alpha) * expert_inputs).requires_grad_(True)
    out = discriminator(mixed)
    (grad,) = torch.autograd.grad(out.sum(), mixed, create_graph=True)
    return ((grad.flatten(1).norm(dim=1) - 1.0) ** 2).mean()


def observer_loss(predicted_normalized: torch.Tensor, target_normalized: torch.Tensor) -> torch.Tensor:
    """Mean squared error between normalized predicted and true states (each dimension weighs the same)."""
    return ((predicted_normalized - target_normalized) ** 2).mean()


def ensemble_observer_loss(predicted_normalized: torch.Tensor, target_normalized: torch.Tensor,
                           resample: torch.Tensor | None = None) -> torch.Tensor:
    """The observer's MSE over K heads: predicted [B, K, D] against target [B, D]. `resample` [B, K]
    counts how often each head sees each sample in its bootstrap resample; each head's squared error
    is averaged over its own resample, then the heads are averaged. None: every head sees every
    sample once (with K = 1, `observer_loss`)."""
    if resample is None:
        return ((predicted_normalized - target_normalized[:, None, :]) ** 2).mean()
    err = ((predicted_normalized - target_normalized[:, None, :]) ** 2).mean(dim=2)  # [B, K]
    per_head = (err * resample).sum(dim=0) / resample.sum(dim=0).clamp(min=1.0)
    return per_head.mean()


def coral_loss(features_a: torch.Tensor, features_b: torch.Tensor) -> torch.Tensor:
    """Deep CORAL's alignment loss (Sun and Saenko, 2016): ||C_a - C_b||_F^2 / (4 d^2), C the unbiased
    covariance of each batch of d features [B, d]. Zero when the two batches' second-order statistics
    match, whatever their means; each batch needs at least 2 rows."""
    d = features_a.shape[1]

    def covariance(f: torch.Tensor) -> torch.Tensor:
        centred = f - f.mean(dim=0, keepdim=True)
        return centred.T @ centred / (len(f) - 1)

    return (covariance(features_a) - covariance(features_b)).pow(2).sum() / (4 * d * d)


def head_disagreement(predicted_normalized: torch.Tensor) -> torch.Tensor:
    """[B]: the heads' variance (population, over K) averaged over state dimensions, from [B, K, D];
    0 with one head."""
    return predicted_normalized.var(dim=1, unbiased=False).mean(dim=1)


def expert_sampling_probabilities(disagreement_expert: np.ndarray, reference: float, power: float) -> np.ndarray:
    """Probabilities [N] of drawing each expert transition for D: proportional to
    min(1, reference / u)^power, u the observer's disagreement on it. Transitions read no less surely
    than the reference weigh 1; power 0 draws uniformly; a reference of 0 weighs only exact agreement."""
    u = np.asarray(disagreement_expert, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        confidence = np.where(u <= reference, 1.0, reference / u)
    weights = confidence ** power
    total = weights.sum()
    if not np.isfinite(total) or total <= 0:
        return np.full(len(u), 1.0 / len(u))
    return weights / total


NOVELTY_CAP = 10.0
"""The most a step's disagreement counts, in multiples of the iteration's median."""


def novelty_bonus(disagreement: np.ndarray, reference: float, coef: float) -> np.ndarray:
    """coef x min(u / reference, NOVELTY_CAP) per step: 1 x coef at the median disagreement; 0 when
    the reference is 0 (the heads agree everywhere, nothing is novel)."""
    u = np.asarray(disagreement, dtype=np.float64)
    if reference <= 0:
        return np.zeros_like(u)
    return coef * np.minimum(u / reference, NOVELTY_CAP)


def effective_sample_fraction(probabilities: np.ndarray) -> float:
    """Kish's effective sample size over N, for draws with these probabilities: 1 when uniform,
    1/N when one item takes them all."""
    p = np.asarray(probabilities, dtype=np.float64)
    return float(1.0 / (len(p) * np.square(p).sum()))


def triplet_loss(anchor: torch.Tensor, positive: torch.Tensor, negative: torch.Tensor, margin: float) -> torch.Tensor:
    """TCN's loss: mean(max(0, ||a - p||^2 - ||a - n||^2 + margin))."""
    d_pos = ((anchor - positive) ** 2).sum(dim=1)
    d_neg = ((anchor - negative) ** 2).sum(dim=1)
    return F.relu(d_pos - d_neg + margin).mean()


def tcn_reward(imitator_embedding: torch.Tensor, expert_embedding: torch.Tensor) -> torch.Tensor:
    """Negative squared embedding distance to the expert at the same time index (<= 0, 0 is a match)."""
    return -((imitator_embedding - expert_embedding) ** 2).sum(dim=-1)
