"""Where a pendulum imitator keeps its cart, beside the expert: the behaviour the return does not score.

    python scripts/cart_position.py RUN_DIR [--episodes 3]

Prints, for the run's latest policy and for the shipped expert, mean |x| and the x range (metres)
over deterministic episodes of the standard env.
"""

from __future__ import annotations

import argparse

import numpy as np

from vgaifoso_core.envs import play_episodes
from vgaifoso_demonstrators.experts import load_expert
from vgaifoso_core.trainer import load_run_policy


def cart_positions(act, env_cfg, episodes: int, seed: int) -> np.ndarray:
    """The cart's x after each step, over `episodes` deterministic episodes."""
    return np.concatenate([e.states[1:, 0] for e in play_episodes(env_cfg, act, episodes, seed)])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run_dir")
    p.add_argument("--episodes", type=int, default=3)
    p.add_argument("--seed", type=int, default=4242)
    args = p.parse_args()
    policy, cfg, _ = load_run_policy(args.run_dir)
    expert = load_expert(cfg.env.id)
    for name, act in (("imitator", policy.deterministic_action), ("expert", expert.act)):
        xs = cart_positions(act, cfg.env, args.episodes, args.seed)
        print(f"{name:9s} steps {len(xs):5d}  mean |x| {np.abs(xs).mean():.3f}  x range [{xs.min():.2f}, {xs.max():.2f}]")


if __name__ == "__main__":
    main()
