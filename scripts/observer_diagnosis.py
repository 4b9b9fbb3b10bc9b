"""Where a VGAIfO-SO run's reward comes from: the observer's error per state dimension and the
discriminator's reward along episodes, on the imitator's own frames and on the expert's video.

    python scripts/observer_diagnosis.py RUN_DIR [--episodes 3] [--demos DEMOS.npz]

Loads the run's last checkpoint (observer, discriminator) and latest policy, rolls the policy out
(sampled actions, as in training) with frames, and prints:
- per state dimension: the observer's mean absolute error and the true state's spread (std), on the
  imitator's frames and on the expert's demo frames;
- the reward -log D_imitator per step, on the imitator's episodes (binned by steps to the episode's
  end) and on the expert's transitions.
A reward that rises near the end of the imitator's episodes pays it for falling; an observer error
that is large beside a dimension's spread is a dimension the discriminator cannot use.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from vgaifoso_core.demos import StatesPurpose, load_demo_video, load_expert_states
from vgaifoso_core.discriminator import Discriminator
from vgaifoso_core.envs import play_episodes
from vgaifoso_core.frames import stacks_to_channels
from vgaifoso_core.observer import StateObserver
from vgaifoso_core.run_folder import RunFolder
from vgaifoso_core.trainer import load_run_policy, load_run_reward_model


def rollout(act, env_cfg, episodes: int, seed: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """[(states [T+1, d], frame stacks [T+1, k, H, W, 3])] per episode, with sampled actions."""
    played = play_episodes(env_cfg, act, episodes, seed, render=True, for_evaluation=False)
    return [(e.states, e.stacks(env_cfg.frame_stack)) for e in played]


def dimension_table(pred: np.ndarray, true: np.ndarray) -> list[tuple[float, float]]:
    return [(float(np.abs(pred[:, j] - true[:, j]).mean()), float(true[:, j].std())) for j in range(true.shape[1])]


def rank_correlation(a: np.ndarray, b: np.ndarray) -> float:
    """Spearman's rho (ranks' Pearson correlation; no ties expected in float data)."""
    ra, rb = np.argsort(np.argsort(a)), np.argsort(np.argsort(b))
    return float(np.corrcoef(ra, rb)[0, 1])


def print_disagreement(observer: StateObserver, imitator_stacks, imitator_true, demo, expert_true) -> None:
    """Whether the heads' spread marks the frames the observer misreads: its quantiles on both sides,
    and its rank correlation with the per-frame error on the expert's frames (what the spread is for)."""
    imitator = [observer.read(stacks_to_channels(k)) for k in imitator_stacks]
    u_imitator = np.concatenate([r.disagreement for r in imitator])
    err_imitator = np.linalg.norm(np.concatenate([r.states for r in imitator]) - imitator_true, axis=1)
    expert = observer.read(stacks_to_channels(demo.stacks(np.arange(demo.num_frames))))
    err_expert = np.linalg.norm(expert.states - expert_true, axis=1)
    q = lambda u: " ".join(f"{v:.2e}" for v in np.quantile(u, (0.1, 0.5, 0.9)))  # noqa: E731
    print(f"\nheads' disagreement (q10 q50 q90): imitator {q(u_imitator)}; expert {q(expert.disagreement)}")
    print(f"  rank correlation with the frame's L2 error: imitator {rank_correlation(u_imitator, err_imitator):.2f}, "
          f"expert {rank_correlation(expert.disagreement, err_expert):.2f}")
    worst = err_expert > np.quantile(err_expert, 0.75)
    print(f"  expert frames in the worst-read quarter: median disagreement {np.median(expert.disagreement[worst]):.2e}, "
          f"the rest {np.median(expert.disagreement[~worst]):.2e}")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run_dir", type=Path)
    p.add_argument("--episodes", type=int, default=3)
    p.add_argument("--seed", type=int, default=4242)
    p.add_argument("--demos", type=Path, help="demo file (default: the one recorded in the run's run.json)")
    args = p.parse_args()

    policy, cfg, saved = load_run_policy(args.run_dir)
    if cfg.algo not in ("vgaifo-so", "control-untrained-d"):
        raise SystemExit(f"{args.run_dir} is a {cfg.algo} run: this diagnosis needs a state observer (vgaifo-so)")
    rm = load_run_reward_model(args.run_dir)
    demos_path = args.demos or RunFolder(args.run_dir).demos()
    if demos_path is None:
        raise SystemExit(f"{args.run_dir} has no run.json to name its demo file: pass --demos")
    demo = load_demo_video(demos_path, expect=cfg.env).first(cfg.num_demos)
    expert = load_expert_states(demos_path, demo, StatesPurpose.OBSERVER_ANALYSIS)
    d = expert.state_dim
    observer = StateObserver(3 * cfg.env.frame_stack, cfg.env.frame_height, cfg.env.frame_width, d, cfg.observer)
    observer.load_state_dict(rm["observer"]["observer"])
    disc = Discriminator.over_states(d, cfg.discriminator)
    disc.load_state_dict(rm["discriminator"])

    generator = torch.Generator().manual_seed(args.seed)

    def act(state: np.ndarray) -> np.ndarray:
        return policy.act(state[None], generator)[0][0]

    episodes = rollout(act, cfg.env, args.episodes, args.seed)
    imitator_true = np.concatenate([s for s, _ in episodes])
    imitator_pred = np.concatenate([observer.predict(stacks_to_channels(k)) for _, k in episodes])
    demo_pred = observer.predict(stacks_to_channels(demo.stacks(np.arange(demo.num_frames))))
    print(f"{args.run_dir}: {cfg.algo} on {cfg.env.id}, policy after {saved['env_steps']} env steps; "
          f"imitator episode lengths {[len(s) - 1 for s, _ in episodes]}")
    print(f"\n{'dim':>4} | {'imitator |err|':>14} {'imitator std':>12} | {'expert |err|':>12} {'expert std':>10}")
    for j, ((ei, si), (ee, se)) in enumerate(zip(dimension_table(imitator_pred, imitator_true),
                                               dimension_table(demo_pred, expert.states))):
        print(f"{j:4d} | {ei:14.3f} {si:12.3f} | {ee:12.3f} {se:10.3f}")

    if observer.heads > 1:
        print_disagreement(observer, [k for _, k in episodes], imitator_true, demo, expert.states)

    print("\nreward -log D_imitator on (s_hat, s_hat'), imitator episodes by steps before the end:")
    start = 0
    by_bin: dict[str, list[float]] = {}
    for s, _ in episodes:
        n = len(s)
        pred = imitator_pred[start:start + n]
        start += n
        r = disc.rewards(np.concatenate([pred[:-1], pred[1:]], axis=1))
        to_end = np.arange(len(r))[::-1]
        for lo, hi in ((0, 5), (5, 20), (20, 100), (100, 10**9)):
            sel = (to_end >= lo) & (to_end < hi)
            if sel.any():
                by_bin.setdefault(f"{lo}-{hi if hi < 10**9 else 'inf'} steps before the end", []).extend(r[sel].tolist())
    for name, values in by_bin.items():
        print(f"  {name:>28}: mean {np.mean(values):.3f}  (n={len(values)})")
    t, t1 = demo.transitions()
    r_expert = disc.rewards(np.concatenate([demo_pred[t], demo_pred[t1]], axis=1))
    r_expert_true = disc.rewards(np.concatenate([expert.states[t], expert.states[t1]], axis=1))
    print(f"  {'expert video (s_hat)':>28}: mean {r_expert.mean():.3f}")
    print(f"  {'expert true states':>28}: mean {r_expert_true.mean():.3f}")


if __name__ == "__main__":
    main()
