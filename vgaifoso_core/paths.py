"""Where shipped experts and cached data live, and safe joining of user-given names under a folder."""

from __future__ import annotations

import contextlib
import fcntl
import os
import re
from collections.abc import Callable, Iterator
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parent.parent


def experts_dir() -> Path:
    """Shipped experts: `experts/<ENV>/` of the checkout, or $VGAIFOSO_EXPERTS."""
    return Path(os.environ.get("VGAIFOSO_EXPERTS", REPO_ROOT / "experts"))


def cache_dir() -> Path:
    """Recorded default demos and measured random returns: $VGAIFOSO_CACHE or ~/.cache/vgaifoso."""
    path = Path(os.environ.get("VGAIFOSO_CACHE", Path.home() / ".cache" / "vgaifoso"))
    path.mkdir(parents=True, exist_ok=True)
    return path


@contextlib.contextmanager
def cache_entry_lock(entry: Path, log: Callable[[str], None] | None = None) -> Iterator[None]:
    """Hold an exclusive flock on `.<name>.lock` beside the cache file `entry` for the block.

    Processes that fill one cache entry at once (two `train`s started together on a fresh cache) take
    turns: the first makes it, the others wait, then find it made. Without it the second recording of
    the default demos failed on the first's file. The kernel drops the lock when its holder dies, so a
    killed recording blocks nobody; the lock file is left in place (it is empty, and reused).
    """
    entry.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(entry.with_name(f".{entry.name}.lock"), os.O_RDWR | os.O_CREAT, 0o666)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            if log is not None:
                log(f"waiting for another process that is making {entry}")
            fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)


_SAFE_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,127}")


def safe_name(name: str, what: str = "name") -> str:
    """A single path component made of [A-Za-z0-9._-], so it cannot escape the folder it is joined to.

    fullmatch, not match: `$` also matches before a trailing newline, which would let "x\n" through.
    """
    if not isinstance(name, str) or not _SAFE_NAME.fullmatch(name) or ".." in name:
        raise ValueError(f"{what} {name!r} is not allowed: use 1 to 128 letters, digits, '.', '_' or '-', starting "
                         "with a letter or digit (no '/', no '..')")
    return name
