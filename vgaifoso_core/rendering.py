"""Fast offscreen frames of a MuJoCo model, and the camera each env is filmed from.

Rendering is the platform's bottleneck on CPU (DESIGN.md section 3): the default scene spends its
time on a large shadow map, a reflective floor and multisampling, not on pixels. `FastRenderer`
turns those off (about 20x faster than Gymnasium's rendering for Hopper at 64x64) and keeps its
GL state to itself. It is built from the same parts as `mujoco.Renderer` (a GL context, an
`MjrContext`, a scene) rather than on it, because `mujoco.Renderer` leaves its context current
after every call: a Gymnasium viewer collected later then frees its GL objects in our context,
deleting our framebuffer (garbage frames; reproduced in tests/test_rendering.py). So:

- each renderer owns one GL context and makes it current only for the duration of a call,
  restoring what was current before; several renderers in one process never draw with each
  other's context, and stray frees from other code never land in ours;
- every frame is read into a fresh zeroed buffer and the GL error flag is checked, so a renderer
  whose GL objects were lost raises instead of returning a stale or black frame;
- `close()` frees its GL objects inside its own context; call it (or use `with`) rather than
  leave it to the garbage collector.

The camera is a `CameraConfig` resolved by `camera_preset` (one preset per paper env, that keeps
the robot in view and large at 64x64) and merged with the user's fields by `merge_camera`.
"""

from __future__ import annotations

import dataclasses
import inspect
from dataclasses import dataclass
from typing import Any

import vgaifoso_core  # noqa: F401  (sets MUJOCO_GL before mujoco is imported)
import mujoco
import numpy as np
from mujoco import gl_context

from vgaifoso_core.config import CameraConfig

CAMERA_MODES = ("free", "track")
"""`CameraConfig.mode` values: fixed in the world, or following `track_body`."""

NO_BODY = -1
"""`track_body` of a resolved free camera (it follows nothing)."""


@dataclass(frozen=True)
class _Preset:
    """A per-env camera; `body` is a body name so the preset survives model edits and versions."""

    mode: str
    distance: float
    azimuth: float
    elevation: float
    body: str | None = None
    lookat: tuple[float, float, float] | None = None


# Keyed by env name without its version: the body names are the same in v4 and v5.
# Side views (azimuth 90: the camera on -y, +x to the right) of the planar robots; distances fill
# about 2/3 of a 64x64 frame with the body (vertical field of view 45 degrees).
_PRESETS: dict[str, _Preset] = {
    # DESIGN.md section 3: the pole is about 15 px long at 64x64; the cart's rail stays in view.
    "InvertedPendulum": _Preset("free", distance=2.0, azimuth=90.0, elevation=-45.0, lookat=(0.0, 0.0, 0.0)),
    # Free too: the cart position is part of the state, a tracking camera would hide it.
    "InvertedDoublePendulum": _Preset("free", distance=3.0, azimuth=90.0, elevation=-20.0, lookat=(0.0, 0.0, 0.5)),
    # Locomotion: follow the torso's subtree centre of mass (the whole robot's), as Gymnasium's own
    # configs intend (their trackbodyid has no effect on Gymnasium's free camera).
    "Hopper": _Preset("track", distance=3.0, azimuth=90.0, elevation=-20.0, body="torso"),
    "Walker2d": _Preset("track", distance=3.5, azimuth=90.0, elevation=-20.0, body="torso"),
    "HalfCheetah": _Preset("track", distance=3.0, azimuth=90.0, elevation=-20.0, body="torso"),
    # Swims in the xy plane: look straight down on it, +x to the right.
    "Swimmer": _Preset("track", distance=4.5, azimuth=90.0, elevation=-90.0, body="torso"),
}

PAPER_ENV_IDS = (
    "InvertedPendulum-v5",
    "InvertedDoublePendulum-v5",
    "Hopper-v5",
    "HalfCheetah-v5",
    "Walker2d-v5",
    "Swimmer-v5",
)
"""The six environments of the paper, in the MuJoCo v5 versions we use."""


# ----------------------------------------------------------------------------------------------
# Cameras


def camera_preset(env_id: str, model: mujoco.MjModel) -> CameraConfig:
    """The camera an env is filmed from, with every field set.

    The paper envs have presets that keep the robot large at 64x64. Any other env gets Gymnasium's
    own `default_camera_config` for it when it has one (its `trackbodyid` read as "follow this
    body"; with none, the body of the model's own tracking camera is followed), over MuJoCo's
    default free camera for the model.
    """
    name = env_id.split("/")[-1].rsplit("-v", 1)[0]
    preset = _PRESETS.get(name)
    if preset is not None and (preset.body is None or _body_id(model, preset.body) >= 0):
        body = NO_BODY if preset.body is None else _body_id(model, preset.body)
        lookat = preset.lookat if preset.lookat is not None else _body_com(model, body)
        return CameraConfig(
            mode=preset.mode,
            track_body=body,
            distance=preset.distance,
            azimuth=preset.azimuth,
            elevation=preset.elevation,
            lookat=lookat,
        )
    return _from_gymnasium_config(_gymnasium_camera_config(env_id), model)


def merge_camera(preset: CameraConfig, overrides: CameraConfig) -> CameraConfig:
    """`preset` with the user's non-None fields applied; still fully resolved.

    Switching a free preset to "track" without naming a body follows body 1, the model's first
    body (the root of its kinematic tree in every Gymnasium MuJoCo env).
    """
    changes = {f.name: getattr(overrides, f.name) for f in dataclasses.fields(CameraConfig)}
    merged = dataclasses.replace(preset, **{k: v for k, v in changes.items() if v is not None})
    if merged.mode == "track" and (merged.track_body is None or merged.track_body < 0):
        merged = dataclasses.replace(merged, track_body=1)
    if merged.lookat is not None:
        merged = dataclasses.replace(merged, lookat=tuple(float(x) for x in merged.lookat))
    _check_resolved(merged)
    return merged


def mjv_camera(camera: CameraConfig, model: mujoco.MjModel) -> mujoco.MjvCamera:
    """The MuJoCo camera for a resolved `CameraConfig`."""
    _check_resolved(camera)
    cam = mujoco.MjvCamera()
    mujoco.mjv_defaultFreeCamera(model, cam)
    if camera.mode == "track":
        if not 0 <= camera.track_body < model.nbody:
            raise ValueError(f"camera track_body {camera.track_body} is not a body of the model (0..{model.nbody - 1})")
        cam.type = mujoco.mjtCamera.mjCAMERA_TRACKING
        cam.trackbodyid = camera.track_body
    else:
        cam.type = mujoco.mjtCamera.mjCAMERA_FREE
        cam.trackbodyid = -1
    cam.fixedcamid = -1
    cam.distance = camera.distance
    cam.azimuth = camera.azimuth
    cam.elevation = camera.elevation
    cam.lookat[:] = camera.lookat
    return cam


def _check_resolved(camera: CameraConfig) -> None:
    missing = [f.name for f in dataclasses.fields(CameraConfig) if getattr(camera, f.name) is None]
    if missing:
        raise ValueError(f"camera fields {', '.join(missing)} are unset; resolve it with camera_preset/merge_camera")
    if camera.mode not in CAMERA_MODES:
        raise ValueError(f"camera mode must be one of {', '.join(CAMERA_MODES)}, got {camera.mode!r}")


def _body_id(model: mujoco.MjModel, name: str) -> int:
    return int(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name))


def _body_com(model: mujoco.MjModel, body: int) -> tuple[float, float, float]:
    """Centre of mass of a body's subtree at the model's reference pose (a tracking camera's start)."""
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    mujoco.mj_comPos(model, data)
    return tuple(float(x) for x in data.subtree_com[max(body, 0)])  # type: ignore[return-value]


def _tracking_camera_body(model: mujoco.MjModel) -> int:
    """The body followed by the model's first tracking camera (Gymnasium's v4 "track"), else NO_BODY.

    Gymnasium's free camera stays put unless its config names a body, so a walking robot leaves the
    frame; following the body the model's own tracking camera follows keeps it in view.
    """
    tracking = {int(mujoco.mjtCamLight.mjCAMLIGHT_TRACK), int(mujoco.mjtCamLight.mjCAMLIGHT_TRACKCOM)}
    for cam in range(model.ncam):
        if int(model.cam_mode[cam]) in tracking and model.cam_bodyid[cam] > 0:
            return int(model.cam_bodyid[cam])
    return NO_BODY


def _gymnasium_camera_config(env_id: str) -> dict[str, Any] | None:
    """The `default_camera_config` Gymnasium would pass to the env, or None when it has none."""
    import gymnasium

    spec = gymnasium.envs.registry.get(env_id)
    if spec is None:
        return None
    if "default_camera_config" in spec.kwargs:
        return spec.kwargs["default_camera_config"]
    if not isinstance(spec.entry_point, str):
        creator = spec.entry_point
    else:
        try:
            creator = gymnasium.envs.registration.load_env_creator(spec.entry_point)
        except Exception:  # an entry point that cannot load has no camera to offer
            return None
    try:
        param = inspect.signature(creator).parameters.get("default_camera_config")
    except (TypeError, ValueError):
        return None
    if param is None or param.default is inspect.Parameter.empty:
        return None
    return param.default


def _from_gymnasium_config(config: dict[str, Any] | None, model: mujoco.MjModel) -> CameraConfig:
    """Resolve Gymnasium's camera dict over MuJoCo's default free camera."""
    cam = mujoco.MjvCamera()
    mujoco.mjv_defaultFreeCamera(model, cam)
    config = config or {}
    body = int(config.get("trackbodyid", _tracking_camera_body(model)))
    track = 0 < body < model.nbody
    if "lookat" in config:
        lookat = tuple(float(x) for x in np.asarray(config["lookat"], dtype=np.float64))
    elif track:
        lookat = _body_com(model, body)
    else:
        lookat = tuple(float(x) for x in cam.lookat)
    return CameraConfig(
        mode="track" if track else "free",
        track_body=body if track else NO_BODY,
        distance=float(config.get("distance", cam.distance)),
        azimuth=float(config.get("azimuth", cam.azimuth)),
        elevation=float(config.get("elevation", cam.elevation)),
        lookat=lookat,  # type: ignore[arg-type]
    )


# ----------------------------------------------------------------------------------------------
# The renderer

_GLContext = getattr(gl_context, "GLContext", None)


def _owned_context_class() -> type | None:
    """The backend's GLContext without its own finalizer: only `FastRenderer.close` frees it.

    Should the garbage collector finalize the context before the renderer (objects in a cycle),
    the GL objects would be freed with no context of ours current, i.e. in someone else's.
    """
    if not isinstance(_GLContext, type):
        return None
    return type("_OwnedGLContext", (_GLContext,), {"__del__": lambda self: None})


_OwnedGLContext = _owned_context_class()


def _gl_error() -> int:
    """The current context's pending OpenGL error (0 if none); MuJoCo's calls do not report theirs."""
    from OpenGL import GL  # PyOpenGL: a dependency of MuJoCo's EGL and OSMesa backends

    return int(GL.glGetError())


class FastRenderer:
    """Renders [H, W, 3] uint8 frames of one model from one camera, with the fast scene.

    Sets `model.vis.quality.offsamples = 0` (no multisampling; read when the GL objects are made)
    and grows the model's offscreen buffer to the frame size: both change the caller's model.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        height: int = 64,
        width: int = 64,
        camera: CameraConfig | None = None,
        max_geom: int = 1000,
    ) -> None:
        self._gl: Any = None
        self._con: mujoco.MjrContext | None = None
        if height < 1 or width < 1:
            raise ValueError(f"frame size must be positive, got {height}x{width}")
        self.model = model
        self.height = int(height)
        self.width = int(width)
        if camera is None:
            camera = _from_gymnasium_config(None, model)
        self.camera = camera
        self._cam = mjv_camera(camera, model)

        model.vis.quality.offsamples = 0
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, self.width)
        model.vis.global_.offheight = max(model.vis.global_.offheight, self.height)

        self._scene = mujoco.MjvScene(model, maxgeom=max(max_geom, 2 * model.ngeom))
        self._scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        self._scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        self._option = mujoco.MjvOption()
        self._rect = mujoco.MjrRect(0, 0, self.width, self.height)

        if _OwnedGLContext is None:
            raise RuntimeError("MuJoCo has no GL backend here; set MUJOCO_GL=egl (or osmesa) before importing mujoco")
        self._gl = _OwnedGLContext(self.width, self.height)
        with self._gl.as_current():
            self._con = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150)
            mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._con)

    @property
    def frame_shape(self) -> tuple[int, int, int]:
        return (self.height, self.width, 3)

    @property
    def closed(self) -> bool:
        return self._con is None

    def render(self, data: mujoco.MjData) -> np.ndarray:
        """A new [H, W, 3] uint8 frame of `data` (the caller may keep it)."""
        if self._con is None:
            raise RuntimeError("render called on a closed FastRenderer")
        mujoco.mjv_updateScene(
            self.model, data, self._option, None, self._cam, mujoco.mjtCatBit.mjCAT_ALL, self._scene
        )
        # A zeroed buffer each call: a failed read must not return the previous frame.
        pixels = np.zeros((self.height, self.width, 3), dtype=np.uint8)
        with self._gl.as_current():
            mujoco.mjr_render(self._rect, self._scene, self._con)
            mujoco.mjr_readPixels(pixels, None, self._rect, self._con)
            error = _gl_error()
        if error:
            raise RuntimeError(
                f"OpenGL error 0x{error:x} while rendering: this renderer's GL objects are gone (freed from "
                "another context?); make a new FastRenderer"
            )
        # OpenGL's rows run bottom-up.
        return np.ascontiguousarray(pixels[::-1])

    def close(self) -> None:
        """Free the GL objects in our own context, then the context; safe to call twice."""
        if self._con is not None:
            with self._gl.as_current():
                self._con.free()
            self._con = None
        if self._gl is not None:
            self._gl.free()
            self._gl = None

    def __enter__(self) -> FastRenderer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        # A last resort: freeing inside our own context is safe even from the garbage collector.
        try:
            self.close()
        except Exception:
            pass
