"""The Grafana dashboards and their provisioning: structure, metric names, and that they are what
deploy/grafana/build_dashboards.py makes. Whether their queries return data is test_prometheus.py's."""

from __future__ import annotations

import importlib.util
import json
import re
import sys

import pytest

from deploy_helpers import (DASHBOARD_DIR, DEPLOY, EXTERNAL_METRICS, base_metric, compose, dashboard_exprs,
                            dashboards, load_yaml, metric_names, panels)
from services import metrics as m

SPEC_NAMES = {spec.name for spec in m.SPECS}
HISTOGRAMS = {spec.name for spec in m.SPECS if spec.kind == "histogram"}
PROVISIONING = DEPLOY / "grafana" / "provisioning"
UIDS = {"training.json": "vgaifoso-training", "system.json": "vgaifoso-system"}


def builder():
    """deploy/grafana/build_dashboards.py as a module (it is a script, not in a package)."""
    if "build_dashboards" not in sys.modules:
        spec = importlib.util.spec_from_file_location("build_dashboards", DEPLOY / "grafana" / "build_dashboards.py")
        module = importlib.util.module_from_spec(spec)
        sys.modules["build_dashboards"] = module  # dataclasses look their module up there
        spec.loader.exec_module(module)
    return sys.modules["build_dashboards"]


def schema_lost(board: dict) -> list[str]:
    """What Grafana's dashboard schema does not hold of `board`: the paths of keys it drops, and of
    values it reads back otherwise, when the board goes through the schema's model. The model is
    Grafana's own, generated from its schema for Grafana 11.3 (the compose stack's), in PyPI's
    grafana-foundation-sdk: the dashboard, each panel plugin's options and field config, and the
    Prometheus query, each decoded by the model of its type."""
    from grafana_foundation_sdk.cog import plugins
    from grafana_foundation_sdk.cog.encoder import JSONEncoder
    from grafana_foundation_sdk.models.dashboard import Dashboard

    plugins.register_default_plugins()
    again = json.loads(json.dumps(Dashboard.from_json(board), cls=JSONEncoder))

    def lost(ours, theirs, path: str) -> list[str]:
        if isinstance(ours, dict):
            if not isinstance(theirs, dict):
                return [path]
            return [p for k, v in ours.items()
                    for p in ([f"{path}.{k}"] if k not in theirs else lost(v, theirs[k], f"{path}.{k}"))]
        if isinstance(ours, list):
            if not isinstance(theirs, list) or len(ours) != len(theirs):
                return [path]
            return [p for i, (a, b) in enumerate(zip(ours, theirs)) for p in lost(a, b, f"{path}[{i}]")]
        return [] if ours == theirs and type(ours) is type(theirs) else [f"{path}: {ours!r} read as {theirs!r}"]

    return lost(board, again, "")


def datasource_uid() -> str:
    (source,) = load_yaml(PROVISIONING / "datasources" / "prometheus.yml")["datasources"]
    return source["uid"]


def test_committed_json_is_what_the_builder_makes():
    built = builder().build()
    assert set(built) == set(dashboards()) == set(UIDS)
    for name, board in built.items():
        assert json.loads(json.dumps(board)) == dashboards()[name], f"{name} is stale: run build_dashboards.py"


def test_builder_check_flags_a_stale_file(tmp_path, monkeypatch):
    b = builder()
    for name, board in b.build().items():
        (tmp_path / name).write_text(b.render(board))
    monkeypatch.setattr(b, "OUT_DIR", tmp_path)
    assert b.main(["--check"]) == 0
    (tmp_path / "system.json").write_text((tmp_path / "system.json").read_text().replace("Redis ops/s", "Redis"))
    assert b.main(["--check"]) == 1


@pytest.mark.parametrize("name", sorted(UIDS))
def test_dashboard_json_is_what_grafanas_schema_holds(name):
    from grafana_foundation_sdk.cog import runtime
    from grafana_foundation_sdk.models import prometheus

    from grafana_foundation_sdk.models.dashboard import Dashboard, RowPanel

    board = dashboards()[name]
    assert schema_lost(board) == []
    shown = []
    for panel in Dashboard.from_json(board).panels:
        shown += (panel.panels or []) if isinstance(panel, RowPanel) else [panel]
    assert len(shown) == len(panels(board))
    for panel in shown:
        assert runtime.panelcfg_config(panel.type_val) is not None, f"{panel.title}: no Grafana panel type {panel.type_val}"
        assert panel.targets and all(isinstance(t, prometheus.Dataquery) for t in panel.targets), panel.title


def test_the_schema_check_flags_what_grafana_would_not_read():
    board = json.loads(json.dumps(dashboards()["training.json"]))
    board["panels"][0]["gridpos"] = board["panels"][0].pop("gridPos")  # a key of the wrong case
    board["panels"][1]["targets"][0]["expression"] = "up"  # a Prometheus query has `expr`
    board["refreshInterval"] = "10s"  # the dashboard's is `refresh`
    assert schema_lost(board) == [".panels[0].gridpos", ".panels[1].targets[0].expression", ".refreshInterval"]


@pytest.mark.parametrize("name", sorted(UIDS))
def test_dashboard_has_the_required_fields(name):
    board = dashboards()[name]
    uid = datasource_uid()
    assert board["uid"] == UIDS[name] and board["title"] and board["schemaVersion"] >= 36
    assert board.get("id") is None, "provisioned dashboards carry no database id"
    variables = {v["name"]: v for v in board["templating"]["list"]}
    assert set(variables) == {"run", "algo", "env"}
    for v in variables.values():
        assert v["type"] == "query" and v["datasource"] == {"type": "prometheus", "uid": uid}
        assert re.fullmatch(rf"label_values\({m.ITERATIONS_TOTAL}(\{{.*\}})?, {v['name']}\)", v["query"]["query"])
        assert v["includeAll"] and v["allValue"] == ".*"
    shown = panels(board)
    assert len(shown) >= 10
    ids = [p["id"] for p in board["panels"]]
    assert len(ids) == len(set(ids)), "panel ids are unique"
    for p in shown:
        assert p["title"] and p["description"], p
        assert p["datasource"] == {"type": "prometheus", "uid": uid}, p["title"]
        assert p["targets"], p["title"]
        refs = [t["refId"] for t in p["targets"]]
        assert len(refs) == len(set(refs)), p["title"]
        for t in p["targets"]:
            assert t["expr"].strip() and t["datasource"]["uid"] == uid, p["title"]


@pytest.mark.parametrize("name", sorted(UIDS))
def test_panels_do_not_overlap_and_fit_the_grid(name):
    cells: dict[tuple[int, int], str] = {}
    for p in dashboards()[name]["panels"]:
        g = p["gridPos"]
        assert 0 <= g["x"] and g["x"] + g["w"] <= 24 and g["h"] >= 1, p["title"]
        for x in range(g["x"], g["x"] + g["w"]):
            for y in range(g["y"], g["y"] + g["h"]):
                assert (x, y) not in cells, f"{p['title']} overlaps {cells[(x, y)]}"
                cells[(x, y)] = p["title"]


def test_every_vgaifoso_metric_queried_is_an_exporter_constant():
    for name, board in dashboards().items():
        for title, expr in dashboard_exprs(board):
            for metric in metric_names(expr):
                if metric.startswith("vgaifoso_"):
                    assert base_metric(metric, HISTOGRAMS) in SPEC_NAMES, f"{name} / {title}: {metric}"
                else:
                    assert metric == "up" or metric in EXTERNAL_METRICS, f"{name} / {title}: {metric}"


def test_histogram_series_are_only_used_with_their_suffixes():
    for board in dashboards().values():
        for title, expr in dashboard_exprs(board):
            assert not (metric_names(expr) & HISTOGRAMS), f"{title}: a histogram has no series of its bare name"


def test_training_dashboard_shows_every_exported_metric():
    queried = {base_metric(n, HISTOGRAMS) for _, e in dashboard_exprs(dashboards()["training.json"])
               for n in metric_names(e)}
    assert SPEC_NAMES - queried == set()


def test_every_vgaifoso_selector_is_filtered_by_the_dashboard_variables():
    selector = re.compile(r"(vgaifoso_[a-z0-9_]+)(\{[^}]*\})?")
    for board in dashboards().values():
        for title, expr in dashboard_exprs(board):
            for metric, labels in selector.findall(expr):
                for var in ("run", "algo", "env"):
                    assert f'{var}=~"${var}"' in labels, f"{title}: {metric} is not filtered by ${var}"


def test_rates_use_grafanas_rate_interval():
    for board in dashboards().values():
        for title, expr in dashboard_exprs(board):
            for window in re.findall(r"\[([^\]]+)\]", expr):
                assert window == "$__rate_interval", f"{title}: fixed window [{window}]"


def test_provisioning_points_at_the_mounted_dashboards_and_prometheus():
    (source,) = load_yaml(PROVISIONING / "datasources" / "prometheus.yml")["datasources"]
    (provider,) = load_yaml(PROVISIONING / "dashboards" / "vgaifoso.yml")["providers"]
    services = compose()["services"]
    grafana = services["grafana"]
    mounts = {v.split(":")[0]: v.split(":")[1] for v in grafana["volumes"]}
    assert mounts["./deploy/grafana/dashboards"] == provider["options"]["path"]
    assert mounts["./deploy/grafana/provisioning"] == "/etc/grafana/provisioning"
    assert provider["type"] == "file" and provider["allowUiUpdates"] is False
    assert source["type"] == "prometheus" and source["url"] == "http://prometheus:9090" and "prometheus" in services
    home = grafana["environment"]["GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH"]
    assert home.startswith(provider["options"]["path"] + "/") and (DASHBOARD_DIR / home.rsplit("/", 1)[1]).is_file()
    scrape_interval = load_yaml(DEPLOY / "prometheus" / "prometheus.yml")["global"]["scrape_interval"]
    assert source["jsonData"]["timeInterval"] == scrape_interval, "$__rate_interval follows the scrape interval"
