"""The demonstration file format: video only, with the expert's true states kept apart.

A VGAIfO-SO user has only videos of the expert. The demo video file `<stem>.npz` therefore holds the
frames (uint8) and a JSON metadata record, and nothing else: a file with states or actions inside is
refused, so privileged data can never reach an imitator through it by accident.

The expert's true proprioceptive states, which only the GAIfO baseline (a privileged upper reference)
and the observer analysis may use, live in a separate file `<stem>.expert-states.npz` beside it. Its
reader must name why it reads them (`StatesPurpose`), which makes every such use grep-able.

Both files are plain npz archives read with `allow_pickle=False`; metadata is JSON stored as a uint8
byte array, so no object array (pickle) is ever written or read. Writes are atomic (a temporary file
in the same folder, then a rename), and every load problem is a `DemoError` whose one-line message
names the file, the problem and the fix.
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import hashlib
import json
import math
import os
import secrets
import zipfile
import zlib
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vgaifoso_core.config import CameraConfig, EnvConfig
from vgaifoso_core.frames import gather_channels, stack_indices
from vgaifoso_core.inputs import is_pickle_stream

DEMO_SCHEMA_VERSION = 1
"""Version of both file layouts; bumped whenever a reader of the old layout would misread the new."""

VIDEO_KIND = "vgaifoso.demo-video"
STATES_KIND = "vgaifoso.expert-states"
STATES_SUFFIX = ".expert-states.npz"
NO_SEED = -1
"""`DemoVideo.seeds` entry of an episode with no reset seed (a video import, a dataset episode set to its state)."""
RECORD_COMMAND = "vgaifoso demos record"
"""The command that records demos, quoted in the fixes that error messages suggest."""

VIDEO_KEYS = frozenset({"meta", "frames"})
"""The only arrays a demo video file may hold."""
STATES_KEYS = frozenset({"meta", "states"})
PRIVILEGED_KEYS = frozenset({"states", "actions", "obs", "observations", "rewards", "qpos", "qvel"})
"""Arrays whose presence in a video file means it is not video-only (named in the refusal)."""


class DemoError(ValueError):
    """A demo file that cannot be used; the one-line message names the file, the problem and the fix."""


class StatesPurpose(enum.Enum):
    """Why privileged expert states are read; every reader must declare one."""

    # The GAIfO baseline's discriminator runs on the expert's true states (an upper reference).
    GAIFO_PRIVILEGED = "gaifo-privileged"
    # The paper's state-observer analysis: observer error against the expert's held-out true states.
    OBSERVER_ANALYSIS = "observer-analysis"


def camera_to_dict(camera: CameraConfig) -> dict[str, Any]:
    """The camera fields as a JSON-ready dict (tuples as lists), as stored in the demo metadata."""
    return _json_roundtrip(dataclasses.asdict(camera))


def _json_roundtrip(value: Any) -> Any:
    return json.loads(json.dumps(value, allow_nan=False))


def _sha256(array: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(array).data).hexdigest()


def frames_sha256(video: DemoVideo) -> str:
    """sha256 of the video's frames: a run keeps it of the demos it trains on, so that a resume on
    another recording (a cache recorded again elsewhere, a file replaced) is refused, not trained on."""
    return _sha256(video.frames)


def _episode_sha256(video: DemoVideo) -> list[str]:
    """sha256 of each episode's frames: identifies a recording, and any prefix of it (`first(n)`)."""
    ends = video.episode_starts + np.asarray(video.episode_lengths, dtype=np.int64)
    return [_sha256(video.frames[a:b]) for a, b in zip(video.episode_starts, ends)]


def _episode_starts(lengths: Sequence[int]) -> np.ndarray:
    starts = np.zeros(len(lengths), dtype=np.int64)
    if len(lengths) > 1:
        np.cumsum(np.asarray(lengths[:-1], dtype=np.int64), out=starts[1:])
    return starts


def _readonly(array: np.ndarray) -> np.ndarray:
    array.flags.writeable = False
    return array


def _lengths_problem(lengths: Sequence[int], n: int, what: str) -> str | None:
    if not lengths:
        return "no episodes"
    if min(lengths) < 2:
        return f"an episode of {min(lengths)} {what} (each needs at least 2: one transition)"
    if sum(lengths) != n:
        return f"episode lengths sum to {sum(lengths)} but there are {n} {what}"
    return None


def _video_problem(v: DemoVideo) -> str | None:
    """The first inconsistency of a video's fields, or None; shared by the constructor and the loader."""
    f = v.frames
    if not isinstance(v.env_id, str) or not v.env_id:
        return "no env id"
    if not isinstance(f, np.ndarray) or f.dtype != np.uint8:
        return f"frames of type {getattr(f, 'dtype', type(f).__name__)}, not uint8"
    if f.ndim != 4 or f.shape[3] != 3:
        return f"frames of shape {list(f.shape)}, not [N, H, W, 3]"
    if f.shape[1:3] != (v.frame_height, v.frame_width):
        return (f"frames are {f.shape[1]}x{f.shape[2]} but the metadata says "
                f"{v.frame_height}x{v.frame_width}")
    if v.frame_stack < 1:
        return f"frame stack {v.frame_stack} is below 1"
    if not len(v.seeds) == len(v.returns) == len(v.episode_lengths):
        return (f"{len(v.seeds)} seeds, {len(v.returns)} returns and {len(v.episode_lengths)} "
                "episode lengths (one of each per episode)")
    if not all(math.isfinite(r) for r in v.returns):
        return "a non-finite episode return"
    return _lengths_problem(v.episode_lengths, f.shape[0], "frames")


@dataclass(frozen=True, eq=False)
class DemoVideo:
    """Video-only demonstrations: frames of every episode, concatenated, and what describes them.

    `episode_lengths` count FRAMES (env steps + 1): the frame of the final state is kept, so the
    last transition of an episode is observable. Construction validates the fields (DemoError).
    """

    env_id: str
    frame_height: int
    frame_width: int
    frame_stack: int
    # The resolved camera fields (JSON-ready; tuples become lists).
    camera: dict[str, Any]
    seeds: tuple[int, ...]
    returns: tuple[float, ...]
    episode_lengths: tuple[int, ...]
    # uint8 [N, H, W, 3], all episodes concatenated.
    frames: np.ndarray
    # The file it was loaded from (only for error messages; not compared, not saved).
    source: Path | None = field(default=None, compare=False, repr=False)

    def __post_init__(self) -> None:
        set_ = functools.partial(object.__setattr__, self)
        set_("frame_height", int(self.frame_height))
        set_("frame_width", int(self.frame_width))
        set_("frame_stack", int(self.frame_stack))
        set_("seeds", tuple(int(s) for s in self.seeds))
        set_("returns", tuple(float(r) for r in self.returns))
        set_("episode_lengths", tuple(int(n) for n in self.episode_lengths))
        try:
            set_("camera", _json_roundtrip(dict(self.camera)))
        except (TypeError, ValueError) as exc:
            raise DemoError(f"demo video is inconsistent: camera is not a JSON-ready dict ({exc})") from None
        problem = _video_problem(self)
        if problem:
            raise DemoError(f"demo video is inconsistent: {problem}")

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, DemoVideo):
            return NotImplemented
        return (self._meta_fields() == other._meta_fields()
                and np.array_equal(self.frames, other.frames))

    __hash__ = None  # type: ignore[assignment]  # holds a mutable array

    def _meta_fields(self) -> tuple[Any, ...]:
        return (self.env_id, self.frame_height, self.frame_width, self.frame_stack, self.camera,
                self.seeds, self.returns, self.episode_lengths)

    @property
    def _name(self) -> str:
        return f"demo file {self.source}" if self.source else "demo video"

    @property
    def num_episodes(self) -> int:
        return len(self.episode_lengths)

    @property
    def num_frames(self) -> int:
        return int(self.frames.shape[0])

    @functools.cached_property
    def episode_starts(self) -> np.ndarray:
        """int64 [num_episodes]: index of each episode's first frame (read-only)."""
        return _readonly(_episode_starts(self.episode_lengths))

    @functools.cached_property
    def frame_episode_start(self) -> np.ndarray:
        """int64 [N]: index of the first frame of each frame's episode (read-only)."""
        return _readonly(np.repeat(self.episode_starts, self.episode_lengths))

    @property
    def mean_return(self) -> float:
        """R_demonstrator of the normalized return: the mean true return of these episodes."""
        return float(np.mean(self.returns))

    def time_index(self) -> np.ndarray:
        """int64 [N]: step index of each frame within its episode (0 at an episode's first frame)."""
        return np.arange(self.num_frames, dtype=np.int64) - self.frame_episode_start

    def transitions(self) -> tuple[np.ndarray, np.ndarray]:
        """Global frame indices (t, t+1) of every transition within an episode; never across two.

        There are N - num_episodes of them: the last frame of an episode starts none.
        """
        keep = np.ones(self.num_frames, dtype=bool)
        keep[self.episode_starts + np.asarray(self.episode_lengths, dtype=np.int64) - 1] = False
        t = np.flatnonzero(keep).astype(np.int64)
        return t, t + 1

    def stacks(self, indices: np.ndarray | Sequence[int]) -> np.ndarray:
        """uint8 [B, k, H, W, 3]: the stacks O_t ending at the frames `indices`, oldest frame first.

        At an episode's start the first frame is repeated; a stack never reaches into the episode before.
        """
        return self.frames[self._stack_gather(indices, self.frame_stack)]

    def channel_stacks(self, indices: np.ndarray | Sequence[int], stack: int | None = None) -> np.ndarray:
        """The stacks of `stacks` (or of `stack` frames) as CNN input, [B, H, W, k*3] (`gather_channels`)."""
        return gather_channels(self.frames, self._stack_gather(indices, self.frame_stack if stack is None else stack))

    def _stack_gather(self, indices: np.ndarray | Sequence[int], stack: int) -> np.ndarray:
        """[B, stack] frame indices of the stacks ending at `indices`, checked to lie in the video."""
        idx = np.asarray(indices, dtype=np.int64).reshape(-1)
        if idx.size and (idx.min() < 0 or idx.max() >= self.num_frames):
            raise IndexError(f"frame indices [{idx.min()}, {idx.max()}] outside [0, {self.num_frames - 1}]")
        return stack_indices(idx, self.frame_episode_start[idx], stack)

    def first(self, n: int) -> DemoVideo:
        """The first n episodes (the paper's 1/5/10/20-demonstration settings)."""
        _check_first(n, self.num_episodes, self._name, self.env_id)
        end = int(sum(self.episode_lengths[:n]))
        return dataclasses.replace(
            self, seeds=self.seeds[:n], returns=self.returns[:n],
            episode_lengths=self.episode_lengths[:n], frames=self.frames[:end],
        )


def _check_first(n: int, held: int, name: str, env_id: str) -> None:
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise DemoError(f"{name}: asked for {n!r} demonstration trajectories; ask for at least 1")
    if n > held:
        raise DemoError(
            f"{name} holds {held} demonstration trajectories but {n} were asked for: set num_demos "
            f"to at most {held} or record {n} with `{RECORD_COMMAND} --env {env_id} --episodes {n} ...`"
        )


@dataclass(frozen=True, eq=False)
class ExpertStates:
    """PRIVILEGED: the expert's true proprioceptive states, aligned frame-for-frame with a DemoVideo.

    Only the GAIfO baseline and the observer analysis may use these (see `load_expert_states`).
    """

    env_id: str
    # Per episode, equal to the video's (states per episode = frames per episode).
    episode_lengths: tuple[int, ...]
    # float64 [N, state_dim].
    states: np.ndarray
    source: Path | None = field(default=None, compare=False, repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "episode_lengths", tuple(int(n) for n in self.episode_lengths))
        problem = _states_problem(self)
        if problem:
            raise DemoError(f"expert states are inconsistent: {problem}")

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, ExpertStates):
            return NotImplemented
        return (self.env_id == other.env_id and self.episode_lengths == other.episode_lengths
                and self.states.shape == other.states.shape
                and np.array_equal(self.states, other.states))

    __hash__ = None  # type: ignore[assignment]

    @property
    def num_episodes(self) -> int:
        return len(self.episode_lengths)

    @property
    def state_dim(self) -> int:
        return int(self.states.shape[1])

    def first(self, n: int) -> ExpertStates:
        """The first n episodes, matching `DemoVideo.first(n)`."""
        name = f"expert-states file {self.source}" if self.source else "expert states"
        _check_first(n, self.num_episodes, name, self.env_id)
        end = int(sum(self.episode_lengths[:n]))
        return dataclasses.replace(self, episode_lengths=self.episode_lengths[:n],
                                   states=self.states[:end])


def _states_problem(s: ExpertStates) -> str | None:
    x = s.states
    if not isinstance(s.env_id, str) or not s.env_id:
        return "no env id"
    if not isinstance(x, np.ndarray) or x.dtype != np.float64 or x.ndim != 2:
        return (f"states of type {getattr(x, 'dtype', type(x).__name__)} and shape "
                f"{list(getattr(x, 'shape', []))}, not float64 [N, state_dim]")
    if not np.all(np.isfinite(x)):
        return "non-finite state values"
    return _lengths_problem(s.episode_lengths, x.shape[0], "states")


# ----------------------------------------------------------------------------------------------
# Paths and writing


def states_path_for(video_path: str | Path) -> Path:
    """`<stem>.expert-states.npz` beside the video file `<stem>.npz`."""
    video_path = Path(video_path)
    if video_path.name.endswith(STATES_SUFFIX):
        return video_path
    stem = video_path.name[:-4] if video_path.suffix == ".npz" else video_path.name
    return video_path.with_name(stem + STATES_SUFFIX)


def _meta_array(meta: dict[str, Any]) -> np.ndarray:
    data = json.dumps(meta, sort_keys=True, allow_nan=False).encode("utf-8")
    return np.frombuffer(data, dtype=np.uint8).copy()


def _write_atomic(path: Path, arrays: dict[str, np.ndarray], overwrite: bool) -> None:
    """Write an npz to `path` via a temporary file in the same folder, so no half file ever appears.

    Without `overwrite`, the file is put in place with a hard link, which fails if `path` exists
    (no window between the check and the write); where links are unsupported, check then rename.
    """
    tmp = path.with_name(f".{path.name}.{secrets.token_hex(6)}.tmp")
    # os.open applies the umask, so the file gets the usual permissions (mkstemp would give 0600).
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    try:
        with os.fdopen(fd, "wb") as fh:
            np.savez_compressed(fh, **arrays)  # type: ignore[arg-type]
            fh.flush()
            os.fsync(fh.fileno())
        if overwrite:
            os.replace(tmp, path)
        else:
            try:
                os.link(tmp, path)
            except FileExistsError:
                raise _exists_error(path) from None
            except OSError:  # no hard links on this filesystem
                if path.exists():
                    raise _exists_error(path) from None
                os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def _exists_error(path: Path) -> DemoError:
    return DemoError(f"demo file {path} already exists: choose another path, or pass --overwrite (overwrite=True) "
                     "to replace it")


def check_demos_target(path: str | Path, overwrite: bool, with_states: bool, env_id: str = "ENV") -> Path:
    """Whether a recording may be saved at `path` (a .npz video path; its states file beside it when
    `with_states`): callers check before they render, save_demos again before it writes."""
    path = Path(path)
    if path.suffix != ".npz" or path.name.endswith(STATES_SUFFIX):
        raise DemoError(f"demo file {path}: a demo video path must end in .npz and not in "
                        f"{STATES_SUFFIX}: choose a path like demos/{env_id}.npz")
    targets = [path] + ([states_path_for(path)] if with_states else [])
    for target in targets:
        if target.is_dir():
            raise DemoError(f"demo file {target} is a folder: choose a file path like demos/{env_id}.npz")
        if not overwrite and target.exists():
            raise _exists_error(target)
    return path


def save_demos(path: str | Path, video: DemoVideo, states: ExpertStates | None = None, *,
               overwrite: bool = False) -> Path:
    """Write the video file at `path` (`.npz`) and, when given, the expert states beside it.

    The states file records a checksum of each episode's frames, so it is only ever accepted with
    the recording it was made with (or that recording's first episodes). Returns the video path.
    """
    path = check_demos_target(path, overwrite, with_states=states is not None, env_id=video.env_id)
    frames_sha = _sha256(video.frames)
    if states is not None:
        mismatch = _states_vs_video(states, video)
        if mismatch:
            raise DemoError(f"expert states do not match the video to save at {path}: {mismatch}")
    path.parent.mkdir(parents=True, exist_ok=True)
    meta = {
        "kind": VIDEO_KIND,
        "schema_version": DEMO_SCHEMA_VERSION,
        "env_id": video.env_id,
        "frame_height": video.frame_height,
        "frame_width": video.frame_width,
        "frame_stack": video.frame_stack,
        "camera": video.camera,
        "seeds": list(video.seeds),
        "returns": list(video.returns),
        "episode_lengths": list(video.episode_lengths),
        "frames_sha256": frames_sha,
    }
    if states is not None:
        # States first: a crash between the two renames leaves a new states file whose
        # video checksums the old video does not have, which the loader refuses.
        states_meta = {
            "kind": STATES_KIND,
            "schema_version": DEMO_SCHEMA_VERSION,
            "env_id": states.env_id,
            "episode_lengths": list(states.episode_lengths),
            "state_dim": states.state_dim,
            "video_episode_sha256": _episode_sha256(video),
            "states_sha256": _sha256(states.states),
        }
        _write_atomic(states_path_for(path), {"meta": _meta_array(states_meta),
                                   "states": np.ascontiguousarray(states.states)}, overwrite)
    _write_atomic(path, {"meta": _meta_array(meta), "frames": np.ascontiguousarray(video.frames)},
                  overwrite)
    return path


def _states_vs_video(states: ExpertStates, video: DemoVideo) -> str | None:
    if states.env_id != video.env_id:
        return f"states are of {states.env_id}, the video of {video.env_id}"
    if states.episode_lengths != video.episode_lengths:
        return (f"episode lengths differ (states {_brief(states.episode_lengths)}, video "
                f"{_brief(video.episode_lengths)})")
    return None


def _brief(values: Sequence[int]) -> str:
    items = ", ".join(str(v) for v in values[:5])
    return f"[{items}{', ...' if len(values) > 5 else ''}] ({len(values)} episodes)"


# ----------------------------------------------------------------------------------------------
# Reading


def _record_fix(env_id: str | None = None) -> str:
    env = f" --env {env_id}" if env_id else ""
    return f"record the demos again with `{RECORD_COMMAND}{env} ...`"


def _read_npz(path: Path, label: str) -> dict[str, np.ndarray]:
    """Every array of an npz file, pickle refused; any unreadable file is a DemoError."""
    if not path.exists():
        raise DemoError(f"{label} {path} does not exist: check the path or {_record_fix()}")
    if not path.is_file():
        raise DemoError(f"{label} {path} is not a file: pass the path of the .npz file")
    corrupt = f"{label} {path} is corrupt or truncated"
    try:
        try:
            loaded = np.load(path, allow_pickle=False)
        except ValueError:
            if not is_pickle_stream(path):  # numpy calls any file that is no npy or zip "pickled data"
                raise
            raise DemoError(f"{label} {path} holds pickled objects (a pickle stream, not an npz archive), which "
                            f"could run code when loaded, so it was refused and nothing in it ran: "
                            f"{_record_fix()}") from None
        if not isinstance(loaded, np.lib.npyio.NpzFile):
            raise DemoError(f"{corrupt} (not an npz archive): restore it from a copy or {_record_fix()}")
        with loaded as npz:
            out: dict[str, np.ndarray] = {}
            for key in npz.files:
                try:
                    value = npz[key]
                except ValueError as exc:
                    if "pickle" not in str(exc):
                        raise
                    raise DemoError(f"{label} {path} holds pickled objects (an object array '{key}'), which "
                                    f"could run code when loaded, so it was refused and nothing in it ran: "
                                    f"{_record_fix()}") from None
                if not isinstance(value, np.ndarray):
                    raise DemoError(f"{label} {path} holds a member '{key}' that is not an array: "
                                    f"{_record_fix()}")
                out[key] = value
            return out
    except DemoError:
        raise
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error, KeyError,
            UnicodeDecodeError, NotImplementedError) as exc:
        raise DemoError(f"{corrupt} ({type(exc).__name__}): restore it from a copy or "
                        f"{_record_fix()}") from None


def _read_meta(arrays: dict[str, np.ndarray], path: Path, label: str, kind: str) -> dict[str, Any]:
    raw = arrays["meta"]
    if raw.dtype != np.uint8 or raw.ndim != 1:
        raise DemoError(f"{label} {path} has metadata that is not a JSON byte array: {_record_fix()}")
    try:
        meta = json.loads(raw.tobytes().decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError):
        raise DemoError(f"{label} {path} has metadata that is not valid JSON: {_record_fix()}") from None
    if not isinstance(meta, dict):
        raise DemoError(f"{label} {path} has metadata that is not a JSON object: {_record_fix()}")
    version = meta.get("schema_version")
    if version != DEMO_SCHEMA_VERSION:
        newer = isinstance(version, int) and not isinstance(version, bool) and version > DEMO_SCHEMA_VERSION
        fix = "upgrade vgaifoso" if newer else _record_fix(meta.get("env_id"))
        raise DemoError(f"{label} {path} has schema version {version!r} but this vgaifoso reads "
                        f"version {DEMO_SCHEMA_VERSION}: {fix}")
    if meta.get("kind") != kind:
        raise DemoError(f"{label} {path} is a {meta.get('kind')!r} file, not a {kind!r} file: "
                        "pass the right file")
    return meta


def _field(meta: dict[str, Any], key: str, kind: str, path: Path, label: str) -> Any:
    """A metadata field checked against its JSON type ('int', 'str', 'dict', 'ints', 'floats', 'strs')."""
    value = meta.get(key)

    def is_int(v: Any) -> bool:
        return isinstance(v, int) and not isinstance(v, bool)

    def is_num(v: Any) -> bool:
        return is_int(v) or isinstance(v, float)

    ok = {
        "int": lambda v: is_int(v),
        "str": lambda v: isinstance(v, str),
        "dict": lambda v: isinstance(v, dict),
        "ints": lambda v: isinstance(v, list) and all(is_int(x) for x in v),
        "strs": lambda v: isinstance(v, list) and all(isinstance(x, str) for x in v),
        "floats": lambda v: isinstance(v, list) and all(is_num(x) for x in v),
    }[kind](value)
    if not ok:
        what = "is missing" if key not in meta else f"is not {kind!r}: {value!r:.60}"
        raise DemoError(f"{label} {path} has malformed metadata (field '{key}' {what}): "
                        f"{_record_fix(meta.get('env_id') if isinstance(meta.get('env_id'), str) else None)}")
    return value


def load_demo_video(path: str | Path, expect: EnvConfig | None = None) -> DemoVideo:
    """Read and validate a demo video file; with `expect`, refuse demos recorded for another setup.

    Checks, each a DemoError: the file exists and is a readable npz; it holds exactly the arrays
    'meta' and 'frames' (states or actions inside are refused: video only); the schema version;
    the frames' sha256; dtypes, shapes and per-episode fields agree; and, with `expect`, the env
    id, frame size and frame stack equal the run's.
    """
    path = Path(path)
    label = "demo file"
    if path.name.endswith(STATES_SUFFIX):
        raise DemoError(f"{label} {path} is an expert-states file, not a demo video: pass the video "
                        f"file {path.name[:-len(STATES_SUFFIX)]}.npz beside it")
    arrays = _read_npz(path, label)
    privileged = sorted(set(arrays) & PRIVILEGED_KEYS)
    if privileged:
        raise DemoError(f"{label} {path} holds '{privileged[0]}' but demo videos are video-only "
                        f"(frames, no states or actions); refused: {_record_fix()}, which keeps "
                        f"states in a separate {STATES_SUFFIX} file")
    extra = sorted(set(arrays) - VIDEO_KEYS)
    if extra:
        raise DemoError(f"{label} {path} holds unexpected arrays {extra} (a video file holds only "
                        f"{sorted(VIDEO_KEYS)}): {_record_fix()}")
    missing = sorted(VIDEO_KEYS - set(arrays))
    if missing:
        raise DemoError(f"{label} {path} is missing the arrays {missing}: {_record_fix()}")
    meta = _read_meta(arrays, path, label, VIDEO_KIND)
    env_id = _field(meta, "env_id", "str", path, label)
    frames = arrays["frames"]
    sha = _field(meta, "frames_sha256", "str", path, label)
    if frames.dtype != np.uint8:
        raise DemoError(f"{label} {path} has frames of dtype {frames.dtype}, not uint8: {_record_fix(env_id)}")
    if _sha256(frames) != sha:
        raise DemoError(f"{label} {path} fails its checksum (frames sha256 differs from the metadata): "
                        f"the frames were altered or damaged; restore it from a copy or {_record_fix(env_id)}")
    try:
        video = DemoVideo(
            env_id=env_id,
            frame_height=_field(meta, "frame_height", "int", path, label),
            frame_width=_field(meta, "frame_width", "int", path, label),
            frame_stack=_field(meta, "frame_stack", "int", path, label),
            camera=_field(meta, "camera", "dict", path, label),
            seeds=tuple(_field(meta, "seeds", "ints", path, label)),
            returns=tuple(_field(meta, "returns", "floats", path, label)),
            episode_lengths=tuple(_field(meta, "episode_lengths", "ints", path, label)),
            frames=frames,
            source=path,
        )
    except DemoError as exc:
        if str(exc).startswith(label):
            raise
        problem = str(exc).removeprefix("demo video is inconsistent: ")
        raise DemoError(f"{label} {path} is inconsistent: {problem}: {_record_fix(env_id)}") from None
    if expect is not None:
        _check_expected(video, expect, path)
    return video


def _check_expected(video: DemoVideo, env: EnvConfig, path: Path) -> None:
    """Demos recorded for another env, frame size or stack would train on the wrong pictures."""
    if video.env_id != env.id:
        raise DemoError(f"demo file {path} was recorded for {video.env_id} but this run is on {env.id}: "
                        f"record demos for {env.id} with `{RECORD_COMMAND} --env {env.id} ...`")
    have = (video.frame_height, video.frame_width)
    want = (env.frame_height, env.frame_width)
    if have != want:
        raise DemoError(
            f"demo file {path} has {have[0]}x{have[1]} frames but this run renders {want[0]}x{want[1]} "
            f"(env.frame_height x env.frame_width): set them to {have[0]}x{have[1]} or record demos "
            f"at {want[0]}x{want[1]} with `{RECORD_COMMAND} --env {env.id} ...`"
        )
    if video.frame_stack != env.frame_stack:
        raise DemoError(
            f"demo file {path} was recorded with frame stack {video.frame_stack} but this run uses "
            f"{env.frame_stack} (env.frame_stack): set env.frame_stack = {video.frame_stack} or record "
            f"demos with `{RECORD_COMMAND} --env {env.id} ...`"
        )


def load_expert_states(path_or_video_path: str | Path, video: DemoVideo,
                       purpose: StatesPurpose) -> ExpertStates:
    """PRIVILEGED: read the expert's true states for `video`; only GAIfO and the observer analysis may.

    `purpose` is required so that every reader of privileged data says why (grep for StatesPurpose).
    Accepts the states path or the video path beside it. Refuses a states file of another recording
    (env id, episode lengths or the stored per-episode frame checksums differ from `video`). When
    `video` is the recording's first n episodes (`first(n)`), returns the states of those n.
    """
    if not isinstance(purpose, StatesPurpose):
        raise TypeError(f"purpose must be a StatesPurpose, got {purpose!r}")
    path = states_path_for(path_or_video_path)
    label = "expert-states file"
    arrays = _read_npz(path, label)
    extra = sorted(set(arrays) - STATES_KEYS)
    missing = sorted(STATES_KEYS - set(arrays))
    if extra or missing:
        raise DemoError(f"{label} {path} must hold exactly the arrays {sorted(STATES_KEYS)}, "
                        f"found {sorted(arrays)}: {_record_fix()}")
    meta = _read_meta(arrays, path, label, STATES_KIND)
    env_id = _field(meta, "env_id", "str", path, label)
    states = arrays["states"]
    if states.dtype != np.float64:
        raise DemoError(f"{label} {path} has states of dtype {states.dtype}, not float64: {_record_fix(env_id)}")
    if _sha256(states) != _field(meta, "states_sha256", "str", path, label):
        raise DemoError(f"{label} {path} fails its checksum (states sha256 differs from the metadata): "
                        f"restore it from a copy or {_record_fix(env_id)}")
    try:
        loaded = ExpertStates(env_id=env_id,
                              episode_lengths=tuple(_field(meta, "episode_lengths", "ints", path, label)),
                              states=states, source=path)
    except DemoError as exc:
        if str(exc).startswith(label):
            raise
        problem = str(exc).removeprefix("expert states are inconsistent: ")
        raise DemoError(f"{label} {path} is inconsistent: {problem}: {_record_fix(env_id)}") from None
    if _field(meta, "state_dim", "int", path, label) != loaded.state_dim:
        raise DemoError(f"{label} {path} is inconsistent: metadata state_dim {meta['state_dim']} but "
                        f"states have {loaded.state_dim} columns: {_record_fix(env_id)}")
    video_name = f"demo file {video.source}" if video.source else "the given demo video"
    other = f"belongs to another recording than {video_name}"
    fix = f"use the {STATES_SUFFIX} file written with that video, or {_record_fix(video.env_id)}"
    if env_id != video.env_id:
        raise DemoError(f"{label} {path} {other} (states of {env_id}, video of {video.env_id}): {fix}")
    k = video.num_episodes
    if loaded.episode_lengths[:k] != video.episode_lengths:
        raise DemoError(f"{label} {path} {other} (states episodes {_brief(loaded.episode_lengths)}, "
                        f"video episodes {_brief(video.episode_lengths)}): {fix}")
    stored = _field(meta, "video_episode_sha256", "strs", path, label)
    if len(stored) != loaded.num_episodes:
        raise DemoError(f"{label} {path} has malformed metadata ({len(stored)} video checksums for "
                        f"{loaded.num_episodes} episodes): {_record_fix(env_id)}")
    if stored[:k] != _episode_sha256(video):
        raise DemoError(f"{label} {path} {other} (the video's frame checksums differ): {fix}")
    # A video cut with first(n) gets the states of those same first n episodes.
    return loaded if k == loaded.num_episodes else loaded.first(k)
