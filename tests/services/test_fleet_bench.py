"""The fleet benchmark runs to its end on a real local Ray and counts what its fleet stored.

Its figures are speeds and belong in its own output, not here; this test holds it to running at all
(its last step once called a store-actor method that no longer existed, after every measurement had
been taken) and to the records it reports: every frame the workers collected, in the store actor."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def test_fleet_bench_stores_every_collected_step_and_starts_its_workers_without_ray_errors():
    workers, envs, steps, rounds, repeats = 1, 1, 64, 1, 1
    proc = subprocess.run(
        [sys.executable, "benchmarks/fleet_bench.py", "--workers", str(workers), "--envs-per-worker", str(envs),
         "--rollout-steps", str(steps), "--rounds", str(rounds), "--repeats", str(repeats), "--bare-steps", "40",
         "--size", "32", "--json"],
        cwd=REPO, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    # A warm-up collection, then `repeats` x `rounds` timed ones, each of workers x envs x steps steps
    # (128 here) and a record more for each new episode's first frame: under the store's capacity of 3
    # collections (192 steps), so the store holds every record the workers wrote.
    steps_collected = (1 + repeats * rounds) * workers * envs * steps
    assert steps_collected <= result["records_written"] < 1.5 * steps_collected
    assert result["store_records"] == result["records_written"]
    assert result["fleet_steps_per_s"] > 0 and result["bare_steps_per_s"] > 0
    # The workers reach the store actor by its name: Ray logs no error that their restarts could fail.
    assert "constructor arguments in the object store" not in proc.stderr
