"""How to read the phase times of an iteration's metrics; light (no torch, no MuJoCo), so that the
Prometheus exporter, the dashboard generator and the report's archive can share it with the trainer."""

from __future__ import annotations

from collections.abc import Iterable

PHASES_FILE = "phases.json"
"""In an archived run folder: its seconds per phase (`phase_totals`), since the archive cuts the rows'
phase times: where a run's time went stays redrawable from the archive."""

_REWARD_MODEL_PARTS = ("observer_train", "observer_inference", "discriminator", "observer_analysis")


def discriminator_seconds(metrics: dict[str, float]) -> float | None:
    """The discriminator's phase time: its own where an observer shares the reward model's update,
    else (no observer) the whole update is the discriminator's."""
    return metrics.get("time_discriminator_s", metrics.get("time_reward_model_update_s"))


def phase_totals(rows: Iterable[dict]) -> dict[str, float]:
    """Seconds per phase over a run's metrics rows: rendering (inside the rollout), the rest of the
    rollout (physics, acting), the reward model's parts, rewards, PPO and evaluation; phases that took
    no time are left out."""
    rows = list(rows)
    total = lambda key: sum(r.get(key, 0.0) for r in rows)  # noqa: E731
    render = total("time_render_s")
    inner = {k: total(f"time_{k}_s") for k in _REWARD_MODEL_PARTS}
    phases = {
        "rendering": render,
        "stepping+acting": total("time_rollout_s") - render,
        **inner,
        "reward model (other)": max(0.0, total("time_reward_model_update_s") - sum(inner.values())),
        "rewards": total("time_reward_s"),
        "ppo": total("time_ppo_s"),
        "evaluation": total("time_eval_s"),
    }
    return {k: v for k, v in phases.items() if v > 0}
