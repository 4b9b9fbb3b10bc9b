"""The replay store seen through the in-process replay's interface, so the core's reward models run
unchanged on records written by remote workers.

The core addresses frames by integer index (`PairedReplay`); the store by (episode_id, t). This view
hands out integer handles for keys as they come (an iteration's transitions, or a sample), valid
until `reset()` at the start of the next iteration.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .replay.store import Key, ReplayStore, held_chain


class _Frames:
    def __init__(self, view: StoreReplayView):
        self._view = view

    def frames(self, handles: np.ndarray) -> np.ndarray:
        return self._view.stacks(handles, 1)[:, 0]


class StoreReplayView:
    """`stacks`, `states`, `sample_indices` and `frames.frames` of `PairedReplay`, over a ReplayStore."""

    def __init__(self, store: ReplayStore, sample_stack: int):
        self.store = store
        self.sample_stack = sample_stack
        self.frames = _Frames(self)
        self.reset()

    def reset(self) -> None:
        self._keys: list[Key] = []
        self._handle: dict[Key, int] = {}
        self._states: dict[int, np.ndarray] = {}
        self._stacks: dict[tuple[int, int], np.ndarray] = {}
        self._sample: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}  # the latest sample only

    def register(self, keys: Sequence[Key]) -> np.ndarray:
        """Integer handles for keys (the same key always gets the same handle until reset)."""
        out = np.empty(len(keys), dtype=np.int64)
        for i, key in enumerate(keys):
            key = (str(key[0]), int(key[1]))
            handle = self._handle.get(key)
            if handle is None:
                handle = self._handle[key] = len(self._keys)
                self._keys.append(key)
            out[i] = handle
        return out

    def keys(self, handles: np.ndarray) -> list[Key]:
        return [self._keys[int(h)] for h in np.asarray(handles).reshape(-1)]

    def __len__(self) -> int:
        return self.store.size()

    def _remember(self, handles: np.ndarray, stack: int, stacks: np.ndarray, states: np.ndarray) -> None:
        for h, frames, state in zip(handles, stacks, states):
            self._stacks[(int(h), stack)] = frames
            self._states[int(h)] = state

    def stacks(self, handles: np.ndarray, stack: int) -> np.ndarray:
        handles = np.asarray(handles, dtype=np.int64)
        flat = handles.reshape(-1)
        if self._sample and all((int(h), stack) in self._sample for h in flat):
            out = np.stack([self._sample[(int(h), stack)][0] for h in flat])
            return out.reshape(*handles.shape, *out.shape[1:])
        missing = [int(h) for h in dict.fromkeys(flat.tolist()) if (int(h), stack) not in self._stacks]
        out = None
        if missing:
            wanted = self.keys(np.array(missing))
            stacks, states = self._read_stacks(wanted, stack)
            self._remember(np.array(missing), stack, stacks, states)
            if len(missing) == len(flat):  # all new and distinct, in order: the array read is the answer
                out = stacks
        if out is None:
            out = np.stack([self._stacks[(int(h), stack)] for h in flat])
        return out.reshape(*handles.shape, *out.shape[1:])

    def _read_stacks(self, wanted: list[Key], stack: int) -> tuple[np.ndarray, np.ndarray]:
        """Stacks for `wanted`, as the store's `get_stacks` builds them, from each record read once:
        an iteration's stacks overlap (t-1 and t-2 are other rows' newest frames), so reading frames
        and stacking here moves a third of the bytes that reading whole stacks would."""
        chain_keys = list(dict.fromkeys((ep, t - j) for ep, t in wanted for j in range(stack) if t - j >= 0))
        batch = self.store.get_stacks(chain_keys, 1)
        held = {tuple(key): i for i, key in enumerate(batch.keys)}
        gone = [key for key in wanted if key not in held]
        if gone:
            raise LookupError(
                f"{len(gone)} records of this iteration are no longer readable in the replay store (e.g. "
                f"{sorted(gone)[:3]}): evicted, as its capacity is too small for one iteration of all workers "
                f"(raise observer.fifo_capacity), lost by a restart of Redis that had acknowledged them (run it "
                f"with appendfsync always, see docs/deployment.md), or corrupt ({self.store.rejected_count} "
                f"records rejected so far)")
        rows = np.empty((len(wanted), stack), dtype=np.int64)
        for i, (ep, t) in enumerate(wanted):
            chain = held_chain(ep, t, stack, held.get)
            for j in range(stack):
                rows[i, stack - 1 - j] = chain[min(j, len(chain) - 1)]
        return batch.stacks[rows, 0], batch.states[rows[:, -1]]

    def states(self, handles: np.ndarray) -> np.ndarray:
        """States of records already read (no second read), else read now."""
        handles = np.asarray(handles, dtype=np.int64).reshape(-1)
        sampled = {h: state for (h, _), (_, state) in self._sample.items()}
        if any(int(h) not in self._states and int(h) not in sampled for h in handles):
            self.stacks(handles, 1)
        return np.stack([sampled[int(h)] if int(h) in sampled else self._states[int(h)] for h in handles])

    def sample_indices(self, batch_size: int, rng: np.random.Generator) -> np.ndarray:
        """Uniform over the records the store holds; the sample's stacks are read in the same call."""
        batch = self.store.sample_stacks(batch_size, self.sample_stack, rng)
        handles = self.register(batch.keys)
        # Kept until the next sample only: a training minibatch is read once, and an iteration's 32
        # minibatches of stacks held to its end were 150 MB of churn in the observer learner.
        self._sample = {(int(h), self.sample_stack): (frames, state)
                        for h, frames, state in zip(handles, batch.stacks, batch.states)}
        return handles
