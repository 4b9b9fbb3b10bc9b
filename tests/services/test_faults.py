"""Faults injected into real runs: rollout workers SIGKILLed mid-collection, Redis SIGKILLed and
restarted mid-iteration, the coordinator SIGKILLed and resumed, a checkpoint writer SIGKILLed."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

ray = pytest.importorskip("ray")

from conftest import tiny_config  # noqa: E402
from replay_fixtures import redis_launcher  # noqa: E402, F401  (pytest fixture)
from test_ray_runtime import local_ray, trainer  # noqa: E402, F401  (local_ray is a fixture)
from services.coordinator import RuntimeOptions  # noqa: E402
from services.replay import open_store  # noqa: E402

REPO = Path(__file__).resolve().parents[2]


def later(delay_s: float, action) -> threading.Thread:
    """Run `action` after `delay_s` in a thread (while the main thread is inside an iteration)."""
    thread = threading.Thread(target=lambda: (time.sleep(delay_s), action()), daemon=True)
    thread.start()
    return thread


def assert_seqs_contiguous(store, workers: int) -> None:
    """Each worker's records carry seqs 0..latest with none twice: with unique keys and nothing
    evicted, the store holds exactly sum(latest + 1) records."""
    latest = [store.latest_seq(w) for w in range(workers)]
    assert all(s is not None for s in latest)
    assert len(store) == sum(s + 1 for s in latest)
    assert store.rejected_count == 0


@pytest.mark.slow
def test_workers_killed_mid_collection_three_times(ip_demos, tmp_path, local_ray, redis_launcher):
    """SIGKILL a rollout worker while it collects, in three iterations: Ray restarts it, the
    coordinator asks the new one again, the restarts and the lost partial batches are counted,
    and the store's per-worker seqs show no record twice."""
    server = redis_launcher.start()
    steps = 256
    runtime = RuntimeOptions(workers=2, envs_per_worker=1, replay=server.url, run_id="killed-workers")
    t = trainer("vgaifo-so", ip_demos, tmp_path, runtime=runtime,
                ppo=replace(tiny_config("vgaifo-so").ppo, rollout_steps=steps), total_steps=10 * 2 * steps)
    t._iteration()  # warm: the workers' first collection is not timed
    iterations, killed = 1, []
    while len(killed) < 3 and iterations < 9:
        pid = t.engine.worker_pids[0]  # the process that collected last
        if pid in killed:
            # The kill landed after its collection (a fast machine): the coordinator sees it only in the
            # next collection, and until then it still names the dead process.
            t._iteration()
            iterations += 1
            continue
        kill = later(0.3, lambda pid=pid: (os.kill(pid, signal.SIGKILL), killed.append(pid)))
        t._iteration()
        iterations += 1
        kill.join()
    assert len(set(killed)) == 3  # a new process each time
    metrics = t._iteration()  # a kill that landed after its collection shows in the next one
    iterations += 1
    assert metrics["actor_restarts"] == 3
    assert metrics["env_steps"] == iterations * 2 * steps  # every iteration still had its full batch
    # a kill mid-collection loses that share of the iteration (records reach the store at its end)
    lost = metrics["replay_records_lost"]
    assert lost % steps == 0 and steps <= lost <= 3 * steps
    store = open_store(server.url, "killed-workers", t.engine.store.capacity)
    assert_seqs_contiguous(store, 2)
    store.close()
    t.engine.close()


@pytest.mark.slow
def test_redis_killed_and_restarted_mid_iteration(ip_demos, tmp_path, local_ray, redis_launcher):
    """SIGKILL redis-server (AOF, appendfsync always, as deployed) during an iteration and start it
    again 1 s later: writers and readers reconnect with bounded backoff, the iteration and the run
    complete, and no record acknowledged before the kill is lost. (With everysec this failed once
    in CI: Redis may hold the AOF write back for up to 2 s while a background fsync runs, and still
    replies, so a SIGKILL then loses acknowledged records.)"""
    server = redis_launcher.start(appendonly=True)
    runtime = RuntimeOptions(workers=2, envs_per_worker=1, replay=server.url, run_id="redis-restart")
    t = trainer("vgaifo-so", ip_demos, tmp_path, runtime=runtime, total_steps=4 * 256)
    first = t._iteration()
    store = open_store(server.url, "redis-restart", t.engine.store.capacity)
    acknowledged = len(store)

    def kill_and_restart():
        server.proc.kill()
        server.proc.wait()
        time.sleep(1.0)
        server.start()

    restart = later(0.2, kill_and_restart)
    second = t._iteration()
    restart.join()
    lost = acknowledged + second["records_written"] - len(store)
    assert lost == 0, f"{lost} acknowledged records lost"
    assert np.isfinite(second["observer_loss"]) and second["env_steps"] == first["env_steps"] * 2
    third = t._iteration()
    assert third["replay_records"] == len(store) and np.isfinite(third["discriminator_loss"])
    assert_seqs_contiguous(store, 2)
    store.close()
    t.engine.close()


def train_argv(out: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "services.cli", "train", "--serial", *extra, "--out", str(out)]


@pytest.mark.slow
def test_coordinator_killed_then_resumed_continues_the_run(ip_demos, tmp_path):
    """SIGKILL `vgaifoso train` after its second checkpoint; `--resume` continues from it with the
    same iteration and step counters, and metrics.jsonl reads as one run (no repeated iteration)."""
    config = tmp_path / "tiny.toml"
    config.write_text(
        'algo = "gaifo"\nseed = 3\ntotal_steps = 4096\nnum_demos = 3\neval_every = 100\ncheckpoint_every = 2\n'
        '[env]\nnum_envs = 2\n[ppo]\nrollout_steps = 128\nminibatches = 4\nepochs = 2\n'
        '[discriminator]\nbatch_size = 64\nepochs = 1\n')
    out = tmp_path / "run"
    args = ["--config", str(config), "--env", "InvertedPendulum-v5", "--demos", str(ip_demos)]
    proc = subprocess.Popen(train_argv(out, *args), cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True, start_new_session=True)
    deadline = time.monotonic() + 240
    metrics = out / "metrics.jsonl"
    while time.monotonic() < deadline:  # until the iteration after the second checkpoint is logged
        if metrics.is_file() and len(metrics.read_text().splitlines()) >= 5:
            break
        assert proc.poll() is None, proc.stderr.read()
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    logged = [json.loads(line) for line in metrics.read_text().splitlines()]
    assert len(logged) >= 5 and not (out / "summary.json").exists()

    done = subprocess.run([sys.executable, "-m", "services.cli", "train", "--serial", "--resume", str(out)],
                          cwd=REPO, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    resumed_at = [line for line in done.stderr.splitlines() if line.startswith("resumed")]
    checkpointed = max(r["iteration"] for r in logged if r["iteration"] % 2 == 0 and r["iteration"] <= len(logged))
    assert resumed_at and f"at iteration {checkpointed}, {checkpointed * 256} env steps" in resumed_at[0]
    rows = [json.loads(line) for line in metrics.read_text().splitlines()]
    assert [r["iteration"] for r in rows] == list(range(1, 17))  # 4096 / 256 iterations, each once
    assert [r["env_steps"] for r in rows] == [256 * i for i in range(1, 17)]
    # the rows up to the checkpoint are the killed run's own, untouched
    assert rows[:checkpointed] == logged[:checkpointed]
    assert json.loads((out / "summary.json").read_text())["env_steps"] == 4096


WRITER = """
import sys, torch
from vgaifoso_core.checkpoint import save_checkpoint
path, start = sys.argv[1], int(sys.argv[2])
big = torch.randn(2_000_000)  # 8 MB: each write takes long enough to be caught in the middle
for i in range(start, start + 10_000):
    save_checkpoint(path, {"counter": i, "weights": big + i})
    print(i, flush=True)
"""


@pytest.mark.slow
def test_checkpoint_writer_killed_mid_write_leaves_a_loadable_checkpoint(tmp_path):
    """SIGKILL a process that rewrites an 8 MB checkpoint in a loop, five times at odd moments:
    after each kill the checkpoint loads, whole, and holds the last completed write or the one after."""
    from vgaifoso_core.checkpoint import load_checkpoint, save_checkpoint

    path = tmp_path / "checkpoint.pt"
    completed = -1
    caught_mid_write = 0
    rng = np.random.default_rng(0)
    for round_ in range(5):
        proc = subprocess.Popen([sys.executable, "-c", WRITER, str(path), str(completed + 1)], cwd=REPO,
                                stdout=subprocess.PIPE, text=True)
        first = proc.stdout.readline()  # at least one write completed in this round
        assert first.strip().isdigit()
        time.sleep(float(rng.uniform(0.05, 0.4)))
        proc.kill()
        rest = proc.stdout.read()
        proc.wait()
        printed = [int(x) for x in (first + rest).split()]
        caught_mid_write += any(p.name.endswith(".tmp") for p in tmp_path.iterdir())
        tree = load_checkpoint(path)
        # the write after the last printed one may have completed before the kill, but never half
        assert tree["counter"] in (printed[-1], printed[-1] + 1), round_
        assert tree["weights"].shape == (2_000_000,)
        completed = int(tree["counter"])
    # the loop does nothing but write, so nearly every kill lands mid-write; one must have, or this proved nothing
    assert caught_mid_write >= 1
    save_checkpoint(path, {"counter": completed + 1})  # the next save clears what killed writers left
    assert [p.name for p in tmp_path.iterdir()] == ["checkpoint.pt"]
