"""A learner's mirror of the replay store: its stacks must be exactly the store's own `get_stacks`
(episode starts, evicted older frames, interleaved workers) on both backends, with each record read
from the store once."""

from __future__ import annotations

import numpy as np
import pytest
from replay_fixtures import make_store, redis_launcher, redis_server  # noqa: F401  (pytest fixtures)
from replay_helpers import interleaved

from services.replay_mirror import ReplayMirror


def mirror_of(store, capacity: int, records) -> ReplayMirror:
    return ReplayMirror(store, capacity, records[0].frame.shape, records[0].state.shape[0])


@pytest.mark.parametrize("stack", [1, 3, 4])
def test_mirror_stacks_are_the_stores_stacks(make_store, stack):
    store = make_store(40)  # fewer than the records: the oldest are evicted, cutting some chains
    records = interleaved(store.run_id, 90, workers=3)
    mirror = mirror_of(store, 40, records)
    for start in range(0, len(records), 9):  # ingested as a learner does: each collection once it is put
        chunk = records[start:start + 9]
        store.put(chunk)
        assert mirror.ingest([r.key for r in chunk]) == len(chunk)
    held_keys = [r.key for r in records if store.get_records([r.key])[0] is not None]
    assert 0 < len(held_keys) <= 40 and len(mirror) == 40
    idx = mirror.indices(held_keys)
    want = store.get_stacks(held_keys, stack)
    np.testing.assert_array_equal(mirror.replay.stacks(idx, stack), want.stacks)
    np.testing.assert_array_equal(mirror.replay.states(idx), want.states)
    # some rows start an episode or lost their older frames to eviction: the repeat rule was exercised
    if stack > 1:
        assert any(r.t < stack - 1 for r in records if r.key in set(held_keys))


def test_mirror_reads_each_record_once(make_store):
    store = make_store(100)
    records = interleaved(store.run_id, 60, workers=2)
    store.put(records)
    asked = []
    real = store.get_stacks
    store.get_stacks = lambda keys, stack: asked.append((list(keys), stack)) or real(keys, stack)
    mirror = mirror_of(store, 100, records)
    keys = [r.key for r in records]
    assert mirror.ingest(keys) == 60
    assert mirror.ingest(keys[:10]) == 0  # held already: no second read
    (read, stack), = asked
    assert stack == 1 and sorted(read) == sorted(keys)  # every frame once, never a stack
    mirror.replay.stacks(mirror.indices(keys), 3)
    assert len(asked) == 1  # stacks are built from the mirror's own frames


def test_mirror_refuses_records_the_store_no_longer_holds(make_store):
    store = make_store(30)
    records = interleaved(store.run_id, 60, workers=1)
    store.put(records)
    mirror = mirror_of(store, 100, records)
    assert mirror.ingest([r.key for r in records[:5] + records[-5:]]) == 5  # the first five were evicted
    with pytest.raises(LookupError, match="fifo_capacity"):
        mirror.indices([r.key for r in records[:5]])
    with pytest.raises(LookupError, match="3 records"):
        mirror.indices([r.key for r in records[10:13]])  # never ingested
    np.testing.assert_array_equal(mirror.replay.states(mirror.indices([r.key for r in records[-5:]])),
                                  [r.state for r in records[-5:]])
