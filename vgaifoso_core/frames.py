"""Frames stored once, frame stacks rebuilt on read.

A frame stack O_t is the last k frames ending at t. Storing stacks would hold every frame k times;
instead each frame is stored once and a stack is gathered from its episode's frames t-k+1..t, the
first frame repeated where t < k-1 (the padding the paper's frame stacking implies).
"""

from __future__ import annotations

from typing import Protocol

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


def gather_channels(frames: np.ndarray, gather: np.ndarray) -> np.ndarray:
    """[B, H, W, k*C] uint8: the frames at `gather` [B, k] (indices into `frames` [N, H, W, C]), oldest
    first, laid out channels-last in one pass. The same array as `stacks_to_channels(frames[gather])`
    without the [B, k, H, W, C] copy in between: an iteration's predictions move a third fewer bytes."""
    b, k = gather.shape
    h, w, c = frames.shape[1:]
    out = np.empty((b, h, w, k, c), dtype=frames.dtype)
    for j in range(k):
        out[:, :, :, j, :] = frames[gather[:, j]]
    return out.reshape(b, h, w, k * c)


class FrameSource(Protocol):
    """Frame stacks by index, channels-last for the CNNs: the imitator's replay (its own, or a learner's
    mirror of the store) and the expert's demo video."""

    def channel_stacks(self, indices: np.ndarray, stack: int) -> np.ndarray: ...


def stacks_to_channels(stacks: np.ndarray) -> np.ndarray:
    """[B, k, H, W, C] uint8 -> [B, H, W, k*C]: channels-last input for the CNNs, oldest frame first."""
    b, k, h, w, c = stacks.shape
    return np.ascontiguousarray(stacks.transpose(0, 2, 3, 1, 4).reshape(b, h, w, k * c))


class FrameStore:
    """A FIFO ring buffer of frames, each stored once, linked to the previous frame of its episode.

    Frames of several envs arrive interleaved, so an episode's frames are not contiguous here:
    each frame keeps the global index of the frame before it in its episode (itself at the start),
    and a stack follows those links back. Indices are global (they keep growing); a frame is
    readable while it is among the newest `capacity` frames, and a link into frames already
    overwritten repeats the oldest frame still held (which only touches the oldest stacks).
    """

    def __init__(self, capacity: int, frame_shape: tuple[int, int, int]):
        self.capacity = int(capacity)
        self.frame_shape = tuple(frame_shape)
        # Filled, not only reserved: a ring that grew page by page as it filled would look like a leak
        # to anyone watching the process's memory over its first capacity's worth of frames.
        self._frames = np.full((self.capacity, *self.frame_shape), 0, dtype=np.uint8)
        self._previous = np.zeros(self.capacity, dtype=np.int64)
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

    def add(self, frame: np.ndarray, previous: int | None = None) -> int:
        """Store one frame; `previous` is the global index of the frame before it in its episode
        (None: this frame starts an episode)."""
        idx = self._next
        if previous is not None and not (0 <= previous < idx):
            raise IndexError(f"previous frame {previous} must be an earlier frame than {idx}")
        slot = idx % self.capacity
        self._frames[slot] = frame
        self._previous[slot] = idx if previous is None else previous
        self._next += 1
        return idx

    def frames(self, indices: np.ndarray) -> np.ndarray:
        """Single frames at global indices, [B, H, W, C]."""
        indices = np.asarray(indices, dtype=np.int64)
        self._check(indices)
        return self._frames[indices % self.capacity]

    def stack_indices(self, indices: np.ndarray, stack: int) -> np.ndarray:
        """Global indices of the frames of each stack, oldest first, [B, stack]."""
        indices = np.asarray(indices, dtype=np.int64)
        self._check(indices)
        columns = [indices]
        current = indices
        for _ in range(stack - 1):
            earlier = self._previous[current % self.capacity]
            current = np.where(earlier < self.oldest, current, earlier)
            columns.append(current)
        return np.stack(columns[::-1], axis=1)

    def stacks(self, indices: np.ndarray, stack: int) -> np.ndarray:
        """Frame stacks ending at the global indices, [B, stack, H, W, C], oldest frame first."""
        return self._frames[self.stack_indices(indices, stack) % self.capacity]

    def channel_stacks(self, indices: np.ndarray, stack: int) -> np.ndarray:
        """The same stacks as CNN input, [B, H, W, stack*C] (`gather_channels`)."""
        return gather_channels(self._frames, self.stack_indices(indices, stack) % self.capacity)

    def _check(self, indices: np.ndarray) -> None:
        if indices.size and (indices.min() < self.oldest or indices.max() > self.newest):
            raise IndexError(
                f"frame indices [{indices.min()}, {indices.max()}] outside the held range "
                f"[{self.oldest}, {self.newest}]"
            )
