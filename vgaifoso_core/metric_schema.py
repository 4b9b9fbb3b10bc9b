"""The metrics schema: every key of a run's per-iteration metrics row (metrics.jsonl), with its unit,
its kind and the role that produces it.

One owner for what a key means. The roles emit their keys (a learner its prefixed ones), the trainer
writes them, and the readers take their keys from here: the progress line (`progress` formats), the
report's archive (`archived`), the Prometheus exporter (services/metrics.py maps keys declared here)
and the dashboards (drawn from the exporter's metrics). Tests run every algorithm on both engines
and refuse a key that is not declared, so a new metric is added here first.

Light (no torch) so that the exporter and the report can read it.
"""

from __future__ import annotations

import re
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Literal

Kind = Literal["total", "count", "value", "seconds", "reason"]
"""total: a running total over the run (resumed segments included); count: this iteration's count;
value: this iteration's value (a mean, a last value, a setting); seconds: time spent in a phase this
iteration; reason: text saying why (present only when something was skipped)."""

PRODUCERS = ("trainer", "engine", "rollout", "replay", "observer", "discriminator", "policy", "tcn", "evaluation")
"""Who writes a key: the trainer's loop, the engine (serial or Ray coordinator), the rollout workers,
the replay store's clients, the three learners, TCN's embedder, the periodic evaluation."""


@dataclass(frozen=True)
class MetricKey:
    """One metrics-row key. `key` may hold one `<id>` placeholder (a worker's number)."""

    key: str
    unit: str
    kind: Kind
    producer: str
    help: str
    # How the progress line prints it ({} takes the value), or None: not on the progress line.
    progress: str | None = None
    # Kept in the report's archive of a run (what the tables and figures read).
    archived: bool = False


def _k(key: str, unit: str, kind: Kind, producer: str, help: str, **extra) -> MetricKey:
    return MetricKey(key, unit, kind, producer, help, **extra)


def _learner_health(learner_prefix: str, producer: str) -> tuple[MetricKey, MetricKey]:
    return (_k(f"{learner_prefix}_update_skipped", "updates", "count", producer,
               "1 when this iteration's update was undone for a non-finite loss or gradient"),
            _k(f"{learner_prefix}_skip_reason", "", "reason", producer, "what was not finite, when the update was undone"))


_PHASES = {
    "rollout": "collecting the iteration's steps (rendering included); on Ray the slowest worker's",
    "rollout_wait": "the coordinator waiting on the workers (Ray)",
    "render": "rendering frames, inside the rollout",
    "reward_model_update": "the reward model's whole update",
    "observer_train": "the observer's training steps",
    "observer_inference": "the observer's predictions for D",
    "observer_analysis": "the observer's error on the expert's held-out states",
    "discriminator": "D's update",
    "reward": "scoring the iteration's transitions",
    "ppo": "PPO's update",
    "eval": "the periodic evaluation",
    "checkpoint": "writing the previous iteration's checkpoint",
}

SCHEMA: tuple[MetricKey, ...] = (
    # the run's counters
    _k("iteration", "iterations", "total", "trainer", "iterations completed", archived=True),
    _k("env_steps", "steps", "total", "engine", "env steps collected", archived=True),
    _k("wall_time_s", "s", "total", "trainer", "wall time of the run, resumed segments included", archived=True),
    _k("frames_rendered", "frames", "count", "rollout", "camera frames rendered this iteration"),
    _k("records_written", "records", "count", "rollout", "replay records the workers wrote this iteration (Ray)"),
    _k("policy_version", "versions", "value", "engine", "version of the newest broadcast policy weights (Ray)"),
    _k("policy_lag", "versions", "value", "engine",
       "versions between the policy PPO starts from and the one the batch acted with"),
    _k("worker_<id>_version_lag", "versions", "value", "engine", "newest policy version minus a worker's (Ray)"),
    _k("actor_restarts", "restarts", "total", "engine", "rollout workers restarted after a failure (Ray)"),
    _k("replay_records_lost", "records", "total", "engine", "records lost with killed workers (Ray)"),
    # the replay store
    _k("replay_records", "records", "value", "replay", "records the store holds"),
    _k("replay_bytes", "bytes", "value", "replay", "bytes the store's records take"),
    _k("replay_rejected_records", "records", "total", "replay", "records skipped as corrupt or of a wrong schema"),
    _k("replay_store_retries", "retries", "total", "replay", "store calls retried after a lost connection"),
    # the imitator's episodes and rewards
    _k("imitation_reward_mean", "reward", "value", "trainer", "mean imitation reward of the iteration's transitions"),
    _k("imitation_novelty_bonus_mean", "reward", "value", "observer",
       "mean exploration bonus per step from the observer's disagreement (observer.novelty_bonus)"),
    _k("train_episode_true_return", "reward", "value", "rollout",
       "mean true return of the training episodes that ended (read for the report only, never learned from)"),
    _k("train_episode_length", "steps", "value", "rollout", "mean length of the training episodes that ended"),
    # evaluation
    _k("normalized_return", "ratio", "value", "evaluation", "0 = uniform random actions, 1 = the demonstrations",
       progress="norm {:.3f}", archived=True),
    _k("eval_mean_return", "reward", "value", "evaluation", "mean true return of the evaluation episodes",
       progress="return {:.1f}", archived=True),
    _k("eval_std_return", "reward", "value", "evaluation", "spread of the evaluation episodes' returns", archived=True),
    # the observer
    _k("observer_loss", "normalized MSE", "value", "observer", "the observer's training loss"),
    _k("observer_alignment_loss", "CORAL distance", "value", "observer",
       "the CORAL distance between the encoder's features on imitator and expert frames (observer.feature_alignment)"),
    _k("observer_l2_error_imitator", "state units", "value", "observer", "L2 error on the imitator's own states"),
    _k("observer_l2_error_expert", "state units", "value", "observer",
       "L2 error on the expert's held-out states (measured, never trained on)", progress="obs L2 expert {:.3f}",
       archived=True),
    _k("observer_inference_frames", "frames", "count", "observer", "frames the observer read for D this iteration"),
    _k("observer_disagreement_imitator", "normalized variance", "value", "observer",
       "median spread of the ensemble heads on the imitator's frames (observer.ensemble_heads)"),
    _k("observer_disagreement_expert", "normalized variance", "value", "observer",
       "median spread of the ensemble heads on the expert's frames (observer.ensemble_heads)"),
    _k("observer_samples_per_s", "samples/s", "value", "observer", "the observer's training throughput"),
    *_learner_health("observer", "observer"),
    # the discriminator
    _k("discriminator_loss", "nats", "value", "discriminator", "D's loss (its gradient penalty included)"),
    _k("discriminator_accuracy", "ratio", "value", "discriminator", "mean of D's accuracy on the two sides",
       progress="D acc {:.2f}", archived=True),
    _k("discriminator_accuracy_imitator", "ratio", "value", "discriminator", "D's accuracy on the imitator's transitions"),
    _k("discriminator_accuracy_expert", "ratio", "value", "discriminator", "D's accuracy on the expert's transitions"),
    _k("discriminator_d_imitator_mean", "probability", "value", "discriminator", "mean D on the imitator's side"),
    _k("discriminator_d_expert_mean", "probability", "value", "discriminator", "mean D on the expert's side"),
    _k("discriminator_gradient_penalty", "", "value", "discriminator", "the gradient penalty term (option)"),
    _k("discriminator_absorbing_reward", "reward", "value", "discriminator",
       "the absorbing state's reward (discriminator.absorbing_state)"),
    _k("discriminator_expert_effective_fraction", "ratio", "value", "discriminator",
       "Kish's effective share of D's expert draws (observer.expert_confidence)"),
    _k("discriminator_samples_per_s", "samples/s", "value", "discriminator", "D's training throughput"),
    *_learner_health("discriminator", "discriminator"),
    _k("joint_loss", "", "value", "observer", "MSE + joint_weight x D's loss (observer.joint_weight)"),
    _k("joint_observer_mse", "normalized MSE", "value", "observer", "the joint steps' MSE part"),
    _k("joint_discriminator_loss", "nats", "value", "observer", "the joint steps' D part"),
    _k("tcn_pretrain_loss_final", "", "value", "tcn", "TCN's triplet loss over its last pre-training updates"),
    # PPO
    _k("ppo_policy_loss", "", "value", "policy", "PPO's clipped surrogate loss"),
    _k("ppo_value_loss", "", "value", "policy", "PPO's value loss"),
    _k("ppo_entropy", "nats", "value", "policy", "mean entropy of the action distribution"),
    _k("ppo_approx_kl", "nats", "value", "policy", "approximate KL(old || new), k3 estimator"),
    _k("ppo_clip_fraction", "ratio", "value", "policy", "share of samples whose ratio was clipped"),
    _k("ppo_explained_variance", "ratio", "value", "policy", "how much of the returns' variance the value explains"),
    _k("ppo_grad_norm", "", "value", "policy", "gradient norm before clipping"),
    _k("ppo_learning_rate", "", "value", "policy", "Adam's learning rate after annealing"),
    _k("ppo_log_std_mean", "", "value", "policy", "mean log standard deviation of the policy"),
    _k("ppo_reward_mean", "reward", "value", "policy", "mean reward PPO learned from, before scaling"),
    _k("ppo_behaviour_weight_mean", "ratio", "value", "policy",
       "mean truncated weight of a lagged batch's samples (ppo.lag_correction)"),
    _k("policy_samples_per_s", "samples/s", "value", "policy", "PPO's training throughput"),
    *_learner_health("ppo", "policy"),
    # where the time went
    *(_k(f"time_{phase}_s", "s", "seconds", "trainer" if phase in ("eval", "checkpoint") else "engine", why)
      for phase, why in _PHASES.items()),
)

BY_KEY: dict[str, MetricKey] = {m.key: m for m in SCHEMA}
_PATTERNS = [(re.compile(re.escape(m.key).replace(re.escape("<id>"), r"\d+")), m) for m in SCHEMA if "<id>" in m.key]

ARCHIVED_KEYS: tuple[str, ...] = tuple(m.key for m in SCHEMA if m.archived)
"""What the report's archive keeps of a metrics row."""

PROGRESS: tuple[MetricKey, ...] = tuple(m for m in SCHEMA if m.progress is not None)
"""The keys on the progress line, in its order."""

SKIPPED_KEYS: dict[str, str] = {m.producer: m.key for m in SCHEMA if m.key.endswith("_update_skipped")}
"""Per learner (observer, discriminator, policy), the key that says its update was undone."""
SKIP_REASON_KEYS: dict[str, str] = {m.producer: m.key for m in SCHEMA if m.kind == "reason"}
"""Per learner, the key that says why."""


def lookup(key: str) -> MetricKey | None:
    """The declaration of a metrics-row key, placeholders matched; None if undeclared."""
    if key in BY_KEY:
        return BY_KEY[key]
    return next((m for pattern, m in _PATTERNS if pattern.fullmatch(key)), None)


def undeclared(keys: Iterable[str]) -> list[str]:
    """The keys this schema does not declare, sorted."""
    return sorted({k for k in keys if lookup(k) is None})


def progress_parts(row: dict) -> list[str]:
    """The progress line's parts for a metrics row, for the keys it holds."""
    return [m.progress.format(row[m.key]) for m in PROGRESS if m.key in row]
