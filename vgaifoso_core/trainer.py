"""The serial imitation trainer: Algorithm 1 of the paper, one process, read top to bottom.

Per iteration: collect a batch with the current policy (states and, for visual algorithms, frames);
let the reward model learn (observer, then the discriminator with the observer frozen); reward the
batch; update the policy with PPO; evaluate on the true reward; log and checkpoint.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np
import torch

from . import config as config_mod
from .checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from .config import TrainConfig
from .demos import DemoVideo, ExpertStates
from .envs import PairedEnv
from .evaluation import FINAL_EVAL_KEY, held_out_evaluation, held_out_summary, random_return, run_episodes
from .divergence import TrainingDiverged
from .algorithms import algorithm
from .faults import EngineFault, RunStopped
from .imitation import ABSORBING_REWARD_KEY, ObserverRole, make_reward_model
from .metric_schema import SKIP_REASON_KEYS, SKIPPED_KEYS, progress_parts
from .phase_times import discriminator_seconds
from .run_folder import RunFolder
from .ppo import Policy, PPOLearner
from .replay import PairedReplay, observer_fifo_capacity
from .returns import normalized_return
from .rollout import RolloutCollector
from .seeding import RoleSeeds, resolve_device, seed_everything
from . import strict_json



@dataclass(frozen=True)
class RunInfo:
    """What a run folder needs beyond its config to evaluate a policy: the normalization's two ends."""

    demonstrator_return: float
    random_return: float


def _fmt_duration(seconds: float) -> str:
    seconds = int(max(0, seconds))
    return f"{seconds // 60}m{seconds % 60:02d}s"


@runtime_checkable
class Engine(Protocol):
    """What `ImitationTrainer`'s loop asks of an engine: `SerialEngine` below, and services' `RayEngine`."""

    cfg: TrainConfig  # the config it runs (on Ray: the workers' envs set the batch)

    @property
    def policy(self) -> Policy: ...

    @property
    def env_steps(self) -> int: ...

    def iterate(self, iteration: int) -> dict[str, float]: ...

    def state_dict(self) -> dict: ...

    def load_state_dict(self, tree: dict) -> None: ...

    def close(self) -> None: ...


class SerialEngine:
    """Algorithm 1 in one process: the envs, the replay, the reward model and PPO side by side.

    The distributed engine (services/) offers the same four things: `iterate`, `policy`,
    `env_steps` and the state-dict pair, so the loop around it is the same.
    """

    def __init__(self, cfg: TrainConfig, demo: DemoVideo, expert_states: ExpertStates | None, device: torch.device):
        self.cfg = cfg
        seeds = RoleSeeds.of(cfg.seed)
        envs = [PairedEnv(cfg.env, seed=seeds.rollout + i, render=cfg.is_visual) for i in range(cfg.env.num_envs)]
        state_dim, action_dim = envs[0].state_dim, envs[0].action_dim
        self.replay = None
        if cfg.is_visual:
            self.replay = PairedReplay(observer_fifo_capacity(cfg), envs[0].frame_shape, state_dim)
        self.collector = RolloutCollector(envs, self.replay, seed=seeds.rollout)
        # Each role is seeded and owns its generators as on Ray (services/learners.py), in the same order.
        self.rollout_generator = torch.Generator().manual_seed(seeds.rollout)
        seed_everything(seeds.policy, cfg.torch_threads)
        self.learner = PPOLearner(state_dim, action_dim, cfg.ppo, cfg.env.num_envs, device)
        self.policy_generator = torch.Generator().manual_seed(seeds.policy)
        # Acting happens on the CPU beside the envs; the learner's weights are copied over after each update.
        self.acting = self.learner.policy if device.type == "cpu" else Policy(state_dim, action_dim, cfg.ppo)
        observer = None
        if algorithm(cfg.algo).has_observer:
            seed_everything(seeds.observer, cfg.torch_threads)
            observer = ObserverRole(cfg, state_dim, demo, self.replay, device, expert_states, seeds.observer)
        seed_everything(seeds.reward, cfg.torch_threads)
        self.rng = np.random.default_rng(seeds.reward)
        self.generator = torch.Generator().manual_seed(seeds.reward)
        self.reward_model = make_reward_model(cfg, state_dim, demo, self.replay, expert_states, device, self.rng,
                                              observer=observer)

    @property
    def policy(self) -> Policy:
        """The acting policy (CPU), for evaluation and videos."""
        return self.acting

    @property
    def env_steps(self) -> int:
        return self.collector.total_steps

    def iterate(self, iteration: int) -> dict[str, float]:
        cfg = self.cfg
        t0 = time.perf_counter()
        rollout = self.collector.collect(self.acting, cfg.ppo.rollout_steps, self.rollout_generator)
        t1 = time.perf_counter()
        metrics = dict(self.reward_model.update(rollout.transitions, self.rng, self.generator))
        t2 = time.perf_counter()
        rewards = np.asarray(self.reward_model.rewards(rollout.transitions), dtype=np.float64)
        rewards = rewards.reshape(cfg.ppo.rollout_steps, cfg.env.num_envs)
        t3 = time.perf_counter()
        if iteration >= cfg.discriminator.warmup_iterations:
            progress = iteration / cfg.num_iterations
            ppo_metrics = self.learner.update(rollout.batch, rewards, progress, self.policy_generator,
                                              metrics.get(ABSORBING_REWARD_KEY))
            metrics.update({f"ppo_{k}": v for k, v in ppo_metrics.items()})
            if self.acting is not self.learner.policy:
                self.acting.load_weights(self.learner.policy.weights())
        t4 = time.perf_counter()
        metrics.update(rollout_metrics(rollout.finished_episodes, rollout.frames_rendered, rewards))
        metrics["policy_lag"] = 0  # one process alternates: PPO always learns from its own policy's actions
        metrics.update({"time_rollout_s": t1 - t0, "time_render_s": rollout.render_seconds,
                        "time_reward_model_update_s": t2 - t1, "time_reward_s": t3 - t2, "time_ppo_s": t4 - t3})
        return metrics

    def state_dict(self) -> dict:
        return {"learner": self.learner.state_dict(), "reward_model": self.reward_model.state_dict(),
                "numpy_rng": self.rng.bit_generator.state, "torch_generator": self.generator.get_state(),
                "rollout_generator": self.rollout_generator.get_state(),
                "policy_generator": self.policy_generator.get_state(), "env_steps": self.collector.total_steps}

    def load_state_dict(self, tree: dict) -> None:
        self.learner.load_state_dict(tree["learner"])
        if self.acting is not self.learner.policy:
            self.acting.load_weights(self.learner.policy.weights())
        self.reward_model.load_state_dict(tree["reward_model"])
        self.rng.bit_generator.state = tree["numpy_rng"]
        self.generator.set_state(tree["torch_generator"])
        # Checkpoints from before rollouts and PPO had generators of their own lack these two; those
        # runs go on with the generators seeded at construction (a resume that is not bit-identical).
        if "rollout_generator" in tree:
            self.rollout_generator.set_state(tree["rollout_generator"])
            self.policy_generator.set_state(tree["policy_generator"])
        self.collector.total_steps = int(tree["env_steps"])

    def close(self) -> None:
        self.collector.close()


def rollout_metrics(finished_episodes: list[tuple[float, int]], frames_rendered: int, rewards: np.ndarray) -> dict[str, float]:
    """Per-iteration monitoring of the rollout. The training episodes' true return is shown, never learned from."""
    out = {"frames_rendered": frames_rendered, "imitation_reward_mean": float(np.mean(rewards))}
    if finished_episodes:
        out["train_episode_true_return"] = float(np.mean([r for r, _ in finished_episodes]))
        out["train_episode_length"] = float(np.mean([n for _, n in finished_episodes]))
    return out


def learner_throughput(cfg: TrainConfig, metrics: dict[str, float]) -> dict[str, float]:
    """Samples per second each learner consumed this iteration, from its phase time: the observer's
    (stack, state) pairs, the discriminator's imitator plus expert inputs, PPO's samples over all epochs."""
    ocfg, dcfg, steps = cfg.observer, cfg.discriminator, cfg.batch_steps
    work = {
        "observer": (metrics.get("time_observer_train_s"), ocfg.epochs * ocfg.minibatches_per_epoch * ocfg.batch_size),
        "discriminator": (discriminator_seconds(metrics),
                          dcfg.epochs * 2 * (steps // min(dcfg.batch_size, steps)) * min(dcfg.batch_size, steps)),
        "policy": (metrics.get("time_ppo_s"), cfg.ppo.epochs * steps),
    }
    out = {}
    for learner, (seconds, samples) in work.items():
        if seconds is not None and seconds > 0 and (learner != "policy" or "ppo_policy_loss" in metrics) and \
                (learner != "discriminator" or "discriminator_loss" in metrics):
            out[f"{learner}_samples_per_s"] = samples / seconds
    return out


class ImitationTrainer:
    """Runs one imitation run into `out_dir`: the engine iterates, this loop evaluates, logs,
    checkpoints and stops. `run()` returns the summary it also writes."""

    def __init__(self, cfg: TrainConfig, demo: DemoVideo, expert_states: ExpertStates | None, out_dir: Path,
                 log: Callable[[str], None] | None = None, engine_factory: Callable[..., Engine] | None = None,
                 listeners: list[Callable[[dict], None]] | None = None):
        self.cfg = cfg
        self.out_dir = Path(out_dir)
        self.folder = RunFolder(self.out_dir)
        self.log = log or (lambda line: print(line, file=sys.stderr, flush=True))
        seed_everything(cfg.seed, cfg.torch_threads)
        self.device = resolve_device(cfg.device)
        self.demo = demo.first(cfg.num_demos)
        self.expert_states = expert_states.first(cfg.num_demos) if expert_states is not None else None
        self.info = RunInfo(self.demo.mean_return, random_return(cfg.env))
        self.engine = (engine_factory or SerialEngine)(cfg, self.demo, self.expert_states, self.device)
        # The config the engine runs: on Ray its envs are the workers' (workers x envs per worker), which
        # sets the steps per iteration, so the loop's iteration count and the saved config follow it.
        self.cfg = cfg = self.engine.cfg
        self.listeners = list(listeners or [])  # e.g. a metrics exporter: called with each iteration's metrics
        self.iteration = 0
        self.best_normalized = -math.inf
        self.last_eval: dict[str, float] = {}
        self.start_time = time.time()
        self.elapsed_before = 0.0
        self._checkpoint_seconds: float | None = None
        self.saved_iteration: int | None = None  # the iteration the run folder's checkpoint holds
        self.consecutive_skipped = 0

    @property
    def acting(self) -> Policy:
        return self.engine.policy

    # -- one iteration ---------------------------------------------------------------------------

    def _iteration(self) -> dict[str, float]:
        cfg = self.cfg
        metrics = self.engine.iterate(self.iteration)
        self.iteration += 1
        metrics.update({"iteration": self.iteration, "env_steps": self.engine.env_steps})
        metrics.update(learner_throughput(cfg, metrics))
        if self._checkpoint_seconds is not None:  # the save after the previous iteration
            metrics["time_checkpoint_s"], self._checkpoint_seconds = self._checkpoint_seconds, None
        if self.iteration % cfg.eval_every == 0 or self.iteration == cfg.num_iterations:
            t5 = time.perf_counter()
            metrics.update(self.evaluate(cfg.eval_episodes, seed=100_000 + self.iteration))
            metrics["time_eval_s"] = time.perf_counter() - t5
        return metrics

    def evaluate(self, episodes: int, seed: int) -> dict[str, float]:
        result = run_episodes(self.acting.deterministic_action, self.cfg.env, episodes, seed)
        norm = normalized_return(result.mean_return, self.info.random_return, self.info.demonstrator_return)
        self.last_eval = {"eval_mean_return": result.mean_return, "eval_std_return": result.std_return,
                          "normalized_return": norm}
        return dict(self.last_eval)

    def held_out_evaluation(self) -> dict[str, float | int]:
        """The reported score (`evaluation.held_out_evaluation`), logged beside the last periodic one."""
        t0 = time.perf_counter()
        result = held_out_evaluation(self.acting.deterministic_action, self.cfg.env, self.cfg.final_eval_episodes)
        final = held_out_summary(result, self.info.random_return, self.info.demonstrator_return)
        self.log(f"held-out final evaluation: normalized {final['normalized_return']:.3f} (return "
                 f"{final['mean_return']:.1f} +- {final['std_return']:.1f}) over {final['episodes']} episodes, "
                 f"{time.perf_counter() - t0:.1f} s")
        return final

    # -- the loop --------------------------------------------------------------------------------

    def run(self) -> dict:
        cfg = self.cfg
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.folder.config.write_text(config_mod.to_toml(cfg))
        # A run trained on (--resume --total-steps) is running again: complete only when this finishes, so that
        # a sweep resumes it, and a report does not count it finished, should it stop on the way.
        self.folder.summary.unlink(missing_ok=True)
        self.log(f"{cfg.algo} on {cfg.env.id}: {cfg.num_iterations} iterations of {cfg.batch_steps} steps, "
                 f"{self.demo.num_episodes} demos (return {self.info.demonstrator_return:.1f}, random "
                 f"{self.info.random_return:.1f}), device {self.device}, out {self.out_dir}")
        stopped_early = False
        try:
            with open(self.folder.metrics, "a") as metrics_file:
                while self.iteration < cfg.num_iterations:
                    try:
                        metrics = self._iteration()
                    except EngineFault as fault:
                        self._stop(fault)
                    metrics["wall_time_s"] = self.elapsed_before + time.time() - self.start_time
                    metrics_file.write(strict_json.dumps(metrics) + "\n")
                    metrics_file.flush()
                    for listener in self.listeners:
                        listener(metrics)
                    self._progress(metrics)
                    self._check_divergence(metrics)
                    if self.iteration % cfg.checkpoint_every == 0:
                        self.save()
                    norm = metrics.get("normalized_return")
                    if norm is not None:
                        self.best_normalized = max(self.best_normalized, norm)
                        if cfg.stop_at_normalized_return > 0 and norm >= cfg.stop_at_normalized_return:
                            self.log(f"reached normalized return {norm:.3f} >= {cfg.stop_at_normalized_return}: stopping")
                            stopped_early = True
                            break
            self.save()
            final_eval = self.held_out_evaluation()
        finally:
            self.engine.close()
        summary = {
            "algo": cfg.algo, "env": cfg.env.id, "seed": cfg.seed, "env_steps": self.engine.env_steps,
            "iterations": self.iteration, "stopped_early": stopped_early,
            "wall_time_s": self.elapsed_before + time.time() - self.start_time,
            "demonstrator_return": self.info.demonstrator_return, "random_return": self.info.random_return,
            "num_demos": self.demo.num_episodes, **self.last_eval, FINAL_EVAL_KEY: final_eval,
        }
        self.folder.write_summary(summary)
        return summary

    def _stop(self, fault: EngineFault) -> None:
        """End the run on an engine fault with a checkpoint: of this moment if the learners are intact,
        else the last periodic one; one line says why and how to go on."""
        if fault.state_intact:
            self.save()
        if self.saved_iteration is None:
            where = "no checkpoint was written yet: start the run again"
        else:
            where = (f"the checkpoint in {self.out_dir} holds iteration {self.saved_iteration}: "
                     f"`vgaifoso train --resume {self.out_dir}` continues from it")
        raise RunStopped(f"stopped in iteration {self.iteration + 1}: {fault}; {where}") from None

    def _check_divergence(self, metrics: dict[str, float]) -> None:
        """Count iterations in a row with an undone update; past the limit, checkpoint and stop. The
        undone updates left the state as it was, so the checkpoint holds the last good state."""
        skipped = [learner for learner, key in SKIPPED_KEYS.items() if metrics.get(key)]
        if not skipped:
            self.consecutive_skipped = 0
            return
        self.consecutive_skipped += 1
        reasons = "; ".join(str(metrics.get(SKIP_REASON_KEYS[learner], "?"))
                            for learner in skipped)
        self.log(f"iteration {self.iteration}: undid the {', '.join(skipped)} update ({reasons}); "
                 f"{self.consecutive_skipped} in a row of at most {self.cfg.max_consecutive_skipped_updates}")
        if self.consecutive_skipped >= self.cfg.max_consecutive_skipped_updates:
            self.save()
            raise TrainingDiverged(
                f"training diverged: {self.consecutive_skipped} iterations in a row had to undo a learner update "
                f"for a non-finite loss or gradient (last: {reasons}). The checkpoint in {self.out_dir} holds "
                "the last good state; lower the learning rates or enable discriminator.gradient_penalty, "
                "then --resume it")

    def _progress(self, m: dict[str, float]) -> None:
        cfg = self.cfg
        elapsed = self.elapsed_before + time.time() - self.start_time
        rate = m["env_steps"] / max(elapsed, 1e-9)
        eta = (cfg.num_iterations * cfg.batch_steps - m["env_steps"]) / max(rate, 1e-9)
        parts = [f"it {self.iteration}/{cfg.num_iterations}", f"steps {m['env_steps']}", *progress_parts(m)]
        parts += [f"{rate:.0f} steps/s", f"elapsed {_fmt_duration(elapsed)}", f"eta {_fmt_duration(eta)}"]
        self.log(" | ".join(parts))

    # -- checkpoints -----------------------------------------------------------------------------

    def save(self) -> None:
        """Full state for resuming, and the policy alone (small) for evaluation."""
        start = time.perf_counter()
        save_checkpoint(self.folder.checkpoint, {
            "config": config_mod.to_dict(self.cfg),
            "iteration": self.iteration,
            "wall_time_s": self.elapsed_before + time.time() - self.start_time,
            "engine": self.engine.state_dict(),
            "run_info": {"demonstrator_return": self.info.demonstrator_return, "random_return": self.info.random_return},
        })
        save_policy(self.folder.policy, self.engine.policy, self.cfg, self.info, self.engine.env_steps)
        self.saved_iteration = self.iteration
        self._checkpoint_seconds = time.perf_counter() - start

    def restore(self, tree: dict) -> None:
        """Continue from a checkpoint; metrics logged after it (by a run killed later) are dropped,
        so the curve continues from exactly the restored iteration. The file is swapped in whole: a
        resume killed here leaves the old rows, which the next resume cuts the same way."""
        self.iteration = self.saved_iteration = int(tree["iteration"])
        self.elapsed_before = float(tree["wall_time_s"])
        self.engine.load_state_dict(tree["engine"])
        self.folder.keep_metrics_through(self.iteration)


def save_policy(path: Path, policy: Policy, cfg: TrainConfig, info: RunInfo, env_steps: int) -> None:
    save_checkpoint(path, {
        "network": policy.net.state_dict(), "obs_rms": policy.obs_rms.state_dict(), "version": policy.version,
        "state_dim": policy.obs_rms.mean.shape[0], "action_dim": policy.net.actor_log_std.shape[0],
        "config": config_mod.to_dict(cfg), "env_steps": env_steps,
        "demonstrator_return": info.demonstrator_return, "random_return": info.random_return,
    })


def load_run_policy(run_dir: Path) -> tuple[Policy, TrainConfig, dict]:
    """The latest policy of a run folder, its config and the saved fields (env steps, normalization)."""
    tree = load_checkpoint(RunFolder(run_dir).policy,
                           require=("config", "state_dim", "action_dim", "network", "obs_rms", "version"),
                           fix="evaluate another run, or train this one again (its checkpoint.pt is not read here)")
    cfg = config_mod.from_dict(tree["config"])
    policy = Policy(int(tree["state_dim"]), int(tree["action_dim"]), cfg.ppo)
    policy.net.load_state_dict(tree["network"])
    policy.obs_rms.load_state_dict(tree["obs_rms"])
    policy.version = int(tree["version"])
    return policy, cfg, tree


def load_run_reward_model(run_dir: Path) -> dict:
    """The saved state of a run's reward model (its observer, D or TCN embedder) from the run's last
    checkpoint, whichever engine wrote it: the serial trainer keeps it in its engine's tree, the Ray
    coordinator inside its reward learner's (services/learners.py)."""
    path = RunFolder(run_dir).checkpoint
    engine = load_checkpoint(path, require=("engine",), fix="read another run's checkpoint")["engine"]
    if "reward_model" in engine:
        return engine["reward_model"]
    if "reward_learner" in engine:
        return engine["reward_learner"]["model"]
    raise CheckpointError(f"checkpoint {path} holds no reward model (its engine has {sorted(engine)})")
