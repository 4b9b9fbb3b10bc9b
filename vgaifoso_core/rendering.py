"""Fast offscreen frames of a MuJoCo model, and the camera each env is filmed from.

Rendering is the platform's bottleneck on CPU (docs/background.md): the default scene spends its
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

What is left after those settings is geometry: MuJoCo draws a finite plane as a display list of
its whole grid (Hopper's floor: 162x162 quads, Swimmer's: 200x200), and llvmpipe shades and clips
every vertex of it each frame although a 64x64 view sees a fraction. `FastRenderer` therefore
rebuilds each such list as tiles of the same quads (same vertices, same order inside a tile) and,
before each frame, points MuJoCo's list at the tiles that can meet the camera's view pyramid
(widened by a margin). A tile that cannot be seen adds no fragment, so the frame is byte-identical
to drawing the whole grid (tests/test_rendering.py checks it against the plain path).

The camera is a `CameraConfig` resolved by `camera_preset` (one preset per paper env, that keeps
the robot in view and large at 64x64) and merged with the user's fields by `merge_camera`.
"""

from __future__ import annotations

import dataclasses
import inspect
import math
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
    # The pole is about 15 px long at 64x64; the cart's rail stays in view (docs/background.md).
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


_MAX_PLANE_GRID = 200
"""MuJoCo's mjMAXPLANEGRID: the most grid divisions it draws along one side of a plane."""

_TILE_CELLS = 12
"""Grid cells per tile side: fewer, larger tiles cost fewer draws but cull less."""

_VIEW_MARGIN = 0.25
"""How far (a fraction of the view's width and height, each side) a tile may lie outside the view
and still be drawn: culling only has to be conservative, never tight."""


def _plane_grid_lines(half_size: float, spacing: float) -> np.ndarray:
    """Grid line positions along one side of a finite plane, as MuJoCo lays out its plane list.

    An even number of cells of twice the (capped) spacing, centred, with a thin padding cell at
    each end. The arithmetic is kept in the order MuJoCo's renderer does it, in float64, so that
    the vertices (rounded to float32 by GL) are the same bits as in MuJoCo's own list.
    """
    step = max(spacing, half_size / (_MAX_PLANE_GRID - 2))
    n = int(math.floor(half_size / max(1e-15, step)))
    n -= n % 2
    pad = half_size - n * step
    n += 2
    lines = np.empty(n + 1, dtype=np.float64)
    lines[0] = -half_size
    inner = np.arange(0, n - 1, dtype=np.float64)  # cell x >= 1 starts at -size + pad + (x-1) * 2 step
    lines[1:n] = -half_size + pad + inner * step * 2
    last_left = lines[n - 1]
    lines[n] = max(last_left, last_left + pad)
    return lines


class _PlaneTiles:
    """One finite plane's grid as display lists of tiles, and the culling of them to a view."""

    def __init__(self, plane_list: int, size: np.ndarray) -> None:
        from OpenGL import GL

        self.plane_list = plane_list
        sx, sy, spacing = (float(v) for v in size)
        gx, gy = _plane_grid_lines(sx, spacing), _plane_grid_lines(sy, spacing)
        u = (gx + sx) / (2.0 * sx)
        v = 1.0 - (gy + sy) / (2.0 * sy)
        nx, ny = len(gx) - 1, len(gy) - 1
        xcuts = list(range(0, nx, _TILE_CELLS)) + [nx]
        ycuts = list(range(0, ny, _TILE_CELLS)) + [ny]
        count = (len(xcuts) - 1) * (len(ycuts) - 1)
        self.base = int(GL.glGenLists(count))
        if not self.base:
            raise RuntimeError("glGenLists failed: no display list names left for the plane tiles")
        self.count = count
        self.ids = self.base + np.arange(count, dtype=np.uint32)
        corners = []
        tile = 0
        # Tiles in MuJoCo's cell order (x outer, y inner), each cell's corners in its order.
        for x0, x1 in zip(xcuts[:-1], xcuts[1:]):
            for y0, y1 in zip(ycuts[:-1], ycuts[1:]):
                xi, yi = np.meshgrid(np.arange(x0, x1), np.arange(y0, y1), indexing="ij")
                xi, yi = xi.ravel(), yi.ravel()
                cx = np.stack([xi, xi + 1, xi + 1, xi], axis=1)
                cy = np.stack([yi, yi, yi + 1, yi + 1], axis=1)
                vertices = np.stack([gx[cx], gy[cy], np.zeros(cx.shape)], axis=-1).reshape(-1, 3)
                texcoords = np.stack([u[cx], v[cy]], axis=-1).reshape(-1, 2)
                self._compile_tile(self.base + tile, vertices, texcoords)
                corners.append([[gx[x0], gy[y0], 0.0], [gx[x1], gy[y0], 0.0], [gx[x1], gy[y1], 0.0], [gx[x0], gy[y1], 0.0]])
                tile += 1
        self.corners = np.asarray(corners, dtype=np.float64).reshape(-1, 3)  # [4 * count, 3], plane frame
        # What MuJoCo's list leaves current after it (its last vertex's texture coordinate).
        self.last_texcoord = (float(u[nx - 1]), float(v[ny]))
        self.shown: np.ndarray | None = None

    @staticmethod
    def _compile_tile(name: int, vertices: np.ndarray, texcoords: np.ndarray) -> None:
        from OpenGL import GL

        GL.glNewList(name, GL.GL_COMPILE)
        GL.glNormal3d(0.0, 0.0, 1.0)
        GL.glEnableClientState(GL.GL_VERTEX_ARRAY)
        GL.glEnableClientState(GL.GL_TEXTURE_COORD_ARRAY)
        GL.glVertexPointer(3, GL.GL_DOUBLE, 0, np.ascontiguousarray(vertices))
        GL.glTexCoordPointer(2, GL.GL_DOUBLE, 0, np.ascontiguousarray(texcoords))
        GL.glDrawArrays(GL.GL_QUADS, 0, len(vertices))
        GL.glDisableClientState(GL.GL_TEXTURE_COORD_ARRAY)
        GL.glDisableClientState(GL.GL_VERTEX_ARRAY)
        GL.glEndList()

    def visible(self, geom: Any, view: tuple[np.ndarray, np.ndarray, np.ndarray] | None) -> np.ndarray:
        """Names of the tiles that may meet the view; all of them when `view` is None.

        view: (eye position, world-to-eye rotation [3, 3] as columns right/up/forward, the four
        side planes of the widened view pyramid in eye coordinates [3, 4]). A tile is dropped only
        when all its corners lie outside one side plane; the planes pass through the eye, so this
        is exact for points behind the camera too.
        """
        if view is None:
            return self.ids
        eye, to_eye, sides = view
        rotation = np.asarray(geom.mat, dtype=np.float64).reshape(3, 3)
        offset = np.asarray(geom.pos, dtype=np.float64) - eye
        to_sides = to_eye @ sides
        values = self.corners @ (rotation.T @ to_sides) + offset @ to_sides
        outside = (values < 0.0).reshape(self.count, 4, 4).all(axis=1).any(axis=1)
        return self.ids[~outside]

    def show(self, tiles: np.ndarray) -> None:
        """Point MuJoCo's plane list at `tiles` (our context is current); a no-op when unchanged."""
        from OpenGL import GL

        if self.shown is not None and np.array_equal(self.shown, tiles):
            return
        GL.glNewList(self.plane_list, GL.GL_COMPILE)
        if len(tiles):
            GL.glCallLists(len(tiles), GL.GL_UNSIGNED_INT, tiles)
        GL.glNormal3d(0.0, 0.0, 1.0)
        GL.glTexCoord2d(*self.last_texcoord)
        GL.glEndList()
        self.shown = tiles

    def free(self) -> None:
        from OpenGL import GL

        GL.glDeleteLists(self.base, self.count)


def _view_pyramid(scene: mujoco.MjvScene, rect: mujoco.MjrRect) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """The widened view of `scene` for `_PlaneTiles.visible`, or None where culling is unsafe.

    Unsafe: passes that look from elsewhere (shadow maps from the lights, the mirrored reflection
    view), an orthographic camera or a scene transform (not modelled here).
    """
    if (
        scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW]
        or scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION]
        or scene.enabletransform
    ):
        return None
    left_eye, right_eye = scene.camera[0], scene.camera[1]
    if left_eye.orthographic:
        return None
    eye = 0.5 * (np.asarray(left_eye.pos, dtype=np.float64) + np.asarray(right_eye.pos, dtype=np.float64))
    forward = np.asarray(left_eye.forward, dtype=np.float64)
    up = np.asarray(left_eye.up, dtype=np.float64)
    forward = forward / np.linalg.norm(forward)
    up = up - forward * (up @ forward)
    up = up / np.linalg.norm(up)
    right = np.cross(forward, up)
    near = float(left_eye.frustum_near)
    bottom, top = float(left_eye.frustum_bottom), float(left_eye.frustum_top)
    half_width = float(left_eye.frustum_width) or 0.5 * rect.width / rect.height * (top - bottom)
    left = float(left_eye.frustum_center) - half_width
    right_edge = float(left_eye.frustum_center) + half_width
    widen_x, widen_y = _VIEW_MARGIN * (right_edge - left), _VIEW_MARGIN * (top - bottom)
    left, right_edge, bottom, top = left - widen_x, right_edge + widen_x, bottom - widen_y, top + widen_y
    # Rows x, y, depth; columns: the left, right, bottom and top planes (inside >= 0).
    sides = np.array(
        [[near, -near, 0.0, 0.0], [0.0, 0.0, near, -near], [-left, right_edge, -bottom, top]], dtype=np.float64
    )
    return eye, np.stack([right, up, forward], axis=1), sides


class FastRenderer:
    """Renders [H, W, 3] uint8 frames of one model from one camera, with the fast scene.

    Sets `model.vis.quality.offsamples = 0` (no multisampling; read when the GL objects are made)
    and grows the model's offscreen buffer to the frame size: both change the caller's model.
    cull_planes: draw only the tiles of finite planes that may be in view (same frames, less work);
    False draws MuJoCo's own lists untouched.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        height: int = 64,
        width: int = 64,
        camera: CameraConfig | None = None,
        max_geom: int = 1000,
        cull_planes: bool = True,
    ) -> None:
        self._gl: Any = None
        self._con: mujoco.MjrContext | None = None
        self._planes: dict[int, _PlaneTiles] = {}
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
            if cull_planes:
                self._planes = self._tile_planes()

    def _tile_planes(self) -> dict[int, _PlaneTiles]:
        """Tiles for each finite plane, keyed by its plane number (the scene geom's `dataid`).

        Infinite planes (a zero size) keep MuJoCo's list: their grid follows the far clip distance.
        """
        assert self._con is not None
        planes: dict[int, _PlaneTiles] = {}
        number = -1
        for geom in range(self.model.ngeom):
            if self.model.geom_type[geom] != mujoco.mjtGeom.mjGEOM_PLANE:
                continue
            number += 1
            size = np.asarray(self.model.geom_size[geom], dtype=np.float64)
            if size[0] > 0 and size[1] > 0 and number + 1 < self._con.rangePlane:
                planes[number] = _PlaneTiles(self._con.basePlane + number + 1, size)
        return planes

    def _cull_planes(self) -> None:
        """Point each tiled plane's list at its tiles that may be in this frame's view."""
        view = _view_pyramid(self._scene, self._rect)
        plane = int(mujoco.mjtGeom.mjGEOM_PLANE)
        for index in range(self._scene.ngeom):
            geom = self._scene.geoms[index]
            if geom.type == plane and geom.dataid in self._planes:
                tiles = self._planes[geom.dataid]
                tiles.show(tiles.visible(geom, view))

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
            if self._planes:
                self._cull_planes()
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
                for tiles in self._planes.values():
                    tiles.free()
                self._planes = {}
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
