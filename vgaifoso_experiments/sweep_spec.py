"""Sweep specs (a grid of runs in one TOML file) and run planning: which runs are done, interrupted or new.

A spec names lists of algorithms, envs, demo counts and seeds; the sweep runs their cross product, one
`vgaifoso train` process per run (on the serial engine, or on Ray where the spec says engine = "ray"),
each in its own folder with a stable name

    <root>/<env>/<algo>/demos<k>/seed<s>

so that running the same spec again finds every run: complete ones (summary.json) are skipped,
interrupted ones (checkpoint.pt without summary.json) are resumed, the rest start, except those a
report archive named in `archives` already holds complete with the very config the spec asks for
(run folders stay on the machine that trained them; the archives are what a clone has). The format:

    root = "runs/sweeps/cpu_hour"     # required: where the run folders go
    algos = ["vgaifo-so", "gaifo"]    # required (here or in every [[grid]]): names from algorithms.ALGORITHMS
    envs = ["InvertedPendulum-v5"]    # required (here or in every [[grid]]): Gymnasium env ids
    num_demos = [10]                  # demonstration trajectories (default [10]; at most 20 with the shipped demos)
    seeds = [0, 1, 2]                 # default [0]
    total_steps = 100000              # optional: env steps per run, over whatever the config files say
    config = "configs/main.toml"      # optional: the base TrainConfig file of every run
    cpus_per_run = 1.0                # Ray resources of one run (default 1 CPU, no GPU); a fractional
    gpus_per_run = 0.0                #   GPU share lets several runs use one GPU (0.125: eight at once)
    archives = ["docs/results"]       # optional: report archives (or folders holding them) whose complete
                                      #   runs count as done, matched by their whole config
    engine = "serial"                 # what each run trains on (here or per [[grid]]): "serial" (default,
                                      #   one process) or "ray", the run's own Ray job of `workers` rollout
    workers = 2                       #   workers (default 2), each stepping env.num_envs / workers envs

    [env_configs]                     # optional: per env, a config file layered on top of `config`
    "Swimmer-v5" = "configs/swimmer.toml"

    [demos]                           # optional: per env, a demo video file (default: 20 demos of the
    "Hopper-v5" = "demos/hopper.npz"  #   shipped expert, recorded once by the sweep and cached)

    [overrides]                       # optional: any TrainConfig keys, on top of the files, for every run
    eval_every = 5

    [env_overrides."HalfCheetah-v5".observer]   # optional: TrainConfig keys for one env's runs
    epochs = 20

    [[grid]]                          # optional, repeatable: when present, the runs are the union of
    algos = ["control-constant"]      #   these grids; each takes the top-level value for a key it omits
    num_demos = [10]                  #   (a point in two grids runs once, as the first one says)

A run's config is built in this order: defaults, `config`, `env_configs[env]`, `overrides`,
`env_overrides[env]`, then the grid point itself (algo, env id, num_demos, seed) and `total_steps`.
Relative paths are relative to the working directory the sweep is started from (the shipped specs in
configs/sweeps/ are meant to be run from the repository root). Parsing is strict: an unknown key or a
value of the wrong type is refused with the key named, as for config files.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from vgaifoso_core import config as config_mod
from vgaifoso_core.algorithms import ALGORITHMS
from vgaifoso_core.config import RANGES, ConfigError, Range, TrainConfig, read_toml
from vgaifoso_core.paths import safe_name
from vgaifoso_core.run_folder import CONFIG_FILE, ENGINES, RunFolder, RunStatus

from .run_archive import ArchiveError, archived_complete_runs, find_archives
from .run_lock import busy_pid

SHIPPED_DEMO_EPISODES = 20  # what the default (shipped-expert) demo recording holds: vgaifoso_cli.commands.DEFAULT_DEMO_EPISODES
"""The run's stdout and stderr, appended to on every start or resume."""


class SpecError(ConfigError):
    """A sweep spec that cannot be used; the message names the file and the key."""


@dataclass(frozen=True)
class _Lists:
    """The grid keys, as the strict loader of config.py checks them."""

    algos: tuple[str, ...] | None = None
    envs: tuple[str, ...] | None = None
    num_demos: tuple[int, ...] | None = None
    seeds: tuple[int, ...] | None = None


@dataclass(frozen=True)
class _GridKeys(_Lists):
    """The keys a [[grid]] may set: its lists, and the engine its runs train on."""

    engine: str | None = None
    workers: int | None = None


@dataclass(frozen=True)
class _Scalars(_GridKeys):
    """Top-level scalar and list keys of a spec."""

    root: str | None = None
    total_steps: int | None = None
    config: str | None = None
    cpus_per_run: float = 1.0
    gpus_per_run: float = 0.0
    archives: tuple[str, ...] | None = None


_TABLE_KEYS = ("env_configs", "demos", "overrides", "env_overrides", "grid")
_SPEC_KEYS = tuple(f.name for f in dataclasses.fields(_Scalars)) + _TABLE_KEYS


@dataclass(frozen=True)
class Grid:
    """One cross product of the spec."""

    algos: tuple[str, ...]
    envs: tuple[str, ...]
    num_demos: tuple[int, ...]
    seeds: tuple[int, ...]
    # What its runs train on (run_folder.ENGINES), and on Ray how many rollout workers share env.num_envs.
    engine: str = "serial"
    workers: int = 2

    def points(self) -> list[tuple[str, str, int, int]]:
        """(env, algo, num_demos, seed), env-major, in the spec's order."""
        return [(e, a, k, s) for e in self.envs for a in self.algos for k in self.num_demos for s in self.seeds]


@dataclass(frozen=True)
class SweepSpec:
    """A parsed spec; paths are absolute (resolved against the working directory at load time)."""

    # Where the run folders go.
    root: Path
    # The grids whose union is the sweep (one when the spec has no [[grid]]).
    grids: tuple[Grid, ...]
    # Env steps per run; None keeps the config files' value.
    total_steps: int | None = None
    # Base config file of every run.
    config: Path | None = None
    # Per env id: a config file layered on `config`.
    env_configs: Mapping[str, Path] = field(default_factory=dict)
    # Per env id: a demo video file; envs without one use the shipped expert's cached recording.
    demos: Mapping[str, Path] = field(default_factory=dict)
    # TrainConfig keys (TOML's nested shape) over the files, for every run.
    overrides: Mapping[str, Any] = field(default_factory=dict)
    # Per env id: TrainConfig keys for that env's runs.
    env_overrides: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    # Ray resources of one run.
    cpus_per_run: float = 1.0
    gpus_per_run: float = 0.0
    # Report archives, or folders holding them, whose complete runs of a grid point's exact config
    # stand for that run: the sweep does not train it again.
    archives: tuple[Path, ...] = ()
    # The spec file it came from (for messages).
    source: Path | None = None

    def points(self) -> list[tuple[str, str, int, int]]:
        """Every (env, algo, num_demos, seed) once, in the order the grids give them."""
        return list(self.grid_of_points())

    def grid_of_points(self) -> dict[tuple[str, str, int, int], Grid]:
        """Every point with the first grid that names it, which says how it trains."""
        seen: dict[tuple[str, str, int, int], Grid] = {}
        for grid in self.grids:
            for point in grid.points():
                seen.setdefault(point, grid)
        return seen

    @property
    def envs(self) -> tuple[str, ...]:
        return tuple(dict.fromkeys(e for g in self.grids for e in g.envs))

    def run_dir(self, env: str, algo: str, num_demos: int, seed: int) -> Path:
        return self.root / run_name(env, algo, num_demos, seed)


def run_name(env: str, algo: str, num_demos: int, seed: int) -> str:
    """The stable relative folder of one grid point."""
    return f"{safe_name(env, 'env id')}/{safe_name(algo, 'algo')}/demos{num_demos}/seed{seed}"


# -- parsing -------------------------------------------------------------------------------------


def load_spec(path: str | Path, cwd: Path | None = None) -> SweepSpec:
    """Read and check a spec file; relative paths in it are resolved against `cwd` (default: the current one)."""
    path = Path(path)
    table = read_toml(path, "sweep spec", SpecError)
    try:
        return parse_spec(table, cwd=cwd, source=path)
    except SpecError as exc:
        raise SpecError(f"sweep spec {path}: {exc}") from None
    except ConfigError as exc:
        raise SpecError(f"sweep spec {path}: {exc}") from None


def _table_of_strings(value: Any, key: str) -> dict[str, str]:
    if not isinstance(value, dict):
        raise SpecError(f"key '{key}' must be a table of env id = \"path\", got {type(value).__name__}")
    for k, v in value.items():
        if not isinstance(v, str):
            raise SpecError(f"key '{key}.{k}' must be a string (a file path), got {type(v).__name__} {v!r}")
    return dict(value)


def _check_lists(lists: _Lists, where: str) -> None:
    for name in ("algos", "envs", "num_demos", "seeds"):
        values = getattr(lists, name)
        if values is None:
            continue
        if not values:
            raise SpecError(f"key '{where}{name}' must not be empty")
        dupes = sorted({str(v) for v in values if values.count(v) > 1})
        if dupes:
            raise SpecError(f"key '{where}{name}' lists {dupes[0]} more than once")
    for algo in lists.algos or ():
        if algo not in ALGORITHMS:
            raise SpecError(f"key '{where}algos' has an unknown algorithm {algo!r}; choose from {', '.join(ALGORITHMS)}")
    for env in lists.envs or ():
        try:
            safe_name(env, "env id")
        except ValueError as exc:
            raise SpecError(f"key '{where}envs': {exc}") from None
    for name, key in (("num_demos", "num_demos"), ("seeds", "seed")):  # each the range of its config key
        rng = RANGES[key]
        for value in getattr(lists, name) or ():
            if not rng.holds(value):
                raise SpecError(f"key '{where}{name}' must hold values {rng.describe()}, got {value}")


def _check_engine(keys: _GridKeys, where: str) -> None:
    if keys.engine is not None and keys.engine not in ENGINES:
        raise SpecError(f"key '{where}engine' must be one of {', '.join(ENGINES)}, got {keys.engine!r}")
    if keys.workers is not None and not 1 <= keys.workers <= 4096:
        raise SpecError(f"key '{where}workers' must be an integer in [1, 4096], got {keys.workers}")


def _workers_without_ray(where: str, engine: str) -> SpecError:
    return SpecError(f"key '{where}workers' sets the Ray engine's rollout workers; these runs train on engine = "
                    f"\"{engine}\": add engine = \"ray\" or drop it")


def parse_spec(table: dict[str, Any], cwd: Path | None = None, source: Path | None = None) -> SweepSpec:
    """A spec from its TOML table (see the module docstring for the keys)."""
    cwd = Path.cwd() if cwd is None else Path(cwd)
    unknown = sorted(set(table) - set(_SPEC_KEYS))
    if unknown:
        raise SpecError(f"unknown key '{unknown[0]}'; valid keys: {', '.join(_SPEC_KEYS)}")
    top: _Scalars = config_mod._build(_Scalars, {k: v for k, v in table.items() if k not in _TABLE_KEYS})
    _check_lists(top, "")
    _check_engine(top, "")
    if top.root is None:
        raise SpecError("key 'root' is required: the folder the run folders go to")
    for key, value, rng in (("total_steps", top.total_steps, RANGES["total_steps"]),
                            ("cpus_per_run", top.cpus_per_run, Range(0.0, 4096.0, lo_open=True)),
                            ("gpus_per_run", top.gpus_per_run, Range(0.0, 1024.0))):
        if value is not None and not rng.holds(value):
            raise SpecError(f"key '{key}' must be a finite number {rng.describe()}, got {value!r}")

    raw_grids = table.get("grid")
    if raw_grids is not None and (not isinstance(raw_grids, list) or not all(isinstance(g, dict) for g in raw_grids)):
        raise SpecError("key 'grid' must be an array of tables ([[grid]] sections)")
    grids = []
    for i, raw in enumerate(raw_grids or [{}]):
        where = f"grid[{i}]." if raw_grids else ""
        part: _GridKeys = config_mod._build(_GridKeys, raw, prefix=where)
        _check_lists(part, where)
        _check_engine(part, where)
        algos, envs = part.algos or top.algos, part.envs or top.envs
        for name, value in (("algos", algos), ("envs", envs)):
            if not value:
                raise SpecError(f"key '{name}' is required (at the top level, or in every [[grid]])")
        engine = part.engine or top.engine or "serial"
        if part.workers is not None and engine != "ray":
            raise _workers_without_ray(where, engine)
        grids.append(Grid(algos, envs, part.num_demos or top.num_demos or (10,), part.seeds or top.seeds or (0,),
                          engine, part.workers or top.workers or 2))
    if top.workers is not None and all(g.engine != "ray" for g in grids):
        raise _workers_without_ray("", "serial")
    all_envs = {e for g in grids for e in g.envs}

    def resolve(p: str) -> Path:
        q = Path(p).expanduser()
        return q if q.is_absolute() else (cwd / q).resolve()

    per_env: dict[str, dict[str, Path]] = {}
    for key in ("env_configs", "demos"):
        paths = _table_of_strings(table.get(key, {}), key)
        stray = sorted(set(paths) - all_envs)
        if stray:
            raise SpecError(f"key '{key}.{stray[0]}' names an env that no grid runs; envs: {', '.join(sorted(all_envs))}")
        per_env[key] = {env: resolve(p) for env, p in paths.items()}
    for key in ("env_configs", "demos"):
        for env, path in per_env[key].items():
            if not path.is_file():
                raise SpecError(f"key '{key}.{env}': {path} " + ("is not a file" if path.exists() else "does not exist"))
    for g in grids:
        shipped = [e for e in g.envs if e not in per_env["demos"]]
        if shipped and max(g.num_demos) > SHIPPED_DEMO_EPISODES:
            raise SpecError(f"key 'num_demos' asks for {max(g.num_demos)} demos on {shipped[0]}; the shipped "
                            f"expert's recording holds {SHIPPED_DEMO_EPISODES}: give a [demos] file with more")

    overrides = table.get("overrides", {})
    if not isinstance(overrides, dict):
        raise SpecError(f"key 'overrides' must be a table of config keys, got {type(overrides).__name__}")
    env_overrides = table.get("env_overrides", {})
    if not isinstance(env_overrides, dict) or not all(isinstance(v, dict) for v in env_overrides.values()):
        raise SpecError("key 'env_overrides' must hold one table per env id ([env_overrides.\"Hopper-v5\"])")
    stray = sorted(set(env_overrides) - all_envs)
    if stray:
        raise SpecError(f"key 'env_overrides.{stray[0]}' names an env that no grid runs")
    config_path = resolve(top.config) if top.config else None
    if config_path is not None and not config_path.is_file():
        raise SpecError(f"key 'config': config file {config_path} does not exist")
    if resolve(top.root).exists() and not resolve(top.root).is_dir():
        raise SpecError(f"key 'root': {resolve(top.root)} is a file, not a folder; choose a folder for the runs")
    archives = tuple(resolve(p) for p in top.archives or ())
    for path in archives:
        try:
            find_archives(path)
        except ArchiveError as exc:
            raise SpecError(f"key 'archives': {exc}") from None
    spec = SweepSpec(root=resolve(top.root), grids=tuple(grids), total_steps=top.total_steps, config=config_path,
                     env_configs=per_env["env_configs"], demos=per_env["demos"], overrides=overrides,
                     env_overrides=env_overrides, cpus_per_run=top.cpus_per_run, gpus_per_run=top.gpus_per_run,
                     archives=archives, source=source)
    # Build one config per env now, so a bad override or file fails before anything runs; its env
    # section (what the Ray workers share) is the same for every grid point of that env.
    first = (grids[0].algos[0], grids[0].num_demos[0], grids[0].seeds[0])
    num_envs = {env: run_config(spec, env, *first).env.num_envs for env in spec.envs}
    for i, g in enumerate(grids):
        for env in g.envs if g.engine == "ray" else ():
            if (n := num_envs[env]) % g.workers:
                raise SpecError(f"key '{f'grid[{i}].' if raw_grids else ''}workers': {g.workers} Ray workers cannot "
                                f"share {env}'s env.num_envs = {n} evenly; choose a divisor of {n}")
    return spec


# -- one run's config ----------------------------------------------------------------------------


def _prefixed(exc: ConfigError, where: str) -> SpecError:
    return SpecError(f"{where}: {exc}")


def run_config(spec: SweepSpec, env: str, algo: str, num_demos: int, seed: int) -> TrainConfig:
    """The resolved TrainConfig of one grid point (layering order: the module docstring)."""
    cfg = TrainConfig()
    if spec.config is not None:
        cfg = config_mod.load_toml(spec.config, cfg)
    env_file = spec.env_configs.get(env)
    if env_file is not None:
        named = config_mod.read_toml(env_file, f"config of env_configs.{env}", SpecError).get("env", {}).get("id")
        if named is not None and named != env:
            raise SpecError(f"key 'env_configs.{env}': {env_file} is a config for {named}, not {env}")
        cfg = config_mod.load_toml(env_file, cfg)
    try:
        cfg = config_mod.from_dict(dict(spec.overrides), cfg)
    except ConfigError as exc:
        raise _prefixed(exc, "in [overrides]") from None
    try:
        cfg = config_mod.from_dict(dict(spec.env_overrides.get(env, {})), cfg)
    except ConfigError as exc:
        raise _prefixed(exc, f"in [env_overrides.\"{env}\"]") from None
    changes: dict[str, Any] = {"algo": algo, "num_demos": num_demos, "seed": seed, "env": replace(cfg.env, id=env)}
    if spec.total_steps is not None:
        changes["total_steps"] = spec.total_steps
    return replace(cfg, **changes)


def flatten(table: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """{'ppo': {'gamma': 0.99}} -> {'ppo.gamma': 0.99}."""
    out: dict[str, Any] = {}
    for k, v in table.items():
        if isinstance(v, Mapping):
            out.update(flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def config_differences(a: TrainConfig, b: TrainConfig) -> list[str]:
    """The dotted keys where two configs differ, with both values: ['total_steps: 1000 -> 2000']."""
    fa, fb = flatten(config_mod.to_dict(a)), flatten(config_mod.to_dict(b))
    return [f"{k}: {fa.get(k)} -> {fb.get(k)}" for k in sorted(set(fa) | set(fb)) if fa.get(k) != fb.get(k)]


# -- planning ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PlannedRun:
    """One grid point and what its folder says about it."""

    env: str
    algo: str
    num_demos: int
    seed: int
    run_dir: Path
    # The config the spec asks for (a resumed run keeps the config of its checkpoint).
    config: TrainConfig
    # The spec's demo file for this env, or None for the shipped expert's cached recording.
    demos: Path | None
    status: RunStatus
    # What it trains on (run_folder.ENGINES): an interrupted run, the engine it ran on (run.json), which
    # its resume must use; any other, its grid's.
    engine: str = "serial"
    # On Ray where its grid says so: (rollout workers, envs each); None leaves `vgaifoso train`'s defaults.
    ray_layout: tuple[int, int] | None = None
    # Where the folder's saved config differs from the spec's (the folder's wins: it is skipped or resumed as is).
    config_changes: tuple[str, ...] = ()
    # For a running run: the pid of the process holding its folder (-1: it could not be told).
    holder_pid: int | None = None
    # For a new run: the archived copy of a complete run of exactly its config (`SweepSpec.archives`),
    # which the sweep reports instead of training it again.
    archived: Path | None = None

    @property
    def name(self) -> str:
        return run_name(self.env, self.algo, self.num_demos, self.seed)


def _saved_config(run_dir: Path) -> TrainConfig | None:
    try:
        return config_mod.load_toml(run_dir / CONFIG_FILE)
    except ConfigError:
        return None


def _archived_by_point(spec: SweepSpec) -> dict[tuple[str, str, int, int], list[tuple[TrainConfig, Path]]]:
    """(env, algo, num_demos, seed) -> the configs and folders of the complete runs the spec's archives hold."""
    found: dict[tuple[str, str, int, int], list[tuple[TrainConfig, Path]]] = {}
    for folder in spec.archives:
        for path in archived_complete_runs(folder):
            saved = _saved_config(path)
            if saved is not None:
                found.setdefault((saved.env.id, saved.algo, saved.num_demos, saved.seed), []).append((saved, path))
    return found


def plan_runs(spec: SweepSpec) -> list[PlannedRun]:
    """Every grid point of the spec with its status, in the spec's order."""
    archived = _archived_by_point(spec)
    planned = []
    for (env, algo, k, seed), grid in spec.grid_of_points().items():
        run_dir = spec.run_dir(env, algo, k, seed)
        cfg = run_config(spec, env, algo, k, seed)
        holder = busy_pid(run_dir)
        status = RunStatus.RUNNING if holder is not None else RunFolder(run_dir).status()
        engine, changes, saved = grid.engine, (), None
        if status in (RunStatus.COMPLETE, RunStatus.INTERRUPTED):
            saved = _saved_config(run_dir)
            changes = tuple(config_differences(saved, cfg)) if saved is not None else ("config.toml unreadable",)
        if status is RunStatus.INTERRUPTED:
            engine = RunFolder(run_dir).engine() or "serial"
        layout = None
        if engine == "ray" and grid.engine == "ray":
            layout = (grid.workers, (saved or cfg).env.num_envs // grid.workers)
        copy = None
        if status is RunStatus.NEW:  # a folder of its own, whatever it holds, wins over an archived copy
            copy = next((path for saved, path in archived.get((env, algo, k, seed), ())
                         if not config_differences(saved, cfg)), None)
        planned.append(PlannedRun(env, algo, k, seed, run_dir, cfg, spec.demos.get(env), status, engine, layout,
                                  changes, holder, copy))
    return planned
