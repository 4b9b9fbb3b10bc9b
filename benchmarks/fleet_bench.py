"""Env steps per second of the rollout fleet against a bare step+render loop, per core, in one run.

The bare loop is what one process can do at best: one `PairedEnv` (the fast renderer) stepped with
uniform random actions and rendered every step. The fleet is what a run gets: `--workers`
RolloutWorkerActors on a local Ray, each stepping `--envs-per-worker` envs with the real PPO policy,
every frame written to the embedded replay store actor, weights broadcast with one `ray.put` per
round, the workers' batches returned to this driver. Policy inference, record building, the store
writes and Ray's transfers are all part of the fleet's step: that is the point.

    per-core ratio = (fleet steps/s / workers) / (bare steps/s)          target >= 0.85

On a shared machine that ratio moves with everyone else's load, so the fleet's and the bare loop's
CPU time are measured too (/proc, all threads; the fleet's counts its workers, the store actor and
this driver): the per-CPU-second ratio is the fleet's overhead whatever the load. Two more
measurements say where a shortfall comes from:
- the same RolloutWorker in this process against an EmbeddedStore, no Ray, its parts timed
  (render, physics, policy, records, store put): the worker's own overhead;
- `--workers` bare loops in parallel processes: what this machine's cores give at all right now (a
  shared machine's other load lowers the fleet and this control alike).
All of them alternate `--repeats` times and medians are reported, since this machine is noisy.
Ray starts its workers at niceness 15 (its `worker_niceness`), so next to any other busy process
they get a fraction of a core while the bare loop, at the driver's niceness, gets the whole core:
by default the workers run at this process's niceness, so that the ratio measures the fleet's own
work; `--ray-niceness` keeps Ray's default.
`--profile` adds cProfile's top functions of the in-process worker (it inflates Python-heavy parts
such as torch.distributions; the timed parts above do not).

    python benchmarks/fleet_bench.py                         # Hopper-v5, 64x64, 2 workers x 2 envs
    python benchmarks/fleet_bench.py --workers 1 --repeats 5 --json
"""

from __future__ import annotations

import argparse
import cProfile
import io
import json
import multiprocessing as mp
import os
import pstats
import statistics
import time
import uuid
from collections import defaultdict
from collections.abc import Callable
from dataclasses import replace

import vgaifoso_core  # noqa: F401  (MUJOCO_GL before mujoco)
from vgaifoso_core.config import EnvConfig, PPOConfig, TrainConfig
from vgaifoso_core.envs import PairedEnv
from vgaifoso_core.ppo import Policy

TARGET_RATIO = 0.85
"""Per-core fleet throughput over the bare loop's that the issue asks for."""

_TICK = os.sysconf("SC_CLK_TCK")


def cpu_seconds(pid: int) -> float:
    """CPU time (user + system, all threads) a process has used so far."""
    fields = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / _TICK


def children_titled(parent: int, title: str) -> list[int]:
    """Pids of `parent`'s children whose command line starts with `title` (Ray's `ray::Class` titles)."""
    found = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            stat = open(f"/proc/{entry}/stat").read().rsplit(")", 1)[1].split()
            cmdline = open(f"/proc/{entry}/cmdline", "rb").read().decode(errors="replace")
        except OSError:
            continue
        if int(stat[1]) == parent and cmdline.startswith(title):
            found.append(int(entry))
    return found


def worker_config(env_id: str, size: int, envs_per_worker: int, rollout_steps: int) -> TrainConfig:
    """A VGAIfO-SO worker config (so frames are rendered and stored), as RayEngine gives each worker."""
    env = EnvConfig(id=env_id, frame_height=size, frame_width=size, num_envs=envs_per_worker)
    return TrainConfig(algo="vgaifo-so", env=env, ppo=PPOConfig(rollout_steps=rollout_steps))


def bare_rate(env_id: str, size: int, steps: int, seed: int, barrier=None) -> tuple[float, float]:
    """(steps/s, steps per CPU-second) of step + render in this process, random actions, resets at
    episode ends (also rendered)."""
    with PairedEnv(EnvConfig(id=env_id, frame_height=size, frame_width=size), seed=seed) as env:
        env.reset()
        env.step(env.sample_action())  # warm-up: the first draw uploads textures
        if barrier is not None:
            barrier.wait()
        cpu, start = time.process_time(), time.perf_counter()
        for _ in range(steps):
            if env.step(env.sample_action()).done:
                env.reset()
        return steps / (time.perf_counter() - start), steps / (time.process_time() - cpu)


def _bare_child(env_id: str, size: int, steps: int, seed: int, barrier, results) -> None:
    results.put(bare_rate(env_id, size, steps, seed, barrier)[0])


def parallel_bare_rate(processes: int, env_id: str, size: int, steps: int, seed: int) -> float:
    """Total steps/s of `processes` bare loops started together (spawned: no GL state inherited)."""
    ctx = mp.get_context("spawn")
    barrier, results = ctx.Barrier(processes), ctx.Queue()
    children = [ctx.Process(target=_bare_child, args=(env_id, size, steps, seed + i, barrier, results))
                for i in range(processes)]
    for child in children:
        child.start()
    rates = [results.get(timeout=600) for _ in children]
    for child in children:
        child.join()
    return sum(rates)


class Fleet:
    """Rollout worker actors and the embedded store actor on a local Ray, as `RayEngine` builds them."""

    def __init__(self, cfg: TrainConfig, workers: int, seed: int, niceness: int | None):
        import ray

        from services.actors import RolloutWorkerActor, runtime_env
        from services.replay.actor import start_replay_actor

        self.ray = ray
        system = {} if niceness is None else {"worker_niceness": niceness}
        ray.init(num_cpus=workers, include_dashboard=False, runtime_env=runtime_env(), configure_logging=False,
                 log_to_driver=True, _system_config=system)
        self.cfg = cfg
        run_id = uuid.uuid4().hex[:12]
        capacity = 3 * workers * cfg.batch_steps  # later rounds evict, as in a long run
        self.store_actor, self.store = start_replay_actor(capacity, run_id)
        self.workers = [RolloutWorkerActor.options(num_cpus=1).remote(i, cfg, self.store, run_id, seed + 1000 * i)
                        for i in range(workers)]
        state_dim, action_dim = ray.get(self.workers[0].spaces.remote())
        self.weights = Policy(state_dim, action_dim, cfg.ppo).weights()
        self.version = 0
        self.records_written = 0  # by every worker in every round, warm-up included
        self.render_share = 0.0
        self.worker_pids = ray.get([w.pid.remote() for w in self.workers])
        self.worker_niceness = os.getpriority(os.PRIO_PROCESS, self.worker_pids[0])
        raylet = int(open(f"/proc/{self.worker_pids[0]}/stat").read().rsplit(")", 1)[1].split()[1])
        self.store_pids = children_titled(raylet, "ray::ReplayActor")

    def round(self) -> tuple[int, float, float]:
        """One collection by every worker in parallel, with new weights: (env steps, seconds, CPU
        seconds of the workers, the store actor and this driver together)."""
        self.version += 1
        pids = self.worker_pids + self.store_pids
        cpu_before = sum(cpu_seconds(p) for p in pids) + time.process_time()
        start = time.perf_counter()
        weights_ref = self.ray.put(replace(self.weights, version=self.version))
        parts = self.ray.get([w.collect.remote(self.cfg.ppo.rollout_steps, weights_ref) for w in self.workers])
        elapsed = time.perf_counter() - start
        cpu = sum(cpu_seconds(p) for p in pids) + time.process_time() - cpu_before
        steps = sum(p.states.shape[0] * p.states.shape[1] for p in parts)
        assert all(p.policy_version == self.version for p in parts), "a worker acted with stale weights"
        assert all(p.records_written >= p.states.shape[0] * p.states.shape[1] for p in parts), "records went missing"
        self.records_written += sum(p.records_written for p in parts)
        self.render_share = statistics.mean(p.render_seconds for p in parts) / elapsed
        self.render_ms = 1000 * sum(p.render_seconds for p in parts) / sum(p.frames_rendered for p in parts)
        return steps, elapsed, cpu

    def rate(self, rounds: int) -> tuple[float, float]:
        """(steps/s, steps per CPU-second) over `rounds` collections."""
        timed = [self.round() for _ in range(rounds)]
        steps = sum(n for n, _, _ in timed)
        return steps / sum(s for _, s, _ in timed), steps / sum(c for _, _, c in timed)

    def store_size(self) -> int:
        return self.ray.get(self.store_actor.size.remote())

    def close(self) -> None:
        for actor in [*self.workers, self.store_actor]:
            self.ray.kill(actor)
        self.ray.shutdown()


class _Timed:
    """Wraps a bound method and adds its wall time to `totals[label]` (about a microsecond per call)."""

    def __init__(self, method: Callable, label: str, totals: dict[str, float]):
        self.method, self.label, self.totals = method, label, totals

    def __call__(self, *args, **kwargs):
        start = time.perf_counter()
        try:
            return self.method(*args, **kwargs)
        finally:
            self.totals[self.label] += time.perf_counter() - start


class LocalWorker:
    """A plain RolloutWorker in this process writing to an EmbeddedStore, with its parts timed."""

    PARTS = ("render", "physics", "policy", "records", "store_put")

    def __init__(self, cfg: TrainConfig, seed: int):
        from services.replay.embedded import EmbeddedStore
        from services.rollout_worker import RolloutWorker

        self.cfg = cfg
        self.store = EmbeddedStore(3 * cfg.batch_steps, "local")
        self.worker = RolloutWorker(0, cfg, self.store, "local", seed)
        self.totals: dict[str, float] = defaultdict(float)
        for env in self.worker.collector.envs:
            env.renderer.render = _Timed(env.renderer.render, "render", self.totals)
            env.env.step = _Timed(env.env.step, "physics", self.totals)  # the Gymnasium env: physics + its checks
        self.worker.policy.act = _Timed(self.worker.policy.act, "policy", self.totals)
        self.worker._records = _Timed(self.worker._records, "records", self.totals)
        self.store.put = _Timed(self.store.put, "store_put", self.totals)
        self.worker.collect(cfg.ppo.rollout_steps, self.worker.policy.weights())  # warm-up
        self.totals.clear()
        self.wall = 0.0

    def rate(self, rounds: int) -> tuple[float, float]:
        """(steps/s, steps per CPU-second) over `rounds` collections."""
        cpu, start = time.process_time(), time.perf_counter()
        for _ in range(rounds):
            self.worker.collect(self.cfg.ppo.rollout_steps)
        elapsed, cpu = time.perf_counter() - start, time.process_time() - cpu
        self.wall += elapsed
        steps = rounds * self.cfg.batch_steps
        return steps / elapsed, steps / cpu

    def shares(self) -> dict[str, float]:
        """Fraction of the worker's wall time in each part; `other` is the collector's own bookkeeping."""
        out = {part: self.totals[part] / self.wall for part in self.PARTS}
        out["other"] = 1.0 - sum(out.values())
        return out

    def profile(self, rounds: int, top: int) -> str:
        profiler = cProfile.Profile()
        profiler.enable()
        for _ in range(rounds):
            self.worker.collect(self.cfg.ppo.rollout_steps)
        profiler.disable()
        text = io.StringIO()
        pstats.Stats(profiler, stream=text).sort_stats("tottime").print_stats(top)
        return text.getvalue()

    def close(self) -> None:
        self.worker.close()


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="Hopper-v5", help="Gymnasium MuJoCo env id")
    parser.add_argument("--size", type=int, default=64, help="square frame size in pixels")
    parser.add_argument("--workers", type=int, default=2, help="rollout worker actors (and Ray CPUs)")
    parser.add_argument("--envs-per-worker", type=int, default=2)
    parser.add_argument("--rollout-steps", type=int, default=256, help="steps per env per collection")
    parser.add_argument("--rounds", type=int, default=2, help="timed collections per fleet measurement")
    parser.add_argument("--bare-steps", type=int, default=1000, help="steps per bare-loop measurement")
    parser.add_argument("--repeats", type=int, default=3, help="measurement cycles (medians reported)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--ray-niceness", action="store_true",
                        help="leave Ray's workers at Ray's own niceness (15) instead of this process's: on a "
                             "shared machine they then lose the CPU to any other work, which this ratio is not about")
    parser.add_argument("--profile", action="store_true", help="print cProfile's top functions of a worker")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    args = parser.parse_args(argv)

    cfg = worker_config(args.env, args.size, args.envs_per_worker, args.rollout_steps)
    load_before = os.getloadavg()[0]
    runs: dict[str, list[float]] = defaultdict(list)
    local = LocalWorker(cfg, args.seed)
    fleet = Fleet(cfg, args.workers, args.seed, None if args.ray_niceness else os.nice(0))
    try:
        fleet.round()  # warm-up: actors' first draws, the first ray.put
        for _ in range(args.repeats):
            for name, (rate, per_cpu) in (
                    ("bare", bare_rate(args.env, args.size, args.bare_steps, args.seed)),
                    ("fleet", fleet.rate(args.rounds)),
                    ("local_worker", local.rate(max(1, args.bare_steps // cfg.batch_steps)))):
                runs[name].append(rate)
                runs[f"{name}_per_cpu_s"].append(per_cpu)
            runs["fleet_render_share"].append(fleet.render_share)
            runs["fleet_render_ms"].append(fleet.render_ms)
            runs["bare_parallel"].append(parallel_bare_rate(args.workers, args.env, args.size, args.bare_steps,
                                                            args.seed))
        store_size, records_written = fleet.store_size(), fleet.records_written
    finally:
        fleet.close()
    shares = local.shares()
    top = local.profile(1, 15) if args.profile else None
    local.close()
    med = {k: statistics.median(v) for k, v in runs.items()}
    w = args.workers
    ratio = med["fleet"] / w / med["bare"]
    result: dict = {
        "env": args.env, "size": args.size, "workers": w, "envs_per_worker": args.envs_per_worker,
        "bare_steps_per_s": round(med["bare"], 1), "fleet_steps_per_s": round(med["fleet"], 1),
        "fleet_steps_per_s_per_worker": round(med["fleet"] / w, 1), "per_core_ratio": round(ratio, 3),
        "target": TARGET_RATIO, "meets_target": ratio >= TARGET_RATIO,
        "bare_steps_per_cpu_s": round(med["bare_per_cpu_s"], 1),
        "fleet_steps_per_cpu_s": round(med["fleet_per_cpu_s"], 1),
        "per_cpu_second_ratio": round(med["fleet_per_cpu_s"] / med["bare_per_cpu_s"], 3),
        "local_worker_steps_per_s": round(med["local_worker"], 1),
        "local_worker_steps_per_cpu_s": round(med["local_worker_per_cpu_s"], 1),
        "local_worker_shares": {k: round(v, 3) for k, v in shares.items()},
        "bare_parallel_steps_per_s": round(med["bare_parallel"], 1),
        "fleet_render_share": round(med["fleet_render_share"], 3),
        "fleet_render_ms_per_frame": round(med["fleet_render_ms"], 2), "store_records": store_size,
        "records_written": records_written,
        "runs": {k: [round(x, 3) for x in v] for k, v in runs.items()},
        "worker_niceness": fleet.worker_niceness, "bare_niceness": os.nice(0),
        "cpu_count": os.cpu_count(), "load_average_before": round(load_before, 2),
        "load_average_after": round(os.getloadavg()[0], 2),
    }
    if args.json:
        print(json.dumps(result))
        return result
    r = result
    print(f"{args.env} at {args.size}x{args.size}: {w} workers x {args.envs_per_worker} envs, {args.rollout_steps} "
          f"steps per env per collection, {args.repeats} repeats; load average {load_before:.2f} before, "
          f"{r['load_average_after']:.2f} after, on {os.cpu_count()} CPUs; niceness: workers "
          f"{fleet.worker_niceness}, bare loops {os.nice(0)}")
    print(f"  {'':34} {'steps/s':>8} {'per CPU-s':>10}   runs (steps/s)")
    print(f"  {'bare step+render, 1 process':34} {med['bare']:8.1f} {med['bare_per_cpu_s']:10.1f}   "
          f"{[round(x, 1) for x in runs['bare']]}")
    print(f"  {'fleet (policy, render, store)':34} {med['fleet']:8.1f} {med['fleet_per_cpu_s']:10.1f}   "
          f"{[round(x, 1) for x in runs['fleet']]}")
    print(f"  {'fleet per worker':34} {med['fleet'] / w:8.1f}")
    verdict = "meets" if ratio >= TARGET_RATIO else "BELOW"
    print(f"  per-core ratio:                 {ratio:6.3f}  ({verdict} the {TARGET_RATIO} target)")
    print(f"  per-CPU-second ratio:           {r['per_cpu_second_ratio']:6.3f}  (fleet's steps per CPU-second of "
          f"workers + store actor + driver, over the bare loop's: the overhead, whatever the load)")
    print("where the time goes:")
    print(f"  fleet rounds: rendering {100 * med['fleet_render_share']:.0f}% of a worker's round, "
          f"{med['fleet_render_ms']:.2f} ms per frame")
    print(f"  worker in-process, no Ray:      {med['local_worker']:6.1f} steps/s, "
          f"{med['local_worker_per_cpu_s']:.1f} per CPU-s; its time: "
          + ", ".join(f"{k} {100 * v:.0f}%" for k, v in r["local_worker_shares"].items()))
    print(f"  {w} bare loops in parallel:      {med['bare_parallel']:6.1f} steps/s = "
          f"{med['bare_parallel'] / w / med['bare']:.3f} per process of one alone (the cores this machine gives now)")
    if top:
        print(top)
    return result


if __name__ == "__main__":
    main()
