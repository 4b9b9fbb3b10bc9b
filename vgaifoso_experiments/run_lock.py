"""One writer per run folder: `vgaifoso train` holds an flock on its run folder while it writes there.

Two processes training into one folder (a `--resume` of a run that is still training, a sweep that
finds a hand-started run's checkpoint and resumes it) would interleave metrics rows and overwrite
each other's checkpoints. The lock is an flock on the folder itself, so taking it writes nothing (a
refused command leaves the folder as it was, mtime included), and the kernel drops it when its
process dies, also by SIGKILL: a killed run is resumable at once, with no stale lock to clear.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
from collections.abc import Iterator
from pathlib import Path

_PROC_LOCKS = Path("/proc/locks")


class RunBusyError(ValueError):
    """The run folder is being written by another live process."""


def _holder_pid(fd: int) -> int | None:
    """The pid holding an flock on fd's file, from Linux's /proc/locks; None where it cannot be told."""
    st = os.fstat(fd)
    inode = f"{os.major(st.st_dev):02x}:{os.minor(st.st_dev):02x}:{st.st_ino}"
    try:
        lines = _PROC_LOCKS.read_text().splitlines()
    except OSError:
        return None
    for line in lines:  # "1: FLOCK  ADVISORY  WRITE 4242 fe:00:5497022 0 EOF"
        fields = line.split()
        if "FLOCK" in fields and "->" not in fields and inode in fields:
            pid = fields[fields.index(inode) - 1]
            return int(pid) if pid.isdigit() else None
    return None


def busy_pid(run_dir: Path) -> int | None:
    """The pid of the process that holds the folder's lock (-1 if it cannot be told), None if none does."""
    try:
        fd = os.open(run_dir, os.O_RDONLY | os.O_DIRECTORY)
    except (FileNotFoundError, NotADirectoryError):
        return None
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except BlockingIOError:
        pid = _holder_pid(fd)
        return -1 if pid is None else pid
    finally:
        os.close(fd)  # also releases the shared lock if it was taken
    return None


def busy_message(run_dir: Path, pid: int | None) -> str:
    by = "another process" + (f" (pid {pid})" if pid is not None and pid > 0 else "")
    return f"{run_dir} is being trained by {by}; wait for it to end, or stop it and --resume the run"


@contextlib.contextmanager
def hold_run_lock(run_dir: Path) -> Iterator[None]:
    """Hold the folder's lock for the block (the folder and missing parents are made, and removed again
    if left empty: a new run that fails its checks leaves nothing); RunBusyError at once if another
    process holds it."""
    run_dir = Path(run_dir)
    made = [folder for folder in (run_dir, *run_dir.parents) if not folder.exists()]  # innermost first
    run_dir.mkdir(parents=True, exist_ok=True)
    fd = os.open(run_dir, os.O_RDONLY | os.O_DIRECTORY)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise RunBusyError(busy_message(run_dir, _holder_pid(fd))) from None
        yield
    finally:
        os.close(fd)
        for folder in made:
            try:
                folder.rmdir()  # only if empty
            except OSError:
                break
