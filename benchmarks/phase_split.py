"""Where a run's time went: the per-phase seconds of metrics.jsonl, summed and as shares.

    python benchmarks/phase_split.py RUN_DIR [RUN_DIR ...]

Phases: rendering (inside the rollout), the rest of the rollout (physics, acting), observer
training, observer inference, discriminator, the observer analysis, rewards, PPO and evaluation.
An archived run (a report's `runs/`) has its rows' phase times cut; its `phases.json` holds the totals.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from vgaifoso_core.phase_times import PHASES_FILE, phase_totals


def phase_split(run_dir: Path) -> dict[str, float]:
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines() if line.strip()]
    phases = phase_totals(rows)
    if not phases and (run_dir / PHASES_FILE).is_file():
        return json.loads((run_dir / PHASES_FILE).read_text())
    return phases


def main(argv: list[str]) -> int:
    if not argv:
        print(__doc__, file=sys.stderr)
        return 2
    for arg in argv:
        phases = phase_split(Path(arg))
        whole = sum(phases.values())
        print(f"{arg}: {whole:.1f} s in the phases")
        for name, seconds in sorted(phases.items(), key=lambda kv: -kv[1]):
            print(f"  {name:22s} {seconds:8.1f} s  {100 * seconds / whole:5.1f}%")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
