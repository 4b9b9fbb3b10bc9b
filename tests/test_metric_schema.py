"""The metrics schema: one declaration per key, and every reader's keys declared.
(That every key the engines write is declared is asserted where the runs are: tests/test_trainer.py,
tests/services/test_ray_runtime.py and the option tests.)"""

from __future__ import annotations

from vgaifoso_core import metric_schema as schema
from vgaifoso_experiments.run_archive import ARCHIVED_KEYS


def test_each_key_once_with_a_known_kind_and_producer():
    keys = [m.key for m in schema.SCHEMA]
    assert len(keys) == len(set(keys))
    for m in schema.SCHEMA:
        assert m.producer in schema.PRODUCERS, m.key
        assert m.kind in ("total", "count", "value", "seconds", "reason"), m.key
        assert m.help, m.key
        assert m.kind != "seconds" or (m.key.startswith("time_") and m.unit == "s"), m.key


def test_placeholders_match_numbers_only():
    assert schema.lookup("worker_0_version_lag").key == "worker_<id>_version_lag"
    assert schema.lookup("worker_17_version_lag").key == "worker_<id>_version_lag"
    assert schema.lookup("worker_x_version_lag") is None
    assert schema.undeclared(["env_steps", "envsteps", "time_ppo_s", "time_ppo"]) == ["envsteps", "time_ppo"]


def test_the_readers_take_their_keys_from_the_schema():
    assert ARCHIVED_KEYS == ("iteration", "env_steps", "wall_time_s", "normalized_return", "eval_mean_return",
                             "eval_std_return", "observer_l2_error_expert", "discriminator_accuracy")
    assert schema.SKIPPED_KEYS == {"observer": "observer_update_skipped", "discriminator": "discriminator_update_skipped",
                                   "policy": "ppo_update_skipped"}
    assert set(schema.SKIP_REASON_KEYS) == set(schema.SKIPPED_KEYS)
    row = {"env_steps": 512, "normalized_return": 0.5, "eval_mean_return": 12.25, "discriminator_accuracy": 0.75}
    assert schema.progress_parts(row) == ["norm 0.500", "return 12.2", "D acc 0.75"]
