"""Demonstrators: PPO or SAC on the true reward, saved as small pickle-free files, and their demo recordings.

An expert folder `experts/<ENV>/` holds `policy.pt` (tensors only: the algorithm's name, the network
and, for PPO, the observation statistics) and `expert.json` (env id, algorithm, training config,
steps, seed, wall time, measured return). A `policy.pt` without an algorithm entry is PPO's (files
written before SAC existed).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import gymnasium
import numpy as np
import torch

from vgaifoso_core import config as config_mod
from vgaifoso_core.checkpoint import load_checkpoint, save_checkpoint
from vgaifoso_core.config import EnvConfig, TrainConfig
from vgaifoso_core.demos import DemoVideo, ExpertStates, camera_to_dict
from vgaifoso_core.envs import PairedEnv, play_episode
from vgaifoso_core.evaluation import EvalResult, random_return, run_episodes
from vgaifoso_core.paths import experts_dir, safe_name
from vgaifoso_core.ppo import Policy, PPOLearner
from vgaifoso_core.rollout import RolloutCollector
from .sac import ReplayBuffer, SACActor, SACLearner
from vgaifoso_core.seeding import seed_everything

POLICY_FILE = "policy.pt"
META_FILE = "expert.json"
EXPERT_CONFIG_KEYS = ("seed", "total_steps", "eval_every", "eval_episodes", "torch_threads", "env", "ppo")
SAC_EXPERT_CONFIG_KEYS = ("seed", "total_steps", "eval_episodes", "torch_threads", "expert_algo", "env", "sac")

ExpertPolicy = Policy | SACActor
"""Anything with `deterministic_action(state) -> action` in the env's bounds that `save_expert` can write."""


@dataclass
class Expert:
    policy: ExpertPolicy
    meta: dict

    @property
    def env_id(self) -> str:
        return self.meta["env"]

    def act(self, state: np.ndarray) -> np.ndarray:
        return self.policy.deterministic_action(state)


def expert_path(env_id: str, root: Path | None = None) -> Path:
    return (root or experts_dir()) / safe_name(env_id, "env id")


def save_expert(folder: Path, policy: ExpertPolicy, meta: dict) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    if isinstance(policy, SACActor):
        tree = policy.to_tree()
    else:
        tree = {
            "algorithm": "ppo", "network": policy.net.state_dict(), "obs_rms": policy.obs_rms.state_dict(),
            "state_dim": policy.obs_rms.mean.shape[0], "action_dim": policy.net.actor_log_std.shape[0],
            "hidden_sizes": list(policy.cfg.hidden_sizes),
        }
    save_checkpoint(folder / POLICY_FILE, tree)
    tmp = folder / (META_FILE + ".tmp")
    tmp.write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")
    tmp.replace(folder / META_FILE)


def load_expert(env_id: str, root: Path | None = None) -> Expert:
    folder = expert_path(env_id, root)
    if not (folder / POLICY_FILE).is_file() or not (folder / META_FILE).is_file():
        shipped = sorted(p.name for p in (root or experts_dir()).glob("*") if (p / META_FILE).is_file())
        raise FileNotFoundError(
            f"no expert for {env_id} in {folder.parent}; shipped: {', '.join(shipped) or 'none'}. "
            f"Train one with `vgaifoso expert train --env {env_id}`"
        )
    meta = json.loads((folder / META_FILE).read_text())
    tree = load_checkpoint(folder / POLICY_FILE, fix=f"train the expert again with `vgaifoso expert train --env {env_id}`")
    algorithm = tree.get("algorithm", "ppo")
    if algorithm == "sac":
        return Expert(SACActor.from_tree(tree), meta)
    if algorithm != "ppo":
        raise ValueError(f"{folder / POLICY_FILE} was written by an unknown algorithm '{algorithm}' (expected ppo or sac)")
    cfg = config_mod.PPOConfig(hidden_sizes=tuple(tree["hidden_sizes"]))
    policy = Policy(int(tree["state_dim"]), int(tree["action_dim"]), cfg)
    policy.net.load_state_dict(tree["network"])
    policy.obs_rms.load_state_dict(tree["obs_rms"])
    return Expert(policy, meta)


def evaluate_expert(expert: Expert, episodes: int, seed: int = 1000) -> EvalResult:
    return run_episodes(expert.act, EnvConfig(id=expert.env_id), episodes, seed)


def train_expert(cfg: TrainConfig, out: Path, log: Callable[[str], None] = print) -> dict:
    """PPO or SAC (cfg.expert_algo) on the env's true reward; keeps the policy with the best
    deterministic evaluation, saves it to `out` and returns its metadata."""
    if cfg.expert_algo == "sac":
        return _train_sac_expert(cfg, out, log)
    seed_everything(cfg.seed, cfg.torch_threads)
    envs = [PairedEnv(cfg.env, seed=cfg.seed + i, render=False) for i in range(cfg.env.num_envs)]
    collector = RolloutCollector(envs, replay=None, seed=cfg.seed)
    learner = PPOLearner(collector.state_dim, collector.action_dim, cfg.ppo, cfg.env.num_envs)
    generator = torch.Generator().manual_seed(cfg.seed)
    start = time.time()
    best = (-np.inf, None, 0)
    recent: list[float] = []
    for it in range(cfg.num_iterations):
        rollout = collector.collect(learner.policy, cfg.ppo.rollout_steps, generator)
        recent = (recent + [r for r, _ in rollout.finished_episodes])[-20:]
        metrics = learner.update(rollout.batch, rollout.env_rewards, progress=it / cfg.num_iterations, generator=generator)
        if (it + 1) % cfg.eval_every == 0 or it + 1 == cfg.num_iterations:
            result = run_episodes(learner.policy.deterministic_action, cfg.env, cfg.eval_episodes, seed=10_000 + it)
            if result.mean_return >= best[0]:
                best = (result.mean_return, learner.policy.weights(), collector.total_steps)
            log(f"expert {cfg.env.id} it {it + 1}/{cfg.num_iterations} steps {collector.total_steps} "
                f"train-return {np.mean(recent) if recent else float('nan'):.1f} eval {result.mean_return:.1f} "
                f"best {best[0]:.1f} kl {metrics['approx_kl']:.4f} {time.time() - start:.0f}s")
    collector.close()
    policy = Policy(collector.state_dim, collector.action_dim, cfg.ppo)
    policy.load_weights(best[1])
    return _finish_expert(cfg, out, policy, "ppo", collector.total_steps, best[2], start, EXPERT_CONFIG_KEYS)


def _finish_expert(cfg: TrainConfig, out: Path, actor, algorithm: str, steps: int, best_steps: int, start: float,
                   config_keys: tuple[str, ...]) -> dict:
    """Measure the kept policy on 10 deterministic episodes, write the expert folder, return its JSON."""
    final = run_episodes(actor.deterministic_action, cfg.env, 10, seed=1000)
    meta = {
        "env": cfg.env.id, "algorithm": algorithm, "training_steps": steps,
        "best_checkpoint_steps": best_steps, "seed": cfg.seed, "wall_time_s": round(time.time() - start, 1),
        "mean_return": final.mean_return, "std_return": final.std_return, "eval_episodes": 10,
        "random_return": random_return(cfg.env), "gymnasium": gymnasium.__version__,
        "config": {k: v for k, v in config_mod.to_dict(cfg).items() if k in config_keys},
    }
    save_expert(out, actor, meta)
    return meta


def _train_sac_expert(cfg: TrainConfig, out: Path, log: Callable[[str], None]) -> dict:
    """SAC on one env: uniform random actions for cfg.sac.learning_starts steps, then the policy's
    samples with cfg.sac.gradient_steps updates every cfg.sac.update_every steps; the deterministic
    policy is evaluated every cfg.sac.eval_every_steps steps and the best one is kept."""
    sac = cfg.sac
    seed_everything(cfg.seed, cfg.torch_threads)
    env = PairedEnv(cfg.env, seed=cfg.seed, render=False)
    learner = SACLearner(env.state_dim, env.action_dim, env.action_low, env.action_high, sac, seed=cfg.seed)
    buffer = ReplayBuffer(min(sac.buffer_size, cfg.total_steps), env.state_dim, env.action_dim)
    rng = np.random.default_rng(cfg.seed)
    start = time.time()
    best = (-np.inf, None, 0)
    recent: list[float] = []
    metrics: dict[str, float] = {}
    state, _ = env.reset(seed=cfg.seed)
    episode_return = 0.0
    last_log = (start, 0)
    for step in range(1, cfg.total_steps + 1):
        if step <= sac.learning_starts:
            unit_action = rng.uniform(-1.0, 1.0, env.action_dim)
        else:
            unit_action = learner.explore(state)
        result = env.step(learner.actor.to_env(unit_action))
        buffer.add(state, unit_action, result.reward, result.state, result.terminated)
        episode_return += result.reward
        state = result.state
        if result.done:
            recent = (recent + [episode_return])[-20:]
            state, _ = env.reset()
            episode_return = 0.0
        if step >= sac.learning_starts and step % sac.update_every == 0:
            for _ in range(sac.gradient_steps):
                metrics = learner.update(buffer.sample(sac.batch_size, rng))
        if step % sac.eval_every_steps == 0 or step == cfg.total_steps:
            evaluation = run_episodes(learner.actor.deterministic_action, cfg.env, cfg.eval_episodes, seed=10_000 + step)
            if evaluation.mean_return >= best[0]:
                best = (evaluation.mean_return, learner.actor_weights(), step)
            now = time.time()
            rate = (step - last_log[1]) / max(now - last_log[0], 1e-9)
            last_log = (now, step)
            log(f"expert {cfg.env.id} sac steps {step}/{cfg.total_steps} "
                f"train-return {np.mean(recent) if recent else float('nan'):.1f} eval {evaluation.mean_return:.1f} "
                f"best {best[0]:.1f} alpha {metrics.get('alpha', learner.alpha):.4f} "
                f"entropy {metrics.get('entropy', float('nan')):.2f} q {metrics.get('q_mean', float('nan')):.1f} "
                f"{rate:.0f} steps/s {now - start:.0f}s")
            if sac.stop_at_return is not None and evaluation.mean_return >= sac.stop_at_return:
                log(f"expert {cfg.env.id} sac: eval {evaluation.mean_return:.1f} reached stop_at_return "
                    f"{sac.stop_at_return:.1f}; stopping at step {step}")
                break
    env.close()
    actor = SACActor(env.state_dim, env.action_dim, env.action_low, env.action_high, sac.hidden_sizes,
                     sac.log_std_min, sac.log_std_max)
    actor.load_state_dict(best[1])
    return _finish_expert(cfg, out, actor, "sac", step, best[2], start, SAC_EXPERT_CONFIG_KEYS)


def record_demos(act: Callable[[np.ndarray], np.ndarray], env_cfg: EnvConfig, episodes: int, seed: int,
                 log: Callable[[str], None] | None = None) -> tuple[DemoVideo, ExpertStates]:
    """Render `episodes` of a deterministic policy: the video (frames only) and, apart, its true states."""
    with PairedEnv(env_cfg, seed=seed, render=True, for_evaluation=True) as env:
        played = []
        for ep in range(episodes):
            played.append(play_episode(env, act, seed + ep))
            if log:
                log(f"demo {ep + 1}/{episodes}: return {played[-1].total_return:.1f}, {played[-1].length} steps")
        camera = camera_to_dict(env.renderer.camera)
    lengths = tuple(e.length + 1 for e in played)  # frames per episode: the reset frame and one per step
    video = DemoVideo(env_id=env_cfg.id, frame_height=env_cfg.frame_height, frame_width=env_cfg.frame_width,
                      frame_stack=env_cfg.frame_stack, camera=camera, seeds=tuple(range(seed, seed + episodes)),
                      returns=tuple(e.total_return for e in played), episode_lengths=lengths,
                      frames=np.concatenate([e.frames for e in played]))
    expert_states = ExpertStates(env_id=env_cfg.id, episode_lengths=lengths,
                                 states=np.concatenate([e.states for e in played]))
    return video, expert_states
