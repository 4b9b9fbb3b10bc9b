"""The metrics module: naming rules over every metric, and what a real HTTP scrape returns."""

from __future__ import annotations

import re
import socket
import urllib.request

import pytest
from conftest import heavy_libraries_loaded_by
from prometheus_client.parser import text_string_to_metric_families

from services import metrics as m
from services.metrics import MetricsExporter

RUN = {"run": "r1", "algo": "vgaifoso", "env": "Hopper-v5"}


def iteration_dict(env_steps: int, iteration: int) -> dict[str, float]:
    """The keys a VGAIfO-SO iteration of the core trainer produces, with made-up values."""
    return {
        "iteration": iteration, "env_steps": env_steps, "frames_rendered": 256,
        "observer_loss": 0.25, "observer_l2_error_imitator": 0.4, "observer_l2_error_expert": 0.5,
        "discriminator_loss": 1.2, "discriminator_accuracy": 0.75, "discriminator_accuracy_imitator": 0.7,
        "discriminator_accuracy_expert": 0.8, "discriminator_d_imitator_mean": 0.6,
        "ppo_policy_loss": -0.01, "ppo_value_loss": 0.3, "ppo_entropy": 1.4, "ppo_approx_kl": 0.02,
        "ppo_clip_fraction": 0.1, "ppo_grad_norm": 0.5, "imitation_reward_mean": 0.7,
        "normalized_return": 0.42, "eval_mean_return": 123.0, "eval_std_return": 5.0,
        "time_rollout_s": 2.0, "time_render_s": 0.8, "time_reward_model_update_s": 1.0,
        "time_observer_train_s": 0.6, "time_observer_inference_s": 0.3, "time_discriminator_s": 0.05,
        "time_observer_analysis_s": 0.01, "time_reward_s": 0.001, "time_ppo_s": 0.4, "time_eval_s": 1.5,
        "wall_time_s": 12.0 * iteration,
    }


def scrape(port: int) -> dict[tuple[str, frozenset], float]:
    """GET /metrics on the real port and parse it: {(sample name, labels): value}."""
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5) as response:
        text = response.read().decode()
    return {(s.name, frozenset(s.labels.items())): s.value
            for family in text_string_to_metric_families(text) for s in family.samples}


def key(name: str, **labels: str) -> tuple[str, frozenset]:
    return name, frozenset({**RUN, **labels}.items())


@pytest.fixture
def exporter():
    e = MetricsExporter(**RUN)
    yield e
    e.stop()


def test_names_follow_prometheus_conventions():
    constants = {v for k, v in vars(m).items() if k.isupper() and isinstance(v, str) and v.startswith("vgaifoso")}
    specs = {spec.name: spec for spec in m.SPECS}
    assert constants == set(specs), "every constant has a spec and every spec a constant"
    assert len(specs) == len(m.SPECS)
    for name, spec in specs.items():
        assert re.fullmatch(r"vgaifoso_[a-z0-9_]+", name), name
        assert name.endswith("_total") == (spec.kind == "counter"), name
        if spec.unit:
            assert name.removesuffix("_total").endswith(f"_{spec.unit}"), name
        assert not set(spec.labels) & set(m.COMMON_LABELS)
    for name in (m.ITERATION_PHASE_SECONDS, m.RUN_WALL_SECONDS):
        assert specs[name].unit == "seconds"
    assert specs[m.REPLAY_BYTES].unit == "bytes"


def test_scrape_after_two_iterations(exporter):
    exporter.record_iteration(iteration_dict(env_steps=256, iteration=1))
    exporter.record_iteration(iteration_dict(env_steps=768, iteration=2) | {"unknown_key": 3.0, "note": "text",
                                                                           "joint_loss": 0.9})
    port = exporter.start_http()
    s = scrape(port)
    assert s[key(m.ENV_STEPS_TOTAL)] == 768  # first value whole, then the delta 512
    assert s[key(m.ITERATIONS_TOTAL)] == 2
    assert s[key(m.FRAMES_RENDERED_TOTAL)] == 512  # a per-iteration count: summed
    assert s[key(m.ROLLOUT_THROUGHPUT)] == pytest.approx(512 / 2.0)
    assert s[key(m.LOSS, loss="observer_mse")] == 0.25
    assert s[key(m.LOSS, loss="discriminator")] == 1.2
    assert s[key(m.LOSS, loss="ppo_policy")] == -0.01
    assert s[key(m.LOSS, loss="ppo_value")] == 0.3
    assert s[key(m.LOSS, loss="joint")] == 0.9  # only runs with observer.joint_weight have it
    assert s[key(m.PPO_ENTROPY)] == 1.4
    assert s[key(m.PPO_APPROX_KL)] == 0.02
    assert s[key(m.PPO_CLIP_FRACTION)] == 0.1
    assert s[key(m.DISCRIMINATOR_ACCURACY, side="both")] == 0.75
    assert s[key(m.DISCRIMINATOR_ACCURACY, side="imitator")] == 0.7
    assert s[key(m.DISCRIMINATOR_ACCURACY, side="expert")] == 0.8
    assert s[key(m.OBSERVER_L2_ERROR, side="expert")] == 0.5
    assert s[key(m.EVAL_NORMALIZED_RETURN)] == 0.42
    assert s[key(m.EVAL_MEAN_RETURN)] == 123.0
    assert s[key(m.RUN_WALL_SECONDS)] == 24.0
    assert s[key(m.ITERATION_PHASE_SECONDS + "_count", phase="rollout")] == 2
    assert s[key(m.ITERATION_PHASE_SECONDS + "_sum", phase="rollout")] == pytest.approx(4.0)
    assert s[key(m.ITERATION_PHASE_SECONDS + "_sum", phase="ppo")] == pytest.approx(0.8)
    assert s[key(m.ITERATION_PHASE_SECONDS + "_bucket", phase="discriminator", le="0.1")] == 2
    assert s[key(m.ITERATION_PHASE_SECONDS + "_count", phase="checkpoint")] == 0
    assert s[key(m.LEARNER_UPDATES_SKIPPED_TOTAL, learner="policy")] == 0
    assert not any("unknown" in name for name, _ in s)

    # A dict without PPO (discriminator warm-up) leaves the PPO gauges as they were.
    exporter.record_iteration({"env_steps": 1024, "iteration": 3, "observer_loss": 0.2, "time_rollout_s": 4.0})
    s = scrape(port)
    assert s[key(m.ENV_STEPS_TOTAL)] == 1024
    assert s[key(m.LOSS, loss="observer_mse")] == 0.2
    assert s[key(m.LOSS, loss="ppo_value")] == 0.3
    assert s[key(m.LOSS, loss="joint")] == 0.9  # only runs with observer.joint_weight have it
    assert s[key(m.ROLLOUT_THROUGHPUT)] == pytest.approx(256 / 4.0)


def test_rollout_throughput_from_the_first_iteration_of_a_fresh_run():
    """A job whose exporter is scraped once, after its first iteration, still shows a rate; a resumed
    run's first record (a total over many iterations) shows none until its second."""
    fresh, resumed = MetricsExporter(**RUN), MetricsExporter(**RUN)
    try:
        fresh.record_iteration(iteration_dict(env_steps=256, iteration=1))
        assert scrape(fresh.start_http())[key(m.ROLLOUT_THROUGHPUT)] == pytest.approx(256 / 2.0)
        resumed.record_iteration(iteration_dict(env_steps=5 * 256, iteration=5))
        port = resumed.start_http()
        assert key(m.ROLLOUT_THROUGHPUT) not in scrape(port)
        resumed.record_iteration(iteration_dict(env_steps=6 * 256, iteration=6) | {"time_rollout_s": 4.0})
        assert scrape(port)[key(m.ROLLOUT_THROUGHPUT)] == pytest.approx(256 / 4.0)
    finally:
        fresh.stop()
        resumed.stop()


def test_engine_keys_reach_their_metrics(exporter):
    """The Ray engine's per-iteration keys: running totals become counters, the rest gauges."""
    base = {"env_steps": 512, "iteration": 1, "policy_version": 1, "worker_0_version_lag": 1,
            "worker_1_version_lag": 2, "replay_records": 600, "replay_bytes": 7_000_000, "actor_restarts": 0,
            "replay_records_lost": 0, "replay_rejected_records": 0, "observer_samples_per_s": 900.0,
            "discriminator_samples_per_s": 4000.0, "policy_samples_per_s": 8000.0,
            "time_reward_model_update_s": 0.5, "time_checkpoint_s": 0.05}
    exporter.record_iteration(base)
    exporter.record_iteration(base | {"env_steps": 1024, "iteration": 2, "policy_version": 2, "actor_restarts": 2,
                                      "replay_records_lost": 256, "replay_rejected_records": 3,
                                      "ppo_update_skipped": 1.0, "skip_reason": "PPO loss is not finite (nan)"})
    s = scrape(exporter.start_http())
    assert s[key(m.POLICY_VERSION)] == 2
    assert (s[key(m.WORKER_VERSION_LAG, worker="0")], s[key(m.WORKER_VERSION_LAG, worker="1")]) == (1, 2)
    assert (s[key(m.REPLAY_RECORDS)], s[key(m.REPLAY_BYTES)]) == (600, 7_000_000)
    assert s[key(m.ACTOR_RESTARTS_TOTAL, actor_kind="rollout_worker")] == 2
    assert s[key(m.REPLAY_RECORDS_LOST_TOTAL)] == 256
    assert s[key(m.REPLAY_RECORDS_REJECTED_TOTAL)] == 3
    assert s[key(m.LEARNER_UPDATES_SKIPPED_TOTAL, learner="policy")] == 1
    assert s[key(m.LEARNER_UPDATES_SKIPPED_TOTAL, learner="observer")] == 0
    assert s[key(m.LEARNER_THROUGHPUT, learner="observer")] == 900
    assert s[key(m.LEARNER_THROUGHPUT, learner="policy")] == 8000
    # no separate discriminator time (an algorithm without observer): the reward model's update counts
    assert s[key(m.ITERATION_PHASE_SECONDS + "_sum", phase="discriminator")] == pytest.approx(1.0)
    assert s[key(m.ITERATION_PHASE_SECONDS + "_count", phase="checkpoint")] == 2


def test_service_events(exporter):
    exporter.set_policy_version(7)
    exporter.set_worker_lag(0, 1)
    exporter.set_worker_lag("w1", 3)
    exporter.count_restart("rollout_worker")
    exporter.count_restart("rollout_worker")
    exporter.set_replay(1000, 12_400_000)
    exporter.count_rejected(2)
    exporter.count_lost(128)
    exporter.count_skipped_update("discriminator")
    exporter.set_learner_throughput("observer", 2100.0)
    s = scrape(exporter.start_http())
    assert s[key(m.POLICY_VERSION)] == 7
    assert s[key(m.WORKER_VERSION_LAG, worker="0")] == 1
    assert s[key(m.WORKER_VERSION_LAG, worker="w1")] == 3
    assert s[key(m.ACTOR_RESTARTS_TOTAL, actor_kind="rollout_worker")] == 2
    assert s[key(m.REPLAY_RECORDS)] == 1000
    assert s[key(m.REPLAY_BYTES)] == 12_400_000
    assert s[key(m.REPLAY_RECORDS_REJECTED_TOTAL)] == 2
    assert s[key(m.REPLAY_RECORDS_LOST_TOTAL)] == 128
    assert s[key(m.LEARNER_UPDATES_SKIPPED_TOTAL, learner="discriminator")] == 1
    assert s[key(m.LEARNER_THROUGHPUT, learner="observer")] == 2100.0
    with pytest.raises(ValueError, match="learner"):
        exporter.count_skipped_update("critic")


def test_counters_ignore_restore_and_non_finite(exporter):
    exporter.record_iteration({"env_steps": 1000})
    exporter.record_iteration({"env_steps": 600})  # restored an older checkpoint: baseline only
    exporter.record_iteration({"env_steps": 900, "frames_rendered": float("nan"), "time_ppo_s": float("inf")})
    s = scrape(exporter.start_http())
    assert s[key(m.ENV_STEPS_TOTAL)] == 1300
    assert s[key(m.FRAMES_RENDERED_TOTAL)] == 0
    assert s[key(m.ITERATION_PHASE_SECONDS + "_count", phase="ppo")] == 0


def test_two_exporters_in_one_process_do_not_collide():
    a, b = MetricsExporter("a", "gaifo", "Swimmer-v5"), MetricsExporter("b", "gaifo", "Swimmer-v5")
    try:
        a.record_iteration({"env_steps": 10})
        b.record_iteration({"env_steps": 20})
        sa, sb = scrape(a.start_http()), scrape(b.start_http())
        assert a.port != b.port
        labels = {"algo": "gaifo", "env": "Swimmer-v5"}
        assert sa[(m.ENV_STEPS_TOTAL, frozenset({**labels, "run": "a"}.items()))] == 10
        assert sb[(m.ENV_STEPS_TOTAL, frozenset({**labels, "run": "b"}.items()))] == 20
        assert not any(dict(lbl).get("run") == "b" for _, lbl in sa)
    finally:
        a.stop()
        b.stop()


@pytest.mark.parametrize("port", [-1, 65536, 1.5, "9100", True])
def test_bad_port_refused(exporter, port):
    with pytest.raises(ValueError, match="0..65535"):
        exporter.start_http(port=port)
    assert exporter.port is None


def test_stop_frees_the_port(exporter):
    port = exporter.start_http()
    assert port > 0 and exporter.port == port
    with pytest.raises(RuntimeError, match="already serving"):
        exporter.start_http()
    exporter.stop()
    assert exporter.port is None
    with socket.socket() as sock:  # the port can be bound again, so the server released it
        sock.bind(("127.0.0.1", port))
    assert exporter.start_http(port=port) == port
    exporter.stop()
    exporter.stop()  # idempotent


def test_every_key_the_exporter_maps_is_in_the_metrics_schema():
    from vgaifoso_core.metric_schema import undeclared
    mapped = [*m._CUMULATIVE_COUNTERS, *m._PER_ITERATION_COUNTERS, *m._GAUGES, *m._PHASE_KEYS, "worker_0_version_lag"]
    assert undeclared(mapped) == []


def test_the_exporter_module_stays_light():
    """The dashboard generator and the exporter import it; neither needs torch or MuJoCo loaded."""
    assert heavy_libraries_loaded_by("services.metrics", {"torch", "mujoco", "ray"}) == []
