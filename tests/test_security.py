"""Security checks over the shipped code and configuration.

1. No code path turns bytes from a file, Redis or the network into objects by executing them: an
   `ast` scan of every module refuses pickle and its kin, eval/exec, `torch.load` without
   `weights_only=True`, `np.load(allow_pickle=True)`, `yaml.load` without a safe loader, shell
   commands, and msgpack decoding without size limits. The scanner is itself tested on snippets of
   each pattern: a scanner that finds nothing because it cannot find anything would pass silently.
2. Every shipped configuration requires a Redis password, ships no default secret, and publishes
   nothing beyond loopback; Grafana's admin password has no default.
3. Our defaults listen on loopback only: the metrics exporter, and Ray (no dashboard from our ray.init).

The deployment files are written alongside this test, so (2) checks whichever of them exist, by
their content, rather than a fixed list.
"""

from __future__ import annotations

import ast
import inspect
import re
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import pytest
import yaml

REPO = Path(__file__).resolve().parent.parent
SCANNED_DIRS = ("vgaifoso_core", "services", "benchmarks", "scripts", "deploy")

# -- 1. the code scanner -------------------------------------------------------------------------

UNSAFE_MODULES = frozenset({"pickle", "cPickle", "_pickle", "cloudpickle", "dill", "marshal", "shelve", "joblib",
                            "jsonpickle"})
"""Modules whose loaders run code found in the data."""
MSGPACK_DECODERS = frozenset({"msgpack.unpackb", "msgpack.loads", "msgpack.unpack", "msgpack.load",
                              "msgpack.Unpacker", "msgpack.fallback.Unpacker"})
MSGPACK_LIMITS = frozenset({"max_bin_len", "max_str_len", "max_array_len", "max_map_len", "max_ext_len"})
"""Without these a few header bytes can ask the decoder for gigabytes."""
YAML_SAFE_LOADERS = frozenset({"yaml.SafeLoader", "yaml.CSafeLoader", "yaml.BaseLoader", "yaml.CBaseLoader"})
SHELL_ALWAYS = frozenset({"os.system", "os.popen", "subprocess.getoutput", "subprocess.getstatusoutput"})


@dataclass(frozen=True)
class Finding:
    path: str
    line: int
    rule: str
    detail: str

    def __str__(self) -> str:
        return f"{self.path}:{self.line}: [{self.rule}] {self.detail}"


class _Scanner(ast.NodeVisitor):
    """Resolves names through the module's imports (`import numpy as np`, `from torch import load`),
    so an alias does not hide a call; `checked` counts the sensitive calls found safe."""

    def __init__(self, path: str):
        self.path = path
        self.aliases: dict[str, str] = {}
        self.findings: list[Finding] = []
        self.checked: Counter[str] = Counter()

    def flag(self, node: ast.AST, rule: str, detail: str) -> None:
        self.findings.append(Finding(self.path, getattr(node, "lineno", 0), rule, detail))

    # imports

    def visit_Import(self, node: ast.Import) -> None:
        for alias in node.names:
            if alias.name.split(".")[0] in UNSAFE_MODULES:
                self.flag(node, "unsafe-import", f"import {alias.name}")
            local = alias.asname or alias.name.split(".")[0]
            self.aliases[local] = alias.name if alias.asname else local

    def visit_ImportFrom(self, node: ast.ImportFrom) -> None:
        module = node.module or ""
        for alias in node.names:
            if module.split(".")[0] in UNSAFE_MODULES or alias.name in UNSAFE_MODULES:
                self.flag(node, "unsafe-import", f"from {module} import {alias.name}")
            self.aliases[alias.asname or alias.name] = f"{module}.{alias.name}" if module else alias.name

    # calls

    def dotted(self, node: ast.AST) -> str | None:
        if isinstance(node, ast.Name):
            return self.aliases.get(node.id, node.id)
        if isinstance(node, ast.Attribute):
            base = self.dotted(node.value)
            return f"{base}.{node.attr}" if base else None
        return None

    def visit_Call(self, node: ast.Call) -> None:
        name = self.dotted(node.func) or ""
        keywords = {k.arg: k.value for k in node.keywords if k.arg is not None}
        splat = any(k.arg is None for k in node.keywords)  # **kwargs: nothing can be verified
        top = name.split(".")[0]

        if name in ("eval", "exec", "builtins.eval", "builtins.exec"):
            self.flag(node, "eval-exec", f"{name}() runs code from a string")
        elif name in ("__import__", "importlib.import_module") and node.args and _const(node.args[0]) is not None \
                and str(_const(node.args[0])).split(".")[0] in UNSAFE_MODULES:
            self.flag(node, "unsafe-import", f"{name}({_const(node.args[0])!r})")
        elif top in UNSAFE_MODULES:
            self.flag(node, "unsafe-call", f"{name}()")
        elif name == "torch.load":
            if splat or _const(keywords.get("weights_only")) is not True:
                self.flag(node, "torch-load", "torch.load without weights_only=True unpickles arbitrary objects")
            else:
                self.checked[name] += 1
        elif name == "numpy.load":
            if splat or ("allow_pickle" in keywords and _const(keywords["allow_pickle"]) is not False):
                self.flag(node, "numpy-pickle", "np.load with allow_pickle unpickles object arrays")
            else:
                self.checked[name] += 1
        elif name in ("yaml.load", "yaml.load_all"):
            loader = keywords.get("Loader", node.args[1] if len(node.args) > 1 else None)
            if loader is None or self.dotted(loader) not in YAML_SAFE_LOADERS:
                self.flag(node, "yaml-load", f"{name} without a safe Loader constructs arbitrary objects")
            else:
                self.checked[name] += 1
        elif name in ("yaml.unsafe_load", "yaml.unsafe_load_all", "yaml.full_load", "yaml.full_load_all"):
            self.flag(node, "yaml-load", f"{name} is not safe on untrusted input; use yaml.safe_load")
        elif name in SHELL_ALWAYS:
            self.flag(node, "shell", f"{name} runs its argument through a shell")
        elif top == "subprocess" and ("shell" in keywords or splat):
            if splat or _const(keywords["shell"]) is not False:
                self.flag(node, "shell", f"{name}(shell=True) runs its argument through a shell")
        elif name in MSGPACK_DECODERS:
            missing = sorted(MSGPACK_LIMITS - set(keywords))
            if missing:
                self.flag(node, "msgpack-limits", f"{name} without {', '.join(missing)}")
            else:
                self.checked[name] += 1
        elif name == "ray.init":
            if _const(keywords.get("include_dashboard")) is not False:
                self.flag(node, "ray-dashboard", "ray.init without include_dashboard=False may serve the dashboard")
            else:
                self.checked[name] += 1
        self.generic_visit(node)


def _const(node: ast.AST | None) -> object:
    return node.value if isinstance(node, ast.Constant) else None


def scan_source(source: str, path: str = "<snippet>") -> tuple[list[Finding], Counter[str]]:
    """Findings in one module's source, and how many sensitive calls were verified safe, by name."""
    scanner = _Scanner(path)
    scanner.visit(ast.parse(source, filename=path))
    return scanner.findings, scanner.checked


def shipped_modules() -> list[Path]:
    return sorted(p for d in SCANNED_DIRS if (REPO / d).is_dir() for p in (REPO / d).rglob("*.py")
                  if "__pycache__" not in p.parts)


def test_shipped_code_never_executes_what_it_reads():
    findings: list[Finding] = []
    checked: Counter[str] = Counter()
    for path in shipped_modules():
        found, safe = scan_source(path.read_text(), str(path.relative_to(REPO)))
        findings += found
        checked += safe
    assert not findings, "\n".join(map(str, findings))
    # The scan saw the loaders we know are there (checkpoints, demo files, Redis records, Ray):
    # if it stops seeing them, alias resolution broke and the scan above proves nothing.
    assert {"torch.load", "numpy.load", "msgpack.unpackb", "ray.init"} <= set(checked), checked
    assert len(shipped_modules()) > 30


UNSAFE_SNIPPETS = [
    ("import pickle", "unsafe-import"),
    ("import cPickle", "unsafe-import"),
    ("import dill as d", "unsafe-import"),
    ("import marshal", "unsafe-import"),
    ("import shelve", "unsafe-import"),
    ("from pickle import loads", "unsafe-import"),
    ("from ray import cloudpickle", "unsafe-import"),
    ("pickle.loads(data)", "unsafe-call"),  # reached some other way than an import line
    ("mod = importlib.import_module('pickle')", "unsafe-import"),
    ("eval(text)", "eval-exec"),
    ("exec(code, {})", "eval-exec"),
    ("import torch\ntorch.load(path)", "torch-load"),
    ("import torch\ntorch.load(path, weights_only=False)", "torch-load"),
    ("import torch as T\nT.load(path, map_location='cpu')", "torch-load"),
    ("from torch import load\nload(path)", "torch-load"),
    ("import torch\ntorch.load(path, **options)", "torch-load"),
    ("import numpy as np\nnp.load(path, allow_pickle=True)", "numpy-pickle"),
    ("import numpy\nnumpy.load(path, allow_pickle=flag)", "numpy-pickle"),
    ("import yaml\nyaml.load(text)", "yaml-load"),
    ("import yaml\nyaml.load(text, Loader=yaml.Loader)", "yaml-load"),
    ("import yaml\nyaml.unsafe_load(text)", "yaml-load"),
    ("import subprocess\nsubprocess.run(cmd, shell=True)", "shell"),
    ("import subprocess as sp\nsp.Popen(cmd, shell=use_shell)", "shell"),
    ("from subprocess import check_output\ncheck_output(cmd, shell=True)", "shell"),
    ("import os\nos.system(cmd)", "shell"),
    ("import msgpack\nmsgpack.unpackb(data)", "msgpack-limits"),
    ("import msgpack\nmsgpack.unpackb(data, max_bin_len=1024)", "msgpack-limits"),
    ("from msgpack import Unpacker\nUnpacker(stream)", "msgpack-limits"),
    ("import ray\nray.init(address=addr)", "ray-dashboard"),
]

SAFE_SNIPPETS = [
    "import torch\ntorch.load(path, map_location='cpu', weights_only=True)",
    "import numpy as np\nnp.load(path, allow_pickle=False)\nnp.load(path)",
    "import yaml\nyaml.load(text, Loader=yaml.SafeLoader)\nyaml.safe_load(text)",
    "import subprocess\nsubprocess.run(['ls', '-l'], check=True)\nsubprocess.run(cmd, shell=False)",
    "model.eval()\nnet.exec_plan()",  # methods called eval, not the builtin
    "import msgpack\nmsgpack.unpackb(b, max_bin_len=1, max_str_len=1, max_array_len=1, max_map_len=1, max_ext_len=0)",
    "import ray\nray.init(address=addr, include_dashboard=False)",
    "import json\njson.loads(text)",
]


@pytest.mark.parametrize("source, rule", UNSAFE_SNIPPETS, ids=[s for s, _ in UNSAFE_SNIPPETS])
def test_scanner_catches_each_pattern(source, rule):
    findings, _ = scan_source(source)
    assert rule in {f.rule for f in findings}, findings


@pytest.mark.parametrize("source", SAFE_SNIPPETS)
def test_scanner_passes_the_safe_forms(source):
    findings, checked = scan_source(source)
    assert findings == []


def test_the_real_msgpack_decoder_passes_every_limit():
    """The one place bytes from Redis are decoded, read as the scanner reads it."""
    source = (REPO / "services" / "replay" / "records.py").read_text()
    findings, checked = scan_source(source)
    assert findings == [] and checked["msgpack.unpackb"] == 1


# -- 2. shipped configuration --------------------------------------------------------------------

COMPOSE_FILES = [REPO / name for name in ("docker-compose.yml", "docker-compose.yaml", "compose.yml", "compose.yaml")]
REQUIRED_VAR = re.compile(r"^\$\{(\w+):\?[^}]*\}$")
"""`${NAME:?message}`: compose refuses to start while NAME is unset or empty (no default to fall back to)."""
VARIABLE = re.compile(r"^(\$\$?\{?\w+(:\?[^}]*)?\}?|\$\(\w+\))$")
"""A reference to a variable in any of the shipped formats: $X, $$X (compose, expanded by the container's
shell), ${X}, ${X:?...}, $(X) (Kubernetes)."""
REDIS_URL = re.compile(r"rediss?://(?:\$\{[^}]*\}|[^\s'\"])*")
"""A Redis URL, with any ${NAME:?message} in it whole (the message may hold spaces)."""


def compose_files() -> list[Path]:
    return [p for p in COMPOSE_FILES if p.is_file()]


def deploy_texts() -> list[tuple[Path, str]]:
    files = [p for p in (REPO / "deploy").rglob("*") if p.is_file() and p.suffix in (".yml", ".yaml", ".conf", ".ini",
                                                                                       ".env", ".toml", ".json", "")]
    return [(p, p.read_text(errors="replace")) for p in sorted(files)]


def compose_services(path: Path) -> dict[str, dict]:
    return (yaml.safe_load(path.read_text()) or {}).get("services", {}) or {}


def environment(service: dict) -> dict[str, str]:
    env = service.get("environment") or {}
    if isinstance(env, list):
        env = dict(item.split("=", 1) if "=" in item else (item, "") for item in env)
    return {str(k): str(v) for k, v in env.items()}


def command_text(service: dict) -> str:
    cmd = service.get("command") or ""
    return " ".join(map(str, cmd)) if isinstance(cmd, list) else str(cmd)


def is_redis_server(service: dict) -> bool:
    image = str(service.get("image", ""))
    return image.split("@")[0].split(":")[0].rsplit("/", 1)[-1] == "redis" or "redis-server" in command_text(service)


def required_password_problems(where: str, text: str, env: dict[str, str]) -> list[str]:
    """Problems with a `redis-server ...` command: no --requirepass, or one from a literal or defaulted value."""
    match = re.search(r"--requirepass[= ]+\"?([^\s\"]+)", text)
    if not match:
        return [f"{where}: redis-server runs without --requirepass"]
    value = match.group(1)
    if REQUIRED_VAR.match(value):
        return []
    inner = re.fullmatch(r"\$\$?\{?(\w+)\}?", value)
    if inner and REQUIRED_VAR.match(env.get(inner.group(1), "")):
        return []  # $$NAME expanded in the container, NAME set from a required variable
    return [f"{where}: --requirepass {value} is not taken from a required variable (${{NAME:?...}})"]


PASSWORD_VARS = ("REDIS_PASSWORD", "VGAIFOSO_REDIS_PASSWORD")
"""Where a client finds the password of a URL without one: redis_exporter's, and `vgaifoso train`'s."""


def url_problems(where: str, url: str, env: dict[str, str] | None) -> list[str]:
    """A Redis URL must carry its password (a variable, never a literal), or its client must find one in
    a required variable of its environment (`env`: for a URL handed to a Ray job, the head's)."""
    userinfo = url.split("://", 1)[1].split("@", 1)[0] if "@" in url else None
    if userinfo is None:
        if env is not None and any(REQUIRED_VAR.match(env.get(name, "")) for name in PASSWORD_VARS):
            return []
        return [f"{where}: {url} carries no password"]
    password = userinfo.split(":", 1)[1] if ":" in userinfo else ""
    if env is not None and not REQUIRED_VAR.match(password):
        return [f"{where}: the password in {url} is not a required variable (${{NAME:?...}})"]
    if env is None and not VARIABLE.match(password):
        return [f"{where}: {url} has a literal password"]
    return []


def test_redis_requires_a_password_in_every_shipped_configuration():
    problems = []
    for path in compose_files():
        services = compose_services(path)
        # a job's --replay URL is used by its driver, which runs on the Ray head
        heads = [environment(s) for s in services.values() if "ray start --head" in " ".join(command_text(s).split())]
        for name, service in services.items():
            env = environment(service)
            where = f"{path.name}: {name}"
            if is_redis_server(service):
                problems += required_password_problems(where, command_text(service), env)
            for key, value in env.items():
                used_by = {**env, **heads[0]} if key == "VGAIFOSO_REPLAY" and heads else env
                for url in REDIS_URL.findall(value):
                    problems += url_problems(f"{where}: {key}", url, used_by)
            for url in REDIS_URL.findall(command_text(service)):
                problems += url_problems(f"{where}: command", url, env)
    for path, text in deploy_texts():
        where = str(path.relative_to(REPO))
        for line in text.splitlines():
            if "redis-server" in line and not line.lstrip().startswith("#"):
                value = re.search(r"--requirepass[= ]+\"?([^\s\"]+)", line)
                if value is None or not VARIABLE.match(value.group(1)):
                    problems.append(f"{where}: redis-server without --requirepass from a variable: {line.strip()}")
        for url in REDIS_URL.findall(text):
            problems += url_problems(where, url, None)
    assert not problems, "\n".join(problems)


def test_no_default_secret_is_shipped():
    """Secrets in .env.example are empty (compose refuses to start until they are set); compose never
    falls back to a default for one."""
    problems = []
    secret = re.compile(r"(PASSWORD|TOKEN|SECRET)", re.I)
    example = REPO / ".env.example"
    if example.is_file():
        for line in example.read_text().splitlines():
            key, _, value = line.partition("=")
            if not line.lstrip().startswith("#") and secret.search(key) and "USER" not in key and value.strip():
                problems.append(f".env.example ships a value for {key.strip()}")
    for path in compose_files():
        for use in re.findall(r"\$\{(\w+)(:?[-?])?", path.read_text()):
            if secret.search(use[0]) and use[1] != ":?":
                problems.append(f"{path.name}: ${{{use[0]}{use[1]}...}} is not required (use ${{{use[0]}:?...}})")
    assert not problems, "\n".join(problems)


def test_grafana_admin_password_has_no_default():
    problems = []
    for path in compose_files():
        for name, service in compose_services(path).items():
            if "grafana" not in str(service.get("image", "")):
                continue
            password = environment(service).get("GF_SECURITY_ADMIN_PASSWORD")
            if password is None or not REQUIRED_VAR.match(password):
                problems.append(f"{path.name}: {name}: GF_SECURITY_ADMIN_PASSWORD is {password!r}; without a "
                                "required variable Grafana starts as admin/admin")
    for path, text in deploy_texts():
        for match in re.finditer(r"(GF_SECURITY_ADMIN_PASSWORD|admin_password)\s*[:=]\s*\"?([^\s\"]*)", text):
            if not VARIABLE.match(match.group(2)):
                problems.append(f"{path.relative_to(REPO)}: {match.group(1)} is set to a literal")
    assert not problems, "\n".join(problems)


def published_host_ip(port: str | int | dict) -> str | None:
    """The host address a compose `ports` entry binds; None where it binds every interface."""
    if isinstance(port, dict):
        return port.get("host_ip")
    return str(port).split(":")[0] if str(port).count(":") >= 2 else None


def test_published_ports_and_dashboards_stay_on_loopback():
    problems = []
    for path in compose_files():
        for name, service in compose_services(path).items():
            for port in service.get("ports") or []:
                if published_host_ip(port) != "127.0.0.1":
                    problems.append(f"{path.name}: {name} publishes {port} beyond loopback")
    for path, text in deploy_texts():
        where = str(path.relative_to(REPO))
        if path.parent.name == "ray":  # bare machines: nothing but the network stands in front of them
            for host in re.findall(r"--dashboard-host[= ]+(\S+)", text):
                if host not in ("127.0.0.1", "localhost"):
                    problems.append(f"{where}: the Ray dashboard (and its job API) listens on {host}")
        for kind in re.findall(r"serviceType:\s*(\w+)", text):
            if kind in ("LoadBalancer", "NodePort"):
                problems.append(f"{where}: serviceType {kind} exposes the Ray head outside the cluster")
    assert not problems, "\n".join(problems)


def test_the_configuration_checks_can_fail():
    """Each check above, on a bad and a good example of what it looks for."""
    assert required_password_problems("x", "redis-server --port 6379", {})
    assert required_password_problems("x", "redis-server --requirepass hunter2", {})
    assert required_password_problems("x", 'redis-server --requirepass "$$PW"', {"PW": "${PW:-dev}"})
    assert not required_password_problems("x", 'redis-server --requirepass "$$PW"', {"PW": "${PW:?set PW}"})
    assert url_problems("x", "redis://redis:6379/0", {})
    assert url_problems("x", "redis://:hunter2@redis:6379/0", {})
    assert url_problems("x", "redis://:${PW:-dev}@redis:6379/0", {})
    (url,) = REDIS_URL.findall("VGAIFOSO_REPLAY: redis://:${PW:?set PW in .env}@redis:6379/0")
    assert url.endswith("@redis:6379/0") and not url_problems("x", url, {})
    assert not url_problems("x", "redis://redis:6379", {"REDIS_PASSWORD": "${PW:?set PW}"})
    assert not url_problems("x", "redis://redis:6379/0", {"VGAIFOSO_REDIS_PASSWORD": "${PW:?set PW}"})
    assert url_problems("x", "redis://redis:6379/0", {"VGAIFOSO_REDIS_PASSWORD": "${PW:-dev}"})
    assert url_problems("x", "redis://:secret@host:6379/0", None)
    assert not url_problems("x", "redis://:$(REDIS_PASSWORD)@host:6379/0", None)
    assert [published_host_ip(p) for p in ("8080:80", "80", "0.0.0.0:80:80", "127.0.0.1:${P:-1}:80")] == \
        [None, None, "0.0.0.0", "127.0.0.1"]


# -- 3. our defaults -----------------------------------------------------------------------------


def test_metrics_exporter_defaults_to_loopback():
    from services.cli import build_parser
    from services.metrics import MetricsExporter

    assert build_parser().parse_args(["train"]).metrics_host == "127.0.0.1"
    assert inspect.signature(MetricsExporter.start_http).parameters["host"].default == "127.0.0.1"
    exporter = MetricsExporter(run="r", algo="vgaifo-so", env="InvertedPendulum-v5")
    exporter.start_http()
    try:
        assert exporter._server.server_address[0] == "127.0.0.1"
    finally:
        exporter.stop()


def test_submitted_jobs_default_to_loopback():
    submit = pytest.importorskip("services.submit")
    fields = {f.name: f.default for f in submit.SubmitSettings.__dataclass_fields__.values()}
    assert fields["metrics_host"] == "127.0.0.1"
    assert fields["address"].startswith("http://127.0.0.1:")


def test_our_ray_init_never_starts_the_dashboard():
    """ensure_ray (the trainer's Ray) in particular: a dashboard on 0.0.0.0 serves a job API that runs
    any command it is sent."""
    source = (REPO / "services" / "coordinator.py").read_text()
    calls = [node for node in ast.walk(ast.parse(source))
             if isinstance(node, ast.FunctionDef) and node.name == "ensure_ray"]
    assert len(calls) == 1
    findings, checked = scan_source("import ray\n" + ast.get_source_segment(source, calls[0]))
    assert findings == [] and checked["ray.init"] == 1
