"""Fixtures for the replay store tests: real, private redis-server processes, and stores to test.

Test modules import these fixtures by name. They are not in a conftest.py on purpose: pytest's
default import mode would put a second module named `conftest` in sys.modules, and
tests/test_trainer.py imports `tiny_config` from tests/conftest.py by that name.

Each server listens on a free loopback port (never 6379), requires a password, persists nothing
unless asked (then, like the compose deployment, to an AOF with `appendfsync always`), runs with
`maxmemory-policy noeviction`, and is stopped by its own pid at the end.
Synthetic records are in replay_helpers.py.
"""

from __future__ import annotations

import shutil
import subprocess
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest
import redis

from replay_helpers import PASSWORD, free_port, fresh_run_id
from services.replay import EmbeddedStore, RedisStore, ReplayStore

REDIS_SERVER = shutil.which("redis-server")


@dataclass
class RedisServer:
    """One redis-server process of ours; `restart` keeps its port and settings (not its data)."""

    port: int
    directory: Path
    maxmemory: str
    appendonly: bool
    password: str = PASSWORD
    proc: subprocess.Popen | None = field(default=None, repr=False)

    @property
    def url(self) -> str:
        return f"redis://:{self.password}@127.0.0.1:{self.port}/0"

    def client(self) -> redis.Redis:
        return redis.Redis(host="127.0.0.1", port=self.port, password=self.password)

    def start(self) -> None:
        assert REDIS_SERVER is not None
        args = [
            REDIS_SERVER, "--port", str(self.port), "--bind", "127.0.0.1", "--requirepass", self.password,
            "--maxmemory", self.maxmemory, "--maxmemory-policy", "noeviction",
            "--save", "", *(["--appendonly", "yes", "--appendfsync", "always"] if self.appendonly else ["--appendonly", "no"]),
            "--dir", str(self.directory), "--logfile", str(self.directory / "redis.log"), "--daemonize", "no",
        ]
        self.proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + 10.0
        while True:
            if self.proc.poll() is not None:
                log = (self.directory / "redis.log").read_text(errors="replace")[-2000:]
                raise RuntimeError(f"redis-server on port {self.port} exited with {self.proc.returncode}:\n{log}")
            try:
                with self.client() as client:
                    if client.ping():
                        return
            except redis.ConnectionError:
                pass
            if time.monotonic() > deadline:
                self.stop()
                raise RuntimeError(f"redis-server on port {self.port} did not answer PING within 10 s")
            time.sleep(0.02)

    def stop(self) -> None:
        """Stop our own process by its pid (SIGTERM, then SIGKILL)."""
        if self.proc is None or self.proc.poll() is not None:
            return
        self.proc.terminate()
        try:
            self.proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(timeout=5)

    def restart(self) -> None:
        self.stop()
        self.start()


class RedisLauncher:
    """Starts servers on demand and stops every one of them at the end."""

    def __init__(self, root: Path):
        self.root = root
        self.servers: list[RedisServer] = []

    def start(self, maxmemory: str = "256mb", appendonly: bool = False, password: str = PASSWORD) -> RedisServer:
        port = free_port()
        directory = self.root / f"redis-{port}"
        directory.mkdir()
        server = RedisServer(port, directory, maxmemory, appendonly, password)
        self.servers.append(server)
        server.start()
        return server

    def stop_all(self) -> None:
        for server in self.servers:
            server.stop()


@pytest.fixture(scope="session")
def redis_launcher(tmp_path_factory) -> Iterator[RedisLauncher]:
    if REDIS_SERVER is None:
        pytest.skip("redis-server is not installed (apt-get install redis-server); Redis backend tests skipped")
    launcher = RedisLauncher(tmp_path_factory.mktemp("redis"))
    yield launcher
    launcher.stop_all()


@pytest.fixture(scope="session")
def redis_server(redis_launcher: RedisLauncher) -> RedisServer:
    """One shared server; tests keep apart by using their own run ids."""
    return redis_launcher.start()


@pytest.fixture(params=["embedded", "redis"])
def make_store(request) -> Iterator:
    """make_store(capacity, run_id=None) -> a new store of the parametrized backend, cleaned up after."""
    made: list[ReplayStore] = []

    def make(capacity: int, run_id: str | None = None) -> ReplayStore:
        run_id = run_id or fresh_run_id()
        if request.param == "embedded":
            store: ReplayStore = EmbeddedStore(capacity, run_id)
        else:
            store = RedisStore(request.getfixturevalue("redis_server").url, run_id, capacity)
        made.append(store)
        return store

    yield make
    for store in made:
        store.clear()
        store.close()
