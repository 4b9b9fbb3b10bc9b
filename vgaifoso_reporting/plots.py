"""What a run folder shows a person: the learning curve and a side-by-side video of expert and imitator."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from vgaifoso_core.config import EnvConfig
from vgaifoso_core.demos import DemoVideo
from vgaifoso_core.envs import PairedEnv, play_episode
from vgaifoso_core.run_folder import RunFolder

CURVE_FILE = "learning_curve.png"
VIDEO_FILE = "expert_vs_imitator.gif"


def plot_learning_curve(run_dir: Path, title: str) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    all_rows = RunFolder(run_dir).metrics_rows()
    rows = [r for r in all_rows if "normalized_return" in r]
    fig, (ax_norm, ax_obs) = plt.subplots(1, 2, figsize=(10, 3.6))
    steps = [r["env_steps"] for r in rows]
    ax_norm.plot(steps, [r["normalized_return"] for r in rows], marker=".", label="imitator (deterministic)")
    ax_norm.axhline(1.0, color="green", lw=0.8, ls="--", label="demonstrator")
    ax_norm.axhline(0.0, color="grey", lw=0.8, ls=":", label="random")
    ax_norm.set_xlabel("env steps")
    ax_norm.set_ylabel("normalized return")
    ax_norm.set_title(title)
    ax_norm.legend(loc="lower right", fontsize=8)
    obs_rows = [r for r in all_rows if "observer_l2_error_expert" in r]
    if obs_rows:
        ax_obs.plot([r["iteration"] for r in obs_rows], [r["observer_l2_error_expert"] for r in obs_rows], label="expert (held out)")
        ax_obs.plot([r["iteration"] for r in obs_rows], [r["observer_l2_error_imitator"] for r in obs_rows], label="imitator")
        ax_obs.set_xlabel("observer update (iteration)")
        ax_obs.set_ylabel("mean L2 error of s_hat")
        ax_obs.set_title("state observer")
        ax_obs.legend(fontsize=8)
    else:
        ax_obs.axis("off")
    fig.tight_layout()
    out = Path(run_dir) / CURVE_FILE
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out


def side_by_side_video(run_dir: Path, demo: DemoVideo, act: Callable[[np.ndarray], np.ndarray], env_cfg: EnvConfig,
                       max_frames: int = 200, scale: int = 2, seed: int = 4242) -> Path:
    """A GIF: the first demo episode on the left, one deterministic imitator episode on the right."""
    import imageio.v2 as imageio

    expert = demo.frames[: min(demo.episode_lengths[0], max_frames)]
    with PairedEnv(env_cfg, seed=seed, render=True, for_evaluation=True) as env:
        imitator = play_episode(env, act, seed, max_steps=max_frames - 1).frames
    n = max(len(expert), len(imitator))
    pad = lambda seq, i: seq[min(i, len(seq) - 1)]  # noqa: E731 - hold the last frame of the shorter one
    gap = np.full((expert.shape[1], 2, 3), 255, dtype=np.uint8)
    frames = [np.concatenate([pad(expert, i), gap, pad(imitator, i)], axis=1).repeat(scale, 0).repeat(scale, 1)
              for i in range(n)]
    out = Path(run_dir) / VIDEO_FILE
    imageio.mimsave(out, frames, duration=1 / 30, loop=0)
    return out
