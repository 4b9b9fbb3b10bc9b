"""The replay store interface shared by the embedded and Redis backends, and the factory.

Rollout workers `put` step records; learners sample (frame stack, state) batches. Each frame is
stored once, keyed by (episode_id, t), and stacks are rebuilt on read from the same episode's
frames t, t-1, ...: at an episode's start, or where older frames were already evicted, the oldest
frame held is repeated (as `vgaifoso_core.frames.FrameStore` does in process). Both backends keep
the same semantics so that one conformance suite tests them both (tests/services/).
"""

from __future__ import annotations

import re
from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from typing import NamedTuple, Protocol, TypeVar

import numpy as np

from vgaifoso_core.replay import uniform_ranks  # noqa: F401  (re-exported: the stores sample with it)

from .records import StepRecord

T = TypeVar("T")

Key = tuple[str, int]
"""(episode_id, t): the address of one record."""

RUN_ID_PATTERN = re.compile(r"[A-Za-z0-9_.\-]{1,128}")
"""Run ids become part of store keys: no separators or glob characters."""


class StoreError(RuntimeError):
    """A replay store failure that the caller cannot fix by changing its arguments."""


class StoreUnavailableError(StoreError):
    """The store's server cannot be reached (after the configured retries)."""


class StoreAuthError(StoreUnavailableError):
    """The server refused the credentials (wrong or missing password)."""


class StoreDatabaseError(StoreError):
    """The server has no database of the URL's index (its `databases` setting is lower)."""


class StoreFullError(StoreError):
    """The server refused a write for lack of memory; the store's capacity is too high for it."""


class StackBatch(NamedTuple):
    """Frame stacks with the states their newest frames show.

    stacks: uint8 [n, stack, H, W, 3], oldest frame first; states: float64 [n, state_dim];
    keys: the (episode_id, t) of each row's newest frame.
    """

    stacks: np.ndarray
    states: np.ndarray
    keys: list[Key]


def check_run_id(run_id: str) -> str:
    if not isinstance(run_id, str) or not RUN_ID_PATTERN.fullmatch(run_id):
        raise ValueError(f"run_id must match {RUN_ID_PATTERN.pattern}, got {run_id!r}")
    return run_id


def check_capacity(capacity: int) -> int:
    if isinstance(capacity, bool) or not isinstance(capacity, int) or capacity < 1:
        raise ValueError(f"capacity must be a positive int (records), got {capacity!r}")
    return capacity


def signature(rec: StepRecord) -> str:
    """Frame shape and state size, which every record of one store must share (stacks are arrays)."""
    h, w, c = rec.frame.shape
    return f"{h}x{w}x{c}|{rec.state.shape[0]}"


def check_batch(records: Sequence[StepRecord], run_id: str) -> None:
    """Reject batches that a store cannot hold consistently, before anything is written."""
    latest: dict[int, int] = {}
    keys: set[Key] = set()
    first = (records[0].frame.shape, records[0].state.shape) if records else None
    for rec in records:
        if not isinstance(rec, StepRecord):
            raise TypeError(f"put takes StepRecords, got {type(rec).__name__}")
        if rec.run_id != run_id:
            raise ValueError(f"record of run {rec.run_id!r} put into the store of run {run_id!r}")
        if rec.seq <= latest.get(rec.worker_id, -1):
            raise ValueError(f"worker {rec.worker_id}: seq {rec.seq} after {latest[rec.worker_id]} in one batch")
        latest[rec.worker_id] = rec.seq
        if rec.key in keys:
            raise ValueError(f"record {rec.key} twice in one batch")
        keys.add(rec.key)
        if (rec.frame.shape, rec.state.shape) != first:
            raise ValueError(f"records of one batch differ in frame/state shape: {signature(rec)} vs {signature(records[0])}")


def held_chain(episode_id: str, t: int, stack: int, held: Callable[[Key], T | None]) -> list[T]:
    """What `held` gives for (episode_id, t), t-1, ... newest first, for up to `stack` entries, stopping
    at the first it lacks (an evicted older frame; the episode's start). [] when t itself is lacking.
    The one chain rule behind every stack: `assemble` repeats a short chain's oldest entry."""
    chain: list[T] = []
    for older in range(t, max(t - stack, -1), -1):
        if (item := held((episode_id, older))) is None:
            break
        chain.append(item)
    return chain


def assemble(chains: list[list[StepRecord]], stack: int, frame_shape: tuple[int, ...], state_dim: int) -> StackBatch:
    """StackBatch from per-row chains of records, newest first (t, t-1, ... of one episode, as far as
    held); a chain shorter than `stack` repeats its last (oldest held) record."""
    n = len(chains)
    if n:
        frame_shape, state_dim = chains[0][0].frame.shape, chains[0][0].state.shape[0]
    stacks = np.empty((n, stack, *frame_shape), dtype=np.uint8)
    states = np.empty((n, state_dim), dtype=np.float64)
    for i, chain in enumerate(chains):
        for j in range(stack):
            stacks[i, stack - 1 - j] = chain[min(j, len(chain) - 1)].frame
        states[i] = chain[0].state
    return StackBatch(stacks, states, [chain[0].key for chain in chains])


class ReplayStore(ABC):
    """A bounded FIFO of step records, shared by writers (rollout workers) and readers (learners).

    Writes are idempotent per worker: a record whose seq is not above the worker's latest stored
    seq is a re-sent duplicate and is skipped, so a retried batch never doubles. The store evicts
    its oldest records beyond `capacity` itself.
    """

    run_id: str
    capacity: int
    # Calls this client tried again after a lost connection (Redis); its outages that met a call.
    retries: int = 0

    @abstractmethod
    def put(self, records: Sequence[StepRecord]) -> int:
        """Store a batch (atomically; Redis: per 512 records) and evict the oldest beyond capacity;
        returns the number of records this call newly stored (duplicates of earlier puts not counted;
        those of a retry whose first try was applied but unanswered are counted). A bad batch (wrong
        run id, seqs not increasing, a reused episode key, another frame shape) raises ValueError
        and stores nothing of it (Redis: of the 512-record chunk found bad on the server)."""

    @abstractmethod
    def size(self) -> int:
        """Records held."""

    def __len__(self) -> int:
        return self.size()

    @abstractmethod
    def bytes_used(self) -> int:
        """Bytes of the records held (encoded sizes for Redis; array bytes in process)."""

    @abstractmethod
    def latest_seq(self, worker_id: int) -> int | None:
        """Highest seq stored from the worker (even if since evicted); None if none yet. A restarted
        worker continues from this + 1."""

    @property
    @abstractmethod
    def rejected_count(self) -> int:
        """Records this reader refused as corrupt (they are skipped, never raised)."""

    @abstractmethod
    def sample_keys(self, n: int, rng: np.random.Generator) -> list[Key]:
        """n keys drawn uniformly (with replacement) over the records held; ValueError when empty."""

    @abstractmethod
    def sample_stacks(self, n: int, stack: int, rng: np.random.Generator) -> StackBatch:
        """n uniformly drawn frame stacks, read in one consistent snapshot; ValueError when empty.
        Rows whose record is corrupt are redrawn; only a mostly corrupt store returns fewer rows."""

    @abstractmethod
    def get_stacks(self, keys: Sequence[Key], stack: int) -> StackBatch:
        """Stacks ending at the given keys; keys no longer held (evicted) or corrupt are left out,
        so compare `batch.keys` with what was asked."""

    @abstractmethod
    def get_records(self, keys: Sequence[Key]) -> list[StepRecord | None]:
        """The records at the keys, None where not held or corrupt."""

    @abstractmethod
    def clear(self) -> None:
        """Delete every record of this run (and its seq and size bookkeeping)."""

    @abstractmethod
    def close(self) -> None:
        """Release connections; the data stays (except for the embedded store)."""

    def __enter__(self) -> ReplayStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class StoreClient(Protocol):
    """What the roles call on the run's store (rollout workers put and continue their seqs, learners'
    mirrors read an iteration's frames, both report its size and health): a `ReplayStore` in the
    process (embedded, Redis), or `actor.RemoteStore` forwarding to the store actor. Sampling is the
    backends' own (benchmarks, tests); the learners sample from their mirrors."""

    retries: int

    def put(self, records: Sequence[StepRecord]) -> int: ...
    def size(self) -> int: ...
    def bytes_used(self) -> int: ...
    def latest_seq(self, worker_id: int) -> int | None: ...
    @property
    def rejected_count(self) -> int: ...
    def get_stacks(self, keys: Sequence[Key], stack: int) -> StackBatch: ...
    def close(self) -> None: ...


def check_sample_args(n: int, stack: int) -> None:
    if n < 1 or stack < 1:
        raise ValueError(f"n and stack must be >= 1, got n={n}, stack={stack}")
