"""Thin Ray actors around the plain roles (the replay store's own actor: services/replay/actor.py).

Each actor holds one role object and forwards calls to it; all logic lives in the roles. Rollout
workers are restarted by Ray when they die (`max_restarts=-1`); the coordinator notices the failed
call, counts the restart, and asks the new incarnation again. The learners are not: their weights and
optimizers live only in their memory, so a new process would start from nothing; a dead learner ends
the run with a checkpoint instead (vgaifoso_core/faults.py).

Resources: a rollout worker reserves one CPU (it works the whole time); the learners reserve none,
since they run while the workers wait for the next weights (the phases alternate), and otherwise
a 2-core machine could not place 2 workers and 3 learners at all. Learners take a GPU share where the
cluster has GPUs (`coordinator.gpus_per_learner`).
"""

from __future__ import annotations

import json
import os
from typing import Any

import numpy as np
import ray

from .learners import ObserverLearner, PolicyLearner, RewardLearner
from .replay.actor import StoreSpec
from .rollout_worker import RolloutWorker

# What every Ray process must see before it imports MuJoCo (docs/background.md, headless rendering).
FORWARDED_ENV = ("MUJOCO_GL", "PYOPENGL_PLATFORM", "VGAIFOSO_CACHE", "VGAIFOSO_EXPERTS")


ACTOR_MALLOC_ENV = {"MALLOC_MMAP_THRESHOLD_": str(32 << 20), "MALLOC_TRIM_THRESHOLD_": str(64 << 20)}
"""glibc for every actor: fixed thresholds at the ceiling glibc's own adjustment reaches (mmap 32 MiB,
trim 64 MiB), so that the learners' buffers of a few megabytes (activations, gathered stacks) are reused
from the heap rather than mapped and faulted in afresh on every minibatch, and the adjustment itself
is off. At the earlier 64 KiB threshold every buffer was mapped afresh: the observer's CNN trained at
0.66 and predicted at 0.53 of its rate (1 thread, batch 128). The one larger buffer, the observer's
float input (19 MB), is reused by the observer itself (`FrameInputBuffer`): allocated per minibatch,
it grew the observer learner's heap by one such block every few iterations (the soak test saw +10-19%
in 60 s). A value already in the driver's environment or the job's is kept."""


def runtime_env() -> dict[str, Any]:
    """The driver's rendering/cache variables, and `ACTOR_MALLOC_ENV`, for every Ray process, except
    those the job's own runtime env sets already (under `ray job submit`): Ray refuses to merge two
    runtime envs that set the same variable, and the job's value is the one the user asked for."""
    job = json.loads(os.environ.get("RAY_JOB_CONFIG_JSON_ENV_VAR", "{}") or "{}").get("runtime_env") or {}
    given = job.get("env_vars") or {}
    env = {k: os.environ[k] for k in FORWARDED_ENV if k in os.environ and k not in given}
    env.update({k: os.environ.get(k, v) for k, v in ACTOR_MALLOC_ENV.items() if k not in given})
    return {"env_vars": env}


class InProcess:
    """`pid()`: which process an actor is (a new one means a restart; fault tests kill it by it)."""

    def pid(self) -> int:
        return os.getpid()


@ray.remote(num_cpus=1, max_restarts=-1, max_task_retries=0)
class RolloutWorkerActor(InProcess):
    def __init__(self, worker_id: int, cfg, store: StoreSpec, run_id: str, seed: int):
        self.worker = RolloutWorker(worker_id, cfg, store.open() if cfg.is_visual else None, run_id, seed)

    def spaces(self) -> tuple[int, int]:
        return self.worker.env_spaces

    def collect(self, steps: int, weights):
        return self.worker.collect(steps, weights)


@ray.remote(num_cpus=0)
class ObserverLearnerActor(InProcess):
    def __init__(self, cfg, state_dim: int, demo, expert_states, store: StoreSpec, seed: int):
        self.role = ObserverLearner(cfg, state_dim, demo, expert_states, store.open, seed)

    def ingest(self, keys_new, keys_t, keys_t1):
        return self.role.ingest(keys_new, keys_t, keys_t1)

    def train(self, new_states, seed: int):
        return self.role.train(new_states, seed)

    def predict_replay(self, indices):
        return self.role.predict_replay(indices)

    def predict_demo(self, indices):
        return self.role.predict_demo(indices)

    def analysis(self):
        return self.role.analysis()

    def state_dict(self):
        return self.role.state_dict()

    def load_state_dict(self, state) -> None:
        self.role.load_state_dict(state)


class ObserverActorProxy:
    """`ObserverCalls` on an `ObserverLearnerActor`: each call waits for the actor's answer."""

    def __init__(self, handle: Any):
        self._handle = handle

    def train(self, new_states, seed: int):
        return ray.get(self._handle.train.remote(new_states, seed))

    def predict_replay(self, indices):
        return ray.get(self._handle.predict_replay.remote(np.asarray(indices)))

    def predict_demo(self, indices):
        return ray.get(self._handle.predict_demo.remote(np.asarray(indices)))

    def analysis(self):
        return ray.get(self._handle.analysis.remote())

    def state_dict(self):
        return ray.get(self._handle.state_dict.remote())

    def load_state_dict(self, state) -> None:
        ray.get(self._handle.load_state_dict.remote(state))


@ray.remote(num_cpus=0)
class RewardLearnerActor(InProcess):
    def __init__(self, cfg, state_dim: int, demo, expert_states, store: StoreSpec, seed: int, observer=None):
        proxy = None if observer is None else ObserverActorProxy(observer)
        self.role = RewardLearner(cfg, state_dim, demo, expert_states, store.open, seed, observer=proxy)

    def ingest(self, keys_new, keys_t, keys_t1):
        return self.role.ingest(keys_new, keys_t, keys_t1)

    def update_and_reward(self, batch, frames=None):
        return self.role.update_and_reward(batch, frames)

    def state_dict(self):
        return self.role.state_dict()

    def load_state_dict(self, state) -> None:
        self.role.load_state_dict(state)


@ray.remote(num_cpus=0)
class PolicyLearnerActor(InProcess):
    def __init__(self, cfg, state_dim: int, action_dim: int, num_envs: int, seed: int):
        self.role = PolicyLearner(cfg, state_dim, action_dim, num_envs, seed)

    def weights(self):
        return self.role.weights()

    def update(self, batch, rewards, progress: float, absorbing_reward: float | None = None):
        return self.role.update(batch, rewards, progress, absorbing_reward)

    def state_dict(self):
        return self.role.state_dict()

    def load_state_dict(self, state) -> None:
        self.role.load_state_dict(state)
