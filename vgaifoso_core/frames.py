"""Frames stored once, frame stacks rebuilt on read.

A frame stack O_t is the last k frames ending at t. Storing stacks would hold every frame k times;
instead each frame is stored once with the index of its episode's first frame, and a stack is
gathered as frames[max(t - j, start)] for j = k-1..0: at the start of an episode the first frame is
repeated (the padding the paper's frame stacking implies).
"""

from __future__ import annotations

import numpy as np


def stack_indices(frame_index: np.ndarray, episode_start: np.ndarray, stack: int) -> np.ndarray:
    """Indices of the frames forming each stack, oldest first; shape [B, stack].

    frame_index: [B] index of the newest frame of each stack.
    episode_start: [B] index of the first frame of that frame's episode.
    """
    frame_index = np.asarray(frame_index, dtype=np.int64)
    episode_start = np.asarray(episode_start, dtype=np.int64)
    offsets = np.arange(stack - 1, -1, -1, dtype=np.int64)  # k-1, ..., 0
    idx = frame_index[:, None] - offsets[None, :]
    return np.maximum(idx, episode_start[:, None])


def stacks_to_channels(stacks: np.ndarray) -> np.ndarray:
    """[B, k, H, W, C] uint8 -> [B, H, W, k*C]: channels-last input for the CNNs, oldest frame first."""
    b, k, h, w, c = stacks.shape
    return np.ascontiguousarray(stacks.transpose(0, 2, 3, 1, 4).reshape(b, h, w, k * c))


class FrameStore:
    """A FIFO ring buffer of frames, each stored once, with the episode start of each.

    Indices are global (they keep growing); a frame is readable while it is among the newest
    `capacity` frames. A stack whose older frames were already overwritten is padded from the
    oldest frame still held, which only ever happens to the oldest stacks of the buffer.
    """

    def __init__(self, capacity: int, frame_shape: tuple[int, int, int]):
        self.capacity = int(capacity)
        self.frame_shape = tuple(frame_shape)
        self._frames = np.zeros((self.capacity, *self.frame_shape), dtype=np.uint8)
        self._episode_start = np.zeros(self.capacity, dtype=np.int64)
        self._next = 0  # global index of the next frame to write

    def __len__(self) -> int:
        return min(self._next, self.capacity)

    @property
    def oldest(self) -> int:
        """Global index of the oldest frame still held."""
        return max(0, self._next - self.capacity)

    @property
    def newest(self) -> int:
        """Global index of the newest frame (-1 when empty)."""
        return self._next - 1

    def add(self, frame: np.ndarray, episode_start: int | None = None) -> int:
        """Store one frame; episode_start is the global index of its episode's first frame (None: this one)."""
        idx = self._next
        slot = idx % self.capacity
        self._frames[slot] = frame
        self._episode_start[slot] = idx if episode_start is None else episode_start
        self._next += 1
        return idx

    def frames(self, indices: np.ndarray) -> np.ndarray:
        """Single frames at global indices, [B, H, W, C]."""
        indices = np.asarray(indices, dtype=np.int64)
        self._check(indices)
        return self._frames[indices % self.capacity]

    def stacks(self, indices: np.ndarray, stack: int) -> np.ndarray:
        """Frame stacks ending at the global indices, [B, stack, H, W, C], oldest frame first."""
        indices = np.asarray(indices, dtype=np.int64)
        self._check(indices)
        start = np.maximum(self._episode_start[indices % self.capacity], self.oldest)
        gather = stack_indices(indices, start, stack)
        return self._frames[gather % self.capacity]

    def _check(self, indices: np.ndarray) -> None:
        if indices.size and (indices.min() < self.oldest or indices.max() > self.newest):
            raise IndexError(
                f"frame indices [{indices.min()}, {indices.max()}] outside the held range "
                f"[{self.oldest}, {self.newest}]"
            )
