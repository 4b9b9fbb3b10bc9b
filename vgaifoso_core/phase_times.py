"""How to read the phase times of an iteration's metrics; light (no torch, no MuJoCo), so that the
Prometheus exporter and the dashboard generator can share it with the trainer."""

from __future__ import annotations


def discriminator_seconds(metrics: dict[str, float]) -> float | None:
    """The discriminator's phase time: its own where an observer shares the reward model's update,
    else (no observer) the whole update is the discriminator's."""
    return metrics.get("time_discriminator_s", metrics.get("time_reward_model_update_s"))
