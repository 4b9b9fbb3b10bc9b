"""The run folder's owner: its file names, run.json, status, and the rows and summary as written."""

from __future__ import annotations

import json
import math

import pytest

from vgaifoso_core.run_folder import RunFolder, RunStatus


def test_run_folder_owns_the_files_and_reads_them(tmp_path):
    """RunFolder: a new folder, its run.json, its metrics rows and its summary, as the trainer writes them."""
    folder = RunFolder(tmp_path / "run")
    assert folder.status() is RunStatus.NEW and folder.run_info() is None and folder.engine() is None
    assert folder.demos() is None
    assert folder.metrics_rows() == [] and folder.read_summary() is None
    folder.write_run_info(tmp_path / "demos.npz", "ray", "abc")
    assert folder.run_info() == {"demos": str((tmp_path / "demos.npz").resolve()), "engine": "ray",
                                 "demos_frames_sha256": "abc"}
    assert folder.engine() == "ray" and folder.demos() == (tmp_path / "demos.npz").resolve()
    folder.metrics.write_text('{"iteration": 1}\n\n{"iteration": 2}\n')
    assert folder.status() is RunStatus.PARTIAL and [r["iteration"] for r in folder.metrics_rows()] == [1, 2]
    assert not folder.holds_run()  # no checkpoint yet: a new run may start here
    folder.checkpoint.write_bytes(b"x")
    assert folder.status() is RunStatus.INTERRUPTED
    assert folder.holds_run()
    folder.summary.write_text('{"env_steps": 512}')
    assert folder.status() is RunStatus.COMPLETE and folder.read_summary() == {"env_steps": 512}


def test_run_folder_reads_rows_as_written_and_cuts_them_whole(tmp_path):
    """Rows come back with their nulls as nan; a half-written last line (a run writing it) is left
    out, a bad line in the middle is an error; rows after a checkpoint are cut; the summary round-trips."""
    folder = RunFolder(tmp_path)
    folder.metrics.write_text('{"iteration": 1, "loss": null}\n{"iteration": 2, "loss": 0.5}\n{"iteration": 3, "lo')
    rows = folder.metrics_rows()
    assert [r["iteration"] for r in rows] == [1, 2] and math.isnan(rows[0]["loss"]) and rows[1]["loss"] == 0.5
    folder.keep_metrics_through(1)
    assert folder.metrics.read_text() == '{"iteration": 1, "loss": null}\n'
    folder.metrics.write_text('{"iteration": 1}\nnot json\n{"iteration": 3}\n')
    with pytest.raises(ValueError, match="line 2 is not a JSON row"):
        folder.metrics_rows()
    folder.write_summary({"normalized_return": math.nan, "env_steps": 512})
    assert json.loads(folder.summary.read_text()) == {"normalized_return": None, "env_steps": 512}
    back = folder.read_summary()
    assert math.isnan(back["normalized_return"]) and back["env_steps"] == 512
    assert sorted(p.name for p in tmp_path.iterdir()) == ["metrics.jsonl", "summary.json"]  # no temp file left
