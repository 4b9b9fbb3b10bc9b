"""The learner roles as plain classes; `services/actors.py` wraps each in a thin Ray actor.

- `ObserverLearner` hosts VGAIfO-SO's state observer, training on (stack, state) samples it reads
  from the replay store itself.
- `RewardLearner` (the discriminator learner) hosts the core reward model of the run's algorithm,
  reading frames from the store through `StoreReplayView`; for VGAIfO-SO it calls the observer
  learner for predictions, which are made with the observer frozen.
- `PolicyLearner` hosts PPO and hands out versioned weights for the broadcast.
Both take and return numpy arrays and plain dicts only, so nothing but data crosses process lines.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from vgaifoso_core.config import TrainConfig
from vgaifoso_core.demos import DemoVideo, ExpertStates
from vgaifoso_core.imitation import ImitatorTransitions, ObserverRole, make_reward_model
from vgaifoso_core.ppo import PolicyWeights, PPOBatch, PPOLearner
from vgaifoso_core.seeding import resolve_device, seed_everything

from .replay.store import Key
from .store_view import StoreReplayView

OBSERVER_REJECTED_KEY = "observer_replay_rejected_records"
"""Corrupt records the observer learner's store client skipped so far; the reward learner adds them
to its own in `replay_rejected_records` (each Ray actor opens the store itself)."""


@dataclass
class TransitionBatch:
    """What the reward learner needs of an iteration: states and record keys, [M] rows. No reward."""

    states: np.ndarray
    next_states: np.ndarray
    time_index: np.ndarray
    terminated: np.ndarray
    keys_t: list[Key] | None
    keys_t1: list[Key] | None


class ObserverLearner:
    """The state observer's role over the replay store, addressed by record keys (not local handles)."""

    def __init__(self, cfg: TrainConfig, state_dim: int, demo: DemoVideo, expert_states: ExpertStates | None,
                 store_factory, seed: int):
        seed_everything(seed, cfg.torch_threads)
        self.view = StoreReplayView(store_factory(), cfg.env.frame_stack)
        self.role = ObserverRole(cfg, state_dim, demo, self.view, resolve_device(cfg.device), expert_states, seed)

    def train(self, new_states: np.ndarray, seed: int) -> dict[str, float]:
        self.view.reset()
        return self.role.train(new_states, seed)

    def predict_keys(self, keys: list[Key], shape: tuple[int, ...]) -> np.ndarray:
        return self.role.predict_replay(self.view.register(keys).reshape(shape))

    def predict_demo(self, indices: np.ndarray) -> np.ndarray:
        return self.role.predict_demo(indices)

    def analysis(self) -> dict[str, float]:
        """The observer analysis, and the corrupt records this learner's store client skipped so far
        (analysis is the last call of an iteration's update, so the count covers its predictions)."""
        return {**self.role.analysis(), OBSERVER_REJECTED_KEY: float(self.view.store.rejected_count)}

    def state_dict(self) -> dict:
        return self.role.state_dict()

    def load_state_dict(self, state: dict) -> None:
        self.role.load_state_dict(state)


class RemoteObserver:
    """`ObserverRole`'s interface for the discriminator learner, forwarded to the observer learner.

    Replay indices are this process's view handles; they travel as record keys. The observer's
    sampling seed is drawn on this side (`VGAIfOSOReward.update`) and travels as a number.
    """

    def __init__(self, call, view: StoreReplayView):
        self._call = call  # call(method_name, *args) -> result, e.g. a Ray actor's methods with ray.get
        self._view = view

    def train(self, new_states, seed: int) -> dict[str, float]:
        return self._call("train", new_states, seed)

    def predict_replay(self, indices: np.ndarray) -> np.ndarray:
        indices = np.asarray(indices)
        return self._call("predict_keys", self._view.keys(indices), indices.shape)

    def predict_demo(self, indices: np.ndarray) -> np.ndarray:
        return self._call("predict_demo", np.asarray(indices))

    def analysis(self) -> dict[str, float]:
        return self._call("analysis")

    def state_dict(self) -> dict:
        return self._call("state_dict")

    def load_state_dict(self, state: dict) -> None:
        self._call("load_state_dict", state)


class RewardLearner:
    """The discriminator learner: trains the algorithm's reward model on each iteration's transitions
    and scores them. For VGAIfO-SO the observer it uses can be remote (`observer_call`)."""

    def __init__(self, cfg: TrainConfig, state_dim: int, demo: DemoVideo, expert_states: ExpertStates | None,
                 store_factory, seed: int, observer_call=None):
        seed_everything(seed, cfg.torch_threads)
        self.cfg = cfg
        self.device = resolve_device(cfg.device)
        self.view = StoreReplayView(store_factory(), cfg.env.frame_stack) if cfg.is_visual else None
        self.rng = np.random.default_rng(seed)
        self.generator = torch.Generator().manual_seed(seed)
        observer = RemoteObserver(observer_call, self.view) if observer_call is not None else None
        self.model = make_reward_model(cfg, state_dim, demo, self.view, expert_states, self.device, self.rng,
                                       observer=observer)

    def update_and_reward(self, batch: TransitionBatch) -> tuple[np.ndarray, dict[str, float]]:
        frame_t = frame_t1 = None
        if self.view is not None:
            self.view.reset()
            frame_t, frame_t1 = self.view.register(batch.keys_t), self.view.register(batch.keys_t1)
        transitions = ImitatorTransitions(batch.states, batch.next_states, frame_t, frame_t1, batch.time_index,
                                          batch.terminated)
        metrics = dict(self.model.update(transitions, self.rng, self.generator))
        rewards = np.asarray(self.model.rewards(transitions), dtype=np.float64)
        if self.view is not None:
            metrics["replay_records"] = float(self.view.store.size())
            metrics["replay_bytes"] = float(self.view.store.bytes_used())
            # This learner's store client's rejections, plus those of a separate observer learner's.
            metrics["replay_rejected_records"] = (float(self.view.store.rejected_count)
                                                  + metrics.pop(OBSERVER_REJECTED_KEY, 0.0))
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
