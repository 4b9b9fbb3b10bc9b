"""The cluster configs: deploy/ray/cluster.yaml through Ray's own launcher validation, and the KubeRay
RayJob (plus its PodMonitor) against the CLI and the Ray they will run."""

from __future__ import annotations

import copy
import shlex

import pytest

from deploy_helpers import DEPLOY, load_yaml, pyproject_pin

CLUSTER = DEPLOY / "ray" / "cluster.yaml"
RAYJOB = DEPLOY / "k8s" / "rayjob.yaml"
PODMONITOR = DEPLOY / "k8s" / "podmonitor.yaml"


def ray_start_params(command: str) -> dict:
    """The `ray start` part of a shell line, parsed by Ray's click command."""
    from ray.scripts.scripts import start

    argv = shlex.split(command.split(";")[-1])
    assert argv[:2] == ["ray", "start"], command
    return start.make_context("start", argv[2:]).params


def test_cluster_yaml_passes_rays_launcher_validation():
    from ray.autoscaler._private.util import prepare_config, validate_config

    raw = load_yaml(CLUSTER)
    prepared = prepare_config(copy.deepcopy(raw))
    validate_config(prepared)  # Ray's JSON schema and its cross-field checks
    assert prepared["provider"]["type"] == "local"
    assert prepared["max_workers"] == len(raw["provider"]["worker_ips"])
    assert raw["docker"]["image"].endswith(":0.1.0") and any("--shm-size" in o for o in raw["docker"]["run_options"])


def test_cluster_yaml_starts_ray_as_compose_does():
    raw = load_yaml(CLUSTER)
    (head,) = [c for c in raw["head_start_ray_commands"] if "ray start" in c]
    (worker,) = [c for c in raw["worker_start_ray_commands"] if "ray start" in c]
    head, worker = ray_start_params(head), ray_start_params(worker)
    assert head["head"] and head["port"] == 6380 and worker["address"] == "$RAY_HEAD_IP:6380"
    assert head["metrics_export_port"] == worker["metrics_export_port"] == 8080
    assert head["dashboard_host"] == "127.0.0.1", "the job API is reached through `ray dashboard`, not opened"


@pytest.fixture(scope="module")
def rayjob() -> dict:
    return load_yaml(RAYJOB)


def test_rayjob_runs_the_pinned_ray(rayjob):
    assert rayjob["apiVersion"] == "ray.io/v1" and rayjob["kind"] == "RayJob"
    spec = rayjob["spec"]
    assert spec["rayClusterSpec"]["rayVersion"] == pyproject_pin("ray")
    assert spec["shutdownAfterJobFinishes"] is True and spec["ttlSecondsAfterFinished"] > 0
    assert spec["rayClusterSpec"]["authOptions"] == {"mode": "token"}, "Ray 2.61 nodes need a shared token"


def test_rayjob_entrypoint_is_a_train_command_the_cli_accepts(rayjob):
    from services import cli

    argv = shlex.split(rayjob["spec"]["entrypoint"])
    assert argv[:2] == ["vgaifoso", "train"]
    args = cli.build_parser().parse_args(argv[1:])
    assert args.config.startswith("/app/") and args.out.startswith("/app/runs/"), "no uploaded working dir"
    head = rayjob["spec"]["rayClusterSpec"]["headGroupSpec"]["template"]["spec"]["containers"][0]
    # the pod's own address, not every interface: the job's shell expands it from the downward API
    assert args.metrics_host == "$VGAIFOSO_POD_IP"
    (pod_ip,) = [e for e in head["env"] if e["name"] == "VGAIFOSO_POD_IP"]
    assert pod_ip["valueFrom"]["fieldRef"]["fieldPath"] == "status.podIP"
    ports = {p["name"]: p["containerPort"] for p in head["ports"]}
    assert ports["vgaifoso-metrics"] == args.metrics_port and ports["metrics"] == 8080
    workers = rayjob["spec"]["rayClusterSpec"]["workerGroupSpecs"]
    cpus = sum(int(g["replicas"]) * int(g["template"]["spec"]["containers"][0]["resources"]["limits"]["cpu"])
               for g in workers)
    assert args.workers <= cpus, "every rollout worker (1 CPU) finds a CPU on the worker pods"


def test_rayjob_pods_share_the_image_and_have_shared_memory(rayjob):
    cluster = rayjob["spec"]["rayClusterSpec"]
    groups = [("head", cluster["headGroupSpec"])] + [(g["groupName"], g) for g in cluster["workerGroupSpecs"]]
    images = set()
    for name, group in groups:
        ray_start_params("ray start " + " ".join(f"--{k}={v}" for k, v in group["rayStartParams"].items()))
        pod = group["template"]["spec"]
        (container,) = pod["containers"]
        images.add(container["image"])
        shm = [m for m in container["volumeMounts"] if m["mountPath"] == "/dev/shm"]
        assert shm, f"{name}: no /dev/shm mount for the object store"
        (volume,) = [v for v in pod["volumes"] if v["name"] == shm[0]["name"]]
        assert volume["emptyDir"]["medium"] == "Memory"
        assert pod["securityContext"]["runAsNonRoot"] is True
        assert container["securityContext"] == {"allowPrivilegeEscalation": False, "capabilities": {"drop": ["ALL"]}}
        assert container["resources"]["requests"] == container["resources"]["limits"]
        env = {e["name"]: e.get("value") for e in container.get("env", [])}
        assert env.get("RAY_AUTH_SKIP_METRICS") == "1", f"{name}: the PodMonitor scrapes Ray's metrics tokenless"
    assert len(images) == 1


def test_podmonitor_scrapes_ports_the_pods_declare(rayjob):
    monitor = load_yaml(PODMONITOR)
    cluster = rayjob["spec"]["rayClusterSpec"]
    templates = [cluster["headGroupSpec"]["template"]] + [g["template"] for g in cluster["workerGroupSpecs"]]
    declared = {p["name"] for t in templates for c in t["spec"]["containers"] for p in c["ports"]}
    for endpoint in monitor["spec"]["podMetricsEndpoints"]:
        assert endpoint["port"] in declared
    selector = monitor["spec"]["selector"]["matchLabels"]
    for t in templates:
        assert selector.items() <= t["metadata"]["labels"].items()
    jobs = {e["relabelings"][0]["replacement"] for e in monitor["spec"]["podMetricsEndpoints"]}
    assert jobs == {"vgaifoso", "ray"}, "the same job names as compose, which the dashboards filter on"
