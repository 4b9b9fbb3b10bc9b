"""Prometheus metrics of a training run: the names, and an exporter that owns its own registry.

Names follow Prometheus conventions: a `vgaifoso_` prefix, base units in the name (`_seconds`,
`_bytes`, `_ratio` for fractions in 0..1), `_total` on counters and only there. Every series
carries the low-cardinality labels `run`, `algo`, `env`; a few add one more bounded label
(`learner`, `side`, `loss`, `phase`, `worker`, `actor_kind`).

Iteration time is a Histogram by `phase`, not a gauge of the last value: its `_sum` is the
counter of total seconds per phase (so `rate(_sum)` gives each phase's share of wall time, the
figure that tells where time goes), `_count` counts iterations, and the buckets show spikes that
a last-value gauge sampled every 15 s would miss. Unlike a Summary it aggregates across runs and
workers. 11 buckets x 8 phases per run is a small cost.

The exporter never touches prometheus_client's global default registry, so tests and several
runs in one process do not collide.
"""

from __future__ import annotations

import math
import re
import threading
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Literal
from wsgiref.simple_server import WSGIServer

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram
from prometheus_client.exposition import start_wsgi_server

from vgaifoso_core.phase_times import discriminator_seconds

# -- metric names ---------------------------------------------------------------------------------

ENV_STEPS_TOTAL = "vgaifoso_env_steps_total"
"""Environment steps taken by the rollout workers (steps; counter)."""
FRAMES_RENDERED_TOTAL = "vgaifoso_frames_rendered_total"
"""Camera frames rendered by the rollout workers (frames; counter)."""
ITERATIONS_TOTAL = "vgaifoso_iterations_total"
"""Training iterations completed (iterations; counter)."""
ROLLOUT_THROUGHPUT = "vgaifoso_rollout_env_steps_per_second"
"""Env steps per second of the last rollout phase, rendering included (steps/s; gauge)."""
LEARNER_THROUGHPUT = "vgaifoso_learner_samples_per_second"
"""Samples a learner consumed per second in its last update, by `learner` (samples/s; gauge)."""
REPLAY_RECORDS = "vgaifoso_replay_records"
"""Records held by the replay store now (records; gauge)."""
REPLAY_BYTES = "vgaifoso_replay_bytes"
"""Memory the replay store's records take now (bytes; gauge)."""
LOSS = "vgaifoso_loss"
"""Last value of a training loss, by `loss` (loss units; gauge)."""
PPO_ENTROPY = "vgaifoso_ppo_entropy"
"""Mean entropy of the policy's action distribution in the last PPO update (nats; gauge)."""
PPO_APPROX_KL = "vgaifoso_ppo_approx_kl"
"""Approximate KL(old || new) of the last PPO update, k3 estimator (nats; gauge)."""
PPO_CLIP_FRACTION = "vgaifoso_ppo_clip_fraction_ratio"
"""Fraction of samples whose probability ratio was clipped in the last PPO update (0..1; gauge)."""
DISCRIMINATOR_ACCURACY = "vgaifoso_discriminator_accuracy_ratio"
"""Discriminator accuracy on imitator, expert, or both sides' transitions, by `side` (0..1; gauge)."""
OBSERVER_L2_ERROR = "vgaifoso_observer_l2_error"
"""Observer's mean L2 error on true states, by `side` (expert = held-out demo states) (state units; gauge)."""
EVAL_NORMALIZED_RETURN = "vgaifoso_eval_normalized_return"
"""Normalized return of the last evaluation: 0 = random, 1 = demonstrator (ratio; gauge)."""
EVAL_MEAN_RETURN = "vgaifoso_eval_mean_return"
"""Mean true environment return of the last evaluation (reward units; gauge)."""
POLICY_VERSION = "vgaifoso_policy_version"
"""Version of the newest policy weights broadcast by the coordinator (version number; gauge)."""
POLICY_LAG = "vgaifoso_policy_lag"
"""Versions between the policy PPO starts its update from and the one the batch acted with: 0 under the
strict schedule, 1 when collection overlaps learning (versions; gauge)."""
WORKER_VERSION_LAG = "vgaifoso_worker_policy_version_lag"
"""Newest policy version minus the version a worker acts with, by `worker` (versions; gauge)."""
ITERATION_PHASE_SECONDS = "vgaifoso_iteration_phase_seconds"
"""Time one iteration spent in a phase, by `phase`; `_sum` totals it (seconds; histogram)."""
RUN_WALL_SECONDS = "vgaifoso_run_wall_seconds"
"""Wall time of the run so far, resumed segments included (seconds; gauge)."""
ACTOR_RESTARTS_TOTAL = "vgaifoso_actor_restarts_total"
"""Actors restarted after a failure, by `actor_kind` (restarts; counter)."""
REPLAY_RECORDS_LOST_TOTAL = "vgaifoso_replay_records_lost_total"
"""Records lost with a killed rollout worker before they reached the store (records; counter)."""
REPLAY_RECORDS_REJECTED_TOTAL = "vgaifoso_replay_records_rejected_total"
"""Records the replay store rejected as corrupt or of a wrong schema (records; counter)."""
LEARNER_UPDATES_SKIPPED_TOTAL = "vgaifoso_learner_updates_skipped_total"
"""Learner updates skipped because a loss or gradient was not finite, by `learner` (updates; counter)."""

# -- label values ---------------------------------------------------------------------------------

COMMON_LABELS = ("run", "algo", "env")
"""Labels on every series: one run of one algorithm on one env."""
LEARNERS = ("observer", "discriminator", "policy")
"""Values of the `learner` label."""
SIDES = ("imitator", "expert", "both")
"""Values of the `side` label (`both` = the mean of the two sides' accuracies)."""
LOSSES = ("observer_mse", "discriminator", "ppo_policy", "ppo_value", "joint")
"""Values of the `loss` label."""
PHASES = ("rollout", "render", "observer_train", "observer_inference", "discriminator", "ppo", "eval", "checkpoint")
"""Values of the `phase` label; `render` is a part of `rollout`; under the overlapped schedule `rollout`
runs beside the learners' phases, under the strict one no two phases overlap."""
PHASE_BUCKETS = (0.01, 0.03, 0.1, 0.3, 1.0, 3.0, 10.0, 30.0, 100.0, 300.0, 1000.0)
"""Histogram bounds in seconds: phases here take from milliseconds (discriminator) to minutes (eval)."""

Kind = Literal["counter", "gauge", "histogram"]


@dataclass(frozen=True)
class MetricSpec:
    """One metric: its name, type, HELP text, base unit ("" if none) and extra labels."""

    name: str
    kind: Kind
    help: str
    unit: str = ""
    labels: tuple[str, ...] = ()


SPECS: tuple[MetricSpec, ...] = (
    MetricSpec(ENV_STEPS_TOTAL, "counter", "Environment steps taken by the rollout workers."),
    MetricSpec(FRAMES_RENDERED_TOTAL, "counter", "Camera frames rendered by the rollout workers."),
    MetricSpec(ITERATIONS_TOTAL, "counter", "Training iterations completed."),
    MetricSpec(ROLLOUT_THROUGHPUT, "gauge", "Env steps per second of the last rollout phase, rendering included."),
    MetricSpec(LEARNER_THROUGHPUT, "gauge", "Samples per second a learner consumed in its last update.",
               labels=("learner",)),
    MetricSpec(REPLAY_RECORDS, "gauge", "Records held by the replay store."),
    MetricSpec(REPLAY_BYTES, "gauge", "Bytes the replay store's records take.", unit="bytes"),
    MetricSpec(LOSS, "gauge", "Last value of a training loss.", labels=("loss",)),
    MetricSpec(PPO_ENTROPY, "gauge", "Mean policy entropy in the last PPO update, nats."),
    MetricSpec(PPO_APPROX_KL, "gauge", "Approximate KL(old||new) of the last PPO update, nats."),
    MetricSpec(PPO_CLIP_FRACTION, "gauge", "Fraction of samples clipped in the last PPO update.", unit="ratio"),
    MetricSpec(DISCRIMINATOR_ACCURACY, "gauge", "Discriminator accuracy by side (both = mean of the two sides).",
               unit="ratio", labels=("side",)),
    MetricSpec(OBSERVER_L2_ERROR, "gauge", "Observer mean L2 error on true states (expert = held-out demo states).",
               labels=("side",)),
    MetricSpec(EVAL_NORMALIZED_RETURN, "gauge", "Normalized return of the last evaluation (0 random, 1 demonstrator)."),
    MetricSpec(EVAL_MEAN_RETURN, "gauge", "Mean true environment return of the last evaluation."),
    MetricSpec(POLICY_VERSION, "gauge", "Version of the newest policy weights broadcast."),
    MetricSpec(POLICY_LAG, "gauge", "Policy versions between PPO's starting point and the batch's actions."),
    MetricSpec(WORKER_VERSION_LAG, "gauge", "Newest policy version minus the version a worker acts with.",
               labels=("worker",)),
    MetricSpec(ITERATION_PHASE_SECONDS, "histogram", "Seconds one iteration spent in a phase.", unit="seconds",
               labels=("phase",)),
    MetricSpec(RUN_WALL_SECONDS, "gauge", "Wall time of the run so far, resumed segments included.", unit="seconds"),
    MetricSpec(ACTOR_RESTARTS_TOTAL, "counter", "Actors restarted after a failure.", labels=("actor_kind",)),
    MetricSpec(REPLAY_RECORDS_LOST_TOTAL, "counter", "Records lost with a killed rollout worker."),
    MetricSpec(REPLAY_RECORDS_REJECTED_TOTAL, "counter", "Records rejected by the replay store as corrupt."),
    MetricSpec(LEARNER_UPDATES_SKIPPED_TOTAL, "counter", "Learner updates skipped for a non-finite loss.",
               labels=("learner",)),
)
"""Every metric the exporter creates; tests check the naming rules over this tuple."""

# -- how the trainer's per-iteration dict maps onto metrics ---------------------------------------

_CUMULATIVE_COUNTERS: dict[str, tuple[str, dict[str, str]]] = {
    "env_steps": (ENV_STEPS_TOTAL, {}),
    "iteration": (ITERATIONS_TOTAL, {}),
    "actor_restarts": (ACTOR_RESTARTS_TOTAL, {"actor_kind": "rollout_worker"}),
    "replay_records_lost": (REPLAY_RECORDS_LOST_TOTAL, {}),
    "replay_rejected_records": (REPLAY_RECORDS_REJECTED_TOTAL, {}),
}
"""Keys whose values are running totals: the counter advances by the difference to the last value."""
_PER_ITERATION_COUNTERS: dict[str, tuple[str, dict[str, str]]] = {
    "frames_rendered": (FRAMES_RENDERED_TOTAL, {}),
    "observer_update_skipped": (LEARNER_UPDATES_SKIPPED_TOTAL, {"learner": "observer"}),
    "discriminator_update_skipped": (LEARNER_UPDATES_SKIPPED_TOTAL, {"learner": "discriminator"}),
    "ppo_update_skipped": (LEARNER_UPDATES_SKIPPED_TOTAL, {"learner": "policy"}),
}
"""Keys whose values count this iteration only: the counter advances by the value."""
_GAUGES: dict[str, tuple[str, dict[str, str]]] = {
    "observer_loss": (LOSS, {"loss": "observer_mse"}),
    "discriminator_loss": (LOSS, {"loss": "discriminator"}),
    "ppo_policy_loss": (LOSS, {"loss": "ppo_policy"}),
    "ppo_value_loss": (LOSS, {"loss": "ppo_value"}),
    "joint_loss": (LOSS, {"loss": "joint"}),  # option observer.joint_weight: MSE + weight x D's loss
    "ppo_entropy": (PPO_ENTROPY, {}),
    "ppo_approx_kl": (PPO_APPROX_KL, {}),
    "ppo_clip_fraction": (PPO_CLIP_FRACTION, {}),
    "discriminator_accuracy": (DISCRIMINATOR_ACCURACY, {"side": "both"}),
    "discriminator_accuracy_imitator": (DISCRIMINATOR_ACCURACY, {"side": "imitator"}),
    "discriminator_accuracy_expert": (DISCRIMINATOR_ACCURACY, {"side": "expert"}),
    "observer_l2_error_expert": (OBSERVER_L2_ERROR, {"side": "expert"}),
    "observer_l2_error_imitator": (OBSERVER_L2_ERROR, {"side": "imitator"}),
    "normalized_return": (EVAL_NORMALIZED_RETURN, {}),
    "eval_mean_return": (EVAL_MEAN_RETURN, {}),
    "wall_time_s": (RUN_WALL_SECONDS, {}),
    "policy_version": (POLICY_VERSION, {}),
    "policy_lag": (POLICY_LAG, {}),
    "replay_records": (REPLAY_RECORDS, {}),
    "replay_bytes": (REPLAY_BYTES, {}),
    **{f"{learner}_samples_per_s": (LEARNER_THROUGHPUT, {"learner": learner}) for learner in LEARNERS},
}
"""Keys set as gauges, with the extra label values of their series."""
_PHASE_KEYS = {f"time_{phase}_s": phase for phase in PHASES}
"""`time_<phase>_s` keys observed into the phase histogram."""
_WORKER_LAG_KEY = re.compile(r"worker_(\d+)_version_lag")
"""Per-worker version lag keys of the Ray engine, `worker_<id>_version_lag`."""


def _as_float(value: object) -> float | None:
    """The value as a float, or None for what a metric cannot take (strings, None)."""
    if isinstance(value, (str, bytes)) or value is None:
        return None
    try:
        return float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return None


def _check(label: str, value: str, allowed: tuple[str, ...]) -> str:
    """Refuse label values outside the bounded set, so a typo cannot add series."""
    if value not in allowed:
        raise ValueError(f"{label} must be one of {allowed}, got {value!r}")
    return value


class MetricsExporter:
    """Creates all metrics of one run in its own registry and serves them over HTTP on request."""

    def __init__(self, run: str, algo: str, env: str, registry: CollectorRegistry | None = None):
        self.registry = registry if registry is not None else CollectorRegistry()
        self._common = {"run": run, "algo": algo, "env": env}
        self._metrics: dict[str, Counter | Gauge | Histogram] = {}
        for spec in SPECS:
            labels = [*COMMON_LABELS, *spec.labels]
            if spec.kind == "counter":
                metric: Counter | Gauge | Histogram = Counter(spec.name, spec.help, labels, registry=self.registry)
            elif spec.kind == "gauge":
                metric = Gauge(spec.name, spec.help, labels, registry=self.registry)
            else:
                metric = Histogram(spec.name, spec.help, labels, registry=self.registry, buckets=PHASE_BUCKETS)
            self._metrics[spec.name] = metric
        # Series that rate() and dashboards need before the first event: zero counters, empty phases.
        for name in (ENV_STEPS_TOTAL, FRAMES_RENDERED_TOTAL, ITERATIONS_TOTAL,
                     REPLAY_RECORDS_LOST_TOTAL, REPLAY_RECORDS_REJECTED_TOTAL):
            self._child(name)
        for learner in LEARNERS:
            self._child(LEARNER_UPDATES_SKIPPED_TOTAL, learner=learner)
        self._child(ACTOR_RESTARTS_TOTAL, actor_kind="rollout_worker")
        for phase in PHASES:
            self._child(ITERATION_PHASE_SECONDS, phase=phase)
        self._last_cumulative: dict[str, float] = {}
        self._lock = threading.Lock()
        self._server: WSGIServer | None = None
        self._thread: threading.Thread | None = None

    def _child(self, name: str, **labels: str):
        """The series of metric `name` for this run with the given extra labels."""
        return self._metrics[name].labels(**self._common, **labels)

    # -- the trainer's per-iteration dict ---------------------------------------------------------

    def record_iteration(self, metrics: Mapping[str, float]) -> None:
        """Map one iteration's metrics dict onto the metrics; unknown keys are ignored, missing ones
        leave their metric as it was, non-finite counts and times are dropped (a counter must not go
        NaN). Running totals such as `env_steps` advance their counter by the difference to the
        value seen last; the first value counts whole, so the counter equals the run's total even
        after a resume; a smaller value (a restore to an older checkpoint) only resets the baseline.
        The rollout throughput needs this iteration's steps: known from the first iteration of a fresh
        run on, and from the second record after a resume (whose first total spans many iterations)."""
        values = {k: v for k, v in ((k, _as_float(v)) for k, v in metrics.items()) if v is not None}
        with self._lock:
            steps_delta: float | None = None
            for key, (name, labels) in _CUMULATIVE_COUNTERS.items():
                value = values.get(key)
                if value is None or not math.isfinite(value) or value < 0:
                    continue
                last = self._last_cumulative.get(key)
                delta = value if last is None else max(value - last, 0.0)
                self._last_cumulative[key] = value
                self._child(name, **labels).inc(delta)
                if key == "env_steps" and (value >= last if last is not None else values.get("iteration") == 1):
                    steps_delta = delta  # a fresh run's first total is its first iteration's steps
        for key, (name, labels) in _PER_ITERATION_COUNTERS.items():
            value = values.get(key)
            if value is not None and math.isfinite(value) and value >= 0:
                self._child(name, **labels).inc(value)
        for key, (name, labels) in _GAUGES.items():
            if key in values:
                self._child(name, **labels).set(values[key])  # NaN shows as NaN: a diverging loss is news
        for key, value in values.items():
            match = _WORKER_LAG_KEY.fullmatch(key)
            if match and math.isfinite(value):
                self.set_worker_lag(match.group(1), int(value))
        if (seconds := discriminator_seconds(values)) is not None:
            values["time_discriminator_s"] = seconds
        for key, phase in _PHASE_KEYS.items():
            seconds = values.get(key)
            if seconds is not None and math.isfinite(seconds) and seconds >= 0:
                self._child(ITERATION_PHASE_SECONDS, phase=phase).observe(seconds)
        rollout_seconds = values.get("time_rollout_s")
        if steps_delta is not None and rollout_seconds is not None and rollout_seconds > 0:
            self.set_rollout_throughput(steps_delta / rollout_seconds)

    # -- events from the service ------------------------------------------------------------------

    def set_rollout_throughput(self, env_steps_per_second: float) -> None:
        """Set the rollout throughput, for a coordinator that sums its workers' rates itself."""
        self._child(ROLLOUT_THROUGHPUT).set(env_steps_per_second)

    def set_learner_throughput(self, learner: str, samples_per_second: float) -> None:
        """Set one learner's throughput; the trainer's dict carries no sample counts to derive it."""
        self._child(LEARNER_THROUGHPUT, learner=_check("learner", learner, LEARNERS)).set(samples_per_second)

    def set_policy_version(self, version: int) -> None:
        """Set the version of the newest broadcast policy weights."""
        self._child(POLICY_VERSION).set(version)

    def set_worker_lag(self, worker_id: str | int, lag: int) -> None:
        """Set how many versions behind the newest policy one worker acts."""
        self._child(WORKER_VERSION_LAG, worker=str(worker_id)).set(lag)

    def count_restart(self, actor_kind: str) -> None:
        """Count one actor restart; `actor_kind` names the role (rollout_worker, ...), never an id."""
        if not actor_kind:
            raise ValueError("actor_kind must be a non-empty role name")
        self._child(ACTOR_RESTARTS_TOTAL, actor_kind=actor_kind).inc()

    def set_replay(self, size: int, nbytes: int) -> None:
        """Set the replay store's record count and its size in bytes."""
        self._child(REPLAY_RECORDS).set(size)
        self._child(REPLAY_BYTES).set(nbytes)

    def count_rejected(self, n: int = 1) -> None:
        """Count records the replay store rejected as corrupt."""
        self._child(REPLAY_RECORDS_REJECTED_TOTAL).inc(n)

    def count_lost(self, n: int) -> None:
        """Count records lost with a killed worker."""
        self._child(REPLAY_RECORDS_LOST_TOTAL).inc(n)

    def count_skipped_update(self, learner: str) -> None:
        """Count one learner update skipped for a non-finite loss or gradient."""
        self._child(LEARNER_UPDATES_SKIPPED_TOTAL, learner=_check("learner", learner, LEARNERS)).inc()

    # -- HTTP ---------------------------------------------------------------------------------------

    def start_http(self, host: str = "127.0.0.1", port: int = 0) -> int:
        """Serve this registry at http://host:port/ (loopback by default: metrics reveal run names)
        in a daemon thread and return the port bound; port 0 lets the OS pick a free one."""
        if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
            raise ValueError(f"port must be an integer in 0..65535, got {port!r}")
        if self._server is not None:
            raise RuntimeError(f"already serving on port {self.port}")
        self._server, self._thread = start_wsgi_server(port, addr=host, registry=self.registry)
        return self.port

    @property
    def port(self) -> int | None:
        """The port being served, or None when not serving."""
        return None if self._server is None else int(self._server.server_address[1])

    def stop(self) -> None:
        """Stop serving and free the port; safe to call when not serving."""
        server, thread = self._server, self._thread
        self._server = self._thread = None
        if server is not None:
            server.shutdown()
            server.server_close()
        if thread is not None:
            thread.join(timeout=5)
