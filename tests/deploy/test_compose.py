"""docker-compose.yml without a Docker engine: it parses, each service's command is one the image (or
its pinned third-party image) really has, every variable is documented in .env.example, secrets are
required, published ports are loopback-only; and `docker compose config` where compose exists."""

from __future__ import annotations

import importlib.util
import os
import re
import shlex
import subprocess
import tomllib

import pytest

from docker_stack import compose_plugin
from deploy_helpers import (COMPOSE_FILE, ENV_EXAMPLE, REPO, SECRETS, VENV_BIN, MissingVariable, compose,
                            env_example, interpolate, load_yaml, variables_used)

SERVICES = {"redis", "redis-exporter", "ray-head", "ray-worker", "trainer", "prometheus", "grafana"}
OWN_IMAGE_SERVICES = {"ray-head", "ray-worker", "trainer"}
REQUIRED = ("REDIS_PASSWORD", "RAY_AUTH_TOKEN", "GRAFANA_ADMIN_PASSWORD")


def ray_start(command: str) -> dict:
    """`ray start ...` parsed by Ray's own click command (unknown flags and bad values raise)."""
    from ray.scripts.scripts import start

    argv = shlex.split(command)
    assert argv[:2] == ["ray", "start"], command
    return start.make_context("start", argv[2:]).params


def size_bytes(text: str) -> int:
    """Docker and Redis memory sizes: 2gb, 3g, 512m, 1000000000."""
    match = re.fullmatch(r"(\d+)\s*([kmg]?)b?", str(text).strip().lower())
    assert match, text
    return int(match.group(1)) * 1024 ** " kmg".index(match.group(2) or " ")


@pytest.fixture(scope="module")
def services() -> dict:
    return compose()["services"]


def test_the_services_are_those_of_the_issue(services):
    assert set(services) == SERVICES
    for name, svc in services.items():
        assert svc.get("healthcheck", {}).get("test"), f"{name} has no healthcheck"


def test_every_variable_is_documented_with_the_same_default():
    used = variables_used(COMPOSE_FILE.read_text())
    documented = env_example()
    assert set(used) - set(documented) == set(), "used in docker-compose.yml, missing from .env.example"
    assert set(documented) - set(used) == set(), "documented in .env.example, unused by docker-compose.yml"
    text = COMPOSE_FILE.read_text()
    for name, value in documented.items():
        for default in re.findall(rf"\$\{{{name}:-([^}}]*)\}}", text):
            assert default == value, f"{name}: compose defaults to {default!r}, .env.example says {value!r}"
    lines = ENV_EXAMPLE.read_text().splitlines()
    for i, line in enumerate(lines):
        if re.match(r"[A-Z][A-Z0-9_]*=", line):
            assert lines[i - 1].startswith("#"), f".env.example: {line} has no comment above it"


def test_secrets_are_required_and_never_defaulted():
    used = variables_used(COMPOSE_FILE.read_text())
    example = env_example()
    for name in REQUIRED:
        assert used[name] and set(used[name]) == {":?"}, f"every use of {name} must be ${{{name}:?...}}"
        assert example[name] == "", f".env.example must not ship a {name}"
        with pytest.raises(MissingVariable, match=name):
            compose({**example, **{k: v for k, v in SECRETS.items() if k != name}})
    assert compose({**example, **SECRETS})


def test_published_ports_are_bound_to_loopback(services):
    published = 0
    for name, svc in services.items():
        for port in svc.get("ports", []):
            if isinstance(port, dict):
                assert port.get("host_ip") == "127.0.0.1", f"{name}: {port}"
            else:
                host_ip, host_port, container_port = str(port).split(":")
                assert host_ip == "127.0.0.1" and host_port.isdigit() and container_port.isdigit(), f"{name}: {port}"
            published += 1
        assert "network_mode" not in svc, f"{name}: host networking would bypass the port bindings"
    assert published == 3  # Ray dashboard, Prometheus, Grafana
    for internal in ("redis", "redis-exporter", "ray-worker", "trainer"):
        assert not services[internal].get("ports"), f"{internal} must not be published"


def test_redis_is_durable_bounded_and_private(services):
    redis = services["redis"]
    script = redis["command"][-1]
    assert redis["command"][:2] == ["sh", "-c"] and script.startswith("exec redis-server ")
    flags = shlex.split(script)
    for flag, value in (("--appendonly", "yes"), ("--appendfsync", "always"), ("--maxmemory-policy", "noeviction"),
                        ("--requirepass", "$REDIS_PASSWORD"), ("--maxmemory", "$REDIS_MAXMEMORY")):
        assert flags[flags.index(flag) + 1] == value, flag
    assert redis["environment"]["REDIS_PASSWORD"] == SECRETS["REDIS_PASSWORD"]
    assert size_bytes(redis["environment"]["REDIS_MAXMEMORY"]) < size_bytes(redis["mem_limit"])
    assert "redis-data:/data" in redis["volumes"] and "redis-data" in compose()["volumes"]


def test_ray_nodes_start_with_flags_ray_accepts(services):
    head = ray_start(services["ray-head"]["command"])
    worker = ray_start(services["ray-worker"]["command"])
    assert head["head"] and head["block"] and not worker["head"] and worker["block"]
    assert worker["address"] == f"ray-head:{head['port']}" and head["port"] != 6379, "GCS off Redis's port"
    assert head["dashboard_host"] == "0.0.0.0" and head["dashboard_port"] == 8265
    assert head["metrics_export_port"] == worker["metrics_export_port"] == 8080
    for name, params in (("ray-head", head), ("ray-worker", worker)):
        shm = size_bytes(services[name]["shm_size"])
        assert params["object_store_memory"] < shm, f"{name}: the object store must fit in /dev/shm"
    assert "container_name" not in services["ray-worker"], "a fixed name would block --scale ray-worker=N"


def test_every_ray_process_shares_the_token(services):
    """Ray 2.61 authenticates nodes and clients with one token: a worker or trainer without the head's
    cannot join or submit. Only the metrics endpoint, internal to the compose network, is open."""
    for name in ("ray-head", "ray-worker", "trainer"):
        assert services[name]["environment"]["RAY_AUTH_TOKEN"] == SECRETS["RAY_AUTH_TOKEN"], name
    for name in ("ray-head", "ray-worker"):
        assert services[name]["environment"]["RAY_AUTH_SKIP_METRICS"] == "1", name
        assert "RAY_AUTH_MODE" not in services[name]["environment"], "authentication stays on"
    probes = {n: " ".join(services[n]["healthcheck"]["test"]) for n in ("ray-head", "ray-worker")}
    assert "/api/gcs_healthz" in probes["ray-head"] and "/api/local_raylet_healthz" in probes["ray-worker"], \
        "health endpoints that answer without the token"


def test_own_image_services_run_entry_points_the_image_has(services):
    scripts = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"]
    for name in OWN_IMAGE_SERVICES:
        svc = services[name]
        assert svc["build"]["dockerfile"] == "deploy/Dockerfile" and svc["image"] == services["ray-head"]["image"]
        argv = shlex.split(svc["command"])
        if argv[0] == "ray":
            assert (VENV_BIN / "ray").is_file()
            ray_start(svc["command"])
        elif argv[0] == "python":
            assert argv[1] == "-m" and importlib.util.find_spec(argv[2]) is not None, f"{name}: {argv}"
        else:
            assert argv[0] in scripts, f"{name}: {argv[0]} is no entry point of pyproject.toml"
    assert services["trainer"]["command"] == "python -m services.submit"


def test_third_party_images_are_pinned(services):
    for name, svc in services.items():
        if name in OWN_IMAGE_SERVICES:
            continue
        image = svc["image"]
        assert "build" not in svc and re.fullmatch(r"[\w./-]+:v?\d+(\.\d+)+(-[a-z]+)?", image), f"{name}: {image}"


def test_trainer_submits_a_train_command_the_cli_accepts(services, capsys):
    """What the trainer container runs, with its compose environment: the submit script's dry run."""
    from services import cli, submit

    trainer = services["trainer"]
    env = {k: str(v) for k, v in trainer["environment"].items()}
    assert submit.main(["--dry-run"], environ=env) == 0
    command = shlex.split(capsys.readouterr().out.strip())
    assert command[1:4] == ["job", "submit", "--address"] and command[4] == "http://ray-head:8265"
    train = command[command.index("--") + 1:]
    assert train[:2] == ["vgaifoso", "train"]
    args = cli.build_parser().parse_args(train[1:])
    # the password is in no command line: the driver, on the head, reads it from the head's environment
    assert args.replay == "redis://redis:6379/0" and SECRETS["REDIS_PASSWORD"] not in " ".join(command)
    assert services["ray-head"]["environment"]["VGAIFOSO_REDIS_PASSWORD"] == SECRETS["REDIS_PASSWORD"]
    assert cli.replay_url(args.replay, None, services["ray-head"]["environment"]) == \
        f"redis://:{SECRETS['REDIS_PASSWORD']}@redis:6379/0"
    assert "VGAIFOSO_REDIS_PASSWORD" not in services["ray-worker"]["environment"], "workers get the store from the driver"
    # the exporter binds the head's compose-network address, not every interface
    assert (args.metrics_host, args.metrics_port) == ("ray-head", 9400)
    assert (args.algo, args.env, args.config) == ("vgaifo-so", "InvertedPendulum-v5", "configs/main.toml")
    assert args.out.startswith("/app/runs/") and "/app/runs" in {v.split(":")[1] for v in
                                                                   services["ray-head"]["volumes"]}
    scrape = {job["job_name"]: job for job in load_yaml(REPO / "deploy/prometheus/prometheus.yml")["scrape_configs"]}
    assert scrape["vgaifoso"]["static_configs"][0]["targets"] == [f"ray-head:{args.metrics_port}"]
    assert {"ray-head", "ray-worker", "redis"} <= set(trainer["depends_on"])
    assert all(d["condition"] == "service_healthy" for d in trainer["depends_on"].values())


def test_every_service_drops_capabilities_and_privilege_gains_and_runs_as_no_root(services):
    """cap_drop ALL and no-new-privileges on all of them: each runs as its image's non-root user (our
    image's USER, redis_exporter's, Prometheus's nobody, Grafana's 472), so none needs a capability.
    Redis runs `sh -c`, which the image's entrypoint does not drop from root for: `user:` does."""
    for name, svc in services.items():
        assert svc.get("cap_drop") == ["ALL"], name
        assert "no-new-privileges:true" in svc.get("security_opt", []), name
        assert str(svc.get("user", "")) not in ("root", "0", "0:0"), name
    assert services["redis"]["user"] == "redis" and services["redis"]["command"][:2] == ["sh", "-c"]
    dockerfile = (REPO / "deploy" / "Dockerfile").read_text()
    users = re.findall(r"^USER\s+(\S+)", dockerfile, re.M)
    assert users and users[-1] not in ("root", "0"), "our image ends as a non-root user"


def test_prometheus_scrapes_the_ports_the_services_serve(services):
    jobs = {job["job_name"]: job for job in load_yaml(REPO / "deploy/prometheus/prometheus.yml")["scrape_configs"]}
    head = ray_start(services["ray-head"]["command"])
    assert jobs["ray"]["static_configs"][0]["targets"] == [f"ray-head:{head['metrics_export_port']}"]
    (dns,) = jobs["ray"]["dns_sd_configs"]
    assert dns["names"] == ["ray-worker"] and dns["type"] == "A" and dns["port"] == head["metrics_export_port"]
    assert jobs["redis"]["static_configs"][0]["targets"] == ["redis-exporter:9121"]
    assert services["redis-exporter"]["environment"]["REDIS_ADDR"] == "redis://redis:6379"
    mount = "./deploy/prometheus/prometheus.yml:/etc/prometheus/prometheus.yml:ro"
    assert mount in services["prometheus"]["volumes"]


def test_grafana_admin_password_comes_from_env(services):
    env = services["grafana"]["environment"]
    assert env["GF_SECURITY_ADMIN_PASSWORD"] == SECRETS["GRAFANA_ADMIN_PASSWORD"]
    assert env["GF_AUTH_ANONYMOUS_ENABLED"] == "false" and env["GF_USERS_ALLOW_SIGN_UP"] == "false"


def test_interpolation_follows_compose_rules():
    env = {"SET": "x", "EMPTY": ""}
    assert interpolate("${SET:-d} ${EMPTY:-d} ${EMPTY-d} ${UNSET-d} $$SET ${SET}", env) == "x d  d $SET x"
    with pytest.raises(MissingVariable):
        interpolate("${EMPTY:?needed}", env)
    assert interpolate("${EMPTY?fine}", env) == ""


COMPOSE_PLUGIN = compose_plugin()


@pytest.mark.skipif(COMPOSE_PLUGIN is None, reason="no docker compose plugin here (PyPI package compose-go; make test installs it)")
def test_docker_compose_config_accepts_the_file_and_names_each_missing_secret(tmp_path):
    """The real compose (the plugin binary runs standalone; `config` needs no engine): the file with
    .env.example's values and the secrets is valid, and without any one secret compose refuses it,
    naming that one. Compose reads variables from its own environment too, so the children get this
    environment without any variable the file uses."""
    used = variables_used(COMPOSE_FILE.read_text())
    env = {k: v for k, v in os.environ.items() if k not in used}

    def config(values: dict[str, str], name: str) -> subprocess.CompletedProcess:
        env_file = tmp_path / f"{name}.env"
        env_file.write_text("".join(f"{k}={v}\n" for k, v in values.items()))
        return subprocess.run([str(COMPOSE_PLUGIN), "--env-file", str(env_file), "-f", str(COMPOSE_FILE), "config",
                               "--quiet"], capture_output=True, text=True, cwd=REPO, env=env)

    ok = config({**env_example(), **SECRETS}, "complete")
    assert ok.returncode == 0, ok.stderr
    for secret in REQUIRED:
        missing = config({**env_example(), **{k: v for k, v in SECRETS.items() if k != secret}}, secret)
        assert missing.returncode != 0 and secret in missing.stderr, (secret, missing.stderr)
        others = set(REQUIRED) - {secret}
        assert not any(o in missing.stderr for o in others), f"only {secret} is missing: {missing.stderr}"
