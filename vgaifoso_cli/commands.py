"""The `vgaifoso` command line: experts, demos, training and evaluation.

Every user error ends in one line on stderr naming the problem and the fix, and exit status 2.
"""

from __future__ import annotations

import argparse
import faulthandler
import hashlib
import io
import json
import sys
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

from vgaifoso_core import config as config_mod
from vgaifoso_core import inputs
from vgaifoso_core.algorithms import ALGORITHMS, algorithm
from vgaifoso_core.strict_json import dumps as json_line
from vgaifoso_core.checkpoint import CheckpointError
from vgaifoso_core.config import ConfigError, EnvConfig, TrainConfig
from vgaifoso_core.demos import (DemoError, check_demos_target, frames_sha256, load_demo_video, load_expert_states,
                    save_demos, states_path_for)
from vgaifoso_core.divergence import TrainingDiverged
from vgaifoso_core.faults import RunStopped
from vgaifoso_core.inputs import UsageError, config_assignment, config_integer, integer, real
from vgaifoso_demonstrators.minari_demos import DEFAULT_TOLERANCE  # Minari itself is imported only by the commands that use it
from vgaifoso_core.paths import REPO_ROOT, cache_dir, cache_entry_lock, safe_name
from vgaifoso_experiments.run_lock import hold_run_lock
from vgaifoso_core.run_folder import SUMMARY_FILE, RunFolder

EXPERT_CONFIGS = REPO_ROOT / "configs" / "experts"
DEFAULT_DEMO_EPISODES = 20  # the paper's largest demo count, so 1/5/10/20 all come from one recording


def _log(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


def _load_config(path: str | None, base: TrainConfig | None = None) -> TrainConfig:
    return config_mod.load_toml(path, base) if path else (base or TrainConfig())


def _with_overrides(cfg: TrainConfig, args: argparse.Namespace) -> TrainConfig:
    """The config file's values, then `--set`'s keys, then the dedicated flags (--seed, --env, ...)."""
    if getattr(args, "set", None):
        cfg = config_mod.from_assignments(args.set, cfg)
    changes = {}
    for flag, key in (("total_steps", "total_steps"), ("seed", "seed"), ("algo", "algo"), ("num_demos", "num_demos"),
                      ("device", "device")):
        value = getattr(args, flag, None)
        if value is not None:
            changes[key] = value
    if getattr(args, "env", None):
        changes["env"] = replace(cfg.env, id=args.env)
    return replace(cfg, **changes)


# -- expert --------------------------------------------------------------------------------------


def cmd_expert_train(args: argparse.Namespace) -> int:
    from vgaifoso_core.envs import make_env
    from vgaifoso_demonstrators.experts import expert_path, train_expert

    preset = EXPERT_CONFIGS / f"{safe_name(args.env, 'env id')}.toml"
    base = config_mod.load_toml(preset) if preset.is_file() and not args.config else None
    cfg = _with_overrides(_load_config(args.config, base), args)
    out = inputs.output_folder("--out", args.out) if args.out else expert_path(cfg.env.id)
    make_env(cfg.env).close()  # an unknown env id fails here, before anything is written
    _log(f"training a {cfg.expert_algo.upper()} expert for {cfg.env.id}: {cfg.total_steps} steps, seed {cfg.seed} -> {out}")
    meta = train_expert(cfg, out, log=_log)
    print(json_line({k: meta[k] for k in ("env", "mean_return", "std_return", "training_steps", "wall_time_s")}))
    return 0


def cmd_expert_eval(args: argparse.Namespace) -> int:
    from vgaifoso_demonstrators.experts import evaluate_expert, load_expert

    expert = load_expert(args.env, Path(args.experts) if args.experts else None)
    result = evaluate_expert(expert, args.episodes, seed=args.seed)
    out = {"env": args.env, "mean_return": result.mean_return, "std_return": result.std_return,
           "episodes": args.episodes}
    print(json_line(out) if args.json else f"{args.env}: mean return {result.mean_return:.1f} +- {result.std_return:.1f} "
          f"over {args.episodes} episodes")
    return 0


# -- demos ---------------------------------------------------------------------------------------


def record_to_file(env_cfg: EnvConfig, episodes: int, out: Path, seed: int, overwrite: bool = False) -> Path:
    from vgaifoso_demonstrators.experts import load_expert, record_demos

    expert = load_expert(env_cfg.id)
    _log(f"recording {episodes} demos of the {env_cfg.id} expert at {env_cfg.frame_height}x{env_cfg.frame_width} -> {out}")
    video, states = record_demos(expert.act, env_cfg, episodes, seed, log=_log)
    return save_demos(out, video, states, overwrite=overwrite)


def cmd_demos_record(args: argparse.Namespace) -> int:
    out = _demos_out(args, with_states=True)
    env_cfg = _demos_env(args)
    path = record_to_file(env_cfg, args.episodes, out, args.seed, overwrite=args.overwrite)
    video = load_demo_video(path, expect=env_cfg)
    print(json_line({"video": str(path), "expert_states": str(states_path_for(path)),
                      "episodes": video.num_episodes, "mean_return": video.mean_return, "frames": video.num_frames}))
    return 0


def _demos_out(args: argparse.Namespace, with_states: bool) -> Path:
    """The demos commands' --out, checked before anything is read or rendered."""
    out = inputs.output_file("--out", args.out, suffix=".npz")
    return check_demos_target(out, args.overwrite, with_states=with_states, env_id=args.env)


def _demos_env(args: argparse.Namespace) -> EnvConfig:
    """The env and frame setup demos are made for (--config's [env], --env, --frame-size), checked as a
    config's (the frame size through TrainConfig), and the env made once: an unknown id fails here,
    before any expert, dataset or video is read."""
    from vgaifoso_core.envs import make_env

    cfg = _with_overrides(_load_config(args.config), args)
    if args.frame_size is not None:
        cfg = replace(cfg, env=replace(cfg.env, frame_height=args.frame_size, frame_width=args.frame_size))
    safe_name(cfg.env.id, "env id")  # it names the expert's folder: no path in it
    make_env(cfg.env).close()
    return cfg.env


def cmd_demos_from_minari(args: argparse.Namespace) -> int:
    from vgaifoso_demonstrators.minari_demos import exported_record, open_dataset, rebuild_dataset, video_from_export

    out = _demos_out(args, with_states=True)
    env_cfg = _demos_env(args)
    dataset = open_dataset(args.dataset)
    if exported_record(dataset) is not None:  # frames already: our own video demos, written by to-minari
        video = video_from_export(dataset, args.dataset)
        if video.env_id != env_cfg.id:
            raise DemoError(f"DATASET {args.dataset} holds demos of {video.env_id} but --env is {env_cfg.id}: "
                            f"pass --env {video.env_id}")
        save_demos(out, video, overwrite=args.overwrite)
        load_demo_video(out, expect=replace(env_cfg, frame_height=video.frame_height, frame_width=video.frame_width,
                                            frame_stack=video.frame_stack))
        print(json_line({"video": str(out), "expert_states": None, "episodes": video.num_episodes,
                          "mean_return": video.mean_return, "frames": video.num_frames, "rebuilt": False}))
        return 0
    _log(f"rebuilding {args.dataset} in {env_cfg.id} and filming it at {env_cfg.frame_height}x{env_cfg.frame_width} -> {out}")
    rebuilt = rebuild_dataset(dataset, env_cfg, args.dataset, tolerance=args.tolerance,
                              drop_drifting=args.drop_drifting, episodes=args.episodes, log=_log)
    save_demos(out, rebuilt.video, rebuilt.states, overwrite=args.overwrite)
    video = load_demo_video(out, expect=env_cfg)
    print(json_line({"video": str(out), "expert_states": str(states_path_for(out)), "episodes": video.num_episodes,
                      "mean_return": video.mean_return, "frames": video.num_frames, "rebuilt": True,
                      "max_drift": max(c.max_drift for c in rebuilt.checks), "tolerance": args.tolerance,
                      "checks": [c.as_dict() for c in rebuilt.checks],
                      "dropped": [c.as_dict() for c in rebuilt.dropped]}))
    return 0


def cmd_demos_to_minari(args: argparse.Namespace) -> int:
    from vgaifoso_demonstrators.minari_demos import export_minari, open_dataset

    out = Path(args.out)
    if out.exists():
        raise ValueError(f"--out {out} already exists: choose a new folder (nothing was written)")
    video = load_demo_video(Path(args.demos))
    export_minari(video, out, args.dataset_id)
    dataset = open_dataset(str(out))
    print(json_line({"dataset": str(out), "dataset_id": dataset.id, "episodes": dataset.total_episodes,
                      "steps": dataset.total_steps, "frames": video.num_frames, "actions": "missing (NaN)"}))
    return 0


def _numbers(text: str, flag: str, kind: type) -> list:
    try:
        return [kind(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise ValueError(f"{flag} {text}: expected comma-separated numbers") from None


def cmd_demos_import(args: argparse.Namespace) -> int:
    import imageio.v2 as imageio

    from vgaifoso_demonstrators.video_import import VIEWPOINT_WARNING, check_video_paths, import_videos, viewpoint_sheet

    out = _demos_out(args, with_states=False)
    env_cfg = _demos_env(args)
    sheet = out.with_name(out.name[:-4] + ".viewpoint.png")
    paths = [Path(v) for v in args.videos]
    check_video_paths(paths)
    returns = _numbers(args.demo_return, "--demo-return", float)
    starts = _numbers(args.episode_starts, "--episode-starts", int) if args.episode_starts else None
    video = import_videos(paths, env_cfg, returns, starts)
    save_demos(out, video, overwrite=args.overwrite)
    imageio.imwrite(sheet, viewpoint_sheet(video, env_cfg))
    _log(VIEWPOINT_WARNING.format(env=env_cfg.id, sheet=sheet))
    print(json_line({"video": str(out), "viewpoint": str(sheet), "episodes": video.num_episodes,
                      "episode_lengths": list(video.episode_lengths), "frames": video.num_frames,
                      "mean_return": video.mean_return}))
    return 0


def default_demos_path(env_cfg: EnvConfig) -> Path:
    """Where the cache keeps the shipped expert's demos for this env and frame setup."""
    key = json.dumps(config_mod.to_dict(replace(env_cfg, num_envs=1, fixed_horizon=False)), sort_keys=True)
    digest = hashlib.sha256(key.encode()).hexdigest()[:10]
    return cache_dir() / "demos" / f"{safe_name(env_cfg.id)}-{digest}-n{DEFAULT_DEMO_EPISODES}.npz"


def default_demos(env_cfg: EnvConfig) -> Path:
    """Demos of the shipped expert for this env and frame setup, recorded once and cached."""
    path = default_demos_path(env_cfg)
    if not path.is_file():
        with cache_entry_lock(path, _log):
            if not path.is_file():  # another process may have recorded it while this one waited
                # Overwrite: under the lock nobody else writes here, and a recording killed between
                # its two files left a states file without its video.
                record_to_file(env_cfg, DEFAULT_DEMO_EPISODES, path, seed=2024, overwrite=True)
    return path


# -- train / eval --------------------------------------------------------------------------------


EPISODES = integer(1, 100_000)
"""--episodes of the commands that play episodes."""
SEED = config_integer("seed")
"""--seed of every command: the config key's range (numpy's 32 bits)."""

CHECKPOINT_KEYS = ("config", "iteration", "wall_time_s", "engine")  # what `ImitationTrainer.restore` reads


def _not_a_run(out: Path) -> ValueError:
    return ValueError(f"--resume {out}: not a run folder with a checkpoint, so nothing to resume; pass a folder "
                      "that `vgaifoso train` wrote, or drop --resume to start a new run")


def resumed_engine(args: argparse.Namespace) -> str | None:
    """The engine ("serial" or "ray") of the run that --resume names, None if there is none to read
    (cmd_train then says what is wrong with the folder)."""
    resume = getattr(args, "resume", None)
    try:
        return RunFolder(resume).engine() if resume else None
    except (OSError, ValueError, AttributeError):
        return None


def budget_extension_warning(old: TrainConfig, new: TrainConfig, iteration: int) -> str:
    """What a larger budget does to PPO's annealed learning rate at the resume point. On
    InvertedDoublePendulum the runs trained on this way collapsed within a few dozen iterations of
    the jump, as the rate jumped back up (a retired report, docs/results/retired.md)."""
    from vgaifoso_core.ppo import annealed_learning_rate

    base = old.ppo.learning_rate
    before = annealed_learning_rate(base, iteration / old.num_iterations)
    after = annealed_learning_rate(base, iteration / new.num_iterations)
    return (f"warning: PPO's learning rate anneals to the run's end, so the new budget of {new.total_steps} steps "
            f"moves it at iteration {iteration} from {before:.3g} to {after:.3g} ({after / base:.0%} of its start). "
            "A policy tuned at the low rate can fall after such a jump; for results comparable with runs trained "
            "for the larger budget from the start, start a new run with it.")


def cmd_train(args: argparse.Namespace, engine_factory=None, listeners=None, engine_kind: str = "serial") -> int:
    """Train (or resume) one run. The services CLI passes the Ray engine and the metrics exporter.
    The run folder is locked from before its first read to the end (vgaifoso_experiments/run_lock.py)."""
    from vgaifoso_core.envs import make_env

    new_cfg = None
    if getattr(args, "resume", None):
        out = Path(args.resume)
        if not out.is_dir():
            raise _not_a_run(out)
    else:
        new_cfg = _with_overrides(_load_config(args.config), args)
        out = Path(args.out) if args.out else \
            REPO_ROOT / "runs" / f"{new_cfg.algo}-{new_cfg.env.id}-s{new_cfg.seed}-{time.strftime('%Y%m%d-%H%M%S')}"
        inputs.output_folder("--out", out)
        make_env(new_cfg.env).close()
    with hold_run_lock(out):
        return _train(args, out, new_cfg, engine_factory, listeners, engine_kind)


def _train(args: argparse.Namespace, out: Path, new_cfg: TrainConfig | None, engine_factory, listeners,
           engine_kind: str) -> int:
    """cmd_train's body, under the folder's lock: a new run of new_cfg, or (None) a resume of `out`."""
    from vgaifoso_core.checkpoint import load_checkpoint
    from vgaifoso_reporting.plots import plot_learning_curve, side_by_side_video
    from vgaifoso_core.trainer import ImitationTrainer

    resume = new_cfg is None
    folder = RunFolder(out)
    if resume:
        run = folder.run_info()
        if run is None or not folder.checkpoint.is_file():
            raise _not_a_run(out)
        tree = load_checkpoint(folder.checkpoint, require=CHECKPOINT_KEYS)
        cfg = config_mod.from_dict(tree["config"])
        for flag, have in (("algo", cfg.algo), ("env", cfg.env.id)):
            asked = getattr(args, flag, None)
            if asked is not None and asked != have:
                raise ValueError(f"--resume {out}: that run is {flag} {have}, not {asked}; drop --{flag} or start a new run")
        for flag in ("seed", "num_demos", "device", "config", "demos", "set"):
            if getattr(args, flag, None) is not None:
                raise ValueError(f"--resume {out}: --{flag.replace('_', '-')} cannot change a run that exists; drop it, "
                                 "or start a new run with --out")
        if args.total_steps is not None:  # train a run on for longer
            done = int(tree["iteration"]) * cfg.batch_steps
            if args.total_steps < done:
                raise ValueError(f"--resume {out}: that run has {done} env steps already, more than --total-steps "
                                 f"{args.total_steps}; pass a larger total or drop --total-steps")
            extended = replace(cfg, total_steps=args.total_steps)  # PPO's learning rate anneals to the new end
            if cfg.ppo.anneal_lr and extended.num_iterations != cfg.num_iterations:
                _log(budget_extension_warning(cfg, extended, int(tree["iteration"])))
            cfg = extended
        if run["engine"] != engine_kind:
            raise ValueError(f"--resume {out}: that run ran on the {run['engine']} engine, this one is {engine_kind}; "
                             f"resume it {'with --serial' if run['engine'] == 'serial' else 'without --serial'}")
        demos_path = Path(run["demos"])
    else:
        cfg = new_cfg
        if folder.holds_run():
            raise ValueError(f"--out {out}: that folder already holds a run; choose another --out or --resume it "
                             "(nothing was overwritten)")
        demos_path = Path(args.demos) if args.demos else default_demos(cfg.env)
    demo = load_demo_video(demos_path, expect=cfg.env)
    trained_on = frames_sha256(demo.first(cfg.num_demos))
    if resume and run.get("demos_frames_sha256", trained_on) != trained_on:  # runs before this check lack it
        raise ValueError(f"--resume {out}: {demos_path} is not the recording this run started with (the frames "
                         f"of its first {cfg.num_demos} demos differ); put that recording back there, or start a new run")
    expert_states = None
    purpose = algorithm(cfg.algo).reads_expert_states(states_path_for(demos_path).is_file())
    if purpose is not None:
        expert_states = load_expert_states(demos_path, demo, purpose)
    trainer = ImitationTrainer(cfg, demo, expert_states, out, log=_log, engine_factory=engine_factory, listeners=listeners)
    if resume:
        trainer.restore(tree)
        _log(f"resumed {out} at iteration {trainer.iteration}, {trainer.engine.env_steps} env steps")
    else:
        folder.write_run_info(demos_path, engine_kind, trained_on)
    summary = trainer.run()  # closes the engine, also on errors
    curve = plot_learning_curve(out, f"{cfg.algo} on {cfg.env.id}")
    video = side_by_side_video(out, trainer.demo, trainer.acting.deterministic_action, cfg.env)
    from vgaifoso_core.evaluation import figure_text, reported_score

    score, what = reported_score(summary)
    _log(f"done: {what} normalized return {figure_text(score)} after {summary['env_steps']} env steps "
         f"in {summary['wall_time_s']:.0f}s; curve {curve}; video {video}; metrics {out / 'metrics.jsonl'}")
    print(json_line({**summary, "run_dir": str(out), "learning_curve": str(curve), "video": str(video)}))
    return 0


def cmd_eval(args: argparse.Namespace) -> int:
    from vgaifoso_core.evaluation import FINAL_EVAL_KEY, held_out_evaluation, held_out_summary, run_episodes
    from vgaifoso_core.returns import normalized_return
    from vgaifoso_core.trainer import load_run_policy

    if args.sampled and args.noise_scale not in (0.0, 1.0):
        raise ValueError(f"--noise-scale {args.noise_scale} with --sampled (scale 1): give one of them")
    noise_scale = 1.0 if args.sampled else args.noise_scale
    seed = 777 if args.seed is None else args.seed
    if args.held_out and (noise_scale > 0 or args.seed is not None):
        raise ValueError("--held-out evaluates the mean action on the held-out seeds: drop --seed, --sampled and --noise-scale")
    folder = RunFolder(args.run_dir)
    if args.held_out and not folder.summary.is_file():
        raise ValueError(f"--held-out: {args.run_dir} has no {SUMMARY_FILE} (the run is not complete); its final "
                         "evaluation is recorded when it ends")
    policy, cfg, tree = load_run_policy(Path(args.run_dir))
    act = policy.deterministic_action
    if noise_scale > 0:
        import torch

        generator = torch.Generator().manual_seed(seed)
        act = lambda state: policy.noisy_action(state, noise_scale, generator)  # noqa: E731
    if args.held_out:
        result = held_out_evaluation(act, cfg.env, args.episodes)
        final = held_out_summary(result, tree["random_return"], tree["demonstrator_return"])
        folder.write_summary({**folder.read_summary(), FINAL_EVAL_KEY: final})
        _log(f"recorded as the run's held-out final evaluation in {folder.summary}")
    else:
        result = run_episodes(act, cfg.env, args.episodes, seed=seed)
    out = {"normalized_return": normalized_return(result.mean_return, tree["random_return"], tree["demonstrator_return"]),
           "mean_return": result.mean_return, "std_return": result.std_return,
           "mean_length": result.mean_length, "env_steps": int(tree["env_steps"]),
           "algo": cfg.algo, "env": cfg.env.id, "episodes": args.episodes, "held_out": args.held_out,
           "actions": "deterministic" if noise_scale == 0 else "sampled", "noise_scale": noise_scale}
    print(json_line(out) if args.json else " ".join(f"{k}={v}" for k, v in out.items()))
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    """Figures and results.md from run folders (or folders holding run folders, e.g. a sweep's root)."""
    from vgaifoso_reporting.report import make_report

    if args.overview:
        from vgaifoso_reporting.overview import make_overview

        if len(args.run_dirs) != 1:
            raise ValueError("--overview draws from one results folder (the one holding the report folders)")
        out = make_overview(args.run_dirs[0], inputs.output_folder("--out", args.out), target=args.target)
        _log(f"overview of the archives under {args.run_dirs[0]}: {out}")
        print(json_line({"overview": str(out)}))
        return 0
    report = make_report(args.run_dirs, inputs.output_folder("--out", args.out), target=args.target, drop_archived=args.drop_archived)
    for note in report.notes:
        _log(f"note: {note}")
    drawn = [name for name, why in report.figures.items() if why is None]
    _log(f"report of {sum(len(r.series.runs) for r in report.rows)} runs in {report.out_dir}: {report.results.name}, "
         f"{', '.join(drawn) or 'no figures'}")
    print(json_line({"results": str(report.results), "archive": str(report.archive),
                      "figures": {k: str(report.out_dir / k) for k in drawn},
                      "not_drawn": {k: v for k, v in report.figures.items() if v is not None}}))
    return 0


# -- parser --------------------------------------------------------------------------------------


def build_parser(extend: Callable[[argparse._SubParsersAction], None] | None = None) -> argparse.ArgumentParser:
    """The core commands; `extend(subcommands)` adds or grows commands (the service adds its runtime
    flags to `train`, and `sweep`), through the subcommands' public `choices` and `add_parser`."""
    p = inputs.OneLineParser(prog="vgaifoso", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True)

    expert = sub.add_parser("expert", help="train or evaluate demonstrators").add_subparsers(dest="expert_command", required=True)
    et = expert.add_parser("train", help="PPO or SAC on the true reward")
    et.add_argument("--env", required=True)
    et.add_argument("--config", help="TOML config (default: configs/experts/<ENV>.toml when present)")
    et.add_argument("--total-steps", type=config_integer("total_steps"))
    et.add_argument("--seed", type=SEED)
    et.add_argument("--out", help="expert folder (default: experts/<ENV>)")
    et.set_defaults(func=cmd_expert_train)
    ee = expert.add_parser("eval", help="mean return of a shipped expert")
    ee.add_argument("--env", required=True)
    ee.add_argument("--episodes", type=EPISODES, default=10)
    ee.add_argument("--seed", type=SEED, default=1000)
    ee.add_argument("--experts", help="experts folder (default: the shipped experts/)")
    ee.add_argument("--json", action="store_true")
    ee.set_defaults(func=cmd_expert_eval)

    demos = sub.add_parser("demos", help="record, import and convert video demonstrations").add_subparsers(dest="demos_command", required=True)
    dr = demos.add_parser("record", help="render the shipped expert")
    dr.add_argument("--env", required=True)
    dr.add_argument("--episodes", type=EPISODES, default=DEFAULT_DEMO_EPISODES)
    dr.add_argument("--out", required=True, help="video file (.npz); the expert's states go beside it")
    dr.add_argument("--config", help="TOML config whose [env] section sets frame size and camera")
    dr.add_argument("--frame-size", type=config_integer("env.frame_height"))
    dr.add_argument("--seed", type=SEED, default=2024)
    dr.add_argument("--overwrite", action="store_true")
    dr.set_defaults(func=cmd_demos_record)
    dm = demos.add_parser("from-minari", help="rebuild a Minari dataset's episodes in MuJoCo and film them")
    dm.add_argument("dataset", metavar="DATASET", help="a local Minari dataset: its id (under $MINARI_DATASETS_PATH) or folder")
    dm.add_argument("--env", required=True, help="the env the dataset was collected on (checked against it)")
    dm.add_argument("--out", required=True, help="video file (.npz); the rebuilt states go beside it")
    dm.add_argument("--config", help="TOML config whose [env] section sets frame size and camera")
    dm.add_argument("--frame-size", type=config_integer("env.frame_height"))
    dm.add_argument("--episodes", type=EPISODES, help="only the first N episodes (default: all)")
    dm.add_argument("--tolerance", type=real(0.0, 1e6), default=DEFAULT_TOLERANCE,
                    help="largest |rebuilt - stored| observation value accepted (default %(default)g)")
    dm.add_argument("--drop-drifting", action="store_true", help="leave drifting episodes out instead of refusing")
    dm.add_argument("--overwrite", action="store_true")
    dm.set_defaults(func=cmd_demos_from_minari)
    dt = demos.add_parser("to-minari", help="demo video file as a Minari dataset of frames (no actions)")
    dt.add_argument("demos", metavar="FILE.npz")
    dt.add_argument("--out", required=True, help="new folder for the dataset (Minari's <id>/data layout)")
    dt.add_argument("--dataset-id", help="Minari dataset id (default: vgaifoso/<env>/video-v0)")
    dt.set_defaults(func=cmd_demos_to_minari)
    di = demos.add_parser("import", help="video files (MP4, GIF) as video-only demos")
    di.add_argument("videos", nargs="+", metavar="VIDEO")
    di.add_argument("--env", required=True)
    di.add_argument("--out", required=True, help="video file (.npz); a .viewpoint.png goes beside it")
    di.add_argument("--demo-return", required=True, metavar="R[,R...]",
                    help="the demonstrator's true return, one for all episodes or one per episode (the normalized return divides by it)")
    di.add_argument("--episode-starts", metavar="F[,F...]",
                    help="frame indices where episodes start, to split one VIDEO (default: one episode per file)")
    di.add_argument("--config", help="TOML config whose [env] section sets frame size and camera")
    di.add_argument("--frame-size", type=config_integer("env.frame_height"))
    di.add_argument("--overwrite", action="store_true")
    di.set_defaults(func=cmd_demos_import)

    tr = sub.add_parser("train", help="imitate from video demonstrations")
    tr.add_argument("--algo", choices=ALGORITHMS)
    tr.add_argument("--env")
    tr.add_argument("--demos", help="demo video file (default: recorded from the shipped expert, cached)")
    tr.add_argument("--config", help="TOML config; flags override it")
    tr.add_argument("--set", action="append", type=config_assignment, metavar="KEY=VALUE",
                    help="a config key on top of --config, e.g. ppo.init_log_std=-0.5 (repeatable; the flags "
                         "below still win)")
    tr.add_argument("--total-steps", type=config_integer("total_steps"))
    tr.add_argument("--num-demos", type=config_integer("num_demos"))
    tr.add_argument("--seed", type=SEED)
    tr.add_argument("--device", choices=("auto", "cpu", "cuda"))
    tr.add_argument("--out", help="run folder (default: runs/<algo>-<env>-s<seed>-<time>)")
    tr.add_argument("--resume", metavar="RUN_DIR",
                    help="continue a run from its last checkpoint; with --total-steps, train it on to that many")
    tr.set_defaults(func=cmd_train)

    ev = sub.add_parser("eval", help="evaluate a run's latest policy on the true reward")
    ev.add_argument("run_dir")
    ev.add_argument("--episodes", type=EPISODES, default=10)
    ev.add_argument("--seed", type=SEED, help="first episode's seed (default 777)")
    ev.add_argument("--held-out", action="store_true",
                    help="the mean action on the held-out seeds no training or periodic evaluation uses, recorded in "
                         "the run's summary.json as its final evaluation (for runs made before it was recorded)")
    ev.add_argument("--json", action="store_true")
    ev.add_argument("--sampled", action="store_true",
                    help="sample actions from the policy as in training (default: its mean action, as the trainer evaluates)")
    ev.add_argument("--noise-scale", type=real(0.0, 100.0), default=0.0, metavar="F",
                    help="act with the mean plus F times the policy's own noise (0: the mean, 1: as --sampled)")
    ev.set_defaults(func=cmd_eval)

    rp = sub.add_parser("report", help="learning curves, demo-count bars, observer error and a results table from run folders")
    rp.add_argument("run_dirs", nargs="+", metavar="RUN_DIR", help="run folders, or folders holding run folders (a sweep's root)")
    rp.add_argument("--out", required=True, help="folder for learning_curves.png, demo_count.png, observer_l2.png, results.md and runs/ (the data)")
    rp.add_argument("--target", type=real(0.0, 100.0), default=0.95, help="normalized return counted as reaching the expert")
    rp.add_argument("--overview", action="store_true",
                    help="instead: one table of every task and algorithm (OUT/README.md) from the report archives "
                         "(*/runs/) in the one folder given")
    rp.add_argument("--drop-archived", action="store_true",
                    help="let runs archived in OUT/runs before, and not among RUN_DIRs, go (default: refuse)")
    rp.set_defaults(func=cmd_report)
    if extend is not None:
        extend(sub)
    return p


def resolve_config(args: argparse.Namespace) -> TrainConfig:
    """The run's config: from its checkpoint when resuming, else the file and the flags."""
    if getattr(args, "resume", None):
        if not (Path(args.resume) / "config.toml").is_file():
            raise _not_a_run(Path(args.resume))
        return config_mod.load_toml(Path(args.resume) / "config.toml")
    return _with_overrides(_load_config(args.config), args)


def _enable_faulthandler() -> None:
    """A crash in native code (MuJoCo's GL, torch, Ray's core worker) then leaves each thread's Python stack
    on stderr, where a bare "Segmentation fault" would say nothing of which library died."""
    try:
        faulthandler.enable()
    except (io.UnsupportedOperation, AttributeError, ValueError):
        pass  # stderr is no file (captured by a caller): there is nowhere to write the stacks


def main(argv: list[str] | None = None, build=build_parser) -> int:
    _enable_faulthandler()
    args = build().parse_args(argv)
    try:
        return args.func(args)
    except (ConfigError, DemoError, CheckpointError, UsageError, FileNotFoundError, ValueError) as exc:
        print(f"vgaifoso: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # the machine refused (permission, a folder where a file belongs, a full disk)
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"vgaifoso: error: {where}{exc.strerror or exc}", file=sys.stderr)
        return 2
    except (TrainingDiverged, RunStopped) as exc:  # stopped with a checkpoint that --resume continues
        print(f"vgaifoso: error: {exc}", file=sys.stderr)
        return 3
    except KeyboardInterrupt:
        print("vgaifoso: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
