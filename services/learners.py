"""The learner roles as plain classes; `services/actors.py` wraps each in a thin Ray actor.

- `ObserverLearner` hosts VGAIfO-SO's state observer on a `ReplayMirror`: it copies each iteration's
  new records from the replay store once (`ingest`), then trains and predicts on its own memory.
- `RewardLearner` (the discriminator learner) hosts the core reward model of the run's algorithm. For
  VGAIfO-SO it calls the observer learner for predictions, made with the observer frozen, by the
  observer mirror's indices; for VGAIfO and TCN it mirrors the iteration's frames itself.
- `PolicyLearner` hosts PPO and hands out versioned weights for the broadcast.
All take and return numpy arrays and plain dicts only, so nothing but data crosses process lines.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import torch

from vgaifoso_core.config import TrainConfig
from vgaifoso_core.demos import DemoVideo, ExpertStates
from vgaifoso_core.algorithms import algorithm
from vgaifoso_core.imitation import ImitatorTransitions, ObserverRole, make_reward_model
from vgaifoso_core.observer import ObserverReading
from vgaifoso_core.ppo import PolicyWeights, PPOBatch, PPOLearner
from vgaifoso_core.replay import frames_per_iteration, observer_fifo_capacity
from vgaifoso_core.seeding import resolve_device, seed_everything

from .replay.store import Key
from .replay_mirror import ReplayMirror

OBSERVER_REJECTED_KEY = "observer_replay_rejected_records"
"""Corrupt records the observer learner's store client skipped so far; the reward learner adds them
to its own in `replay_rejected_records` (each Ray actor opens the store itself)."""

OBSERVER_RETRIES_KEY = "observer_replay_store_retries"
"""Likewise for the calls the observer learner's store client retried (`replay_store_retries`)."""

FrameIndices = tuple[np.ndarray, np.ndarray]
"""(frame_t, frame_t1): a mirror's indices of the frames showing s_t and s_t+1 of each transition."""


@dataclass
class TransitionBatch:
    """What the learners need of an iteration: states and record keys, [M] rows. No reward.
    `keys_new` are the records the workers wrote this iteration, in their frame order."""

    states: np.ndarray
    next_states: np.ndarray
    time_index: np.ndarray
    terminated: np.ndarray
    keys_t: list[Key] | None
    keys_t1: list[Key] | None
    keys_new: list[Key] | None = None


def _frame_shape(cfg: TrainConfig) -> tuple[int, int, int]:
    return (cfg.env.frame_height, cfg.env.frame_width, 3)


class FrameMirroring:
    """A learner that holds the run's frames in a `ReplayMirror`: `ingest` copies an iteration's new
    records in and answers with the mirror's indices of its transitions' frames."""

    mirror: ReplayMirror

    def ingest(self, keys_new: Sequence[Key], keys_t: Sequence[Key], keys_t1: Sequence[Key]) -> FrameIndices:
        self.mirror.ingest(keys_new)
        return self.mirror.indices(keys_t), self.mirror.indices(keys_t1)


class ObserverLearner(FrameMirroring):
    """The state observer's role over a mirror of the replay store, with the serial engine's FIFO size."""

    def __init__(self, cfg: TrainConfig, state_dim: int, demo: DemoVideo, expert_states: ExpertStates | None,
                 store_factory, seed: int):
        seed_everything(seed, cfg.torch_threads)
        self.mirror = ReplayMirror(store_factory(), observer_fifo_capacity(cfg), _frame_shape(cfg), state_dim)
        self.role = ObserverRole(cfg, state_dim, demo, self.mirror.replay, resolve_device(cfg.device), expert_states, seed)

    def train(self, new_states: np.ndarray, seed: int) -> dict[str, float]:
        return self.role.train(new_states, seed)

    def predict_replay(self, indices: np.ndarray) -> ObserverReading:
        return self.role.predict_replay(indices)

    def predict_demo(self, indices: np.ndarray) -> ObserverReading:
        return self.role.predict_demo(indices)

    def analysis(self) -> dict[str, float]:
        """The observer analysis, and the corrupt records this learner's store client skipped so far
        (analysis is the last call of an iteration's update, so the count covers its reads)."""
        return {**self.role.analysis(), OBSERVER_REJECTED_KEY: float(self.mirror.store.rejected_count),
                OBSERVER_RETRIES_KEY: float(self.mirror.store.retries)}

    def state_dict(self) -> dict:
        return self.role.state_dict()

    def load_state_dict(self, state: dict) -> None:
        self.role.load_state_dict(state)


class ObserverCalls(Protocol):
    """The `ObserverRole` methods `VGAIfOSOReward` calls; an `ObserverLearner`, or its actor's proxy."""

    def train(self, new_states: np.ndarray, seed: int) -> dict[str, float]: ...
    def predict_replay(self, indices: np.ndarray) -> ObserverReading: ...
    def predict_demo(self, indices: np.ndarray) -> ObserverReading: ...
    def analysis(self) -> dict[str, float]: ...
    def state_dict(self) -> dict: ...
    def load_state_dict(self, state: dict) -> None: ...


class RewardLearner(FrameMirroring):
    """The discriminator learner: trains the algorithm's reward model on each iteration's transitions
    and scores them. For VGAIfO-SO the observer it uses is another learner's (`observer`), addressed by
    that learner's mirror indices; VGAIfO and TCN read frames from a mirror of their own."""

    def __init__(self, cfg: TrainConfig, state_dim: int, demo: DemoVideo, expert_states: ExpertStates | None,
                 store_factory, seed: int, observer: ObserverCalls | None = None):
        seed_everything(seed, cfg.torch_threads)
        self.cfg = cfg
        self.device = resolve_device(cfg.device)
        self.store = store_factory() if cfg.is_visual else None
        self.mirror = None
        if cfg.is_visual and not algorithm(cfg.algo).has_observer:
            self.mirror = ReplayMirror(self.store, frames_per_iteration(cfg), _frame_shape(cfg), state_dim)
        self.rng = np.random.default_rng(seed)
        self.generator = torch.Generator().manual_seed(seed)
        self.model = make_reward_model(cfg, state_dim, demo, self.mirror.replay if self.mirror is not None else None,
                                       expert_states, self.device, self.rng, observer=observer)

    def update_and_reward(self, batch: TransitionBatch, frames: FrameIndices | None = None) -> tuple[np.ndarray, dict[str, float]]:
        """`frames`: the frame owner's indices of the transitions' frames (`ingest`), for visual algorithms."""
        frame_t, frame_t1 = frames if frames is not None else (None, None)
        transitions = ImitatorTransitions(batch.states, batch.next_states, frame_t, frame_t1, batch.time_index,
                                          batch.terminated)
        metrics = dict(self.model.update(transitions, self.rng, self.generator))
        rewards = np.asarray(self.model.rewards(transitions), dtype=np.float64)
        if self.store is not None:
            metrics["replay_records"] = float(self.store.size())
            metrics["replay_bytes"] = float(self.store.bytes_used())
            # This learner's store client's rejections, plus those of a separate observer learner's.
            metrics["replay_rejected_records"] = (float(self.store.rejected_count)
                                                  + metrics.pop(OBSERVER_REJECTED_KEY, 0.0))
            metrics["replay_store_retries"] = float(self.store.retries) + metrics.pop(OBSERVER_RETRIES_KEY, 0.0)
        return rewards, metrics

    def state_dict(self) -> dict:
        return {"model": self.model.state_dict(), "numpy_rng": self.rng.bit_generator.state,
                "torch_generator": self.generator.get_state()}

    def load_state_dict(self, state: dict) -> None:
        self.model.load_state_dict(state["model"])
        self.rng.bit_generator.state = state["numpy_rng"]
        self.generator.set_state(state["torch_generator"])


class PolicyLearner:
    """PPO on the batch of one policy version; returns the next version's weights with its metrics."""

    def __init__(self, cfg: TrainConfig, state_dim: int, action_dim: int, num_envs: int, seed: int):
        seed_everything(seed, cfg.torch_threads)
        self.learner = PPOLearner(state_dim, action_dim, cfg.ppo, num_envs, resolve_device(cfg.device))
        self.generator = torch.Generator().manual_seed(seed)

    def weights(self) -> PolicyWeights:
        return self.learner.policy.weights()

    def update(self, batch: PPOBatch, rewards: np.ndarray, progress: float,
               absorbing_reward: float | None = None) -> tuple[dict[str, float], PolicyWeights]:
        metrics = self.learner.update(batch, rewards, progress, self.generator, absorbing_reward)
        return metrics, self.weights()

    def state_dict(self) -> dict:
        return {"learner": self.learner.state_dict(), "torch_generator": self.generator.get_state()}

    def load_state_dict(self, state: dict) -> None:
        self.learner.load_state_dict(state["learner"])
        self.generator.set_state(state["torch_generator"])
