"""Where an iteration's time goes, against what each phase costs alone, in one run on one machine.

Measures, on the same config (configs/main.toml's, or --config), one after the other:
- the bare cost of each phase: the step+render loop of one env, the observer's CNN training step at
  the configured batch and its inference, a discriminator update and a PPO update, on arrays made up
  front (no replay, no store, no Ray), with the learners' thread count, right before each engine;
- the serial engine's iterations and the Ray engine's (2 workers x 2 envs), with each engine's start;
- VGAIfO-SO's env steps/s against GAIfO's on Hopper-v5 (the same engine, runtime and iterations);
- FastRenderer against Gymnasium's renderer on Hopper-v5 (`render_bench`).
Each pipeline phase is printed as its rate over the bare rate (1.0: no overhead), and the engines'
end-to-end env steps/s as a ratio. These machines are noisy: compare the ratios of one run.

    python benchmarks/pipeline_bench.py                     # about 6 minutes on 2 cores
    python benchmarks/pipeline_bench.py --iterations 2 --json
    python benchmarks/pipeline_bench.py --schedule overlap  # the Ray engine's overlapped schedule
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import vgaifoso_core  # noqa: F401  (MUJOCO_GL before mujoco)
import numpy as np
import torch

from vgaifoso_core import config as config_mod
from vgaifoso_cli.commands import default_demos
from vgaifoso_core.config import TrainConfig
from vgaifoso_core.algorithms import algorithm
from vgaifoso_core.demos import load_demo_video, load_expert_states
from vgaifoso_core.discriminator import Discriminator
from vgaifoso_core.envs import PairedEnv
from vgaifoso_core.observer import StateObserver
from vgaifoso_core.ppo import PPOBatch, PPOLearner
from vgaifoso_core.seeding import learner_threads
from vgaifoso_core.trainer import ImitationTrainer

sys.path.insert(0, str(Path(__file__).resolve().parent))
from render_bench import gymnasium_fps, ours_fps  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def _rate(work: float, fn, repeats: int = 2) -> float:
    """Best of `repeats` timings of fn(), as work per second (the first also warms caches up)."""
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return work / best


def bare_costs(cfg: TrainConfig, state_dim: int, action_dim: int, threads: int) -> dict[str, float]:
    """Each phase alone, on arrays made up front: steps/s, samples/s or frames/s."""
    env_cfg = cfg.env
    out: dict[str, float] = {}
    with PairedEnv(env_cfg, seed=0) as env:
        env.reset()

        def loop(n=512):
            for _ in range(n):
                if env.step(env.sample_action()).done:
                    env.reset()

        out["step_render"] = _rate(512, loop)
    torch.set_num_threads(threads)
    ocfg = cfg.observer
    rng = np.random.default_rng(0)
    channels = 3 * env_cfg.frame_stack
    n = ocfg.batch_size * 8
    frames = rng.integers(0, 256, (n, env_cfg.frame_height, env_cfg.frame_width, channels), dtype=np.uint8)
    states = rng.normal(size=(n, state_dim))
    observer = StateObserver(channels, env_cfg.frame_height, env_cfg.frame_width, state_dim, ocfg)
    observer.observe_states(states)
    b = ocfg.batch_size
    out["observer_train"] = _rate(n, lambda: [observer.train_step(frames[i:i + b], states[i:i + b])
                                              for i in range(0, n, b)])
    out["observer_infer"] = _rate(n, lambda: observer.predict(frames))
    dcfg = cfg.discriminator
    disc = Discriminator.over_states(state_dim, dcfg, torch.device("cpu"))
    imitator = rng.normal(size=(cfg.batch_steps, 2 * state_dim))
    expert = rng.normal(size=(ocfg.expert_transitions_per_iteration, 2 * state_dim))
    out["discriminator"] = _rate(1, lambda: disc.update(imitator, expert, rng))
    torch.set_num_threads(cfg.torch_threads)
    steps, envs = cfg.ppo.rollout_steps, env_cfg.num_envs
    learner = PPOLearner(state_dim, action_dim, cfg.ppo, envs, torch.device("cpu"))
    s = rng.normal(size=(steps, envs, state_dim))
    batch = PPOBatch(s, s, rng.normal(size=(steps, envs, action_dim)), np.full((steps, envs), -1.0),
                     np.zeros((steps, envs)), np.zeros((steps, envs), bool), np.zeros((steps, envs), bool))
    out["ppo"] = _rate(1, lambda: learner.update(batch, np.ones((steps, envs)), 0.0))
    return out


def _demos(cfg: TrainConfig):
    path = default_demos(cfg.env)
    video = load_demo_video(path, expect=cfg.env)
    purpose = algorithm(cfg.algo).expert_states  # the benchmark runs vgaifo-so and gaifo, which both read them
    return video, load_expert_states(path, video, purpose)


def engine_run(cfg: TrainConfig, iterations: int, ray_workers: int | None, envs_per_worker: int = 2) -> dict:
    """`iterations` iterations after one warm-up, on the serial engine (ray_workers None) or on Ray;
    the engine's start in seconds, env steps/s and the mean of each phase's metric over the iterations."""
    factory = None
    if ray_workers is not None:
        from services.coordinator import RayEngine, RuntimeOptions

        factory = functools.partial(RayEngine, runtime=RuntimeOptions(workers=ray_workers, envs_per_worker=envs_per_worker))
        cfg = replace(cfg, env=replace(cfg.env, num_envs=ray_workers * envs_per_worker))
    video, states = _demos(cfg)
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        trainer = ImitationTrainer(cfg, video, states, Path(tmp), log=lambda _line: None, engine_factory=factory)
        started = time.perf_counter() - start
        try:
            trainer._iteration()  # warm-up: first calls, allocator growth, a full replay of one batch
            rows, begin = [], time.perf_counter()
            for _ in range(iterations):
                rows.append(trainer._iteration())
            wall = time.perf_counter() - begin
        finally:
            trainer.engine.close()
    mean = {k: float(np.mean([r[k] for r in rows if k in r])) for k in rows[-1] if isinstance(rows[-1][k], (int, float))}
    return {"start_s": started, "steps_per_s": iterations * cfg.batch_steps / wall, "iteration_s": wall / iterations,
            "phases": mean}


def _per_s(phases: dict, work_key: str | None, work: float | None, time_key: str) -> float | None:
    seconds = phases.get(time_key)
    amount = phases.get(work_key) if work_key else work
    return amount / seconds if seconds and amount else None


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default=str(REPO / "configs" / "main.toml"), help="run config (default: the main job's)")
    p.add_argument("--iterations", type=int, default=3, help="iterations timed per engine, after one warm-up")
    p.add_argument("--schedule", choices=config_mod.SCHEDULES, default=None, help="the Ray engine's schedule (default: the config's)")
    p.add_argument("--skip-hopper", action="store_true", help="leave out the Hopper-v5 algorithm comparison")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    args = p.parse_args(argv)
    if args.iterations < 1:
        p.error("--iterations must be at least 1")
    cfg = config_mod.load_toml(args.config)
    cfg = replace(cfg, stop_at_normalized_return=0.0, eval_every=10**6, checkpoint_every=10**6,
                  total_steps=100 * cfg.batch_steps, algo="vgaifo-so")
    ray_cfg = cfg if args.schedule is None else replace(cfg, schedule=args.schedule)
    log = (lambda line: print(line, file=sys.stderr, flush=True))

    with PairedEnv(cfg.env, seed=0) as env:
        state_dim, action_dim = env.state_dim, env.action_dim
    threads = learner_threads(cfg.learner_threads, overlapped=False)
    # Each engine's phases against bare costs measured right before it: this machine's speed drifts over
    # minutes, and a ratio to a bare cost of another minute says more about the drift than the pipeline.
    log(f"bare phases ({cfg.env.id}, learners on {threads} thread(s)), then the serial engine ...")
    bare_before = {"serial": bare_costs(cfg, state_dim, action_dim, threads)}
    serial = engine_run(cfg, args.iterations, None)
    log(f"bare phases again, then the Ray engine, 2 workers x 2 envs, schedule {ray_cfg.schedule} ...")
    bare_before["ray"] = bare_costs(cfg, state_dim, action_dim, threads)
    on_ray = engine_run(ray_cfg, args.iterations, 2)
    bare = {k: (bare_before["serial"][k] + bare_before["ray"][k]) / 2 for k in bare_before["ray"]}

    result: dict[str, float | str | None] = {"env": cfg.env.id, "schedule": ray_cfg.schedule, "learner_threads": threads}
    for name, run in (("serial", serial), ("ray", on_ray)):
        ph, near = run["phases"], bare_before[name]
        obs_train = _per_s(ph, None, cfg.observer.epochs * cfg.observer.minibatches_per_epoch * cfg.observer.batch_size,
                           "time_observer_train_s")
        obs_infer = _per_s(ph, "observer_inference_frames", None, "time_observer_inference_s")
        result.update({
            f"{name}_steps_per_s": run["steps_per_s"], f"{name}_iteration_s": run["iteration_s"],
            f"{name}_start_s": run["start_s"],
            f"{name}_rollout_steps_per_s": _per_s(ph, None, cfg.batch_steps, "time_rollout_s"),
            f"{name}_observer_train_over_bare": obs_train / near["observer_train"] if obs_train else None,
            f"{name}_observer_infer_over_bare": obs_infer / near["observer_infer"] if obs_infer else None,
            f"{name}_discriminator_over_bare": (1 / ph["time_discriminator_s"]) / near["discriminator"]
            if ph.get("time_discriminator_s") else None,
            f"{name}_ppo_over_bare": (1 / ph["time_ppo_s"]) / near["ppo"] if ph.get("time_ppo_s") else None,
            **{f"{name}_bare_{k}": v for k, v in near.items()},
            **{f"{name}_time_{k[5:]}": v for k, v in ph.items() if k.startswith("time_")},
        })
    workers_cores = 2  # the Ray run's workers step on one core each
    result.update({
        **{f"bare_{k}": v for k, v in bare.items()},
        "ray_over_serial": on_ray["steps_per_s"] / serial["steps_per_s"],
        "observer_train_over_bare": result["ray_observer_train_over_bare"],
        "observer_infer_over_bare": result["ray_observer_infer_over_bare"],
        "rollout_over_bare": (result["ray_rollout_steps_per_s"] or 0) / (workers_cores * bare_before["ray"]["step_render"]),
        "ray_start_over_serial_s": on_ray["start_s"] - serial["start_s"],
    })
    if not args.skip_hopper:
        hopper = config_mod.load_toml(REPO / "configs" / "hopper.toml")
        hopper = replace(hopper, eval_every=10**6, checkpoint_every=10**6, total_steps=100 * hopper.batch_steps)
        rates = {}
        for algo in ("vgaifo-so", "gaifo"):
            log(f"Hopper-v5 {algo}, Ray engine ...")
            rates[algo] = engine_run(replace(hopper, algo=algo, schedule=ray_cfg.schedule), args.iterations, 2)["steps_per_s"]
        result.update({"hopper_vgaifoso_steps_per_s": rates["vgaifo-so"], "hopper_gaifo_steps_per_s": rates["gaifo"],
                       "vgaifoso_over_gaifo_hopper": rates["vgaifo-so"] / rates["gaifo"]})
    log("renderers on Hopper-v5 ...")
    ours, theirs = ours_fps("Hopper-v5", 300, 64, 0), gymnasium_fps("Hopper-v5", 60, 64, 0)
    result.update({"render_fast_hopper_fps": ours, "render_gymnasium_hopper_fps": theirs,
                   "render_over_gymnasium_hopper": ours / theirs})

    if args.json:
        finite = lambda v: v if isinstance(v, str) or v is None or np.isfinite(v) else None  # noqa: E731  (no NaN in JSON)
        print(json.dumps({k: finite(v) for k, v in result.items()}))
        return 0
    fmt = lambda v: "-" if v is None else f"{v:.2f}"  # noqa: E731
    print(f"{cfg.env.id}, {cfg.batch_steps} steps per iteration, learners on {threads} thread(s), "
          f"Ray schedule {ray_cfg.schedule}")
    print(f"{'phase':24s} {'bare (mean)':>12s} {'serial/bare':>12s} {'ray/bare':>10s}   (each engine against the bare run just before it)")
    rows = [("step+render (steps/s)", "step_render", "rollout"), ("observer train (samples/s)", "observer_train", "observer_train"),
            ("observer infer (frames/s)", "observer_infer", "observer_infer"), ("discriminator (updates/s)", "discriminator", "discriminator"),
            ("PPO (updates/s)", "ppo", "ppo")]
    for label, bare_key, key in rows:
        if key == "rollout":  # serial steps all envs on one core, Ray on two
            s_ratio = (result["serial_rollout_steps_per_s"] or 0) / bare_before["serial"][bare_key]
            r_ratio = result["rollout_over_bare"]
        else:
            s_ratio, r_ratio = result[f"serial_{key}_over_bare"], result[f"ray_{key}_over_bare"]
        print(f"{label:26s} {bare[bare_key]:10.1f} {fmt(s_ratio):>12s} {fmt(r_ratio):>10s}")
    print(f"end to end: serial {serial['steps_per_s']:.0f} env steps/s ({serial['iteration_s']:.2f} s/iteration), "
          f"Ray {on_ray['steps_per_s']:.0f} ({on_ray['iteration_s']:.2f} s/iteration): Ray/serial {result['ray_over_serial']:.2f}")
    print(f"engine start: serial {serial['start_s']:.1f} s, Ray {on_ray['start_s']:.1f} s "
          f"(+{result['ray_start_over_serial_s']:.1f} s)")
    if not args.skip_hopper:
        print(f"Hopper-v5 on Ray: VGAIfO-SO {result['hopper_vgaifoso_steps_per_s']:.0f} env steps/s, GAIfO "
              f"{result['hopper_gaifo_steps_per_s']:.0f}: {result['vgaifoso_over_gaifo_hopper']:.2f}")
    print(f"renderer, Hopper-v5 64x64: FastRenderer {ours:.0f} frames/s, Gymnasium {theirs:.1f}: "
          f"{result['render_over_gymnasium_hopper']:.1f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
