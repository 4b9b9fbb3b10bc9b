"""One typed, frozen configuration for every run.

Each section is a frozen dataclass whose fields carry a one-line docstring (the comment above them).
A TOML file may set any subset of the fields; an unknown key or a value of the wrong type is refused
with a message naming the key, so a typo never silently falls back to a default.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import types
import typing
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

CPUS_ENV = "VGAIFOSO_CPUS"
"""The CPUs a run may use where it shares the machine (a sweep sets it for each run it starts); it
bounds the learners' threads under `learner_threads = 0`."""

SCHEDULES = ("strict", "overlap")
"""How the Ray engine interleaves collection and learning (`TrainConfig.schedule`)."""


class ConfigError(ValueError):
    """A configuration that cannot be used; the message names the key and the fix."""


class Range(typing.NamedTuple):
    """The values a numeric config key may take: lo to hi, each end included unless open."""

    lo: float
    hi: float
    lo_open: bool = False

    def holds(self, value: float) -> bool:
        return math.isfinite(value) and (self.lo < value if self.lo_open else self.lo <= value) and value <= self.hi

    def describe(self) -> str:
        return f"in ({self.lo:g}, {self.hi:g}]" if self.lo_open else f"in [{self.lo:g}, {self.hi:g}]"


_RATE = Range(0.0, 1.0, lo_open=True)
_WIDTH = Range(1, 65_536)
_ITERS = Range(1, 10**7)
_BATCH = Range(1, 10**7)
RANGES: dict[str, Range] = {
    "seed": Range(0, 2**32 - 1), "total_steps": Range(1, 10**11), "num_demos": Range(1, 10**5),
    "eval_every": _ITERS, "eval_episodes": Range(1, 10**5), "final_eval_episodes": Range(1, 10**5),
    "checkpoint_every": _ITERS,
    "stop_at_normalized_return": Range(0.0, 100.0), "max_consecutive_skipped_updates": _ITERS,
    "torch_threads": Range(1, 4096), "learner_threads": Range(0, 4096),
    "env.frame_height": Range(16, 2048), "env.frame_width": Range(16, 2048), "env.frame_stack": Range(1, 64),
    "env.num_envs": Range(1, 4096), "env.camera.track_body": Range(-1, 10**6),
    "env.camera.distance": Range(0.0, 1e4, lo_open=True), "env.camera.azimuth": Range(-360.0, 360.0),
    "env.camera.elevation": Range(-90.0, 90.0), "env.camera.lookat": Range(-1e4, 1e4),
    "ppo.rollout_steps": Range(1, 10**7), "ppo.epochs": Range(1, 10**4), "ppo.minibatches": _BATCH,
    "ppo.learning_rate": _RATE, "ppo.gamma": Range(0.0, 1.0, lo_open=True), "ppo.gae_lambda": Range(0.0, 1.0),
    "ppo.clip_coef": Range(0.0, 10.0, lo_open=True), "ppo.entropy_coef": Range(0.0, 100.0),
    "ppo.value_coef": Range(0.0, 1e3), "ppo.max_grad_norm": Range(0.0, 1e6, lo_open=True),
    "ppo.target_kl": Range(0.0, 100.0), "ppo.hidden_sizes": _WIDTH, "ppo.init_log_std": Range(-20.0, 5.0),
    "ppo.obs_clip": Range(0.0, 1e6, lo_open=True),
    "observer.learning_rate": _RATE, "observer.epochs": Range(1, 10**4), "observer.minibatches_per_epoch": _BATCH,
    "observer.batch_size": _BATCH, "observer.fifo_capacity": Range(1, 10**9), "observer.augment_shift": Range(0, 64),
    "observer.expert_transitions_per_iteration": _BATCH, "observer.analysis_frames": _BATCH,
    "observer.joint_weight": Range(0.0, 1e6), "observer.ensemble_heads": Range(1, 64),
    "observer.expert_confidence": Range(0.0, 16.0), "observer.novelty_bonus": Range(0.0, 1e3),
    "observer.feature_alignment": Range(0.0, 1e6),
    "discriminator.hidden_sizes": _WIDTH, "discriminator.learning_rate": _RATE,
    "discriminator.epochs": Range(1, 10**4), "discriminator.batch_size": _BATCH,
    "discriminator.gradient_penalty": Range(0.0, 1e6), "discriminator.warmup_iterations": Range(0, 10**7),
    "tcn.embedding_dim": _WIDTH, "tcn.margin": Range(0.0, 1e4), "tcn.positive_window": Range(0, 10**6),
    "tcn.negative_gap": Range(1, 10**6), "tcn.pretrain_updates": Range(0, 10**8), "tcn.batch_size": _BATCH,
    "tcn.learning_rate": _RATE,
    "sac.buffer_size": Range(1, 10**9), "sac.learning_starts": Range(1, 10**10), "sac.batch_size": _BATCH,
    "sac.update_every": _ITERS, "sac.gradient_steps": Range(1, 10**4), "sac.actor_update_every": Range(1, 10**4),
    "sac.gamma": Range(0.0, 1.0, lo_open=True), "sac.tau": Range(0.0, 1.0, lo_open=True),
    "sac.actor_learning_rate": _RATE, "sac.critic_learning_rate": _RATE, "sac.alpha_learning_rate": _RATE,
    "sac.initial_alpha": Range(0.0, 1e4, lo_open=True), "sac.target_entropy": Range(-1e4, 1e4),
    "sac.hidden_sizes": _WIDTH, "sac.log_std_min": Range(-100.0, 10.0), "sac.log_std_max": Range(-100.0, 10.0),
    "sac.eval_every_steps": Range(1, 10**11), "sac.stop_at_return": Range(-1e12, 1e12),
}
"""Every numeric key's range (a list's: each item's), checked by `validate`: generous bounds that no
useful run leaves, so that a typo, a sign slip, nan or inf fails at the key instead of mid-run."""


def check_ranges(section: Any, prefix: str = "") -> None:
    """ConfigError naming the first number of the section that is outside its range (RANGES)."""
    for key, value in numeric_fields(section, prefix):
        rng = RANGES[key]
        if not rng.holds(value):
            raise ConfigError(f"config key '{key}' must be a finite number {rng.describe()}, got {value!r}")


def numeric_fields(section: Any, prefix: str = "") -> typing.Iterator[tuple[str, float]]:
    """(key, value) of every number in a config section and its subsections (each item of a list);
    None (unset) is skipped."""
    for f in dataclasses.fields(section):
        value = getattr(section, f.name)
        key = prefix + f.name
        if dataclasses.is_dataclass(value):
            yield from numeric_fields(value, key + ".")
        elif isinstance(value, tuple):
            yield from ((key, v) for v in value if isinstance(v, (int, float)) and not isinstance(v, bool))
        elif isinstance(value, (int, float)) and not isinstance(value, bool):
            yield key, value


@dataclass(frozen=True)
class CameraConfig:
    """Where the camera looks from; None keeps the env's own preset (see `rendering.camera_preset`)."""

    # "free" (fixed in the world) or "track" (follows `track_body`); None: the env's preset.
    mode: str | None = None
    # Body id the tracking camera follows.
    track_body: int | None = None
    # Distance from the look-at point, in metres.
    distance: float | None = None
    # Horizontal angle, degrees.
    azimuth: float | None = None
    # Vertical angle, degrees (negative looks down).
    elevation: float | None = None
    # Point looked at, (x, y, z) metres.
    lookat: tuple[float, float, float] | None = None


@dataclass(frozen=True)
class EnvConfig:
    """The environment and its frames."""

    # Any Gymnasium MuJoCo env id.
    id: str = "InvertedPendulum-v5"
    # Rendered frame height in pixels.
    frame_height: int = 64
    # Rendered frame width in pixels.
    frame_width: int = 64
    # Frames per observation stack O_t (the paper uses 3).
    frame_stack: int = 3
    # Camera placement; defaults to a per-env preset that keeps the body in view.
    camera: CameraConfig = field(default_factory=CameraConfig)
    # Envs stepped in lock-step in one process (the policy acts on them as a batch).
    num_envs: int = 4
    # Ignore termination while imitating (fixed horizon); evaluation always uses the standard env.
    fixed_horizon: bool = False


@dataclass(frozen=True)
class PPOConfig:
    """PPO, with CleanRL's continuous-action defaults."""

    # Env steps per env per iteration (the batch is rollout_steps * num_envs).
    rollout_steps: int = 512
    # Passes over the batch per iteration.
    epochs: int = 10
    # Minibatches per pass.
    minibatches: int = 32
    # Adam learning rate (annealed linearly to 0 when anneal_lr).
    learning_rate: float = 3e-4
    # Anneal the learning rate linearly over total_steps.
    anneal_lr: bool = True
    # Discount factor.
    gamma: float = 0.99
    # GAE lambda.
    gae_lambda: float = 0.95
    # PPO ratio clip.
    clip_coef: float = 0.2
    # Clip the value update around the old values, with clip_coef.
    clip_value: bool = True
    # Entropy bonus coefficient.
    entropy_coef: float = 0.0
    # Value loss coefficient.
    value_coef: float = 0.5
    # Global gradient-norm clip.
    max_grad_norm: float = 0.5
    # Normalize advantages per minibatch.
    normalize_advantages: bool = True
    # Stop an iteration's epochs early when the approximate KL exceeds this (0 disables).
    target_kl: float = 0.0
    # Hidden layer widths of the policy and value MLPs.
    hidden_sizes: tuple[int, ...] = (64, 64)
    # Initial log standard deviation of the Gaussian policy.
    init_log_std: float = 0.0
    # Scale rewards by the running std of the discounted return.
    normalize_rewards: bool = True
    # Clip normalized observations to +-this.
    obs_clip: float = 10.0
    # A batch acted by an older policy version (the overlapped schedule): clip the update around the
    # learner's policy at the update's start, not the acting one, and weight each sample by that policy's
    # probability over the acting one's, truncated at 1; its values are recomputed too (decoupled PPO).
    # Without it the first epoch clips a batch one version old as if the policy had already moved.
    lag_correction: bool = True


@dataclass(frozen=True)
class ObserverConfig:
    """The state observer S_eta: a CNN from a frame stack to the proprioceptive state."""

    # Adam learning rate (1e-3 reached 0.95 on InvertedPendulum in half the steps of 3e-4).
    learning_rate: float = 1e-3
    # N_s: observer epochs per iteration (the paper uses 1, and 20 for HalfCheetah, Walker2d, Swimmer).
    epochs: int = 1
    # Minibatches per epoch, each drawn uniformly from the FIFO of the imitator's pairs.
    minibatches_per_epoch: int = 32
    # Minibatch size.
    batch_size: int = 128
    # The FIFO of the imitator's own (O, s) pairs the observer trains on.
    fifo_capacity: int = 50_000
    # Random-shift augmentation in pixels (RAD/DrQ); 0 disables (the default, as in the paper).
    augment_shift: int = 0
    # Expert transitions scored per iteration for the discriminator (observer inference cost).
    expert_transitions_per_iteration: int = 1024
    # Expert frames (from the privileged states file) used to measure the observer's L2 error.
    analysis_frames: int = 512
    # End-to-end joint training (the paper's future work): after the observer's own minibatches, as
    # many more steps minimize MSE + joint_weight x D's loss through the observer's predictions on
    # both sides, training observer and D together. 0 keeps the paper's two stages. Serial mode only
    # (observer and D must share a process); not with discriminator.absorbing_state.
    joint_weight: float = 0.0
    # Output heads on the observer's shared encoder, each trained on its own bootstrap resample of every
    # minibatch (Poisson(1) weights); the prediction is their mean, and their spread on a frame is the
    # observer's uncertainty there (`observer_disagreement_*`), a signal that needs no expert state.
    # 1: the paper's single head, unchanged.
    ensemble_heads: int = 1
    # Confidence weighting of the expert's side of D (needs ensemble_heads > 1): D draws expert
    # transitions with probability proportional to min(1, u_ref / u)^expert_confidence, u being the
    # heads' disagreement on the transition's frames and u_ref its median on the imitator's own frames
    # that iteration, so D learns most from the expert frames the observer reads as well as the
    # imitator's, least from those it extrapolates on. 0: uniform draws, as in the paper.
    expert_confidence: float = 0.0
    # Exploration by disagreement (needs ensemble_heads > 1): the imitator's reward per step gains
    # novelty_bonus x min(u / u_ref, 10), u the heads' disagreement on the step's next frame and u_ref its
    # median over the iteration's frames, so that poses the observer reads least surely pay more and
    # the imitator's frames come to cover more of what the expert's video shows. 0: the paper's reward.
    novelty_bonus: float = 0.0
    # Feature alignment (Deep CORAL): each of the observer's minibatches also draws as many frames of the
    # expert's video, unlabeled, and the loss gains feature_alignment x the CORAL distance between the
    # encoder's features on the two, so that the expert's frames are read with features the imitator's
    # trained (no expert state is used). 0: the paper's observer.
    feature_alignment: float = 0.0


@dataclass(frozen=True)
class DiscriminatorConfig:
    """The discriminator D: probability that a transition is the imitator's."""

    # Hidden widths of the state-transition MLP (GAIfO, VGAIfO-SO).
    hidden_sizes: tuple[int, ...] = (100, 100)
    # Adam learning rate.
    learning_rate: float = 3e-4
    # Passes over the imitator batch per iteration.
    epochs: int = 2
    # Minibatch size (of imitator and of expert transitions each).
    batch_size: int = 256
    # Gradient penalty weight on interpolates (0 disables).
    gradient_penalty: float = 0.0
    # Ablation of the paper: the imitator side of D sees true states instead of observer predictions.
    imitator_true_states: bool = False
    # Iterations at the start that train D without updating the policy.
    warmup_iterations: int = 0
    # Discriminator-Actor-Critic's absorbing state for terminal transitions (state D only: GAIfO,
    # VGAIfO-SO): a terminal transition leads to an absorbing state that loops on itself, D learns its
    # reward like any other, and PPO bootstraps terminal steps from r_absorbing / (1 - gamma) instead
    # of 0, so that what termination is worth is learned, not fixed at 0.
    absorbing_state: bool = False


@dataclass(frozen=True)
class TCNConfig:
    """Single-view time-contrastive network baseline."""

    # Embedding size.
    embedding_dim: int = 32
    # Triplet margin (on squared distances).
    margin: float = 0.2
    # Frames within this many steps of the anchor are positives.
    positive_window: int = 2
    # Frames at least this many steps from the anchor are negatives.
    negative_gap: int = 10
    # Triplet updates on the demo videos before imitation starts.
    pretrain_updates: int = 300
    # Triplets per update.
    batch_size: int = 64
    # Adam learning rate.
    learning_rate: float = 3e-4


@dataclass(frozen=True)
class SACConfig:
    """Soft Actor-Critic with automatic temperature (Haarnoja et al. 2018), for experts on the true reward."""

    # Replay buffer capacity in transitions (the oldest are overwritten once it is full).
    buffer_size: int = 1_000_000
    # Env steps of uniform random actions before the policy acts; gradient updates start after them.
    learning_starts: int = 5_000
    # Transitions per gradient update.
    batch_size: int = 256
    # Env steps between rounds of gradient updates.
    update_every: int = 1
    # Gradient updates per round (updates per env step = gradient_steps / update_every).
    gradient_steps: int = 1
    # Critic updates per actor and temperature update (1: update the actor every time).
    actor_update_every: int = 1
    # Discount factor.
    gamma: float = 0.99
    # Polyak coefficient of the target critics: target <- (1 - tau) * target + tau * critic.
    tau: float = 0.005
    # Adam learning rate of the actor.
    actor_learning_rate: float = 3e-4
    # Adam learning rate of the twin critics.
    critic_learning_rate: float = 3e-4
    # Adam learning rate of log(alpha).
    alpha_learning_rate: float = 3e-4
    # Temperature alpha at the start.
    initial_alpha: float = 1.0
    # Entropy the temperature steers towards, in nats of the squashed action; None: -action_dim.
    target_entropy: float | None = None
    # Hidden layer widths of the actor and of each critic (ReLU MLPs).
    hidden_sizes: tuple[int, ...] = (256, 256)
    # The actor's log standard deviation is clamped to [log_std_min, log_std_max].
    log_std_min: float = -20.0
    # Upper clamp of the actor's log standard deviation.
    log_std_max: float = 2.0
    # Evaluate the deterministic policy every this many env steps (and at the end).
    eval_every_steps: int = 10_000
    # Stop once an evaluation's mean return reaches this (the expert threshold plus a margin); None: never.
    stop_at_return: float | None = None

    def __post_init__(self) -> None:
        check_ranges(self, "sac.")  # numbers first, so that an ordering below never compares a nan
        checks = [
            (self.buffer_size >= self.batch_size, "sac.buffer_size", "must hold at least one batch"),
            (self.learning_starts >= self.batch_size, "sac.learning_starts", "must be at least sac.batch_size"),
            (self.log_std_min < self.log_std_max, "sac.log_std_min", "must be below sac.log_std_max"),
        ]
        for ok, key, why in checks:
            if not ok:
                raise ConfigError(f"config key '{key}' {why}")


@dataclass(frozen=True)
class TrainConfig:
    """A whole run: which algorithm, on what, for how long, and the sections above."""

    # One of ALGORITHMS.
    algo: str = "vgaifo-so"
    # Seed of everything (envs, torch, numpy).
    seed: int = 0
    # Env steps of imitator interaction.
    total_steps: int = 100_000
    # Demonstration trajectories used from the demo file.
    num_demos: int = 10
    # Evaluate (deterministic policy, true reward) every this many iterations.
    eval_every: int = 1
    # Episodes per evaluation.
    eval_episodes: int = 5
    # Episodes of the held-out final evaluation after the last iteration (seeds no training or periodic
    # evaluation uses): the run's reported score, in summary.json.
    final_eval_episodes: int = 10
    # Write a checkpoint every this many iterations (and always at the end).
    checkpoint_every: int = 5
    # Stop once an evaluation reaches this normalized return (0 disables). Uses evaluation only.
    stop_at_normalized_return: float = 0.0
    # Stop the run (with a checkpoint of the last good state) after this many iterations in a row
    # in which a learner had to undo its update for a NaN/inf loss or gradient.
    max_consecutive_skipped_updates: int = 5
    # "auto" (CUDA when present), "cpu" or "cuda".
    device: str = "auto"
    # Torch threads per process: 1, since parallelism across processes beats it on small CPUs.
    torch_threads: int = 1
    # Torch threads of the state observer's CNN (training and inference; the MLPs keep torch_threads);
    # 0: as many as the CPUs the rollout leaves idle meanwhile: every core of the run when collection and
    # learning alternate (`schedule = "strict"`, and `--serial`), 1 when they overlap.
    learner_threads: int = 0
    # How collection and learning take turns on Ray: "strict" alternates them as the paper's Algorithm 1
    # does (collect with the newest policy, then learn); "overlap" lets the workers collect iteration
    # k+1 with the policy they have while the learners train on iteration k (PPO then learns from
    # actions one policy version old, with the log-probs they were taken with). `--serial` is strict.
    schedule: str = "strict"
    # Algorithm of `vgaifoso expert train`: "ppo" (section ppo) or "sac" (section sac).
    expert_algo: str = "ppo"
    env: EnvConfig = field(default_factory=EnvConfig)
    ppo: PPOConfig = field(default_factory=PPOConfig)
    observer: ObserverConfig = field(default_factory=ObserverConfig)
    discriminator: DiscriminatorConfig = field(default_factory=DiscriminatorConfig)
    tcn: TCNConfig = field(default_factory=TCNConfig)
    # Soft Actor-Critic settings, used when expert_algo is "sac".
    sac: SACConfig = field(default_factory=SACConfig)

    def __post_init__(self) -> None:
        validate(self)

    @property
    def batch_steps(self) -> int:
        """Env steps collected per iteration."""
        return self.ppo.rollout_steps * self.env.num_envs

    @property
    def num_iterations(self) -> int:
        """Iterations needed to reach total_steps (the last one may overshoot by less than a batch)."""
        return max(1, -(-self.total_steps // self.batch_steps))

    @property
    def is_visual(self) -> bool:
        """Whether the imitator's rollouts must render frames."""
        from .algorithms import algorithm  # the registry reads demos, which read this module
        return algorithm(self.algo).needs_frames

    @property
    def ppo_minibatch_size(self) -> int:
        return self.batch_steps // self.ppo.minibatches


def validate(cfg: TrainConfig) -> None:
    """Refuse values no run can use, with the key named: each number against its range (RANGES), then
    the choices and the orderings between keys."""
    from .algorithms import REGISTRY, describe  # the registry reads demos, which read this module
    check_ranges(cfg)
    if cfg.algo not in REGISTRY:
        raise ConfigError(f"config key 'algo' must be one of {describe()}")
    algo = REGISTRY[cfg.algo]
    observed = describe(lambda a: a.trains_on_observed_states)
    checks = [  # (SACConfig orders its own keys)
        (cfg.device in ("auto", "cpu", "cuda"), "device", "must be auto, cpu or cuda"),
        (cfg.schedule in SCHEDULES, "schedule", f"must be one of {', '.join(SCHEDULES)}"),
        (cfg.expert_algo in ("ppo", "sac"), "expert_algo", "must be ppo or sac"),
        (cfg.env.camera.mode in (None, "free", "track"), "env.camera.mode", "must be free or track"),
        (cfg.batch_steps % cfg.ppo.minibatches == 0, "ppo.minibatches",
         f"must divide the batch of {cfg.batch_steps} steps"),
        (cfg.observer.fifo_capacity >= cfg.observer.batch_size, "observer.fifo_capacity",
         "must hold at least one minibatch"),
        (2 * cfg.observer.augment_shift < min(cfg.env.frame_height, cfg.env.frame_width), "observer.augment_shift",
         "must be under half the frame size"),
        (cfg.tcn.negative_gap > cfg.tcn.positive_window, "tcn.negative_gap", "must exceed tcn.positive_window"),
        # Options that only some algorithms have, refused here so that a sweep fails at its plan, not mid-way.
        (cfg.observer.joint_weight == 0 or not cfg.discriminator.absorbing_state, "observer.joint_weight",
         "cannot be combined with discriminator.absorbing_state; turn one off"),
        (cfg.observer.joint_weight == 0 or algo.trains_on_observed_states, "observer.joint_weight",
         f"trains a state observer with its discriminator ({observed}), not {cfg.algo}; set it to 0 for this algorithm"),
        (cfg.observer.joint_weight == 0 or cfg.observer.ensemble_heads == 1, "observer.joint_weight",
         "trains the observer's single head through D: set observer.ensemble_heads to 1 with it"),
        (cfg.observer.novelty_bonus == 0 or cfg.observer.ensemble_heads > 1, "observer.novelty_bonus",
         "pays for the disagreement of the observer's heads: set observer.ensemble_heads to 2 or more"),
        (cfg.observer.novelty_bonus == 0 or algo.trains_on_observed_states, "observer.novelty_bonus",
         f"adds to the reward of an observed-state discriminator ({observed}), not {cfg.algo}'s; "
         "set it to 0 for this algorithm"),
        (cfg.observer.expert_confidence == 0 or cfg.observer.ensemble_heads > 1, "observer.expert_confidence",
         "weighs expert frames by the disagreement of the observer's heads: set observer.ensemble_heads to 2 or more"),
        (cfg.observer.expert_confidence == 0 or algo.trains_on_observed_states, "observer.expert_confidence",
         f"weighs the expert's side of an observed-state discriminator ({observed}), not {cfg.algo}'s; "
         "set it to 0 for this algorithm"),
        (cfg.observer.feature_alignment == 0 or algo.has_observer, "observer.feature_alignment",
         f"aligns a state observer's features ({describe(lambda a: a.has_observer)}), not {cfg.algo}'s; "
         "set it to 0 for this algorithm"),
        (cfg.observer.feature_alignment == 0 or cfg.observer.joint_weight == 0, "observer.feature_alignment",
         "cannot be combined with observer.joint_weight; turn one off"),
        (not cfg.discriminator.absorbing_state or algo.state_discriminator, "discriminator.absorbing_state",
         f"needs a discriminator over states ({describe(lambda a: a.state_discriminator)}), not {cfg.algo}; "
         "turn it off for this algorithm"),
    ]
    for ok, key, why in checks:
        if not ok:
            raise ConfigError(f"config key '{key}' {why}")


# ----------------------------------------------------------------------------------------------
# Loading from TOML and from flat overrides


def _coerce(value: Any, hint: Any, key: str) -> Any:
    """Check `value` against the type hint and convert lists to tuples; refuse anything else."""
    origin = typing.get_origin(hint)
    if origin in (types.UnionType, typing.Union):
        args = typing.get_args(hint)
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(value, arg, key)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(errors[0] if errors else f"config key '{key}' has an invalid value {value!r}")
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"config key '{key}' must be a list, got {type(value).__name__} {value!r}")
        args = typing.get_args(hint)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], key) for v in value)
        if len(value) != len(args):
            raise ConfigError(f"config key '{key}' must have {len(args)} items, got {len(value)}")
        return tuple(_coerce(v, a, key) for v, a in zip(value, args))
    if dataclasses.is_dataclass(hint):
        if isinstance(value, hint):
            return value
        if not isinstance(value, dict):
            raise ConfigError(f"config key '{key}' must be a table, got {type(value).__name__}")
        return _build(hint, value, prefix=f"{key}.")
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"config key '{key}' must be a number, got {type(value).__name__} {value!r}")
        return float(value)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"config key '{key}' must be an integer, got {type(value).__name__} {value!r}")
        return value
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"config key '{key}' must be true or false, got {type(value).__name__} {value!r}")
        return value
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"config key '{key}' must be a string, got {type(value).__name__} {value!r}")
        return value
    raise ConfigError(f"config key '{key}' has an unsupported type {hint!r}")


def _build(cls: type, table: dict[str, Any], prefix: str = "", base: Any = None) -> Any:
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(set(table) - set(names))
    if unknown:
        raise ConfigError(
            f"unknown config key '{prefix}{unknown[0]}'; valid keys here: {', '.join(prefix + n for n in names)}"
        )
    kwargs = {}
    for name, value in table.items():
        hint = hints[name]
        if dataclasses.is_dataclass(hint) and isinstance(value, dict):
            nested_base = getattr(base, name) if base is not None else None
            kwargs[name] = _build(hint, value, prefix=f"{prefix}{name}.", base=nested_base)
        else:
            kwargs[name] = _coerce(value, hint, prefix + name)
    if base is not None:
        return dataclasses.replace(base, **kwargs)
    return cls(**kwargs)


def from_dict(table: dict[str, Any], base: TrainConfig | None = None) -> TrainConfig:
    """Build a config from nested tables (TOML's shape), on top of `base` or the defaults."""
    try:
        return _build(TrainConfig, table, base=base if base is not None else TrainConfig())
    except TypeError as exc:  # pragma: no cover - dataclass construction guards
        raise ConfigError(str(exc)) from exc


def from_assignments(assignments: Iterable[tuple[str, Any]], base: TrainConfig) -> TrainConfig:
    """`base` with dotted keys set (`("ppo.init_log_std", -0.5)`, the command line's `--set`), checked as a
    config file's keys are; a later assignment of the same key wins."""
    table: dict[str, Any] = {}
    for key, value in assignments:
        node = table
        *sections, leaf = key.split(".")
        for depth, name in enumerate(sections):
            node = node.setdefault(name, {})
            if not isinstance(node, dict):
                raise ConfigError(f"config key '{'.'.join(sections[:depth + 1])}' is given a value and keys below it")
        if isinstance(node.get(leaf), dict):
            raise ConfigError(f"config key '{key}' is given a value and keys below it")
        node[leaf] = value
    return from_dict(table, base)


def read_toml(path: str | Path, what: str = "config file", error: type[Exception] = ConfigError) -> dict:
    """The table in a TOML file; `error` naming the file (as `what`) if it is missing or not TOML."""
    path = Path(path)
    try:
        return tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise error(f"{what} {path} does not exist") from None
    except IsADirectoryError:
        raise error(f"{what} {path} is a folder; give the path of a .toml file") from None
    except OSError as exc:  # permission denied, a file where a folder belongs on the way
        raise error(f"{what} {path} cannot be read ({exc.strerror or exc})") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise error(f"{what} {path} is not valid TOML: {exc}") from None


def load_toml(path: str | Path, base: TrainConfig | None = None) -> TrainConfig:
    """Read a TOML config file; refuses unknown keys and wrong types."""
    return from_dict(read_toml(path), base)


def to_dict(cfg: Any) -> dict[str, Any]:
    """Nested plain dict (tuples as lists, None dropped) that `from_dict` reads back to the same config."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if dataclasses.is_dataclass(value):
            out[f.name] = to_dict(value)
        elif isinstance(value, tuple):
            out[f.name] = list(value)
        elif value is not None:
            out[f.name] = value
    return out


def to_toml(cfg: TrainConfig) -> str:
    """The resolved config as TOML text, for the run folder."""
    lines: list[str] = []

    def fmt(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, list):
            return "[" + ", ".join(fmt(x) for x in v) + "]"
        return repr(v)

    def emit(table: dict[str, Any], name: str) -> None:
        scalars = {k: v for k, v in table.items() if not isinstance(v, dict)}
        if name:
            lines.append(f"\n[{name}]")
        for k, v in scalars.items():
            lines.append(f"{k} = {fmt(v)}")
        for k, v in table.items():
            if isinstance(v, dict):
                emit(v, f"{name}.{k}" if name else k)

    emit(to_dict(cfg), "")
    return "\n".join(lines).lstrip() + "\n"
