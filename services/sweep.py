"""`vgaifoso sweep SPEC.toml`: run a grid of trainings, in parallel on Ray, resuming what was cut off.

Each run is one `vgaifoso train --serial` process (deterministic, one core) writing its own folder
`<root>/<env>/<algo>/demos<k>/seed<s>` (vgaifoso_experiments/sweep_spec.py plans them and documents the spec).
Whole runs are the unit of parallelism: on Ray (a local one by default, or `--address` /
$RAY_ADDRESS) each run is a task of `cpus_per_run` CPUs (and `gpus_per_run` GPUs) that runs the
train command as a subprocess, at most as many at once as the cluster fits (`--parallel N` caps
it); `--serial` runs them one after another from this process, without Ray.
A grid with engine = "ray" trains each of its runs on the Ray engine instead, the run a Ray job of its
own that takes the machine (or joins the cluster): those go one at a time, after the others, once the
sweep's own Ray is down.

A rerun of the same spec skips complete runs (summary.json), resumes interrupted ones
(checkpoint.pt without summary.json) with `vgaifoso train --resume`, and starts the rest, but for
those the spec's `archives` hold complete with the same config (on a clone, where the run folders
are gone and the committed archives are not); a run that another process is training now (its
folder's lock is held) is left alone. A failed run does not stop the others: the sweep prints which
failed with the path of its log, and exits 1.
Every run's output goes to `train.log` in its folder. A lock file (`<root>/.sweep.lock`) keeps a
second sweep on this machine from running the same root at the same time.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from vgaifoso_core import config as config_mod
from vgaifoso_core import inputs
from vgaifoso_core.config import CPUS_ENV
from vgaifoso_core.evaluation import figure_text, reported_score
from vgaifoso_experiments.run_lock import busy_message

from .commands import train_command
from vgaifoso_core.run_folder import SWEEP_CONFIG_FILE, RunFolder, RunStatus
from vgaifoso_experiments.sweep_spec import PlannedRun, SpecError, SweepSpec, load_spec, plan_runs

LOCK_FILE = ".sweep.lock"


def _say(line: str) -> None:
    print(line, flush=True)


# -- one run -------------------------------------------------------------------------------------


def train_argv(run: PlannedRun, demos: Path | None, address: str | None = None) -> list[str]:
    """The command that starts or resumes this run on its engine (a resumed one: the engine it ran on);
    `address`: the Ray cluster a run on the Ray engine joins (None: $RAY_ADDRESS, else a local Ray)."""
    program = [sys.executable, "-m", "services.cli"]
    workers, envs_per_worker = run.ray_layout or (None, None)
    on_ray = run.engine == "ray"
    engine = [("--address", address), ("--workers", workers), ("--envs-per-worker", envs_per_worker)] if on_ray else []
    switches = [] if on_ray else ["--serial"]
    if run.status is RunStatus.INTERRUPTED:
        return train_command(program, [("--resume", run.run_dir), *engine], switches=switches)
    if demos is None:
        raise ValueError(f"{run.name}: no demo file")
    return train_command(program, [("--config", run.run_dir / SWEEP_CONFIG_FILE), ("--demos", demos),
                                   ("--out", run.run_dir), *engine], switches=switches)


def _die_with_parent() -> None:  # pragma: no cover - runs in the child between fork and exec
    """Linux: the training process gets SIGTERM when the process that started it dies (a Ray worker
    killed on shutdown), instead of training on as an orphan; its last checkpoint stays resumable."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def execute(argv: Sequence[str], log_path: str | Path, cpus: float | None = None) -> dict:
    """Run one train command to its end with stdout and stderr appended to `log_path`; {rc, wall_s}.
    `cpus`: the run's share of the machine, which its learners' threads then keep to (`CPUS_ENV`)."""
    log_path = Path(log_path)
    log_path.parent.mkdir(parents=True, exist_ok=True)
    start = time.time()
    with open(log_path, "a") as log:
        log.write(f"\n=== {time.strftime('%Y-%m-%d %H:%M:%S')} on {socket.gethostname()}: {' '.join(argv)}\n")
        log.flush()
        try:
            env = None if cpus is None else {**os.environ, CPUS_ENV: str(max(1, int(cpus)))}
            rc = subprocess.run(list(argv), stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env,
                                preexec_fn=_die_with_parent if sys.platform.startswith("linux") else None).returncode
        except OSError as exc:
            log.write(f"could not start: {exc}\n")
            rc = 127
    return {"rc": rc, "wall_s": time.time() - start, "host": socket.gethostname()}


# -- the sweep -----------------------------------------------------------------------------------


@dataclass
class Job:
    """A run the sweep executes, and what came of it."""

    index: int
    run: PlannedRun
    argv: list[str] = field(default_factory=list)
    outcome: str = ""  # "running", then "done", "resumed" or "failed"; or "skipped"
    wall_s: float = math.nan
    normalized_return: float | None = None
    error: str = ""

    @property
    def score_text(self) -> str:
        return figure_text(self.normalized_return)

    @property
    def log(self) -> Path:
        return RunFolder(self.run.run_dir).log


class SweepLock:
    """`<root>/.sweep.lock` holding this process's pid and host; refused while a live sweep holds it."""

    def __init__(self, root: Path):
        self.path = Path(root) / LOCK_FILE
        self.held = False

    def __enter__(self) -> "SweepLock":
        self.path.parent.mkdir(parents=True, exist_ok=True)
        me = {"pid": os.getpid(), "host": socket.gethostname()}
        for _ in range(2):
            try:
                fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                try:
                    holder = json.loads(self.path.read_text())
                except (OSError, json.JSONDecodeError):
                    holder = {}
                if holder.get("host") == me["host"] and _alive(int(holder.get("pid", -1))):
                    raise ValueError(f"another sweep (pid {holder['pid']}) is running {self.path.parent}; wait for it "
                                     f"or stop it (a sweep on another host leaves {self.path} too: delete it if stale)")
                if holder.get("host") not in (None, me["host"]):
                    raise ValueError(f"{self.path} says a sweep on host {holder['host']} (pid {holder.get('pid')}) "
                                     f"runs this root; delete the file if that sweep is gone")
                self.path.unlink(missing_ok=True)  # left by a sweep on this host that is gone
                continue
            with os.fdopen(fd, "w") as f:
                json.dump(me, f)
            self.held = True
            return self
        raise ValueError(f"could not take {self.path}")

    def __exit__(self, *exc) -> None:
        if self.held:
            self.path.unlink(missing_ok=True)
            self.held = False


def _alive(pid: int) -> bool:
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _summary_numbers(run_dir: Path) -> tuple[float | None, float, str]:
    """(reported normalized return, wall seconds, what the return is: `evaluation.reported_score`) from a
    run's summary.json; None / NaN where it lacks them."""
    try:
        summary = RunFolder(run_dir).read_summary()
    except (OSError, ValueError):
        return None, math.nan, "normalized return"
    if summary is None:
        return None, math.nan, "normalized return"
    norm, what = reported_score(summary)
    wall = summary.get("wall_time_s")
    return norm, float(wall) if isinstance(wall, (int, float)) else math.nan, what


def prepare(jobs: Sequence[Job], log: Callable[[str], None], address: str | None = None) -> None:
    """Give each run to start its config file and demo file; runs to resume need neither.

    The shipped expert's demos are recorded here, once per env and frame setup, before any run
    starts (runs starting together would otherwise wait on each other's recording, in turn on the
    cache's lock), and each env's random return is measured into the cache for the same reason. A run
    whose demos cannot be had fails alone. `address`: the Ray cluster the runs on the Ray engine join."""
    from vgaifoso_cli.commands import default_demos
    from vgaifoso_core.evaluation import random_return

    demos_for: dict[str, Path | Exception] = {}
    measured: set[str] = set()
    for job in jobs:
        run = job.run
        if run.env not in measured:
            # Measured (and cached) once here: runs starting together would each wait for it.
            measured.add(run.env)
            try:
                random_return(run.config.env)
            except Exception as exc:  # noqa: BLE001 - the runs on this env will fail and say why
                log(f"could not measure the random return of {run.env}: {exc}")
        if run.status is RunStatus.INTERRUPTED:
            job.argv = train_argv(run, None, address)
            continue
        demos: Path | Exception | None = run.demos
        if demos is None:
            key = config_mod.to_toml(config_mod.TrainConfig(env=run.config.env))
            if key not in demos_for:
                try:
                    demos_for[key] = default_demos(run.config.env)
                    log(f"demos for {run.env}: {demos_for[key]}")
                except Exception as exc:  # noqa: BLE001 - any failure here fails these runs, not the sweep
                    demos_for[key] = exc
            demos = demos_for[key]
        elif not demos.is_file():
            demos = FileNotFoundError(f"demo file {demos} does not exist")
        if isinstance(demos, Exception):
            job.outcome, job.error = "failed", f"no demos: {demos}"
            continue
        run.run_dir.mkdir(parents=True, exist_ok=True)
        if run.status is RunStatus.PARTIAL:
            moved = RunFolder(run.run_dir).move_aside_partial()
            log(f"{run.name}: killed before its first checkpoint; its metrics moved to {moved.name}, starting over")
        (run.run_dir / SWEEP_CONFIG_FILE).write_text(config_mod.to_toml(run.config))
        job.argv = train_argv(run, demos, address)


def run_serial(jobs: Sequence[Job], on_start: Callable[[Job], None], on_finish: Callable[[Job, dict], None]) -> None:
    for job in jobs:
        on_start(job)
        on_finish(job, execute(job.argv, job.log))


def _ray_task():
    import ray

    @ray.remote(num_cpus=1)
    def train_task(argv: list[str], log_path: str, cpus: float) -> dict:
        return execute(argv, log_path, cpus)

    return train_task


def ray_capacity(resources: dict, cpus_per_run: float, gpus_per_run: float, parallel: int | None) -> int:
    """Runs at once: as many as the cluster's CPUs (and GPUs, when runs take a share) hold, capped by --parallel."""
    cap = int(resources.get("CPU", 0) // cpus_per_run + 1e-9)
    if gpus_per_run > 0:
        cap = min(cap, int(resources.get("GPU", 0) / gpus_per_run + 1e-9))
    if parallel:
        cap = min(cap, parallel)
    return cap


@contextlib.contextmanager
def ray_session(address: str | None, spec: SweepSpec, parallel: int | None, log: Callable[[str], None]):
    """Join (or start) Ray and yield how many runs fit at once; stops the Ray it started. Entered
    before any demos are recorded, so a cluster that cannot hold one run is refused at once."""
    import ray

    from .actors import runtime_env

    started = not ray.is_initialized()
    if started:
        ray.init(address=address or "local", runtime_env=runtime_env(), include_dashboard=False,
                 configure_logging=False, log_to_driver=False)
    try:
        resources = ray.cluster_resources()
        cap = ray_capacity(resources, spec.cpus_per_run, spec.gpus_per_run, parallel)
        if cap < 1:
            raise ValueError(f"the Ray cluster ({resources.get('CPU', 0):g} CPUs, {resources.get('GPU', 0):g} GPUs) cannot "
                             f"hold one run of {spec.cpus_per_run:g} CPUs and {spec.gpus_per_run:g} GPUs "
                             f"(cpus_per_run, gpus_per_run in the spec)")
        log(f"Ray: {resources.get('CPU', 0):g} CPUs, {resources.get('GPU', 0):g} GPUs; up to {cap} runs at once")
        yield cap
    finally:
        if started:
            ray.shutdown()


def run_on_ray(jobs: Sequence[Job], on_start: Callable[[Job], None], on_finish: Callable[[Job, dict], None],
               spec: SweepSpec, cap: int) -> None:
    """At most `cap` runs at once, each a Ray task; the next starts as soon as one ends."""
    import ray

    task = _ray_task().options(num_cpus=spec.cpus_per_run, num_gpus=spec.gpus_per_run)
    queue, pending = list(jobs), {}
    while queue or pending:
        while queue and len(pending) < cap:
            job = queue.pop(0)
            on_start(job)
            pending[task.remote(job.argv, str(job.log), spec.cpus_per_run)] = job
        # A timeout, so that Ctrl-C (checked between calls) stops the sweep while runs go on.
        done, _ = ray.wait(list(pending), num_returns=1, timeout=1.0)
        for ref in done:
            job = pending.pop(ref)
            try:
                result = ray.get(ref)
            except Exception as exc:  # noqa: BLE001 - a lost worker fails this run, not the sweep
                result = {"rc": -1, "wall_s": math.nan, "error": f"Ray task failed: {exc}"}
            on_finish(job, result)


def _was(run: PlannedRun) -> str:
    """What the plan found of a run: its folder's status, or 'archived' for a new run an archive holds."""
    return "archived" if run.archived is not None else run.status.value


def _layout(run: PlannedRun) -> str:
    return "" if run.ray_layout is None else f", {run.ray_layout[0]} workers x {run.ray_layout[1]} envs"


def _table(jobs: Sequence[Job]) -> list[str]:
    lines = ["| run | was | outcome | wall time | normalized return (held-out final where recorded) |",
             "|---|---|---|---|---|"]
    for job in jobs:
        wall = "-" if math.isnan(job.wall_s) else f"{job.wall_s:.0f} s"
        lines.append(f"| {job.run.name} | {_was(job.run)} | {job.outcome} | {wall} | {job.score_text} |")
    return lines


def run_sweep(spec: SweepSpec, serial: bool = False, address: str | None = None, parallel: int | None = None,
              dry_run: bool = False, log: Callable[[str], None] = _say) -> list[Job]:
    """Plan the spec's runs, execute those not complete, and return every run with its outcome."""
    planned = plan_runs(spec)
    jobs = [Job(i + 1, run) for i, run in enumerate(planned)]
    total = len(jobs)
    counts = {s: sum(j.run.status is s and j.run.archived is None for j in jobs) for s in RunStatus}
    archived = sum(j.run.archived is not None for j in jobs)
    log(f"sweep of {total} run{'s' if total != 1 else ''} under {spec.root}: {counts[RunStatus.COMPLETE]} complete, "
        f"{counts[RunStatus.INTERRUPTED]} interrupted, {counts[RunStatus.PARTIAL]} partial, {counts[RunStatus.NEW]} new"
        + (f", {archived} archived" if archived else "")
        + (f", {counts[RunStatus.RUNNING]} running in other processes" if counts[RunStatus.RUNNING] else ""))
    for job in jobs:
        if job.run.config_changes:
            shown = "; ".join(job.run.config_changes[:3]) + ("; ..." if len(job.run.config_changes) > 3 else "")
            log(f"note: {job.run.name} ({job.run.status.value}) keeps its own config, which differs from the spec's: {shown}")
    if dry_run:
        for job in jobs:
            log(f"[{job.index:>{len(str(total))}}/{total}] {_was(job.run):<11} {job.run.name}"
                + (f" (as {job.run.archived})" if job.run.archived is not None else "")
                + (f" (on the Ray engine{_layout(job.run)})" if job.run.engine == "ray" and job.run.archived is None
                   and job.run.status in (RunStatus.NEW, RunStatus.INTERRUPTED, RunStatus.PARTIAL) else ""))
        return jobs
    tag = lambda job: f"[{job.index:>{len(str(total))}}/{total}]"  # noqa: E731
    todo = []
    for job in jobs:
        if job.run.archived is not None:
            job.outcome = "skipped (archived)"
            job.normalized_return, job.wall_s, what = _summary_numbers(job.run.archived)
            log(f"{tag(job)} skipped  {job.run.name}: archived as {job.run.archived} ({what} {job.score_text}, "
                f"trained {job.wall_s:.0f} s)")
        elif job.run.status is RunStatus.COMPLETE:
            job.outcome = "skipped"
            job.normalized_return, job.wall_s, what = _summary_numbers(job.run.run_dir)
            log(f"{tag(job)} skipped  {job.run.name}: complete ({what} {job.score_text}, "
                f"trained {job.wall_s:.0f} s)")
        elif job.run.status is RunStatus.RUNNING:
            job.outcome = "left to its other process"
            log(f"{tag(job)} skipped  {job.run.name}: {busy_message(job.run.run_dir, job.run.holder_pid)}; "
                "rerun the sweep after it")
        else:
            todo.append(job)

    def on_start(job: Job) -> None:
        job.outcome = "running"
        verb = "resuming" if job.run.status is RunStatus.INTERRUPTED else "starting"
        log(f"{tag(job)} {verb} {job.run.name} (log {job.log})")

    def on_finish(job: Job, result: dict) -> None:
        job.wall_s = float(result.get("wall_s", math.nan))
        finished = result.get("rc") == 0 and RunFolder(job.run.run_dir).summary.is_file()
        if finished:
            job.outcome = "resumed" if job.run.status is RunStatus.INTERRUPTED else "done"
            job.normalized_return, _, what = _summary_numbers(job.run.run_dir)
            log(f"{tag(job)} finished {job.run.name} in {job.wall_s:.0f} s: {what} {job.score_text}")
        else:
            job.outcome = "failed"
            job.error = result.get("error") or f"exit status {result.get('rc')}"
            log(f"{tag(job)} FAILED   {job.run.name} after {job.wall_s:.0f} s ({job.error}); log: {job.log}")

    # Runs on the serial engine share the sweep's Ray (or its process); each run on the Ray engine is a
    # Ray job of its own, so those go one at a time from this process once the sweep's Ray is down.
    lanes = [j for j in todo if j.run.engine == "serial"]
    with SweepLock(spec.root):
        try:
            with (ray_session(address, spec, parallel, log) if lanes and not serial
                  else contextlib.nullcontext()) as cap:
                prepare(todo, log, address)
                for job in todo:
                    if job.outcome == "failed":
                        log(f"{tag(job)} FAILED   {job.run.name}: {job.error}")
                runnable = [j for j in lanes if j.outcome != "failed"]
                if serial:
                    run_serial(runnable, on_start, on_finish)
                elif runnable:
                    run_on_ray(runnable, on_start, on_finish, spec, cap)
            run_serial([j for j in todo if j.run.engine == "ray" and j.outcome != "failed"], on_start, on_finish)
        finally:
            for job in todo:
                if job.outcome == "running":
                    job.outcome = "stopped (rerun the sweep to resume it)"
                elif not job.outcome:
                    job.outcome = "not started (sweep stopped)"
            for line in _table(jobs):
                log(line)
    failed = [j for j in jobs if j.outcome == "failed"]
    if failed:
        log(f"{len(failed)} of {total} runs failed:")
        for job in failed:
            log(f"  {job.run.name}: {job.error}; log: {job.log}")
    return jobs


# -- command line --------------------------------------------------------------------------------


def cmd_sweep(args: argparse.Namespace) -> int:
    import gymnasium as gym

    spec = load_spec(args.spec)
    for env in spec.envs:
        try:
            gym.spec(env)
        except gym.error.Error as exc:
            raise SpecError(f"sweep spec {args.spec}: env {env!r} is not a Gymnasium env id ({exc})") from None
    address = args.address or os.environ.get("RAY_ADDRESS") or None
    if not args.serial:
        inputs.ray_address("--address" if args.address else "$RAY_ADDRESS", address)
    jobs = run_sweep(spec, serial=args.serial, address=address, parallel=args.parallel, dry_run=args.dry_run)
    return 1 if any(j.outcome == "failed" for j in jobs) else 0


def add_parser(subparsers) -> argparse.ArgumentParser:
    """The `sweep` subcommand, on the `vgaifoso` parser's subparsers."""
    sw = subparsers.add_parser("sweep", help="run a grid of trainings (algos x envs x demos x seeds), skipping "
                                             "complete runs and resuming interrupted ones")
    sw.add_argument("spec", metavar="SPEC.toml", help="sweep spec (format: docs/experiments.md)")
    sw.add_argument("--serial", action="store_true", help="run the runs one by one from this process, without Ray "
                                                          "(but for those a grid puts on the Ray engine)")
    sw.add_argument("--address", help="Ray cluster to join (default: $RAY_ADDRESS, else a local Ray)")
    sw.add_argument("--parallel", type=inputs.integer(1, 100_000), metavar="N", help="at most N runs at once (default: what the cluster holds)")
    sw.add_argument("--dry-run", action="store_true", help="print the plan (what would be skipped, resumed, started) and stop")
    sw.set_defaults(func=cmd_sweep)
    return sw
