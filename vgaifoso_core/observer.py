"""The state observer S_eta: a CNN that maps a frame stack O_t to the proprioceptive state s_t.

It is trained only on the imitator's own (O, s) pairs (self-supervised: the imitator knows its own
state) and then frozen while the discriminator trains and rewards are computed, so the expert's
frames are mapped to states the imitator's policy can be compared with.
Targets are standardized with the running statistics of the imitator's states, so every state
dimension weighs the same in the loss whatever its units.

With `ensemble_heads` K > 1 the encoder feeds K linear heads, each trained on its own bootstrap
resample of every minibatch. Where the imitator's frames cover a pose, the heads agree; on frames
unlike any it has seen (the expert's, early on) they extrapolate each its own way, so their spread
is an uncertainty that the expert's states are not needed to measure.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch
import torch.nn.functional as F

from .config import ObserverConfig
from .divergence import check_finite, gradient_norm
from .losses import coral_loss, ensemble_observer_loss, head_disagreement
from .networks import INFERENCE_CHUNK, CNNRegressor, FrameInputBuffer, forward_in_chunks
from .normalization import RunningMeanStd


def random_shift(x: torch.Tensor, pad: int, generator: torch.Generator | None = None) -> torch.Tensor:
    """RAD/DrQ augmentation: pad by replicating borders, then crop back at a random offset per sample."""
    if pad <= 0:
        return x
    b, _, h, w = x.shape
    padded = F.pad(x, (pad, pad, pad, pad), mode="replicate")
    dx = torch.randint(0, 2 * pad + 1, (b,), generator=generator)
    dy = torch.randint(0, 2 * pad + 1, (b,), generator=generator)
    rows = (dy[:, None] + torch.arange(h)[None, :]).to(x.device)  # [B, H]
    cols = (dx[:, None] + torch.arange(w)[None, :]).to(x.device)  # [B, W]
    batch = torch.arange(b, device=x.device)[:, None, None]
    out = padded.permute(0, 2, 3, 1)[batch, rows[:, :, None], cols[:, None, :]]  # [B, H, W, C]
    return out.permute(0, 3, 1, 2).contiguous(memory_format=torch.channels_last)


class ObserverReading(NamedTuple):
    """What the observer reads off frames: states in the env's units [..., state_dim], and its heads'
    disagreement [...] (mean over state dimensions of their variance, in normalized units; 0 with one head)."""

    states: np.ndarray
    disagreement: np.ndarray


class StateObserver:
    """Frames -> states, trained by MSE on normalized targets."""

    def __init__(self, in_channels: int, height: int, width: int, state_dim: int, cfg: ObserverConfig,
                 device: torch.device | str = "cpu"):
        self.cfg = cfg
        self.device = torch.device(device)
        self.heads = cfg.ensemble_heads
        self.state_dim = state_dim
        self.net = CNNRegressor(in_channels, height, width, self.heads * state_dim).to(self.device)
        self.optimizer = torch.optim.Adam(self.net.parameters(), lr=cfg.learning_rate)
        self.target_rms = RunningMeanStd((state_dim,))
        self.updates = 0
        self._input = FrameInputBuffer(self.device)  # one minibatch's floats, reused
        self._expert_input = FrameInputBuffer(self.device)
        self.last_alignment_loss = float("nan")  # the CORAL term of the latest step (feature_alignment)

    def observe_states(self, states: np.ndarray) -> None:
        """Fold new imitator states into the target statistics (done before training on them)."""
        self.target_rms.update(states)

    def train_step(self, frames: np.ndarray, states: np.ndarray, generator: torch.Generator | None = None,
                   expert_frames: np.ndarray | None = None) -> float:
        """One gradient step on a minibatch: frames uint8 [B, H, W, C], true states [B, state_dim]; with
        `expert_frames` (unlabeled, `feature_alignment`), plus the CORAL term between the two's features."""
        self.net.train()
        x = random_shift(self._input(frames), self.cfg.augment_shift, generator)
        target = torch.as_tensor(self.target_rms.normalize(states), dtype=torch.float32, device=self.device)
        resample = None
        if self.heads > 1:  # online bootstrap: each head sees each sample Poisson(1) times
            rates = torch.ones(len(x), self.heads)
            resample = torch.poisson(rates, generator=generator).to(self.device)
        features = self.net.encoder(x)
        loss = ensemble_observer_loss(self._heads_on(features), target, resample)
        if expert_frames is not None:
            expert = random_shift(self._expert_input(expert_frames), self.cfg.augment_shift, generator)
            alignment = coral_loss(features, self.net.encoder(expert))
            self.last_alignment_loss = alignment.item()
            loss = loss + self.cfg.feature_alignment * alignment
        check_finite("state observer loss", loss)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        check_finite("state observer gradient norm", gradient_norm(self.net.parameters()))
        self.optimizer.step()
        self.updates += 1
        return loss.item()

    def _heads(self, x: torch.Tensor) -> torch.Tensor:
        """[B, heads, state_dim] normalized predictions for frames."""
        return self._heads_on(self.net.encoder(x))

    def _heads_on(self, features: torch.Tensor) -> torch.Tensor:
        """[B, heads, state_dim] normalized predictions from the encoder's features."""
        return self.net.head(features).view(len(features), self.heads, self.state_dim)

    @torch.no_grad()
    def read(self, frames: np.ndarray, chunk: int = INFERENCE_CHUNK) -> ObserverReading:
        """States (in the env's units: the heads' mean) and disagreement for frames uint8 [B, H, W, C];
        the network is not changed."""
        self.net.eval()

        def forward(f: np.ndarray) -> torch.Tensor:
            z = self._heads(self._input(f))
            return torch.cat([z.mean(dim=1), head_disagreement(z)[:, None]], dim=1)

        out = forward_in_chunks(forward, frames, chunk, empty_shape=(0, self.state_dim + 1))
        return ObserverReading(self.target_rms.denormalize(out[:, :-1]), out[:, -1])

    def predict(self, frames: np.ndarray, chunk: int = INFERENCE_CHUNK) -> np.ndarray:
        """Predicted states (in the env's units) for frames uint8 [B, H, W, C]; the network is not changed."""
        return self.read(frames, chunk).states

    def state_dict(self) -> dict:
        return {"network": self.net.state_dict(), "optimizer": self.optimizer.state_dict(),
                "target_rms": self.target_rms.state_dict(), "updates": self.updates}

    def load_state_dict(self, state: dict) -> None:
        self.net.load_state_dict(state["network"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.target_rms.load_state_dict(state["target_rms"])
        self.updates = int(state["updates"])


def mean_l2_error(predicted: np.ndarray, true: np.ndarray) -> float:
    """Average L2 norm of the state prediction error (the paper's observer analysis, Fig. 5)."""
    return float(np.linalg.norm(np.asarray(predicted) - np.asarray(true), axis=1).mean())
