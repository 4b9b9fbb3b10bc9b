"""The learner roles as plain classes; `services/actors.py` wraps each in a thin Ray actor.

- `RewardLearner` hosts the core reward model of the run's algorithm (for VGAIfO-SO: the state
  observer, then the discriminator over its frozen predictions), reading frames from the replay
  store through `StoreReplayView`.
- `PolicyLearner` hosts PPO and hands out versioned weights for the broadcast.
Both take and return numpy arrays and plain dicts only, so nothing but data crosses process lines.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from vgaifoso_core.config import TrainConfig
from vgaifoso_core.demos import DemoVideo, ExpertStates
from vgaifoso_core.imitation import ImitatorTransitions, make_reward_model
from vgaifoso_core.ppo import PolicyWeights, PPOBatch, PPOLearner
from vgaifoso_core.seeding import resolve_device, seed_everything

from .replay.store import Key
from .store_view import StoreReplayView


@dataclass
class TransitionBatch:
    """What the reward learner needs of an iteration: states and record keys, [M] rows. No reward."""

    states: np.ndarray
    next_states: np.ndarray
    time_index: np.ndarray
    keys_t: list[Key] | None
    keys_t1: list[Key] | None


class RewardLearner:
    """Trains the algorithm's reward model on each iteration's transitions and scores them."""

    def __init__(self, cfg: TrainConfig, state_dim: int, demo: DemoVideo, expert_states: ExpertStates | None,
                 store_factory, seed: int):
        seed_everything(seed, cfg.torch_threads)
        self.cfg = cfg
        self.device = resolve_device(cfg.device)
        self.view = StoreReplayView(store_factory(), cfg.env.frame_stack) if cfg.is_visual else None
        self.rng = np.random.default_rng(seed)
        self.generator = torch.Generator().manual_seed(seed)
        self.model = make_reward_model(cfg, state_dim, demo, self.view, expert_states, self.device, self.rng)

    def update_and_reward(self, batch: TransitionBatch) -> tuple[np.ndarray, dict[str, float]]:
        frame_t = frame_t1 = None
        if self.view is not None:
            self.view.reset()
            frame_t, frame_t1 = self.view.register(batch.keys_t), self.view.register(batch.keys_t1)
        transitions = ImitatorTransitions(batch.states, batch.next_states, frame_t, frame_t1, batch.time_index)
        metrics = dict(self.model.update(transitions, self.rng, self.generator))
        rewards = np.asarray(self.model.rewards(transitions), dtype=np.float64)
        if self.view is not None:
            metrics["replay_records"] = float(self.view.store.size())
            metrics["replay_bytes"] = float(self.view.store.bytes_used())
            metrics["replay_rejected_records"] = float(self.view.store.rejected_count)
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

    def update(self, batch: PPOBatch, rewards: np.ndarray, progress: float) -> tuple[dict[str, float], PolicyWeights]:
        metrics = self.learner.update(batch, rewards, progress, self.generator)
        return metrics, self.weights()

    def state_dict(self) -> dict:
        return {"learner": self.learner.state_dict(), "torch_generator": self.generator.get_state()}

    def load_state_dict(self, state: dict) -> None:
        self.learner.load_state_dict(state["learner"])
        self.generator.set_state(state["torch_generator"])
