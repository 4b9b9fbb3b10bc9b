"""One conformance suite for every replay store backend (embedded and Redis): same puts, same answers."""

from __future__ import annotations

import threading

import numpy as np
import pytest
from replay_fixtures import make_store, redis_launcher, redis_server  # noqa: F401  (pytest fixtures)
from replay_helpers import expected_stack, fresh_run_id, interleaved, step_record

from services.replay import EmbeddedStore, RedisStore, StepRecord, encode_record


def held_records(store, records: list[StepRecord]) -> dict:
    """The records the store still holds, by key, read back through get_records."""
    got = store.get_records([r.key for r in records])
    return {r.key: g for r, g in zip(records, got) if g is not None}


def assert_same_record(a: StepRecord, b: StepRecord) -> None:
    for name in ("run_id", "worker_id", "seq", "episode_id", "t", "log_prob", "value", "terminated",
                 "truncated", "policy_version"):
        assert getattr(a, name) == getattr(b, name), name
    np.testing.assert_array_equal(a.state, b.state)
    np.testing.assert_array_equal(a.frame, b.frame)
    assert a.state.dtype == np.float64 and a.frame.dtype == np.uint8
    if a.action is None:
        assert b.action is None
    else:
        assert b.action.dtype == np.float32
        np.testing.assert_array_equal(a.action, b.action)


def test_round_trip_of_records(make_store):
    store = make_store(100)
    records = interleaved(store.run_id, 12)
    assert store.put(records) == 12
    assert len(store) == store.size() == 12
    for sent, got in zip(records, store.get_records([r.key for r in records])):
        assert got is not None
        assert_same_record(sent, got)
    assert store.get_records([("no-such-episode", 0)]) == [None]


def test_stacks_rebuilt_within_episodes_of_interleaved_workers(make_store):
    store = make_store(1000)
    records = interleaved(store.run_id, 60, workers=3)
    for start in range(0, 60, 7):
        store.put(records[start:start + 7])
    held = {r.key: r for r in records}
    keys = [r.key for r in records]
    batch = store.get_stacks(keys, 3)
    assert batch.keys == keys
    for i, key in enumerate(keys):
        np.testing.assert_array_equal(batch.stacks[i], expected_stack(held, key, 3))
        np.testing.assert_array_equal(batch.states[i], held[key].state)
    # never across episodes or workers: worker and episode channels constant along each stack
    for channel in (0, 1):
        assert (batch.stacks[..., channel] == batch.stacks[:, -1:, ..., channel]).all()
    # padding at episode start: the stack of t=0 is the first frame three times, of t=1 first, first, t=1
    starts = [i for i, k in enumerate(keys) if k[1] == 0]
    assert starts and all((batch.stacks[i] == batch.stacks[i, 0]).all() for i in starts)
    ones = [i for i, k in enumerate(keys) if k[1] == 1]
    assert ones
    for i in ones:
        assert batch.stacks[i, :, 0, 0, 2].tolist() == [0, 0, 1]


def test_capacity_bound_evicts_oldest_first(make_store):
    capacity = 7
    store = make_store(capacity)
    records = interleaved(store.run_id, 40, workers=3, seed=1)
    for start in range(0, 40, 3):
        store.put(records[start:start + 3])
        written = records[:start + 3]
        assert len(store) == min(capacity, len(written))
        held = held_records(store, written)
        assert list(held) == [r.key for r in written[-capacity:]]  # exactly the newest, in order
    held = held_records(store, records)
    keys = list(held)
    batch = store.get_stacks(keys, 3)
    assert batch.keys == keys
    reached_evicted = 0
    for i, key in enumerate(keys):
        np.testing.assert_array_equal(batch.stacks[i], expected_stack(held, key, 3))
        episode_id, t = key
        if t >= 1 and (episode_id, t - 1) not in held:
            reached_evicted += 1  # its older frames were evicted: the oldest held is repeated
            assert (batch.stacks[i] == batch.stacks[i, -1]).all()
    assert reached_evicted > 0


def test_a_batch_larger_than_capacity_keeps_its_newest_records(make_store):
    store = make_store(4)
    records = interleaved(store.run_id, 10)
    store.put(records)
    assert len(store) == 4
    assert list(held_records(store, records)) == [r.key for r in records[-4:]]


def test_per_worker_seq_and_duplicate_batches(make_store):
    store = make_store(100)
    records = interleaved(store.run_id, 12, workers=3)
    assert store.latest_seq(0) is None
    assert store.put(records[:6]) == 6
    assert [store.latest_seq(w) for w in range(3)] == [1, 1, 1]
    size, used = len(store), store.bytes_used()
    assert store.put(records[:6]) == 0  # a re-sent batch (its first reply lost): nothing doubles
    assert (len(store), store.bytes_used()) == (size, used)
    assert store.put(records[3:9]) == 3  # overlapping: only the new half counts
    assert [store.latest_seq(w) for w in range(3)] == [2, 2, 2]
    assert len(store) == 9


def test_bad_batches_are_refused_whole(make_store):
    store = make_store(100)
    run = store.run_id
    store.put([step_record(run, 0, 0, 0, 0), step_record(run, 0, 1, 0, 1)])
    before = (len(store), store.bytes_used(), store.latest_seq(0))
    with pytest.raises(ValueError, match="seq"):
        store.put([step_record(run, 1, 5, 0, 0), step_record(run, 1, 4, 0, 1)])
    with pytest.raises(ValueError, match="run"):
        store.put([step_record("another-run", 0, 2, 0, 2)])
    with pytest.raises(ValueError, match="unique"):  # an episode id reused by a newer seq
        store.put([step_record(run, 0, 2, 0, 2), step_record(run, 0, 3, 0, 1)])
    with pytest.raises(ValueError, match="8x8x3|16x16x3"):
        store.put([step_record(run, 0, 2, 0, 2, size=16)])
    assert (len(store), store.bytes_used(), store.latest_seq(0)) == before


def test_sample_stacks_shapes_and_states_match_frames(make_store):
    store = make_store(500)
    records = interleaved(store.run_id, 90, workers=3, size=64)
    store.put(records)
    held = {r.key: r for r in records}
    batch = store.sample_stacks(32, 3, np.random.default_rng(0))
    assert batch.stacks.shape == (32, 3, 64, 64, 3) and batch.stacks.dtype == np.uint8
    assert batch.states.shape == (32, 4) and batch.states.dtype == np.float64
    assert len(batch.keys) == 32
    newest = batch.stacks[:, -1, 0, 0, :].astype(np.float64)  # (worker, episode, t) of the newest frame
    np.testing.assert_array_equal(newest, batch.states[:, :3])
    for i, key in enumerate(batch.keys):
        np.testing.assert_array_equal(batch.stacks[i], expected_stack(held, key, 3))
    one = store.sample_stacks(5, 1, np.random.default_rng(1))
    assert one.stacks.shape == (5, 1, 64, 64, 3)


def test_sampling_is_uniform_over_what_is_held(make_store):
    store = make_store(20)
    records = interleaved(store.run_id, 30)
    store.put(records)
    keys = store.sample_keys(4000, np.random.default_rng(2))
    held = {r.key for r in records[-20:]}
    counts = {k: 0 for k in held}
    for key in keys:
        counts[key] += 1  # KeyError if an evicted record were drawn
    assert min(counts.values()) > 120 and max(counts.values()) < 290  # 200 expected each


def test_empty_store(make_store):
    store = make_store(10)
    with pytest.raises(ValueError, match="empty"):
        store.sample_stacks(4, 3, np.random.default_rng(0))
    with pytest.raises(ValueError, match="empty"):
        store.sample_keys(4, np.random.default_rng(0))
    batch = store.get_stacks([("0-0", 0)], 3)
    assert batch.stacks.shape[:2] == (0, 3) and batch.keys == []


def test_bytes_used_grows_and_shrinks(make_store):
    store = make_store(3)
    run = store.run_id
    assert store.bytes_used() == 0
    sizes = []
    for t in range(1, 4):  # records with actions, a little larger than reset records
        store.put([step_record(run, 0, t, 0, t)])
        sizes.append(store.bytes_used())
    assert sizes[0] > 0 and sizes[0] < sizes[1] < sizes[2]
    for seq, episode in zip(range(4, 7), range(1, 4)):  # reset records evict the larger ones
        store.put([step_record(run, 0, seq, episode, 0)])
        assert store.bytes_used() < sizes[-1]
        sizes.append(store.bytes_used())
    assert sizes[3] > sizes[4] > sizes[5] and len(store) == 3
    store.clear()
    assert (store.bytes_used(), len(store), store.latest_seq(0)) == (0, 0, None)


def test_concurrent_writers_keep_the_store_consistent(make_store):
    """Three writer threads (for Redis, three clients) filling past capacity: bound and bookkeeping hold."""
    first = make_store(150)
    stores = [first] if isinstance(first, EmbeddedStore) else [first] + [make_store(150, first.run_id) for _ in range(2)]
    records = interleaved(first.run_id, 360, workers=3)
    by_worker = [[r for r in records if r.worker_id == w] for w in range(3)]

    def write(w: int) -> None:
        store = stores[w % len(stores)]
        for start in range(0, len(by_worker[w]), 10):
            store.put(by_worker[w][start:start + 10])

    threads = [threading.Thread(target=write, args=(w,)) for w in range(3)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert len(first) == 150
    assert [first.latest_seq(w) for w in range(3)] == [119, 119, 119]
    held = held_records(first, records)
    assert len(held) == 150
    if isinstance(first, RedisStore):
        assert first.bytes_used() == sum(len(encode_record(r)) for r in held.values())
    batch = first.get_stacks(list(held), 3)
    for i, key in enumerate(batch.keys):
        np.testing.assert_array_equal(batch.stacks[i], expected_stack(held, key, 3))


def test_backends_agree_on_samples(redis_server):
    """Same puts and seed: the same keys and stacks from both backends."""
    run_id = fresh_run_id()
    embedded, remote = EmbeddedStore(50, run_id), RedisStore(redis_server.url, run_id, 50)
    try:
        records = interleaved(run_id, 80, workers=2)
        for store in (embedded, remote):
            for start in range(0, 80, 9):
                store.put(records[start:start + 9])
        a = embedded.sample_stacks(64, 3, np.random.default_rng(5))
        b = remote.sample_stacks(64, 3, np.random.default_rng(5))
        assert a.keys == b.keys
        np.testing.assert_array_equal(a.stacks, b.stacks)
        np.testing.assert_array_equal(a.states, b.states)
        assert embedded.sample_keys(10, np.random.default_rng(6)) == remote.sample_keys(10, np.random.default_rng(6))
    finally:
        remote.clear()
        remote.close()


@pytest.mark.parametrize("cls_name", ["EmbeddedStore", "RedisStore", "RemoteStore"])
def test_every_store_client_offers_the_calls_the_roles_make(cls_name):
    """Both backends and the store actor's forwarding client define each member of `StoreClient`
    with the same parameters (checked on the classes: no Ray or Redis needed to read them)."""
    import inspect

    from services.replay.actor import RemoteStore
    from services.replay.store import StoreClient

    cls = {"EmbeddedStore": EmbeddedStore, "RedisStore": RedisStore, "RemoteStore": RemoteStore}[cls_name]
    members = [n for n in vars(StoreClient) if not n.startswith("_")]
    assert {"put", "latest_seq", "get_stacks", "rejected_count", "close"} <= set(members)
    for name in members + list(StoreClient.__annotations__):
        assert hasattr(cls, name), name
        wanted = getattr(StoreClient, name, None)
        if inspect.isfunction(wanted):
            assert list(inspect.signature(getattr(cls, name)).parameters) == list(inspect.signature(wanted).parameters), name
        elif isinstance(wanted, property):
            assert isinstance(inspect.getattr_static(cls, name), property), name
