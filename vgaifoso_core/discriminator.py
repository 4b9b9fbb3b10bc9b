"""The discriminator D(transition) = P(transition is the imitator's), and its learner.

Two kinds of input share one learner: state transitions (s, s') for GAIfO and VGAIfO-SO, where the
inputs are standardized with the imitator's running statistics (applied to expert inputs too, so
both sides are compared in the same coordinates); and frame transitions for VGAIfO, the k+1 frames
spanning (O_t, O_{t+1}), fed to a CNN.
"""

from __future__ import annotations

import numpy as np
import torch

from .config import DiscriminatorConfig
from .divergence import check_finite, gradient_norm, undo_on_divergence
from .losses import discriminator_loss, gradient_penalty, imitation_reward
from .networks import CNNRegressor, TransitionDiscriminator, forward_in_chunks, frames_to_tensor
from .normalization import RunningMeanStd


class _SqueezedCNN(torch.nn.Module):
    def __init__(self, cnn: CNNRegressor):
        super().__init__()
        self.cnn = cnn

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.cnn(x).squeeze(-1)


class Discriminator:
    """Trains D with the loss of `losses.discriminator_loss` and turns its logits into rewards."""

    def __init__(self, net: torch.nn.Module, cfg: DiscriminatorConfig, device: torch.device | str,
                 input_rms: RunningMeanStd | None):
        self.cfg = cfg
        self.device = torch.device(device)
        self.net = net.to(self.device)
        self.optimizer = torch.optim.Adam(self.net.parameters(), lr=cfg.learning_rate)
        self.input_rms = input_rms
        self.updates = 0

    @classmethod
    def over_states(cls, state_dim: int, cfg: DiscriminatorConfig, device: torch.device | str = "cpu") -> "Discriminator":
        return cls(TransitionDiscriminator(state_dim, cfg.hidden_sizes), cfg, device, RunningMeanStd((2 * state_dim,)))

    @classmethod
    def over_frames(cls, in_channels: int, height: int, width: int, cfg: DiscriminatorConfig,
                    device: torch.device | str = "cpu") -> "Discriminator":
        return cls(_SqueezedCNN(CNNRegressor(in_channels, height, width, 1)), cfg, device, None)

    def _tensor(self, inputs: np.ndarray) -> torch.Tensor:
        if self.input_rms is None:
            return frames_to_tensor(inputs, self.device)
        return torch.as_tensor(self.input_rms.normalize(inputs, clip=10.0), dtype=torch.float32, device=self.device)

    def update(self, imitator: np.ndarray, expert: np.ndarray, rng: np.random.Generator,
               generator: torch.Generator | None = None, expert_probabilities: np.ndarray | None = None) -> dict[str, float]:
        """`epochs` passes over the imitator inputs, each minibatch against as many random expert inputs,
        drawn uniformly or with `expert_probabilities`; undone whole if a loss or gradient is not finite."""
        return undo_on_divergence(self, lambda: self._update(imitator, expert, rng, generator, expert_probabilities))

    def _update(self, imitator: np.ndarray, expert: np.ndarray, rng: np.random.Generator,
                generator: torch.Generator | None, expert_probabilities: np.ndarray | None) -> dict[str, float]:
        cfg = self.cfg
        if self.input_rms is not None:
            self.input_rms.update(imitator)
        self.net.train()
        n = len(imitator)
        mb = min(cfg.batch_size, n)
        sums: dict[str, float] = {}
        count = 0
        for _ in range(cfg.epochs):
            order = rng.permutation(n)
            for start in range(0, n - mb + 1, mb):
                x_im = self._tensor(imitator[order[start : start + mb]])
                if expert_probabilities is None:
                    x_ex = self._tensor(expert[rng.integers(0, len(expert), size=mb)])
                else:
                    x_ex = self._tensor(expert[rng.choice(len(expert), size=mb, p=expert_probabilities)])
                loss, metrics = discriminator_loss(self.net(x_im), self.net(x_ex))
                if cfg.gradient_penalty > 0:
                    gp = gradient_penalty(self.net, x_im, x_ex, generator)
                    loss = loss + cfg.gradient_penalty * gp
                    metrics["gradient_penalty"] = gp.item()
                metrics["loss"] = loss.item()
                check_finite("discriminator loss", loss)
                self.optimizer.zero_grad(set_to_none=True)
                loss.backward()
                check_finite("discriminator gradient norm", gradient_norm(self.net.parameters()))
                self.optimizer.step()
                for k, v in metrics.items():
                    sums[k] = sums.get(k, 0.0) + v
                count += 1
        self.updates += 1
        return {k: v / max(count, 1) for k, v in sums.items()}

    @torch.no_grad()
    def logits_imitator_is_high(self, inputs: np.ndarray, chunk: int = 2048) -> np.ndarray:
        self.net.eval()
        return forward_in_chunks(lambda x: self.net(self._tensor(x)), inputs, chunk)

    def rewards(self, inputs: np.ndarray) -> np.ndarray:
        """-log D_imitator per transition: positive, larger when the transition looks like the expert's."""
        return imitation_reward(torch.as_tensor(self.logits_imitator_is_high(inputs))).numpy()

    def state_dict(self) -> dict:
        out = {"network": self.net.state_dict(), "optimizer": self.optimizer.state_dict(), "updates": self.updates}
        if self.input_rms is not None:
            out["input_rms"] = self.input_rms.state_dict()
        return out

    def load_state_dict(self, state: dict) -> None:
        self.net.load_state_dict(state["network"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.updates = int(state["updates"])
        if self.input_rms is not None:
            self.input_rms.load_state_dict(state["input_rms"])
