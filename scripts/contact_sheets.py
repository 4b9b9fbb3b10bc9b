"""Contact sheets of what the observer sees: 8 frames of one expert episode per env, 64x64, tiled.

    python scripts/contact_sheets.py [--out docs/frames] [ENV ...]
    python scripts/contact_sheets.py --demos FILE.npz --out DIR     # a demo file's first episode

Each sheet also states the frames' pixel statistics, so a blank or constant render is visible at once.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from vgaifoso_core.config import EnvConfig
from vgaifoso_core.demos import load_demo_video
from vgaifoso_core.envs import PairedEnv, play_episode
from vgaifoso_demonstrators.experts import load_expert
from vgaifoso_core.paths import experts_dir


def tile(frames: np.ndarray, tiles: int = 8, scale: int = 2) -> tuple[np.ndarray, dict]:
    """`tiles` frames spread evenly over `frames`, side by side and scaled, and their statistics."""
    pick = np.linspace(0, len(frames) - 1, tiles).astype(int)
    chosen = frames[pick]
    row = np.concatenate(list(chosen), axis=1)
    stats = {"frames": len(frames), "mean": float(chosen.mean()), "std_over_time": float(frames.std(0).mean())}
    return row.repeat(scale, 0).repeat(scale, 1), stats


def sheet(env_id: str, steps: int = 200, tiles: int = 8, scale: int = 2) -> tuple[np.ndarray, dict]:
    expert = load_expert(env_id)
    with PairedEnv(EnvConfig(id=env_id), seed=0, for_evaluation=True) as env:
        frames = play_episode(env, expert.act, seed=0, max_steps=steps).frames
    return tile(frames, tiles, scale)


def demo_sheet(path: Path, steps: int = 200, tiles: int = 8, scale: int = 2) -> tuple[np.ndarray, dict]:
    """The same sheet of a demo file's first episode (its first `steps` + 1 frames)."""
    video = load_demo_video(path)
    return tile(video.frames[: min(video.episode_lengths[0], steps + 1)], tiles, scale)


def main() -> None:
    import imageio.v2 as imageio

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("envs", nargs="*")
    p.add_argument("--demos", type=Path, help="a demo video file (.npz) instead of the shipped experts")
    p.add_argument("--out", default="docs/frames")
    args = p.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.demos:
        image, stats = demo_sheet(args.demos)
        target = out / f"{args.demos.name[:-4]}.png"
        imageio.imwrite(target, image)
        print(f"{args.demos}: {target} {stats}")
        return
    envs = args.envs or sorted(d.name for d in experts_dir().iterdir() if (d / "expert.json").is_file())
    for env_id in envs:
        image, stats = sheet(env_id)
        imageio.imwrite(out / f"{env_id}.png", image)
        print(f"{env_id}: {out / (env_id + '.png')} {stats}")


if __name__ == "__main__":
    main()
