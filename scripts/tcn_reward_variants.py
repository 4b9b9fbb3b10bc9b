"""What a TCN run's reward can tell apart: the expert's video against the same video reversed, shifted,
mirrored or frozen, and the run's own policy.

    python scripts/tcn_reward_variants.py RUN_DIR [--episodes 2] [--demos DEMOS.npz]

The TCN reward is -|e(frame_t) - target_t|^2, with target_t the expert's mean embedding at time index
t over the demos. It embeds single frames, so the order of the frames, and with it the direction of a
motion, reaches it only through which pose is shown at which t. Each variant of the expert's video is
scored against the same targets: a reversed video scoring as well as the forward one means the reward
cannot tell swimming forward from swimming back, and the frozen one is what holding still earns. The
policy's episodes (mean action, the standard env) are printed with their true return beside their
reward: a policy scoring near the frozen video is paid nothing for what it does.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from vgaifoso_core.demos import load_demo_video
from vgaifoso_core.envs import play_episodes
from vgaifoso_core.tcn import TCNEmbedder
from vgaifoso_core.run_folder import RunFolder
from vgaifoso_core.trainer import load_run_policy, load_run_reward_model


def video_variants(frames: np.ndarray, shift: int) -> dict[str, np.ndarray]:
    """One episode's frames [T, H, W, 3] as the variants scored; each keeps T frames."""
    return {
        "forward": frames,
        "reversed": frames[::-1],
        f"shifted by {shift}": np.concatenate([frames[shift:], np.repeat(frames[-1:], shift, axis=0)]),
        "mirrored (width flipped)": frames[:, :, ::-1],
        "frozen at frame 0": np.repeat(frames[:1], len(frames), axis=0),
    }


def policy_episodes(act, env_cfg, episodes: int, seed: int) -> list[tuple[np.ndarray, float]]:
    """(frames [T+1, H, W, 3], true return) per episode of the standard env."""
    return [(e.frames, e.total_return) for e in play_episodes(env_cfg, act, episodes, seed, render=True)]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run_dir", type=Path)
    p.add_argument("--episodes", type=int, default=2)
    p.add_argument("--seed", type=int, default=4242)
    p.add_argument("--shift", type=int, default=10, help="frames the shifted variant runs ahead")
    p.add_argument("--demos", type=Path, help="demo file (default: the one recorded in the run's run.json)")
    args = p.parse_args()

    policy, cfg, saved = load_run_policy(args.run_dir)
    if cfg.algo != "tcn":
        raise SystemExit(f"{args.run_dir} is a {cfg.algo} run: this diagnosis reads a TCN embedding")
    embedder = TCNEmbedder(cfg.env.frame_height, cfg.env.frame_width, cfg.tcn)
    embedder.load_state_dict(load_run_reward_model(args.run_dir)["embedder"])
    demos_path = args.demos or RunFolder(args.run_dir).demos()
    if demos_path is None:
        raise SystemExit(f"{args.run_dir} has no run.json to name its demo file: pass --demos")
    demo = load_demo_video(demos_path, expect=cfg.env).first(cfg.num_demos)

    scores: dict[str, list[float]] = {}
    for start, length in zip(demo.episode_starts, demo.episode_lengths):
        for name, frames in video_variants(demo.frames[start:start + length], args.shift).items():
            r = embedder.rewards(frames[1:], np.arange(1, len(frames)))  # time index t for the frame after step t
            scores.setdefault(name, []).append(float(r.mean()))
    print(f"{args.run_dir}: TCN on {cfg.env.id}, policy after {saved['env_steps']} env steps")
    print(f"\nmean TCN reward per step over {len(demo.episode_lengths)} demo episodes (0 is a match):")
    for name, values in scores.items():
        print(f"  {name:>26}: {np.mean(values):8.4f}  (per episode {min(values):.4f} to {max(values):.4f})")

    print("\nthe run's policy, mean action:")
    for frames, total in policy_episodes(policy.deterministic_action, cfg.env, args.episodes, args.seed):
        r = embedder.rewards(frames[1:], np.arange(1, len(frames)))
        print(f"  episode of {len(frames) - 1} steps: true return {total:8.1f}, mean TCN reward {r.mean():8.4f}")


if __name__ == "__main__":
    main()
