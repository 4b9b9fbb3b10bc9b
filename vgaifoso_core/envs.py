"""Gymnasium MuJoCo envs that return (state, frame) pairs, for the imitator and the evaluator.

The imitator's rollouts need both the proprioceptive state s_t (the policy's input and the
observer's target) and the camera frame O_t of that same physics state. `PairedEnv` steps one env
and renders it with its own `FastRenderer`, so several of them live in one process without sharing
a GL context. It never auto-resets: `step` returns the true final state of an episode, which the
discriminator and GAE need, and the caller decides when to reset.
"""

from __future__ import annotations

import difflib
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, SupportsFloat

import vgaifoso_core  # noqa: F401  (sets MUJOCO_GL before mujoco is imported)
import gymnasium as gym
import mujoco

import numpy as np

from vgaifoso_core.config import EnvConfig
from vgaifoso_core.frames import stack_indices
from vgaifoso_core.rendering import FastRenderer, camera_preset, merge_camera

TERMINATION_IGNORED_KEY = "termination_ignored"
"""`info` key set by `IgnoreTermination` on a step where the env reported terminated."""


class IgnoreTermination(gym.Wrapper):
    """Reports `terminated=False` always, so an episode runs until the time limit truncates it.

    A task that ends when the robot falls rewards any always-positive reward for survival alone
    (docs/background.md); a fixed horizon removes that shortcut while imitating. The env's own
    verdict stays visible in `info[TERMINATION_IGNORED_KEY]`.
    """

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        if terminated:
            info = {**info, TERMINATION_IGNORED_KEY: True}
        return obs, reward, False, truncated, info


def mujoco_env_ids() -> list[str]:
    """Registered Gymnasium MuJoCo env ids that can be made (the mujoco-py v2/v3 stubs excluded)."""
    return sorted(
        env_id
        for env_id, spec in gym.envs.registry.items()
        if isinstance(spec.entry_point, str) and spec.entry_point.startswith("gymnasium.envs.mujoco.")
    )


def _suggestions(env_id: str) -> str:
    known = mujoco_env_ids()
    close = difflib.get_close_matches(env_id, known, n=5, cutoff=0.7)
    if not close:
        lowered = {k.lower(): k for k in known}
        close = [lowered[k] for k in difflib.get_close_matches(env_id.lower(), list(lowered), n=5, cutoff=0.7)]
    if close:
        return f"registered MuJoCo env ids close to it: {', '.join(close)}"
    return f"registered MuJoCo env ids: {', '.join(known)}"


def env_time_limit(env_id: str) -> int | None:
    """The registered time limit (steps per episode) of an env id, None if it has none."""
    return gym.spec(env_id).max_episode_steps


def make_env(env_cfg: EnvConfig, seed: int | None = None, *, for_evaluation: bool = False) -> gym.Env:
    """The Gymnasium env of `env_cfg`, without Gymnasium's renderer (we render ourselves).

    seed: seeds the env's RNG (by a first reset) and its action and observation spaces, so that
    later unseeded resets and `action_space.sample()` are reproducible.
    for_evaluation: the standard env; `fixed_horizon` applies only to the imitator's own envs.
    """
    env_id = env_cfg.id
    if env_id not in gym.envs.registry:
        raise ValueError(f"unknown env id '{env_id}'; {_suggestions(env_id)}")
    try:
        env = gym.make(env_id, render_mode=None)
    except (gym.error.Error, ImportError) as exc:
        raise ValueError(f"env id '{env_id}' cannot be made ({exc}); {_suggestions(env_id)}") from exc
    if not isinstance(getattr(env.unwrapped, "model", None), mujoco.MjModel):
        env.close()
        raise ValueError(f"env id '{env_id}' is not a MuJoCo env (it has no MjModel); {_suggestions(env_id)}")
    if env_cfg.fixed_horizon and not for_evaluation:
        env = IgnoreTermination(env)
    if seed is not None:
        env.reset(seed=seed)
        env.action_space.seed(seed)
        env.observation_space.seed(seed)
    return env


@dataclass(frozen=True)
class Step:
    """What one `PairedEnv.step` led to: the next state and its frame, before any reset."""

    # [state_dim] float64: the state after the action (an episode's true final state at its end).
    state: np.ndarray
    # [H, W, 3] uint8 frame of `state`; None when the env does not render.
    frame: np.ndarray | None
    # The env's own reward: for evaluation only, never for training an imitator.
    reward: float
    # The episode ended by the task's rule (never True with a fixed horizon).
    terminated: bool
    # The episode was cut by the time limit.
    truncated: bool

    @property
    def done(self) -> bool:
        return self.terminated or self.truncated


class PairedEnv:
    """One env and one renderer: states and frames of the same physics state, in lock-step.

    The same `seed` gives the same episodes (states and frames) for the same actions.
    """

    def __init__(self, env_cfg: EnvConfig, seed: int, render: bool = True, for_evaluation: bool = False) -> None:
        self.env_cfg = env_cfg
        self.env = make_env(env_cfg, seed, for_evaluation=for_evaluation)
        self.renderer: FastRenderer | None = None
        if render:
            model = self.model
            camera = merge_camera(camera_preset(env_cfg.id, model), env_cfg.camera)
            self.renderer = FastRenderer(model, env_cfg.frame_height, env_cfg.frame_width, camera)
        space = self.env.action_space
        self._low = np.asarray(space.low, dtype=np.float64)
        self._high = np.asarray(space.high, dtype=np.float64)
        self._action_dtype = space.dtype
        self._frames: deque[np.ndarray] = deque(maxlen=env_cfg.frame_stack)
        self._episode_over = True  # no episode until the first reset
        self.render_seconds = 0.0  # time spent rendering, for the iteration's phase split

    # -- shapes ------------------------------------------------------------------------------

    @property
    def env_id(self) -> str:
        return self.env_cfg.id

    @property
    def state_dim(self) -> int:
        return int(np.prod(self.env.observation_space.shape))

    @property
    def action_dim(self) -> int:
        return int(np.prod(self.env.action_space.shape))

    @property
    def action_low(self) -> np.ndarray:
        return self._low.copy()

    @property
    def action_high(self) -> np.ndarray:
        return self._high.copy()

    @property
    def frame_shape(self) -> tuple[int, int, int]:
        return (self.env_cfg.frame_height, self.env_cfg.frame_width, 3)

    @property
    def model(self) -> mujoco.MjModel:
        return self.env.unwrapped.model  # type: ignore[attr-defined]

    @property
    def data(self) -> mujoco.MjData:
        return self.env.unwrapped.data  # type: ignore[attr-defined]

    # -- episodes ----------------------------------------------------------------------------

    def reset(self, seed: int | None = None) -> tuple[np.ndarray, np.ndarray | None]:
        """Start an episode: (state float64 [state_dim], frame uint8 [H, W, 3] or None)."""
        obs, _ = self.env.reset(seed=seed)
        self._episode_over = False
        frame = self._render_and_keep(reset=True)
        return np.asarray(obs, dtype=np.float64), frame

    def set_physics_state(self, qpos: np.ndarray, qvel: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """Put the episode just reset at the physics state (qpos, qvel), as a dataset recorded it, and
        film it as the episode's first frame: (state, frame) as `reset` gives them."""
        if self._episode_over:
            raise RuntimeError("set_physics_state called with no episode running: call reset() first")
        env = self.env.unwrapped
        env.set_state(np.asarray(qpos, dtype=np.float64), np.asarray(qvel, dtype=np.float64))  # type: ignore[attr-defined]
        obs = env._get_obs()  # type: ignore[attr-defined]  # what reset would have returned from this state
        frame = self._render_and_keep(reset=True)
        return np.asarray(obs, dtype=np.float64), frame

    def step(self, action: np.ndarray) -> Step:
        """Apply `action`, clipped to the action bounds; no auto-reset (call `reset` after `done`)."""
        if self._episode_over:
            raise RuntimeError("step called with no episode running: call reset() first (PairedEnv never auto-resets)")
        action = np.asarray(action, dtype=np.float64).reshape(-1)
        if action.shape != self._low.shape:
            raise ValueError(f"action has {action.size} values, {self.env_id} takes {self._low.size}")
        if not np.all(np.isfinite(action)):
            raise ValueError(f"action is not finite: {action}")
        clipped = np.clip(action, self._low, self._high).astype(self._action_dtype)
        obs, reward, terminated, truncated, _ = self.env.step(clipped)
        self._episode_over = bool(terminated or truncated)
        frame = self._render_and_keep(reset=False)
        return Step(
            state=np.asarray(obs, dtype=np.float64),
            frame=frame,
            reward=float(reward),
            terminated=bool(terminated),
            truncated=bool(truncated),
        )

    def sample_action(self) -> np.ndarray:
        """A uniform random action from the (seeded) action space."""
        return np.asarray(self.env.action_space.sample(), dtype=np.float64)

    # -- frames ------------------------------------------------------------------------------

    def render(self) -> np.ndarray:
        """A frame of the current physics state, without adding it to the stack."""
        if self.renderer is None:
            raise RuntimeError("this PairedEnv has no renderer (made with render=False, or closed)")
        return self.renderer.render(self.data)

    def stack(self) -> np.ndarray:
        """[k, H, W, 3] uint8: the last k frames, oldest first; the episode's first frame pads the start."""
        if self.renderer is None:
            raise RuntimeError("this PairedEnv has no renderer (made with render=False, or closed)")
        if not self._frames:
            raise RuntimeError("stack called before reset()")
        frames = list(self._frames)
        pad = [frames[0]] * (self.env_cfg.frame_stack - len(frames))
        return np.stack(pad + frames)

    def _render_and_keep(self, reset: bool) -> np.ndarray | None:
        if self.renderer is None:
            return None
        t0 = time.perf_counter()
        frame = self.renderer.render(self.data)
        self.render_seconds += time.perf_counter() - t0
        if reset:
            self._frames.clear()
        self._frames.append(frame)
        return frame

    # -- lifetime ----------------------------------------------------------------------------

    def close(self) -> None:
        """Close the renderer (explicitly: see rendering.py) and the env; safe to call twice."""
        if self.renderer is not None:
            self.renderer.close()
            self.renderer = None
        self.env.close()

    def __enter__(self) -> PairedEnv:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass(frozen=True)
class Episode:
    """One played episode: the reset state (and frame), then one per step."""

    # [T+1, state_dim] float64: the reset state, then the state after each action.
    states: np.ndarray
    # [T+1, H, W, 3] uint8 frames of those states; None when the env does not render.
    frames: np.ndarray | None
    # The env's own rewards, summed in step order: for evaluation only, never for training an imitator.
    total_return: float
    # T, the number of actions taken.
    length: int
    # The episode ended by the task's rule (False when the time limit or `max_steps` cut it).
    terminated: bool

    def stacks(self, stack: int) -> np.ndarray:
        """[T+1, stack, H, W, 3]: the frame stack at each step, as `PairedEnv.stack` gave it then."""
        if self.frames is None:
            raise ValueError("this episode was played without rendering: it has no frames to stack")
        t = np.arange(len(self.frames))
        return self.frames[stack_indices(t, np.zeros_like(t), stack)]


def play_episode(env: PairedEnv, act: Callable[[np.ndarray], np.ndarray], seed: int,
                 max_steps: int | None = None) -> Episode:
    """Reset `env` with `seed` and act until the episode ends, or after `max_steps` actions.

    The one episode loop of evaluation, demo recording and the analysis scripts, so that they all
    see the same episode for the same seed and policy.
    """
    state, frame = env.reset(seed=seed)
    states, frames, total, terminated = [state], [frame], 0.0, False
    while max_steps is None or len(states) <= max_steps:
        step = env.step(act(state))
        state, total, terminated = step.state, total + step.reward, step.terminated
        states.append(state)
        frames.append(step.frame)
        if step.done:
            break
    return Episode(states=np.stack(states), frames=None if frame is None else np.stack(frames),
                   total_return=total, length=len(states) - 1, terminated=terminated)


def play_episodes(env_cfg: EnvConfig, act: Callable[[np.ndarray], np.ndarray], episodes: int, seed: int,
                  render: bool = False, for_evaluation: bool = True) -> list[Episode]:
    """`episodes` episodes of one env made for them, seeds seed, seed+1, ...: evaluation's loop and the
    analysis scripts'. Rendering only when asked (it is the slow part); the evaluation env by default."""
    with PairedEnv(env_cfg, seed=seed, render=render, for_evaluation=for_evaluation) as env:
        return [play_episode(env, act, seed + ep) for ep in range(episodes)]
