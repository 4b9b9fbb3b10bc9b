"""Demonstrations from and to Minari, the offline-RL dataset format.

In: a Minari dataset holds states and actions but no frames. Each episode is rebuilt in MuJoCo (reset
with the episode's seed, or set to its recorded `qpos`/`qvel` where it has no seed, then its actions
replayed), the rebuilt observations are checked against the stored ones, and the episode is filmed
with the run's camera by the same `PairedEnv` that `vgaifoso demos record` films with. An episode
whose rebuilt observations drift from the stored ones would show other motions than the data; it is
refused, with how far it drifted. The demonstrator's return is the sum of the dataset's rewards.

Out: our video-only demos as a Minari dataset whose observations are the frames (stored raw, not
JPEG, so they come back byte for byte). A video has no actions and no per-step rewards; the dataset
holds NaN there and says so in its metadata, so no tool trains on made-up values without being told.

The demo file format itself stays in `demos.py`: this module only builds `DemoVideo`s and reads them.
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vgaifoso_core.config import EnvConfig
from vgaifoso_core.demos import NO_SEED, VIDEO_KIND, DemoError, DemoVideo, ExpertStates, camera_to_dict, frames_sha256

EXPORT_KEY = "vgaifoso"
"""Key of our own record in an exported dataset's metadata (what the frames are, and what is missing)."""

DEFAULT_TOLERANCE = 1e-6
"""Largest |rebuilt - stored| observation value accepted: a replay in the same MuJoCo is exact, one in
another version differs by rounding at first, and real drift grows far past this within steps."""


def _minari() -> Any:
    try:
        import minari
    except ImportError:
        raise DemoError("Minari is not installed: pip install 'minari[hdf5]'") from None
    return minari


def open_dataset(ref: str) -> Any:
    """A local Minari dataset by path (its folder or that folder's `data/`) or by id under
    $MINARI_DATASETS_PATH (default ~/.minari/datasets); never downloads."""
    minari = _minari()
    path = Path(ref)
    for data in (path / "data", path):
        if (data / "metadata.json").is_file():
            try:
                return minari.MinariDataset(data)
            except (ValueError, KeyError, OSError) as exc:
                raise DemoError(f"DATASET {ref}: not a readable Minari dataset ({exc})") from None
    if path.exists():
        raise DemoError(f"DATASET {ref}: a path with no Minari dataset in it (no data/metadata.json)")
    try:
        return minari.load_dataset(ref, download=False)
    except FileNotFoundError:
        from minari.storage.datasets_root_dir import get_dataset_path

        raise DemoError(f"DATASET {ref}: no such local Minari dataset (looked in {get_dataset_path()}; set "
                        "MINARI_DATASETS_PATH or pass the dataset's folder)") from None
    except ValueError as exc:
        raise DemoError(f"DATASET {ref}: {exc}") from None


def dataset_env_id(dataset: Any) -> str | None:
    spec = dataset.env_spec
    return None if spec is None else str(spec.id)


def exported_record(dataset: Any) -> dict[str, Any] | None:
    """Our record in a dataset written by `export_minari`, None for any other dataset."""
    raw = dataset.storage.metadata.get(EXPORT_KEY)
    if raw is None:
        return None
    record = json.loads(raw) if isinstance(raw, str) else raw
    return record if isinstance(record, dict) and record.get("kind") == VIDEO_KIND else None


# ----------------------------------------------------------------------------------------------
# In: rebuild, check, film


@dataclass(frozen=True)
class EpisodeCheck:
    """How closely one rebuilt episode follows its stored observations."""

    index: int
    steps: int
    seed: int
    # "seed" (reset with the episode's seed) or "state" (set to its recorded qpos/qvel).
    start: str
    # max |rebuilt - stored| over every observation value of the episode, and the step where it was largest.
    max_drift: float
    worst_step: int

    def __post_init__(self) -> None:
        object.__setattr__(self, "index", int(self.index))  # Minari's ids are numpy integers
        object.__setattr__(self, "steps", int(self.steps))

    def as_dict(self) -> dict[str, Any]:
        return {"episode": self.index, "steps": self.steps, "seed": self.seed, "start": self.start,
                "max_drift": self.max_drift, "worst_step": self.worst_step}


@dataclass(frozen=True)
class Rebuilt:
    """What `rebuild_dataset` made: the demo video, its rebuilt states, and each episode's check."""

    video: DemoVideo
    states: ExpertStates
    checks: tuple[EpisodeCheck, ...]
    dropped: tuple[EpisodeCheck, ...]


def check_dataset_env(dataset: Any, env_cfg: EnvConfig, ref: str) -> None:
    """Refuse a dataset of another env before any episode is read or rendered."""
    have = dataset_env_id(dataset)
    if have is None:
        raise DemoError(f"DATASET {ref} names no env (its env_spec is empty), so it cannot be checked "
                        f"against --env {env_cfg.id}: rebuild it with its env recorded")
    if have != env_cfg.id:
        raise DemoError(f"DATASET {ref} was collected on {have} but --env is {env_cfg.id}: pass --env {have} "
                        "or a dataset of that env")


def _episode_start(env: Any, episode: Any, meta: dict[str, Any]) -> tuple[np.ndarray, np.ndarray, int, str]:
    """Reset `env` as the episode started: with its seed, else to its recorded qpos/qvel."""
    seed = meta.get("seed")
    if seed is not None:
        state, frame = env.reset(seed=int(seed))
        return state, frame, int(seed), "seed"
    infos = episode.infos or {}
    if "qpos" in infos and "qvel" in infos:
        env.reset(seed=0)
        state, frame = env.set_physics_state(np.asarray(infos["qpos"][0]), np.asarray(infos["qvel"][0]))
        return state, frame, NO_SEED, "state"
    raise DemoError(f"DATASET episode {episode.id} has no reset seed and no recorded qpos/qvel in its infos, so it "
                    "cannot be rebuilt: collect the dataset with seeded resets (Minari's default)")


def _rebuild_episode(env: Any, episode: Any, meta: dict[str, Any]) -> tuple[EpisodeCheck, np.ndarray, np.ndarray]:
    """Replay one episode's actions; (its check, rebuilt states [T+1, d], frames [T+1, H, W, 3])."""
    stored = np.asarray(episode.observations, dtype=np.float64)
    actions = np.asarray(episode.actions, dtype=np.float64)
    steps = len(episode)
    if stored.ndim != 2 or stored.shape[0] != steps + 1 or actions.shape[0] != steps:
        raise DemoError(f"episode {episode.id} holds {stored.shape[0]} observations and {actions.shape[0]} actions "
                        f"for {steps} steps (expected {steps + 1} and {steps}): not a flat-Box episode we can rebuild")
    state, frame, seed, start = _episode_start(env, episode, meta)
    states, frames = [state], [frame]
    for t in range(steps):
        step = env.step(actions[t])
        states.append(step.state)
        frames.append(step.frame)
        if step.done and t + 1 < steps:
            check = _check(episode.id, steps, seed, start, np.stack(states), stored)
            raise _Drifted(check, f"the rebuilt episode ended at step {t + 1}, the stored one goes on to {steps}; "
                                  f"its observations drifted by up to {check.max_drift:.3g} (at step "
                                  f"{check.worst_step}) before that")
    rebuilt = np.stack(states)
    return _check(episode.id, steps, seed, start, rebuilt, stored), rebuilt, np.stack(frames)


def _check(index: int, steps: int, seed: int, start: str, rebuilt: np.ndarray, stored: np.ndarray) -> EpisodeCheck:
    """The largest |rebuilt - stored| of the steps rebuilt so far, and where it was."""
    per_step = np.abs(rebuilt - stored[: len(rebuilt)]).max(axis=1)
    worst = int(per_step.argmax())
    return EpisodeCheck(index, steps, seed, start, float(per_step[worst]), worst)


class _Drifted(Exception):
    """An episode that does not follow its data: refused, or left out with --drop-drifting."""

    def __init__(self, check: EpisodeCheck, why: str):
        super().__init__(why)
        self.check = check
        self.why = why


def rebuild_dataset(dataset: Any, env_cfg: EnvConfig, ref: str, tolerance: float = DEFAULT_TOLERANCE,
                    drop_drifting: bool = False, episodes: int | None = None,
                    log: Callable[[str], None] | None = None) -> Rebuilt:
    """Rebuild and film every episode (or the first `episodes`) of a checked dataset of `env_cfg.id`.

    An episode that drifts past `tolerance` is a DemoError naming it and how far, unless
    `drop_drifting` (then it is left out and listed in `Rebuilt.dropped`).
    """
    from vgaifoso_core.envs import PairedEnv

    check_dataset_env(dataset, env_cfg, ref)
    indices = list(dataset.episode_indices[: episodes if episodes is not None else None])
    if not indices:
        raise DemoError(f"DATASET {ref} holds no episodes")
    metas = list(dataset.storage.get_episode_metadata(indices))
    kept: list[tuple[EpisodeCheck, np.ndarray, np.ndarray, float]] = []
    dropped: list[EpisodeCheck] = []
    with PairedEnv(env_cfg, seed=0, render=True, for_evaluation=True) as env:
        obs_shape = (env.state_dim,)
        if tuple(dataset.observation_space.shape or ()) != obs_shape:
            raise DemoError(f"DATASET {ref} has observations of shape {dataset.observation_space.shape}, "
                            f"{env_cfg.id} gives {obs_shape}: not data of this env")
        for episode, meta in zip(dataset.iterate_episodes(indices), metas):
            try:
                check, rebuilt, frames = _rebuild_episode(env, episode, meta)
                if not check.max_drift <= tolerance:
                    raise _Drifted(check, f"its rebuilt observations drift from the stored ones by up to "
                                          f"{check.max_drift:.3g} (at step {check.worst_step}), past --tolerance "
                                          f"{tolerance:g}")
            except _Drifted as drift:
                message = (f"DATASET {ref}: episode {episode.id} refused: {drift.why}; the data was not made by "
                           "this simulator and env version")
                if not drop_drifting:
                    raise DemoError(message + " (--drop-drifting leaves such episodes out)") from None
                dropped.append(drift.check)
                if log:
                    log(message)
                continue
            kept.append((check, rebuilt, frames, float(np.sum(episode.rewards, dtype=np.float64))))
            if log:
                log(f"episode {episode.id}: {check.steps} steps from its {check.start}, max drift "
                    f"{check.max_drift:.3g}, return {kept[-1][3]:.1f}")
        camera = camera_to_dict(env.renderer.camera)
    if not kept:
        raise DemoError(f"DATASET {ref}: every episode drifted past --tolerance {tolerance:g}; nothing to write")
    lengths = tuple(len(f) for _, _, f, _ in kept)
    video = DemoVideo(env_id=env_cfg.id, frame_height=env_cfg.frame_height, frame_width=env_cfg.frame_width,
                      frame_stack=env_cfg.frame_stack, camera=camera, seeds=tuple(c.seed for c, *_ in kept),
                      returns=tuple(r for *_, r in kept), episode_lengths=lengths,
                      frames=np.concatenate([f for _, _, f, _ in kept]))
    states = ExpertStates(env_id=env_cfg.id, episode_lengths=lengths,
                          states=np.concatenate([s for _, s, _, _ in kept]))
    return Rebuilt(video, states, tuple(c for c, *_ in kept), tuple(dropped))


def video_from_export(dataset: Any, ref: str) -> DemoVideo:
    """The DemoVideo a dataset written by `export_minari` holds, its frames as stored (no rebuild)."""
    record = exported_record(dataset)
    if record is None:
        raise DemoError(f"DATASET {ref} is not a video dataset written by `vgaifoso demos to-minari`")
    frames = [np.asarray(ep.observations) for ep in dataset.iterate_episodes()]
    video = DemoVideo(env_id=record["env_id"], frame_height=record["frame_height"],
                      frame_width=record["frame_width"], frame_stack=record["frame_stack"],
                      camera=record["camera"], seeds=record["seeds"], returns=record["returns"],
                      episode_lengths=[len(f) for f in frames], frames=np.concatenate(frames))
    if frames_sha256(video) != record["frames_sha256"]:
        raise DemoError(f"DATASET {ref}: its frames differ from the checksum it was written with (altered, "
                        "or re-encoded by another tool)")
    return video


# ----------------------------------------------------------------------------------------------
# Out


def default_dataset_id(env_id: str) -> str:
    """`vgaifoso/<env name>/video-v0`: Minari's (namespace/)name-vN form."""
    name = env_id.split("/")[-1].rsplit("-v", 1)[0].lower()
    return f"vgaifoso/{name}/video-v0"


def export_minari(video: DemoVideo, out: Path, dataset_id: str | None = None) -> Path:
    """Write `video` as a Minari dataset in the new folder `out` (`out/data/...`, the layout Minari
    keeps under $MINARI_DATASETS_PATH/<id>); built in a temporary folder beside it, then renamed."""
    import gymnasium as gym

    minari = _minari()
    from minari.data_collector import EpisodeBuffer
    from minari.dataset.minari_dataset import parse_dataset_id
    from minari.dataset.minari_storage import MinariStorage

    dataset_id = dataset_id or default_dataset_id(video.env_id)
    try:
        parse_dataset_id(dataset_id)
    except ValueError as exc:
        raise DemoError(f"--dataset-id {dataset_id}: {exc}") from None
    if out.exists():
        raise DemoError(f"--out {out} already exists: choose a new folder (nothing was written)")
    spec = gym.spec(video.env_id)
    env = gym.make(spec)
    action_space = env.action_space
    env.close()
    frame_space = gym.spaces.Box(0, 255, (video.frame_height, video.frame_width, 3), np.uint8)
    limit = spec.max_episode_steps
    buffers = []
    for start, length in zip(video.episode_starts, video.episode_lengths):
        steps = length - 1
        ends = np.zeros(steps, dtype=bool)
        truncated = ends.copy()
        # Which way an episode ended is not in a video; the time limit is the one rule we can read off it.
        (truncated if limit is not None and steps >= limit else ends)[-1] = True
        buffers.append(EpisodeBuffer(
            observations=video.frames[start:start + length],
            actions=np.full((steps, *action_space.shape), np.nan, dtype=action_space.dtype),
            rewards=np.full(steps, np.nan), terminations=ends, truncations=truncated))
    record = {
        "kind": VIDEO_KIND, "env_id": video.env_id, "frame_height": video.frame_height,
        "frame_width": video.frame_width, "frame_stack": video.frame_stack, "camera": video.camera,
        "seeds": list(video.seeds), "returns": list(video.returns), "frames_sha256": frames_sha256(video),
        "actions": "missing: video-only demonstrations; the actions array holds NaN",
        "rewards": "missing per step: the rewards array holds NaN; each episode's true return is in 'returns'",
        "terminations": "inferred: an episode of the env's time limit in steps is truncated, any other terminated",
    }
    tmp = out.with_name(f".{out.name}.{secrets.token_hex(6)}.tmp")
    try:
        tmp.mkdir(parents=True)
        storage = MinariStorage.new(tmp / "data", observation_space=frame_space, action_space=action_space,
                                    env_spec=spec, jpeg_encoding=False)
        storage.update_metadata({
            "dataset_id": dataset_id, "minari_version": minari.__version__, "algorithm_name": "video demonstrations",
            "description": (f"Video-only demonstrations of {video.env_id}: observations are "
                            f"{video.frame_height}x{video.frame_width} RGB frames; there are no actions (NaN) "
                            f"and no per-step rewards (NaN). See '{EXPORT_KEY}' for what the frames are."),
            EXPORT_KEY: json.dumps(record, sort_keys=True),
        })
        storage.update_episodes(buffers)
        os.replace(tmp, out)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)
    return out
