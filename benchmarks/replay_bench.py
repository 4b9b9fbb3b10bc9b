"""Put and sample throughput of the replay store backends, embedded and Redis, in one run.

Records are what a rollout worker writes: one 64x64x3 frame, an 11-dim state, a 3-dim action.
Puts go in batches (one script call each for Redis) into a store of half the records' count, so
the second half of the puts also evicts; sampling draws 3-frame stacks. Without --redis a private
redis-server is started on a free loopback port (and stopped by its pid at the end).

    python benchmarks/replay_bench.py                       # 4000 records, batches of 256
    python benchmarks/replay_bench.py --redis redis://:pw@127.0.0.1:6380/0 --records 20000 --json
"""

from __future__ import annotations

import argparse
import json
import secrets
import shutil
import socket
import subprocess
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager, nullcontext

import numpy as np
import redis

from services.replay import ReplayStore, StepRecord, encode_record, open_store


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


def bench(store: ReplayStore, records: list[StepRecord], batch: int, samples: int, sample_batch: int) -> dict[str, float]:
    record_mb = len(encode_record(records[0])) / 1e6
    start = time.perf_counter()
    for i in range(0, len(records), batch):
        store.put(records[i:i + batch])
    put_s = time.perf_counter() - start
    rng = np.random.default_rng(1)
    stack_mb = 3 * records[0].frame.nbytes / 1e6
    store.sample_stacks(sample_batch, 3, rng)  # warm-up (loads the script)
    start = time.perf_counter()
    for _ in range(samples):
        store.sample_stacks(sample_batch, 3, rng)
    sample_s = time.perf_counter() - start
    drawn = samples * sample_batch
    return {
        "put_records_per_s": len(records) / put_s, "put_mb_per_s": len(records) * record_mb / put_s,
        "sample_stacks_per_s": drawn / sample_s, "sample_mb_per_s": drawn * stack_mb / sample_s,
    }


@contextmanager
def private_redis() -> Iterator[str]:
    """A throwaway redis-server like the deployed one (noeviction, no persistence)."""
    binary = shutil.which("redis-server")
    if binary is None:
        raise SystemExit("redis-server not found: install it (apt-get install redis-server) or pass --redis URL")
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    password = secrets.token_hex(8)
    with tempfile.TemporaryDirectory() as directory:
        proc = subprocess.Popen(
            [binary, "--port", str(port), "--bind", "127.0.0.1", "--requirepass", password, "--maxmemory", "1gb",
             "--maxmemory-policy", "noeviction", "--save", "", "--appendonly", "no", "--dir", directory],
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--redis", help="Redis URL to use instead of a private server")
    parser.add_argument("--records", type=int, default=4000)
    parser.add_argument("--batch", type=int, default=256, help="records per put")
    parser.add_argument("--samples", type=int, default=20, help="sample_stacks calls")
    parser.add_argument("--sample-batch", type=int, default=256)
    parser.add_argument("--size", type=int, default=64, help="frame height and width")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()

    run_id = f"bench-{secrets.token_hex(4)}"
    records = make_records(run_id, args.records, args.size)
    results = {}
    with open_store("embedded", run_id, args.records // 2) as store:
        results["embedded"] = bench(store, records, args.batch, args.samples, args.sample_batch)
    with private_redis() if args.redis is None else nullcontext(args.redis) as url:
        with open_store(url, run_id, args.records // 2) as store:
            try:
                results["redis"] = bench(store, records, args.batch, args.samples, args.sample_batch)
            finally:
                store.clear()
    ratios = {k: results["embedded"][k] / results["redis"][k] for k in results["redis"]}
    if args.json:
        print(json.dumps({"results": results, "embedded_over_redis": ratios, "args": vars(args)}, indent=2))
        return
    print(f"{args.records} records of a {args.size}x{args.size}x3 frame, puts of {args.batch}, "
          f"{args.samples} x sample_stacks({args.sample_batch}, stack=3)")
    print(f"{'':10} {'put rec/s':>11} {'put MB/s':>9} {'stacks/s':>10} {'sample MB/s':>12}")
    for name, r in results.items():
        print(f"{name:10} {r['put_records_per_s']:11.0f} {r['put_mb_per_s']:9.1f} "
              f"{r['sample_stacks_per_s']:10.0f} {r['sample_mb_per_s']:12.1f}")
    print(f"{'emb/redis':10} {ratios['put_records_per_s']:10.1f}x {'':9} {ratios['sample_stacks_per_s']:9.1f}x")


if __name__ == "__main__":
    main()
