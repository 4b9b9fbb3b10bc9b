"""Shared parts of the deployment tests: the files under test, compose-style variable interpolation,
the PromQL in the dashboards, and a real Prometheus server on a free loopback port.

Test modules import this by name (not a conftest.py: a second module named `conftest` would shadow
tests/conftest.py, from which the tests import `tiny_config`).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
import tomllib
import urllib.error
import urllib.parse
import urllib.request
from collections.abc import Iterator, Mapping
from contextlib import closing, contextmanager
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[2]
DEPLOY = REPO / "deploy"
COMPOSE_FILE = REPO / "docker-compose.yml"
ENV_EXAMPLE = REPO / ".env.example"
DASHBOARD_DIR = DEPLOY / "grafana" / "dashboards"
PROMETHEUS_CONFIG = DEPLOY / "prometheus" / "prometheus.yml"
VENV_BIN = Path(sys.executable).parent
PROMETHEUS = shutil.which("prometheus")
PROMTOOL = shutil.which("promtool")

SECRETS = {"REDIS_PASSWORD": "test-redis-password", "RAY_AUTH_TOKEN": "0123456789abcdef" * 4,
           "GRAFANA_ADMIN_PASSWORD": "test-grafana-password"}
"""Values for the secrets .env.example leaves empty on purpose."""

EXTERNAL_METRICS = {
    # Ray's system metrics (docs.ray.io, ray-observability/reference/system-metrics), exported by
    # `ray start --metrics-export-port` on every node.
    "ray_actors", "ray_tasks", "ray_resources", "ray_object_store_memory", "ray_memory_manager_worker_eviction_total",
    "ray_node_mem_used", "ray_node_mem_total", "ray_node_cpu_utilization",
    # oliver006/redis_exporter (exporter/exporter.go: INFO fields mapped to these names).
    "redis_memory_used_bytes", "redis_memory_max_bytes", "redis_commands_processed_total", "redis_commands_total",
    "redis_db_keys", "redis_connected_clients", "redis_evicted_keys_total", "redis_rejected_connections_total",
}
"""Metrics of exporters the end-to-end test does not scrape: its local Ray's metrics endpoint lives only
as long as the run and asks for the cluster token, and there is no redis_exporter binary here.
Queries on these are checked for syntax (a real Prometheus parses them) and names (this list), not
for data. The Ray names were seen on a Ray 2.61 head's /metrics during a training run, all but
ray_memory_manager_worker_eviction_total, which appears only once Ray's OOM killer has acted."""
EXTERNAL_PREFIXES = ("ray_", "redis_")
HISTOGRAM_SUFFIXES = ("_bucket", "_sum", "_count")


# -- files --------------------------------------------------------------------------------------------


def load_yaml(path: Path):
    return yaml.safe_load(path.read_text())


@cache
def dashboards() -> dict[str, dict]:
    """File name -> parsed dashboard JSON, as Grafana reads them."""
    return {p.name: json.loads(p.read_text()) for p in sorted(DASHBOARD_DIR.glob("*.json"))}


def panels(board: dict) -> list[dict]:
    """The panels that show data (rows are layout only), nested row panels included."""
    out = []
    for p in board["panels"]:
        if p["type"] == "row":
            out += [q for q in p.get("panels", [])]
        else:
            out.append(p)
    return out


def dashboard_exprs(board: dict) -> list[tuple[str, str]]:
    """(panel title, PromQL) of every target of every panel."""
    return [(p["title"], t["expr"]) for p in panels(board) for t in p["targets"]]


def env_example() -> dict[str, str]:
    """VAR -> value of every assignment in .env.example."""
    out = {}
    for line in ENV_EXAMPLE.read_text().splitlines():
        match = re.fullmatch(r"([A-Z][A-Z0-9_]*)=(.*)", line.strip())
        if match:
            out[match.group(1)] = match.group(2)
    return out


def pyproject_pin(package: str) -> str:
    """The exact version pyproject.toml pins `package` to (`name[extras]==X`)."""
    deps = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["dependencies"]
    for dep in deps:
        match = re.fullmatch(rf"{re.escape(package)}(\[[^\]]*\])?==([\w.]+)", dep.replace(" ", ""))
        if match:
            return match.group(2)
    raise AssertionError(f"pyproject.toml pins no {package}==X")


def makefile_variable(name: str) -> str:
    match = re.search(rf"^{name}\s*:=\s*(.*)$", (REPO / "Makefile").read_text(), re.M)
    assert match, f"Makefile sets no {name}"
    return match.group(1).strip()


# -- compose interpolation ----------------------------------------------------------------------------

_VAR = re.compile(r"\$\$|\$\{([A-Za-z_][A-Za-z0-9_]*)(?:(:?[-?])((?:[^{}]|\{[^{}]*\})*))?\}|\$([A-Za-z_][A-Za-z0-9_]*)")


class MissingVariable(KeyError):
    """A `${VAR:?message}` whose variable is unset or empty: compose refuses the file then."""


def variables_used(text: str) -> dict[str, list[str]]:
    """VAR -> the forms it is used in (the operator: '', ':-', '-', ':?', '?'), from the raw file text."""
    out: dict[str, list[str]] = {}
    for match in _VAR.finditer(text):
        name = match.group(1) or match.group(4)
        if name:
            out.setdefault(name, []).append(match.group(2) or "")
    return out


def interpolate(value, env: Mapping[str, str]):
    """Compose's variable substitution, applied to every string in a parsed file: `$$` is a literal
    `$`, `${VAR:-default}` uses the default when VAR is unset or empty, `${VAR:?msg}` fails then."""
    if isinstance(value, dict):
        return {k: interpolate(v, env) for k, v in value.items()}
    if isinstance(value, list):
        return [interpolate(v, env) for v in value]
    if not isinstance(value, str):
        return value

    def sub(match: re.Match) -> str:
        if match.group(0) == "$$":
            return "$"
        name, op, arg = match.group(1) or match.group(4), match.group(2), match.group(3) or ""
        present = name in env and (env[name] != "" or op in ("-", "?"))
        if op in (":-", "-"):
            return env[name] if present else interpolate(arg, env)
        if op in (":?", "?"):
            if not present:
                raise MissingVariable(f"{name}: {arg}")
            return env[name]
        return env.get(name, "")

    return _VAR.sub(sub, value)


def compose(env: Mapping[str, str] | None = None) -> dict:
    """docker-compose.yml parsed (YAML anchors and merge keys resolved) and interpolated with `env`
    (default: .env.example's values plus test secrets, i.e. what a user's .env would hold)."""
    env = {**env_example(), **SECRETS} if env is None else env
    return interpolate(load_yaml(COMPOSE_FILE), env)


# -- PromQL -------------------------------------------------------------------------------------------

_STRING = re.compile(r'"(?:[^"\\]|\\.)*"')
_NAME = re.compile(r"(?<![\w:])((?:vgaifoso|ray|redis)_[a-z0-9_]+|up)(?![\w(])")


def metric_names(expr: str) -> set[str]:
    """Metric names an expression selects (label values in quotes are not names)."""
    return set(_NAME.findall(_STRING.sub('""', expr)))


def base_metric(name: str, histograms: set[str]) -> str:
    """`x_bucket`/`x_sum`/`x_count` of a histogram x -> x; other names unchanged."""
    for suffix in HISTOGRAM_SUFFIXES:
        if name.endswith(suffix) and name[: -len(suffix)] in histograms:
            return name[: -len(suffix)]
    return name


def is_external(expr: str) -> bool:
    return any(n.startswith(EXTERNAL_PREFIXES) for n in metric_names(expr))


def substitute(expr: str, variables: Mapping[str, str], rate_interval: str = "1m") -> str:
    """What Grafana sends: dashboard variables replaced by values, $__rate_interval by a duration."""
    out = expr.replace("$__rate_interval", rate_interval)
    for name in sorted(variables, key=len, reverse=True):
        out = out.replace(f"${name}", variables[name])
    assert "$" not in out, f"unsubstituted variable left in {out}"
    return out


# -- processes and ports --------------------------------------------------------------------------------


def free_port() -> int:
    with closing(socket.socket()) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def http_get_json(url: str, timeout_s: float = 10.0) -> dict:
    with urllib.request.urlopen(url, timeout=timeout_s) as response:
        return json.loads(response.read())


def stop_process(proc: subprocess.Popen, timeout_s: float = 15.0) -> None:
    """SIGTERM this one process (by its pid), SIGKILL it if it outlives `timeout_s`."""
    if proc.poll() is not None:
        return
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout=10)


@dataclass(frozen=True)
class Prometheus:
    """A running Prometheus: its HTTP API, queried at a given evaluation time. `proc`: the process,
    where this test started it (None for one in a container)."""

    url: str
    proc: subprocess.Popen | None = None

    def api(self, path: str, **params) -> dict:
        query = urllib.parse.urlencode(params, doseq=True)
        try:
            body = http_get_json(f"{self.url}{path}?{query}")
        except urllib.error.HTTPError as exc:  # 400 bad_data: the expression does not parse
            body = json.loads(exc.read() or b"{}") or {"status": "error", "error": str(exc)}
        return body

    def query(self, expr: str, at: float | None = None) -> dict:
        """/api/v1/query; the whole answer ({status, data: {resultType, result}} or {status, error})."""
        params = {"query": expr}
        if at is not None:
            params["time"] = f"{at:.3f}"
        return self.api("/api/v1/query", **params)


def prometheus_config(targets: Mapping[str, list[str]], scrape_interval: str = "1s") -> dict:
    """The deployment's prometheus.yml, cut to the jobs named in `targets` (job -> host:port list),
    with those targets instead of the compose service names and a fast scrape interval. The jobs keep
    their other settings (labels, relabelling), so what is tested is the shipped job definition."""
    config = load_yaml(PROMETHEUS_CONFIG)
    config["global"]["scrape_interval"] = scrape_interval
    config["global"]["scrape_timeout"] = scrape_interval
    jobs = []
    for job in config["scrape_configs"]:
        if job["job_name"] in targets:
            job = dict(job)
            job.pop("dns_sd_configs", None)
            labels = job.get("static_configs", [{}])[0].get("labels", {})
            job["static_configs"] = [{"targets": list(targets[job["job_name"]]), "labels": labels}]
            jobs.append(job)
    assert {j["job_name"] for j in jobs} == set(targets), "every job to scrape exists in the shipped config"
    config["scrape_configs"] = jobs
    return config


@contextmanager
def running_prometheus(workdir: Path, config: dict, ready_timeout_s: float = 30.0) -> Iterator[Prometheus]:
    """Debian's prometheus on a free loopback port, with a config and storage of its own in `workdir`;
    stopped by its pid afterwards."""
    assert PROMETHEUS, "prometheus binary not installed"
    workdir.mkdir(parents=True, exist_ok=True)
    config_path = workdir / "prometheus.yml"
    config_path.write_text(yaml.safe_dump(config, sort_keys=False))
    port = free_port()
    log = open(workdir / "prometheus.log", "wb")
    proc = subprocess.Popen(
        [PROMETHEUS, f"--config.file={config_path}", f"--storage.tsdb.path={workdir / 'data'}",
         f"--web.listen-address=127.0.0.1:{port}", "--storage.tsdb.retention.time=1h"],
        stdout=log, stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + ready_timeout_s
        while True:
            if proc.poll() is not None:
                raise RuntimeError(f"prometheus exited {proc.returncode}: {(workdir / 'prometheus.log').read_text()}")
            try:
                with urllib.request.urlopen(f"{url}/-/ready", timeout=2) as response:
                    if response.status == 200:
                        break
            except OSError:
                pass
            if time.monotonic() > deadline:
                raise RuntimeError(f"prometheus not ready after {ready_timeout_s:.0f}s")
            time.sleep(0.2)
        yield Prometheus(url, proc)
    finally:
        stop_process(proc)
        log.close()


def wait_for_line(path: Path, pattern: re.Pattern, proc: subprocess.Popen, timeout_s: float) -> re.Match:
    """The first match of `pattern` in the file a child process writes, waiting for it."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        match = pattern.search(path.read_text(errors="replace")) if path.exists() else None
        if match:
            return match
        if proc.poll() is not None:
            break
        time.sleep(0.2)
    tail = path.read_text(errors="replace")[-3000:] if path.exists() else ""
    raise AssertionError(f"no line matching {pattern.pattern!r} (exit {proc.poll()}); log tail:\n{tail}")


def child_env(**extra: str) -> dict[str, str]:
    """This environment for a child process, without a RAY_ADDRESS that would send it to another cluster."""
    env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
    env["PATH"] = f"{VENV_BIN}{os.pathsep}{env.get('PATH', '')}"
    env["RAY_USAGE_STATS_ENABLED"] = "0"
    env.update(extra)
    return env
