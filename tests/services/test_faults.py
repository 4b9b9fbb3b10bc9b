"""Faults injected into real runs: rollout workers SIGKILLed mid-collection, Redis SIGKILLed and
restarted mid-iteration, Redis filling up, the replay store actor and each learner actor SIGKILLed
mid-call, the coordinator (serial and Ray) SIGKILLed and resumed, a checkpoint writer SIGKILLed.

Each test proves its fault hit the path it names: a kill lands while the driver still waits on the
call it targets and the killed process was burning CPU in it (`kill_when_busy`); an outage overlaps a
store call when the store clients' retry counter moved (`replay_store_retries`)."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

ray = pytest.importorskip("ray")

from conftest import assert_same_tree, tiny_config  # noqa: E402
from replay_fixtures import redis_launcher  # noqa: E402, F401  (pytest fixture)
from test_ray_runtime import local_ray, trainer  # noqa: E402, F401  (local_ray is a fixture)
from services.coordinator import RuntimeOptions  # noqa: E402
from services.replay import open_store  # noqa: E402
from vgaifoso_core.checkpoint import load_checkpoint  # noqa: E402
from vgaifoso_core.faults import RunStopped  # noqa: E402

REPO = Path(__file__).resolve().parents[2]


def later(delay_s: float, action) -> threading.Thread:
    """Run `action` after `delay_s` in a thread (while the main thread is inside an iteration)."""
    thread = threading.Thread(target=lambda: (time.sleep(delay_s), action()), daemon=True)
    thread.start()
    return thread


def cpu_ticks(pid: int) -> int:
    """User + system CPU time of a process so far, in clock ticks (/proc/PID/stat fields 14 and 15)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()
    return int(fields[11]) + int(fields[12])


def kill_when_busy(trainer, pid: int, phase: str, after_iteration: int = 1, window_s: float = 0.1) -> tuple[threading.Thread, dict]:
    """SIGKILL `pid` once the trainer has completed `after_iteration` iterations and its engine waits
    in `phase`, at the first window of `window_s` in which the process burned CPU. Records the ticks
    of that window and the engine's phase just before and just after the kill: the same phase after
    it means the driver was still waiting on the call, so the process died inside it."""
    seen: dict = {}

    def watch() -> None:
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline:
            if trainer.iteration >= after_iteration and trainer.engine.phase == phase:
                before = cpu_ticks(pid)
                time.sleep(window_s)
                ticks, phase_before = cpu_ticks(pid) - before, trainer.engine.phase
                if ticks > 0 and phase_before == phase:
                    os.kill(pid, signal.SIGKILL)
                    seen.update(ticks=ticks, phase_before=phase_before, phase_after=trainer.engine.phase,
                                iteration=trainer.iteration)
                    return
            time.sleep(0.005)

    thread = threading.Thread(target=watch, daemon=True)
    thread.start()
    return thread, seen


def assert_stopped_then_resumed(stopped: RunStopped, killed: dict, make, out: Path, names: str) -> None:
    """The run stopped in the iteration the fault hit, with one line naming `names` and the iteration
    its checkpoint holds; a new trainer restored from that checkpoint holds exactly its state (counters,
    weights, optimizers, generators) and finishes the run, every iteration logged once."""
    done = killed["iteration"]
    message = str(stopped)
    assert "\n" not in message and names in message, message
    assert f"stopped in iteration {done + 1}" in message and f"holds iteration {done}" in message, message
    assert f"vgaifoso train --resume {out}" in message, message
    saved = load_checkpoint(out / "checkpoint.pt")
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert saved["iteration"] == done and [r["iteration"] for r in rows] == list(range(1, done + 1))
    assert not (out / "summary.json").exists()
    resumed = make()
    resumed.restore(saved)
    assert_same_tree(resumed.engine.state_dict(), saved["engine"])
    summary = resumed.run()
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    total = resumed.cfg.num_iterations
    assert summary["iterations"] == total and [r["iteration"] for r in rows] == list(range(1, total + 1))
    assert [r["env_steps"] for r in rows] == [256 * i for i in range(1, total + 1)]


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
    """SIGKILL redis-server (AOF, appendfsync always, as deployed) as an iteration starts and start it
    again once a worker's put has met the outage (its connection reached the port; the store clients'
    retry counter moves): writers and readers reconnect with bounded backoff, the iteration and the run
    complete, and no record acknowledged before the kill is lost. (With everysec this failed once
    in CI: Redis may hold the AOF write back for up to 2 s while a background fsync runs, and still
    replies, so a SIGKILL then loses acknowledged records.)"""
    server = redis_launcher.start(appendonly=True)
    runtime = RuntimeOptions(workers=2, envs_per_worker=1, replay=server.url, run_id="redis-restart")
    t = trainer("vgaifo-so", ip_demos, tmp_path, runtime=runtime, total_steps=4 * 256)
    first = t._iteration()
    store = open_store(server.url, "redis-restart", t.engine.store.capacity)
    acknowledged = len(store)
    called: list[float] = []

    def kill_until_called():
        """Down from the iteration's start until a store client calls: the test holds the port meanwhile
        (no Redis behind it), takes the first connection, which is a worker's put at the end of its
        collection, drops it (the client retries), and starts Redis again."""
        server.proc.kill()
        server.proc.wait()
        with socket.create_server(("127.0.0.1", server.port)) as listener:
            listener.settimeout(120)
            connection, _ = listener.accept()
            connection.close()
        called.append(time.monotonic())
        server.start()

    restart = later(0.0, kill_until_called)
    second = t._iteration()
    restart.join()
    assert called, "no store call met the outage"
    # the clients' retry path ran (the metric sums the workers' and the learners' clients)
    assert second["replay_store_retries"] > first["replay_store_retries"] == 0
    lost = acknowledged + second["records_written"] - len(store)
    assert lost == 0, f"{lost} acknowledged records lost"
    assert np.isfinite(second["observer_loss"]) and second["env_steps"] == first["env_steps"] * 2
    third = t._iteration()
    assert third["replay_records"] == len(store) and np.isfinite(third["discriminator_loss"])
    assert_seqs_contiguous(store, 2)
    store.close()
    t.engine.close()


@pytest.mark.slow
def test_replay_actor_killed_mid_collection_stops_with_a_checkpoint_that_resumes(ip_demos, tmp_path, local_ray):
    """SIGKILL the embedded store's actor while the workers collect: it is not restarted (a new one would
    be empty), the workers' puts fail, and the run stops with a checkpoint of the last completed
    iteration (no learner had moved) and one line; a restored trainer continues it to the end."""
    make = lambda: trainer("vgaifo-so", ip_demos, tmp_path, total_steps=5 * 256)  # noqa: E731
    t = make()
    thread, killed = kill_when_busy(t, ray.get(t.engine._replay_actor.pid.remote()), "collection")
    with pytest.raises(RunStopped) as stopped:
        t.run()
    thread.join()
    assert killed and killed["phase_after"] == "collection", killed
    assert_stopped_then_resumed(stopped.value, killed, make, tmp_path, "the replay store actor died")


LEARNERS = {  # which learner, the engine phase it works in, and a config that lengthens that work
    "policy learner": ("policy_learner", "policy update", lambda c: {"ppo": replace(c.ppo, epochs=60)}),
    "discriminator learner": ("reward_learner", "reward update",
                              lambda c: {"discriminator": replace(c.discriminator, epochs=20)}),
    "observer learner": ("observer_learner", "reward update",
                         lambda c: {"observer": replace(c.observer, minibatches_per_epoch=8)}),
}


@pytest.mark.slow
@pytest.mark.parametrize("name", LEARNERS)
def test_learner_killed_mid_update_stops_with_a_checkpoint_that_resumes(name, ip_demos, tmp_path, local_ray):
    """SIGKILL one learner actor while it computes its update (the driver still waits on that call):
    its weights lived only in its memory, so the run stops with its last checkpoint and one line naming
    it; a restored trainer holds exactly that checkpoint's state and continues the run to the end."""
    attribute, phase, changes = LEARNERS[name]
    make = lambda: trainer("vgaifo-so", ip_demos, tmp_path, total_steps=4 * 256,  # noqa: E731
                           **changes(tiny_config("vgaifo-so")))
    t = make()
    thread, killed = kill_when_busy(t, ray.get(getattr(t.engine, attribute).pid.remote()), phase)
    with pytest.raises(RunStopped) as stopped:
        t.run()
    thread.join()
    assert killed and killed["phase_after"] == phase, killed
    assert_stopped_then_resumed(stopped.value, killed, make, tmp_path, f"the {name} died during the {phase}")


@pytest.mark.slow
def test_redis_full_mid_run_stops_with_a_checkpoint_and_nothing_half_written(ip_demos, tmp_path, local_ray,
                                                                            redis_launcher):
    """Redis reaches its maxmemory (noeviction) after the first iteration: the workers' puts are refused
    whole (the store holds exactly what it held), and the run stops with a checkpoint of iteration 1 and
    one line naming Redis's memory and the fix; with maxmemory raised, a restored trainer finishes it."""
    server = redis_launcher.start()
    runtime = RuntimeOptions(workers=2, envs_per_worker=1, replay=server.url, run_id="redis-full")
    make = lambda: trainer("vgaifo-so", ip_demos, tmp_path, runtime=runtime, total_steps=4 * 256)  # noqa: E731
    t = make()
    store = open_store(server.url, "redis-full", t.engine.store.capacity)
    held: list = []

    def fill(metrics: dict) -> None:  # after iteration 1 is logged, before its checkpoint
        if metrics["iteration"] == 1:
            with server.client() as client:
                client.config_set("maxmemory", "1mb")  # below what the records use already: full
            held.extend([len(store), store.latest_seq(0), store.latest_seq(1)])

    t.listeners.append(fill)
    with pytest.raises(RunStopped) as stopped:
        t.run()
    assert "out of memory (maxmemory reached, noeviction) during put" in str(stopped.value)
    assert "raise maxmemory" in str(stopped.value)
    assert [len(store), store.latest_seq(0), store.latest_seq(1)] == held  # the refused puts left nothing
    with server.client() as client:
        client.config_set("maxmemory", "256mb")
    assert_stopped_then_resumed(stopped.value, {"iteration": 1}, make, tmp_path,
                                f"the replay store failed during the collection: Redis at 127.0.0.1:{server.port}/0")
    assert_seqs_contiguous(store, 2)
    store.close()


def train_argv(out: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "services.cli", "train", "--serial", *extra, "--out", str(out)]


@pytest.mark.slow
def test_coordinator_killed_then_resumed_continues_the_run(ip_demos, tmp_path):
    """SIGKILL `vgaifoso train` after its second checkpoint; `--resume` continues from the checkpoint it
    left (read from the file: the kill may land between a metrics row and its checkpoint) with the same
    iteration and step counters, and metrics.jsonl reads as one run (no repeated iteration)."""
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

    # The checkpoint itself says where the run resumes: a kill between iteration k's metrics row and its
    # checkpoint leaves the one of k - 2, one after it that of k.
    checkpointed = load_checkpoint(out / "checkpoint.pt")["iteration"]
    last_even = max(r["iteration"] for r in logged if r["iteration"] % 2 == 0)
    assert checkpointed in (last_even, last_even - 2) and checkpointed >= 2

    done = subprocess.run([sys.executable, "-m", "services.cli", "train", "--serial", "--resume", str(out)],
                          cwd=REPO, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    resumed_at = [line for line in done.stderr.splitlines() if line.startswith("resumed")]
    assert resumed_at and f"at iteration {checkpointed}, {checkpointed * 256} env steps" in resumed_at[0]
    rows = [json.loads(line) for line in metrics.read_text().splitlines()]
    assert [r["iteration"] for r in rows] == list(range(1, 17))  # 4096 / 256 iterations, each once
    assert [r["env_steps"] for r in rows] == [256 * i for i in range(1, 17)]
    # the rows up to the checkpoint are the killed run's own, untouched
    assert rows[:checkpointed] == logged[:checkpointed]
    assert json.loads((out / "summary.json").read_text())["env_steps"] == 4096


@pytest.mark.slow
def test_ray_driver_killed_then_resumed_on_ray_holds_the_checkpoint_exactly(ip_demos, tmp_path):
    """SIGKILL `vgaifoso train` on Ray (the driver) while an iteration after its second checkpoint runs,
    then its Ray processes. `--resume` on Ray with --total-steps at the checkpoint's steps restores the
    engine and saves it again at once: the tree it saves (counters, every learner's weights, optimizers
    and generators) is the one it resumed from. A second `--resume` to the run's budget finishes it."""
    config = tmp_path / "tiny.toml"
    config.write_text(
        'algo = "vgaifo-so"\nseed = 3\ntotal_steps = 1536\nnum_demos = 3\neval_every = 100\ncheckpoint_every = 2\n'
        'final_eval_episodes = 2\n[ppo]\nrollout_steps = 128\nminibatches = 4\nepochs = 2\n'
        '[observer]\nminibatches_per_epoch = 2\nbatch_size = 32\nexpert_transitions_per_iteration = 256\n'
        'analysis_frames = 64\n[discriminator]\nbatch_size = 64\nepochs = 1\n')
    out = tmp_path / "run"
    cli = [sys.executable, "-m", "services.cli", "train"]
    ray_args = ["--workers", "2", "--envs-per-worker", "1", "--metrics-port", "0"]
    env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}  # a Ray of its own, never another's
    proc = subprocess.Popen([*cli, "--config", str(config), "--env", "InvertedPendulum-v5", "--demos", str(ip_demos),
                             *ray_args, "--out", str(out)], cwd=REPO, env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    metrics = out / "metrics.jsonl"
    deadline = time.monotonic() + 400
    while not (metrics.is_file() and len(metrics.read_text().splitlines()) >= 3):  # iteration 4 under way
        assert proc.poll() is None and time.monotonic() < deadline, proc.stderr.read()[-3000:]
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)  # the driver alone, as a crash would
    proc.wait()
    logged = [json.loads(line) for line in metrics.read_text().splitlines()]
    assert len(logged) < 6 and not (out / "summary.json").exists()  # it died mid-run
    time.sleep(2)
    try:
        os.killpg(proc.pid, signal.SIGKILL)  # Ray's processes that outlived their driver
    except ProcessLookupError:
        pass
    saved = load_checkpoint(out / "checkpoint.pt")
    assert saved["iteration"] in (2, 4) and saved["iteration"] <= len(logged)

    steps = saved["iteration"] * 256
    again = subprocess.run([*cli, "--resume", str(out), "--total-steps", str(steps), *ray_args], cwd=REPO, env=env,
                           capture_output=True, text=True, timeout=600)
    assert again.returncode == 0, again.stderr[-3000:]
    assert f"resumed {out} at iteration {saved['iteration']}, {steps} env steps" in again.stderr
    resaved = load_checkpoint(out / "checkpoint.pt")
    assert resaved["iteration"] == saved["iteration"]
    assert_same_tree(resaved["engine"], saved["engine"])
    assert saved["engine"]["env_steps"] == steps and "observer" in saved["engine"]["reward_learner"]["model"]

    done = subprocess.run([*cli, "--resume", str(out), "--total-steps", "1536", *ray_args], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    rows = [json.loads(line) for line in metrics.read_text().splitlines()]
    assert [r["iteration"] for r in rows] == list(range(1, 7)) and rows[-1]["env_steps"] == 1536
    assert rows[:saved["iteration"]] == logged[:saved["iteration"]]
    assert json.loads((out / "summary.json").read_text())["env_steps"] == 1536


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
