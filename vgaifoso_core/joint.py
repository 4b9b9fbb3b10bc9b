"""End-to-end joint training of the state observer and the discriminator (the paper's future work).

The paper trains the observer on the imitator's (frames, state) pairs, freezes it, then trains D on
its predictions. Here, in extra steps after the observer's own, one combined loss

    L = MSE(observer(O_imitator), s_imitator) + weight * L_D(D(observer(O_imitator)), D(observer(O_expert)))

is minimized by the observer and D together: D's gradient flows through the predictions on both
sides into the observer. Both need to be in one process (serial mode).
"""

from __future__ import annotations

import numpy as np
import torch

from .discriminator import Discriminator
from .divergence import check_finite, gradient_norm, undo_on_divergence
from .losses import discriminator_loss, observer_loss
from .networks import frames_to_tensor
from .observer import StateObserver


class _Pair:
    """Observer and discriminator as one learner, so that a non-finite step undoes both."""

    def __init__(self, observer: StateObserver, discriminator: Discriminator):
        self.parts = (observer, discriminator)

    def state_dict(self) -> dict:
        return {"observer": self.parts[0].state_dict(), "discriminator": self.parts[1].state_dict()}

    def load_state_dict(self, state: dict) -> None:
        self.parts[0].load_state_dict(state["observer"])
        self.parts[1].load_state_dict(state["discriminator"])


def _predict(observer: StateObserver, frames: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
    """(normalized, env units) predicted states, with gradients; the net outputs the normalized ones."""
    rms = observer.target_rms
    z = observer.net(frames_to_tensor(frames, observer.device))
    return z, z * torch.as_tensor(rms.std, dtype=z.dtype, device=z.device) + torch.as_tensor(rms.mean, dtype=z.dtype, device=z.device)


def _d_inputs(discriminator: Discriminator, s_t: torch.Tensor, s_t1: torch.Tensor) -> torch.Tensor:
    """D's standardized input (s, s') as in `Discriminator._tensor`, as a differentiable tensor."""
    rms = discriminator.input_rms
    x = torch.cat([s_t, s_t1], dim=1)
    mean = torch.as_tensor(rms.mean, dtype=x.dtype, device=x.device)
    std = torch.as_tensor(rms.std, dtype=x.dtype, device=x.device)
    return torch.clamp((x - mean) / std, -10.0, 10.0)


def joint_steps(observer: StateObserver, discriminator: Discriminator, minibatches, weight: float) -> dict[str, float]:
    """One combined step per minibatch (imitator stacks at t and t+1, the imitator's true state at
    t+1, expert stacks at t and t+1; stacks as uint8 [B, H, W, 3k]); undone whole if not finite."""

    def update() -> dict[str, float]:
        observer.net.train()
        discriminator.net.train()
        sums = {"loss": 0.0, "observer_mse": 0.0, "discriminator_loss": 0.0}
        count = 0
        for imitator_t, imitator_t1, imitator_state_t1, expert_t, expert_t1 in minibatches:
            z_t1, im_t1 = _predict(observer, imitator_t1)
            target = torch.as_tensor(observer.target_rms.normalize(imitator_state_t1), dtype=z_t1.dtype, device=z_t1.device)
            mse = observer_loss(z_t1, target)
            logits_imitator = discriminator.net(_d_inputs(discriminator, _predict(observer, imitator_t)[1], im_t1))
            logits_expert = discriminator.net(_d_inputs(discriminator, _predict(observer, expert_t)[1],
                                                        _predict(observer, expert_t1)[1]))
            d_loss, _ = discriminator_loss(logits_imitator, logits_expert)
            loss = mse + weight * d_loss
            check_finite("joint observer-discriminator loss", loss)
            observer.optimizer.zero_grad(set_to_none=True)
            discriminator.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            check_finite("joint observer-discriminator gradient norm",
                         gradient_norm([*observer.net.parameters(), *discriminator.net.parameters()]))
            observer.optimizer.step()
            discriminator.optimizer.step()
            for key, value in (("loss", loss), ("observer_mse", mse), ("discriminator_loss", d_loss)):
                sums[key] += value.item()
            count += 1
        return {k: v / max(count, 1) for k, v in sums.items()}

    return undo_on_divergence(_Pair(observer, discriminator), update)
