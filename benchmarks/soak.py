"""Soak: VGAIfO-SO on Hopper-v5 with 2 Ray workers for N minutes, every process's memory sampled.

Every `--interval` seconds (30 by default) each process of the run's tree (the driver, Ray's GCS and
raylet, the rollout workers, the store and learner actors) is read from /proc/PID/smaps_rollup:
private memory (USS: Private_Clean + Private_Dirty, pages no other process maps) and shared memory
(Shared_Clean + Shared_Dirty: libraries, and the pages of Ray's object store that several processes
map). After the warm-up (`--warmup` seconds from the end of the first 2 iterations) it prints, per
process that lived through the window, its private memory's last/first ratio and two robust trends:
`typical_growth` (median of the last third against the first third) and `theil_sen_growth` (the
median slope over all pairs of samples, times the window, over the median level), then names the
worst process. Neither trend is
moved by a single transient peak, which a last/first ratio can land in.

    python benchmarks/soak.py --minutes 30                 # the issue's figure, on a quiet machine
    python benchmarks/soak.py --minutes 3 --warmup 0 --json  # a quick check; one JSON object on stdout

The demos are recorded into the temporary folder first (or give --demos). The observer's FIFO is small
(4096 records), so the replay store fills within the warm-up and evicts from then on: growth after it
is a leak, not the store filling. tests/services/test_soak.py runs a short version in the suite.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
CAPACITY = 4096
"""The observer's FIFO (records): small, so that the store is full and evicting early in a soak."""
WARM_ITERATIONS = 2
"""Iterations logged before the warm-up starts: by then every actor exists and has run its first update
(a learner's first update grows torch's allocator once)."""

CONFIG = f"""
algo = "vgaifo-so"
total_steps = 100000000
num_demos = 3
eval_every = 1000000
checkpoint_every = 5
[env]
id = "Hopper-v5"
[ppo]
rollout_steps = 256
[observer]
fifo_capacity = {CAPACITY}
minibatches_per_epoch = 8
expert_transitions_per_iteration = 256
analysis_frames = 64
"""
"""The soak run's config: endless, rarely evaluated, checkpointed every 5 iterations."""


def typical_growth(series: list[int]) -> float:
    """Relative rise of a memory series' typical level: the median of its last third against the median
    of its first third. A leak raises the whole series (its memory is never given back); a transient
    peak, or a dip while a process briefly holds less, moves a median by at most one sample, wherever
    it falls. (Seen on the observer learner under load: peaks of +200 MiB in 1 sample of 6, dips of
    -30 MiB, and a level that rose 1.7% over 60 iterations.)"""
    third = len(series) // 3
    if third < 2:
        raise ValueError(f"{len(series)} samples: too few to compare the first and last thirds")
    first, last = float(np.median(series[:third])), float(np.median(series[-third:]))
    return (last - first) / first


def theil_sen_growth(times: list[float], series: list[int]) -> float:
    """Relative rise over the window by the Theil-Sen slope: the median of the slopes between every pair
    of samples, times the window's length, over the series' median. One outlier changes only the
    slopes of its own pairs, fewer than half of them, so it cannot move the median much."""
    if len(series) < 2 or len(times) != len(series):
        raise ValueError(f"{len(series)} samples at {len(times)} times: need two or more, one time each")
    slopes = [(b - a) / (tb - ta) for (ta, a), (tb, b) in itertools.combinations(zip(times, series), 2) if tb > ta]
    return float(np.median(slopes)) * (times[-1] - times[0]) / float(np.median(series))


def descendants(root: int) -> list[int]:
    """The pids of `root`'s process tree (Ray's raylet, workers and actors started by the driver)."""
    children: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                ppid = int(re.search(r"^PPid:\s+(\d+)", (entry / "status").read_text(), re.M).group(1))
            except (OSError, AttributeError):
                continue
            children.setdefault(ppid, []).append(int(entry.name))
    out, todo = [], [root]
    while todo:
        pid = todo.pop()
        out.append(pid)
        todo += children.get(pid, [])
    return out


def command_name(pid: int) -> str:
    """The process's command line (a Ray actor retitles itself `ray::Class.method`), cut at 120 characters."""
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace").strip()[:120]
    except OSError:
        return "?"


@dataclass(frozen=True)
class Memory:
    """One process's resident memory, bytes: private (USS) and shared with other processes."""

    private: int
    shared: int


def parse_smaps_rollup(text: str) -> Memory:
    """Memory from the text of /proc/PID/smaps_rollup (its values are in kB)."""
    kb = {key: int(value) for key, value in re.findall(r"^(\w+):\s+(\d+) kB", text, re.M)}
    return Memory(private=(kb["Private_Clean"] + kb["Private_Dirty"]) * 1024,
                  shared=(kb["Shared_Clean"] + kb["Shared_Dirty"]) * 1024)


def process_memory(pid: int) -> Memory | None:
    """The process's Memory now; None if it is gone or its smaps are not ours to read."""
    try:
        return parse_smaps_rollup(Path(f"/proc/{pid}/smaps_rollup").read_text())
    except (OSError, KeyError):
        return None


@dataclass
class Series:
    """One process's samples: when (seconds from the first sample), private and shared bytes."""

    name: str
    times: list[float]
    private: list[int]
    shared: list[int]


def growth_report(series: dict[int, Series], warmup_s: float, min_private: int = 50 * 2**20) -> list[dict]:
    """Per process that was sampled before the warm-up ended and at least twice after it, with at least
    `min_private` bytes (not one of Ray's small helpers): its figures after the warm-up, worst first
    (by the robust Theil-Sen trend; `typical_growth` where there are 6 samples or more)."""
    rows = []
    for pid, s in series.items():
        after = [i for i, t in enumerate(s.times) if t >= warmup_s]
        if not after or s.times[0] >= warmup_s or len(after) < 2 or s.private[after[0]] < min_private:
            continue
        times, private = [s.times[i] for i in after], [s.private[i] for i in after]
        rows.append({
            "pid": pid, "name": s.name, "samples": len(after),
            "private_first_mib": private[0] / 2**20, "private_last_mib": private[-1] / 2**20,
            "private_peak_mib": max(private) / 2**20, "shared_last_mib": s.shared[after[-1]] / 2**20,
            "last_over_first": private[-1] / private[0],
            "theil_sen_growth": theil_sen_growth(times, private),
            "typical_growth": typical_growth(private) if len(private) >= 6 else None,
        })
    return sorted(rows, key=lambda r: -r["theil_sen_growth"])


def stop_run(proc: subprocess.Popen, timeout_s: float = 60.0) -> None:
    """End a run started in a session of its own, with its Ray processes: SIGTERM to the group, then SIGKILL."""
    os.killpg(proc.pid, signal.SIGTERM)
    try:
        proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()


def record_demos(out: Path, env: dict[str, str]) -> None:
    subprocess.run([sys.executable, "-m", "services.cli", "demos", "record", "--env", "Hopper-v5", "--episodes", "3",
                    "--out", str(out)], cwd=REPO, env=env, check=True, capture_output=True, timeout=1800)


def soak(minutes: float, interval_s: float, warmup_s: float, demos: Path | None, folder: Path) -> dict:
    """Run the soak into `folder`; returns the report (see `growth_report`) with the run's totals."""
    # The repository's own code in every process of the run (Ray's too), whatever is installed.
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), *filter(None, [os.environ.get("PYTHONPATH")])])}
    if demos is None:
        demos = folder / "hopper.npz"
        record_demos(demos, env)
    config = folder / "soak.toml"
    config.write_text(CONFIG)
    log = folder / "train.log"
    with open(log, "w") as sink:  # a file, not a pipe: nobody drains a pipe while this samples
        proc = subprocess.Popen(
            [sys.executable, "-m", "services.cli", "train", "--config", str(config), "--demos", str(demos),
             "--workers", "2", "--envs-per-worker", "2", "--metrics-port", "0", "--out", str(folder / "run")],
            cwd=REPO, env=env, stdout=sink, stderr=subprocess.STDOUT, start_new_session=True)
    series: dict[int, Series] = {}
    metrics = folder / "run" / "metrics.jsonl"
    warm_at = None  # when WARM_ITERATIONS were logged
    try:
        deadline = time.monotonic() + 600
        while "metrics on http" not in log.read_text():
            if proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"the run did not start:\n{log.read_text()[-3000:]}")
            time.sleep(0.5)
        started = time.monotonic()
        while True:
            elapsed = time.monotonic() - started
            if proc.poll() is not None:
                raise RuntimeError(f"the run ended after {elapsed:.0f} s:\n{log.read_text()[-3000:]}")
            for pid in descendants(proc.pid):
                if (memory := process_memory(pid)) is not None:
                    s = series.setdefault(pid, Series(command_name(pid), [], [], []))
                    s.name = command_name(pid)  # an actor retitles itself once created
                    s.times.append(elapsed)
                    s.private.append(memory.private)
                    s.shared.append(memory.shared)
            if warm_at is None and metrics.is_file() and len(metrics.read_text().splitlines()) >= WARM_ITERATIONS:
                warm_at = elapsed
            if elapsed >= 60 * minutes:
                break
            time.sleep(max(0.0, interval_s - (time.monotonic() - started - elapsed)))
    finally:
        stop_run(proc)
    iterations = len(metrics.read_text().splitlines()) if metrics.is_file() else 0
    if warm_at is None:
        raise RuntimeError(f"only {iterations} iterations in {minutes:g} min: run longer (--minutes)")
    rows = growth_report(series, warm_at + warmup_s)
    return {"minutes": minutes, "interval_s": interval_s, "warmup_s": warmup_s, "compared_from_s": warm_at + warmup_s,
            "iterations": iterations, "processes": rows, "worst": rows[0] if rows else None}


def print_report(report: dict) -> None:
    print(f"soak {report['minutes']:g} min, {report['iterations']} iterations logged, samples every "
          f"{report['interval_s']:g} s, compared from {report['compared_from_s']:.0f} s ({report['warmup_s']:g} s "
          f"after the first {WARM_ITERATIONS} iterations); private = USS")
    print(f"{'last/first':>10} {'theil-sen':>9} {'typical':>8} {'private MiB':>16} {'peak':>6} {'shared':>7}  process")
    for r in report["processes"]:
        typical = "-" if r["typical_growth"] is None else f"{r['typical_growth']:+.1%}"
        print(f"{r['last_over_first']:10.3f} {r['theil_sen_growth']:+9.1%} {typical:>8} "
              f"{r['private_first_mib']:7.0f} -> {r['private_last_mib']:5.0f} {r['private_peak_mib']:6.0f} "
              f"{r['shared_last_mib']:7.0f}  {r['pid']} {r['name']}")
    worst = report["worst"]
    if worst is not None:
        print(f"worst: {worst['name']} (pid {worst['pid']}): private {worst['theil_sen_growth']:+.1%} by trend, "
              f"last/first {worst['last_over_first']:.3f}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=30.0, help="sampling time after the run starts (default 30)")
    parser.add_argument("--interval", type=float, default=30.0, help="seconds between samples (default 30)")
    parser.add_argument("--warmup", type=float, default=None,
                        help=f"seconds after the first {WARM_ITERATIONS} iterations left out of the comparison "
                             "(default: a fifth of the run, at least 60)")
    parser.add_argument("--demos", type=Path, help="Hopper-v5 demos to use (default: record 3 into the temp folder)")
    parser.add_argument("--json", action="store_true", help="print the report as one JSON object")
    args = parser.parse_args(argv)
    if args.minutes <= 0 or args.interval <= 0 or (args.warmup is not None and args.warmup < 0):
        parser.error("--minutes and --interval must be positive, --warmup not negative")
    warmup = args.warmup if args.warmup is not None else max(60.0, 12.0 * args.minutes)
    with tempfile.TemporaryDirectory(prefix="vgaifoso-soak-") as folder:
        report = soak(args.minutes, args.interval, warmup, args.demos, Path(folder))
    if args.json:
        print(json.dumps(report))
    else:
        print_report(report)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
