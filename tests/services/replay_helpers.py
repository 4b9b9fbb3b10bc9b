"""Synthetic step records for the replay store tests.

Records carry their identity in their pixels (worker, episode number, t), so a stack can be checked
frame by frame, and in their state (worker, episode number, t, seq), so states can be matched to frames.
"""

from __future__ import annotations

import itertools
import socket

import numpy as np

from services.replay import StepRecord

PASSWORD = "replay-test-pw"
"""The test servers' password (tests check that it never shows in messages)."""


def free_port() -> int:
    """A loopback port nothing listens on now (never Redis's default 6379)."""
    while True:
        with socket.socket() as sock:
            sock.bind(("127.0.0.1", 0))
            port = sock.getsockname()[1]
        if port != 6379:
            return port


_run_ids = itertools.count()


def fresh_run_id() -> str:
    return f"test-{next(_run_ids)}"


def identity_frame(worker: int, episode: int, t: int, size: int = 8) -> np.ndarray:
    """A frame whose channels read (worker, episode number, t % 256)."""
    frame = np.empty((size, size, 3), dtype=np.uint8)
    frame[..., 0], frame[..., 1], frame[..., 2] = worker, episode, t % 256
    return frame


def step_record(run_id: str, worker: int, seq: int, episode: int, t: int, size: int = 8, **changes) -> StepRecord:
    """A record of worker `worker`'s episode number `episode` at step t; state = (worker, episode, t, seq)."""
    fields = dict(
        run_id=run_id, worker_id=worker, seq=seq, episode_id=f"{worker}-{episode}", t=t,
        state=np.array([worker, episode, t, seq], dtype=np.float64), frame=identity_frame(worker, episode, t, size),
        action=None if t == 0 else np.full(2, 0.5 * t, dtype=np.float32),
        log_prob=None if t == 0 else -1.25, value=None if t == 0 else 0.5,
        terminated=False, truncated=False, policy_version=seq // 10,
    )
    fields.update(changes)
    return StepRecord(**fields)


def interleaved(run_id: str, steps: int, workers: int = 3, size: int = 8, seed: int = 0) -> list[StepRecord]:
    """`steps` records of `workers` workers in round-robin order, each running episodes of random
    length 1-6 back to back, as parallel rollout workers would write them."""
    rng = np.random.default_rng(seed)
    state = [{"seq": 0, "episode": 0, "t": 0, "length": int(rng.integers(1, 7))} for _ in range(workers)]
    out = []
    for i in range(steps):
        w = i % workers
        s = state[w]
        out.append(step_record(run_id, w, s["seq"], s["episode"], s["t"], size,
                               terminated=s["t"] == s["length"] - 1))
        s["seq"] += 1
        s["t"] += 1
        if s["t"] == s["length"]:
            s.update(episode=s["episode"] + 1, t=0, length=int(rng.integers(1, 7)))
    return out


def expected_stack(held: dict[tuple[str, int], StepRecord], key: tuple[str, int], stack: int) -> np.ndarray:
    """Reference stack: frames t, t-1, ... of the key's episode while held, then the oldest held repeated."""
    episode_id, t = key
    frames = [held[key].frame]
    for older in range(t - 1, t - stack, -1):
        if older < 0 or (episode_id, older) not in held:
            break
        frames.append(held[(episode_id, older)].frame)
    frames += [frames[-1]] * (stack - len(frames))
    return np.stack(frames[::-1])
