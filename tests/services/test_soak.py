"""Soak: a long Ray run on Hopper-v5 with 2 workers keeps every process's memory flat and the replay
store within its bound.

The observer's FIFO is small (4096 records), so the store fills early and evicts from then on.
Memory is measured for $VGAIFOSO_SOAK_SECONDS (60 s by default, so that the suite stays short; the
issue's 30-minute soak is `VGAIFOSO_SOAK_SECONDS=1800 pytest tests/services/test_soak.py -s`) from
SETTLE_SECONDS after the store first holds its capacity, however long filling it takes on a loaded
machine: growth then is a leak, not the store filling up. Growth is that of each process's typical level
(see `typical_growth`), not of single samples: a sample can land in a transient peak (the observer
learner's predictions on an iteration's frames: +100-200 MiB for a second or two, freed right after; one
such last sample failed CI at +35%). Memory is a process's private resident memory (see
`resident_bytes`): the shared pages of Ray's object store that a process touches grow
for a long time in every process that reads objects (seen here: 0 -> 120 MiB in 5 minutes while
the private part stayed within 1%) and are the store's, bounded by its size.
"""

from __future__ import annotations

import importlib.util
import os
import re
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
SOAK_SECONDS = float(os.environ.get("VGAIFOSO_SOAK_SECONDS", "60"))
SETTLE_SECONDS = 10.0
# Iterations done before memory is compared: a learner's first update grows torch's allocator, and on a
# loaded machine it can come after the store fills (seen: the observer learner 360 -> 510 MiB over its
# first iteration, then 510 -> 519 MiB over the next 60).
WARM_ITERATIONS = 2
FILL_TIMEOUT_SECONDS = 900.0


def _soak_benchmark():
    """benchmarks/soak.py, the owner of the soak's config, process tree and growth measures."""
    spec = importlib.util.spec_from_file_location("soak_benchmark", REPO / "benchmarks" / "soak.py")
    module = sys.modules[spec.name] = importlib.util.module_from_spec(spec)  # its dataclasses look it up
    spec.loader.exec_module(module)
    return module


bench = _soak_benchmark()
CAPACITY, CONFIG = bench.CAPACITY, bench.CONFIG
typical_growth, descendants, command_name = bench.typical_growth, bench.descendants, bench.command_name


def test_typical_growth_sees_a_leak_through_peaks_and_dips_and_not_them_alone():
    flat = [300] * 30
    noisy = flat.copy()
    noisy[1] = noisy[17] = noisy[-1] = 500  # +67% samples, the last one included
    noisy[3] = noisy[-4] = 270  # dips, one in each compared third
    assert typical_growth(flat) == 0.0
    assert typical_growth(noisy) == 0.0
    leak = [300 + 2 * i for i in range(30)]  # +20% over the window
    leak[0] = leak[-1] = 500
    # medians of 10: first third 302..318 and a peak -> (310 + 312) / 2; last third 340..354 and a peak -> (348 + 350) / 2
    assert typical_growth(leak) == (349 - 311) / 311
    with pytest.raises(ValueError, match="too few"):
        typical_growth([300] * 5)


def test_theil_sen_growth_by_hand():
    """Slopes of the 6 pairs of (0, 100), (1, 110), (2, 120), (3, 400): 10, 10, 100, 10, 145, 280 ->
    median (10 + 100) / 2 = 55; over 3 s, against the median level 115: 165 / 115. Without the
    outlier: 10 over 2 s against 110. A lone peak: slopes of +-800/30 and +-800/60 around six 0s."""
    assert bench.theil_sen_growth([0, 1, 2, 3], [100, 110, 120, 400]) == pytest.approx(55 * 3 / 115)
    assert bench.theil_sen_growth([0, 1, 2], [100, 110, 120]) == pytest.approx(20 / 110)
    assert bench.theil_sen_growth([0, 30, 60, 90, 120], [100, 100, 900, 100, 100]) == 0.0  # one peak alone
    with pytest.raises(ValueError):
        bench.theil_sen_growth([0], [100])


def test_smaps_rollup_private_and_shared_by_hand():
    text = ("Rss:              10240 kB\nShared_Clean:       512 kB\nShared_Dirty:       256 kB\n"
            "Private_Clean:      128 kB\nPrivate_Dirty:     9344 kB\nPss_Shmem:            0 kB\n")
    assert bench.parse_smaps_rollup(text) == bench.Memory(private=(128 + 9344) * 1024, shared=(512 + 256) * 1024)
    assert bench.process_memory(os.getpid()).private > 10 * 2**20  # this interpreter


def test_growth_report_keeps_processes_that_lived_through_the_window_worst_first():
    mib = 2**20
    t = [0, 30, 60, 90, 120]
    series = {
        1: bench.Series("flat", t, [100 * mib] * 5, [5 * mib] * 5),
        2: bench.Series("leak", t, [100 * mib, 100 * mib, 110 * mib, 120 * mib, 130 * mib], [5 * mib] * 5),
        3: bench.Series("late", t[2:], [200 * mib] * 3, [0] * 3),  # started after the warm-up: not compared
        4: bench.Series("tiny", t, [mib] * 5, [0] * 5),
    }
    rows = bench.growth_report(series, warmup_s=30)
    assert [r["name"] for r in rows] == ["leak", "flat"]
    assert rows[0]["last_over_first"] == 1.3 and rows[0]["samples"] == 4
    # slopes over 30..120: (110-100)/30, (120-100)/60, (130-100)/90, 10/30, 20/60, 10/30 -> all 1/3 MiB/s
    assert rows[0]["theil_sen_growth"] == pytest.approx((mib / 3) * 90 / (115 * mib))
    assert rows[1]["theil_sen_growth"] == 0.0 and rows[1]["typical_growth"] is None  # under 6 samples


def resident_bytes(pid: int) -> tuple[int, int] | None:
    """(private, shared) resident bytes: RssAnon + RssFile, and RssShmem.

    RssShmem is the pages of Ray's object store (a shared-memory mapping) this process has touched:
    it grows as objects are placed at fresh addresses of the store until the store has been gone
    through, is counted in every process that reads objects, and is bounded by the store's size, so
    it is not the process's own memory. Leaks show in the private part."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return None
    kb = {key: int(value) for key, value in re.findall(r"^(RssAnon|RssFile|RssShmem):\s+(\d+) kB", status, re.M)}
    if len(kb) != 3:
        return None
    return (kb["RssAnon"] + kb["RssFile"]) * 1024, kb["RssShmem"] * 1024


def scrape(port: int) -> dict[str, float]:
    text = urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5).read().decode()
    return {line.split("{")[0]: float(line.rsplit(" ", 1)[1]) for line in text.splitlines()
            if line.startswith("vgaifoso_") and "{" in line}


@pytest.mark.slow
@pytest.mark.timeout(SOAK_SECONDS + FILL_TIMEOUT_SECONDS + 600)  # plus demos, Ray's start and stop
def test_long_run_keeps_memory_flat_and_the_store_bounded(tmp_path):
    config = tmp_path / "soak.toml"
    config.write_text(CONFIG)
    demos = tmp_path / "hopper.npz"
    cli = [sys.executable, "-m", "services.cli"]
    subprocess.run([*cli, "demos", "record", "--env", "Hopper-v5", "--episodes", "3", "--out", str(demos)],
                   cwd=REPO, check=True, capture_output=True, timeout=600)
    log = tmp_path / "train.log"
    with open(log, "w") as sink:  # a file, not a pipe: nobody drains a pipe while the test samples
        proc = subprocess.Popen(
            [*cli, "train", "--config", str(config), "--demos", str(demos), "--workers", "2",
             "--envs-per-worker", "2", "--metrics-port", "0", "--out", str(tmp_path / "run")],
            cwd=REPO, stdout=sink, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        port = None
        deadline = time.monotonic() + 300
        while port is None and time.monotonic() < deadline and proc.poll() is None:
            if match := re.search(r"metrics on http://127\.0\.0\.1:(\d+)/metrics", log.read_text()):
                port = int(match.group(1))
            time.sleep(0.5)
        assert port is not None, f"the run never printed its metrics port:\n{log.read_text()[-3000:]}"
        started = time.monotonic()
        samples: dict[int, list[tuple[float, int]]] = {}  # private resident bytes over time
        shared: dict[int, int] = {}  # the latest shared (object store) resident bytes
        names: dict[int, str] = {}  # the latest title: an actor renames its process once it is created
        replay_max = 0.0
        full_at = None  # when the store first held its capacity after WARM_ITERATIONS: compared from then on
        while full_at is None or (elapsed - full_at) < SETTLE_SECONDS + SOAK_SECONDS:
            elapsed = time.monotonic() - started
            assert full_at is not None or elapsed < FILL_TIMEOUT_SECONDS, "the store never filled up"
            assert proc.poll() is None, f"the run ended early:\n{log.read_text()[-3000:]}"
            for pid in descendants(proc.pid):
                if (rss := resident_bytes(pid)) is not None:
                    samples.setdefault(pid, []).append((elapsed, rss[0]))
                    shared[pid] = rss[1]
                    names[pid] = command_name(pid)
            metrics = scrape(port)
            replay_max = max(replay_max, metrics.get("vgaifoso_replay_records", 0.0))
            if full_at is None and replay_max >= CAPACITY and metrics.get("vgaifoso_iterations_total", 0.0) >= WARM_ITERATIONS:
                full_at = elapsed
            time.sleep(2)
        final = scrape(port)
    finally:
        bench.stop_run(proc, timeout_s=30)

    warm = full_at + SETTLE_SECONDS
    assert final["vgaifoso_iterations_total"] >= 3
    assert 0 < replay_max <= CAPACITY + 2 * 4  # the bound; a put may add one step's reset frames per env
    growth, peak = {}, {}
    for pid, series in samples.items():
        after = [rss for t, rss in series if t >= warm]
        if len(after) >= 6 and series[0][0] < warm and after[0] > 50 * 2**20:  # lived through; not a tiny helper
            growth[pid], peak[pid] = typical_growth(after), max(after)
    assert len(growth) >= 4, "expected the driver, 2 rollout workers and the store/learner actors"
    report = "\n".join(f"{g:+.1%} {samples[pid][-1][1] / 2**20:7.0f} MiB private (peak {peak[pid] / 2**20:5.0f}) "
                       f"{shared[pid] / 2**20:6.0f} MiB shared  {names[pid]}"
                       for pid, g in sorted(growth.items(), key=lambda kv: -kv[1]))
    print(f"soak {SOAK_SECONDS:.0f} s, {final['vgaifoso_env_steps_total']:.0f} env steps, growth of each process's "
          "typical private resident memory after warm-up (shared: Ray's object store pages the process has touched):\n"
          + report)
    assert max(growth.values()) < 0.10, report
