"""The in-process replay store: a local run needs no server.

Records are kept as (read-only) StepRecord objects in a dict keyed by (episode_id, t), with a ring
of keys giving the FIFO order, so eviction and uniform sampling are O(1) per record. The semantics
(dedupe by seq, eviction, padding, the rank a uniform draw maps to) match RedisStore exactly, so
both backends draw the same keys from the same rng after the same puts.
"""

from __future__ import annotations

import threading
from collections.abc import Sequence

import numpy as np

from .records import StepRecord
from .store import (
    Key, ReplayStore, StackBatch, assemble, check_batch, check_capacity, check_run_id,
    check_sample_args, held_chain, signature, uniform_ranks,
)


def _record_bytes(rec: StepRecord) -> int:
    """Payload bytes of a record held in process (arrays and ids; object overhead left out)."""
    action = rec.action.nbytes if rec.action is not None else 0
    return rec.frame.nbytes + rec.state.nbytes + action + len(rec.run_id) + len(rec.episode_id)


class EmbeddedStore(ReplayStore):
    """Replay store in this process (the driver or one Ray actor); thread-safe, not shared across processes."""

    def __init__(self, capacity: int, run_id: str = "local"):
        self.capacity = check_capacity(capacity)
        self.run_id = check_run_id(run_id)
        self._lock = threading.Lock()
        self.clear()

    def put(self, records: Sequence[StepRecord]) -> int:
        records = list(records)
        check_batch(records, self.run_id)
        with self._lock:
            if records and self._signature is not None and signature(records[0]) != self._signature:
                raise ValueError(f"store holds {self._signature} records, batch has {signature(records[0])}")
            fresh = [r for r in records if r.seq > self._latest.get(r.worker_id, -1)]
            for rec in fresh:
                if rec.key in self._records:
                    raise ValueError(f"record {rec.key} already stored with another seq: episode ids must be unique")
            for rec in fresh:
                slot = self._next % self.capacity
                old = self._ring[slot]
                if old is not None:
                    self._bytes -= _record_bytes(self._records.pop(old))
                self._ring[slot] = rec.key
                self._records[rec.key] = rec
                self._bytes += _record_bytes(rec)
                self._latest[rec.worker_id] = rec.seq
                self._next += 1
            if fresh:
                self._signature = signature(fresh[0])
                self._frame_shape, self._state_dim = fresh[0].frame.shape, fresh[0].state.shape[0]
            return len(fresh)

    def size(self) -> int:
        return len(self._records)

    def bytes_used(self) -> int:
        return self._bytes

    def latest_seq(self, worker_id: int) -> int | None:
        return self._latest.get(worker_id)

    @property
    def rejected_count(self) -> int:
        return 0  # records never leave the process, so none can be corrupted on the way

    def sample_keys(self, n: int, rng: np.random.Generator) -> list[Key]:
        check_sample_args(n, 1)
        with self._lock:
            return self._sample_keys(n, rng)

    def _sample_keys(self, n: int, rng: np.random.Generator) -> list[Key]:
        size = len(self._records)
        if size == 0:
            raise ValueError("cannot sample from an empty replay store")
        oldest = self._next - size
        return [self._ring[(oldest + r) % self.capacity] for r in uniform_ranks(rng.random(n), size)]  # type: ignore[misc]

    def sample_stacks(self, n: int, stack: int, rng: np.random.Generator) -> StackBatch:
        check_sample_args(n, stack)
        with self._lock:
            return self._stacks(self._sample_keys(n, rng), stack)

    def get_stacks(self, keys: Sequence[Key], stack: int) -> StackBatch:
        check_sample_args(1, stack)
        with self._lock:
            return self._stacks(keys, stack)

    def _stacks(self, keys: Sequence[Key], stack: int) -> StackBatch:
        chains = [chain for episode_id, t in keys if (chain := held_chain(episode_id, t, stack, self._records.get))]
        return assemble(chains, stack, self._frame_shape, self._state_dim)

    def get_records(self, keys: Sequence[Key]) -> list[StepRecord | None]:
        with self._lock:
            return [self._records.get((episode_id, t)) for episode_id, t in keys]

    def clear(self) -> None:
        with self._lock:
            self._ring: list[Key | None] = [None] * self.capacity
            self._records: dict[Key, StepRecord] = {}
            self._latest: dict[int, int] = {}
            self._next = 0
            self._bytes = 0
            self._signature: str | None = None
            self._frame_shape: tuple[int, ...] = (0, 0, 3)
            self._state_dim = 0

    def close(self) -> None:
        self.clear()

    def __repr__(self) -> str:
        return f"EmbeddedStore(capacity={self.capacity}, run_id={self.run_id!r}, size={self.size()})"
