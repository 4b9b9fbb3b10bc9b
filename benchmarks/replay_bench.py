"""Write and sample throughput of the replay store backends, against raw Redis in the same run.

Records are what a rollout worker writes: one 64x64x3 frame, an 11-dim state, a 3-dim action.
Each repeat measures, back to back on one private redis-server (or --redis URL):
  raw-set     pipelined SETs of the records' encoded bytes, 256 per round trip (the write ceiling);
  put         RedisStore.put of the same records in batches of 256 (encoding, dedupe, index
              included), into a store that holds them all; `put-evict` into one of half that size;
  raw-get     pipelined GETs of 3 * 256 random records' bytes per round trip (the read ceiling);
  sample      RedisStore.sample_stacks(256, stack=3): drawn, read and decoded 3-frame stacks;
and the embedded store's put and sample for reference. Repeats alternate, medians are reported
(these machines are noisy), and the ratios are of medians from the same run.

With --aof, it measures instead what durability costs: RedisStore.put on servers with an append-only
file fsynced every second (which can lose acknowledged writes, see docs/deployment.md) and fsynced
before each reply (`appendfsync always`, which cannot), alternating, against a server without one.

    python benchmarks/replay_bench.py                     # 4096 records, 5 repeats
    python benchmarks/replay_bench.py --records 20000 --json
    python benchmarks/replay_bench.py --aof
"""

from __future__ import annotations

import argparse
import json
import secrets
import shutil
import socket
import statistics
import subprocess
import tempfile
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager, nullcontext

import numpy as np
import redis

from services.replay import StepRecord, encode_record, open_store


def make_records(run_id: str, count: int, size: int, workers: int = 4, episode_length: int = 200) -> list[StepRecord]:
    """Records of `workers` interleaved workers with random frames (incompressible, like real ones)."""
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, size=(64, size, size, 3), dtype=np.uint8)
    out = []
    for i in range(count):
        worker, step = i % workers, i // workers
        t = step % episode_length
        out.append(StepRecord(
            run_id=run_id, worker_id=worker, seq=step, episode_id=f"{worker}-{step // episode_length}", t=t,
            state=rng.standard_normal(11), frame=frames[i % 64],
            action=None if t == 0 else rng.standard_normal(3).astype(np.float32),
            log_prob=None if t == 0 else -1.0, value=None if t == 0 else 0.0,
            terminated=False, truncated=False, policy_version=0,
        ))
    return out


@contextmanager
def private_redis(appendfsync: str | None = None) -> Iterator[str]:
    """A throwaway redis-server like the deployed one (noeviction), stopped by its pid; it persists
    nothing unless `appendfsync` ("everysec", "always") turns its append-only file on."""
    binary = shutil.which("redis-server")
    if binary is None:
        raise SystemExit("redis-server not found: install it (apt-get install redis-server) or pass --redis URL")
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    password = secrets.token_hex(8)
    with tempfile.TemporaryDirectory() as directory:
        proc = subprocess.Popen(
            [binary, "--port", str(port), "--bind", "127.0.0.1", "--requirepass", password, "--maxmemory", "2gb",
             "--maxmemory-policy", "noeviction", "--save", "", "--dir", directory,
             *(["--appendonly", "no"] if appendfsync is None else ["--appendonly", "yes", "--appendfsync", appendfsync])],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )
        try:
            client = redis.Redis(port=port, password=password)
            for _ in range(500):
                try:
                    client.ping()
                    break
                except redis.ConnectionError:
                    time.sleep(0.01)
            client.close()
            yield f"redis://:{password}@127.0.0.1:{port}/0"
        finally:
            proc.terminate()
            proc.wait(timeout=10)


def rate(count: int, fn: Callable[[], None]) -> float:
    """count / seconds that fn() took."""
    start = time.perf_counter()
    fn()
    return count / (time.perf_counter() - start)


class Bench:
    """One set of records and the measurements over them; each method returns items per second."""

    def __init__(self, url: str, records: list[StepRecord], batch: int, samples: int, sample_batch: int):
        self.url, self.records, self.batch = url, records, batch
        self.samples, self.sample_batch = samples, sample_batch
        self.blobs = [encode_record(rec) for rec in records]
        self.client = redis.Redis.from_url(url)

    def raw_set(self) -> float:
        def run() -> None:
            for start in range(0, len(self.blobs), self.batch):
                pipe = self.client.pipeline(transaction=False)
                for i, blob in enumerate(self.blobs[start:start + self.batch], start):
                    pipe.set(f"raw:{i}", blob)
                pipe.execute()
        return rate(len(self.blobs), run)

    def raw_get(self) -> float:
        rng = np.random.default_rng(2)
        per_call = 3 * self.sample_batch  # the records behind one batch of 3-frame stacks

        def run() -> None:
            for _ in range(self.samples):
                pipe = self.client.pipeline(transaction=False)
                for i in rng.integers(0, len(self.blobs), per_call):
                    pipe.get(f"raw:{i}")
                pipe.execute()
        return rate(self.samples * per_call, run)

    def put(self, backend: str, capacity: int) -> tuple[float, object]:
        run_id = self.records[0].run_id
        store = open_store(backend, run_id, capacity)
        store.clear()

        def run() -> None:
            for start in range(0, len(self.records), self.batch):
                store.put(self.records[start:start + self.batch])
        return rate(len(self.records), run), store

    def sample(self, store) -> float:
        rng = np.random.default_rng(1)
        store.sample_stacks(self.sample_batch, 3, rng)  # warm-up

        def run() -> None:
            for _ in range(self.samples):
                store.sample_stacks(self.sample_batch, 3, rng)
        return rate(self.samples * self.sample_batch, run)

    def repeat(self) -> dict[str, float]:
        n = len(self.records)
        out = {"raw_set_records_per_s": self.raw_set(), "raw_get_records_per_s": self.raw_get()}
        self.client.delete(*(f"raw:{i}" for i in range(n)))
        out["put_records_per_s"], store = self.put(self.url, n)
        out["sample_stacks_per_s"] = self.sample(store)
        store.clear()
        out["put_evict_records_per_s"], store = self.put(self.url, n // 2)
        store.clear()
        store.close()
        out["embedded_put_records_per_s"], store = self.put("embedded", n)
        out["embedded_sample_stacks_per_s"] = self.sample(store)
        return out


AOF_MODES = (None, "everysec", "always")


def aof_costs(records: list[StepRecord], batch: int, repeats: int) -> dict[str, float]:
    """Median put records/s per append-only mode, each on its own server, modes alternating."""
    with private_redis() as off, private_redis("everysec") as everysec, private_redis("always") as always:
        benches = {mode: Bench(url, records, batch, samples=0, sample_batch=0)
                   for mode, url in zip(AOF_MODES, (off, everysec, always))}
        runs: dict[str | None, list[float]] = {mode: [] for mode in AOF_MODES}
        for _ in range(repeats):
            for mode, bench in benches.items():
                value, store = bench.put(bench.url, len(records))
                runs[mode].append(value)
                store.clear()
                store.close()
    return {f"put_records_per_s_aof_{mode or 'off'}": statistics.median(v) for mode, v in runs.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--redis", help="Redis URL to use instead of a private server (keys 'raw:*' are overwritten)")
    parser.add_argument("--records", type=int, default=4096)
    parser.add_argument("--batch", type=int, default=256, help="records per put")
    parser.add_argument("--samples", type=int, default=20, help="sample_stacks calls per repeat")
    parser.add_argument("--sample-batch", type=int, default=256)
    parser.add_argument("--size", type=int, default=64, help="frame height and width")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--aof", action="store_true", help="measure put with and without an append-only file")
    args = parser.parse_args()

    records = make_records(f"bench-{secrets.token_hex(4)}", args.records, args.size)
    if args.aof:
        med = aof_costs(records, args.batch, args.repeats)
        ratio = med["put_records_per_s_aof_always"] / med["put_records_per_s_aof_everysec"]
        if args.json:
            print(json.dumps({"median": med, "always_over_everysec": ratio, "args": vars(args)}, indent=2))
            return
        print(f"{args.records} records, puts of {args.batch}; median of {args.repeats} repeats, modes alternating")
        for key, value in med.items():
            print(f"  {key:36} {value:12.0f}")
        print(f"  appendfsync always / everysec        {ratio:12.2f}")
        return
    with private_redis() if args.redis is None else nullcontext(args.redis) as url:
        bench = Bench(url, records, args.batch, args.samples, args.sample_batch)
        runs = [bench.repeat() for _ in range(args.repeats)]
    med = {k: statistics.median(r[k] for r in runs) for k in runs[0]}
    record_bytes = len(bench.blobs[0])
    summary = {
        "put_over_raw_set": med["put_records_per_s"] / med["raw_set_records_per_s"],
        "put_evict_over_raw_set": med["put_evict_records_per_s"] / med["raw_set_records_per_s"],
        # a stack of 3 frames reads 3 records (fewer at an episode's start, padded)
        "sample_records_per_s": 3 * med["sample_stacks_per_s"],
        "sample_over_raw_get": 3 * med["sample_stacks_per_s"] / med["raw_get_records_per_s"],
    }
    if args.json:
        print(json.dumps({"median": med, "summary": summary, "repeats": runs, "record_bytes": record_bytes,
                          "args": vars(args)}, indent=2))
        return
    print(f"{args.records} records of {record_bytes} bytes (a {args.size}x{args.size}x3 frame), puts of {args.batch}, "
          f"{args.samples} x sample_stacks({args.sample_batch}, stack=3); median of {args.repeats} repeats")
    for key, value in med.items():
        print(f"  {key:32} {value:12.0f}")
    print(f"  put / raw SET                    {summary['put_over_raw_set']:12.2f}   (target >= 0.6)")
    print(f"  put with eviction / raw SET      {summary['put_evict_over_raw_set']:12.2f}")
    print(f"  sampled records/s                {summary['sample_records_per_s']:12.0f}   (target >= 50000)")
    print(f"  sampled records / raw GET        {summary['sample_over_raw_get']:12.2f}")


if __name__ == "__main__":
    main()
