"""A Markdown table of run folders: steps and wall time to a normalized-return target, per algorithm.

    python scripts/summarize_runs.py [--target 0.95] RUN_DIR [RUN_DIR ...]
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict
from pathlib import Path

import numpy as np


def first_reaching(run: Path, target: float) -> tuple[int | None, float | None, float]:
    """(env steps, wall seconds) of the first evaluation at or above target, and the best normalized return."""
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines() if line.strip()]
    best = max((r["normalized_return"] for r in rows if "normalized_return" in r), default=float("nan"))
    for r in rows:
        if r.get("normalized_return", -1e9) >= target:
            return r["env_steps"], r["wall_time_s"], best
    return None, None, best


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+", type=Path)
    p.add_argument("--target", type=float, default=0.95)
    args = p.parse_args()
    groups: dict[tuple[str, str], list[tuple[int, int | None, float | None, float, int]]] = defaultdict(list)
    for run in args.runs:
        summary = json.loads((run / "summary.json").read_text())
        steps, wall, best = first_reaching(run, args.target)
        groups[(summary["algo"], summary["env"])].append((summary["seed"], steps, wall, best, summary["env_steps"]))
    print(f"| algo | env | seeds | env steps to >= {args.target} (each seed) | wall s to it (each seed) | mean steps | best normalized (each seed) |")
    print("|---|---|---|---|---|---|---|")
    for (algo, env), rows in sorted(groups.items()):
        rows.sort()
        steps = [s if s is not None else f"not in {n}" for _, s, _, _, n in rows]
        walls = [f"{w:.0f}" if w is not None else "-" for _, _, w, _, _ in rows]
        reached = [s for _, s, _, _, _ in rows if s is not None]
        mean = f"{np.mean(reached):.0f}" if len(reached) == len(rows) else "-"
        bests = [f"{b:.3f}" for *_, b, _ in rows]
        print(f"| {algo} | {env} | {len(rows)} | {', '.join(map(str, steps))} | {', '.join(walls)} | {mean} | {', '.join(bests)} |")


if __name__ == "__main__":
    main()
