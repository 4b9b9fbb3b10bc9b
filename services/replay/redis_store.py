"""The Redis replay store: records shared by rollout workers and learners on other machines.

Layout, all under the prefix "vgaifoso:{<run_id>}:" (the braces are a Redis hash tag: a run's keys
share one cluster slot, so the scripts below stay valid on a cluster):
  rec:<episode_id>:<t>  string, the msgpack record (records.py), each frame stored once
  index                 sorted set of "<episode_id>:<t>" scored by insertion number: FIFO order,
                        and O(log n) access by rank for uniform sampling
  seq                   hash worker_id -> latest stored seq (dedupe of re-sent batches, resume)
  bytes, counter        encoded bytes held; insertions so far (the next score)
  meta                  hash: "signature" (frame shape | state size) every record must share

A put is two round trips: one reads each worker's latest seq (dedupe of a retried batch) and checks
the new keys are free; then one MULTI/EXEC transaction SETs the fresh records' bytes as native
commands and runs a script that indexes them and evicts the oldest beyond capacity, so readers see
all of a batch or none of it. A sample is a read-only script that maps uniforms to members, then one
MGET of each stack's records; a record evicted in between reads as absent (the stack is cut there,
as at an episode's start, or the row is drawn again).
The server should run with `maxmemory-policy noeviction`: Redis then refuses a write script
outright when full, which surfaces as StoreFullError instead of silently lost records.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import Any, TypeVar

import msgpack
import numpy as np
import redis
from redis.backoff import NoBackoff
from redis.exceptions import AuthenticationError, OutOfMemoryError
from redis.retry import Retry

from .records import DEFAULT_MAX_RECORD_BYTES, RecordError, StepRecord, decode_record, encode_record
from .store import (
    Key, ReplayStore, StackBatch, StoreAuthError, StoreDatabaseError, StoreFullError, StoreUnavailableError, assemble,
    check_batch, check_capacity, check_run_id, check_sample_args, signature, uniform_ranks,
)

T = TypeVar("T")

_INDEX = """#!lua
local capacity, limit = tonumber(ARGV[1]), tonumber(ARGV[2])
local sig, prefix = ARGV[3], ARGV[4]
local rows = ARGV[5] and cmsgpack.unpack(ARGV[5]) or {}
local n = #rows / 4
local index, seqs, nbytes, counter, meta = KEYS[1], KEYS[2], KEYS[3], KEYS[4], KEYS[5]
if n > 0 then
  local score = redis.call('INCRBY', counter, n) - n
  local added = 0
  for i = 0, n - 1 do
    score = score + 1
    redis.call('ZADD', index, score, rows[1 + 4 * i])
    added = added + tonumber(rows[4 + 4 * i])
    local w, s = rows[2 + 4 * i], rows[3 + 4 * i]
    if tonumber(s) > tonumber(redis.call('HGET', seqs, w) or '-1') then redis.call('HSET', seqs, w, s) end
  end
  redis.call('INCRBY', nbytes, added)
  redis.call('HSETNX', meta, 'signature', sig)
end
local size = redis.call('ZCARD', index)
local excess = math.min(size - capacity, limit)
if excess > 0 then
  local freed = 0
  for _, member in ipairs(redis.call('ZRANGE', index, 0, excess - 1)) do
    freed = freed + redis.call('STRLEN', prefix .. member)
    redis.call('UNLINK', prefix .. member)
  end
  redis.call('ZREMRANGEBYRANK', index, 0, excess - 1)
  redis.call('DECRBY', nbytes, freed)
  size = size - excess
else
  excess = 0
end
return {excess, size}
"""
"""Indexes records whose values the same transaction has just SET (the bytes never enter Lua, which
copies every argument: passing 12 kB frames through the script halved the write rate). KEYS: index,
seq, bytes, counter, meta. ARGV: capacity, eviction limit, signature, record key prefix, and
(optional) one msgpack array of the new records' rows, flat: member, worker_id, seq, value length
as strings. One argument instead of four per record: redis-py packs each argument in Python, and
1024 of them cost more than the msgpack. Evicts the oldest beyond capacity. Returns {evicted, size}."""

_RANKS = """#!lua flags=no-writes
local size = redis.call('ZCARD', KEYS[1])
local out = {}
if size == 0 then return out end
for i = 1, #ARGV do
  local rank = math.min(math.floor(tonumber(ARGV[i]) * size), size - 1)
  out[i] = redis.call('ZRANGE', KEYS[1], rank, rank)[1] or ''
end
return out
"""
"""KEYS: index. ARGV: uniforms in [0, 1), each mapped to rank floor(u * size) as uniform_ranks does.
Returns the members at those ranks ({} when the store is empty)."""

_SCRIPT_ROWS = 512
"""Rows per script call, which bounds how long one call blocks the server (about 6 MB per 512)."""

_SAMPLE_ROUNDS = 16
"""Most draws made to replace rows whose record was corrupt; a draw that finds nothing valid stops early."""


class RedisStore(ReplayStore):
    """Replay store in a Redis server, shared by any number of writer and reader processes.

    url: "redis://[:password@]host:port/db". Connection failures are retried `max_attempts` times
    with exponential backoff (base `backoff_s`, capped at `max_backoff_s`; about 5 s in all by
    default, enough for a restarting server), then raise StoreUnavailableError. Puts are safe to
    retry since they dedupe by seq. A Redis restart without persistence loses the records; the
    store carries on with new ones. Not picklable: open one per process (e.g. per Ray actor).
    """

    def __init__(
        self,
        url: str,
        run_id: str,
        capacity: int,
        *,
        max_attempts: int = 8,
        backoff_s: float = 0.05,
        max_backoff_s: float = 2.0,
        socket_timeout_s: float = 10.0,
        connect_timeout_s: float = 2.0,
        max_record_bytes: int = DEFAULT_MAX_RECORD_BYTES,
    ):
        self.capacity = check_capacity(capacity)
        self.run_id = check_run_id(run_id)
        if max_attempts < 1:
            raise ValueError(f"max_attempts must be >= 1, got {max_attempts}")
        self.max_attempts, self.backoff_s, self.max_backoff_s = max_attempts, backoff_s, max_backoff_s
        self.max_record_bytes = max_record_bytes
        self._rejected = 0
        prefix = f"vgaifoso:{{{run_id}}}:"
        self._prefix = prefix
        self._record_prefix = prefix + "rec:"
        self._keys = [prefix + name for name in ("index", "seq", "bytes", "counter", "meta")]
        # Retries are done here, per store operation, not per command inside redis-py.
        self._client = redis.Redis.from_url(
            url, socket_timeout=socket_timeout_s, socket_connect_timeout=connect_timeout_s,
            retry=Retry(NoBackoff(), 0), decode_responses=False,
        )
        kwargs = self._client.connection_pool.connection_kwargs
        self.db = int(kwargs.get("db", 0) or 0)
        self.where = f"{kwargs.get('host', kwargs.get('path', '?'))}:{kwargs.get('port', '')}/{self.db}"
        self._index_script = self._client.register_script(_INDEX)
        self._ranks_script = self._client.register_script(_RANKS)
        try:
            self._call("connect", self._client.ping)
        except BaseException:
            self._client.close()
            raise

    # -- plumbing ---------------------------------------------------------------------------------

    def _call(self, what: str, fn: Callable[[], T]) -> T:
        """fn() with bounded retries on connection errors, Redis errors mapped to store errors."""
        for attempt in range(self.max_attempts):
            try:
                return fn()
            except AuthenticationError as err:
                raise StoreAuthError(f"Redis at {self.where} refused the credentials: {str(err).rstrip('.')}; "
                                     f"give the server's password (vgaifoso train reads it from "
                                     f"$VGAIFOSO_REDIS_PASSWORD or --replay-password-file)") from None
            except OutOfMemoryError as err:
                raise StoreFullError(
                    f"Redis at {self.where} is out of memory (maxmemory reached, noeviction) during {what}: "
                    f"{err}; lower the replay capacity ({self.capacity} records) or raise maxmemory"
                ) from None
            except redis.ResponseError as err:  # after OutOfMemoryError, one of its kind
                if "DB index is out of range" not in str(err):
                    raise
                raise StoreDatabaseError(f"Redis at {self.where} has no database {self.db} (its `databases` "
                                         "setting is lower; 16 unless changed): use an index the server has, "
                                         "0 if in doubt") from None
            except (redis.ConnectionError, redis.TimeoutError) as err:
                last = err
                if attempt + 1 < self.max_attempts:
                    self.retries += 1
                    time.sleep(min(self.max_backoff_s, self.backoff_s * 2**attempt))
        raise StoreUnavailableError(
            f"cannot reach Redis at {self.where} ({what}, {self.max_attempts} attempts): {str(last).rstrip('.')}; "
            "check that the server is running and that the URL's host and port are its own"
        ) from None

    @staticmethod
    def _member(key: Key) -> str:
        return f"{key[0]}:{int(key[1])}"

    def _decode(self, value: bytes | None, episode_id: str, t: int) -> StepRecord | None:
        """The record at (episode_id, t), None if absent; corrupt ones are counted and read as absent."""
        if value is None:
            return None
        try:
            rec = decode_record(value, self.max_record_bytes)
        except RecordError:
            self._rejected += 1
            return None
        if rec.run_id != self.run_id or rec.key != (episode_id, t):
            self._rejected += 1  # a valid record under the wrong key is as useless as garbage
            return None
        return rec

    def check_room(self, records: int, record_bytes: int) -> None:
        """StoreFullError now if the server's maxmemory cannot take `records` more records of at least
        `record_bytes` each, so that a run too big for the server fails at its start, not when it fills.
        A server without maxmemory, or one that refuses INFO (ACLs), is not checked."""
        try:
            info = self._call("info", lambda: self._client.info("memory"))
        except redis.ResponseError:
            return
        limit, used = int(info.get("maxmemory", 0)), int(info.get("used_memory", 0))
        need = records * record_bytes
        if limit and used + need > limit:
            mib = 2**20
            raise StoreFullError(
                f"Redis at {self.where} has {max(limit - used, 0) / mib:.1f} MiB free under its maxmemory of "
                f"{limit / mib:.1f} MiB, but {records} records of this run take at least {need / mib:.1f} MiB: "
                "raise the server's maxmemory or lower the replay capacity (observer.fifo_capacity)")

    # -- writes -----------------------------------------------------------------------------------

    def put(self, records: Sequence[StepRecord]) -> int:
        records = list(records)
        check_batch(records, self.run_id)
        if not records:
            return 0
        sig = signature(records[0])
        blobs = [encode_record(rec, self.max_record_bytes) for rec in records]
        stored = 0
        for start in range(0, len(records), _SCRIPT_ROWS):
            chunk = slice(start, start + _SCRIPT_ROWS)
            sent: set[int] = set()
            stored += self._call("put", lambda: self._put_chunk(sig, records[chunk], blobs[chunk], sent))
        return stored

    def _put_chunk(self, sig: str, records: list[StepRecord], blobs: list[bytes], sent: set[int]) -> int:
        """Both round trips of one put; retried whole, so a retry re-reads what the first try stored.
        One writer per worker id (a restarted worker continues the dead one's seq), so no other put
        can store this worker's seqs between the two round trips. `sent`: indices of the records an
        earlier try queued in its transaction; when the server applied it but the reply was lost (the
        connection dropped after EXEC), the retry finds them stored and still counts them as stored
        by this put, which is what callers sum as records written."""
        workers = sorted({rec.worker_id for rec in records})
        members = [self._member(rec.key) for rec in records]
        names = [self._record_prefix + member for member in members]
        pipe = self._client.pipeline(transaction=False)
        pipe.hget(self._keys[4], "signature")
        pipe.hmget(self._keys[1], [str(w) for w in workers])
        pipe.exists(*names)  # one count for the batch: 0 in the common case, the per-key check below is skipped
        held, latest, held_count = pipe.execute()
        exists = [False] * len(records)
        if held_count:  # a retried put, or an id collision: which ones
            pipe = self._client.pipeline(transaction=False)
            for name in names:
                pipe.exists(name)
            exists = pipe.execute()
        if held is not None and held.decode() != sig:
            raise ValueError(f"store holds {held.decode()} records, batch has {sig}")
        last = {w: -1 if v is None else int(v) for w, v in zip(workers, latest)}
        fresh, stored_by_earlier_try = [], 0
        for i, (rec, member, blob, found) in enumerate(zip(records, members, blobs, exists)):
            if rec.seq <= last[rec.worker_id]:
                stored_by_earlier_try += i in sent  # else a duplicate of an earlier put: not counted
                continue
            if found:
                raise ValueError(f"record {member} already stored with another seq: episode ids must be unique")
            last[rec.worker_id] = rec.seq
            fresh.append((i, rec, member, blob))
        pipe = self._client.pipeline(transaction=True)
        args: list[Any] = [self.capacity, max(len(fresh), 1024), sig, self._record_prefix]
        if fresh:
            rows: list[str] = []
            for _, rec, member, blob in fresh:
                # A SET per record, not one MSET: hiredis packs a command of many large arguments
                # several times slower than the same bytes as separate commands.
                pipe.set(self._record_prefix + member, blob)
                rows += [member, str(rec.worker_id), str(rec.seq), str(len(blob))]
            args.append(msgpack.packb(rows, use_bin_type=True))
        self._index_script(keys=self._keys, args=args, client=pipe)
        sent.update(i for i, *_ in fresh)
        try:
            evicted, size = pipe.execute()[-1]
        except redis.exceptions.ExecAbortError as err:  # a queued command was refused: nothing was applied
            if "OOM" in str(err):
                raise OutOfMemoryError(str(err)) from None
            raise
        while int(size) > self.capacity:  # capacity lowered since the last writer: evict the rest
            evicted, size = self._index_script(keys=self._keys, args=args[:4])
        return len(fresh) + stored_by_earlier_try

    def clear(self) -> None:
        def wipe() -> None:
            batch: list[bytes] = []
            for key in self._client.scan_iter(match=self._prefix + "*", count=1000):
                batch.append(key)
                if len(batch) >= 1000:
                    self._client.unlink(*batch)
                    batch = []
            if batch:
                self._client.unlink(*batch)

        self._call("clear", wipe)

    # -- reads ------------------------------------------------------------------------------------

    def size(self) -> int:
        return int(self._call("size", lambda: self._client.zcard(self._keys[0])))

    def bytes_used(self) -> int:
        return int(self._call("bytes_used", lambda: self._client.get(self._keys[2])) or 0)

    def latest_seq(self, worker_id: int) -> int | None:
        value = self._call("latest_seq", lambda: self._client.hget(self._keys[1], str(int(worker_id))))
        return None if value is None else int(value)

    @property
    def rejected_count(self) -> int:
        return self._rejected

    def _read(self, members: list[str], stack: int) -> list[tuple[str, list[bytes | None]]]:
        """(member, values newest first) per row: one MGET of the rows' records per `_SCRIPT_ROWS` rows."""
        rows = []
        for start in range(0, len(members), _SCRIPT_ROWS):
            names, widths = [], []
            for member in members[start:start + _SCRIPT_ROWS]:
                episode_id, _, t_text = member.rpartition(":")
                width = min(stack, int(t_text) + 1) if t_text.isdigit() else 0
                names += [f"{self._record_prefix}{episode_id}:{int(t_text) - j}" for j in range(width)]
                widths.append(width)
            values = self._call("read", lambda: self._client.mget(names)) if names else []
            at = 0
            for member, width in zip(members[start:start + _SCRIPT_ROWS], widths):
                rows.append((member, values[at:at + width]))
                at += width
        return rows

    def _draw_members(self, uniforms: np.ndarray) -> list[str]:
        """Members at the ranks the uniforms pick, in one read-only script call per `_SCRIPT_ROWS`."""
        members: list[str] = []
        for start in range(0, len(uniforms), _SCRIPT_ROWS):
            args = [repr(float(u)) for u in uniforms[start:start + _SCRIPT_ROWS]]
            found = self._call("sample", lambda: self._ranks_script(keys=self._keys[:1], args=args))
            if not found:
                return []
            members += [m.decode("utf-8", "replace") for m in found]
        return members

    def _chains(self, rows: list[tuple[str, list[bytes | None]]]) -> list[list[StepRecord] | None]:
        """Per row, the held records newest first (None: the newest one is absent or corrupt)."""
        chains: list[list[StepRecord] | None] = []
        shape = None
        for member, values in rows:
            episode_id, _, t_text = member.rpartition(":")
            chain: list[StepRecord] = []
            if t_text.isdigit():
                t = int(t_text)
                for j, value in enumerate(values):
                    rec = self._decode(value, episode_id, t - j)
                    if rec is not None and shape is not None and (rec.frame.shape, rec.state.shape) != shape:
                        self._rejected += 1  # cannot share a batch array with the others
                        rec = None
                    if rec is None:
                        break
                    shape = (rec.frame.shape, rec.state.shape)
                    chain.append(rec)
            chains.append(chain or None)
        return chains

    def _empty_shape(self) -> tuple[tuple[int, ...], int]:
        sig = self._call("meta", lambda: self._client.hget(self._keys[4], "signature"))
        if sig is None:
            return (0, 0, 3), 0
        frame, state_dim = sig.decode().split("|")
        return tuple(int(x) for x in frame.split("x")), int(state_dim)

    def _batch(self, chains: list[list[StepRecord]], stack: int) -> StackBatch:
        frame_shape, state_dim = self._empty_shape() if not chains else ((0, 0, 3), 0)
        return assemble(chains, stack, frame_shape, state_dim)

    def sample_keys(self, n: int, rng: np.random.Generator) -> list[Key]:
        check_sample_args(n, 1)
        size = self.size()
        if size == 0:
            raise ValueError("cannot sample from an empty replay store")
        ranks = uniform_ranks(rng.random(n), size)

        def fetch() -> list[bytes]:
            pipe = self._client.pipeline(transaction=False)
            for rank in ranks:
                pipe.zrange(self._keys[0], rank, rank)
            return [found[0] if found else b"" for found in pipe.execute()]

        keys = []
        for member in self._call("sample_keys", fetch):
            episode_id, _, t = member.decode("utf-8", "replace").rpartition(":")
            if t.isdigit():
                keys.append((episode_id, int(t)))
        return keys

    def sample_stacks(self, n: int, stack: int, rng: np.random.Generator) -> StackBatch:
        check_sample_args(n, stack)
        chains: list[list[StepRecord]] = []
        for _ in range(_SAMPLE_ROUNDS):
            rows = self._read(self._draw_members(rng.random(n - len(chains))), stack)
            if not rows:
                if not chains:
                    raise ValueError("cannot sample from an empty replay store")
                break
            valid = [chain for chain in self._chains(rows) if chain is not None]
            chains += valid
            if len(chains) == n or not valid:
                break
        return self._batch(chains, stack)

    def get_stacks(self, keys: Sequence[Key], stack: int) -> StackBatch:
        check_sample_args(1, stack)
        rows = self._read([self._member(key) for key in keys], stack)
        return self._batch([chain for chain in self._chains(rows) if chain is not None], stack)

    def get_records(self, keys: Sequence[Key]) -> list[StepRecord | None]:
        keys = list(keys)
        if not keys:
            return []
        names = [self._record_prefix + self._member(key) for key in keys]
        values = self._call("get_records", lambda: self._client.mget(names))
        return [self._decode(value, key[0], int(key[1])) for value, key in zip(values, keys)]

    def close(self) -> None:
        self._client.close()

    def __repr__(self) -> str:
        return f"RedisStore(redis://{self.where}, run_id={self.run_id!r}, capacity={self.capacity})"
