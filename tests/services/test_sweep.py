"""`vgaifoso sweep` on real tiny trainings: on Ray the runs go side by side, a failed run fails alone,
complete runs are skipped, a run killed after a checkpoint resumes with its counters continuing, and
one killed before any checkpoint starts over."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import time
from dataclasses import replace
from pathlib import Path

import pytest

from conftest import tiny_config
from services.cli import main as cli_main
from services.sweep import Job, SweepLock, prepare, ray_capacity, run_sweep, train_argv
from vgaifoso_core import config as config_mod
from vgaifoso_experiments.run_lock import hold_run_lock
from vgaifoso_core.run_folder import SWEEP_CONFIG_FILE, RunStatus
from vgaifoso_experiments.sweep_spec import load_spec, plan_runs

IP = "InvertedPendulum-v5"


def write_spec(tmp_path: Path, ip_demos: Path, body: str, **config_changes) -> Path:
    """A spec over a tiny config (2 envs x 128 steps per iteration), with the 3-episode demo file."""
    (tmp_path / "tiny.toml").write_text(config_mod.to_toml(tiny_config("gaifo", **config_changes)))
    spec = tmp_path / "spec.toml"
    spec.write_text(f'root = "{tmp_path / "root"}"\nconfig = "{tmp_path / "tiny.toml"}"\nenvs = ["{IP}"]\n'
                    + body + f'\n[demos]\n"{IP}" = "{ip_demos}"\n')
    return spec


def rows(run_dir: Path) -> list[dict]:
    return [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines() if line.strip()]


@pytest.mark.slow
def test_sweep_on_ray_runs_side_by_side_skips_and_fails_alone(tmp_path, ip_demos, capsys, monkeypatch):
    ray = pytest.importorskip("ray")
    monkeypatch.delenv("RAY_ADDRESS", raising=False)  # a local Ray of its own, stopped at the end
    spec_path = write_spec(tmp_path, ip_demos, """
[[grid]]
algos = ["control-constant"]
num_demos = [3]
[[grid]]
algos = ["control-constant"]
num_demos = [3]
seeds = [1]
engine = "ray"      # a Ray job of its own: 2 workers x 1 env (the tiny config's 2 envs)
[[grid]]
algos = ["gaifo"]
num_demos = [5]     # the demo file holds 3: this run fails
""")
    assert cli_main(["sweep", str(spec_path), "--parallel", "2"]) == 1
    assert not ray.is_initialized()
    out = capsys.readouterr().out
    events = [line.split()[1] for line in out.splitlines() if line.startswith("[")]
    if (os.cpu_count() or 1) >= 2:
        assert events[:2] == ["starting", "starting"], out  # both at once
    root = tmp_path / "root" / IP

    # The Ray-engine run went alone, after the others, on Ray actors with the grid's layout.
    lines = out.splitlines()
    on_ray = root / "control-constant" / "demos3" / "seed1"
    started = next(i for i, line in enumerate(lines) if f"starting {IP}/control-constant/demos3/seed1" in line)
    assert started > max(i for i, line in enumerate(lines) if "finished" in line and "seed0" in line or "FAILED" in line)
    assert json.loads((on_ray / "run.json").read_text())["engine"] == "ray"
    command = next(line for line in (on_ray / "train.log").read_text().splitlines() if line.startswith("=== "))
    assert "--workers 2 --envs-per-worker 1" in command and "--serial" not in command, command
    ray_summary = json.loads((on_ray / "summary.json").read_text())
    assert (ray_summary["iterations"], ray_summary["env_steps"]) == (2, 512)  # 2 x 1 envs x 256 steps, as serial
    assert f"| {IP}/control-constant/demos3/seed1 | new | done |" in out
    run_dir = root / "control-constant" / "demos3" / "seed0"
    summary = json.loads((run_dir / "summary.json").read_text())
    assert (summary["algo"], summary["seed"], summary["num_demos"], summary["iterations"]) == ("control-constant", 0, 3, 2)
    assert config_mod.load_toml(run_dir / SWEEP_CONFIG_FILE) == config_mod.load_toml(run_dir / "config.toml")
    # The score a sweep prints is the run's held-out final, named as such, not its last periodic evaluation.
    assert (f"finished {IP}/control-constant/demos3/seed0 in" in out
            and f"held-out final {summary['final_eval']['normalized_return']:.3f}" in out)
    assert f"| {IP}/control-constant/demos3/seed0 | new | done |" in out
    failed_log = root / "gaifo" / "demos5" / "seed0" / "train.log"
    assert f"FAILED   {IP}/gaifo/demos5/seed0" in out and f"log: {failed_log}" in out
    assert "1 of 3 runs failed" in out
    assert "holds 3 demonstration trajectories but 5 were asked for" in failed_log.read_text()
    assert not (tmp_path / "root" / ".sweep.lock").exists()

    # The same spec again, without the failing grid: the run is found complete and left alone.
    head, tail = spec_path.read_text().split("[[grid]]\nalgos = [\"gaifo\"]\n")
    spec_path.write_text(head + tail[tail.index("[demos]"):])
    before = {p: p.stat().st_mtime_ns for p in root.rglob("metrics.jsonl")}
    assert cli_main(["sweep", str(spec_path), "--serial"]) == 0
    out = capsys.readouterr().out
    assert {p: p.stat().st_mtime_ns for p in root.rglob("metrics.jsonl")} == before
    assert f"skipped  {IP}/control-constant/demos3/seed0: complete" in out
    assert f"| {IP}/control-constant/demos3/seed0 | complete | skipped |" in out
    assert f"| {IP}/control-constant/demos3/seed1 | complete | skipped |" in out


def test_each_run_starts_or_resumes_on_its_engine(tmp_path, ip_demos):
    """The train command per engine: --serial, or the grid's Ray layout and the sweep's cluster."""
    spec = load_spec(write_spec(tmp_path, ip_demos, """
[[grid]]
algos = ["gaifo"]
num_demos = [3]
[[grid]]
algos = ["tcn"]
num_demos = [3]
engine = "ray"
"""))
    serial, ray_run = plan_runs(spec)
    demos = tmp_path / "demos.npz"
    assert train_argv(serial, demos, "10.0.0.1:6379")[3:5] == ["train", "--serial"]
    assert "--address" not in train_argv(serial, demos, "10.0.0.1:6379")
    argv = train_argv(ray_run, demos, "10.0.0.1:6379")
    assert "--serial" not in argv
    assert argv[argv.index("--address"):] == ["--address", "10.0.0.1:6379", "--workers", "2", "--envs-per-worker", "1"]
    assert "--address" not in train_argv(ray_run, demos)  # no cluster named: $RAY_ADDRESS, else a local Ray
    resumed = replace(ray_run, status=RunStatus.INTERRUPTED)
    assert train_argv(resumed, None)[3:] == ["train", "--resume", str(ray_run.run_dir), "--workers", "2",
                                             "--envs-per-worker", "1"]


def start_and_kill(jobs_and_conditions, timeout: float = 240.0) -> None:
    """Start each job's real train process (all at once) and SIGKILL each once `until(run_dir)` holds."""
    procs = []
    for job, until in jobs_and_conditions:
        with open(job.log, "a") as log:
            procs.append((subprocess.Popen(job.argv, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL),
                          job, until))
    deadline = time.time() + timeout
    try:
        while procs:
            for proc, job, until in list(procs):
                if until(job.run.run_dir):
                    proc.send_signal(signal.SIGKILL)
                    proc.wait()
                    procs.remove((proc, job, until))
                    continue
                assert proc.poll() is None, f"the run ended (rc {proc.returncode}) before it could be killed: {job.log}"
            assert time.time() < deadline, "a run never got there"
            time.sleep(0.05)
    finally:
        for proc, _, _ in procs:
            proc.kill()
            proc.wait()


@pytest.mark.slow
def test_killed_runs_resume_or_start_over(tmp_path, ip_demos):
    iterations = 12
    spec_path = write_spec(tmp_path, ip_demos, 'algos = ["gaifo"]\nnum_demos = [3]\nseeds = [0, 1]\n',
                           total_steps=256 * iterations)
    spec = load_spec(spec_path)
    jobs = [Job(i + 1, run) for i, run in enumerate(plan_runs(spec))]
    prepare(jobs, log=lambda _l: None)
    resumed, restarted = jobs
    # Seed 0 is killed just after its first checkpoint (checkpoint_every = 1); seed 1 never checkpoints
    # before its end, and is killed after two iterations.
    sweep_config = restarted.run.run_dir / SWEEP_CONFIG_FILE
    sweep_config.write_text(config_mod.to_toml(replace(restarted.run.config, checkpoint_every=1000)))
    start_and_kill([(resumed, lambda d: (d / "checkpoint.pt").is_file()),
                    (restarted, lambda d: (d / "metrics.jsonl").is_file() and len(rows(d)) >= 2)])
    assert not (restarted.run.run_dir / "checkpoint.pt").exists()
    killed_rows = len(rows(restarted.run.run_dir))
    assert [p.status for p in plan_runs(spec)] == [RunStatus.INTERRUPTED, RunStatus.PARTIAL]

    lines: list[str] = []
    done = run_sweep(spec, serial=True, log=lines.append)
    assert [j.outcome for j in done] == ["resumed", "done"], lines
    for job in done:
        metrics = rows(job.run.run_dir)
        assert [r["iteration"] for r in metrics] == list(range(1, iterations + 1))  # once each, in order
        assert [r["env_steps"] for r in metrics] == [256 * i for i in range(1, iterations + 1)]
        assert json.loads((job.run.run_dir / "summary.json").read_text())["iterations"] == iterations
    log = (done[0].run.run_dir / "train.log").read_text()
    assert "--resume" in log
    at = int(log.split("resumed ")[1].split(" at iteration ")[1].split(",")[0])
    assert 1 <= at < iterations  # it continued from its checkpoint, not from 0
    aborted = restarted.run.run_dir / "metrics.jsonl.aborted-1"
    assert len(aborted.read_text().splitlines()) == killed_rows  # moved aside, not deleted
    assert any("killed before its first checkpoint" in line for line in lines)
    assert [j.outcome for j in run_sweep(spec, serial=True, log=lambda _l: None)] == ["skipped", "skipped"]

    # A clone has the report's archive of these runs and not their folders: a spec naming the archive
    # reports the archived runs' scores and trains neither again.
    assert cli_main(["report", str(spec.root), "--out", str(tmp_path / "results")]) == 0
    clone = dataclasses.replace(spec, root=tmp_path / "clone", archives=(tmp_path / "results",))
    lines = []
    again = run_sweep(clone, serial=True, log=lines.append)
    assert [j.outcome for j in again] == ["skipped (archived)"] * 2, lines
    assert [j.normalized_return for j in again] == [j.normalized_return for j in done]
    assert "2 archived" in lines[0] and not (tmp_path / "clone" / IP).exists()


def test_a_run_another_process_trains_is_left_alone(tmp_path, ip_demos):
    """A run started by hand into the sweep's folder (or by another sweep) holds its folder's lock: the
    sweep plans it as running and touches nothing of it, whatever its files say."""
    spec = load_spec(write_spec(tmp_path, ip_demos, 'algos = ["gaifo"]\nnum_demos = [3]\nseeds = [0]\n'))
    run_dir = plan_runs(spec)[0].run_dir
    run_dir.mkdir(parents=True)
    (run_dir / "checkpoint.pt").write_bytes(b"being written")  # would read as interrupted
    lines: list[str] = []
    with hold_run_lock(run_dir):
        assert [p.status for p in plan_runs(spec)] == [RunStatus.RUNNING]
        done = run_sweep(spec, serial=True, log=lines.append)
    assert [j.outcome for j in done] == ["left to its other process"]
    assert "1 running in other processes" in lines[0]
    assert any(f"being trained by another process (pid {os.getpid()})" in line for line in lines)
    assert sorted(p.name for p in run_dir.iterdir()) == ["checkpoint.pt"]  # no train.log, no sweep config
    assert plan_runs(spec)[0].status is RunStatus.INTERRUPTED  # once it is let go


def test_ray_capacity():
    assert ray_capacity({"CPU": 16.0, "GPU": 1.0}, 1.0, 0.0625, None) == 16
    assert ray_capacity({"CPU": 16.0, "GPU": 1.0}, 1.0, 0.125, None) == 8
    assert ray_capacity({"CPU": 16.0, "GPU": 1.0}, 2.0, 0.0, 3) == 3
    assert ray_capacity({"CPU": 2.0}, 1.0, 0.5, None) == 0  # no GPU: nothing fits


def test_the_lock_refuses_a_live_sweep_and_takes_over_a_dead_ones(tmp_path):
    with SweepLock(tmp_path):
        with pytest.raises(ValueError, match=f"another sweep \\(pid {os.getpid()}\\) is running"):
            SweepLock(tmp_path).__enter__()
    assert not (tmp_path / ".sweep.lock").exists()
    dead = subprocess.Popen(["true"])
    dead.wait()
    (tmp_path / ".sweep.lock").write_text(json.dumps({"pid": dead.pid, "host": os.uname().nodename}))
    with SweepLock(tmp_path) as lock:
        assert json.loads(lock.path.read_text())["pid"] == os.getpid()
