"""The Ray engine end to end on a real local Ray: workers, the embedded store actor, learners, broadcast."""

from __future__ import annotations

import functools
from dataclasses import replace
import os
import signal

import numpy as np
import pytest

ray = pytest.importorskip("ray")

from conftest import assert_same_tree, expert_states_for, tiny_config  # noqa: E402
from replay_fixtures import redis_launcher, redis_server  # noqa: E402, F401  (pytest fixtures)
from services.coordinator import RayEngine, RuntimeOptions  # noqa: E402
from vgaifoso_core.metric_schema import undeclared  # noqa: E402
from vgaifoso_core.trainer import Engine, load_run_reward_model  # noqa: E402
from vgaifoso_core.demos import load_demo_video  # noqa: E402
from vgaifoso_core.imitation import ABSORBING_REWARD_KEY  # noqa: E402
from vgaifoso_core.trainer import ImitationTrainer  # noqa: E402


@pytest.fixture(scope="module")
def local_ray():
    ray.init(num_cpus=2, include_dashboard=False, configure_logging=False, log_to_driver=False)
    yield
    ray.shutdown()


def trainer(algo, ip_demos, out, runtime=RuntimeOptions(workers=2, envs_per_worker=1), **changes):
    """A tiny run on Ray (`runtime`), or in one process with runtime=None."""
    cfg = tiny_config(algo, **changes)
    video = load_demo_video(ip_demos, expect=cfg.env)
    states = expert_states_for(algo, ip_demos, video, even_unread=True)
    factory = None if runtime is None else functools.partial(RayEngine, runtime=runtime)
    return ImitationTrainer(cfg, video, states, out, log=lambda _l: None, engine_factory=factory)


@pytest.mark.slow
@pytest.mark.parametrize("algo, absorbing", [("vgaifo-so", False), ("gaifo", False), ("gaifo", True)])
def test_serial_and_one_ray_worker_give_the_same_first_iteration(algo, absorbing, ip_demos, tmp_path, local_ray):
    """Same seed, same numbers: the roles are the same code, seeded the same way, drawing in the same
    order, and the store samples the records an in-process replay would. With the absorbing state,
    its reward also reaches the policy learner (the PPO losses depend on it)."""
    changes = {"discriminator": replace(tiny_config(algo).discriminator, absorbing_state=True)} if absorbing else {}
    serial = trainer(algo, ip_demos, tmp_path / "serial", runtime=None, **changes)
    on_ray = trainer(algo, ip_demos, tmp_path / "ray", runtime=RuntimeOptions(workers=1, envs_per_worker=2), **changes)
    first = [t._iteration() for t in (serial, on_ray)]
    losses = [k for k in first[0] if k.endswith("_loss") or k.startswith(("discriminator_accuracy", "observer_l2"))]
    if absorbing:
        losses.append(ABSORBING_REWARD_KEY)
    assert {"discriminator_loss", "ppo_policy_loss", "ppo_value_loss"} <= set(losses)
    if algo == "vgaifo-so":
        assert {"observer_loss", "observer_l2_error_expert", "observer_l2_error_imitator"} <= set(losses)
    for key in losses + ["imitation_reward_mean", "ppo_entropy", "ppo_approx_kl"]:
        assert first[1][key] == pytest.approx(first[0][key], rel=1e-6, abs=1e-9), key
    assert first[1]["env_steps"] == first[0]["env_steps"] == 256
    serial.engine.close()
    on_ray.engine.close()


@pytest.mark.slow
@pytest.mark.parametrize("algo", ["vgaifo-so", "gaifo"])
def test_ray_engine_runs_and_broadcasts_versions(algo, ip_demos, tmp_path, local_ray):
    t = trainer(algo, ip_demos, tmp_path)
    first = t._iteration()
    second = t._iteration()
    # 2 workers x 1 env x 128 steps per iteration; each PPO update is one new policy version
    assert (first["env_steps"], second["env_steps"]) == (256, 512)
    assert (first["policy_version"], second["policy_version"]) == (1, 2)
    # workers acted with the version broadcast before the update: one behind the new one
    assert first["worker_0_version_lag"] == first["worker_1_version_lag"] == 1
    assert np.isfinite(second["ppo_policy_loss"]) and 0 <= second["discriminator_accuracy"] <= 1
    if algo == "vgaifo-so":
        assert second["records_written"] >= 256 and second["replay_records"] >= 512  # plus reset frames
        assert "observer_l2_error_expert" in second
    t.save()
    t.engine.close()


@pytest.mark.slow
def test_overlapped_schedule_collects_the_next_batch_while_the_learners_learn(ip_demos, tmp_path, local_ray):
    """Under `schedule = "overlap"` iteration k+1 is collected with the weights iteration k started from:
    PPO learns from actions one version old (0 on the first iteration), the workers lag one more, and the
    next batch is already in when the coordinator asks for it."""
    t = trainer("vgaifo-so", ip_demos, tmp_path, schedule="overlap", total_steps=768)  # 3 iterations
    rows = [t._iteration() for _ in range(3)]
    assert [r["policy_lag"] for r in rows] == [0, 1, 1]
    assert [r["worker_0_version_lag"] for r in rows] == [1, 2, 2]
    assert [r["policy_version"] for r in rows] == [1, 2, 3]
    assert [r["env_steps"] for r in rows] == [256, 512, 768]  # steps count when learned from, not when collected
    assert t.engine._next is None  # the last iteration of the run sends no collection off
    assert all(np.isfinite(r["observer_loss"]) and np.isfinite(r["ppo_policy_loss"]) for r in rows)
    assert undeclared(k for r in rows for k in r) == []  # every key the Ray engine writes is in the schema
    assert isinstance(t.engine, Engine)  # the interface the trainer's loop runs on, as SerialEngine
    t.engine.close()  # its workers hold the cluster's CPUs
    # the strict schedule on the same seed: PPO always starts from the policy that acted
    strict = trainer("vgaifo-so", ip_demos, tmp_path / "strict")
    assert [strict._iteration()["policy_lag"] for _ in range(2)] == [0, 0]
    strict.engine.close()


@pytest.mark.slow
def test_killed_worker_is_restarted_and_counted(ip_demos, tmp_path, local_ray):
    t = trainer("gaifo", ip_demos, tmp_path)
    t._iteration()
    pid = ray.get(t.engine.workers[0].pid.remote())
    os.kill(pid, signal.SIGKILL)
    metrics = t._iteration()
    assert metrics["actor_restarts"] >= 1 and metrics["env_steps"] == 512
    assert ray.get(t.engine.workers[0].pid.remote()) != pid
    t.engine.close()


@pytest.mark.slow
def test_ray_run_resumes_with_its_counters_weights_and_optimizers(ip_demos, tmp_path, local_ray):
    """A killed coordinator's run continues from the checkpoint: learners, observer, normalizers,
    optimizers, generators and counters all come back as saved; the next iteration follows on."""
    from vgaifoso_core.checkpoint import load_checkpoint

    first = trainer("vgaifo-so", ip_demos, tmp_path)
    first._iteration()
    first._iteration()
    first.save()
    first.engine.close()  # the coordinator is gone; its actors with it
    saved = load_checkpoint(tmp_path / "checkpoint.pt")

    second = trainer("vgaifo-so", ip_demos, tmp_path)
    second.restore(saved)
    assert (second.iteration, second.engine.env_steps, second.engine.weights.version) == (2, 512, 2)
    assert_same_tree(second.engine.state_dict(), saved["engine"])
    assert "observer" in saved["engine"]["reward_learner"]["model"]  # the observer learner's state rode along
    assert_same_tree(load_run_reward_model(tmp_path), saved["engine"]["reward_learner"]["model"])  # the scripts' reader
    third = second._iteration()
    assert (third["iteration"], third["env_steps"], third["policy_version"]) == (3, 768, 3)
    assert third["worker_0_version_lag"] == 1  # the restarted workers act with the restored weights
    second.engine.close()


@pytest.mark.slow
def test_ray_run_on_the_redis_store(ip_demos, tmp_path, local_ray, redis_server):
    """Workers write to Redis, the observer and discriminator learners read from it; the records
    are there under the run's namespace, one per rendered frame."""
    from services.replay import open_store

    runtime = RuntimeOptions(workers=2, envs_per_worker=1, replay=redis_server.url, run_id="rayredis")
    t = trainer("vgaifo-so", ip_demos, tmp_path, runtime=runtime)
    first = t._iteration()
    second = t._iteration()
    assert np.isfinite(second["observer_loss"]) and np.isfinite(second["discriminator_loss"])
    # every frame rendered in the two collections, and each env's first reset frame (made before them)
    frames = first["frames_rendered"] + second["frames_rendered"] + 2
    assert second["replay_records"] == frames
    store = open_store(redis_server.url, "rayredis", t.engine.store.capacity)
    assert len(store) == frames and store.latest_seq(0) is not None and store.latest_seq(1) is not None
    store.clear()
    t.engine.close()


@pytest.mark.slow
def test_the_store_actor_answers_as_an_in_process_store(local_ray):
    """The same records put through the store actor's client and into an in-process store: the same
    counts, seqs, sizes and stacks, the evicted keys left out of both."""
    from replay_helpers import interleaved

    from services.replay import EmbeddedStore
    from services.replay.actor import RemoteStore, ReplayActor

    local, remote = EmbeddedStore(50, "t"), RemoteStore(ReplayActor.remote(50, "t"))
    records = interleaved("t", 120, workers=3, seed=1)  # more records than the capacity: the oldest go
    assert local.put(records) == remote.put(records) == len(records)
    assert remote.put(records[-5:]) == 0  # re-sent: duplicates are skipped there as here
    assert (remote.size(), remote.bytes_used(), remote.rejected_count) == (local.size(), local.bytes_used(), 0) \
        and remote.size() == 50
    assert [remote.latest_seq(w) for w in range(4)] == [local.latest_seq(w) for w in range(4)] != [None] * 4
    keys = [r.key for r in records[::7]]
    mine, theirs = local.get_stacks(keys, 3), remote.get_stacks(keys, 3)
    assert theirs.keys == mine.keys and 0 < len(mine.keys) < len(keys)
    np.testing.assert_array_equal(theirs.stacks, mine.stacks)
    np.testing.assert_array_equal(theirs.states, mine.states)
