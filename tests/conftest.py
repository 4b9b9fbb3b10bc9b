"""Shared fixtures: a private cache folder, and small real demo recordings of the shipped expert."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch


@pytest.fixture(scope="session", autouse=True)
def private_cache(tmp_path_factory) -> Path:
    """Random returns and default demos go to a fresh folder, never the user's cache."""
    path = tmp_path_factory.mktemp("vgaifoso-cache")
    os.environ["VGAIFOSO_CACHE"] = str(path)
    return path


@pytest.fixture(scope="session")
def ip_demos(tmp_path_factory) -> Path:
    """Three rendered demos of the shipped InvertedPendulum-v5 expert, 64x64, with the states file."""
    from vgaifoso_core.config import EnvConfig
    from vgaifoso_core.demos import save_demos
    from vgaifoso_demonstrators.experts import load_expert, record_demos

    expert = load_expert("InvertedPendulum-v5")
    video, states = record_demos(expert.act, EnvConfig(), episodes=3, seed=11)
    path = tmp_path_factory.mktemp("demos") / "ip.npz"
    save_demos(path, video, states)
    return path


def tiny_config(algo: str, **changes):
    """A run of a few small iterations: 2 envs x 128 steps, light observer and discriminator work."""
    from vgaifoso_core.config import from_dict

    table = {
        "algo": algo, "seed": 3, "total_steps": 512, "num_demos": 3, "eval_episodes": 1, "final_eval_episodes": 2,
        "checkpoint_every": 1,
        "env": {"num_envs": 2},
        "ppo": {"rollout_steps": 128, "minibatches": 4, "epochs": 2},
        "observer": {"minibatches_per_epoch": 2, "batch_size": 32, "expert_transitions_per_iteration": 256,
                     "analysis_frames": 64},
        "discriminator": {"batch_size": 64, "epochs": 1},
        "tcn": {"pretrain_updates": 3, "batch_size": 8},
    }
    cfg = from_dict(table)
    return replace(cfg, **changes) if changes else cfg


def expert_states_for(algo: str, demos: Path, video, *, even_unread: bool = False):
    """The expert's states as `vgaifoso train` loads them for `algo` (None where the registry says it
    reads none); with `even_unread`, states for every algorithm (for the analysis where it names no
    purpose), to prove that those which must not learn from them ignore them."""
    from vgaifoso_core.algorithms import algorithm
    from vgaifoso_core.demos import StatesPurpose, load_expert_states

    purpose = algorithm(algo).reads_expert_states(True)
    if purpose is None and even_unread:
        purpose = StatesPurpose.OBSERVER_ANALYSIS
    return None if purpose is None else load_expert_states(demos, video, purpose)


def assert_same_tree(a, b, path: str = "tree") -> None:
    """Nested checkpoint trees equal leaf by leaf: tensors and arrays exactly, the rest by ==."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys(), path
        for k in a:
            assert_same_tree(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            assert_same_tree(x, y, f"{path}[{i}]")
    elif isinstance(a, torch.Tensor):
        assert torch.equal(a, b), path
    elif isinstance(a, np.ndarray):
        assert np.array_equal(a, b), path
    else:
        assert a == b, path


def heavy_libraries_loaded_by(module: str, libraries: set[str]) -> list[str]:
    """Which of `libraries` a fresh interpreter has loaded after `import module`: for modules that must
    stay light (an exporter, the command line's refusals), where a stray top-level import costs seconds."""
    code = f"import sys, {module}; print(','.join(sorted({sorted(libraries)!r} & sys.modules.keys())))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         cwd=Path(__file__).resolve().parent.parent).stdout
    return [name for name in out.strip().split(",") if name]


_HOLDER = """
import importlib, sys
from pathlib import Path
module, name = sys.argv[1].split(":")
with getattr(importlib.import_module(module), name)(Path(sys.argv[2])):
    print("held", flush=True)
    sys.stdin.readline()
"""


class LockHolder:
    """A real second process that holds a lock (`module:function`, a context manager taking a path)
    until it is told to go or is SIGKILLed: the kernel, not our code, must then let go."""

    def __init__(self, lock: str, path: Path):
        self.proc = subprocess.Popen([sys.executable, "-c", _HOLDER, lock, str(path)], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, text=True, cwd=Path(__file__).resolve().parents[1])
        assert self.proc.stdout.readline().strip() == "held"

    @property
    def pid(self) -> int:
        return self.proc.pid

    def release(self) -> None:
        self.proc.stdin.write("go\n")
        self.proc.stdin.flush()
        assert self.proc.wait(timeout=30) == 0

    def kill(self) -> None:
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(timeout=30)
