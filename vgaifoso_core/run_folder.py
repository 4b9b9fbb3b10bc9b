"""The run folder: one owner for its file names, its run.json, its status and its metrics rows.

A run folder is what `vgaifoso train` writes and everything else reads: the trainer (checkpoints,
metrics, summary), sweeps (what to skip, resume or start), reports and their archives, the scripts.
Each of them names the folder's files through `RunFolder`, so a name or a format changes here alone.

Light (no torch) so that sweep planning and reports can read it.
"""

from __future__ import annotations

import enum
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from . import strict_json
from .strict_json import row_with_nan

CHECKPOINT_FILE = "checkpoint.pt"
"""Everything a resume needs: the config, every role's state, the counters."""
POLICY_FILE = "policy.pt"
"""The policy alone (small), for evaluation and videos."""
METRICS_FILE = "metrics.jsonl"
"""One JSON row per iteration (keys: vgaifoso_core.metric_schema)."""
CONFIG_FILE = "config.toml"
"""The run's whole config, every key written out."""
SUMMARY_FILE = "summary.json"
"""Written once the run has ended: the run is complete."""
RUN_FILE = "run.json"
"""What a resume needs besides the checkpoint: where the demos are, which engine ran it, their frames' hash."""
LOG_FILE = "train.log"
"""A sweep's run's output."""
SWEEP_CONFIG_FILE = "sweep_config.toml"
"""The config a sweep wrote for the run it starts."""
ENGINES = ("serial", "ray")
"""The engines `vgaifoso train` runs on and records in run.json: one process, or Ray actors."""


def replace_text(path: Path, text: str) -> None:
    """Write `text` whole beside `path` and swap it in (os.replace), so that a reader, or a process
    killed on the way, finds the old file or the new one, never half of either."""
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


class RunStatus(str, enum.Enum):
    """What a run folder's files say about it."""

    # summary.json exists: complete.
    COMPLETE = "complete"
    # checkpoint.pt without summary.json: resumable with `vgaifoso train --resume`.
    INTERRUPTED = "interrupted"
    # metrics.jsonl without a checkpoint (killed before its first one): a sweep moves its metrics aside
    # (metrics.jsonl.aborted-N, never deleted) and starts it over.
    PARTIAL = "partial"
    # Nothing there yet.
    NEW = "new"
    # A live process holds the folder's lock (a sweep's plan says so; the files alone cannot).
    RUNNING = "running"


@dataclass(frozen=True)
class RunFolder:
    """One run's folder."""

    path: Path

    def __post_init__(self) -> None:
        object.__setattr__(self, "path", Path(self.path))

    @property
    def checkpoint(self) -> Path:
        return self.path / CHECKPOINT_FILE

    @property
    def policy(self) -> Path:
        return self.path / POLICY_FILE

    @property
    def metrics(self) -> Path:
        return self.path / METRICS_FILE

    @property
    def config(self) -> Path:
        return self.path / CONFIG_FILE

    @property
    def summary(self) -> Path:
        return self.path / SUMMARY_FILE

    @property
    def run_file(self) -> Path:
        return self.path / RUN_FILE

    @property
    def log(self) -> Path:
        return self.path / LOG_FILE

    def status(self) -> RunStatus:
        """What the files say (whether a process holds the folder is the lock's to tell)."""
        if self.summary.is_file():
            return RunStatus.COMPLETE
        if self.checkpoint.is_file():
            return RunStatus.INTERRUPTED
        if self.metrics.is_file() and self.metrics.stat().st_size > 0:
            return RunStatus.PARTIAL
        return RunStatus.NEW

    def run_info(self) -> dict[str, Any] | None:
        """run.json, or None where the folder has none."""
        return json.loads(self.run_file.read_text()) if self.run_file.is_file() else None

    def engine(self) -> str | None:
        """The engine (one of ENGINES) `vgaifoso train` recorded; None without run.json."""
        info = self.run_info()
        return None if info is None else info.get("engine")

    def demos(self) -> Path | None:
        """The demo file `vgaifoso train` recorded the run was trained on; None without run.json."""
        info = self.run_info()
        return None if info is None else Path(info["demos"])

    def write_run_info(self, demos: Path, engine: str, demos_frames_sha256: str) -> None:
        """Create the folder and its run.json: the start of a new run."""
        self.path.mkdir(parents=True, exist_ok=True)
        self.run_file.write_text(json.dumps({"demos": str(Path(demos).resolve()), "engine": engine,
                                             "demos_frames_sha256": demos_frames_sha256}) + "\n")

    def holds_run(self) -> bool:
        """Whether a run has checkpointed here: a new run must not start over it."""
        return self.checkpoint.exists()

    def metrics_rows(self) -> list[dict[str, Any]]:
        """The metrics rows, oldest first, their nulls read back as nan; none where there is no file.
        A half-written last line (a run still writing it, or killed while it did) is left out; a bad
        line before it is an error, since it would be a row lost from the middle of the curve."""
        return [row_with_nan(row) for _line, row in self._metric_lines()]

    def _metric_lines(self) -> list[tuple[str, dict[str, Any]]]:
        """(line, parsed row) of each complete metrics line; see `metrics_rows`."""
        if not self.metrics.is_file():
            return []
        lines = [line for line in self.metrics.read_text().splitlines() if line.strip()]
        parsed = []
        for n, line in enumerate(lines, 1):
            try:
                parsed.append((line, json.loads(line)))
            except json.JSONDecodeError:
                if n == len(lines):
                    break
                raise ValueError(f"{self.metrics}: line {n} is not a JSON row") from None
        return parsed

    def keep_metrics_through(self, iteration: int) -> None:
        """Drop the metrics rows after `iteration` (those a run killed after its last checkpoint logged),
        swapping the file in whole: a process killed here leaves the old rows, cut the same way next time."""
        if self.metrics.is_file():
            kept = [line for line, row in self._metric_lines() if row["iteration"] <= iteration]
            replace_text(self.metrics, "".join(line + "\n" for line in kept))

    def write_summary(self, summary: dict[str, Any]) -> None:
        """summary.json, the mark of a finished run (a sweep's plan and a report read it), swapped in whole."""
        replace_text(self.summary, strict_json.dumps(summary, indent=2) + "\n")

    def read_summary(self) -> dict[str, Any] | None:
        """summary.json with its nulls read back as nan, or None while the run has not ended."""
        return row_with_nan(json.loads(self.summary.read_text())) if self.summary.is_file() else None

    def move_aside_partial(self) -> Path:
        """Rename a partial run's metrics.jsonl to metrics.jsonl.aborted-N (the first free N); the new path."""
        n = 1
        while (self.path / f"{METRICS_FILE}.aborted-{n}").exists():
            n += 1
        target = self.path / f"{METRICS_FILE}.aborted-{n}"
        self.metrics.rename(target)
        return target
