"""The rollout worker and the learners' mirrors, without Ray: records in the store rebuild exactly the
stacks each env saw, keys survive a worker restart, and the core's reward models read the store."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import expert_states_for, tiny_config
from services.coordinator import assemble, cpus_per_worker, gpus_per_learner
from services.learners import RewardLearner
from services.replay_mirror import ReplayMirror
from services.replay import EmbeddedStore
from services.rollout_worker import RolloutWorker
from test_rollout import StackRecorder
from vgaifoso_core.algorithms import algorithm
from vgaifoso_core.demos import load_demo_video


def worker_with_recorders(store, worker_id=0, seed=0):
    cfg = tiny_config("vgaifo-so")
    worker = RolloutWorker(worker_id, cfg, store, run_id="t", seed=seed)
    for i, env in enumerate(worker.collector.envs):
        env.__class__ = StackRecorder
        env.seen = []
    return worker


def test_worker_records_rebuild_each_envs_stacks():
    store = EmbeddedStore(10_000, "t")
    worker = worker_with_recorders(store)
    part = worker.collect(100)
    assert part.finished_episodes, "the test needs episode ends inside the collection"
    assert part.records_written == store.size() == 2 * 100 + sum(1 for _ in part.finished_episodes) + 2
    n_envs = part.states.shape[1]
    for k, env in enumerate(worker.collector.envs):
        keys = part.keys_t1[k::n_envs]
        batch = store.get_stacks(keys, 3)
        assert np.array_equal(batch.stacks, np.stack(env.seen)), f"env {k}"
        np.testing.assert_array_equal(batch.states, part.next_states[:, k])
    # s_t's record is s_{t-1}'s s_{t+1}, or the episode's reset record (t = 0)
    assert all(kt[1] == kt1[1] - 1 and kt[0] == kt1[0] for kt, kt1 in zip(part.keys_t, part.keys_t1))
    assert part.last_seq == store.latest_seq(0) == store.size() - 1


def test_restarted_worker_continues_seq_and_never_reuses_episode_ids():
    store = EmbeddedStore(10_000, "t")
    first = RolloutWorker(0, tiny_config("vgaifo-so"), store, run_id="t", seed=0).collect(20)
    again = RolloutWorker(0, tiny_config("vgaifo-so"), store, run_id="t", seed=0).collect(20)  # same seed: same frames
    assert again.records_written == first.records_written  # nothing skipped as a duplicate
    assert not {k[0] for k in first.keys_t1} & {k[0] for k in again.keys_t1}
    assert store.latest_seq(0) == first.records_written + again.records_written - 1


def test_assemble_orders_keys_like_the_batch():
    store = EmbeddedStore(10_000, "t")
    parts = [RolloutWorker(w, tiny_config("vgaifo-so"), store, run_id="t", seed=10 * w).collect(8) for w in (0, 1)]
    batch, transitions = assemble(parts)
    assert batch.states.shape[:2] == (8, 4)
    rebuilt = store.get_stacks(transitions.keys_t1, 1).states
    np.testing.assert_array_equal(rebuilt, transitions.next_states)
    np.testing.assert_array_equal(transitions.next_states, batch.next_states.reshape(32, -1))


def test_mirror_refuses_evicted_records_with_the_fix():
    store = EmbeddedStore(30, "t")
    part = RolloutWorker(0, tiny_config("vgaifo-so"), store, run_id="t", seed=0).collect(40)
    mirror = ReplayMirror(store, 100, (64, 64, 3), part.states.shape[2])
    assert mirror.ingest(part.keys_new) == 30  # the store kept its newest 30
    with pytest.raises(LookupError, match="fifo_capacity"):
        mirror.indices(part.keys_t1[:5])


def test_worker_reports_the_records_it_wrote_in_frame_order():
    store = EmbeddedStore(10_000, "t")
    part = RolloutWorker(0, tiny_config("vgaifo-so"), store, run_id="t", seed=0).collect(30)
    assert len(part.keys_new) == part.records_written == store.size()
    seqs = [r.seq for r in store.get_records(part.keys_new)]
    assert seqs == sorted(seqs)  # the order the serial engine's replay holds the frames in
    assert set(part.keys_t) | set(part.keys_t1) <= set(part.keys_new)


@pytest.mark.parametrize("algo", ["vgaifo-so", "vgaifo", "tcn", "gaifo"])
def test_reward_learner_runs_the_core_models_on_the_store(algo, ip_demos):
    cfg = tiny_config(algo)
    store = EmbeddedStore(10_000, "t")
    part = RolloutWorker(0, cfg, store if cfg.is_visual else None, run_id="t", seed=0).collect(64)
    video = load_demo_video(ip_demos)
    states = expert_states_for(algo, ip_demos, video)
    observer = None
    if algorithm(algo).has_observer:
        observer, learner = split_learners(cfg, part, ip_demos, store, store)
    else:
        learner = RewardLearner(cfg, part.states.shape[2], video, states, lambda: store, seed=0)
    _, transitions = assemble([part])
    frames = None
    if cfg.is_visual:
        frames = (observer or learner).ingest(transitions.keys_new, transitions.keys_t, transitions.keys_t1)
    rewards, metrics = learner.update_and_reward(transitions, frames)
    assert rewards.shape == (64 * cfg.env.num_envs,) and np.all(np.isfinite(rewards))
    if algo in ("vgaifo-so", "vgaifo", "gaifo"):
        assert 0.0 <= metrics["discriminator_accuracy"] <= 1.0


def split_learners(cfg, part, ip_demos, observer_store, reward_store):
    """The Ray runtime's split in one process: an observer learner on `observer_store` and the
    discriminator learner on `reward_store`, calling it directly instead of through an actor.
    Returns (observer learner, discriminator learner)."""
    from services.learners import ObserverLearner

    video = load_demo_video(ip_demos)
    states = expert_states_for(cfg.algo, ip_demos, video)
    observer = ObserverLearner(cfg, part.states.shape[2], video, states, lambda: observer_store, seed=1)
    return observer, RewardLearner(cfg, part.states.shape[2], video, None, lambda: reward_store, seed=0,
                                   observer=observer)


def test_discriminator_learner_with_a_separate_observer_learner(ip_demos):
    """The split of the Ray runtime, in one process: the observer learner mirrors the store and the
    discriminator learner addresses its frames by the mirror's indices."""
    cfg = tiny_config("vgaifo-so")
    store = EmbeddedStore(10_000, "t")
    part = RolloutWorker(0, cfg, store, run_id="t", seed=0).collect(64)
    observer, learner = split_learners(cfg, part, ip_demos, store, store)
    _, transitions = assemble([part])
    frame_t, frame_t1 = observer.ingest(transitions.keys_new, transitions.keys_t, transitions.keys_t1)
    rewards, metrics = learner.update_and_reward(transitions, (frame_t, frame_t1))
    assert rewards.shape == (128,) and np.all(rewards > 0)
    assert metrics["observer_loss"] > 0 and "observer_l2_error_expert" in metrics
    assert observer.role.observer.updates == cfg.observer.epochs * cfg.observer.minibatches_per_epoch
    assert len(observer.mirror) == part.records_written
    # the mirror holds the states the workers wrote, and the observer's own predictions for the batch
    # are what the discriminator was fed
    np.testing.assert_array_equal(observer.mirror.replay.states(frame_t1), transitions.next_states)
    s_hat = observer.predict_replay(frame_t1).states
    np.testing.assert_allclose(learner.model._imitator_inputs[:, s_hat.shape[1]:], s_hat)


def test_resource_shares_fit_the_cluster():
    # a GPU each where there are enough; shares of one GPU on a single-GPU machine; none without GPUs
    assert gpus_per_learner(8, 3) == 1.0
    assert gpus_per_learner(1, 3) == pytest.approx(1 / 3)
    assert gpus_per_learner(2, 3) == pytest.approx(2 / 3)
    assert gpus_per_learner(0, 3) == 0.0
    # a CPU each, or equal shares when workers outnumber CPUs (else the last ones are never placed)
    assert cpus_per_worker(16, 4) == 1.0
    assert cpus_per_worker(2, 4) == 0.5
