"""The run folder's lock: one writer at a time, released by the kernel when its holder dies, and
taking it writes nothing into the folder."""

from __future__ import annotations

import os

import pytest

from vgaifoso_experiments.run_lock import RunBusyError, busy_pid, hold_run_lock

from conftest import LockHolder


def test_a_held_folder_refuses_a_second_holder_and_is_free_after(tmp_path):
    run = tmp_path / "run"
    assert busy_pid(run) is None and not run.exists()  # checking does not make the folder
    with hold_run_lock(run):
        assert busy_pid(run) == os.getpid()
        (run / "metrics.jsonl").write_text("{}\n")
        stat = run.stat()
        with pytest.raises(RunBusyError, match=f"being trained by another process \\(pid {os.getpid()}\\)"):
            with hold_run_lock(run):
                pass
        assert run.stat().st_mtime_ns == stat.st_mtime_ns and os.listdir(run) == ["metrics.jsonl"]
    assert busy_pid(run) is None and os.listdir(run) == ["metrics.jsonl"]  # a folder with files stays
    with hold_run_lock(tmp_path / "new" / "failed"):
        pass
    assert os.listdir(tmp_path) == ["run"]  # the folders this lock made and nothing was written to go


def test_a_sigkilled_holder_leaves_the_folder_free_at_once(tmp_path):
    run = tmp_path / "run"
    holder = LockHolder("vgaifoso_experiments.run_lock:hold_run_lock", run)
    try:
        assert busy_pid(run) == holder.pid
        with pytest.raises(RunBusyError, match=f"pid {holder.pid}"):
            with hold_run_lock(run):
                pass
    finally:
        holder.kill()
    assert busy_pid(run) is None  # nothing to clear
    with hold_run_lock(run):
        assert busy_pid(run) == os.getpid()
