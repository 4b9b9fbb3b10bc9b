"""The cost-settings table (scripts/cost_settings.sh) from a report archive: per setting, iterations to
the stop, and the time to the stop that follows from them and from what the setting changes in an
iteration.

    python scripts/cost_table.py docs/results/cost_settings_ip/runs

Runs that share a machine with other work meet different minutes, so their own wall times (printed too)
compare badly. Iterations to the stop do not depend on the machine. What a setting changes in an
iteration is one phase's work, by a known factor (half the observer's minibatches: half its training);
the default runs' own phase shares (their phases.json) say what that phase costs. So a setting's time
to the stop, relative to the default's, is

    (its iterations / the default's) x (1 + share of the phase x (factor - 1)).
"""

from __future__ import annotations

import json
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

from vgaifoso_core import config as config_mod
from vgaifoso_core.config import TrainConfig
from vgaifoso_core.phase_times import PHASES_FILE
from vgaifoso_core.run_folder import CONFIG_FILE, SUMMARY_FILE
from vgaifoso_experiments.sweep_spec import flatten

MAIN = Path(__file__).resolve().parent.parent / "configs" / "main.toml"
IGNORED = ("seed", "final_eval_episodes")


def scaled_phase(cfg: TrainConfig, base: TrainConfig) -> tuple[str, float]:
    """The one phase a setting changes, and by what factor of the default's work."""
    o, b = cfg.observer, base.observer
    if o.minibatches_per_epoch != b.minibatches_per_epoch:
        return "observer_train", o.minibatches_per_epoch / b.minibatches_per_epoch
    if o.expert_transitions_per_iteration != b.expert_transitions_per_iteration:
        # frames predicted per iteration: the batch's (about one per step) and two per expert transition
        frames = lambda k: base.batch_steps + 2 * k  # noqa: E731
        return "observer_inference", frames(o.expert_transitions_per_iteration) / frames(b.expert_transitions_per_iteration)
    if cfg.eval_every != base.eval_every:
        return "evaluation", base.eval_every / cfg.eval_every
    raise ValueError("a setting this table does not model")


def setting_label(cfg: TrainConfig, base: TrainConfig) -> str:
    """The keys where a run's config is off the main job's, or 'default'."""
    main, mine = flatten(config_mod.to_dict(base)), flatten(config_mod.to_dict(cfg))
    return ", ".join(f"{k}={mine[k]}" for k in sorted(mine) if k not in IGNORED and mine[k] != main.get(k)) or "default"


def read_runs(archive: Path, base: TrainConfig) -> dict[str, list[dict]]:
    runs: dict[str, list[dict]] = defaultdict(list)
    for summary_path in sorted(archive.rglob(SUMMARY_FILE)):
        folder = summary_path.parent
        summary = json.loads(summary_path.read_text())
        cfg = config_mod.load_toml(folder / CONFIG_FILE)
        runs[setting_label(cfg, base)].append({
            "cfg": cfg, "seed": cfg.seed, "iterations": summary["iterations"], "env_steps": summary["env_steps"],
            "wall_time_s": summary["wall_time_s"], "final": summary.get("final_eval", {}).get("normalized_return"),
            "phases": json.loads((folder / PHASES_FILE).read_text()),
        })
    return runs


def main(argv: list[str]) -> int:
    if len(argv) != 1:
        print(__doc__, file=sys.stderr)
        return 2
    base = config_mod.load_toml(MAIN)
    runs = read_runs(Path(argv[0]), base)
    if "default" not in runs:
        print(f"{argv[0]}: no run of the default config to compare with", file=sys.stderr)
        return 2
    defaults = runs["default"]
    share = lambda phase: np.mean([r["phases"].get(phase, 0.0) / sum(r["phases"].values()) for r in defaults])  # noqa: E731
    print(f"The default's phase shares (mean over its {len(defaults)} runs): "
          + ", ".join(f"{p} {100 * share(p):.1f}%" for p in ("observer_train", "observer_inference", "evaluation")) + ".")
    print()
    print("| setting | seeds | iterations to the stop (per seed) | / default's on those seeds | phase changed, factor | iteration cost / default | "
          "time to the stop / default | held-out final | wall time per run (s) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for label in ["default", *sorted(k for k in runs if k != "default")]:
        rs = sorted(runs[label], key=lambda r: r["seed"])
        iters = np.mean([r["iterations"] for r in rs])
        seeds = {r["seed"] for r in rs}  # against the default on the same seeds
        base_iters = np.mean([r["iterations"] for r in defaults if r["seed"] in seeds] or [np.nan])
        if label == "default":
            phase, factor, cost = "-", "-", 1.0
        else:
            phase, f = scaled_phase(rs[0]["cfg"], base)
            factor, cost = f"{f:g}", 1.0 + share(phase) * (f - 1.0)
        finals = [r["final"] for r in rs if r["final"] is not None]
        final = f"{np.mean(finals):.3f} ({len(finals)} of {len(rs)})" if finals else "-"
        walls = ", ".join(f"{r['wall_time_s']:.0f}" for r in rs)
        print(f"| {label} | {', '.join(str(r['seed']) for r in rs)} | {iters:.1f} ({', '.join(str(r['iterations']) for r in rs)}) "
              f"| {iters / base_iters:.2f} | {phase}, {factor} | {cost:.2f} | **{iters / base_iters * cost:.2f}** | {final} "
              f"| {walls} |")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
