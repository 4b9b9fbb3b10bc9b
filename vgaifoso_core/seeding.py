"""Seeds and threads, set once per process."""

from __future__ import annotations

import random

import numpy as np
import torch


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
