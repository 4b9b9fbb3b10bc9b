"""The store view reads each record once and stacks frames itself: its stacks must be exactly the
store's own `get_stacks` (episode starts, evicted older frames, interleaved workers), on both backends."""

from __future__ import annotations

import numpy as np
import pytest
from replay_fixtures import make_store, redis_launcher, redis_server  # noqa: F401  (pytest fixtures)
from replay_helpers import interleaved

from services.store_view import StoreReplayView


@pytest.mark.parametrize("stack", [1, 3, 4])
def test_view_stacks_are_the_stores_stacks(make_store, stack):
    store = make_store(40)  # fewer than the records: the oldest are evicted, cutting some chains
    records = interleaved(store.run_id, 90, workers=3)
    for start in range(0, len(records), 9):
        store.put(records[start:start + 9])
    held_keys = [r.key for r in records if store.get_records([r.key])[0] is not None]
    assert 0 < len(held_keys) <= 40
    view = StoreReplayView(store, stack)
    handles = view.register(held_keys)
    got = view.stacks(handles, stack)
    want = store.get_stacks(held_keys, stack)
    np.testing.assert_array_equal(got, want.stacks)
    np.testing.assert_array_equal(view.states(handles), want.states)
    # some rows start an episode or lost their older frames to eviction: the repeat rule was exercised
    if stack > 1:
        assert any(r.t < stack - 1 for r in records if r.key in set(held_keys))


def test_view_asks_the_store_for_each_record_once(make_store):
    store = make_store(100)
    records = interleaved(store.run_id, 60, workers=2)
    store.put(records)
    asked = []
    real = store.get_stacks
    store.get_stacks = lambda keys, stack: asked.append((list(keys), stack)) or real(keys, stack)
    view = StoreReplayView(store, 3)
    view.stacks(view.register([r.key for r in records]), 3)
    (keys, stack), = asked
    assert stack == 1 and len(keys) == len(set(keys)) == len(records)  # every frame once, not three times
