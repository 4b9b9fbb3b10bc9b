"""The embedded replay store in a Ray actor of its own, and how every process reaches the run's store.

Kept apart from the learner actors (services/actors.py) so that the store's process imports neither
torch nor MuJoCo: one process fewer to load them while a run starts.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

import ray

from .embedded import EmbeddedStore
from .factory import open_store
from .store import StoreClient


@ray.remote(num_cpus=0)
class ReplayActor:
    """The embedded store, in one actor, so workers and learners in other processes share it. Not
    restarted when it dies: a new one would be empty, and the records of the iteration under way and
    the seqs the workers continue from would be gone; the run ends with a checkpoint instead."""

    def __init__(self, capacity: int, run_id: str):
        self.store = EmbeddedStore(capacity, run_id)

    def put(self, records) -> int:
        return self.store.put(records)

    def size(self) -> int:
        return self.store.size()

    def bytes_used(self) -> int:
        return self.store.bytes_used()

    def latest_seq(self, worker_id: int) -> int | None:
        return self.store.latest_seq(worker_id)

    def rejected(self) -> int:
        return self.store.rejected_count

    def pid(self) -> int:
        return os.getpid()

    def get_stacks(self, keys, stack: int):
        return self.store.get_stacks(keys, stack)


class RemoteStore:
    """The store client (`store.StoreClient`) the roles use, its calls forwarded to a `ReplayActor`."""

    retries = 0  # Ray's calls are not retried: a dead store actor ends the run (vgaifoso_core/faults.py)

    def __init__(self, handle: Any):
        self._handle = handle

    def put(self, records) -> int:
        return ray.get(self._handle.put.remote(list(records)))

    def size(self) -> int:
        return ray.get(self._handle.size.remote())

    def bytes_used(self) -> int:
        return ray.get(self._handle.bytes_used.remote())

    def latest_seq(self, worker_id: int) -> int | None:
        return ray.get(self._handle.latest_seq.remote(worker_id))

    @property
    def rejected_count(self) -> int:
        return ray.get(self._handle.rejected.remote())

    def get_stacks(self, keys, stack):
        return ray.get(self._handle.get_stacks.remote(list(keys), stack))

    def close(self) -> None:
        pass


def start_replay_actor(capacity: int, run_id: str) -> tuple[Any, "StoreSpec"]:
    """The run's `ReplayActor`, and the spec by which the other processes reach it: by its name, not its
    handle. A handle among a restartable actor's constructor arguments (the rollout workers') is an
    object in the store to Ray, which then logs an error at every worker's start that a restart may fail
    (ray-project/ray#53727); a name is a plain string, and a restarted worker looks the store up anew."""
    name = f"vgaifoso-replay-{run_id}"
    handle = ReplayActor.options(name=name).remote(capacity, run_id)
    return handle, StoreSpec(None, run_id, capacity, actor_name=name)


@dataclass(frozen=True)
class StoreSpec:
    """How a process reaches the run's replay store: a Redis URL, or the name of its `ReplayActor`."""

    url: str | None
    run_id: str
    capacity: int
    actor_name: str | None = None

    def open(self) -> StoreClient:
        if self.url is None:
            return RemoteStore(ray.get_actor(self.actor_name))
        return open_store(self.url, self.run_id, self.capacity)
