"""A private Ray head for tests: `ray start --head --block`, its dashboard (the job API) on
loopback, every port it opens free-picked (Ray itself binds its GCS and raylet on all interfaces).

`ray stop` would stop every Ray process on the machine (docs/background.md), so the head runs in a
process group of its own (`start_new_session=True`) and is stopped by signalling exactly that group;
anything of it still alive afterwards is found by its private temp dir in its command line and
killed by pid. The temp dir is short because Ray's Unix socket paths must stay under ~107 bytes.

Ray 2.61 requires a token on every cluster (`ray start` refuses to start without one). The head gets
a fresh one in RAY_AUTH_TOKEN, and so does every client process a test starts (`RayHead.client_env`);
this process never loads it: Ray's token loader is a per-process singleton that keeps the first token
it loads, and a later `ray.init()` in the same pytest run must keep using the user's own.

Test modules import the `ray_head` fixture by name (not from a conftest.py: see replay_fixtures.py).
"""

from __future__ import annotations

import json
import os
import random
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request
from collections.abc import Iterator
from contextlib import closing, contextmanager
from dataclasses import dataclass
from pathlib import Path

import pytest

VENV_BIN = Path(sys.executable).parent
RAY = VENV_BIN / "ray"
WORKER_PORTS = 60
"""Ports for Ray's worker processes: a 2-CPU head with a few actors uses a dozen or so."""


def free_port() -> int:
    with closing(socket.socket()) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _bindable(port: int) -> bool:
    with closing(socket.socket()) as sock:
        try:
            sock.bind(("127.0.0.1", port))
            return True
        except OSError:
            return False


def free_port_range(count: int, low: int = 20000, high: int = 30000) -> tuple[int, int]:
    """`count` consecutive free ports below the kernel's ephemeral range (where `free_port`'s come from)."""
    rng = random.Random()
    for _ in range(200):
        start = rng.randrange(low, high - count)
        if all(_bindable(p) for p in range(start, start + count)):
            return start, start + count - 1
    raise RuntimeError(f"no {count} consecutive free ports in [{low}, {high})")


@dataclass(frozen=True)
class RayHead:
    """A running head: its job API (`job_address`), its token, and the dir its processes share."""

    job_address: str
    token: str
    temp_dir: Path
    pgid: int

    def get(self, path: str):
        """GET a JSON endpoint of the head's dashboard (`/api/jobs/<id>`, `/api/v0/actors`), with the token."""
        request = urllib.request.Request(f"{self.job_address}{path}", headers={"Authorization": f"Bearer {self.token}"})
        with urllib.request.urlopen(request, timeout=30) as response:
            return json.loads(response.read())

    def job_info(self, submission_id: str) -> dict:
        return self.get(f"/api/jobs/{submission_id}")

    def actors_of(self, job_id: str) -> list[dict]:
        """Actors the cluster's state API lists for a Ray job id (dead ones included)."""
        listing = self.get("/api/v0/actors?limit=1000&detail=false")
        return [a for a in listing["data"]["result"]["result"] if a["job_id"] == job_id]

    def client_env(self, **extra: str) -> dict[str, str]:
        """Environment for a process that talks to this head (`ray job ...`, `python -m services.submit`)."""
        return _env_for(self.token, extra)

    def leftover_pids(self) -> list[int]:
        """Processes whose command line names this head's temp dir (only ours can)."""
        return _pids_mentioning(str(self.temp_dir))


def _pids_mentioning(text: str) -> list[int]:
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            if text.encode() in (entry / "cmdline").read_bytes():
                found.append(int(entry.name))
        except OSError:
            continue
    return found


def _env_for(token: str, extra: dict[str, str]) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("RAY_ADDRESS", "RAY_AUTH_TOKEN_PATH", "RAY_AUTH_MODE")}
    env.update(PATH=f"{VENV_BIN}{os.pathsep}{env.get('PATH', '')}", RAY_AUTH_TOKEN=token, RAY_USAGE_STATS_ENABLED="0")
    env.update(extra)
    return env


def head_command(temp_dir: Path, num_cpus: int = 2) -> tuple[list[str], str]:
    """`ray start --head` with every listening port chosen free; returns (argv, job API address).
    Ray turns --node-ip-address 127.0.0.1 into the host's address and binds its GCS and raylet on all
    interfaces; the dashboard (the job API) and the client server do listen on loopback only."""
    ports = {name: free_port() for name in (
        "port", "dashboard-port", "ray-client-server-port", "node-manager-port", "object-manager-port",
        "metrics-export-port", "dashboard-agent-listen-port", "dashboard-agent-grpc-port", "runtime-env-agent-port")}
    low, high = free_port_range(WORKER_PORTS)
    argv = [str(RAY), "start", "--head", "--block", "--node-ip-address", "127.0.0.1", "--dashboard-host", "127.0.0.1",
            "--include-dashboard", "true", "--num-cpus", str(num_cpus), "--temp-dir", str(temp_dir),
            "--min-worker-port", str(low), "--max-worker-port", str(high), "--disable-usage-stats",
            "--object-store-memory", str(300 * 1024 * 1024)]
    for name, port in ports.items():
        argv += [f"--{name}", str(port)]
    return argv, f"http://127.0.0.1:{ports['dashboard-port']}"


def stop_group(proc: subprocess.Popen, temp_dir: Path, timeout_s: float = 30.0) -> list[int]:
    """SIGTERM `ray start --block` (it drains the node and stops its children in order), then the
    rest of its process group, SIGKILL after `timeout_s`; last, kill by pid any process still naming
    `temp_dir`. Returns the pids that needed that last kill (none, normally)."""
    pgid = proc.pid  # start_new_session: the group id is the leader's pid
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            pass
    for sig in (signal.SIGTERM, signal.SIGKILL):
        if not _group_alive(pgid):
            break
        os.killpg(pgid, sig)
        deadline = time.monotonic() + timeout_s / 3
        while time.monotonic() < deadline and _group_alive(pgid):
            time.sleep(0.2)
    if proc.poll() is None:
        proc.wait(timeout=10)
    stragglers = _pids_mentioning(str(temp_dir))
    for pid in stragglers:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    return stragglers


def job_api_answers(address: str, token: str) -> bool:
    """GET /api/version with the token; True once the job API answers 200."""
    request = urllib.request.Request(f"{address}/api/version", headers={"Authorization": f"Bearer {token}"})
    try:
        with urllib.request.urlopen(request, timeout=5) as response:
            return response.status == 200 and "ray_version" in json.loads(response.read())
    except (urllib.error.URLError, OSError, ValueError):
        return False


def _group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
        return True
    except ProcessLookupError:
        return False
    except PermissionError:
        return True


@contextmanager
def running_head(num_cpus: int = 2, ready_timeout_s: float = 120.0, **env: str) -> Iterator[RayHead]:
    """Start a private head from this venv (jobs run the `python`/`vgaifoso` on the head's PATH)."""
    temp_dir = Path(tempfile.mkdtemp(prefix="rt", dir="/tmp"))
    argv, job_address = head_command(temp_dir, num_cpus)
    token = secrets.token_hex(32)
    log = open(temp_dir / "ray-start.log", "wb")
    proc = subprocess.Popen(argv, env=_env_for(token, env), stdout=log, stderr=subprocess.STDOUT,
                            start_new_session=True)
    try:
        deadline = time.monotonic() + ready_timeout_s
        while not job_api_answers(job_address, token):
            if proc.poll() is not None or time.monotonic() > deadline:
                log.flush()
                tail = (temp_dir / "ray-start.log").read_text(errors="replace")[-3000:]
                raise RuntimeError(f"private Ray head not ready (ray start exit {proc.poll()}):\n{tail}")
            time.sleep(0.5)
        yield RayHead(job_address, token, temp_dir, proc.pid)
    finally:
        stop_group(proc, temp_dir)
        log.close()
        shutil.rmtree(temp_dir, ignore_errors=True)


@pytest.fixture(scope="module")
def ray_head() -> Iterator[RayHead]:
    """One private head per test module, stopped (group signal, never `ray stop`) when the module ends."""
    with running_head() as head:
        yield head
