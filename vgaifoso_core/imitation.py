"""Imitation reward models: what each algorithm learns from the demonstrations and pays the policy.

Every model sees the imitator's transitions (`ImitatorTransitions`, which carries no env reward by
construction) and the demonstrations, trains whatever it trains in `update`, then scores the same
transitions in `rewards`. Which demonstration data a model may read is fixed here:
- VGAIfO-SO, VGAIfO, TCN and the controls receive the video-only `DemoVideo`;
- GAIfO receives the expert's true states (the privileged baseline);
- the observer analysis receives the expert's true states to *measure* the observer, never to train.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch

from .algorithms import algorithm
from .config import TrainConfig
from .demos import DemoVideo, ExpertStates
from .divergence import undo_on_divergence
from .discriminator import Discriminator
from .envs import env_time_limit
from .frames import FrameSource
from .joint import joint_steps
from .networks import INFERENCE_CHUNK
from .losses import effective_sample_fraction, expert_sampling_probabilities, novelty_bonus
from .observer import ObserverReading, StateObserver, mean_l2_error
from .replay import PairedReplay
from .seeding import RoleSeeds, learner_threads, torch_threads
from .tcn import TCNEmbedder

@dataclass(frozen=True)
class ImitatorTransitions:
    """The imitator's transitions of one iteration, flattened to [M]. No reward field, on purpose."""

    states: np.ndarray  # [M, state_dim] s_t (the imitator's own, true)
    next_states: np.ndarray  # [M, state_dim] s_{t+1}
    frame_t: np.ndarray | None  # [M] global replay index of the frame showing s_t (visual algos)
    frame_t1: np.ndarray | None  # [M] ... showing s_{t+1}
    time_index: np.ndarray  # [M] steps into the episode at s_{t+1}
    terminated: np.ndarray  # [M] bool: s_{t+1} ended the episode by the task's rule (not the time limit)

    def __len__(self) -> int:
        return len(self.states)


ABSORBING_REWARD_KEY = "discriminator_absorbing_reward"
"""Metrics key of the absorbing state's reward (option discriminator.absorbing_state); the trainer
hands it to PPO, which bootstraps terminal steps from it."""


def _concat(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.concatenate([a, b], axis=1)


class TransitionInputs:
    """A state discriminator's inputs (s_t, s_t+1), with or without DAC's absorbing state.

    With it, every state gets one more coordinate, 0 for real states, and the absorbing state is all
    zeros but that 1: a terminal transition's next state is replaced by the absorbing state, and D
    also trains on one absorbing -> absorbing row per terminal transition, on each side.
    """

    def __init__(self, state_dim: int, absorbing: bool):
        self.absorbing = absorbing
        self.input_dim = state_dim + 1 if absorbing else state_dim
        self.absorbing_state = np.zeros(self.input_dim)
        if absorbing:
            self.absorbing_state[-1] = 1.0

    def rows(self, s_t: np.ndarray, s_t1: np.ndarray, terminated: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(one row per transition, to reward; the rows to train D on: those plus absorbing loops)."""
        if not self.absorbing:
            rows = _concat(s_t, s_t1)
            return rows, rows
        real = lambda s: np.concatenate([s, np.zeros((len(s), 1))], axis=1)  # noqa: E731
        ended = np.asarray(terminated, dtype=bool)
        nxt = np.where(ended[:, None], self.absorbing_state, real(s_t1))
        rows = _concat(real(s_t), nxt)
        return rows, np.concatenate([rows, np.repeat(self.absorbing_pair(), int(ended.sum()), axis=0)])

    def absorbing_pair(self) -> np.ndarray:
        """[1, 2 * input_dim]: the absorbing state's transition to itself."""
        return _concat(self.absorbing_state[None], self.absorbing_state[None])


def terminal_demo_transitions(demo_lengths: np.ndarray, time_limit: int | None) -> np.ndarray:
    """[num transitions] bool: the last transition of each demo episode that ended before the time
    limit, i.e. by the task's rule (demo_lengths count frames, one more than steps)."""
    lengths = np.asarray(demo_lengths, dtype=np.int64)
    ended = np.zeros(int((lengths - 1).sum()), dtype=bool)
    last = np.cumsum(lengths - 1) - 1
    terminated = (lengths - 1 < time_limit) if time_limit is not None else np.zeros(len(lengths), dtype=bool)
    ended[last[terminated & (lengths > 1)]] = True
    return ended


class RewardModel:
    """Interface: train on an iteration's transitions, then reward them."""

    needs_frames = False

    def update(self, batch: ImitatorTransitions, rng: np.random.Generator, generator: torch.Generator) -> dict[str, float]:
        return {}

    def rewards(self, batch: ImitatorTransitions) -> np.ndarray:
        raise NotImplementedError

    def state_dict(self) -> dict:
        return {}

    def load_state_dict(self, state: dict) -> None:
        pass


class ConstantReward(RewardModel):
    """Control: +1 per step, whatever happens; on tasks that end when the robot falls this already
    teaches survival, which is the bias every imitation result must be compared against."""

    def rewards(self, batch: ImitatorTransitions) -> np.ndarray:
        return np.ones(len(batch))


class GAIfOReward(RewardModel):
    """D over true state transitions on both sides: the expert's states are privileged here."""

    def __init__(self, cfg: TrainConfig, expert_states: ExpertStates, demo_lengths: tuple[int, ...], device: torch.device,
                 time_limit: int | None = None):
        self.inputs = TransitionInputs(expert_states.state_dim, cfg.discriminator.absorbing_state)
        self.discriminator = Discriminator.over_states(self.inputs.input_dim, cfg.discriminator, device)
        t, t1 = _episode_transitions(np.asarray(demo_lengths))
        _, self.expert_inputs = self.inputs.rows(expert_states.states[t], expert_states.states[t1],
                                                 terminal_demo_transitions(np.asarray(demo_lengths), time_limit))

    def update(self, batch, rng, generator):
        _, imitator = self.inputs.rows(batch.states, batch.next_states, batch.terminated)
        metrics = {f"discriminator_{k}": v for k, v in self.discriminator.update(imitator, self.expert_inputs, rng, generator).items()}
        return _with_absorbing_reward(metrics, self.inputs, self.discriminator)

    def rewards(self, batch):
        return self.discriminator.rewards(self.inputs.rows(batch.states, batch.next_states, batch.terminated)[0])

    def state_dict(self):
        return {"discriminator": self.discriminator.state_dict()}

    def load_state_dict(self, state):
        self.discriminator.load_state_dict(state["discriminator"])


class ObserverRole:
    """The observer's share of an iteration: train on the imitator's own pairs, then, frozen, predict.

    A role of its own so that it can live in another process (the distributed runtime puts it in an
    observer learner actor); `VGAIfOSOReward` talks to it only through these methods.
    """

    def __init__(self, cfg: TrainConfig, state_dim: int, demo: DemoVideo, replay: PairedReplay, device: torch.device,
                 analysis_states: ExpertStates | None = None, seed: int = 0):
        self.cfg = cfg
        self.generator = torch.Generator().manual_seed(seed)  # augmentation shifts; its own, wherever the role runs
        self.stack = cfg.env.frame_stack
        self.demo = demo
        self.replay = replay
        self.observer = StateObserver(3 * self.stack, cfg.env.frame_height, cfg.env.frame_width, state_dim, cfg.observer, device)
        self.analysis_states = analysis_states
        # The CNN's threads: every core the rollout leaves idle while the observer works (`learner_threads`).
        self.threads = learner_threads(cfg.learner_threads, overlapped=cfg.schedule == "overlap")
        if analysis_states is not None:
            pick = np.random.default_rng(cfg.seed + 7).choice(
                demo.num_frames, size=min(cfg.observer.analysis_frames, demo.num_frames), replace=False)
            self._analysis_idx = np.sort(pick)

    def train(self, new_states: np.ndarray, seed: int) -> dict[str, float]:
        """Fold the new states into the target statistics, then N_s epochs of minibatches from the FIFO.
        The sampling generator is made from `seed`, a number that crosses process lines as it is.
        Undone whole (weights, optimizer, target statistics) if a loss or gradient is not finite."""
        rng = np.random.default_rng(seed)
        ocfg = self.cfg.observer

        def update() -> dict[str, float]:
            self.observer.observe_states(new_states)
            losses, alignment = [], []
            for _ in range(ocfg.epochs * ocfg.minibatches_per_epoch):
                idx = self.replay.sample_indices(ocfg.batch_size, rng)
                frames = self.replay.channel_stacks(idx, self.stack)
                expert = None
                if ocfg.feature_alignment > 0:  # unlabeled expert frames: their features, never their states
                    expert = self.demo.channel_stacks(rng.integers(0, self.demo.num_frames, ocfg.batch_size), self.stack)
                losses.append(self.observer.train_step(frames, self.replay.states(idx), self.generator, expert))
                if expert is not None:
                    alignment.append(self.observer.last_alignment_loss)
            out = {"loss": float(np.mean(losses))}
            if alignment:
                out["alignment_loss"] = float(np.mean(alignment))
            return out

        with torch_threads(self.threads):
            return {f"observer_{k}": v for k, v in undo_on_divergence(self.observer, update).items()}

    def train_jointly(self, discriminator: Discriminator, frame_t: np.ndarray, frame_t1: np.ndarray,
                      next_states: np.ndarray, expert_t: np.ndarray, expert_t1: np.ndarray, seed: int) -> dict[str, float]:
        """`observer.joint_weight`: as many combined observer + D steps as the observer's own, each on
        imitator transitions of this iteration and random expert transitions (`joint.joint_steps`)."""
        rng = np.random.default_rng(seed)
        ocfg = self.cfg.observer

        def minibatches():
            for _ in range(ocfg.epochs * ocfg.minibatches_per_epoch):
                i = rng.integers(0, len(frame_t), size=ocfg.batch_size)
                e = rng.integers(0, len(expert_t), size=ocfg.batch_size)
                yield (self.replay.channel_stacks(frame_t[i], self.stack), self.replay.channel_stacks(frame_t1[i], self.stack),
                       next_states[i], self.demo.channel_stacks(expert_t[e]), self.demo.channel_stacks(expert_t1[e]))

        return {f"joint_{k}": v for k, v in joint_steps(self.observer, discriminator, minibatches(), ocfg.joint_weight).items()}

    def predict_replay(self, indices: np.ndarray) -> ObserverReading:
        """s_hat and the heads' disagreement for the imitator's frames at replay indices (any shape);
        each frame read once."""
        return self._read(self.replay, indices)

    def predict_demo(self, indices: np.ndarray) -> ObserverReading:
        """s_hat and the heads' disagreement for demo frames (the expert's video) at frame indices (any shape)."""
        return self._read(self.demo, indices)

    def _read(self, source: FrameSource, indices: np.ndarray) -> ObserverReading:
        """The observer's reading at `indices` (any shape) of `source`, each frame read once, its stacks
        gathered a chunk at a time: an iteration's 4000 stacks never sit in memory together."""
        unique, inverse = np.unique(indices, return_inverse=True)
        stack, chunk = self.stack, INFERENCE_CHUNK
        with torch_threads(self.threads):
            parts = [self.observer.read(source.channel_stacks(unique[i:i + chunk], stack))
                     for i in range(0, len(unique), chunk)]
        if parts:
            states, disagreement = np.concatenate([p.states for p in parts]), np.concatenate([p.disagreement for p in parts])
        else:
            states, disagreement = np.zeros((0, self.observer.state_dim)), np.zeros(0)
        at = inverse.reshape(np.shape(indices))
        return ObserverReading(states[at], disagreement[at])

    def analysis(self) -> dict[str, float]:
        """The paper's observer analysis: mean L2 error on the expert's held-out true states."""
        if self.analysis_states is None:
            return {}
        pred = self.predict_demo(self._analysis_idx).states
        return {"observer_l2_error_expert": mean_l2_error(pred, self.analysis_states.states[self._analysis_idx])}

    def state_dict(self) -> dict:
        return {"observer": self.observer.state_dict(), "torch_generator": self.generator.get_state()}

    def load_state_dict(self, state: dict) -> None:
        if "torch_generator" not in state:
            # A checkpoint from before the role had its own generator: the observer's state alone. Its
            # augmentation shifts restart from the seed, so the resumed run is not bit-identical.
            self.observer.load_state_dict(state)
            return
        self.observer.load_state_dict(state["observer"])
        self.generator.set_state(state["torch_generator"])


class VGAIfOSOReward(RewardModel):
    """The paper's method: observer trained on the imitator's pairs, frozen, then D over (s_hat, s_hat')."""

    needs_frames = True

    def __init__(self, cfg: TrainConfig, state_dim: int, demo: DemoVideo, observer: ObserverRole, device: torch.device,
                 train_discriminator: bool = True, time_limit: int | None = None):
        self.cfg = cfg
        self.observer = observer
        self.train_discriminator = train_discriminator
        self.inputs = TransitionInputs(state_dim, cfg.discriminator.absorbing_state)
        self.discriminator = Discriminator.over_states(self.inputs.input_dim, cfg.discriminator, device)
        self.expert_t, self.expert_t1 = demo.transitions()
        self.expert_terminal = terminal_demo_transitions(np.asarray(demo.episode_lengths), time_limit)
        self._imitator_inputs: np.ndarray | None = None
        self._novelty: np.ndarray | None = None  # observer.novelty_bonus, per transition of the last update

    def update(self, batch, rng, generator):
        t0 = time.perf_counter()
        metrics = self.observer.train(batch.next_states, int(rng.integers(2**63)))
        if self.cfg.observer.joint_weight > 0 and self.train_discriminator:
            metrics.update(self.observer.train_jointly(self.discriminator, batch.frame_t, batch.frame_t1, batch.next_states,
                                                       self.expert_t, self.expert_t1, int(rng.integers(2**63))))
        t1 = time.perf_counter()
        # The observer is frozen from here on: only predictions, no gradient steps, until next iteration.
        imitator_reading = self.observer.predict_replay(np.stack([batch.frame_t, batch.frame_t1]))
        s_hat = imitator_reading.states
        metrics["observer_l2_error_imitator"] = mean_l2_error(s_hat[1], batch.next_states)
        if self.cfg.discriminator.imitator_true_states:
            imitator_t, imitator_t1 = batch.states, batch.next_states
        else:
            imitator_t, imitator_t1 = s_hat[0], s_hat[1]
        self._imitator_inputs, imitator_train = self.inputs.rows(imitator_t, imitator_t1, batch.terminated)
        pick = rng.integers(0, len(self.expert_t), size=self.cfg.observer.expert_transitions_per_iteration)
        expert_reading = self.observer.predict_demo(np.stack([self.expert_t[pick], self.expert_t1[pick]]))
        expert_hat = expert_reading.states
        _, expert_inputs = self.inputs.rows(expert_hat[0], expert_hat[1], self.expert_terminal[pick])
        expert_p = self._expert_probabilities(imitator_reading, expert_reading, self.expert_terminal[pick], metrics)
        if self.cfg.observer.novelty_bonus > 0:
            u_next = imitator_reading.disagreement[1]
            self._novelty = novelty_bonus(u_next, float(np.median(u_next)), self.cfg.observer.novelty_bonus)
            metrics["imitation_novelty_bonus_mean"] = float(self._novelty.mean())
        t2 = time.perf_counter()
        if self.train_discriminator:
            d_metrics = self.discriminator.update(imitator_train, expert_inputs, rng, generator, expert_p)
            metrics.update({f"discriminator_{k}": v for k, v in d_metrics.items()})
        _with_absorbing_reward(metrics, self.inputs, self.discriminator)
        t3 = time.perf_counter()
        metrics.update(self.observer.analysis())
        # Frames the observer predicted (each once), for its inference throughput beside the bare CNN's.
        metrics["observer_inference_frames"] = float(len(np.unique(np.stack([batch.frame_t, batch.frame_t1])))
                                                     + len(np.unique(np.stack([self.expert_t[pick], self.expert_t1[pick]]))))
        metrics.update({"time_observer_train_s": t1 - t0, "time_observer_inference_s": t2 - t1,
                        "time_discriminator_s": t3 - t2, "time_observer_analysis_s": time.perf_counter() - t3})
        return metrics

    def _expert_probabilities(self, imitator: ObserverReading, expert: ObserverReading, expert_terminal: np.ndarray,
                              metrics: dict[str, float]) -> np.ndarray | None:
        """D's draw probabilities over the expert rows (`observer.expert_confidence`), or None for
        uniform draws; the disagreement metrics whenever the observer has several heads. A transition's
        disagreement is the mean of its two frames'."""
        if self.cfg.observer.ensemble_heads == 1:
            return None
        u_imitator, u_expert = imitator.disagreement.mean(axis=0), expert.disagreement.mean(axis=0)
        reference = float(np.median(u_imitator))
        metrics["observer_disagreement_imitator"] = reference
        metrics["observer_disagreement_expert"] = float(np.median(u_expert))
        if self.cfg.observer.expert_confidence == 0:
            return None
        p = expert_sampling_probabilities(u_expert, reference, self.cfg.observer.expert_confidence)
        metrics["discriminator_expert_effective_fraction"] = effective_sample_fraction(p)
        if self.inputs.absorbing:  # each terminal transition's absorbing loop row, drawn as often as it
            p = np.concatenate([p, p[np.asarray(expert_terminal, dtype=bool)]])
            p = p / p.sum()
        return p

    def rewards(self, batch):
        assert self._imitator_inputs is not None and len(self._imitator_inputs) == len(batch), "update() first"
        rewards = self.discriminator.rewards(self._imitator_inputs)
        return rewards if self._novelty is None else rewards + self._novelty

    def state_dict(self):
        return {"observer": self.observer.state_dict(), "discriminator": self.discriminator.state_dict()}

    def load_state_dict(self, state):
        self.observer.load_state_dict(state["observer"])
        self.discriminator.load_state_dict(state["discriminator"])


class VGAIfOReward(RewardModel):
    """D directly over frame transitions: the k+1 frames spanning (O_t, O_{t+1}), through a CNN."""

    needs_frames = True

    def __init__(self, cfg: TrainConfig, demo: DemoVideo, replay: PairedReplay, device: torch.device):
        self.span = cfg.env.frame_stack + 1
        self.demo = demo
        self.replay = replay
        self.cfg = cfg
        self.discriminator = Discriminator.over_frames(3 * self.span, cfg.env.frame_height, cfg.env.frame_width,
                                                       cfg.discriminator, device)
        _, self.expert_t1 = demo.transitions()

    def _imitator(self, batch) -> np.ndarray:
        return self.replay.channel_stacks(batch.frame_t1, self.span)

    def update(self, batch, rng, generator):
        pick = self.expert_t1[rng.integers(0, len(self.expert_t1), size=self.cfg.observer.expert_transitions_per_iteration)]
        expert = self.demo.channel_stacks(pick, self.span)
        d_metrics = self.discriminator.update(self._imitator(batch), expert, rng, generator)
        return {f"discriminator_{k}": v for k, v in d_metrics.items()}

    def rewards(self, batch):
        return self.discriminator.rewards(self._imitator(batch))

    def state_dict(self):
        return {"discriminator": self.discriminator.state_dict()}

    def load_state_dict(self, state):
        self.discriminator.load_state_dict(state["discriminator"])


class TCNReward(RewardModel):
    """Embedding pre-trained on the demo videos, frozen; reward = -distance to the expert at the same time."""

    needs_frames = True

    def __init__(self, cfg: TrainConfig, demo: DemoVideo, replay: PairedReplay, device: torch.device, rng: np.random.Generator):
        self.replay = replay
        self.embedder = TCNEmbedder(cfg.env.frame_height, cfg.env.frame_width, cfg.tcn, device)
        lengths = np.asarray(demo.episode_lengths)
        self.pretrain_losses = [self.embedder.train_step(demo.frames, lengths, rng) for _ in range(cfg.tcn.pretrain_updates)]
        self.embedder.set_expert_targets(demo.frames, lengths)

    def update(self, batch, rng, generator):
        return {"tcn_pretrain_loss_final": float(np.mean(self.pretrain_losses[-10:])) if self.pretrain_losses else 0.0}

    def rewards(self, batch):
        return self.embedder.rewards(self.replay.frames.frames(batch.frame_t1), batch.time_index)

    def state_dict(self):
        return {"embedder": self.embedder.state_dict()}

    def load_state_dict(self, state):
        self.embedder.load_state_dict(state["embedder"])


def _with_absorbing_reward(metrics: dict[str, float], inputs: TransitionInputs, discriminator: Discriminator) -> dict[str, float]:
    """The metrics, plus the absorbing state's reward when the option is on (PPO reads it from there)."""
    if inputs.absorbing:
        metrics[ABSORBING_REWARD_KEY] = float(discriminator.rewards(inputs.absorbing_pair())[0])
    return metrics


def _episode_transitions(lengths: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(t, t+1) global indices of every transition inside episodes of the given frame counts."""
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    t = np.concatenate([s + np.arange(n - 1) for s, n in zip(starts, lengths)])
    return t, t + 1


@dataclass
class RewardContext:
    """What a reward model's factory (`algorithms.Algorithm.build`) may build it from."""

    cfg: TrainConfig
    state_dim: int
    demo: DemoVideo
    replay: PairedReplay | None
    expert_states: ExpertStates | None
    device: torch.device
    rng: np.random.Generator
    observer: ObserverRole | None
    time_limit: int | None

    def frames(self) -> PairedReplay:
        """The imitator's frames, for reward models that read them."""
        assert self.replay is not None, f"{self.cfg.algo} renders frames: pass the replay"
        return self.replay

    def observer_role(self) -> ObserverRole:
        """The observer given (the distributed runtime's, which holds the frames), else one in this process."""
        if self.observer is not None:
            return self.observer
        return ObserverRole(self.cfg, self.state_dim, self.demo, self.frames(), self.device, self.expert_states,
                            RoleSeeds.of(self.cfg.seed).observer)


def make_reward_model(cfg: TrainConfig, state_dim: int, demo: DemoVideo, replay: PairedReplay | None,
                      expert_states: ExpertStates | None, device: torch.device, rng: np.random.Generator,
                      observer: ObserverRole | None = None) -> RewardModel:
    """The reward model of `cfg.algo`, from its registry entry. `expert_states` feeds GAIfO's D, and the
    observer analysis only. `observer` replaces the in-process observer (the distributed runtime passes a
    remote one, which holds the frames: `replay` may then be None)."""
    time_limit = env_time_limit(cfg.env.id) if cfg.discriminator.absorbing_state else None
    context = RewardContext(cfg, state_dim, demo, replay, expert_states, device, rng, observer, time_limit)
    return algorithm(cfg.algo).build(context)
