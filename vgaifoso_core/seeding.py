"""Seeds and threads, set once per process."""

from __future__ import annotations

import random
from dataclasses import dataclass

import numpy as np
import torch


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
    """Seed Python, numpy and torch; one torch thread per process by default, since on small CPUs
    parallelism across processes beats threads inside one (DESIGN.md section 3)."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)
    torch.set_num_threads(torch_threads)


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise ValueError("device 'cuda' was asked for but no CUDA device is present; use device = \"auto\" or \"cpu\"")
    return torch.device(name)
