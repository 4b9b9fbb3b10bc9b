"""The distributed engine: Ray rollout workers, the replay store, learner actors, weight broadcast.

Per iteration: each worker steps its envs with the newest policy weights it was sent, writes (state,
frame) records to the store and returns its PPO share with the records' keys; the learner that needs
frames copies the iteration's new records from the store once (`ingest`); the observer learner trains
on its copy, then (frozen) predicts states for the discriminator learner, which trains and rewards the
batch; the policy learner runs PPO and returns version v+1, which goes out with one `ray.put`.

`TrainConfig.schedule` says how collection and learning take turns: "strict" waits for the learners
before the next collection (the paper's Algorithm 1); "overlap" sends the workers off on iteration k+1
with the weights of iteration k as soon as iteration k's batch is in, so they collect while the learners
learn, and PPO learns from actions one version old (`policy_lag`, with the log-probs they were taken
with). The engine offers the `SerialEngine` interface, so `ImitationTrainer`'s loop (evaluation, logs,
checkpoints, stopping) is the same in both modes.
"""

from __future__ import annotations

import sys
import time
import uuid
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import ray
import torch

from vgaifoso_core.config import TrainConfig
from vgaifoso_core.demos import DemoVideo, ExpertStates
from vgaifoso_core.envs import PairedEnv
from vgaifoso_core.algorithms import algorithm
from vgaifoso_core.faults import EngineFault
from vgaifoso_core.imitation import ABSORBING_REWARD_KEY
from vgaifoso_core.ppo import Policy, PPOBatch
from vgaifoso_core.replay import store_capacity
from vgaifoso_core.seeding import RoleSeeds
from vgaifoso_core.trainer import rollout_metrics

from .actors import ObserverLearnerActor, PolicyLearnerActor, RewardLearnerActor, RolloutWorkerActor, runtime_env
from .replay.actor import StoreSpec, start_replay_actor
from .replay.store import StoreError
from .learners import TransitionBatch
from .rollout_worker import WorkerBatch


@dataclass(frozen=True)
class RuntimeOptions:
    """Where and how wide the run is; apart from TrainConfig because it does not change the algorithm."""

    # Ray address to join (None: start a local Ray).
    address: str | None = None
    # Replay store: None for the embedded store (in a Ray actor), or a redis:// URL.
    replay: str | None = None
    # Rollout worker actors.
    workers: int = 2
    # Envs per worker (all workers together step workers * envs_per_worker envs).
    envs_per_worker: int = 2
    # Run id: namespaces the replay store's keys.
    run_id: str = ""

    def __post_init__(self) -> None:
        if self.workers < 1 or self.envs_per_worker < 1:
            raise ValueError("--workers and --envs-per-worker must be at least 1")


LOCAL_RAY_SYSTEM_CONFIG = {"task_events_max_num_task_in_gcs": 1000}
"""For a Ray this process starts: Ray's GCS keeps the events of the last 100,000 tasks by default,
and an iteration makes about 45 actor calls, so over a 30-minute soak the GCS grew 35% (50 -> 68 MiB)
and would go on for days; the last 1000 are plenty for `ray list tasks` on a training service. A
cluster someone else started keeps its own settings (docs/deployment.md)."""


def ensure_ray(address: str | None) -> bool:
    """Join or start Ray; returns whether this call started it (then `close` shuts it down)."""
    if ray.is_initialized():
        return False
    def init(**system_config) -> None:
        ray.init(address=address, runtime_env=runtime_env(), include_dashboard=False, log_to_driver=True,
                 configure_logging=False, **system_config)

    try:
        init(_system_config=LOCAL_RAY_SYSTEM_CONFIG)
    except ValueError as err:  # joining a running cluster (an address, $RAY_ADDRESS, or one found locally)
        if "existing cluster" not in str(err):
            raise
        init()
    return True


def gpus_per_learner(cluster_gpus: float, learners: int) -> float:
    """A GPU per learner where there are enough, else an equal share, so that all learners fit on
    a single-GPU machine; none on a CPU cluster. Rollout workers never take one (MuJoCo steps on
    the CPU; with MUJOCO_GL=egl, rendering uses the GPU without reserving it)."""
    return min(1.0, cluster_gpus / learners) if cluster_gpus >= 1 else 0.0


def cpus_per_worker(cluster_cpus: float, workers: int) -> float:
    """One CPU per rollout worker, or an equal share where the cluster has fewer CPUs than workers
    (an actor that cannot be placed would make the first call wait forever)."""
    return min(1.0, cluster_cpus / workers)


class RayEngine:
    """Algorithm 1 spread over Ray actors; same interface as `vgaifoso_core.trainer.SerialEngine`."""

    def __init__(self, cfg: TrainConfig, demo: DemoVideo, expert_states: ExpertStates | None, device: torch.device,
                 runtime: RuntimeOptions, log=None):
        self.log = log or (lambda line: print(line, file=sys.stderr, flush=True))
        if cfg.observer.joint_weight > 0:
            raise ValueError("observer.joint_weight trains the observer and the discriminator in one process, "
                             "and on Ray they are separate learner actors: run it with --serial")
        self.runtime = runtime
        self.started_ray = ensure_ray(runtime.address)
        self.run_id = runtime.run_id or uuid.uuid4().hex[:12]
        worker_cfg = replace(cfg, env=replace(cfg.env, num_envs=runtime.envs_per_worker))
        self.cfg = replace(cfg, env=replace(cfg.env, num_envs=runtime.workers * runtime.envs_per_worker))
        capacity = store_capacity(self.cfg)
        self._replay_actor = None
        self.store = StoreSpec(runtime.replay, self.run_id, capacity)
        if runtime.replay is None and cfg.is_visual:
            self._replay_actor, self.store = start_replay_actor(capacity, self.run_id)
        resources = ray.cluster_resources()
        cpus = cpus_per_worker(resources.get("CPU", 1), runtime.workers)
        seeds = RoleSeeds.of(cfg.seed)
        self.workers = [RolloutWorkerActor.options(num_cpus=cpus).remote(i, worker_cfg, self.store, self.run_id,
                                                                          seeds.worker(i))
                        for i in range(runtime.workers)]
        # The spaces from an env of the driver's own (no renderer), so that the learners start beside the
        # workers instead of after them: every actor imports torch and MuJoCo as it starts.
        with PairedEnv(cfg.env, seed=cfg.seed, render=False) as probe:
            self.state_dim, self.action_dim = probe.state_dim, probe.action_dim
        algo = algorithm(cfg.algo)
        gpus = gpus_per_learner(resources.get("GPU", 0), algo.learners)
        self.policy_learner = PolicyLearnerActor.options(num_gpus=gpus).remote(
            self.cfg, self.state_dim, self.action_dim, self.cfg.env.num_envs, seeds.policy)
        # VGAIfO-SO's observer is a learner of its own; the discriminator learner asks it for predictions.
        self.observer_learner = None
        if algo.has_observer:
            self.observer_learner = ObserverLearnerActor.options(num_gpus=gpus).remote(
                self.cfg, self.state_dim, demo, expert_states, self.store, seeds.observer)
        self.reward_learner = RewardLearnerActor.options(num_gpus=gpus).remote(
            self.cfg, self.state_dim, demo, expert_states, self.store, seeds.reward, self.observer_learner)
        self.weights = ray.get(self.policy_learner.weights.remote())
        self.worker_pids = ray.get([w.pid.remote() for w in self.workers])
        spaces = ray.get(self.workers[0].spaces.remote())
        assert spaces == (self.state_dim, self.action_dim), f"workers' env spaces {spaces} are not the driver's"
        self.acting = Policy(self.state_dim, self.action_dim, cfg.ppo)
        self.acting.load_weights(self.weights)
        self.total_steps = 0
        self.actor_restarts = 0
        self.records_lost = 0
        self.worker_lag: dict[int, int] = {}
        self._next: _Collection | None = None  # the collection under way while the learners learn (overlap)
        # What the driver waits on now: "collection", "reward update" (the frames' ingest, the observer's
        # and the discriminator's updates), "policy update", or None between iterations (faults name it).
        self.phase: str | None = None

    def _stateful_actors(self) -> dict[str, Any]:
        """The actors that hold the run's state in memory only, by the name a fault gives them."""
        named = {"replay store actor": self._replay_actor, "observer learner": self.observer_learner,
                 "discriminator learner": self.reward_learner, "policy learner": self.policy_learner}
        return {name: actor for name, actor in named.items() if actor is not None}

    def _fault(self, exc: BaseException, state_intact: bool) -> EngineFault:
        """The one-line fault for a call that failed: the stateful actors found dead (each is asked
        for its pid), or the replay store's own error."""
        cause = getattr(exc, "cause", None) or exc
        if isinstance(cause, StoreError):
            return EngineFault(f"the replay store failed during the {self.phase}: {cause}", state_intact)
        dead = []
        for name, actor in self._stateful_actors().items():
            try:
                ray.get(actor.pid.remote(), timeout=30)
            except (ray.exceptions.RayActorError, ray.exceptions.GetTimeoutError):
                dead.append(name)
        if not dead:  # unreachable for a while, not gone: still no way to tell what the call changed
            return EngineFault(f"a call of the {self.phase} failed ({type(cause).__name__}), though every learner "
                               "answers again", state_intact)
        return EngineFault(f"the {' and the '.join(dead)} died during the {self.phase} and cannot be restarted "
                           "with its state", state_intact)

    @property
    def policy(self) -> Policy:
        return self.acting

    @property
    def env_steps(self) -> int:
        return self.total_steps

    def _launch(self) -> "_Collection":
        """Send every worker off on one collection with the newest weights (one copy in the object store)."""
        weights_ref = ray.put(self.weights)
        steps = self.cfg.ppo.rollout_steps
        return _Collection(weights_ref, {i: w.collect.remote(steps, weights_ref) for i, w in enumerate(self.workers)})

    def _gather(self, collection: "_Collection") -> list[WorkerBatch]:
        steps = self.cfg.ppo.rollout_steps
        pending = dict(collection.refs)
        out: dict[int, WorkerBatch] = {}
        while pending:
            i, ref = pending.popitem()
            try:
                out[i] = ray.get(ref)
            except ray.exceptions.RayTaskError as exc:
                # The worker lives and its collection raised: the store refused its records, or the store
                # actor is gone. Before any learner moved, so the learners' state is the last iteration's.
                # (Checked first: such an error is also an instance of its cause, a RayActorError.)
                if isinstance(exc, (StoreError, ray.exceptions.RayActorError)):
                    raise self._fault(exc, state_intact=True) from None
                raise
            except (ray.exceptions.RayActorError, ray.exceptions.ActorUnavailableError) as exc:
                # Ray restarts the worker; records are put at the end of a collection, so its partial
                # batch never reached the store and nothing half-written is left. Ask the new one.
                self.log(f"rollout worker {i} failed its collection ({type(exc).__name__}); waiting for it")
                self._await_restart(i)
                pending[i] = self.workers[i].collect.remote(steps, collection.weights_ref)
        for i, part in out.items():
            if part.pid != self.worker_pids[i]:  # died and came back between two collections: nothing lost
                self.worker_pids[i] = part.pid
                self.actor_restarts += 1
                self.log(f"rollout worker {i} was restarted (pid {part.pid}) since the last iteration")
        return [out[i] for i in range(len(self.workers))]

    def _await_restart(self, i: int, timeout_s: float = 300.0) -> None:
        """Wait until worker i answers again; a new process is one restart, and the share of the
        iteration its predecessor was collecting is counted lost (an upper bound: it may have died
        just before the call). Calls made while Ray is still restarting it fail too; they are not
        restarts of their own."""
        deadline = time.monotonic() + timeout_s
        delay = 0.1
        while True:
            try:
                pid = ray.get(self.workers[i].pid.remote(), timeout=max(deadline - time.monotonic(), 0.1))
                break
            except (ray.exceptions.RayActorError, ray.exceptions.ActorUnavailableError,
                    ray.exceptions.GetTimeoutError) as exc:
                if time.monotonic() > deadline:
                    raise RuntimeError(f"rollout worker {i} did not come back within {timeout_s:.0f} s "
                                       f"({type(exc).__name__}); see the Ray logs of its node") from None
                time.sleep(delay)
                delay = min(2 * delay, 2.0)
        if pid != self.worker_pids[i]:
            self.worker_pids[i] = pid
            self.actor_restarts += 1
            self.records_lost += self.cfg.ppo.rollout_steps * self.runtime.envs_per_worker
            self.log(f"rollout worker {i} restarted (pid {pid}); its share of this iteration is collected again")

    def iterate(self, iteration: int) -> dict[str, float]:
        try:
            return self._iterate(iteration)
        except (ray.exceptions.RayActorError, StoreError) as exc:  # a learner or the store actor, or the store
            raise self._fault(exc, state_intact=self.phase == "collection") from None
        finally:
            self.phase = None

    def _iterate(self, iteration: int) -> dict[str, float]:
        cfg = self.cfg
        t0 = time.perf_counter()
        self.phase = "collection"
        collection, self._next = self._next or self._launch(), None
        parts = self._gather(collection)
        t1 = time.perf_counter()
        if cfg.schedule == "overlap" and iteration + 1 < cfg.num_iterations:
            self._next = self._launch()  # iteration k+1, with the weights iteration k's batch was not learned into yet
        batch, transitions = assemble(parts)
        frames_ref = None
        if cfg.is_visual:  # the frames' one trip: from the store into the learner that uses them
            owner = self.observer_learner or self.reward_learner
            frames_ref = owner.ingest.remote(transitions.keys_new, transitions.keys_t, transitions.keys_t1)
            transitions = replace(transitions, keys_t=None, keys_t1=None, keys_new=None)
        self.phase = "reward update"
        rewards, metrics = ray.get(self.reward_learner.update_and_reward.remote(transitions, frames_ref))
        rewards = rewards.reshape(batch.states.shape[0], batch.states.shape[1])
        t2 = time.perf_counter()
        acted_version = min(p.policy_version for p in parts)
        metrics["policy_lag"] = self.weights.version - acted_version
        if iteration >= cfg.discriminator.warmup_iterations:
            self.phase = "policy update"
            ppo_metrics, self.weights = ray.get(self.policy_learner.update.remote(
                batch, rewards, iteration / cfg.num_iterations, metrics.get(ABSORBING_REWARD_KEY)))
            self.acting.load_weights(self.weights)
            metrics.update({f"ppo_{k}": v for k, v in ppo_metrics.items()})
        t3 = time.perf_counter()
        self.total_steps += batch.states.shape[0] * batch.states.shape[1]
        self.worker_lag = {p.worker_id: self.weights.version - p.policy_version for p in parts}
        finished = [ep for p in parts for ep in p.finished_episodes]
        metrics.update(rollout_metrics(finished, sum(p.frames_rendered for p in parts), rewards))
        metrics.update({
            "time_rollout_s": max(p.collect_seconds for p in parts), "time_rollout_wait_s": t1 - t0,
            "time_render_s": max(p.render_seconds for p in parts),
            "time_reward_model_update_s": t2 - t1, "time_ppo_s": t3 - t2,
            "policy_version": self.weights.version, "actor_restarts": self.actor_restarts,
            "replay_records_lost": self.records_lost, "records_written": sum(p.records_written for p in parts),
            "replay_store_retries": metrics.get("replay_store_retries", 0.0) + sum(p.store_retries for p in parts),
            **{f"worker_{w}_version_lag": lag for w, lag in self.worker_lag.items()},
        })
        return metrics

    def state_dict(self) -> dict:
        return {"policy_learner": ray.get(self.policy_learner.state_dict.remote()),
                "reward_learner": ray.get(self.reward_learner.state_dict.remote()),
                "env_steps": self.total_steps, "actor_restarts": self.actor_restarts,
                "replay_records_lost": self.records_lost}

    def load_state_dict(self, tree: dict) -> None:
        ray.get(self.policy_learner.load_state_dict.remote(tree["policy_learner"]))
        ray.get(self.reward_learner.load_state_dict.remote(tree["reward_learner"]))
        self.weights = ray.get(self.policy_learner.weights.remote())
        self.acting.load_weights(self.weights)
        self._next = None  # a collection started with the weights before the restore is not this run's
        self.total_steps = int(tree["env_steps"])
        self.actor_restarts = int(tree["actor_restarts"])
        self.records_lost = int(tree["replay_records_lost"])

    def close(self) -> None:
        for actor in [*self.workers, self.policy_learner, self.reward_learner, self.observer_learner, self._replay_actor]:
            if actor is not None:
                ray.kill(actor)
        if self.started_ray:
            ray.shutdown()


@dataclass(frozen=True)
class _Collection:
    """One collection under way: each worker's pending call, and the weights it was sent."""

    weights_ref: Any
    refs: dict[int, Any]


def assemble(parts: list[WorkerBatch]) -> tuple[PPOBatch, TransitionBatch]:
    """Workers' [T, K] shares side by side as one [T, W*K] batch; transitions flattened row-major."""
    cat = lambda name: np.concatenate([getattr(p, name) for p in parts], axis=1)  # noqa: E731
    batch = PPOBatch(cat("states"), cat("next_states"), cat("actions"), cat("log_probs"), cat("values"),
                     cat("terminated"), cat("truncated"), policy_version=min(p.policy_version for p in parts))
    steps, n = batch.states.shape[:2]
    keys_t = keys_t1 = keys_new = None
    if parts[0].keys_t is not None:
        # each worker's keys are row-major over (t, its k); the batch's are row-major over (t, all envs)
        keys_t, keys_t1 = [], []
        widths = [p.states.shape[1] for p in parts]
        for t in range(steps):
            for p, k_n in zip(parts, widths):
                keys_t += p.keys_t[t * k_n:(t + 1) * k_n]
                keys_t1 += p.keys_t1[t * k_n:(t + 1) * k_n]
        keys_new = [key for p in parts for key in (p.keys_new or [])]
    transitions = TransitionBatch(
        states=batch.states.reshape(steps * n, -1), next_states=batch.next_states.reshape(steps * n, -1),
        time_index=cat("time_index").reshape(-1), terminated=batch.terminated.reshape(-1), keys_t=keys_t, keys_t1=keys_t1,
        keys_new=keys_new)
    return batch, transitions
