"""A learner's own copy of the replay records it reads, so frames cross process lines once.

The rollout workers write (state, frame) records to the run's replay store; the learner that needs
frames (the observer learner for VGAIfO-SO, the discriminator learner for VGAIfO and TCN) copies an
iteration's new records into a core `PairedReplay` in one read, right after the collection, and from
then on samples minibatches, builds stacks and predicts on its own memory, exactly as the serial engine
does on its replay. A record's address changes once, from its store key (episode_id, t) to the mirror's
integer index, and the core's roles run unchanged on the mirror.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from vgaifoso_core.replay import PairedReplay

from .replay.store import Key, ReplayStore


class ReplayMirror:
    """Records of a `ReplayStore`, copied in as they arrive, held in a `PairedReplay` FIFO."""

    def __init__(self, store: ReplayStore, capacity: int, frame_shape: tuple[int, int, int], state_dim: int):
        self.store = store
        self.replay = PairedReplay(capacity, frame_shape, state_dim)
        self._index: dict[Key, int] = {}  # key -> global index in the mirror, for records still held

    def __len__(self) -> int:
        return len(self.replay)

    def ingest(self, keys: Sequence[Key]) -> int:
        """Copy the records `keys` in, in the order given (the workers' frame order), in one store read.
        A record links to its episode's previous frame where the mirror holds it, so stacks follow the
        episode; keys already held are skipped, and so are records the store cannot give (evicted, or
        corrupt: the store counts those), which `indices` then refuses. Returns how many were added."""
        wanted = [key for key in dict.fromkeys((str(ep), int(t)) for ep, t in keys) if key not in self._index]
        if not wanted:
            return 0
        batch = self.store.get_stacks(wanted, 1)
        row = {tuple(key): i for i, key in enumerate(batch.keys)}
        added = 0
        for key in wanted:
            i = row.get(key)
            if i is None:
                continue
            added += 1
            episode, t = key
            previous = self._index.get((episode, t - 1)) if t > 0 else None
            self._index[key] = self.replay.add(batch.stacks[i, 0], batch.states[i], previous=previous)
        oldest = self.replay.frames.oldest
        if len(self._index) > 2 * self.replay.capacity:  # forget keys whose frames the FIFO overwrote
            self._index = {key: idx for key, idx in self._index.items() if idx >= oldest}
        return added

    def indices(self, keys: Sequence[Key]) -> np.ndarray:
        """The mirror's global indices of records it holds (LookupError naming the fix for any it lacks)."""
        oldest = self.replay.frames.oldest
        out = np.empty(len(keys), dtype=np.int64)
        missing: list[Key] = []
        for i, (episode, t) in enumerate(keys):
            idx = self._index.get((str(episode), int(t)))
            if idx is None or idx < oldest:
                missing.append((str(episode), int(t)))
                idx = -1
            out[i] = idx
        if missing:
            raise LookupError(
                f"{len(missing)} records of this iteration are no longer readable in the replay store (e.g. "
                f"{sorted(missing)[:3]}): evicted, as its capacity is too small for one iteration of all workers "
                f"(raise observer.fifo_capacity), lost by a restart of Redis that had acknowledged them (run it "
                f"with appendfsync always, see docs/deployment.md), or corrupt ({self.store.rejected_count} "
                f"records rejected so far)")
        return out
