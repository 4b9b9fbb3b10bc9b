"""Threads per phase, and the CNN input conversion they feed: hand-computed answers."""

from __future__ import annotations

import os

import numpy as np
import torch

from vgaifoso_core.config import CPUS_ENV
from vgaifoso_core.networks import FrameInputBuffer, frames_to_tensor
from vgaifoso_core.seeding import learner_threads, torch_threads


def test_learner_threads_take_the_idle_cores_only_when_the_rollouts_wait(monkeypatch):
    monkeypatch.delenv(CPUS_ENV, raising=False)
    assert learner_threads(3, overlapped=True) == 3  # a set value is kept
    assert learner_threads(0, overlapped=True) == 1  # the workers keep every core busy
    assert learner_threads(0, overlapped=False) == len(os.sched_getaffinity(0))
    monkeypatch.setenv(CPUS_ENV, "1")  # a sweep's run with one CPU of the machine
    assert learner_threads(0, overlapped=False) == 1
    monkeypatch.setenv(CPUS_ENV, "not a number")
    assert learner_threads(0, overlapped=False) == len(os.sched_getaffinity(0))


def test_torch_threads_restores_the_process_count():
    before = torch.get_num_threads()
    with torch_threads(before + 1):
        assert torch.get_num_threads() == before + 1
    assert torch.get_num_threads() == before


def test_frames_to_tensor_is_the_channels_last_view_of_the_scaled_frames():
    frames = np.arange(2 * 3 * 4 * 6, dtype=np.int64).reshape(2, 3, 4, 6).astype(np.uint8)
    x = frames_to_tensor(frames, torch.device("cpu"))
    assert x.shape == (2, 6, 3, 4) and x.dtype == torch.float32
    assert x.is_contiguous(memory_format=torch.channels_last)
    # pixel (b, h, w, c) of the frames is element (b, c, h, w), divided by 255
    assert x[1, 5, 2, 3].item() == np.float32(frames[1, 2, 3, 5]) / np.float32(255.0)
    reference = torch.from_numpy(frames).permute(0, 3, 1, 2).float().div_(255.0)
    assert torch.equal(x, reference)
    readonly = frames.copy()
    readonly.setflags(write=False)  # Ray's object store hands arrays over read-only
    assert torch.equal(frames_to_tensor(readonly, torch.device("cpu")), reference)


def test_frame_input_buffer_gives_frames_to_tensor_in_one_reused_buffer():
    rng = np.random.default_rng(0)
    to_input = FrameInputBuffer(torch.device("cpu"))
    big = rng.integers(0, 256, (5, 4, 4, 9), dtype=np.uint8)
    small = rng.integers(0, 256, (3, 4, 4, 9), dtype=np.uint8)
    first = to_input(big)
    assert torch.equal(first, frames_to_tensor(big, torch.device("cpu")))
    pointer = first.data_ptr()
    second = to_input(small)  # fits: the same memory, no new allocation
    assert second.data_ptr() == pointer and torch.equal(second, frames_to_tensor(small, torch.device("cpu")))
    assert second.is_contiguous(memory_format=torch.channels_last)
    other = to_input(rng.integers(0, 256, (2, 8, 8, 9), dtype=np.uint8))  # another frame size: a new buffer
    assert other.shape == (2, 9, 8, 8)
