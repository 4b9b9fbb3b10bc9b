"""`docker compose up` for real: the workstation stack on a private Docker engine, a short VGAIfO-SO job
submitted by the trainer, Prometheus scraping it all; then `docker compose down -v`.

The engine is this test's own (tests/deploy/docker_stack.py): its own dockerd, data root, socket and
compose network, published ports on loopback only, stopped by its pid. Images: the stand-ins of
deploy/local-images.sh and the project's own from deploy/Dockerfile, both through
deploy/docker-compose.offline.yml, since Docker Hub may be out of reach; Grafana, which no package
registry carries, stays out (its dashboards' queries run against this Prometheus instead). The data root
is a cache kept across runs, so only the first run builds everything (about 6 minutes on 2 cores).

The whole cycle is one module fixture; the tests below assert on what it saw before tearing down.
"""

from __future__ import annotations

import json
import math
import secrets
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest

import docker_stack as ds
from deploy_helpers import Prometheus, compose, dashboard_exprs, dashboards, free_port, substitute
from services import metrics as m

_UNAVAILABLE = ds.unavailable()
if _UNAVAILABLE:  # the module as one skip: one line, not one per test
    pytest.skip(_UNAVAILABLE, allow_module_level=True)

pytestmark = [pytest.mark.slow, pytest.mark.timeout(3600)]

PROJECT = "vgaifoso-e2e"
ALGO, ENV = "vgaifo-so", "InvertedPendulum-v5"
WORKERS, ENVS_PER_WORKER = 2, 2
ROLLOUT_STEPS = 512  # configs/main.toml's ppo.rollout_steps, per env
STEPS_PER_ITERATION = WORKERS * ENVS_PER_WORKER * ROLLOUT_STEPS
ITERATIONS = 3
RUNNING_SERVICES = {"redis", "redis-exporter", "ray-head", "ray-worker", "prometheus"}
"""Every service of docker-compose.yml but Grafana (left out offline) and the trainer, which exits."""
SCRAPE_JOBS = {"vgaifoso", "ray", "redis", "prometheus"}
RATE_INTERVAL = "10m"
"""$__rate_interval for the panels' queries: a window over the whole job. Grafana makes it at least
4 x the 15 s scrape interval, and more for a wider time range; a 1 m window would hold at most one
iteration of this job on 2 cores (they are about a minute apart), so a ratio of two rates would be 0/0."""
UP_TIMEOUT_S = 1500


@dataclass
class Stack:
    """What one `up` ... `down -v` cycle saw."""

    ps: list[dict]
    trainer_exit: int
    trainer_log: str
    job_status: str
    run_files: list[str]
    summary: dict
    run_id: str
    redis_keys: list[str]
    targets: list[dict]
    up_ever: dict[tuple[str, str], float]
    training_series: int
    at: float
    iterations_scraped: float
    steps_scraped: float
    dashboard_answers: list[tuple[str, str, str, dict]]
    leftovers: dict[str, str]
    seen_up: set[tuple[str, str]]
    timings: dict[str, float] = field(default_factory=dict)


def _env_file(path: Path, run: str, extra: dict[str, str]) -> dict[str, str]:
    env = {
        "REDIS_PASSWORD": secrets.token_hex(16), "RAY_AUTH_TOKEN": secrets.token_hex(32),
        "GRAFANA_ADMIN_PASSWORD": secrets.token_hex(16),
        "RAY_DASHBOARD_PORT": str(free_port()), "PROMETHEUS_PORT": str(free_port()), "GRAFANA_PORT": str(free_port()),
        # Ray's object stores smaller than the default 1 GB each (the policy's weights are what they
        # carry). Redis keeps its defaults: the trainer refuses a maxmemory below what the replay's
        # capacity needs (about 600 MB for configs/main.toml).
        "RAY_OBJECT_STORE_BYTES": str(200 * 1024 ** 2), "RAY_SHM_SIZE": "512mb",
        "VGAIFOSO_ALGO": ALGO, "VGAIFOSO_ENV": ENV, "VGAIFOSO_WORKERS": str(WORKERS),
        "VGAIFOSO_ENVS_PER_WORKER": str(ENVS_PER_WORKER), "VGAIFOSO_TOTAL_STEPS": str(ITERATIONS * STEPS_PER_ITERATION),
        "VGAIFOSO_EXTRA_ARGS": "--num-demos 2", "VGAIFOSO_OUT": f"/app/runs/{run}", "VGAIFOSO_SUBMISSION_ID": run,
        **extra,
    }
    path.write_text("".join(f"{k}={v}\n" for k, v in env.items()))
    return env


def _wait_for_trainer(engine: ds.Engine, args: list[str], prom: Prometheus, seen_up: set, log: Path) -> list[dict]:
    """Until the trainer container has exited; meanwhile the targets Prometheus reports up."""
    deadline = time.monotonic() + UP_TIMEOUT_S
    while time.monotonic() < deadline:
        ps = ds.compose_ps(engine, args)
        trainer = [c for c in ps if c["Service"] == "trainer"]
        try:
            for t in prom.api("/api/v1/targets")["data"]["activeTargets"]:
                if t["health"] == "up":
                    seen_up.add((t["labels"]["job"], t["labels"]["instance"]))
        except OSError:
            pass
        if trainer and trainer[0]["State"] == "exited":
            return ps
        time.sleep(5)
    engine.docker(*args, "logs", "--no-color", "--tail", "200", log=log, check=False)
    raise AssertionError(f"the trainer did not finish within {UP_TIMEOUT_S} s; logs in {log}")


@pytest.fixture(scope="module")
def stack(tmp_path_factory) -> Iterator[Stack]:
    cache = ds.cache_dir()
    work = tmp_path_factory.mktemp("compose-up")
    log = work / "compose.log"
    with ds.exclusive(cache / "lock") as mine:
        if not mine:
            pytest.skip(f"another test run holds the Docker cache {cache}")
        try:
            with ds.private_engine(cache / "data-root") as engine:
                yield from _cycle(engine, cache, work, log)
        except ds.EngineDidNotStart as exc:
            pytest.skip(str(exc))


def _cycle(engine: ds.Engine, cache: Path, work: Path, log: Path):
    timings: dict[str, float] = {}
    start = time.monotonic()
    engine.run(str(ds.LOCAL_IMAGES), timeout_s=1800, log=log)
    timings["stand-in images"] = time.monotonic() - start

    run = f"e2e-{secrets.token_hex(4)}"
    extra: dict[str, str] = {}
    ca = ds.host_ca_bundle()
    if ca:
        extra["VGAIFOSO_EXTRA_CA_FILE"] = str(ca)
    index = cache / "torch-index"
    with ds.served_folder(index) as index_url:
        if ds.local_torch_wheels(index):
            extra["VGAIFOSO_TORCH_INDEX_URL"] = index_url
        env = _env_file(work / ".env", run, extra)
        args = ["compose", "-p", PROJECT, "--env-file", str(work / ".env"),
                *[a for f in ds.COMPOSE_FILES for a in ("-f", str(f))]]
        start = time.monotonic()
        engine.docker(*args, "--progress", "plain", "build", timeout_s=2400, log=log)
        timings["project image"] = time.monotonic() - start

    prom = Prometheus(f"http://127.0.0.1:{env['PROMETHEUS_PORT']}")
    up_started = time.monotonic()
    seen_up: set = set()
    try:
        engine.docker(*args, "up", "-d", "--no-build", timeout_s=900, log=log)
        ps = _wait_for_trainer(engine, args, prom, seen_up, log)
        timings["up to trainer exit"] = time.monotonic() - up_started
        trainer = next(c for c in ps if c["Service"] == "trainer")
        trainer_log = engine.docker(*args, "logs", "--no-color", "trainer", timeout_s=60).stdout
        # the job API's own answer, asked on the head (whose environment holds the cluster's token)
        job_status = engine.docker(*args, "exec", "-T", "ray-head", "python", "-c",
                                   "import sys; from ray.job_submission import JobSubmissionClient as C; "
                                   "print(C('http://127.0.0.1:8265').get_job_status(sys.argv[1]).value)", run,
                                   timeout_s=120, check=False).stdout.strip()
        out_dir = env["VGAIFOSO_OUT"]
        run_files = engine.docker(*args, "exec", "-T", "ray-head", "find", out_dir, "-mindepth", "1", "-maxdepth", "1",
                                  timeout_s=60, check=False).stdout.split()
        summary_text = engine.docker(*args, "exec", "-T", "ray-head", "cat", f"{out_dir}/summary.json",
                                     timeout_s=60, check=False).stdout
        summary = json.loads(summary_text) if summary_text.strip() else {}

        # the run's id: the `run` label of its series
        runs = prom.query(f"count by (run) (last_over_time({m.ITERATIONS_TOTAL}[1h]))")["data"]["result"]
        run_id = runs[0]["metric"]["run"] if len(runs) == 1 else ""
        redis_keys = engine.docker(*args, "exec", "-T", "redis", "redis-cli", "--scan", "--pattern",
                                   f"vgaifoso:{{{run_id}}}:*", timeout_s=120, check=False).stdout.split()

        targets = prom.api("/api/v1/targets")["data"]["activeTargets"]
        up_ever = {(r["metric"]["job"], r["metric"]["instance"]): float(r["value"][1])
                   for r in prom.query("max_over_time(up[1h])")["data"]["result"]}
        # the last scrape of the job's exporter: its series are current there (stale after the run)
        samples = prom.query('up{job="vgaifoso"}[1h]')["data"]["result"]
        at = max((float(t) for s in samples for t, v in s["values"] if v == "1"), default=time.time())
        counted = prom.query('count({__name__=~"vgaifoso_.+"})', at)["data"]["result"]
        training_series = int(float(counted[0]["value"][1])) if counted else 0
        iterations = prom.query(f'max({m.ITERATIONS_TOTAL}{{run="{run_id}"}})', at)["data"]["result"]
        steps = prom.query(f'sum({m.ENV_STEPS_TOTAL}{{run="{run_id}"}})', at)["data"]["result"]
        variables = {"run": run_id, "algo": ALGO, "env": ENV}
        answers = [(name, title, substitute(expr, variables, RATE_INTERVAL),
                    prom.query(substitute(expr, variables, RATE_INTERVAL), at))
                   for name, board in dashboards().items() for title, expr in dashboard_exprs(board)]
    except BaseException:
        engine.docker(*args, "logs", "--no-color", "--tail", "300", log=log, check=False, timeout_s=120)
        raise
    finally:
        down_started = time.monotonic()
        engine.docker(*args, "down", "-v", "--remove-orphans", "--timeout", "30", timeout_s=600, log=log, check=False)
        timings["down -v"] = time.monotonic() - down_started
    label = f"label=com.docker.compose.project={PROJECT}"
    leftovers = {kind: engine.docker(*cmd, timeout_s=60).stdout.strip() for kind, cmd in (
        ("containers", ("ps", "-a", "-q", "--filter", label)),
        ("volumes", ("volume", "ls", "-q", "--filter", label)),
        ("networks", ("network", "ls", "-q", "--filter", label)))}
    # the cache's bound: a rebuilt image's old layers, BuildKit's cache beyond two images' worth
    engine.docker("image", "prune", "-f", timeout_s=300, check=False, log=log)
    engine.docker("builder", "prune", "-f", "--keep-storage", "6GB", timeout_s=300, check=False, log=log)
    stack = Stack(ps=ps, trainer_exit=int(trainer["ExitCode"]), trainer_log=trainer_log, job_status=job_status,
                  run_files=[Path(f).name for f in run_files], summary=summary, run_id=run_id, redis_keys=redis_keys,
                  targets=targets, up_ever=up_ever, training_series=training_series, at=at,
                  iterations_scraped=float(iterations[0]["value"][1]) if iterations else -1.0,
                  steps_scraped=float(steps[0]["value"][1]) if steps else -1.0,
                  dashboard_answers=answers, leftovers=leftovers, seen_up=seen_up, timings=timings)
    _report(stack)
    yield stack


def _report(s: Stack) -> None:
    print("\n-- docker compose up (private engine) --")
    for c in sorted(s.ps, key=lambda c: c["Service"]):
        print(f"  {c['Service']:15} {c['State']:8} health={c.get('Health') or '-':9} exit={c.get('ExitCode')}")
    print(f"  job {s.summary.get('iterations')} iterations, {s.summary.get('env_steps')} env steps: {s.job_status}")
    print(f"  run folder: {', '.join(sorted(s.run_files))}")
    print(f"  redis keys of run {s.run_id}: {len(s.redis_keys)}")
    for t in sorted(s.targets, key=lambda t: (t['labels']['job'], t['labels']['instance'])):
        key = (t["labels"]["job"], t["labels"]["instance"])
        print(f"  target {key[0]:10} {key[1]:28} now={t['health']:7} ever_up={s.up_ever.get(key)}")
    print(f"  vgaifoso series at the job's last scrape: {s.training_series}, iterations then: {s.iterations_scraped}")
    print("  " + ", ".join(f"{k} {v:.0f} s" for k, v in s.timings.items()))


def test_every_service_but_grafana_ran_healthy(stack):
    state = {c["Service"]: c for c in stack.ps}
    assert set(state) == RUNNING_SERVICES | {"trainer"}, "Grafana is left out offline; the rest all started"
    for name in RUNNING_SERVICES:
        assert state[name]["State"] == "running" and state[name]["Health"] == "healthy", state[name]
    assert set(compose()["services"]) - set(state) == {"grafana"}


def test_the_trainers_job_succeeded(stack):
    assert stack.trainer_exit == 0, stack.trainer_log[-3000:]
    assert stack.job_status == "SUCCEEDED", stack.job_status
    assert {"summary.json", "config.toml", "metrics.jsonl", "checkpoint.pt"} <= set(stack.run_files), stack.run_files
    s = stack.summary
    assert (s["algo"], s["env"], s["num_demos"]) == (ALGO, ENV, 2)
    assert s["iterations"] == ITERATIONS and s["env_steps"] == ITERATIONS * STEPS_PER_ITERATION, s


def test_prometheus_scraped_every_target(stack):
    jobs = {t["labels"]["job"] for t in stack.targets}
    assert jobs == SCRAPE_JOBS
    ray_instances = {t["labels"]["instance"] for t in stack.targets if t["labels"]["job"] == "ray"}
    assert len(ray_instances) == 2, f"the head and the one ray-worker: {ray_instances}"
    for t in stack.targets:
        key = (t["labels"]["job"], t["labels"]["instance"])
        assert stack.up_ever.get(key) == 1.0, f"{key} was never scraped successfully"
        assert key in stack.seen_up, f"{key} was not up while the job ran"
        if key[0] != "vgaifoso":  # the job's exporter ends with the job
            assert t["health"] == "up", t


def test_prometheus_holds_the_training_series(stack):
    assert stack.training_series >= 50, stack.training_series
    # The exporter lives as long as the job; its last 15 s scrape may come before the last iteration.
    assert 1 <= stack.iterations_scraped <= ITERATIONS
    assert stack.steps_scraped == stack.iterations_scraped * STEPS_PER_ITERATION


def test_the_redis_replay_holds_the_runs_records(stack):
    assert stack.run_id, "one run's series in Prometheus"
    fixed = {f"vgaifoso:{{{stack.run_id}}}:{name}" for name in ("index", "seq", "bytes", "counter", "meta")}
    records = set(stack.redis_keys) - fixed
    assert fixed & set(stack.redis_keys) and len(records) > 0, stack.redis_keys[:10]


def test_every_dashboard_panel_returns_data_from_the_stacks_prometheus(stack):
    """Grafana cannot run here; its panels' queries, as Grafana sends them, run against the real one."""
    rejected = [(n, t, q, a.get("error")) for n, t, q, a in stack.dashboard_answers if a.get("status") != "success"]
    empty = [(n, t, q) for n, t, q, a in stack.dashboard_answers if a.get("status") == "success"
             and not a["data"]["result"]]
    not_finite = [(n, t, q) for n, t, q, a in stack.dashboard_answers if a.get("status") == "success"
                  and any(not math.isfinite(float(r["value"][1])) for r in a["data"]["result"])]
    assert rejected == [], rejected
    assert empty == [], f"{len(empty)} of {len(stack.dashboard_answers)} panel queries returned nothing: {empty}"
    assert not_finite == [], not_finite
    assert len(stack.dashboard_answers) >= 50


def test_down_v_leaves_nothing_behind(stack):
    assert stack.leftovers == {"containers": "", "volumes": "", "networks": ""}
