"""A Markdown table of run folders, one row per run: what a report's notes quote per seed.

    python scripts/summarize_runs.py [--target 0.95] [--last 20] RUN_DIR_OR_ROOT [...]

Per run: its config variant (the report's label: the keys where it differs from the default among the
runs of its env, algorithm and demo count), its held-out final (normalized, and its return), the mean of
its last 5 periodic evaluations, its best evaluation and where, the env steps to the target, the
observer's L2 error on the expert's states and D's accuracy averaged over its last iterations, and its
wall time. Folders are read as `vgaifoso report` reads them (report archives included), so the figures
are the report's.
"""

from __future__ import annotations

import argparse
import math

import numpy as np

from vgaifoso_core.evaluation import figure_text
from vgaifoso_reporting.report import RunRecord, find_runs, group_runs


def _mean_last(run: RunRecord, key: str, n: int) -> float:
    values = [float(r[key]) for r in run.rows if key in r][-n:]
    return float(np.nanmean(values)) if values else math.nan


def run_row(run: RunRecord, target: float, last: int, variant: str = "") -> list[str]:
    """The table's cells for one run; `variant` its config variant's label ('' for the default)."""
    evals = run.evals
    best = max(evals, key=lambda r: r["normalized_return"]) if evals else None
    final = figure_text(run.final_normalized) + ("" if run.held_out is not None else " (last periodic)")
    steps = run.steps_to(target)
    return [
        run.env, run.algo, str(run.num_demos), str(run.seed), f"`{variant}`" if variant else "default", final,
        figure_text(run.final_return, 0),
        figure_text(run.last_mean_normalized(5)),
        f"{best['normalized_return']:.3f} ({best['env_steps'] / 1e3:.0f}k)" if best else "-",
        f"{steps:,}" if steps is not None else "not reached",
        figure_text(_mean_last(run, "observer_l2_error_expert", last), 2),
        figure_text(_mean_last(run, "discriminator_accuracy", last), 2),
        f"{run.env_steps:,}", figure_text(run.wall_time_s / 60, 1) + " min" + ("" if run.complete else " (running)"),
    ]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+", help="run folders, or folders to find them below")
    p.add_argument("--target", type=float, default=0.95, help="normalized return for the steps column")
    p.add_argument("--last", type=int, default=20, help="iterations the observer and D columns average over")
    args = p.parse_args()
    records, notes = find_runs(args.runs)
    for note in notes:
        print(f"<!-- {note} -->")
    header = ["env", "algo", "demos", "seed", "variant", "held-out final", "its return", "last 5", "best (at)",
              f"env steps to {args.target}", f"observer L2 on the expert, last {args.last} it.",
              f"D accuracy, last {args.last} it.", "env steps", "wall time"]
    print("| " + " | ".join(header) + " |")
    print("|" + "---|" * len(header))
    variants = {id(run): series.variant for series in group_runs(records) for run in series.runs}
    for run in sorted(records, key=lambda r: (r.env, r.algo, r.num_demos, variants[id(r)], r.seed, str(r.path))):
        print("| " + " | ".join(run_row(run, args.target, args.last, variants[id(run)])) + " |")


if __name__ == "__main__":
    main()
