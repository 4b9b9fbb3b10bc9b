"""make_env and PairedEnv: seeding, frame stacks, episode ends, fixed horizon, clear errors."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from vgaifoso_core.config import EnvConfig
from vgaifoso_core.envs import (TERMINATION_IGNORED_KEY, IgnoreTermination, PairedEnv, Step, make_env, mujoco_env_ids,
                                play_episode, play_episodes)
from vgaifoso_core.frames import stack_indices

HOPPER = EnvConfig(id="Hopper-v5")


def _rollout(env: PairedEnv, actions: np.ndarray) -> tuple[list[np.ndarray], list[np.ndarray | None]]:
    state, frame = env.reset()
    states, frames = [state], [frame]
    for action in actions:
        step = env.step(action)
        states.append(step.state)
        frames.append(step.frame)
        if step.done:
            break
    return states, frames


def _actions(n: int, dim: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-1.0, 1.0, size=(n, dim))


# ----------------------------------------------------------------------------------------------
# Shapes and bounds


def test_hopper_shapes_and_bounds() -> None:
    with PairedEnv(HOPPER, seed=0) as env:
        assert (env.env_id, env.state_dim, env.action_dim, env.frame_shape) == ("Hopper-v5", 11, 3, (64, 64, 3))
        assert np.array_equal(env.action_low, -np.ones(3)) and np.array_equal(env.action_high, np.ones(3))
        state, frame = env.reset()
        assert state.dtype == np.float64 and state.shape == (11,)
        assert frame is not None and frame.dtype == np.uint8 and frame.shape == (64, 64, 3)
        step = env.step(np.zeros(3))
        assert isinstance(step, Step) and step.state.dtype == np.float64
        assert isinstance(step.reward, float) and isinstance(step.terminated, bool)
        with pytest.raises(dataclasses.FrozenInstanceError):
            step.reward = 0.0  # type: ignore[misc]


def test_actions_are_clipped_to_the_bounds() -> None:
    with PairedEnv(HOPPER, seed=0, render=False) as env:
        env.reset()
        env.step(np.array([5.0, -7.0, 0.25]))
        assert np.allclose(env.data.ctrl, [1.0, -1.0, 0.25])


def test_bad_actions_are_refused() -> None:
    with PairedEnv(HOPPER, seed=0, render=False) as env:
        env.reset()
        with pytest.raises(ValueError, match="takes 3"):
            env.step(np.zeros(2))
        with pytest.raises(ValueError, match="not finite"):
            env.step(np.array([0.0, np.nan, 0.0]))


def test_step_before_reset_is_refused() -> None:
    with PairedEnv(HOPPER, seed=0, render=False) as env:
        with pytest.raises(RuntimeError, match="reset"):
            env.step(np.zeros(3))


# ----------------------------------------------------------------------------------------------
# Seeding


def test_same_seed_same_states_and_identical_frames() -> None:
    actions = _actions(15, 3)
    a, b = PairedEnv(HOPPER, seed=7), PairedEnv(HOPPER, seed=7)
    states_a, frames_a = _rollout(a, actions)
    states_b, frames_b = _rollout(b, actions)
    assert len(states_a) == len(states_b) > 1
    assert all(np.array_equal(x, y) for x, y in zip(states_a, states_b))
    assert all(np.array_equal(x, y) for x, y in zip(frames_a, frames_b))
    # The second episode (an unseeded reset) is reproducible too.
    second_a, _ = a.reset()
    second_b, _ = b.reset()
    assert np.array_equal(second_a, second_b) and not np.array_equal(second_a, states_a[0])
    a.close()
    b.close()


def test_different_seeds_differ() -> None:
    with PairedEnv(HOPPER, seed=1, render=False) as a, PairedEnv(HOPPER, seed=2, render=False) as b:
        assert not np.array_equal(a.reset()[0], b.reset()[0])


def test_reset_with_seed_restarts_the_sequence() -> None:
    with PairedEnv(HOPPER, seed=5, render=False) as env:
        first, _ = env.reset(seed=11)
        env.reset()
        again, _ = env.reset(seed=11)
        assert np.array_equal(first, again)


def test_rendering_does_not_change_the_physics() -> None:
    actions = _actions(30, 3, seed=1)
    with PairedEnv(HOPPER, seed=3) as rendered, PairedEnv(HOPPER, seed=3, render=False) as blind:
        states_r, frames_r = _rollout(rendered, actions)
        states_b, frames_b = _rollout(blind, actions)
    assert all(np.array_equal(x, y) for x, y in zip(states_r, states_b)) and len(states_r) == len(states_b)
    assert frames_b == [None] * len(frames_b) and all(f is not None for f in frames_r)


def test_sampled_actions_are_seeded() -> None:
    with PairedEnv(HOPPER, seed=9, render=False) as a, PairedEnv(HOPPER, seed=9, render=False) as b:
        draws_a = np.stack([a.sample_action() for _ in range(5)])
        draws_b = np.stack([b.sample_action() for _ in range(5)])
    assert np.array_equal(draws_a, draws_b)
    assert np.all(draws_a >= -1.0) and np.all(draws_a <= 1.0)


# ----------------------------------------------------------------------------------------------
# Frame stacks


def test_stack_is_padded_at_reset_and_slides_oldest_first() -> None:
    with PairedEnv(HOPPER, seed=0) as env:
        _, f0 = env.reset()
        assert np.array_equal(env.stack(), np.stack([f0, f0, f0]))
        f1 = env.step(np.ones(3)).frame
        assert not np.array_equal(f0, f1)
        assert np.array_equal(env.stack(), np.stack([f0, f0, f1]))
        f2 = env.step(np.ones(3)).frame
        f3 = env.step(np.ones(3)).frame
        assert np.array_equal(env.stack(), np.stack([f1, f2, f3]))
        # A new episode pads with its own first frame, nothing of the last episode left.
        _, g0 = env.reset()
        assert np.array_equal(env.stack(), np.stack([g0, g0, g0]))


def test_stack_matches_frames_stack_indices() -> None:
    cfg = dataclasses.replace(HOPPER, frame_stack=4)
    with PairedEnv(cfg, seed=0) as env:
        _, first = env.reset()
        frames, stacks = [first], [env.stack()]
        for _ in range(5):
            frames.append(env.step(np.ones(3)).frame)
            stacks.append(env.stack())
    all_frames = np.stack(frames)
    idx = stack_indices(np.arange(len(frames)), np.zeros(len(frames), dtype=np.int64), 4)
    assert np.array_equal(np.stack(stacks), all_frames[idx])


def test_stack_without_a_renderer_is_refused() -> None:
    with PairedEnv(HOPPER, seed=0, render=False) as env:
        env.reset()
        with pytest.raises(RuntimeError, match="renderer"):
            env.stack()


def _replayed_policy(actions: np.ndarray):
    """act(state) giving the next of `actions` in turn: the same actions for a hand loop and play_episode."""
    it = iter(actions)
    return lambda _state: next(it)


def test_play_episode_is_the_hand_loop_step_for_step() -> None:
    actions = _actions(2000, 3, seed=3)
    with PairedEnv(HOPPER, seed=0) as env:
        state, frame = env.reset(seed=11)
        states, frames, rewards = [state], [frame], []
        for action in actions:
            step = env.step(action)
            states.append(step.state)
            frames.append(step.frame)
            rewards.append(step.reward)
            if step.done:
                break
        played = play_episode(env, _replayed_policy(actions), seed=11)
    assert played.length == len(states) - 1 < 1000  # random actions make Hopper fall
    assert played.terminated
    assert np.array_equal(played.states, np.stack(states))
    assert np.array_equal(played.frames, np.stack(frames))
    total = 0.0
    for r in rewards:  # summed in step order, as the evaluation always did
        total += r
    assert played.total_return == total


def test_play_episode_stops_after_max_steps_and_without_frames_when_not_rendering() -> None:
    with PairedEnv(HOPPER, seed=0, render=False) as env:
        played = play_episode(env, lambda _s: np.zeros(3), seed=5, max_steps=7)
        assert played.length == 7 and played.states.shape == (8, env.state_dim)
        assert played.frames is None and not played.terminated
        with pytest.raises(ValueError, match="without rendering"):
            played.stacks(3)
        assert play_episode(env, lambda _s: np.zeros(3), seed=5, max_steps=0).length == 0


def test_play_episodes_plays_seed_after_seed_on_an_env_of_its_own() -> None:
    act = lambda state: np.tanh(state[:3])  # noqa: E731  (deterministic: each episode depends on its seed only)
    played = play_episodes(HOPPER, act, episodes=3, seed=20)
    with PairedEnv(HOPPER, seed=20, render=False, for_evaluation=True) as env:
        by_hand = [play_episode(env, act, seed=20 + ep) for ep in range(3)]
    assert [e.length for e in played] == [e.length for e in by_hand]
    assert all(np.array_equal(a.states, b.states) and a.total_return == b.total_return for a, b in zip(played, by_hand))
    assert len({e.states[0].tobytes() for e in played}) == 3  # three seeds, three starts
    assert all(e.frames is None for e in played)
    rendered = play_episodes(HOPPER, act, episodes=1, seed=20, render=True)[0]
    assert rendered.frames.shape == (rendered.length + 1, HOPPER.frame_height, HOPPER.frame_width, 3)
    assert np.array_equal(rendered.states, played[0].states)


def test_episode_stacks_are_the_stacks_the_env_gave() -> None:
    cfg = dataclasses.replace(HOPPER, frame_stack=4)
    actions = _actions(6, 3, seed=1)
    with PairedEnv(cfg, seed=0) as env:
        env.reset(seed=2)
        stacks = [env.stack()]
        for action in actions:
            env.step(action)
            stacks.append(env.stack())
        played = play_episode(env, _replayed_policy(actions), seed=2, max_steps=len(actions))
    assert np.array_equal(played.stacks(4), np.stack(stacks))


# ----------------------------------------------------------------------------------------------
# Episode ends


def _run_until_done(env: PairedEnv, limit: int = 2000) -> tuple[int, Step]:
    env.reset()
    for t in range(1, limit + 1):
        step = env.step(env.sample_action())
        if step.done:
            return t, step
    raise AssertionError(f"no episode end within {limit} steps")


def test_no_auto_reset_and_the_final_state_is_true() -> None:
    with PairedEnv(HOPPER, seed=0, render=False) as env:
        length, last = _run_until_done(env)
        assert last.terminated and not last.truncated and length < 1000
        # Hopper ends when it is unhealthy: the returned state is that final state, not a reset one.
        height, angle = last.state[0], last.state[1]
        assert height < 0.7 or abs(angle) > 0.2 or np.abs(last.state[1:]).max() > 100.0
        assert np.array_equal(last.state, env.env.unwrapped._get_obs())
        with pytest.raises(RuntimeError, match="reset"):
            env.step(np.zeros(3))


def test_fixed_horizon_never_terminates() -> None:
    fixed = dataclasses.replace(HOPPER, fixed_horizon=True)
    with PairedEnv(fixed, seed=0, render=False) as env:
        assert isinstance(env.env, IgnoreTermination)
        length, last = _run_until_done(env)
        assert length == 1000  # Hopper-v5's TimeLimit
        assert last.truncated and not last.terminated


def test_fixed_horizon_records_the_ignored_termination() -> None:
    env = make_env(dataclasses.replace(HOPPER, fixed_horizon=True), seed=0)
    env.reset()
    ignored = 0
    for _ in range(200):
        _, _, terminated, _, info = env.step(env.action_space.sample())
        assert terminated is False
        ignored += bool(info.get(TERMINATION_IGNORED_KEY))
    assert ignored > 0, "random actions should make the hopper fall within 200 steps"
    env.close()


def test_evaluation_ignores_fixed_horizon() -> None:
    fixed = dataclasses.replace(HOPPER, fixed_horizon=True)
    with PairedEnv(fixed, seed=0, render=False, for_evaluation=True) as env:
        assert not isinstance(env.env, IgnoreTermination)
        length, last = _run_until_done(env)
        assert last.terminated and length < 1000


# ----------------------------------------------------------------------------------------------
# make_env errors


def test_unknown_env_id_is_one_clear_line() -> None:
    with pytest.raises(ValueError) as info:
        make_env(EnvConfig(id="Hoper-v5"))
    message = str(info.value)
    assert "\n" not in message
    assert "'Hoper-v5'" in message and "Hopper-v5" in message


def test_unknown_env_far_from_any_lists_the_mujoco_ids() -> None:
    with pytest.raises(ValueError, match="registered MuJoCo env ids: .*InvertedPendulum-v5"):
        make_env(EnvConfig(id="NoSuchThing-v0"))


@pytest.mark.filterwarnings("ignore:.*out of date:DeprecationWarning")  # gymnasium, on the old id we pass
def test_registered_but_unusable_ids_are_refused() -> None:
    with pytest.raises(ValueError, match="'CartPole-v1' is not a MuJoCo env"):
        make_env(EnvConfig(id="CartPole-v1"))
    with pytest.raises(ValueError, match="'Hopper-v3' cannot be made.*Hopper-v5"):
        make_env(EnvConfig(id="Hopper-v3"))


def test_mujoco_env_ids_include_the_paper_envs() -> None:
    ids = mujoco_env_ids()
    for env_id in ("InvertedPendulum-v5", "InvertedDoublePendulum-v5", "Hopper-v5", "HalfCheetah-v5",
                   "Walker2d-v5", "Swimmer-v5"):
        assert env_id in ids
    assert "Hopper-v3" not in ids  # mujoco-py stubs cannot be made


def test_make_env_has_no_gymnasium_renderer() -> None:
    env = make_env(HOPPER, seed=0)
    assert env.unwrapped.render_mode is None
    env.close()
