"""Collects the policy's experience from a set of envs stepped in lock-step.

Each step yields the PPO record (s, a, log-prob, V(s), termination flags), the true next state
(the final one at an episode's end, before the reset), and, for visual algorithms, the rendered
frame of every state, stored once in the replay. The env's reward is returned apart from all of
that (`Rollout.env_rewards`): only expert training and monitoring read it, never an imitator.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from .envs import PairedEnv
from .imitation import ImitatorTransitions
from .ppo import Policy, PPOBatch
from .replay import PairedReplay


@dataclass
class Rollout:
    batch: PPOBatch
    transitions: ImitatorTransitions
    # True env rewards [T, N]: for expert training and monitoring only, never for an imitator.
    env_rewards: np.ndarray
    # (true return, length) of each episode that ended during this rollout.
    finished_episodes: list[tuple[float, int]] = field(default_factory=list)
    frames_rendered: int = 0
    render_seconds: float = 0.0


class RolloutCollector:
    """Owns the envs' running state across iterations (episodes continue from one batch to the next)."""

    def __init__(self, envs: list[PairedEnv], replay: PairedReplay | None, seed: int):
        self.envs = envs
        self.replay = replay
        n = len(envs)
        self.state_dim = envs[0].state_dim
        self.action_dim = envs[0].action_dim
        self._states = np.zeros((n, self.state_dim))
        self._frame = np.full(n, -1, dtype=np.int64)  # replay index of the current state's frame
        self._t = np.zeros(n, dtype=np.int64)
        self._return = np.zeros(n)
        self.total_steps = 0
        for i, env in enumerate(envs):
            self._begin_episode(i, *env.reset(seed=seed + i))

    def _begin_episode(self, i: int, state: np.ndarray, frame: np.ndarray | None) -> None:
        self._states[i] = state
        self._t[i] = 0
        self._return[i] = 0.0
        if self.replay is not None:
            assert frame is not None, "visual collection needs envs that render"
            self._frame[i] = self.replay.add(frame, state)

    def episode_starts(self) -> list[tuple[int, int, np.ndarray]]:
        """(env, replay index of its frame, state) of each env whose episode has not stepped yet:
        its reset frame is held, but no transition shows it so far."""
        return [(i, int(self._frame[i]), self._states[i].copy()) for i in range(len(self.envs)) if self._t[i] == 0]

    def collect(self, policy: Policy, steps: int, generator: torch.Generator | None = None) -> Rollout:
        n = len(self.envs)
        states = np.zeros((steps, n, self.state_dim))
        next_states = np.zeros_like(states)
        actions = np.zeros((steps, n, self.action_dim))
        log_probs = np.zeros((steps, n))
        values = np.zeros((steps, n))
        terminated = np.zeros((steps, n), dtype=bool)
        truncated = np.zeros((steps, n), dtype=bool)
        env_rewards = np.zeros((steps, n))
        frame_t = np.zeros((steps, n), dtype=np.int64)
        frame_t1 = np.zeros((steps, n), dtype=np.int64)
        time_index = np.zeros((steps, n), dtype=np.int64)
        finished: list[tuple[float, int]] = []
        rendered = 0
        render_before = sum(env.render_seconds for env in self.envs)
        for t in range(steps):
            states[t] = self._states
            act, log_probs[t], values[t] = policy.act(self._states, generator)
            actions[t] = act
            for i, env in enumerate(self.envs):
                step = env.step(act[i])
                next_states[t, i] = step.state
                env_rewards[t, i] = step.reward
                terminated[t, i], truncated[t, i] = step.terminated, step.truncated
                self._t[i] += 1
                self._return[i] += step.reward
                time_index[t, i] = self._t[i]
                if self.replay is not None:
                    frame_t[t, i] = self._frame[i]
                    self._frame[i] = self.replay.add(step.frame, step.state, previous=int(self._frame[i]))
                    frame_t1[t, i] = self._frame[i]
                    rendered += 1
                if step.terminated or step.truncated:
                    finished.append((float(self._return[i]), int(self._t[i])))
                    self._begin_episode(i, *env.reset())
                    rendered += self.replay is not None
                else:
                    self._states[i] = step.state
        self.total_steps += steps * n
        flat = lambda a: a.reshape(steps * n, *a.shape[2:])  # noqa: E731
        visual = self.replay is not None
        transitions = ImitatorTransitions(
            states=flat(states), next_states=flat(next_states),
            frame_t=flat(frame_t) if visual else None, frame_t1=flat(frame_t1) if visual else None,
            time_index=flat(time_index), terminated=flat(terminated),
        )
        batch = PPOBatch(states, next_states, actions, log_probs, values, terminated, truncated)
        render_seconds = sum(env.render_seconds for env in self.envs) - render_before
        return Rollout(batch, transitions, env_rewards, finished, rendered, render_seconds)

    def close(self) -> None:
        for env in self.envs:
            env.close()
