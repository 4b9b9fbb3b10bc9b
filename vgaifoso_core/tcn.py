"""Single-view time-contrastive networks (Sermanet et al.), the paper's TCN baseline.

An embedding of single frames is learned from the demonstration videos alone with a triplet loss:
frames close in time (same episode) are pulled together, frames far apart pushed away. The
imitator is then rewarded by the negative distance between its embedding at step t and the
expert's mean embedding at the same time index.
"""

from __future__ import annotations

import numpy as np
import torch

from .config import TCNConfig
from .losses import tcn_reward, triplet_loss
from .networks import INFERENCE_CHUNK, CNNRegressor, forward_in_chunks, frames_to_tensor


def sample_triplets(
    episode_lengths: np.ndarray, cfg: TCNConfig, batch_size: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Global frame indices (anchor, positive, negative), all three from the same episode."""
    lengths = np.asarray(episode_lengths, dtype=np.int64)
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    usable = np.flatnonzero(lengths >= 2 * cfg.negative_gap)  # then every anchor has a negative
    if usable.size == 0:
        raise ValueError(f"TCN needs demo episodes of at least 2 * tcn.negative_gap = {2 * cfg.negative_gap} frames")
    ep = rng.choice(usable, size=batch_size)
    length, start = lengths[ep], starts[ep]
    anchor = rng.integers(0, length)
    offset = rng.integers(1, cfg.positive_window + 1, size=batch_size) * rng.choice([-1, 1], size=batch_size)
    positive = np.clip(anchor + offset, 0, length - 1)
    # negatives: uniform over the frames at least negative_gap away from the anchor, on either side
    before = np.maximum(anchor - cfg.negative_gap + 1, 0)  # frames [0, anchor-gap] are far on the left
    after = np.maximum(length - (anchor + cfg.negative_gap), 0)  # frames [anchor+gap, length) on the right
    pick = (rng.random(batch_size) * (before + after)).astype(np.int64)
    negative = np.where(pick < before, pick, anchor + cfg.negative_gap + (pick - before))
    return start + anchor, start + positive, start + negative


class TCNEmbedder:
    """The embedding network, its pre-training on demo videos, and the per-time-index expert targets."""

    def __init__(self, height: int, width: int, cfg: TCNConfig, device: torch.device | str = "cpu"):
        self.cfg = cfg
        self.device = torch.device(device)
        self.net = CNNRegressor(3, height, width, cfg.embedding_dim).to(self.device)
        self.optimizer = torch.optim.Adam(self.net.parameters(), lr=cfg.learning_rate)
        self.expert_targets: np.ndarray | None = None  # [max_len, embedding_dim]
        self.updates = 0

    def train_step(self, frames: np.ndarray, episode_lengths: np.ndarray, rng: np.random.Generator) -> float:
        a, p, n = sample_triplets(episode_lengths, self.cfg, self.cfg.batch_size, rng)
        self.net.train()
        emb = self.net(frames_to_tensor(frames[np.concatenate([a, p, n])], self.device))
        emb = torch.nn.functional.normalize(emb, dim=1)  # unit sphere: the margin then has a fixed scale
        ea, ep, en = emb.split(len(a))
        loss = triplet_loss(ea, ep, en, self.cfg.margin)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        self.updates += 1
        return loss.item()

    @torch.no_grad()
    def embed(self, frames: np.ndarray, chunk: int = INFERENCE_CHUNK) -> np.ndarray:
        self.net.eval()
        return forward_in_chunks(
            lambda f: torch.nn.functional.normalize(self.net(frames_to_tensor(f, self.device)), dim=1), frames, chunk,
            empty_shape=(0, self.cfg.embedding_dim))

    def set_expert_targets(self, frames: np.ndarray, episode_lengths: np.ndarray) -> None:
        """Mean expert embedding at each time index, over the demos long enough to have it."""
        emb = self.embed(frames)
        lengths = np.asarray(episode_lengths)
        max_len = int(lengths.max())
        sums = np.zeros((max_len, emb.shape[1]))
        counts = np.zeros(max_len)
        start = 0
        for length in lengths:
            sums[:length] += emb[start : start + length]
            counts[:length] += 1
            start += length
        self.expert_targets = sums / counts[:, None]

    def rewards(self, frames: np.ndarray, time_index: np.ndarray) -> np.ndarray:
        """Reward for imitator frames shown at `time_index` steps into their episodes (<= 0)."""
        assert self.expert_targets is not None, "set_expert_targets first"
        t = np.minimum(np.asarray(time_index), len(self.expert_targets) - 1)
        return tcn_reward(torch.as_tensor(self.embed(frames)), torch.as_tensor(self.expert_targets[t])).numpy()

    def state_dict(self) -> dict:
        return {"network": self.net.state_dict(), "optimizer": self.optimizer.state_dict(), "updates": self.updates,
                "expert_targets": self.expert_targets}

    def load_state_dict(self, state: dict) -> None:
        self.net.load_state_dict(state["network"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.updates = int(state["updates"])
        self.expert_targets = None if state["expert_targets"] is None else np.asarray(state["expert_targets"])
