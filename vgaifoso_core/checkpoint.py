"""Atomic, pickle-free checkpoints.

A checkpoint is a nested dict of tensors, numbers, strings and lists. Numpy arrays are stored as
tensors and come back as numpy, so `torch.load(weights_only=True)` can read every file: nothing in
a checkpoint can execute code when loaded.
"""

from __future__ import annotations

import os
import re
import tempfile
import warnings
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .inputs import is_pickle_stream

if TYPE_CHECKING:
    import torch
# torch itself is imported where a file is written or read: the command line imports this module for
# CheckpointError, and its refusals of bad input should not wait seconds for torch.

_NDARRAY = "__ndarray__"


def _encode(tree: Any) -> Any:
    if isinstance(tree, np.ndarray):
        import torch

        return {_NDARRAY: torch.from_numpy(tree.copy(order="C"))}  # copy keeps 0-d arrays 0-d
    if isinstance(tree, np.generic):
        return tree.item()
    if isinstance(tree, dict):
        return {k: _encode(v) for k, v in tree.items()}
    if isinstance(tree, (list, tuple)):
        return [_encode(v) for v in tree]
    return tree


def _decode(tree: Any) -> Any:
    if isinstance(tree, dict):
        if set(tree) == {_NDARRAY}:
            return tree[_NDARRAY].numpy()
        return {k: _decode(v) for k, v in tree.items()}
    if isinstance(tree, list):
        return [_decode(v) for v in tree]
    return tree


class CheckpointError(ValueError):
    """A checkpoint that cannot be read; the message names the file."""


def save_checkpoint(path: str | Path, tree: dict) -> Path:
    """Write to a temp file in the same folder, fsync, then rename: a crash leaves the old file intact.
    Temp files that a writer killed mid-write left behind are removed first (one writer per path)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    for stale in path.parent.glob(f".{path.name}.*.tmp"):
        stale.unlink(missing_ok=True)
    import torch

    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(_encode(tree), f)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)  # mkstemp makes 0600; checkpoints are ordinary files
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


PICKLE_FIX = "use a file that vgaifoso wrote (tensors, numbers and strings only), not one from elsewhere"
"""What to do about a refused pickle: nothing earlier in the same folder would be any safer."""


def refused_pickle(path: Path, exc: BaseException) -> str | None:
    """What pickled content `torch.load(weights_only=True)` refused in `path` ("the global posix.system",
    "a pickle stream"), or None when the file is merely corrupt. Told apart so that a planted payload is
    reported as one, never as damage that an earlier copy would repair."""
    named = re.search(r"GLOBAL ([\w.]+)", str(exc))
    if named:
        return f"the global {named.group(1)}"
    return "a pickle stream of objects" if is_pickle_stream(path) else None  # torch.save writes a zip


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu", require: tuple[str, ...] = (),
                    fix: str = "resume from an earlier checkpoint or start a new run") -> dict:
    """The tree saved at `path`; CheckpointError if the file is missing, holds pickled objects (refused,
    never run), is unreadable, or lacks a key of `require` (a file of another kind, e.g. a policy.pt where
    a training checkpoint belongs). `fix` ends the messages of damaged files: what the caller can do."""
    import torch

    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    try:
        with warnings.catch_warnings():  # torch warns about a file's pickle protocol before refusing it
            warnings.simplefilter("ignore")
            tree = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # torch raises several types for truncated or foreign files
        what = refused_pickle(path, exc)
        if what is not None:
            raise CheckpointError(f"checkpoint {path} holds pickled objects ({what}), which could run code when "
                                  f"loaded, so it was refused and nothing in it ran: {PICKLE_FIX}") from None
        raise CheckpointError(f"checkpoint {path} is corrupt or truncated ({type(exc).__name__}); {fix}") from None
    if not isinstance(tree, dict):
        raise CheckpointError(f"checkpoint {path} does not hold a checkpoint dict; {fix}")
    missing = [key for key in require if key not in tree]
    if missing:
        raise CheckpointError(f"checkpoint {path} is not a file of the expected kind (no '{missing[0]}'); {fix}")
    return _decode(tree)
