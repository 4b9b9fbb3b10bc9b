"""Sweep specs: strict parsing, the layering of a run's config, and planning from real run folders."""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
import textwrap
from pathlib import Path

import pytest

from conftest import tiny_config
from vgaifoso_core import config as config_mod
from vgaifoso_core.algorithms import ALGORITHMS
from vgaifoso_core.demos import StatesPurpose, load_demo_video, load_expert_states
from vgaifoso_core.paths import REPO_ROOT
from vgaifoso_core.run_folder import RunFolder, RunStatus
from vgaifoso_experiments.sweep_spec import SpecError, load_spec, parse_spec, plan_runs, run_config
from vgaifoso_core.trainer import ImitationTrainer
from vgaifoso_cli.commands import main as core_main


def write(path: Path, text: str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(textwrap.dedent(text))
    return path


@pytest.fixture
def files(tmp_path):
    """A base config, a per-env config, and the folder they live in (the spec's working directory)."""
    write(tmp_path / "base.toml", """
        eval_every = 3
        total_steps = 4096
        [ppo]
        rollout_steps = 64
        minibatches = 4
        """)
    write(tmp_path / "swimmer.toml", """
        [env]
        id = "Swimmer-v5"
        [ppo]
        gamma = 0.9999
        """)
    (tmp_path / "ip.npz").write_bytes(b"")  # a spec's demo files must exist; what they hold is read per run
    return tmp_path


FULL = """
    root = "out"
    algos = ["gaifo", "vgaifo-so"]
    envs = ["InvertedPendulum-v5", "Swimmer-v5"]
    num_demos = [1, 5]
    seeds = [0, 1]
    total_steps = 2048
    config = "base.toml"
    cpus_per_run = 1
    gpus_per_run = 0.25
    [env_configs]
    "Swimmer-v5" = "swimmer.toml"
    [demos]
    "InvertedPendulum-v5" = "ip.npz"
    [overrides]
    eval_episodes = 2
    [overrides.observer]
    epochs = 3
    [env_overrides."Swimmer-v5".observer]
    epochs = 20
    """


def test_a_full_spec_parses_and_layers_every_config_source(files):
    spec = load_spec(write(files / "spec.toml", FULL), cwd=files)
    assert spec.root == files / "out" and spec.config == files / "base.toml"
    assert spec.demos == {"InvertedPendulum-v5": files / "ip.npz"}
    assert (spec.cpus_per_run, spec.gpus_per_run, spec.total_steps) == (1.0, 0.25, 2048)
    points = spec.points()
    assert len(points) == 2 * 2 * 2 * 2
    assert points[0] == ("InvertedPendulum-v5", "gaifo", 1, 0) and points[-1] == ("Swimmer-v5", "vgaifo-so", 5, 1)
    assert spec.run_dir("Swimmer-v5", "gaifo", 5, 1) == files / "out" / "Swimmer-v5" / "gaifo" / "demos5" / "seed1"

    ip = run_config(spec, "InvertedPendulum-v5", "gaifo", 5, 1)
    sw = run_config(spec, "Swimmer-v5", "vgaifo-so", 1, 0)
    # base file, then the env's file, then [overrides], then [env_overrides], then the grid point and total_steps.
    assert (ip.eval_every, ip.ppo.rollout_steps, ip.eval_episodes, ip.observer.epochs) == (3, 64, 2, 3)
    assert (ip.algo, ip.env.id, ip.num_demos, ip.seed, ip.total_steps) == ("gaifo", "InvertedPendulum-v5", 5, 1, 2048)
    assert ip.ppo.gamma == 0.99
    assert (sw.ppo.gamma, sw.observer.epochs, sw.eval_every, sw.env.id, sw.algo) == (0.9999, 20, 3, "Swimmer-v5", "vgaifo-so")


def test_grids_are_a_union_taking_missing_lists_from_the_top_level(files):
    spec = parse_spec({
        "root": "r", "algos": ["gaifo"], "envs": ["InvertedPendulum-v5"], "num_demos": [1, 5], "seeds": [0, 1],
        "grid": [{}, {"algos": ["control-constant", "gaifo"], "num_demos": [5]}],
    }, cwd=files)
    points = spec.points()
    assert len(points) == 4 + 2  # gaifo x 2 demos x 2 seeds; control-constant x 1 x 2 (gaifo at 5 demos: once)
    assert points.count(("InvertedPendulum-v5", "gaifo", 5, 0)) == 1
    assert ("InvertedPendulum-v5", "control-constant", 5, 1) in points
    assert ("InvertedPendulum-v5", "control-constant", 1, 0) not in points
    defaults = parse_spec({"root": "r", "algos": ["tcn"], "envs": ["Hopper-v5"]}, cwd=files)
    assert defaults.points() == [("Hopper-v5", "tcn", 10, 0)]


def test_a_grid_says_which_engine_its_runs_train_on(files):
    """Each point trains as the first grid naming it says; on Ray its workers share the config's num_envs."""
    spec = parse_spec({
        "root": "r", "envs": ["InvertedPendulum-v5"], "workers": 2,
        "grid": [{"algos": ["vgaifo-so"], "engine": "ray"}, {"algos": ["vgaifo-so", "gaifo"], "seeds": [0, 1]},
                 {"algos": ["tcn"], "engine": "ray", "workers": 4}],
        "overrides": {"env": {"num_envs": 8}},
    }, cwd=files)
    planned = {(p.algo, p.seed): (p.engine, p.ray_layout) for p in plan_runs(spec)}
    assert planned == {("vgaifo-so", 0): ("ray", (2, 4)), ("vgaifo-so", 1): ("serial", None),
                       ("gaifo", 0): ("serial", None), ("gaifo", 1): ("serial", None), ("tcn", 0): ("ray", (4, 2))}
    assert all(p.engine == "serial" for p in plan_runs(parse_spec({"root": "r", "algos": ["gaifo"],
                                                                   "envs": ["Hopper-v5"]}, cwd=files)))


@pytest.mark.parametrize("table,words", [
    ({"algoz": ["gaifo"]}, ["unknown key 'algoz'", "valid keys"]),
    ({"algos": "gaifo"}, ["'algos'", "must be a list"]),
    ({"seeds": [0, "1"]}, ["'seeds'", "integer"]),
    ({"total_steps": 1.5}, ["'total_steps'", "integer"]),
    ({"algos": ["gaifo", "gail"]}, ["'algos'", "unknown algorithm 'gail'"]),
    ({"seeds": [1, 1]}, ["'seeds'", "more than once"]),
    ({"num_demos": [0]}, ["'num_demos'", "in [1, "]),
    ({"seeds": [2**40]}, ["'seeds'", "in [0, "]),
    ({"total_steps": 0}, ["'total_steps'", "in [1, "]),
    ({"cpus_per_run": math.nan}, ["'cpus_per_run'", "finite"]),
    ({"cpus_per_run": math.inf}, ["'cpus_per_run'", "finite"]),
    ({"gpus_per_run": math.nan}, ["'gpus_per_run'", "finite"]),
    ({"root": "base.toml"}, ["'root'", "is a file, not a folder"]),
    ({"demos": {"InvertedPendulum-v5": "absent.npz"}}, ["'demos.InvertedPendulum-v5'", "does not exist"]),
    ({"demos": {"InvertedPendulum-v5": "."}}, ["'demos.InvertedPendulum-v5'", "is not a file"]),
    ({"overrides": {"ppo": {"clip_coef": math.nan}}}, ["[overrides]", "'ppo.clip_coef'", "finite"]),
    ({"num_demos": [10, 25]}, ["'num_demos'", "25 demos", "[demos]"]),
    ({"root": None}, ["'root' is required"]),
    ({"envs": ["../escape"]}, ["'envs'", "not allowed"]),
    ({"gpus_per_run": -1}, ["'gpus_per_run'"]),
    ({"env_configs": {"Hopper-v5": "x.toml"}}, ["'env_configs.Hopper-v5'", "no grid runs"]),
    ({"demos": {"InvertedPendulum-v5": 3}}, ["'demos.InvertedPendulum-v5'", "must be a string"]),
    ({"config": "missing.toml"}, ["'config'", "does not exist"]),
    ({"overrides": {"ppo": {"gama": 0.9}}}, ["[overrides]", "'ppo.gama'"]),
    ({"overrides": {"eval_every": "5"}}, ["[overrides]", "'eval_every'", "integer"]),
    ({"env_overrides": {"InvertedPendulum-v5": {"observer": {"epochs": 0}}}}, ["env_overrides", "'observer.epochs'"]),
    ({"env_overrides": {"InvertedPendulum-v5": 3}}, ["'env_overrides'", "one table per env"]),
    ({"grid": [{"algos": ["gaifo"], "seed": [1]}]}, ["'grid[0].seed'"]),
    ({"grid": {"algos": ["gaifo"]}}, ["'grid'", "array of tables"]),
    ({"engine": "gpu"}, ["'engine'", "one of serial, ray", "'gpu'"]),
    ({"grid": [{"engine": "ray", "workers": 0}]}, ["'grid[0].workers'", "in [1, 4096]"]),
    ({"workers": 2}, ["'workers'", "engine = \"serial\"", "add engine = \"ray\""]),
    ({"grid": [{"workers": 2}]}, ["'grid[0].workers'", "engine = \"serial\""]),
    ({"engine": "ray", "workers": 3}, ["'workers'", "3 Ray workers", "env.num_envs = 4", "divisor of 4"]),
    ({"grid": [{}, {"engine": "ray", "workers": 5}]}, ["'grid[1].workers'", "5 Ray workers"]),
])
def test_bad_specs_are_refused_with_the_key_named(files, table, words):
    base = {"root": "r", "algos": ["gaifo"], "envs": ["InvertedPendulum-v5"]}
    base.update(table)
    base = {k: v for k, v in base.items() if v is not None}
    spec_file = files / "bad.toml"
    spec_file.write_text(to_toml_table(base))
    with pytest.raises(SpecError) as err:
        load_spec(spec_file, cwd=files)
    message = str(err.value)
    assert str(spec_file) in message
    for w in words:
        assert w in message, message


def to_toml_table(table: dict) -> str:
    """Just enough TOML for these tests (scalars, lists, nested tables, one array of tables)."""
    def value(v):
        if isinstance(v, float) and not math.isfinite(v):
            return str(v)  # TOML's nan, inf, -inf
        return json.dumps(v) if not isinstance(v, bool) else str(v).lower()

    lines, tables = [], []
    for k, v in table.items():
        if isinstance(v, dict):
            tables.append((k, v))
        elif isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
            tables.extend((f"[{k}]", x) for x in v)
        else:
            lines.append(f"{k} = {value(v)}")

    def emit(name, t):
        out = [f"[{name}]"]
        nested = []
        for k, v in t.items():
            key = json.dumps(k) if "-" in k else k
            if isinstance(v, dict):
                nested.append((f"{name}.{key}", v))
            else:
                out.append(f"{key} = {value(v)}")
        for n, t2 in nested:
            out += emit(n, t2)
        return out

    for name, t in tables:
        lines += emit(name, t)
    return "\n".join(lines) + "\n"


def test_a_config_file_for_another_env_is_refused(files):
    with pytest.raises(SpecError, match="is a config for Swimmer-v5, not Hopper-v5"):
        parse_spec({"root": "r", "algos": ["gaifo"], "envs": ["Hopper-v5"],
                    "env_configs": {"Hopper-v5": "swimmer.toml"}}, cwd=files)


def test_the_shipped_specs_load_and_plan():
    gpu = load_spec(REPO_ROOT / "configs" / "sweeps" / "paper_gpu.toml", cwd=REPO_ROOT)
    assert set(gpu.envs) == {"InvertedPendulum-v5", "InvertedDoublePendulum-v5", "Hopper-v5", "Walker2d-v5",
                             "HalfCheetah-v5", "Swimmer-v5"}
    points = gpu.points()
    assert len(points) == 6 * 4 * 4 * 10 + 6 * 2 * 10
    assert {a for _, a, _, _ in points} == {"vgaifo-so", "gaifo", "vgaifo", "tcn", "control-constant", "control-untrained-d"}
    assert {k for _, _, k, _ in points} == {1, 5, 10, 20}
    cheetah = run_config(gpu, "HalfCheetah-v5", "vgaifo-so", 10, 3)
    assert (cheetah.total_steps, cheetah.observer.epochs, cheetah.stop_at_normalized_return) == (2_000_000, 20, 0.0)
    assert run_config(gpu, "Hopper-v5", "vgaifo-so", 10, 3).observer.epochs == 1
    assert run_config(gpu, "Swimmer-v5", "gaifo", 1, 0).ppo.gamma == 0.9999

    cpu = load_spec(REPO_ROOT / "configs" / "sweeps" / "cpu_hour.toml", cwd=REPO_ROOT)
    plan = plan_runs(cpu)
    assert len(plan) == 18
    assert {p.algo for p in plan if p.env == "InvertedPendulum-v5"} == {"vgaifo-so", "gaifo", "control-constant",
                                                                           "control-untrained-d"}
    assert all(p.config.stop_at_normalized_return == 0.95 and p.num_demos == 10 for p in plan)

    results = plan_runs(load_spec(REPO_ROOT / "configs" / "sweeps" / "cpu_swimmer_hopper.toml", cwd=REPO_ROOT))
    by_env = {env: sorted((p.algo, p.num_demos, p.seed) for p in results if p.env == env)
              for env in ("Swimmer-v5", "Hopper-v5")}
    assert by_env["Swimmer-v5"] == sorted([(a, 10, s) for a in ALGORITHMS
                                           for s in ((0, 1, 2) if a in ("vgaifo", "tcn") else range(5))]
                                          + [(a, k, 0) for a in ("vgaifo-so", "gaifo") for k in (1, 5, 20)])
    assert by_env["Hopper-v5"] == sorted((a, 10, s) for a in ("gaifo", "vgaifo-so", "control-constant", "control-untrained-d")
                                         for s in (0, 1, 2))
    assert all(p.config.total_steps == (1_000_000 if p.env == "Swimmer-v5" else 300_000) for p in results)
    assert all(p.config.ppo.gamma == 0.9999 for p in results if p.env == "Swimmer-v5")

    # The shipped specs count the committed archives: on a clean clone the untrained-D control's
    # Hopper seed 0, archived in hopper_300k, is not run again, and nothing of another config stands in.
    rows = plan_runs(load_spec(REPO_ROOT / "configs" / "sweeps" / "untrained_d_rows.toml", cwd=REPO_ROOT))
    hopper0 = next(p for p in rows if (p.env, p.seed) == ("Hopper-v5", 0))
    if hopper0.status is RunStatus.NEW:  # a checkout that trained it keeps its own folder
        assert hopper0.archived.parent == REPO_ROOT / "docs" / "results" / "hopper_300k" / "runs" / "Hopper-v5"
        assert hopper0.archived.name.startswith("control-untrained-d-n10-s0-")
    assert not any(p.archived for p in rows if p.env == "HalfCheetah-v5")
    # and an option spec finds the protocol runs trained by hand with its option (no early stop on IDP)
    true_states = plan_runs(load_spec(REPO_ROOT / "configs" / "sweeps" / "idp_true_states.toml", cwd=REPO_ROOT))
    assert {p.seed for p in true_states if p.archived or p.status is not RunStatus.NEW} >= {0, 1}


# each task's shipped config file, configs/<name>.toml
_SHIPPED_CONFIGS = {"Swimmer-v5": "swimmer", "HalfCheetah-v5": "halfcheetah", "Hopper-v5": "hopper",
                    "Walker2d-v5": "walker2d", "InvertedPendulum-v5": "inverted_pendulum",
                    "InvertedDoublePendulum-v5": "inverted_double_pendulum"}


def _shipped(c: config_mod.TrainConfig, **sections: dict) -> config_mod.TrainConfig:
    """The run's task's shipped config (configs/<task>.toml) with the run's seed and algo, and the given
    keys of the given sections changed (`discriminator={"gradient_penalty": 10.0}`)."""
    shipped = config_mod.load_toml(REPO_ROOT / "configs" / f"{_SHIPPED_CONFIGS[c.env.id]}.toml")
    changed = {name: dataclasses.replace(getattr(shipped, name), **keys) for name, keys in sections.items()}
    return dataclasses.replace(shipped, seed=c.seed, algo=c.algo, **changed)


@pytest.mark.parametrize("name, option", [
    ("idp_absorbing", lambda c: c.discriminator.absorbing_state),
    ("idp_fixed_horizon", lambda c: c.env.fixed_horizon),
    ("ip_fixed_horizon", lambda c: c.env.fixed_horizon),
    ("ip_fixed_horizon_gradient_penalty",
     lambda c: c == _shipped(c, env={"fixed_horizon": True}, discriminator={"gradient_penalty": 10.0})),
    ("ip_joint", lambda c: c.observer.joint_weight == 0.5 and not c.env.fixed_horizon),
    ("ip_augment", lambda c: c.observer.augment_shift == 4 and not c.env.fixed_horizon),
    ("idp_true_states", lambda c: c.discriminator.imitator_true_states and c.algo == "vgaifo-so"),
    ("idp_observer_epochs", lambda c: c.observer.epochs == 4 and c.algo == "vgaifo-so"),
    ("idp_camera", lambda c: c.env.camera.distance == 2.0 and c.env.camera.lookat == (0.0, 0.0, 0.6)
     and c.algo == "vgaifo-so"),
    # the video baselines' locomotion cells: each task's shipped config, only the algo changed
    ("visual_baseline_rows", lambda c: c.algo in ("vgaifo", "tcn") and c == _shipped(c)),
    # the penalty's rows: each task's shipped config with only the penalty on
    ("vgaifoso_gradient_penalty_rows",
     lambda c: c.algo == "vgaifo-so" and c == _shipped(c, discriminator={"gradient_penalty": 10.0})),
    # both Hopper options together, nothing else changed
    ("hopper_vgaifoso_gp_init_log_std", lambda c: c.algo == "vgaifo-so" and c.env.id == "Hopper-v5"
     and c == _shipped(c, discriminator={"gradient_penalty": 10.0}, ppo={"init_log_std": -0.5})),
    ("idp_gaifo_gradient_penalty", lambda c: c.discriminator.gradient_penalty == 10.0 and c.algo == "gaifo"),
    ("swimmer_vgaifo_gradient_penalty", lambda c: c.discriminator.gradient_penalty == 10.0 and c.algo == "vgaifo"),
    ("idp_vgaifoso_gradient_penalty", lambda c: c.discriminator.gradient_penalty == 10.0 and c.algo == "vgaifo-so"),
    ("swimmer_vgaifoso_gradient_penalty",
     lambda c: c.discriminator.gradient_penalty == 10.0 and c.algo == "vgaifo-so" and c.env.id == "Swimmer-v5"),
    ("hopper_gaifo_gradient_penalty", lambda c: c.discriminator.gradient_penalty == 10.0 and c.algo == "gaifo"),
    ("hopper_vgaifoso_gradient_penalty",
     lambda c: c.discriminator.gradient_penalty == 10.0 and c.algo == "vgaifo-so" and c.env.id == "Hopper-v5"),
    ("walker2d_gaifo_gradient_penalty", lambda c: c.discriminator.gradient_penalty == 10.0 and c.algo == "gaifo"
     and c.env.id == "Walker2d-v5" and c.total_steps == 300_000),
    ("walker2d_gaifo_gradient_penalty_1m", lambda c: c.discriminator.gradient_penalty == 10.0 and c.algo == "gaifo"
     and c.env.id == "Walker2d-v5" and c.total_steps == 1_000_000),
    ("hopper_init_log_std", lambda c: c.ppo.init_log_std == -0.5 and c.env.id == "Hopper-v5"),
    ("walker2d_1m", lambda c: c.algo in ("vgaifo-so", "gaifo", "control-constant") and c.env.id == "Walker2d-v5"
     and c == dataclasses.replace(_shipped(c), total_steps=1_000_000)),
    ("walker2d_init_log_std", lambda c: c.algo == "vgaifo-so" and c.env.id == "Walker2d-v5"
     and c == _shipped(c, ppo={"init_log_std": -0.5})),
    ("swimmer_init_log_std", lambda c: c.ppo.init_log_std == -0.5 and c.env.id == "Swimmer-v5"),
    ("idp_vgaifoso_gradient_penalty_1m", lambda c: c.discriminator.gradient_penalty == 10.0 and c.total_steps == 1_000_000),
    ("swimmer_augment", lambda c: c.observer.augment_shift == 4 and c.env.id == "Swimmer-v5" and c.total_steps == 300_000),
    # the like-for-like default of the 300k Swimmer option sweeps: the shipped config, nothing changed
    ("swimmer_300k", lambda c: c == dataclasses.replace(config_mod.load_toml(REPO_ROOT / "configs" / "swimmer.toml"),
                                                        seed=c.seed, total_steps=300_000)),
    ("swimmer_joint", lambda c: c.observer.joint_weight == 0.5 and c.env.id == "Swimmer-v5" and c.total_steps == 300_000),
    ("swimmer_alignment", lambda c: c.observer.feature_alignment == 1000.0 and c.env.id == "Swimmer-v5"
     and c.total_steps == 300_000),
    ("swimmer_confidence", lambda c: c.observer.ensemble_heads == 5 and c.observer.expert_confidence == 1.0),
    # the state-only rows: GAIfO and the constant control, 5 seeds on four tasks at 300k
    ("state_only_rows", lambda c: c.algo in ("gaifo", "control-constant") and c.total_steps == 300_000
     and c.env.id in ("HalfCheetah-v5", "Hopper-v5", "Walker2d-v5", "Swimmer-v5")
     and (c.ppo.gamma == 0.9999) == (c.env.id == "Swimmer-v5")),
    # the pendulum rows: every run to its budget (no early stop), 100k on InvertedPendulum, 300k on the double
    ("pendulum_rows", lambda c: c.stop_at_normalized_return == 0.0
     and c.total_steps == {"InvertedPendulum-v5": 100_000, "InvertedDoublePendulum-v5": 300_000}[c.env.id]),
    # the demo-count sweep beside swimmer_300k: only num_demos differs from it
    ("swimmer_300k_demo_count", lambda c: c.num_demos != 10 and c == dataclasses.replace(
        config_mod.load_toml(REPO_ROOT / "configs" / "swimmer.toml"), seed=c.seed, total_steps=300_000, num_demos=c.num_demos)),
])
def test_the_option_specs_turn_their_option_on_for_every_run(name, option):
    plan = plan_runs(load_spec(REPO_ROOT / "configs" / "sweeps" / f"{name}.toml", cwd=REPO_ROOT))
    assert plan and all(option(p.config) for p in plan)
    # the results' protocol on the double pendulum: no run stops at a score on the true reward
    assert all(p.config.stop_at_normalized_return == 0.0 for p in plan if p.env == "InvertedDoublePendulum-v5")


# -- planning on real run folders ----------------------------------------------------------------


def train_into(run_dir: Path, cfg, ip_demos: Path) -> dict:
    video = load_demo_video(ip_demos, expect=cfg.env)
    states = load_expert_states(ip_demos, video, StatesPurpose.GAIFO_PRIVILEGED)
    return ImitationTrainer(cfg, video, states, run_dir, log=lambda _l: None).run()


def test_plan_classifies_real_folders(tmp_path, ip_demos):
    config_mod_file = tmp_path / "tiny.toml"
    config_mod_file.write_text(config_mod.to_toml(tiny_config("gaifo")))
    table = {"root": str(tmp_path / "root"), "algos": ["gaifo"], "envs": ["InvertedPendulum-v5"], "num_demos": [3],
             "seeds": [0, 1, 2, 3], "config": str(config_mod_file), "demos": {"InvertedPendulum-v5": str(ip_demos)}}
    spec = parse_spec(table)
    for seed in (0, 1, 2):
        summary = train_into(spec.run_dir("InvertedPendulum-v5", "gaifo", 3, seed),
                             run_config(spec, "InvertedPendulum-v5", "gaifo", 3, seed), ip_demos)
        assert summary["iterations"] == 2
    seed1 = spec.run_dir("InvertedPendulum-v5", "gaifo", 3, 1)
    (seed1 / "summary.json").unlink()            # killed after its last checkpoint
    seed2 = spec.run_dir("InvertedPendulum-v5", "gaifo", 3, 2)
    (seed2 / "summary.json").unlink()            # killed before any checkpoint
    (seed2 / "checkpoint.pt").unlink()
    plan = plan_runs(spec)
    assert [p.status for p in plan] == [RunStatus.COMPLETE, RunStatus.INTERRUPTED, RunStatus.PARTIAL, RunStatus.NEW]
    assert [p.seed for p in plan] == [0, 1, 2, 3]
    assert all(p.config_changes == () for p in plan)
    assert plan[1].engine == "serial" and plan[0].demos == ip_demos  # no run.json (trained in-process here)
    # An interrupted run resumes on the engine its run.json names; on Ray with the grid's layout where
    # the grid puts it on Ray, else with `vgaifoso train`'s defaults.
    RunFolder(seed1).write_run_info(ip_demos, "ray", "0" * 64)
    assert (plan_runs(spec)[1].engine, plan_runs(spec)[1].ray_layout) == ("ray", None)
    on_ray = plan_runs(parse_spec({**table, "engine": "ray"}))
    assert [(p.engine, p.ray_layout) for p in on_ray] == [("ray", (2, 1))] * 4
    RunFolder(seed1).run_file.unlink()

    # The spec changed since: a complete run keeps its own config, and the plan says where they differ.
    changed = plan_runs(parse_spec({**table, "total_steps": 1024}))
    assert changed[0].status is RunStatus.COMPLETE
    assert changed[0].config_changes == ("total_steps: 512 -> 1024",)

    # On a clone the run folders are gone and the report's archive of them is not: a spec naming the
    # archive plans the archived complete run as done, the others as before; a config that differs
    # in one key is another run.
    results = tmp_path / "results"
    assert core_main(["report", str(spec.run_dir("InvertedPendulum-v5", "gaifo", 3, 0)), "--out", str(results)]) == 0
    clone = {**table, "root": str(tmp_path / "clone"), "archives": [str(tmp_path)]}
    plan = plan_runs(parse_spec(clone))
    copy = results / "runs" / "InvertedPendulum-v5"
    assert [p.archived for p in plan] == [next(copy.iterdir()), None, None, None]
    assert [p.status for p in plan] == [RunStatus.NEW] * 4
    assert json.loads((plan[0].archived / "summary.json").read_text())["iterations"] == 2
    assert [p.archived for p in plan_runs(parse_spec({**clone, "total_steps": 1024}))] == [None] * 4
    assert plan_runs(parse_spec({**clone, "root": table["root"]}))[0].archived is None  # its own folder wins
    with pytest.raises(SpecError, match="key 'archives': .* holds no report archive"):
        parse_spec({**clone, "archives": [str(tmp_path / "root")]})

    moved = RunFolder(seed2).move_aside_partial()
    assert moved.name == "metrics.jsonl.aborted-1" and RunFolder(seed2).status() is RunStatus.NEW
    shutil.copy(moved, seed2 / "metrics.jsonl")
    assert RunFolder(seed2).move_aside_partial().name == "metrics.jsonl.aborted-2"
