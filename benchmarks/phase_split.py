"""Where a run's time went: the per-phase seconds of metrics.jsonl, summed and as shares.

    python benchmarks/phase_split.py RUN_DIR [RUN_DIR ...]

Phases: rendering (inside the rollout), the rest of the rollout (physics, acting), observer
training, observer inference, discriminator, the observer analysis, rewards, PPO and evaluation.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path


def phase_split(run_dir: Path) -> dict[str, float]:
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines() if line.strip()]
    total = lambda key: sum(r.get(key, 0.0) for r in rows)  # noqa: E731
    render = total("time_render_s")
    update = total("time_reward_model_update_s")
    inner = {k: total(f"time_{k}_s") for k in ("observer_train", "observer_inference", "discriminator", "observer_analysis")}
    phases = {
        "rendering": render,
        "stepping+acting": total("time_rollout_s") - render,
        **inner,
        "reward model (other)": max(0.0, update - sum(inner.values())),
        "rewards": total("time_reward_s"),
        "ppo": total("time_ppo_s"),
        "evaluation": total("time_eval_s"),
    }
    return {k: v for k, v in phases.items() if v > 0}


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
