"""How well a state observer can read a task's states from its frames at all, apart from the training
loop: one trained offline, for a fixed number of epochs, on frames of a random Gaussian policy, and
measured on held-out frames of that policy and on the expert's demo video.

    python scripts/observer_resolution.py --config configs/inverted_double_pendulum.toml \
        [--set env.camera.distance=2.0 ...] [--frames 20000] [--epochs 6] [--action-std 1.0]

In training, the observer sees only the imitator's frames, whose states move as the policy learns; this
asks what the frames (camera, size, stack) let the same network read, on states that span far more than the
expert's. Per state dimension it prints the mean absolute error on held-out random-policy frames beside
their spread (std), and the error on the expert's frames beside the expert's spread: a dimension whose
error is as large as the expert's spread is one on which D can hardly compare the imitator with the
expert through this observer. The expert's true states are read for this measurement only
(`StatesPurpose.OBSERVER_ANALYSIS`), as the training loop's observer analysis reads them.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from vgaifoso_cli.commands import default_demos
from vgaifoso_core import config as config_mod
from vgaifoso_core.config import EnvConfig
from vgaifoso_core.demos import StatesPurpose, load_demo_video, load_expert_states
from vgaifoso_core.envs import PairedEnv
from vgaifoso_core.frames import stacks_to_channels
from vgaifoso_core.inputs import config_assignment
from vgaifoso_core.observer import StateObserver, mean_l2_error


def random_policy_frames(env_cfg: EnvConfig, n: int, seed: int, action_std: float) -> tuple[np.ndarray, np.ndarray]:
    """n (frame stack [H, W, 3k] uint8, state) pairs of a policy acting N(0, action_std) per action
    dimension (clipped to the bounds by the env), over as many episodes as that takes."""
    rng = np.random.default_rng(seed)
    stacks, states = [], []
    with PairedEnv(env_cfg, seed=seed) as env:
        env.reset(seed=seed)
        while len(stacks) < n:
            step = env.step(rng.normal(0.0, action_std, size=env.action_dim))
            stacks.append(stacks_to_channels(env.stack()[None])[0])
            states.append(step.state)
            if step.done:
                env.reset(seed=int(rng.integers(2**31)))
    return np.stack(stacks), np.stack(states)


def reading_errors(observer: StateObserver, frames: np.ndarray, states: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Per state dimension the mean absolute error of the observer's reading and the states' std, and
    the mean L2 error as the training loop's `observer_l2_error_*` computes it."""
    predicted = observer.predict(frames)
    return np.abs(predicted - states).mean(axis=0), states.std(axis=0), mean_l2_error(predicted, states)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", required=True, help="a train config TOML (its env and observer sections are used)")
    p.add_argument("--set", action="append", type=config_assignment, default=[], metavar="KEY=VALUE")
    p.add_argument("--frames", type=int, default=20_000, help="random-policy training pairs")
    p.add_argument("--test-frames", type=int, default=4_000)
    p.add_argument("--epochs", type=int, default=6)
    p.add_argument("--action-std", type=float, default=1.0)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()

    torch.set_num_threads(1)  # it runs beside training runs; one thread keeps it from crowding them
    cfg = config_mod.from_assignments(args.set, config_mod.load_toml(args.config))
    env_cfg = cfg.env
    t0 = time.perf_counter()
    train_x, train_s = random_policy_frames(env_cfg, args.frames, args.seed + 1, args.action_std)
    test_x, test_s = random_policy_frames(env_cfg, args.test_frames, args.seed + 2, args.action_std)
    demos_path = default_demos(env_cfg)
    demo = load_demo_video(demos_path, expect=env_cfg).first(cfg.num_demos)
    expert = load_expert_states(demos_path, demo, StatesPurpose.OBSERVER_ANALYSIS)
    expert_x = stacks_to_channels(demo.stacks(np.arange(demo.num_frames)))

    torch.manual_seed(args.seed)  # the network's initial weights: the same seed, the same figures
    observer = StateObserver(train_x.shape[-1], env_cfg.frame_height, env_cfg.frame_width, train_s.shape[1], cfg.observer)
    observer.observe_states(train_s)
    generator = torch.Generator().manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    batch = cfg.observer.batch_size
    for _ in range(args.epochs):
        order = rng.permutation(len(train_x))
        for start in range(0, len(order) - batch + 1, batch):
            picked = order[start:start + batch]
            observer.train_step(train_x[picked], train_s[picked], generator)

    test_err, test_std, test_l2 = reading_errors(observer, test_x, test_s)
    expert_err, expert_std, expert_l2 = reading_errors(observer, expert_x, expert.states)
    camera = {k: v for k, v in vars(env_cfg.camera).items() if v is not None} or "the env's preset"
    print(f"{env_cfg.id}, {env_cfg.frame_height}x{env_cfg.frame_width}, {env_cfg.frame_stack} frames, camera {camera}: "
          f"an observer trained {args.epochs} epochs on {args.frames} frames of N(0, {args.action_std}) actions "
          f"(seed {args.seed}, {time.perf_counter() - t0:.0f} s)")
    print(f"\n{'dim':>4} | {'random |err|':>12} {'random std':>10} | {'expert |err|':>12} {'expert std':>10}")
    for j in range(len(test_err)):
        print(f"{j:4d} | {test_err[j]:12.3f} {test_std[j]:10.3f} | {expert_err[j]:12.3f} {expert_std[j]:10.3f}")
    print(f"\nmean L2 error: random-policy {test_l2:.3f}, expert {expert_l2:.3f}")


if __name__ == "__main__":
    main()
