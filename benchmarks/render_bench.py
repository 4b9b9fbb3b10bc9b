"""Frames per second of our FastRenderer against Gymnasium's own rgb_array rendering.

Both loops step the env with uniform random actions (resetting at episode ends) and render one
frame per step at the same size, so the rates are what a rollout worker would see. Ours runs first
and is closed before Gymnasium's env exists: neither GL context can disturb the other.

Besides PairedEnv's own rate (the default FastRenderer, plane tiles culled), it measures the same
loop with `cull_planes=False` (MuJoCo's whole plane lists: the renderer before culling). Every
figure is also a ratio to the Gymnasium rate measured in the same run.

    python benchmarks/render_bench.py                 # Hopper-v5, 64x64
    python benchmarks/render_bench.py --env Walker2d-v5 --frames 500 --json
"""

from __future__ import annotations

import argparse
import json
import time

import vgaifoso_core  # noqa: F401  (MUJOCO_GL before mujoco)
import gymnasium as gym
import numpy as np

from vgaifoso_core.config import EnvConfig
from vgaifoso_core.envs import PairedEnv
from vgaifoso_core.rendering import FastRenderer, camera_preset, merge_camera

TARGET_SPEEDUP = 10.0
"""What the fast scene should buy over Gymnasium's default on CPU (docs/background.md)."""


def ours_fps(env_id: str, frames: int, size: int, seed: int) -> float:
    """Step + render rate of PairedEnv (FastRenderer) over `frames` frames, after one warm-up frame."""
    with PairedEnv(EnvConfig(id=env_id, frame_height=size, frame_width=size), seed=seed) as env:
        env.reset()
        env.step(env.sample_action())  # warm-up: first draw uploads textures
        start = time.perf_counter()
        for _ in range(frames):
            step = env.step(env.sample_action())
            if step.done:
                env.reset()
        return frames / (time.perf_counter() - start)


def _renderer(env: PairedEnv, size: int, cull_planes: bool) -> FastRenderer:
    """The renderer PairedEnv would make for `env`, with culling on or off."""
    camera = merge_camera(camera_preset(env.env_id, env.model), env.env_cfg.camera)
    return FastRenderer(env.model, size, size, camera, cull_planes=cull_planes)


def plain_fps(env_id: str, frames: int, size: int, seed: int) -> float:
    """The PairedEnv loop with `cull_planes=False`: every plane drawn whole, as before culling."""
    with PairedEnv(EnvConfig(id=env_id, frame_height=size, frame_width=size), seed=seed, render=False) as env:
        with _renderer(env, size, cull_planes=False) as renderer:
            env.reset()
            env.step(env.sample_action())
            renderer.render(env.data)  # warm-up
            start = time.perf_counter()
            for _ in range(frames):
                step = env.step(env.sample_action())
                renderer.render(env.data)
                if step.done:
                    env.reset()
                    renderer.render(env.data)  # PairedEnv renders the reset state too
            return frames / (time.perf_counter() - start)


def gymnasium_fps(env_id: str, frames: int, size: int, seed: int) -> float:
    """The same loop with `gym.make(..., render_mode="rgb_array")` and `env.render()`."""
    env = gym.make(env_id, render_mode="rgb_array", width=size, height=size)
    try:
        env.reset(seed=seed)
        env.action_space.seed(seed)
        env.render()  # warm-up: creates the GL context and the shadow map
        start = time.perf_counter()
        for _ in range(frames):
            _, _, terminated, truncated, _ = env.step(env.action_space.sample())
            frame = env.render()
            if terminated or truncated:
                env.reset()
        elapsed = time.perf_counter() - start
        assert isinstance(frame, np.ndarray) and frame.shape == (size, size, 3)
        return frames / elapsed
    finally:
        env.close()


def main(argv: list[str] | None = None) -> dict[str, float | str | int]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="Hopper-v5", help="Gymnasium MuJoCo env id")
    parser.add_argument("--frames", type=int, default=300, help="frames rendered by FastRenderer")
    parser.add_argument("--gym-frames", type=int, default=60, help="frames rendered by Gymnasium (slow)")
    parser.add_argument("--size", type=int, default=64, help="square frame size in pixels")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    args = parser.parse_args(argv)

    fast = ours_fps(args.env, args.frames, args.size, args.seed)
    plain = plain_fps(args.env, args.frames, args.size, args.seed)
    slow = gymnasium_fps(args.env, args.gym_frames, args.size, args.seed)
    result: dict[str, float | str | int] = {
        "env": args.env,
        "size": args.size,
        "fast_renderer_frames_per_s": round(fast, 1),
        "gymnasium_frames_per_s": round(slow, 1),
        "speedup": round(fast / slow, 2),
        "fast_frames": args.frames,
        "gymnasium_frames": args.gym_frames,
        "plain_renderer_frames_per_s": round(plain, 1),
        "plain_speedup": round(plain / slow, 2),
        "culling_gain": round(fast / plain, 2),
    }
    if args.json:
        print(json.dumps(result))
    else:
        print(f"{args.env} at {args.size}x{args.size}, step + render:")
        print(f"  FastRenderer: {fast:8.1f} frames/s ({args.frames} frames)  {fast / slow:6.1f}x")
        print(f"  no culling:   {plain:8.1f} frames/s ({args.frames} frames)  {plain / slow:6.1f}x")
        print(f"  Gymnasium:    {slow:8.1f} frames/s ({args.gym_frames} frames)")
        verdict = "meets" if fast / slow >= TARGET_SPEEDUP else "BELOW"
        print(f"  speedup:      {fast / slow:8.1f}x ({verdict} the {TARGET_SPEEDUP:.0f}x target)")
    return result


if __name__ == "__main__":
    main()
