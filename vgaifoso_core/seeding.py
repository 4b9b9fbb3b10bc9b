"""Seeds and threads, set once per process."""

from __future__ import annotations

import contextlib
import os
import random
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import torch

from .config import CPUS_ENV


@dataclass(frozen=True)
class RoleSeeds:
    """One seed per role of a run. Both engines seed each role from these, each role owning its
    generators, so that one process and Ray (with one worker) draw the same numbers in the same
    order and give the same losses."""

    rollout: int
    policy: int
    reward: int
    observer: int

    @classmethod
    def of(cls, seed: int) -> "RoleSeeds":
        return cls(rollout=seed, policy=seed, reward=seed + 7, observer=seed + 11)

    def worker(self, worker_id: int) -> int:
        """Rollout worker `worker_id`'s seed (its envs take this plus their index)."""
        return self.rollout + 1000 * worker_id


def seed_everything(seed: int, torch_threads: int = 1) -> None:
    """Seed Python, numpy and torch, and set the process's torch threads: one by default, since the small
    MLPs (acting, D, PPO) only lose by a second thread; the observer's CNN takes more where cores are idle
    (`learner_threads`, applied around its work with `torch_threads`)."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)
    torch.set_num_threads(torch_threads)


def learner_threads(cfg_threads: int, overlapped: bool) -> int:
    """Torch threads for a learner: `cfg_threads` when set; else one when learning overlaps collection
    (the rollouts keep every core busy), and every core the run has when the rollouts wait for it
    (`CPUS_ENV`, else the process's CPUs): training the observer's CNN on both cores of a 2-core machine
    ran 1.6x, and its inference 2x, the rate on one. Threads beyond the free cores cost far more than
    they give (OpenMP's threads wait on each other), hence the sweep's share."""
    if cfg_threads > 0:
        return cfg_threads
    if overlapped:
        return 1
    if os.environ.get(CPUS_ENV, "").isdigit():
        return max(1, int(os.environ[CPUS_ENV]))
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1)


@contextlib.contextmanager
def torch_threads(n: int) -> Iterator[None]:
    """Run the block with `n` torch threads, then restore the process's count (a global setting)."""
    before = torch.get_num_threads()
    if n == before:
        yield
        return
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise ValueError("device 'cuda' was asked for but no CUDA device is present; use device = \"auto\" or \"cpu\"")
    return torch.device(name)
