"""The in-process store of the imitator's paired (state, frame) records.

Every frame the imitator renders is stored once beside the true state it shows; the observer samples
(stack, state) pairs from it, and the discriminators rebuild transitions from frame indices.
"""

from __future__ import annotations

import math

import numpy as np

from .config import TrainConfig
from .frames import FrameStore


def uniform_ranks(u: np.ndarray, size: int) -> list[int]:
    """Ranks (0 = oldest held) from uniforms in [0, 1). Every store samples this way (the Redis
    script too), so the same generator draws the same records in one process and on Ray."""
    return [min(math.floor(float(x) * size), size - 1) for x in u]


def frames_per_iteration(cfg: TrainConfig) -> int:
    """The most frames one iteration adds and reads: each step's own frame and, where its episode ended,
    the reset's (two batches), and each env's first frame with the older frame its stack reaches back to."""
    return 2 * cfg.batch_steps + 2 * cfg.env.num_envs


def observer_fifo_capacity(cfg: TrainConfig) -> int:
    """Frames the observer's FIFO holds: `observer.fifo_capacity`, and never less than an iteration's,
    so an iteration's frames are all held when the observer reads them."""
    return max(cfg.observer.fifo_capacity, frames_per_iteration(cfg))


def store_capacity(cfg: TrainConfig) -> int:
    """Records the shared replay store keeps: the observer's FIFO, and every iteration in flight (under
    the overlapped schedule the next iteration's records arrive before the learners read this one's)."""
    in_flight = 2 if cfg.schedule == "overlap" else 1
    return max(observer_fifo_capacity(cfg), in_flight * frames_per_iteration(cfg))


class PairedReplay:
    """A FIFO of (frame, state) pairs addressed by global frame index."""

    def __init__(self, capacity: int, frame_shape: tuple[int, int, int], state_dim: int):
        self.frames = FrameStore(capacity, frame_shape)
        self._states = np.zeros((capacity, state_dim), dtype=np.float64)

    def __len__(self) -> int:
        return len(self.frames)

    @property
    def capacity(self) -> int:
        return self.frames.capacity

    def add(self, frame: np.ndarray, state: np.ndarray, previous: int | None = None) -> int:
        """Store a frame and the state it shows; `previous` links it to the frame before it (None: episode start)."""
        idx = self.frames.add(frame, previous)
        self._states[idx % self.capacity] = state
        return idx

    def states(self, indices: np.ndarray) -> np.ndarray:
        indices = np.asarray(indices, dtype=np.int64)
        self.frames._check(indices)
        return self._states[indices % self.capacity]

    def stacks(self, indices: np.ndarray, stack: int) -> np.ndarray:
        return self.frames.stacks(indices, stack)

    def channel_stacks(self, indices: np.ndarray, stack: int) -> np.ndarray:
        return self.frames.channel_stacks(indices, stack)

    def sample_indices(self, batch_size: int, rng: np.random.Generator) -> np.ndarray:
        """Uniform over the frames held."""
        return self.frames.oldest + np.asarray(uniform_ranks(rng.random(batch_size), len(self.frames)), dtype=np.int64)
