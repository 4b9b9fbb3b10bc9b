"""A private Docker engine for the compose test: its own dockerd (data root, exec root, socket, pidfile),
stopped by its pid; the compose plugin; a loopback package index for the torch wheel pip already has.

The data root is a cache kept across runs ($VGAIFOSO_DOCKER_CACHE, default ~/.cache/vgaifoso/docker):
the stand-in images and BuildKit's layer cache live there, so a second run rebuilds only what changed
(a changed Dockerfile, pyproject.toml or code: BuildKit keys its layers by their inputs). Everything
else of a run (exec root, socket, client config, the compose project) is removed when it ends.
"""

from __future__ import annotations

import fcntl
import functools
import http.server
import importlib.metadata
import json
import os
import re
import shutil
import signal
import ssl
import subprocess
import sys
import tempfile
import threading
import time
import zlib
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from deploy_helpers import DEPLOY, REPO, free_port

OFFLINE_OVERRIDE = DEPLOY / "docker-compose.offline.yml"
LOCAL_IMAGES = DEPLOY / "local-images.sh"
COMPOSE_FILES = (REPO / "docker-compose.yml", OFFLINE_OVERRIDE)


def cache_dir() -> Path:
    explicit = os.environ.get("VGAIFOSO_DOCKER_CACHE")
    if explicit:
        return Path(explicit)
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return base / "vgaifoso" / "docker"


def compose_plugin() -> Path | None:
    """The docker-compose CLI plugin: $VGAIFOSO_COMPOSE_PLUGIN, the binary PyPI's compose-go ships (a dev
    dependency), or an installed plugin of the docker client."""
    explicit = os.environ.get("VGAIFOSO_COMPOSE_PLUGIN")
    if explicit:
        return Path(explicit) if Path(explicit).is_file() else None
    try:
        shipped = Path(importlib.metadata.distribution("compose-go").locate_file("compose/docker-compose"))
        if shipped.is_file():
            return shipped
    except importlib.metadata.PackageNotFoundError:
        pass
    for folder in (Path.home() / ".docker/cli-plugins", Path("/usr/local/lib/docker/cli-plugins"),
                   Path("/usr/libexec/docker/cli-plugins"), Path("/usr/lib/docker/cli-plugins")):
        if (folder / "docker-compose").is_file():
            return folder / "docker-compose"
    return None


def unavailable() -> str | None:
    """Why a private engine cannot be started here, or None."""
    if not sys.platform.startswith("linux"):
        return "a private Docker engine needs Linux"
    if os.geteuid() != 0:
        return "starting a private Docker engine (dockerd) and debootstrap need root"
    for tool, package in (("dockerd", "docker.io"), ("docker", "docker.io"), ("debootstrap", "debootstrap")):
        if not shutil.which(tool):
            return f"no {tool} here (Debian package {package}; `make test` installs it)"
    if compose_plugin() is None:
        return "no docker compose plugin here (PyPI package compose-go; `make test` installs it)"
    return None


@dataclass
class Engine:
    """A running private dockerd and a client environment that talks only to it."""

    proc: subprocess.Popen
    run_dir: Path
    env: dict[str, str]

    def run(self, *args: str, timeout_s: float = 300, check: bool = True, log: Path | None = None,
            extra_env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
        env = {**self.env, **(extra_env or {})}
        if log is None:
            result = subprocess.run(list(args), capture_output=True, text=True, env=env, timeout=timeout_s)
        else:
            with open(log, "ab") as out:
                out.write(f"\n$ {' '.join(args)}\n".encode())
                out.flush()
                result = subprocess.run(list(args), stdout=out, stderr=subprocess.STDOUT, env=env, timeout=timeout_s)
        if check and result.returncode != 0:
            detail = log.read_text(errors="replace")[-4000:] if log else f"{result.stdout}\n{result.stderr}"
            raise AssertionError(f"{' '.join(args)} exited {result.returncode}:\n{detail}")
        return result

    def docker(self, *args: str, **kwargs) -> subprocess.CompletedProcess:
        return self.run("docker", *args, **kwargs)


@contextmanager
def private_engine(data_root: Path, start_timeout_s: float = 60) -> Iterator[Engine]:
    """dockerd with its own data root (`data_root`), exec root, socket and pidfile, no iptables rules
    and no default bridge (compose makes the project's own network); SIGTERM to its pid at the end.
    Raises EngineDidNotStart, with dockerd's last log line, when it does not come up."""
    data_root.mkdir(parents=True, exist_ok=True)
    # a short path: a unix socket's path is limited to 108 bytes
    run_dir = Path(tempfile.mkdtemp(prefix="vgaifoso-dockerd-"))
    (run_dir / "daemon.json").write_text("{}")  # not the host's /etc/docker/daemon.json
    config = run_dir / "client"
    (config / "cli-plugins").mkdir(parents=True)
    (config / "config.json").write_text("{}")  # no credential helpers or contexts of the host's client
    (config / "cli-plugins" / "docker-compose").symlink_to(compose_plugin())
    socket_path = run_dir / "docker.sock"
    log = open(run_dir / "dockerd.log", "wb")
    proc = subprocess.Popen(
        [shutil.which("dockerd"), f"--data-root={data_root}", f"--exec-root={run_dir / 'exec'}",
         f"--pidfile={run_dir / 'dockerd.pid'}", f"--host=unix://{socket_path}", f"--config-file={run_dir / 'daemon.json'}",
         "--iptables=false", "--ip-masq=false", "--bridge=none",
         "--containerd-namespace=vgaifoso-e2e", "--containerd-plugins-namespace=vgaifoso-e2e-plugins"],
        stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    env = {"PATH": os.environ.get("PATH", "/usr/bin:/bin"), "HOME": os.environ.get("HOME", "/"),
           "DOCKER_HOST": f"unix://{socket_path}", "DOCKER_CONFIG": str(config)}
    engine = Engine(proc, run_dir, env)
    try:
        deadline = time.monotonic() + start_timeout_s
        while engine.docker("version", check=False, timeout_s=30).returncode != 0:
            if proc.poll() is not None or time.monotonic() > deadline:
                tail = (run_dir / "dockerd.log").read_text(errors="replace").strip().splitlines()[-1:]
                raise EngineDidNotStart(f"dockerd did not start ({'exit ' + str(proc.poll()) if proc.poll() is not None else 'timeout'}): "
                                        f"{tail[0] if tail else 'no log'}")
            time.sleep(0.5)
        yield engine
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=30)
        log.close()
        _unmount_under(run_dir)
        shutil.rmtree(run_dir, ignore_errors=True)


def _unmount_under(folder: Path) -> None:
    """What dockerd leaves mounted in its exec root after it stops (netns/default), deepest first."""
    prefix = f"{folder}/"
    points = [line.split()[4] for line in Path("/proc/self/mountinfo").read_text().splitlines()]
    for point in sorted((p for p in points if p.startswith(prefix)), reverse=True):
        subprocess.run(["umount", point], capture_output=True, timeout=30)


class EngineDidNotStart(RuntimeError):
    pass


@contextmanager
def exclusive(path: Path) -> Iterator[bool]:
    """A lock on the cache (one dockerd per data root); yields False if another run holds it."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w") as handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            yield False
            return
        try:
            yield True
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def host_ca_bundle() -> Path | None:
    """This machine's CA bundle, the one its own pip trusts: the build's extra CA (behind a TLS-intercepting
    proxy, it holds the proxy's CA; elsewhere it is redundant and harmless)."""
    for candidate in (os.environ.get("PIP_CERT"), os.environ.get("SSL_CERT_FILE"), ssl.get_default_verify_paths().cafile):
        if candidate and Path(candidate).is_file():
            return Path(candidate)
    return None


def dockerfile_arg(name: str) -> str:
    match = re.search(rf"^ARG {name}=(\S+)$", (DEPLOY / "Dockerfile").read_text(), re.M)
    assert match, f"deploy/Dockerfile has no ARG {name}=..."
    return match.group(1)


def local_torch_wheels(folder: Path) -> bool:
    """The image's CPU torch wheel, as pip here finds it without an index (its find-links), put in
    `folder`/torch/ (a one-package PEP 503 index). False when pip has none: the build then uses the
    Dockerfile's torch index."""
    target = folder / "torch"
    version = dockerfile_arg("TORCH_VERSION")
    if not any(target.glob(f"torch-{version}+cpu-*.whl")):
        target.mkdir(parents=True, exist_ok=True)
        subprocess.run([sys.executable, "-m", "pip", "download", "-q", "--no-index", "--no-deps", "--only-binary=:all:",
                        "--python-version", "3.11", "--platform", "manylinux_2_28_x86_64", f"torch=={version}",
                        "-d", str(target)], capture_output=True, timeout=600)
        for wheel in target.glob("torch-*.whl"):
            if "+cpu-" not in wheel.name:
                wheel.unlink()  # a CUDA build: several GB in a CPU image, not this
    return any(target.glob(f"torch-{version}+cpu-*.whl"))


class _QuietHandler(http.server.SimpleHTTPRequestHandler):
    def log_message(self, *args) -> None:
        pass


@contextmanager
def served_folder(folder: Path) -> Iterator[str]:
    """`folder` over HTTP on loopback (directory listings: a PEP 503 simple index). The port is the
    same on every run for one folder where it is free: the URL is a build argument, and a new one
    would miss BuildKit's cache of every layer from the torch install on."""
    handler = functools.partial(_QuietHandler, directory=str(folder))
    stable = 20000 + zlib.crc32(str(folder).encode()) % 20000
    try:
        server = http.server.ThreadingHTTPServer(("127.0.0.1", stable), handler)
    except OSError:
        server = http.server.ThreadingHTTPServer(("127.0.0.1", free_port()), handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}/"
    finally:
        server.shutdown()
        server.server_close()


def compose_ps(engine: Engine, compose_args: Sequence[str]) -> list[dict]:
    """`docker compose ps -a` as one dict per container (Service, State, Health, ExitCode, ...)."""
    out = engine.docker(*compose_args, "ps", "-a", "--format", "json", timeout_s=60).stdout.strip()
    if not out:
        return []
    if out.startswith("["):
        return json.loads(out)
    return [json.loads(line) for line in out.splitlines() if line.strip()]
