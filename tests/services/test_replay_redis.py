"""What only the Redis backend has: bytes from outside, shared servers, full servers, bad connections."""

from __future__ import annotations

import time

import msgpack
import numpy as np
import pytest
from lost_reply_relay import LostReplyRelay
from replay_fixtures import redis_launcher, redis_server  # noqa: F401  (pytest fixtures)
from replay_helpers import PASSWORD, free_port, fresh_run_id, interleaved, step_record

from services.replay import (
    EmbeddedStore, RedisStore, StoreAuthError, StoreFullError, StoreUnavailableError, encode_record, open_store,
)


@pytest.fixture
def store(redis_server):
    s = RedisStore(redis_server.url, fresh_run_id(), 1000)
    yield s
    s.clear()
    s.close()


def record_key(store: RedisStore, episode_id: str, t: int) -> str:
    return f"vgaifoso:{{{store.run_id}}}:rec:{episode_id}:{t}"


def test_corrupt_records_are_rejected_counted_and_skipped(store, redis_server):
    run = store.run_id
    store.put([step_record(run, 0, t, 0, t) for t in range(10)])
    wrong_schema = msgpack.unpackb(encode_record(step_record(run, 0, 7, 0, 7)))
    wrong_schema["schema"] = 2
    with redis_server.client() as raw:
        raw.set(record_key(store, "0-0", 5), b"\xc1\x00garbage bytes")
        raw.set(record_key(store, "0-0", 7), msgpack.packb(wrong_schema))
        raw.delete(record_key(store, "0-0", 8))
        raw.hset(record_key(store, "0-0", 8), "not", "a string")  # wrong Redis type
        raw.set(record_key(store, "0-0", 9), encode_record(step_record(run, 0, 2, 0, 2)))  # valid, wrong key
    assert store.rejected_count == 0
    got = store.get_records([("0-0", t) for t in range(10)])
    assert [t for t, g in enumerate(got) if g is None] == [5, 7, 8, 9]
    assert store.rejected_count == 3  # MGET reads a hash as absent, not as corrupt

    before = store.rejected_count
    batch = store.get_stacks([("0-0", 5), ("0-0", 6), ("0-0", 4)], 3)
    assert batch.keys == [("0-0", 6), ("0-0", 4)]
    assert batch.stacks[0, :, 0, 0, 2].tolist() == [6, 6, 6]  # t=5 corrupt: as if evicted
    assert batch.stacks[1, :, 0, 0, 2].tolist() == [2, 3, 4]
    assert store.rejected_count == before + 2

    before = store.rejected_count
    batch = store.sample_stacks(200, 3, np.random.default_rng(0))
    assert len(batch.keys) == 200  # rows that drew a corrupt record were drawn again
    assert {t for _, t in batch.keys} <= {0, 1, 2, 3, 4, 6}
    assert store.rejected_count > before


def test_run_ids_do_not_see_each_other(redis_server):
    a = RedisStore(redis_server.url, fresh_run_id(), 100)
    b = RedisStore(redis_server.url, fresh_run_id(), 100)
    try:
        a.put(interleaved(a.run_id, 10))
        assert (len(a), len(b), b.bytes_used(), b.latest_seq(0)) == (10, 0, 0, None)
        with pytest.raises(ValueError, match="empty"):
            b.sample_stacks(2, 3, np.random.default_rng(0))
        with redis_server.client() as raw:
            keys = [k.decode() for k in raw.scan_iter(match="vgaifoso:*", count=1000)]
        mine = [k for k in keys if k.startswith(f"vgaifoso:{{{a.run_id}}}:")]
        assert len(mine) == 10 + 5  # ten records and index, seq, bytes, counter, meta
        assert not any(k.startswith(f"vgaifoso:{{{b.run_id}}}:") for k in keys)
        b.clear()
        assert len(a) == 10
        a.clear()
        with redis_server.client() as raw:
            assert not list(raw.scan_iter(match=f"vgaifoso:{{{a.run_id}}}:*"))
    finally:
        a.close()
        b.close()


def test_full_server_raises_store_full_and_stays_readable(redis_launcher):
    server = redis_launcher.start(maxmemory="3mb")
    store = RedisStore(server.url, fresh_run_id(), 100_000)
    try:
        records = interleaved(store.run_id, 800, workers=2, size=64)  # 12.5 kB each, 10 MB in all
        with pytest.raises(StoreFullError, match="maxmemory"):
            for start in range(0, len(records), 50):
                store.put(records[start:start + 50])
        assert 0 < len(store) < 800
        held = len(store)
        assert len(store.sample_stacks(8, 3, np.random.default_rng(0)).keys) == 8  # reads still work
        assert len(store) == held
    finally:
        store.close()
        server.stop()


def test_unreachable_port_is_a_clear_error_without_the_password():
    port = free_port()
    started = time.monotonic()
    with pytest.raises(StoreUnavailableError) as info:
        RedisStore(f"redis://:{PASSWORD}@127.0.0.1:{port}/0", "r", 10, max_attempts=3, backoff_s=0.01)
    assert time.monotonic() - started < 5
    assert f"127.0.0.1:{port}" in str(info.value) and "3 attempts" in str(info.value)
    assert PASSWORD not in str(info.value) and PASSWORD not in repr(info.value)
    assert not isinstance(info.value, StoreAuthError)


@pytest.mark.parametrize("userinfo", [":wrong-password@", ""])
def test_wrong_or_missing_password_is_an_auth_error(redis_server, userinfo):
    with pytest.raises(StoreAuthError) as info:
        RedisStore(f"redis://{userinfo}127.0.0.1:{redis_server.port}/0", "r", 10)
    assert f"127.0.0.1:{redis_server.port}" in str(info.value)
    assert "wrong-password" not in str(info.value)


def test_auth_via_url_and_repr_hides_it(redis_server):
    s = open_store(redis_server.url, fresh_run_id(), 10)
    try:
        assert isinstance(s, RedisStore)
        assert s.put(interleaved(s.run_id, 3)) == 3
        assert PASSWORD not in repr(s) and str(redis_server.port) in repr(s)
    finally:
        s.clear()
        s.close()


def test_open_store_forms():
    assert isinstance(open_store(None, "r", 5), EmbeddedStore)
    assert isinstance(open_store("embedded", "r", 5), EmbeddedStore)
    with pytest.raises(ValueError, match="embedded.*redis://") as info:
        open_store("http://:topsecret@host:1/0", "r", 5)
    assert "topsecret" not in str(info.value)
    with pytest.raises(ValueError, match="run_id"):
        open_store(None, "a:b", 5)


def test_survives_a_server_restart(redis_launcher):
    server = redis_launcher.start()
    store = RedisStore(server.url, fresh_run_id(), 100, max_attempts=6, backoff_s=0.05)
    try:
        records = interleaved(store.run_id, 20)
        store.put(records[:10])
        server.restart()  # no persistence: the records are gone, the pooled connection is dead
        assert store.put(records[10:]) == 10
        assert len(store) == 10
        assert store.latest_seq(0) == max(r.seq for r in records[10:] if r.worker_id == 0)
        assert store.get_records([records[0].key, records[-1].key])[0] is None
        assert len(store.sample_stacks(4, 3, np.random.default_rng(0)).keys) == 4
        server.stop()
        store.max_attempts, store.backoff_s = 2, 0.01
        with pytest.raises(StoreUnavailableError, match="put"):
            store.put(interleaved(store.run_id, 3, seed=9))
    finally:
        store.close()
        server.stop()


def test_put_whose_reply_was_lost_counts_what_its_transaction_stored(redis_server):
    """The connection drops after the server applied a put's transaction but before its reply came:
    the retried put finds the records stored, stores nothing twice, and still returns them as written
    by this put (the rollout workers' records_written; a fault test once counted 145 records short)."""
    relay = LostReplyRelay(redis_server.port)
    store = RedisStore(relay.url(PASSWORD), fresh_run_id(), 1000, backoff_s=0.01)
    try:
        records = interleaved(store.run_id, 30)
        assert store.put(records[:10]) == 10
        relay.arm()
        assert store.put(records[10:]) == len(records) - 10
        assert relay.replies_dropped == 1
        assert len(store) == len(records)
        assert store.put(records[5:]) == 0  # a later put of the same records: duplicates, not counted
        held = store.get_records([r.key for r in records])
        assert [r.seq for r in held] == [r.seq for r in records]
    finally:
        store.clear()
        store.close()
        relay.close()


def test_restart_with_append_only_file_keeps_records(redis_launcher):
    server = redis_launcher.start(appendonly=True)
    store = RedisStore(server.url, fresh_run_id(), 100)
    try:
        records = interleaved(store.run_id, 30)
        store.put(records[:20])
        used = store.bytes_used()
        server.restart()
        assert (len(store), store.bytes_used()) == (20, used)
        assert store.latest_seq(1) == max(r.seq for r in records[:20] if r.worker_id == 1)
        assert store.put(records[:25]) == 5  # the first 20 are known duplicates even after the restart
        assert len(store.sample_stacks(8, 3, np.random.default_rng(0)).keys) == 8
    finally:
        store.close()
        server.stop()
