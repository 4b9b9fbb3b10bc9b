"""Write the Grafana dashboards in deploy/grafana/dashboards/ from the panel lists below.

The panels are data here, not hand-edited JSON, so every panel gets the same datasource (by uid),
the same run/algo/env filter and a grid position that does not overlap, and the metric names come
from the constants in `services.metrics`: renaming a metric there and running this script renames it
on every panel. The JSON files are committed (Grafana reads them as they are); a test regenerates
them and fails if they differ, so the two cannot drift apart.

    python deploy/grafana/build_dashboards.py           # rewrite the JSON files
    python deploy/grafana/build_dashboards.py --check   # exit 1 if they are out of date
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass, field
from pathlib import Path

from services import metrics as m

HERE = Path(__file__).resolve().parent
OUT_DIR = HERE / "dashboards"
DATASOURCE_UID = "vgaifoso-prometheus"
"""The provisioned Prometheus datasource (provisioning/datasources/prometheus.yml); panels name it by uid,
so a datasource renamed in the UI does not break them."""
DATASOURCE = {"type": "prometheus", "uid": DATASOURCE_UID}
SCHEMA_VERSION = 39
"""Grafana 10.4-11.x dashboards; older schemas are migrated on load, newer ones may not be understood."""
TRAINING_UID = "vgaifoso-training"
SYSTEM_UID = "vgaifoso-system"
RUN = '{run=~"$run", algo=~"$algo", env=~"$env"}'
"""The dashboard variables as a label filter; every vgaifoso_* series carries these three labels."""


def sel(**extra: str) -> str:
    """The run/algo/env filter plus exact matchers (value) or regex ones (value starting with '~')."""
    parts = ['run=~"$run"', 'algo=~"$algo"', 'env=~"$env"']
    for label, value in extra.items():
        op, value = ("=~", value[1:]) if value.startswith("~") else ("!=", value[1:]) if value.startswith("!") \
            else ("=", value)
        parts.append(f'{label}{op}"{value}"')
    return "{" + ", ".join(parts) + "}"


def rate(name: str, selector: str = RUN, fn: str = "rate") -> str:
    return f"{fn}({name}{selector}[$__rate_interval])"


@dataclass
class Target:
    expr: str
    legend: str = ""


@dataclass
class Panel:
    title: str
    description: str
    targets: list[Target]
    kind: str = "timeseries"
    unit: str = "short"
    width: int = 8
    height: int = 8
    min: float | None = None
    max: float | None = None
    stack: bool = False
    decimals: int | None = None
    right_axis_unit: dict[str, str] = field(default_factory=dict)
    """refId -> unit: those series go on a right-hand axis in that unit (e.g. bytes beside records)."""


@dataclass
class Row:
    title: str
    panels: list[Panel]


def _target_json(t: Target, ref: str) -> dict:
    return {"refId": ref, "datasource": DATASOURCE, "expr": t.expr, "legendFormat": t.legend or "__auto",
            "range": True, "instant": False, "editorMode": "code"}


def _panel_json(p: Panel, panel_id: int, x: int, y: int) -> dict:
    defaults: dict = {"unit": p.unit}
    if p.min is not None:
        defaults["min"] = p.min
    if p.max is not None:
        defaults["max"] = p.max
    if p.decimals is not None:
        defaults["decimals"] = p.decimals
    refs = [chr(ord("A") + i) for i in range(len(p.targets))]
    overrides = [{"matcher": {"id": "byFrameRefID", "options": ref},
                  "properties": [{"id": "unit", "value": unit}, {"id": "custom.axisPlacement", "value": "right"}]}
                 for ref, unit in p.right_axis_unit.items()]
    if p.kind == "timeseries":
        defaults["custom"] = {"drawStyle": "line", "lineWidth": 1, "fillOpacity": 10 if p.stack else 0,
                              "showPoints": "never", "spanNulls": True,
                              "stacking": {"mode": "normal" if p.stack else "none", "group": "A"}}
        options: dict = {"legend": {"displayMode": "list", "placement": "bottom", "showLegend": True},
                         "tooltip": {"mode": "multi", "sort": "desc"}}
    else:  # stat: the last value of each series
        defaults["color"] = {"mode": "thresholds"}
        defaults["thresholds"] = {"mode": "absolute", "steps": [{"color": "blue", "value": None}]}
        options = {"reduceOptions": {"calcs": ["lastNotNull"], "fields": "", "values": False},
                   "colorMode": "value", "graphMode": "area", "textMode": "value_and_name", "justifyMode": "auto",
                   "orientation": "auto"}
    return {"id": panel_id, "type": p.kind, "title": p.title, "description": p.description,
            "datasource": DATASOURCE, "gridPos": {"h": p.height, "w": p.width, "x": x, "y": y},
            "targets": [_target_json(t, ref) for t, ref in zip(p.targets, refs)],
            "fieldConfig": {"defaults": defaults, "overrides": overrides}, "options": options}


def _variable(name: str, label: str, query: str) -> dict:
    # No `definition` (the UI's copy of the query string): Grafana's dashboard schema has no such field.
    return {"name": name, "label": label, "type": "query", "datasource": DATASOURCE,
            "query": {"query": query, "refId": f"{name}-variable", "qryType": 1},
            "refresh": 2, "includeAll": True, "multi": True, "allValue": ".*", "sort": 1,
            "current": {"selected": True, "text": ["All"], "value": ["$__all"]}, "options": [], "hide": 0}


TEMPLATING = [
    _variable("algo", "Algorithm", f"label_values({m.ITERATIONS_TOTAL}, algo)"),
    _variable("env", "Env", f'label_values({m.ITERATIONS_TOTAL}{{algo=~"$algo"}}, env)'),
    _variable("run", "Run", f'label_values({m.ITERATIONS_TOTAL}{{algo=~"$algo", env=~"$env"}}, run)'),
]
"""Chained: the env list follows the chosen algorithms, the run list both. A run's series appear
with its first iteration; `vgaifoso_iterations_total` exists from the exporter's start."""


def dashboard(uid: str, title: str, description: str, rows: list[Row], link_to: tuple[str, str]) -> dict:
    """Lay the rows out on Grafana's 24-column grid, panels left to right, wrapping."""
    panels: list[dict] = []
    y, next_id = 0, 1
    for row in rows:
        panels.append({"id": next_id, "type": "row", "title": row.title, "collapsed": False, "panels": [],
                       "gridPos": {"h": 1, "w": 24, "x": 0, "y": y}})
        next_id += 1
        y += 1
        x, row_height = 0, 0
        for p in row.panels:
            if x + p.width > 24:
                x, y, row_height = 0, y + row_height, 0
            panels.append(_panel_json(p, next_id, x, y))
            next_id += 1
            x += p.width
            row_height = max(row_height, p.height)
        y += row_height
    link_uid, link_title = link_to
    return {
        "uid": uid, "title": title, "description": description, "tags": ["vgaifoso"], "editable": False,
        "schemaVersion": SCHEMA_VERSION, "version": 1, "timezone": "browser", "graphTooltip": 1,
        "refresh": "30s", "time": {"from": "now-3h", "to": "now"}, "fiscalYearStartMonth": 0, "liveNow": False,
        "annotations": {"list": [{"builtIn": 1, "datasource": {"type": "grafana", "uid": "-- Grafana --"},
                                  "enable": True, "hide": True, "iconColor": "rgba(0, 211, 255, 1)",
                                  "name": "Annotations & Alerts", "type": "dashboard"}]},
        "links": [{"title": link_title, "type": "link", "url": f"/d/{link_uid}", "icon": "dashboard",
                   "keepTime": True, "includeVars": True, "asDropdown": False, "targetBlank": False, "tags": []}],
        "templating": {"list": TEMPLATING},
        "panels": panels,
    }


# -- the training dashboard -------------------------------------------------------------------------

PHASE_SUM = f"{m.ITERATION_PHASE_SECONDS}_sum"
PHASE_COUNT = f"{m.ITERATION_PHASE_SECONDS}_count"
PHASE_BUCKET = f"{m.ITERATION_PHASE_SECONDS}_bucket"
PHASE_RAN = f"sum by (phase) ({rate(PHASE_COUNT)}) > 0"
"""The phases that ran in the window, with how often."""

TRAINING_ROWS = [
    Row("Imitation", [
        Panel("Normalized return (last evaluation)",
              "0 = uniform random actions, 1 = the demonstrator's mean return; deterministic policy on the true "
              "reward, which the imitator never trains on.",
              [Target(f"{m.EVAL_NORMALIZED_RETURN}{RUN}", "{{algo}} {{env}} {{run}}")], kind="stat", width=6,
              decimals=3),
        Panel("Learning curve: normalized return",
              "The normalized return of each evaluation over the run; read it against 'Env steps' beside it.",
              [Target(f"{m.EVAL_NORMALIZED_RETURN}{RUN}", "{{algo}} {{env}} {{run}}")], width=12),
        Panel("Env steps", "Environment steps taken by all rollout workers so far (the learning curve's x axis).",
              [Target(f"{m.ENV_STEPS_TOTAL}{RUN}", "{{run}}")], kind="stat", width=6),
        Panel("Mean true return (last evaluation)", "Mean episode return on the env's own reward, unnormalized.",
              [Target(f"{m.EVAL_MEAN_RETURN}{RUN}", "{{run}}")], width=8),
        Panel("Iterations and policy version",
              "Training iterations completed, and the version of the newest policy weights broadcast (one per PPO "
              "update).",
              [Target(f"{m.ITERATIONS_TOTAL}{RUN}", "iterations {{run}}"),
               Target(f"{m.POLICY_VERSION}{RUN}", "policy version {{run}}")], width=8),
        Panel("Run wall time", "Wall time of the run, resumed segments included.",
              [Target(f"{m.RUN_WALL_SECONDS}{RUN}", "{{run}}")], kind="stat", unit="s", width=8),
    ]),
    Row("State observer", [
        Panel("Observer loss",
              "MSE of the observer's predicted states on the imitator's own (frames, state) pairs, targets "
              "standardized.",
              [Target(f"{m.LOSS}{sel(loss='observer_mse')}", "{{run}}")], width=12),
        Panel("Observer L2 error on true states",
              "Mean L2 distance between predicted and true states, in state units: 'expert' is held-out demo "
              "states (analysis only, never trained on), 'imitator' the imitator's own.",
              [Target(f"{m.OBSERVER_L2_ERROR}{RUN}", "{{side}} {{run}}")], width=12),
    ]),
    Row("Discriminator", [
        Panel("Discriminator loss",
              "-(E_imitator[log D] + E_expert[log(1 - D)]); 2 ln 2 = 1.386 when D cannot tell the two apart.",
              [Target(f"{m.LOSS}{sel(loss='discriminator')}", "{{run}}")], width=12),
        Panel("Discriminator accuracy",
              "Accuracy on imitator and on expert transitions, and their mean ('both'); 0.5 is chance.",
              [Target(f"{m.DISCRIMINATOR_ACCURACY}{RUN}", "{{side}} {{run}}")], unit="percentunit", min=0, max=1,
              width=12),
    ]),
    Row("Policy (PPO)", [
        Panel("PPO losses", "Clipped surrogate policy loss and value loss of the last PPO update.",
              [Target(f"{m.LOSS}{sel(loss='~ppo_policy|ppo_value')}", "{{loss}} {{run}}")], width=6),
        Panel("Policy entropy", "Mean entropy of the action distribution in the last update, nats.",
              [Target(f"{m.PPO_ENTROPY}{RUN}", "{{run}}")], width=6),
        Panel("Approximate KL", "KL(old || new) of the last update (k3 estimator), nats; large values mean steps "
                                "too big for the clip range.",
              [Target(f"{m.PPO_APPROX_KL}{RUN}", "{{run}}")], width=6),
        Panel("Clip fraction", "Fraction of samples whose probability ratio was clipped in the last update.",
              [Target(f"{m.PPO_CLIP_FRACTION}{RUN}", "{{run}}")], unit="percentunit", min=0, width=6),
    ]),
    Row("Throughput", [
        Panel("Env steps/s",
              "Rate of the env-step counter (whole iterations, learners included), and the rollout phase's own "
              "rate (stepping and rendering only).",
              [Target(f"sum by (run) ({rate(m.ENV_STEPS_TOTAL)})", "overall {{run}}"),
               Target(f"{m.ROLLOUT_THROUGHPUT}{RUN}", "rollout phase {{run}}")], width=6),
        Panel("Frames rendered/s", "Camera frames rendered per second by all rollout workers.",
              [Target(f"sum by (run) ({rate(m.FRAMES_RENDERED_TOTAL)})", "{{run}}")], width=6),
        Panel("Learner throughput", "Samples each learner consumed per second in its last update.",
              [Target(f"{m.LEARNER_THROUGHPUT}{RUN}", "{{learner}} {{run}}")], width=6),
        Panel("Replay store size", "Records the replay store holds (left) and the bytes they take (right).",
              [Target(f"{m.REPLAY_RECORDS}{RUN}", "records {{run}}"),
               Target(f"{m.REPLAY_BYTES}{RUN}", "bytes {{run}}")], width=6, right_axis_unit={"B": "bytes"}),
    ]),
    Row("Runtime", [
        Panel("Policy version lag per worker",
              "Newest policy version minus the one each rollout worker acted with; 1 is the strict schedule's "
              "normal value (workers act, then PPO makes the next version), 2 the overlapped one's. 'PPO lag': "
              "versions between the policy PPO starts from and the batch's actions (0 strict, 1 overlapped).",
              [Target(f"{m.WORKER_VERSION_LAG}{RUN}", "worker {{worker}} {{run}}"),
               Target(f"{m.POLICY_LAG}{RUN}", "PPO lag {{run}}")], width=8, decimals=0),
        Panel("Share of wall time by phase",
              "Seconds spent per second of wall time in each phase (rate of the histogram's _sum), stacked; "
              "'render' is left out because it is a part of 'rollout'; under the overlapped schedule 'rollout' runs "
              "beside the learners' phases, so the stack can pass 100%.",
              [Target(f"sum by (phase) ({rate(PHASE_SUM, sel(phase='!render'))})", "{{phase}}")],
              unit="percentunit", stack=True, width=8),
        # Both only where the phase ran in the window (its _count rose): a phase that did not (checkpoint,
        # every checkpoint_every iterations) would be 0/0, NaN, instead of no point.
        Panel("Iteration time by phase (mean)", "Mean seconds one iteration spent in each phase (_sum / _count), "
                                                 "for the phases that ran in the window.",
              [Target(f"sum by (phase) ({rate(PHASE_SUM)}) / ({PHASE_RAN})", "{{phase}}")],
              unit="s", width=8),
        Panel("Iteration time by phase (p90)", "90th percentile of one iteration's time per phase, from the "
                                                "histogram buckets: shows spikes that the mean hides.",
              [Target(f"histogram_quantile(0.9, sum by (phase, le) ({rate(PHASE_BUCKET)}) and on (phase) ({PHASE_RAN}))",
                      "{{phase}}")],
              unit="s", width=8),
    ]),
    Row("Faults", [
        Panel("Actor restarts", "Actors restarted after a failure, by role, in the run so far.",
              [Target(f"sum by (actor_kind) ({m.ACTOR_RESTARTS_TOTAL}{RUN})", "{{actor_kind}}")], width=8,
              decimals=0),
        Panel("Replay records lost or rejected",
              "Records lost with a killed rollout worker, and records the store refused as corrupt or of a wrong "
              "schema, in the run so far.",
              [Target(f"sum by (run) ({m.REPLAY_RECORDS_LOST_TOTAL}{RUN})", "lost {{run}}"),
               Target(f"sum by (run) ({m.REPLAY_RECORDS_REJECTED_TOTAL}{RUN})", "rejected {{run}}")], width=8,
              decimals=0),
        Panel("Learner updates skipped", "Updates skipped because a loss or gradient was not finite, by learner.",
              [Target(f"{m.LEARNER_UPDATES_SKIPPED_TOTAL}{RUN}", "{{learner}} {{run}}")], width=8, decimals=0),
    ]),
]

# -- the system dashboard ---------------------------------------------------------------------------

SYSTEM_ROWS = [
    Row("Scrape targets", [
        Panel("Targets up", "1 while Prometheus scrapes the target: the coordinator's exporter (vgaifoso), Ray's "
                            "nodes (ray), the Redis exporter (redis).",
              [Target('up{job=~"vgaifoso|ray|redis"}', "{{job}} {{instance}}")], min=0, max=1, width=12,
              decimals=0),
        Panel("Replay store as the coordinator sees it", "Bytes the run's records take in the replay store "
                                                         "(embedded or Redis), from the coordinator's exporter.",
              [Target(f"{m.REPLAY_BYTES}{RUN}", "{{run}}")], unit="bytes", width=12),
    ]),
    Row("Ray cluster", [
        Panel("Actors by state", "Ray actors per state (Ray emits partial counts from several processes: summed).",
              [Target("sum by (State) (ray_actors)", "{{State}}")], width=8),
        Panel("Alive actors by class", "Actors alive, by class: rollout workers, learners, the replay actor.",
              [Target('sum by (Name) (ray_actors{State=~"ALIVE.*"})', "{{Name}}")], width=8),
        Panel("Tasks by state", "Ray tasks and actor calls per state.",
              [Target("sum by (State) (ray_tasks)", "{{State}}")], width=8),
        Panel("Logical resources in use", "CPUs and GPUs that actors hold, against the cluster's total.",
              [Target('sum by (Name) (ray_resources{State="USED", Name=~"CPU|GPU"})', "{{Name}} used"),
               Target('sum by (Name) (ray_resources{Name=~"CPU|GPU"})', "{{Name}} total")], width=8),
        Panel("Object store memory", "Object store bytes by location: shared memory, spilled to disk, worker heap. "
                                     "Policy weights are broadcast through it once per iteration.",
              [Target("sum by (Location) (ray_object_store_memory)", "{{Location}}")], unit="bytes", width=8),
        Panel("Workers killed by Ray's memory monitor", "Tasks and actors the out-of-memory killer ended. Ray "
                                                        "exports the counter only once the killer has acted: "
                                                        "until then this shows 0, not No data.",
              [Target("sum by (Name) (increase(ray_memory_manager_worker_eviction_total[$__rate_interval]))"
                      " or on() vector(0)", "{{Name}}")], width=8),
        Panel("Node memory used", "Physical memory used per Ray node.",
              [Target("ray_node_mem_used / ray_node_mem_total", "{{instance}}")], unit="percentunit", min=0, max=1,
              width=12),
        Panel("Node CPU utilization", "CPU use per Ray node, percent of all its cores.",
              [Target("ray_node_cpu_utilization", "{{instance}}")], unit="percent", min=0, width=12),
    ]),
    Row("Redis", [
        Panel("Redis memory", "Memory Redis uses against its maxmemory; with noeviction, writes fail once it is "
                              "reached instead of losing records silently.",
              [Target("redis_memory_used_bytes", "used"), Target("redis_memory_max_bytes", "maxmemory")],
              unit="bytes", width=8),
        Panel("Redis memory headroom", "used_memory / maxmemory.",
              [Target("redis_memory_used_bytes / redis_memory_max_bytes", "{{instance}}")], unit="percentunit",
              min=0, max=1, width=8),
        Panel("Redis ops/s", "Commands processed per second, all commands together.",
              [Target("rate(redis_commands_processed_total[$__rate_interval])", "{{instance}}")], unit="ops",
              width=8),
        Panel("Redis ops/s by command", "The busiest commands (pipelined SETs from workers, batched reads from "
                                        "learners).",
              [Target("topk(8, sum by (cmd) (rate(redis_commands_total[$__rate_interval])))", "{{cmd}}")],
              unit="ops", width=8),
        Panel("Redis keys and clients", "Keys in each database and connected clients.",
              [Target("sum by (db) (redis_db_keys)", "keys {{db}}"),
               Target("redis_connected_clients", "clients")], width=8),
        Panel("Redis evictions and rejected connections",
              "Both stay 0 in a healthy run: noeviction never evicts, and rejected connections mean maxclients.",
              [Target("rate(redis_evicted_keys_total[$__rate_interval])", "evicted keys/s"),
               Target("rate(redis_rejected_connections_total[$__rate_interval])", "rejected connections/s")],
              width=8),
    ]),
]


def build() -> dict[str, dict]:
    """File name -> dashboard JSON."""
    return {
        "training.json": dashboard(
            TRAINING_UID, "VGAIfO-SO training",
            "One training run: imitation quality, the observer, the discriminator, PPO, throughput and faults.",
            TRAINING_ROWS, (SYSTEM_UID, "System")),
        "system.json": dashboard(
            SYSTEM_UID, "VGAIfO-SO system",
            "The machinery under a run: scrape targets, the Ray cluster, the Redis replay store.",
            SYSTEM_ROWS, (TRAINING_UID, "Training")),
    }


def render(board: dict) -> str:
    return json.dumps(board, indent=2, sort_keys=False) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="exit 1 if a committed dashboard is out of date")
    args = parser.parse_args(argv)
    stale = []
    for name, board in build().items():
        path = OUT_DIR / name
        text = render(board)
        if args.check:
            if not path.is_file() or path.read_text() != text:
                stale.append(name)
        else:
            path.write_text(text)
            print(f"wrote {path}")
    if stale:
        print(f"out of date: {', '.join(stale)}; run python {Path(__file__).relative_to(HERE.parent.parent)}",
              file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
