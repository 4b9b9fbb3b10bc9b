"""Does the observer's reading of the expert's video gate imitation? Each evaluation's normalized return
beside the observer's L2 error on the expert's held-out states at that iteration, for runs with an
observer (vgaifo-so, control-untrained-d, with the expert-states file).

    python scripts/observer_vs_return.py RUN_DIR [RUN_DIR ...] [--at 100000 200000 300000]

Prints, per run, the two numbers at the evaluations nearest the `--at` env steps and at the end, and
Spearman's rank correlation between them over all evaluations: per run, and pooled over the runs.
"""

from __future__ import annotations

import argparse

import numpy as np

from vgaifoso_reporting.report import RunRecord, find_runs
from vgaifoso_experiments.stats import spearman


def paired(run: RunRecord) -> list[tuple[int, float, float]]:
    """(env steps, observer L2 error on the expert, normalized return) per evaluation: the observer
    error logged at or before the evaluation's iteration (the observer that made its reward)."""
    errors = run.observer_curve()  # x: iteration
    out = []
    for ev in run.evals:
        i = int(np.searchsorted(errors.x, ev["iteration"], side="right")) - 1
        if i >= 0:
            out.append((int(ev["env_steps"]), errors.y[i], float(ev["normalized_return"])))
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+")
    p.add_argument("--at", type=int, nargs="*", default=[100_000, 200_000, 300_000])
    args = p.parse_args()
    records, notes = find_runs(args.runs)
    for note in notes:
        print(f"note: {note}")
    pooled: list[tuple[int, float, float]] = []
    header = " | ".join(f"{s // 1000}k: L2 / norm" for s in args.at)
    print(f"| run | {header} | end: L2 / norm | Spearman (evals) |")
    print("|---" * (len(args.at) + 3) + "|")
    for run in records:
        pairs = paired(run)
        if len(pairs) < 2:
            print(f"| {run.path} | no observer error logged beside its evaluations |")
            continue
        pooled += pairs
        steps = np.array([s for s, _, _ in pairs])
        cells = []
        for target in args.at:
            _, err, score = pairs[int(np.argmin(np.abs(steps - target)))] if steps.max() >= target else (0, None, None)
            cells.append("-" if err is None else f"{err:.2f} / {score:.2f}")
        rho = spearman([e for _, e, _ in pairs], [n for _, _, n in pairs])
        print(f"| {run.path} | {' | '.join(cells)} | {pairs[-1][1]:.2f} / {pairs[-1][2]:.2f} | {rho:.2f} ({len(pairs)}) |")
    if len(pooled) >= 2:
        rho = spearman([e for _, e, _ in pooled], [n for _, _, n in pooled])
        print(f"\npooled over {len(records)} runs: Spearman {rho:.2f} over {len(pooled)} evaluations")


if __name__ == "__main__":
    main()
