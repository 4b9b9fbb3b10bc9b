"""One writer per run folder: `vgaifoso train` holds `RUN_DIR/.train.lock` while it writes there.

Two processes training into one folder (a `--resume` of a run that is still training, a sweep that
finds a hand-started run's checkpoint and resumes it) would interleave metrics rows and overwrite
each other's checkpoints. The lock is an flock, so the kernel drops it when its process dies, also
by SIGKILL: a killed run is resumable at once, with no stale lock to clear.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
from collections.abc import Iterator
from pathlib import Path

LOCK_FILE = ".train.lock"


class RunBusyError(ValueError):
    """The run folder is being written by another live process."""


def _pid_in(fd: int) -> str:
    os.lseek(fd, 0, os.SEEK_SET)
    return os.read(fd, 32).decode(errors="replace").strip() or "?"


def busy_pid(run_dir: Path) -> str | None:
    """The pid of the process holding the folder's lock, None if none does (the folder is not touched)."""
    try:
        fd = os.open(Path(run_dir) / LOCK_FILE, os.O_RDONLY)
    except FileNotFoundError:
        return None
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except BlockingIOError:
        return _pid_in(fd)
    finally:
        os.close(fd)  # also releases the shared lock if it was taken
    return None


def busy_message(run_dir: Path, pid: str) -> str:
    return (f"{run_dir} is being trained by another process (pid {pid}); wait for it to end, or stop it and "
            "--resume the run")


@contextlib.contextmanager
def hold_run_lock(run_dir: Path) -> Iterator[None]:
    """Hold the folder's lock for the block (made if missing, and removed again if it is left empty);
    RunBusyError at once if another process holds it."""
    run_dir = Path(run_dir)
    made = not run_dir.exists()
    run_dir.mkdir(parents=True, exist_ok=True)
    path = run_dir / LOCK_FILE
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            pid = _pid_in(fd)
            os.close(fd)
            raise RunBusyError(busy_message(run_dir, pid)) from None
        try:
            if os.stat(path).st_ino == os.fstat(fd).st_ino:
                break
        except FileNotFoundError:
            pass
        os.close(fd)  # the last holder removed the file between our open and our lock: take the new one
    os.ftruncate(fd, 0)
    os.write(fd, f"{os.getpid()}\n".encode())
    try:
        yield
    finally:
        path.unlink(missing_ok=True)  # while held: one who opened it just before sees another inode, retries
        os.close(fd)
        if made:
            with contextlib.suppress(OSError):
                run_dir.rmdir()  # only if empty: a run that failed before writing anything leaves no folder
