"""Frames stored once; stacks rebuilt with padding at episode start and never across episodes."""

import numpy as np
import pytest

from vgaifoso_core.frames import FrameStore, gather_channels, stack_indices, stacks_to_channels
from vgaifoso_core.replay import PairedReplay


def frame(v):
    return np.full((4, 4, 3), v, dtype=np.uint8)


def test_stack_indices_pad_at_episode_start():
    idx = stack_indices(np.array([10, 11, 12, 13]), np.array([10, 10, 10, 10]), 3)
    assert idx.tolist() == [[10, 10, 10], [10, 10, 11], [10, 11, 12], [11, 12, 13]]


def test_store_rebuilds_stacks_within_episodes():
    store = FrameStore(100, (4, 4, 3))
    a0 = store.add(frame(1))
    store.add(frame(2), previous=a0)
    b0 = store.add(frame(3))  # a new episode starts
    store.add(frame(4), previous=b0)
    stacks = store.stacks(np.array([1, 2, 3]), 3)
    assert stacks[:, :, 0, 0, 0].tolist() == [[1, 1, 2], [3, 3, 3], [3, 3, 4]]


def test_interleaved_envs_never_mix_their_frames():
    """Two envs writing in turn: each stack holds only its own env's frames, in order."""
    store = FrameStore(100, (4, 4, 3))
    last = {"a": None, "b": None}
    for t in range(4):
        for env, base in (("a", 10), ("b", 20)):
            last[env] = store.add(frame(base + t), previous=last[env])
    stacks = store.stacks(np.array([last["a"], last["b"]]), 3)
    assert stacks[:, :, 0, 0, 0].tolist() == [[11, 12, 13], [21, 22, 23]]
    first = store.stacks(np.array([0, 1]), 3)  # each env's first frame, padded with itself
    assert first[:, :, 0, 0, 0].tolist() == [[10, 10, 10], [20, 20, 20]]


def test_ring_buffer_overwrites_oldest_and_refuses_evicted_indices():
    store = FrameStore(3, (4, 4, 3))
    prev = store.add(frame(0))
    for v in range(1, 5):
        prev = store.add(frame(v), previous=prev)
    assert len(store) == 3 and store.oldest == 2 and store.newest == 4
    # frames 0 and 1 are gone: stacks reaching back to them repeat the oldest frame held
    assert store.stacks(np.array([2, 4]), 3)[:, :, 0, 0, 0].tolist() == [[2, 2, 2], [2, 3, 4]]
    with pytest.raises(IndexError):
        store.frames(np.array([1]))
    with pytest.raises(IndexError):
        store.add(frame(9), previous=99)


def test_stacks_to_channels_orders_oldest_first():
    s = np.stack([frame(1), frame(2), frame(3)])[None]  # [1, 3, 4, 4, 3]
    ch = stacks_to_channels(s)
    assert ch.shape == (1, 4, 4, 9)
    assert ch[0, 0, 0].tolist() == [1, 1, 1, 2, 2, 2, 3, 3, 3]


def test_channel_stacks_are_the_stacks_laid_out_for_the_cnn():
    """One pass into the channels-last layout gives exactly stacks_to_channels of the stacks."""
    store = FrameStore(100, (4, 4, 3))
    a0 = store.add(frame(1))
    a1 = store.add(frame(2), previous=a0)
    store.add(frame(7))  # another episode between them
    store.add(frame(3), previous=a1)
    got = store.channel_stacks(np.array([3, 0]), 3)
    assert got.shape == (2, 4, 4, 9)
    assert got[:, 0, 0].tolist() == [[1, 1, 1, 2, 2, 2, 3, 3, 3], [1, 1, 1, 1, 1, 1, 1, 1, 1]]
    np.testing.assert_array_equal(got, stacks_to_channels(store.stacks(np.array([3, 0]), 3)))
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (20, 4, 4, 3), dtype=np.uint8)
    gather = rng.integers(0, 20, (6, 4))
    np.testing.assert_array_equal(gather_channels(frames, gather), stacks_to_channels(frames[gather]))


def test_paired_replay_keeps_states_beside_frames():
    replay = PairedReplay(10, (4, 4, 3), state_dim=2)
    i = replay.add(frame(7), np.array([1.0, 2.0]))
    j = replay.add(frame(8), np.array([3.0, 4.0]), previous=i)
    assert replay.states(np.array([j, i])).tolist() == [[3.0, 4.0], [1.0, 2.0]]
    rng = np.random.default_rng(0)
    assert set(replay.sample_indices(50, rng).tolist()) == {i, j}


def test_frames_handed_over_read_only_become_tensors_without_aliasing_them():
    """Ray hands arrays over read-only. numpy_to_tensor copies those (a tensor sharing them could be written,
    which torch warns is undefined) and shares writable ones; frames_to_tensor reads them in place, into a
    new float tensor, without that warning."""
    import warnings

    import torch

    from vgaifoso_core.networks import frames_to_tensor, numpy_to_tensor

    frames = np.arange(2 * 4 * 4 * 3, dtype=np.uint8).reshape(2, 4, 4, 3)
    frames.flags.writeable = False
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # torch's "not writable" warning would fail here
        x = frames_to_tensor(frames, torch.device("cpu"))
        held = numpy_to_tensor(frames)
    assert x.shape == (2, 3, 4, 4) and float(x[1, 2, 3, 3]) == pytest.approx(frames[1, 3, 3, 2] / 255.0)
    held[0, 0, 0, 0] = 200
    assert frames[0, 0, 0, 0] == 0  # a copy: the read-only source is untouched
    writable = np.zeros(3, np.float32)
    numpy_to_tensor(writable)[1] = 5.0
    assert writable.tolist() == [0.0, 5.0, 0.0]  # shared, as torch.as_tensor does


def test_replay_capacities_hold_an_iteration_and_every_one_in_flight():
    """By hand, for 2 envs x 128 steps (256 per iteration): an iteration adds at most 2 x 256 frames (a
    step's and a reset's) + 2 x 2 (each env's first frame and the older one its stack reaches); the FIFO
    never holds less, the store two iterations under the overlapped schedule."""
    from dataclasses import replace

    from conftest import tiny_config
    from vgaifoso_core.replay import frames_per_iteration, observer_fifo_capacity, store_capacity

    cfg = tiny_config("vgaifo-so")
    small = replace(cfg, observer=replace(cfg.observer, fifo_capacity=100))
    assert cfg.batch_steps == 256 and frames_per_iteration(cfg) == 516
    assert observer_fifo_capacity(cfg) == cfg.observer.fifo_capacity == 50_000 == store_capacity(cfg)
    assert observer_fifo_capacity(small) == 516 == store_capacity(small)
    assert store_capacity(replace(small, schedule="overlap")) == 1032
