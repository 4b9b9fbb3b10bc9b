"""Prometheus for real: promtool validates the shipped config, then a real Prometheus on a free
loopback port scrapes a short real training run (`vgaifoso train` on a local Ray) and every PromQL
expression of every dashboard is sent to its HTTP API the way Grafana would send it."""

from __future__ import annotations

import json
import math
import re
import subprocess
import time

import pytest

from conftest import tiny_config
from deploy_helpers import (PROMETHEUS, PROMETHEUS_CONFIG, PROMTOOL, VENV_BIN, child_env, dashboard_exprs, dashboards,
                            is_external, load_yaml, prometheus_config, running_prometheus, stop_process, substitute,
                            wait_for_line)
from services import metrics as m
from vgaifoso_core.config import to_toml

needs_prometheus = pytest.mark.skipif(
    not (PROMETHEUS and PROMTOOL), reason="Debian's prometheus package (prometheus, promtool) is not installed")

ALGO, ENV = "vgaifo-so", "InvertedPendulum-v5"
STEPS_PER_ITERATION = 256
"""2 workers x 1 env x 128 rollout steps (tiny_config)."""
METRICS_LINE = re.compile(r"metrics on http://127\.0\.0\.1:(\d+)/metrics \(run (\w+)\)")


@needs_prometheus
def test_promtool_accepts_the_shipped_config_and_rejects_a_broken_one(tmp_path):
    ok = subprocess.run([PROMTOOL, "check", "config", str(PROMETHEUS_CONFIG)], capture_output=True, text=True)
    assert ok.returncode == 0, ok.stdout + ok.stderr
    broken = load_yaml(PROMETHEUS_CONFIG)
    (ray_job,) = [j for j in broken["scrape_configs"] if j["job_name"] == "ray"]
    ray_job["dns_sd_configs"][0]["type"] = "CNAME"  # not a DNS-SD record type: the check must fail
    (tmp_path / "broken.yml").write_text(json.dumps(broken))
    bad = subprocess.run([PROMTOOL, "check", "config", str(tmp_path / "broken.yml")], capture_output=True, text=True)
    assert bad.returncode != 0


@pytest.fixture(scope="module")
def scraped_run(ip_demos, tmp_path_factory):
    """A real 8-iteration VGAIfO-SO run on a local Ray, its exporter scraped every second by a real
    Prometheus. Yields (prometheus, time of the last successful scrape, run id, iterations run)."""
    work = tmp_path_factory.mktemp("scraped-run")
    config = work / "tiny.toml"
    config.write_text(to_toml(tiny_config(ALGO, total_steps=8 * STEPS_PER_ITERATION)))
    log = work / "train.log"
    with open(log, "wb") as out:
        train = subprocess.Popen(
            [str(VENV_BIN / "vgaifoso"), "train", "--algo", ALGO, "--env", ENV, "--config", str(config),
             "--demos", str(ip_demos), "--workers", "2", "--envs-per-worker", "1", "--metrics-port", "0",
             "--out", str(work / "run")],
            stdout=out, stderr=subprocess.STDOUT, env=child_env(), cwd=work)
    try:
        match = wait_for_line(log, METRICS_LINE, train, timeout_s=120)
        port, run_id = int(match.group(1)), match.group(2)
        config = prometheus_config({"vgaifoso": [f"127.0.0.1:{port}"]}, scrape_interval="1s")
        with running_prometheus(work / "prometheus", config) as prom:
            assert train.wait(timeout=420) == 0, log.read_text()[-3000:]
            iterations = len((work / "run" / "metrics.jsonl").read_text().splitlines())
            time.sleep(3)  # let a failed scrape mark the series stale, as after any real run
            yield prom, last_scrape(prom, run_id), run_id, iterations
    finally:
        stop_process(train)


def last_scrape(prom, run_id: str) -> float:
    """The time of the last sample scraped from the run (after it, the exporter was gone)."""
    answer = prom.query(f'{m.ITERATIONS_TOTAL}{{run="{run_id}"}}[30m]')
    assert answer["status"] == "success", answer
    (series,) = answer["data"]["result"]
    return float(series["values"][-1][0])


def values_at(prom, expr: str, at: float) -> list[float]:
    answer = prom.query(expr, at)
    assert answer["status"] == "success", f"{expr}: {answer}"
    return [float(r["value"][1]) for r in answer["data"]["result"]]


@needs_prometheus
@pytest.mark.slow
def test_prometheus_scraped_the_whole_run(scraped_run):
    prom, at, run_id, iterations = scraped_run
    samples = prom.query(f'{m.ITERATIONS_TOTAL}{{run="{run_id}"}}[30m]')["data"]["result"][0]["values"]
    finals = [v for _, v in samples if float(v) == iterations]
    assert len(finals) >= 2, f"the final iteration count was scraped {len(finals)} times; the exporter left too early"
    assert iterations == 8
    (steps,) = values_at(prom, f'{m.ENV_STEPS_TOTAL}{{run="{run_id}"}}', at)
    assert steps == iterations * STEPS_PER_ITERATION
    assert values_at(prom, f'{m.ENV_STEPS_TOTAL}{{run="{run_id}"}}', time.time()) == [], \
        "after the run, its series are stale (why the queries below are evaluated at the last scrape)"
    (up,) = values_at(prom, 'up{job="vgaifoso"}', at)
    assert up == 1.0


@needs_prometheus
@pytest.mark.slow
def test_every_dashboard_query_returns_data(scraped_run):
    """Training-side queries must return finite data for the run; queries on Ray's and Redis's own
    exporters (EXTERNAL_METRICS in deploy_helpers) cannot, as neither runs here: for those the real
    Prometheus must accept the expression, which checks its syntax."""
    prom, at, run_id, _ = scraped_run
    variables = {"run": run_id, "algo": ALGO, "env": ENV}
    empty, not_finite, rejected, checked, external = [], [], [], 0, 0
    for name, board in dashboards().items():
        for title, expr in dashboard_exprs(board):
            query = substitute(expr, variables)
            answer = prom.query(query, at)
            if answer["status"] != "success":
                rejected.append((name, title, query, answer.get("error")))
                continue
            if is_external(expr):
                external += 1
                continue
            checked += 1
            result = answer["data"]["result"]
            if not result:
                empty.append((name, title, query))
            for r in result:
                if not math.isfinite(float(r["value"][1])):
                    not_finite.append((name, title, r["metric"]))
    print(f"\n{checked} queries checked for data, {external} external queries parsed only; "
          f"empty: {empty}; not finite: {not_finite}")
    assert rejected == []
    assert empty == [], "panels with no data: a metric is not fed, or the query is wrong"
    assert not_finite == []
    assert checked >= 30 and external >= 10


@needs_prometheus
@pytest.mark.slow
def test_dashboard_variables_list_the_run(scraped_run):
    prom, at, run_id, _ = scraped_run
    expected = {"run": run_id, "algo": ALGO, "env": ENV}
    for board in dashboards().values():
        for variable in board["templating"]["list"]:
            match = re.fullmatch(r"label_values\((.+), (\w+)\)", variable["query"]["query"])
            selector, label = match.group(1), match.group(2)
            selector = substitute(selector, {"algo": ".*", "env": ".*"})
            answer = prom.api(f"/api/v1/label/{label}/values", **{"match[]": selector, "start": f"{at - 600:.3f}",
                                                                     "end": f"{at:.3f}"})
            assert answer["status"] == "success" and expected[label] in answer["data"], (variable["name"], answer)


@needs_prometheus
@pytest.mark.slow
def test_panel_values_are_what_the_run_did(scraped_run):
    """A few panels whose numbers are known from the run's shape, so a wrong query cannot pass."""
    prom, at, run_id, iterations = scraped_run
    sel = f'{{run="{run_id}"}}'
    (lag0, lag1) = sorted(values_at(prom, f"{m.WORKER_VERSION_LAG}{sel}", at))
    assert lag0 == lag1 == 1.0, "synchronous loop: workers act one version behind the update"
    assert values_at(prom, f"{m.POLICY_VERSION}{sel}", at) == [float(iterations)]
    accuracies = values_at(prom, f"{m.DISCRIMINATOR_ACCURACY}{sel}", at)
    assert len(accuracies) == 3 and all(0.0 <= a <= 1.0 for a in accuracies)
    shares = values_at(prom, f'sum by (phase) (rate({m.ITERATION_PHASE_SECONDS}_sum{sel}[1m]))', at)
    assert len(shares) == len(m.PHASES) and all(0.0 <= s <= 1.0 for s in shares)
    (rate,) = values_at(prom, f"sum(rate({m.ENV_STEPS_TOTAL}{sel}[1m]))", at)
    assert 0 < rate < 1e5
