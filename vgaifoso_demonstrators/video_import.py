"""A user's own videos (MP4, GIF, anything ffmpeg reads) as video-only demonstrations.

Frames are decoded by ffmpeg (through imageio's ffmpeg plugin, `imageio_ffmpeg`), resized to the
run's frame size and split into episodes at the user's marks, or one episode per file. Nothing here
can check the viewpoint: the observer learns to read states from frames of the env's own camera, so a
video filmed from elsewhere teaches it nothing it can use. `viewpoint_sheet` puts the first imported
frame beside a frame the env renders, for the user to compare.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from vgaifoso_core.config import EnvConfig
from vgaifoso_core.demos import NO_SEED, DemoError, DemoVideo, camera_to_dict

VIDEO_SUFFIXES = (".mp4", ".gif", ".webm", ".mkv", ".mov", ".avi")

VIEWPOINT_WARNING = (
    "warning: an imported video is used as it is: its viewpoint must match {env}'s camera (the frames the "
    "imitator renders), or the state observer cannot read the expert's states from it. Compare the two "
    "halves of {sheet} (left: the video's first frame, right: the env's camera)."
)


def check_video_paths(paths: Sequence[Path]) -> None:
    """Cheap checks before any decoding: each VIDEO exists and has a video suffix."""
    for path in paths:
        if path.suffix.lower() not in VIDEO_SUFFIXES:
            raise DemoError(f"VIDEO {path}: not a video file name (expected one of {', '.join(VIDEO_SUFFIXES)})")
        if not path.is_file():
            raise DemoError(f"VIDEO {path} does not exist: check the path")


def read_video(path: Path) -> np.ndarray:
    """uint8 [N, h, w, 3]: every frame of a video file, as ffmpeg decodes it to RGB."""
    import imageio_ffmpeg

    try:
        reader = imageio_ffmpeg.read_frames(str(path), pix_fmt="rgb24")
        meta = next(reader)
        width, height = (int(v) for v in meta["size"])
        frames = [np.frombuffer(raw, dtype=np.uint8).reshape(height, width, 3) for raw in reader]
    except (OSError, RuntimeError, StopIteration, ValueError) as exc:
        raise DemoError(f"VIDEO {path}: ffmpeg cannot decode it ({str(exc).splitlines()[0][:200]})") from None
    if not frames:
        raise DemoError(f"VIDEO {path}: no frames in it")
    return np.stack(frames)


def resize_frames(frames: np.ndarray, height: int, width: int) -> np.ndarray:
    """Each frame resized to height x width (area averaging when shrinking); the same array when it fits."""
    if frames.shape[1:3] == (height, width):
        return frames
    from PIL import Image

    return np.stack([np.asarray(Image.fromarray(f).resize((width, height), Image.Resampling.BOX if
                                                        f.shape[0] >= height else Image.Resampling.BILINEAR))
                     for f in frames])


def split_lengths(total: int, starts: Sequence[int] | None) -> list[int]:
    """Episode lengths (frames) of `total` frames split at the marked episode starts (None: one episode)."""
    marks = [0] if not starts else sorted(set(int(s) for s in starts))
    if marks[0] != 0:
        marks = [0] + marks
    if marks[-1] >= total or marks[0] < 0:
        raise DemoError(f"--episode-starts {','.join(map(str, starts or []))}: marks must lie in 0..{total - 1} "
                        f"(the video has {total} frames)")
    lengths = list(np.diff(marks + [total]))
    if min(lengths) < 2:
        raise DemoError(f"--episode-starts: an episode of {min(lengths)} frame (each needs at least 2)")
    return [int(n) for n in lengths]


def import_videos(paths: Sequence[Path], env_cfg: EnvConfig, demo_returns: Sequence[float],
                  starts: Sequence[int] | None = None) -> DemoVideo:
    """The videos as one DemoVideo of `env_cfg`'s frame setup: one episode per file, or one file split at
    `starts`. `demo_returns`: the demonstrator's true return, one for all episodes or one per episode."""
    from vgaifoso_core.envs import PairedEnv, make_env

    if starts and len(paths) != 1:
        raise DemoError("--episode-starts splits one VIDEO; with several, each file is one episode")
    make_env(env_cfg).close()
    videos = [resize_frames(read_video(p), env_cfg.frame_height, env_cfg.frame_width) for p in paths]
    lengths = split_lengths(len(videos[0]), starts) if starts else [len(v) for v in videos]
    for path, v in zip(paths, videos):
        if len(v) < 2:
            raise DemoError(f"VIDEO {path}: {len(v)} frame, an episode needs at least 2")
    returns = list(demo_returns) * len(lengths) if len(demo_returns) == 1 else list(demo_returns)
    if len(returns) != len(lengths):
        raise DemoError(f"--demo-return: {len(demo_returns)} values for {len(lengths)} episodes (give one for "
                        "all, or one per episode)")
    with PairedEnv(env_cfg, seed=0, render=True, for_evaluation=True) as env:
        camera = camera_to_dict(env.renderer.camera)
    return DemoVideo(env_id=env_cfg.id, frame_height=env_cfg.frame_height, frame_width=env_cfg.frame_width,
                     frame_stack=env_cfg.frame_stack, camera=camera, seeds=(NO_SEED,) * len(lengths),
                     returns=returns, episode_lengths=lengths, frames=np.concatenate(videos))


def viewpoint_sheet(video: DemoVideo, env_cfg: EnvConfig, scale: int = 4) -> np.ndarray:
    """[H*scale, (2W+2)*scale, 3]: the video's first frame (left) beside the env's camera at its reset (right)."""
    from vgaifoso_core.envs import PairedEnv

    with PairedEnv(env_cfg, seed=0, render=True, for_evaluation=True) as env:
        _, rendered = env.reset(seed=0)
    gap = np.full((video.frame_height, 2, 3), 255, dtype=np.uint8)
    pair = np.concatenate([video.frames[0], gap, rendered], axis=1)
    return pair.repeat(scale, 0).repeat(scale, 1)
