"""The run folder's lock: one writer at a time, released by the kernel when its holder dies, and
taking it writes nothing into the folder."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from vgaifoso_core.run_lock import RunBusyError, busy_pid, hold_run_lock

HOLD = "import sys, time; from vgaifoso_core.run_lock import hold_run_lock\n" \
       "with hold_run_lock(sys.argv[1]):\n    print('held', flush=True); time.sleep(600)\n"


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
    holder = subprocess.Popen([sys.executable, "-c", HOLD, str(run)], stdout=subprocess.PIPE, text=True,
                              cwd=Path(__file__).resolve().parents[1])
    try:
        assert holder.stdout.readline().strip() == "held"
        assert busy_pid(run) == holder.pid
        with pytest.raises(RunBusyError, match=f"pid {holder.pid}"):
            with hold_run_lock(run):
                pass
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()
    assert busy_pid(run) is None  # nothing to clear
    with hold_run_lock(run):
        assert busy_pid(run) == os.getpid()
