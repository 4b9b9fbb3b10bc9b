"""FastRenderer and camera presets: frames that are real, and right when several renderers coexist.

The failures these guard against are silent (docs/background.md): a frame drawn with another
env's GL context, or all-black frames after a renderer was collected. So the tests compare frames
of the same state across orders of rendering, across renderers and against a fresh process.
"""

from __future__ import annotations

import dataclasses
import gc
import subprocess
import sys
import textwrap

import vgaifoso_core  # noqa: F401  (MUJOCO_GL before mujoco)
import gymnasium as gym
import mujoco
import numpy as np
import pytest

from vgaifoso_core.config import CameraConfig, EnvConfig
from vgaifoso_core.envs import PairedEnv
from vgaifoso_core.rendering import (
    NO_BODY,
    PAPER_ENV_IDS,
    FastRenderer,
    camera_preset,
    merge_camera,
    mjv_camera,
)

# A real frame is far from constant, and some of it is lit: the pendulums' black backdrop leaves
# only the rail, cart and pole (about 7% of the pixels at 64x64), the others have a floor.
MIN_FRAME_STD = 5.0
MIN_LIT_FRACTION = 0.02


def _lit_fraction(frame: np.ndarray) -> float:
    return float((frame.max(axis=-1) > 40).mean())


def _is_real_frame(frame: np.ndarray) -> bool:
    return float(frame.std()) > MIN_FRAME_STD and _lit_fraction(frame) > MIN_LIT_FRACTION


def _model_and_data(env_id: str, seed: int = 0) -> tuple[gym.Env, mujoco.MjModel, mujoco.MjData]:
    env = gym.make(env_id)
    env.reset(seed=seed)
    return env, env.unwrapped.model, env.unwrapped.data


# ----------------------------------------------------------------------------------------------
# Cameras


@pytest.mark.parametrize("env_id", PAPER_ENV_IDS)
def test_paper_presets_are_fully_resolved(env_id: str) -> None:
    env, model, _ = _model_and_data(env_id)
    cam = camera_preset(env_id, model)
    assert all(getattr(cam, f.name) is not None for f in dataclasses.fields(CameraConfig))
    if env_id.startswith("Inverted"):
        assert (cam.mode, cam.track_body) == ("free", NO_BODY)
    else:
        assert cam.mode == "track"
        assert mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, cam.track_body) == "torso"
    env.close()


def test_inverted_pendulum_preset_is_the_design_camera() -> None:
    env, model, _ = _model_and_data("InvertedPendulum-v5")
    cam = camera_preset("InvertedPendulum-v5", model)
    assert cam.mode == "free"
    assert cam.distance == pytest.approx(2.0)
    assert (cam.azimuth, cam.elevation) == (90.0, -45.0)
    env.close()


def test_swimmer_is_seen_from_above() -> None:
    env, model, _ = _model_and_data("Swimmer-v5")
    cam = camera_preset("Swimmer-v5", model)
    assert cam.mode == "track" and cam.elevation == -90.0
    env.close()


def test_other_envs_fall_back_to_gymnasium_config() -> None:
    # Humanoid-v5: Gymnasium's config names body 1, distance 4, elevation -20, lookat z 2.
    env, model, _ = _model_and_data("Humanoid-v5")
    cam = camera_preset("Humanoid-v5", model)
    assert (cam.mode, cam.track_body, cam.distance, cam.elevation) == ("track", 1, 4.0, -20.0)
    assert cam.lookat == (0.0, 0.0, 2.0)
    env.close()
    # Reacher-v5: trackbodyid 0 (the world) is a fixed camera; the rest is MuJoCo's default free camera.
    env, model, _ = _model_and_data("Reacher-v5")
    cam = camera_preset("Reacher-v5", model)
    default = mujoco.MjvCamera()
    mujoco.mjv_defaultFreeCamera(model, default)
    assert cam.mode == "free"
    assert cam.distance == pytest.approx(default.distance)
    assert cam.lookat == pytest.approx(tuple(default.lookat))
    env.close()


def test_merge_camera_applies_only_set_fields() -> None:
    preset = CameraConfig(mode="free", track_body=NO_BODY, distance=2.0, azimuth=90.0, elevation=-45.0, lookat=(0, 0, 0))
    merged = merge_camera(preset, CameraConfig(distance=5.0, lookat=(1.0, 2.0, 3.0)))
    assert merged == dataclasses.replace(preset, distance=5.0, lookat=(1.0, 2.0, 3.0))
    assert merge_camera(preset, CameraConfig()) == preset
    # Switching to tracking without a body follows body 1, never the "no body" marker.
    assert merge_camera(preset, CameraConfig(mode="track")).track_body == 1


def test_unresolved_camera_is_refused() -> None:
    env, model, _ = _model_and_data("InvertedPendulum-v5")
    with pytest.raises(ValueError, match="distance"):
        mjv_camera(CameraConfig(mode="free", track_body=-1, azimuth=0.0, elevation=0.0, lookat=(0, 0, 0)), model)
    env.close()


def test_tracking_camera_follows_the_robot() -> None:
    """Moving the hopper by whole floor-texture periods leaves a tracking frame unchanged."""
    env, model, data = _model_and_data("Hopper-v5")
    preset = camera_preset("Hopper-v5", model)
    track = FastRenderer(model, 64, 64, preset)
    free = FastRenderer(model, 64, 64, dataclasses.replace(preset, mode="free", track_body=NO_BODY))
    before_track, before_free = track.render(data), free.render(data)
    # The checker floor repeats every 40 m / 60 repeats = 2/3 m: shift by exactly 3 periods.
    qpos, qvel = data.qpos.copy(), data.qvel.copy()
    qpos[0] += 2.0
    env.unwrapped.set_state(qpos, qvel)
    after_track, after_free = track.render(data), free.render(data)
    # Tracking: the same picture. Free: the floor is the same too, but the robot left the frame.
    assert np.abs(after_track.astype(int) - before_track).mean() < 0.1
    assert np.abs(after_free.astype(int) - before_free).mean() > 1.0
    track.close()
    free.close()
    env.close()


# ----------------------------------------------------------------------------------------------
# Frames


@pytest.mark.parametrize("env_id", PAPER_ENV_IDS)
def test_frames_are_real_and_change_with_the_state(env_id: str) -> None:
    with PairedEnv(EnvConfig(id=env_id), seed=0) as env:
        _, first = env.reset()
        assert first is not None and first.shape == (64, 64, 3) and first.dtype == np.uint8
        assert _is_real_frame(first), (first.mean(), first.std())
        frame = first
        for _ in range(20):
            step = env.step(np.full(env.action_dim, 0.7) * env.action_high)
            frame = step.frame
            if step.done:
                break
        assert frame is not None and _is_real_frame(frame)
        assert not np.array_equal(frame, first), "20 steps of a constant push left the frame unchanged"


def test_render_returns_a_new_array_each_call() -> None:
    env, model, data = _model_and_data("InvertedPendulum-v5")
    with FastRenderer(model, 32, 32, camera_preset("InvertedPendulum-v5", model)) as renderer:
        a = renderer.render(data)
        b = renderer.render(data)
        assert a is not b and not np.shares_memory(a, b)
        assert np.array_equal(a, b)
    env.close()


def test_fast_scene_settings() -> None:
    env, model, _ = _model_and_data("Hopper-v5")
    assert model.vis.quality.offsamples == 4  # Gymnasium's model as loaded
    with FastRenderer(model, 64, 64, camera_preset("Hopper-v5", model)) as renderer:
        assert model.vis.quality.offsamples == 0
        flags = renderer._scene.flags
        assert flags[mujoco.mjtRndFlag.mjRND_SHADOW] == 0
        assert flags[mujoco.mjtRndFlag.mjRND_REFLECTION] == 0
    env.close()


def test_non_square_size_and_camera_override() -> None:
    cfg = EnvConfig(id="Hopper-v5", frame_height=48, frame_width=80)
    with PairedEnv(cfg, seed=0) as env:
        _, frame = env.reset()
        assert frame.shape == (48, 80, 3) == env.frame_shape
        assert env.stack().shape == (3, 48, 80, 3)
        assert env.renderer is not None and env.renderer.camera == camera_preset("Hopper-v5", env.model)
    far_cfg = dataclasses.replace(cfg, camera=CameraConfig(distance=8.0, elevation=-60.0))
    with PairedEnv(far_cfg, seed=0) as far:
        _, far_frame = far.reset()
        assert far.renderer is not None
        assert (far.renderer.camera.distance, far.renderer.camera.elevation) == (8.0, -60.0)
        assert far.renderer.camera.mode == "track"  # the rest of the preset is kept
    assert np.abs(far_frame.astype(int) - frame).mean() > 5.0


def test_frames_larger_than_the_model_offscreen_buffer() -> None:
    env, model, data = _model_and_data("InvertedPendulum-v5")
    assert (model.vis.global_.offwidth, model.vis.global_.offheight) == (640, 480)
    with FastRenderer(model, 500, 700, camera_preset("InvertedPendulum-v5", model)) as renderer:
        frame = renderer.render(data)
    assert frame.shape == (500, 700, 3) and _is_real_frame(frame)
    assert model.vis.global_.offwidth >= 700 and model.vis.global_.offheight >= 500
    env.close()


def test_render_after_close_raises() -> None:
    env, model, data = _model_and_data("InvertedPendulum-v5")
    renderer = FastRenderer(model, 32, 32, camera_preset("InvertedPendulum-v5", model))
    renderer.close()
    renderer.close()  # idempotent
    assert renderer.closed
    with pytest.raises(RuntimeError, match="closed"):
        renderer.render(data)
    env.close()


# ----------------------------------------------------------------------------------------------
# Several renderers in one process


def _two_states(env_id: str) -> tuple[PairedEnv, PairedEnv]:
    a, b = PairedEnv(EnvConfig(id=env_id), seed=1), PairedEnv(EnvConfig(id=env_id), seed=2)
    a.reset()
    b.reset()
    for _ in range(5):
        a.step(a.action_high)
        b.step(b.action_low)
    return a, b


def test_interleaved_renderers_of_one_env_id_keep_their_own_frames() -> None:
    a, b = _two_states("Hopper-v5")
    frame_a1 = a.render()
    frame_b1 = b.render()
    frame_a2 = a.render()
    frame_b2 = b.render()
    assert np.array_equal(frame_a1, frame_a2)
    assert np.array_equal(frame_b1, frame_b2)
    assert np.abs(frame_a1.astype(int) - frame_b1).mean() > 1.0
    assert _is_real_frame(frame_a1) and _is_real_frame(frame_b1)
    a.close()
    b.close()


_FRESH_PROCESS = textwrap.dedent(
    """
    import json, sys
    import numpy as np
    from vgaifoso_core.config import EnvConfig
    from vgaifoso_core.envs import PairedEnv
    env_id, out = sys.argv[1], sys.argv[2]
    with PairedEnv(EnvConfig(id=env_id), seed=3) as env:
        _, first = env.reset()
        frames = [first] + [env.step(0.5 * env.action_high).frame for _ in range(3)]
    np.save(out, np.stack(frames))
    """
)


def _frames_alone(env_id: str, tmp_path) -> np.ndarray:
    out = tmp_path / f"{env_id}.npy"
    subprocess.run([sys.executable, "-c", _FRESH_PROCESS, env_id, str(out)], check=True, timeout=120)
    return np.load(out)


def test_side_by_side_envs_match_their_frames_in_a_fresh_process(tmp_path) -> None:
    """InvertedPendulum and Hopper stepped in lock-step render exactly what each renders alone."""
    alone = {env_id: _frames_alone(env_id, tmp_path) for env_id in ("InvertedPendulum-v5", "Hopper-v5")}
    envs = {env_id: PairedEnv(EnvConfig(id=env_id), seed=3) for env_id in alone}
    together = {env_id: [env.reset()[1]] for env_id, env in envs.items()}
    for _ in range(3):
        for env_id, env in envs.items():
            together[env_id].append(env.step(0.5 * env.action_high).frame)
    for env_id, env in envs.items():
        env.close()
        assert np.array_equal(np.stack(together[env_id]), alone[env_id]), env_id
        assert all(_is_real_frame(f) for f in alone[env_id])


def test_closing_one_renderer_then_making_another() -> None:
    with PairedEnv(EnvConfig(id="Hopper-v5"), seed=4) as first:
        _, reference = first.reset()
    # first is closed; a second renderer on a new env (reusing freed GL names) must still be right.
    with PairedEnv(EnvConfig(id="Hopper-v5"), seed=4) as second:
        _, frame = second.reset()
        assert _is_real_frame(frame)
        assert np.array_equal(frame, reference)


def test_renderer_dropped_without_close_does_not_break_the_next() -> None:
    env, model, data = _model_and_data("Hopper-v5")
    camera = camera_preset("Hopper-v5", model)
    dropped = FastRenderer(model, 64, 64, camera)
    reference = dropped.render(data)
    kept = FastRenderer(model, 64, 64, camera)
    kept.render(data)
    del dropped
    gc.collect()
    frame = kept.render(data)
    assert _is_real_frame(frame) and np.array_equal(frame, reference)
    kept.close()
    env.close()


def test_collected_gymnasium_viewer_does_not_corrupt_our_frames() -> None:
    """A Gymnasium rgb_array env dropped unclosed frees its GL objects in the current context.

    A plain `mujoco.Renderer` leaves its context current after rendering, so that deletes its
    framebuffer and textures (garbage frames, reproduced while writing this); FastRenderer restores
    the previous context after each call, so the stray frees never land in ours.
    """
    env, model, data = _model_and_data("Hopper-v5")
    ours = FastRenderer(model, 64, 64, camera_preset("Hopper-v5", model))
    reference = ours.render(data)
    theirs = gym.make("InvertedPendulum-v5", render_mode="rgb_array", width=64, height=64)
    theirs.reset(seed=0)
    theirs.render()
    ours.render(data)
    del theirs
    gc.collect()
    frame = ours.render(data)
    assert _is_real_frame(frame) and np.array_equal(frame, reference)
    ours.close()
    env.close()


def test_gl_objects_freed_from_outside_raise_instead_of_a_stale_frame() -> None:
    """Simulates the pitfall inside our context: the next render must fail loudly, not repeat a frame."""
    from mujoco import gl_context

    env, model, data = _model_and_data("Hopper-v5")
    ours = FastRenderer(model, 64, 64, camera_preset("Hopper-v5", model))
    ours.render(data)
    foreign_gl = gl_context.GLContext(64, 64)
    with foreign_gl.as_current():
        foreign = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150)  # the same GL names as ours
    with ours._gl.as_current():  # white box: free the foreign objects while our context is current
        foreign.free()
    with pytest.raises(RuntimeError, match="GL objects are gone"):
        ours.render(data)
    ours.close()
    foreign_gl.free()
    env.close()


# ----------------------------------------------------------------------------------------------
# Plane culling: the same bytes as drawing every plane whole


class _PlainRenderer:
    """The renderer as it was before plane culling, from MuJoCo's parts alone: the reference frames.

    Same scene settings as FastRenderer (no shadow, reflection or multisampling), MuJoCo's own plane
    lists untouched; cached demonstrations and results hold frames made this way.
    """

    def __init__(self, model: mujoco.MjModel, camera: CameraConfig, size: int = 64) -> None:
        from mujoco import gl_context

        model.vis.quality.offsamples = 0
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, size)
        model.vis.global_.offheight = max(model.vis.global_.offheight, size)
        self.model, self.size = model, size
        self.cam = mjv_camera(camera, model)
        self.scene = mujoco.MjvScene(model, maxgeom=max(1000, 2 * model.ngeom))
        self.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        self.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        self.option = mujoco.MjvOption()
        self.rect = mujoco.MjrRect(0, 0, size, size)
        self.gl = gl_context.GLContext(size, size)
        with self.gl.as_current():
            self.con = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150)
            mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self.con)

    def render(self, data: mujoco.MjData) -> np.ndarray:
        mujoco.mjv_updateScene(self.model, data, self.option, None, self.cam, mujoco.mjtCatBit.mjCAT_ALL, self.scene)
        pixels = np.zeros((self.size, self.size, 3), dtype=np.uint8)
        with self.gl.as_current():
            mujoco.mjr_render(self.rect, self.scene, self.con)
            mujoco.mjr_readPixels(pixels, None, self.rect, self.con)
        return np.ascontiguousarray(pixels[::-1])

    def close(self) -> None:
        with self.gl.as_current():
            self.con.free()
        self.gl.free()


RANDOM_STEPS = 300


@pytest.mark.parametrize("env_id", ["Hopper-v5", "Swimmer-v5"])
def test_culled_planes_give_byte_identical_frames(env_id: str) -> None:
    """Random actions for a few hundred steps (resets included): every frame equals the plain path's.

    Hopper's and Swimmer's floors are the dense plane grids that culling tiles; a tile wrongly
    dropped, or a vertex that differs in its last bit, changes some pixel of some frame.
    """
    env = gym.make(env_id)
    env.reset(seed=0)
    env.action_space.seed(0)
    model, data = env.unwrapped.model, env.unwrapped.data
    camera = camera_preset(env_id, model)
    plain = _PlainRenderer(model, camera)
    ours = FastRenderer(model, 64, 64, camera)
    uncul = FastRenderer(model, 64, 64, camera, cull_planes=False)
    assert ours._planes, "the floor should have been tiled"
    differing = []
    shown = []
    for t in range(RANDOM_STEPS):
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        reference = plain.render(data)
        frame = ours.render(data)
        if not np.array_equal(frame, reference):
            differing.append(t)
        if t % 50 == 0:
            assert np.array_equal(uncul.render(data), reference)
        shown.append(min(len(tiles.shown) for tiles in ours._planes.values()))  # type: ignore[arg-type]
        if terminated or truncated:
            env.reset()
    assert not differing, f"{len(differing)} of {RANDOM_STEPS} frames differ, first at step {differing[0]}"
    assert _is_real_frame(frame)
    # The test is only worth something if culling really dropped tiles.
    assert max(shown) < min(tiles.count for tiles in ours._planes.values())
    for renderer in (plain, ours, uncul):
        renderer.close()
    env.close()


def test_plane_culling_is_off_where_it_would_be_unsafe() -> None:
    """With shadows on, the light's pass sees other tiles than the camera: every tile is drawn."""
    env, model, data = _model_and_data("Hopper-v5")
    ours = FastRenderer(model, 64, 64, camera_preset("Hopper-v5", model))
    ours.render(data)
    (tiles,) = ours._planes.values()
    assert tiles.shown is not None and len(tiles.shown) < tiles.count
    ours._scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 1
    ours.render(data)
    assert tiles.shown is not None and len(tiles.shown) == tiles.count
    ours.close()
    env.close()
