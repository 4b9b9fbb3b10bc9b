"""The serial trainer: every algorithm runs, runs are seeded, and the two data rules hold in code."""

from __future__ import annotations

import json
from dataclasses import replace

import gymnasium as gym
import numpy as np
import pytest
import torch

from conftest import assert_same_tree, expert_states_for, tiny_config
from vgaifoso_core.checkpoint import load_checkpoint
from vgaifoso_core.algorithms import ALGORITHMS
from vgaifoso_core.demos import ExpertStates, load_demo_video
from vgaifoso_core.run_folder import METRICS_FILE, RunFolder, RunStatus
from vgaifoso_core.faults import EngineFault, RunStopped
from vgaifoso_core.metric_schema import undeclared
from vgaifoso_core.trainer import Engine, ImitationTrainer, load_run_policy, load_run_reward_model


def make_trainer(algo, ip_demos, out, expert_states=None, **changes):
    cfg = tiny_config(algo, **changes)
    video = load_demo_video(ip_demos, expect=cfg.env)
    if expert_states is None:
        expert_states = expert_states_for(algo, ip_demos, video)
    return ImitationTrainer(cfg, video, expert_states, out, log=lambda _line: None)


RANDOM_STREAMS = ("numpy_rng", "generator")
"""Keys of the engine's tree that end so hold a random generator's state: not learned (and absent
from old checkpoints, which still resume), so `weights` leaves them out."""


def flatten_learned(tree, path: str = "") -> dict[str, torch.Tensor]:
    """Every tensor, array and number of a checkpoint tree by its dotted path, however deeply a role
    nests it: networks, optimizer moments and steps, normalizer statistics, update counters."""
    out: dict[str, torch.Tensor] = {}
    items = tree.items() if isinstance(tree, dict) else enumerate(tree) if isinstance(tree, (list, tuple)) else None
    if items is not None:
        for key, value in items:
            if not str(key).endswith(RANDOM_STREAMS):
                out.update(flatten_learned(value, f"{path}.{key}" if path else str(key)))
    elif isinstance(tree, torch.Tensor):
        out[path] = tree.detach().clone()
    elif isinstance(tree, np.ndarray):
        out[path] = torch.from_numpy(np.array(tree))
    elif isinstance(tree, (int, float)):
        out[path] = torch.tensor(tree)
    return out


def weights(trainer) -> dict[str, torch.Tensor]:
    """Every learned tensor of every role of the run (policy and value net, PPO's optimizer and
    normalizers, the discriminator's, the observer's nested under reward_model.observer, TCN's
    embedder), from the engine's own checkpoint tree: what a run is, so nothing a role learns hides."""
    return flatten_learned(trainer.engine.state_dict())


def differing(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> list[str]:
    """The paths whose tensors differ (NaN where the other has NaN counts as equal), and those only one
    side has (an optimizer that never stepped holds no moments), in sorted order."""
    same = lambda x, y: x.shape == y.shape and torch.equal(x.isnan(), y.isnan()) and \
        torch.equal(x.nan_to_num(), y.nan_to_num())  # noqa: E731
    return sorted(k for k in a.keys() | b.keys() if k not in a or k not in b or not same(a[k], b[k]))


def assert_same_weights(a, b):
    assert not (diff := differing(a, b)), f"{diff[:5]} differ"


ROLE_PARTS = {
    "policy": ("learner.network.actor_log_std", "learner.optimizer.param_groups", "learner.obs_rms.mean",
               "learner.return_scaler.rms.mean"),
    "discriminator": ("reward_model.discriminator.network.", "reward_model.discriminator.optimizer."),
    "state discriminator": ("reward_model.discriminator.input_rms.mean",),
    "observer": ("reward_model.observer.observer.network.", "reward_model.observer.observer.optimizer.",
                 "reward_model.observer.observer.target_rms.mean"),
    "tcn": ("reward_model.embedder.network.",),
}
ROLES = {"vgaifo-so": ("policy", "discriminator", "state discriminator", "observer"),
         "control-untrained-d": ("policy", "discriminator", "state discriminator", "observer"),
         "gaifo": ("policy", "discriminator", "state discriminator"), "vgaifo": ("policy", "discriminator"),
         "tcn": ("policy", "tcn"), "control-constant": ("policy",)}


@pytest.mark.parametrize("algo", ALGORITHMS)
def test_weights_holds_every_role_of_every_algorithm(algo, ip_demos, tmp_path):
    """The comparison behind the leak tests sees each role an algorithm has, the observer's nested
    networks, optimizers and normalizers included, and no role it lacks."""
    flat = weights(make_trainer(algo, ip_demos, tmp_path))
    for role, parts in ROLE_PARTS.items():
        present = [any(k.startswith(part) for k in flat) for part in parts]
        assert present == [role in ROLES[algo]] * len(parts), (role, present)


def test_flatten_learned_by_hand():
    tree = {"a": {"network": {"w": torch.ones(2)}, "torch_generator": torch.zeros(3, dtype=torch.uint8)},
            "b": [np.array([1.5]), 4, "text"], "numpy_rng": {"state": 7}}
    flat = flatten_learned(tree)
    assert sorted(flat) == ["a.network.w", "b.0", "b.1"]
    assert torch.equal(flat["b.0"], torch.tensor([1.5], dtype=torch.float64)) and flat["b.1"].item() == 4
    changed = flatten_learned({**tree, "a": {"network": {"w": torch.tensor([1.0, float("nan")])}}})
    assert differing(flat, changed) == ["a.network.w"] and differing(changed, changed) == []


@pytest.mark.parametrize("algo", ALGORITHMS)
def test_every_algorithm_runs_and_writes_its_folder(algo, ip_demos, tmp_path):
    trainer = make_trainer(algo, ip_demos, tmp_path)
    assert isinstance(trainer.engine, Engine)  # the interface services' RayEngine offers too
    summary = trainer.run()
    assert summary["env_steps"] == 512 and summary["iterations"] == 2
    rows = [json.loads(line) for line in (tmp_path / METRICS_FILE).read_text().splitlines()]
    assert [r["env_steps"] for r in rows] == [256, 512]
    assert all(np.isfinite(r["normalized_return"]) for r in rows)
    assert all("ppo_policy_loss" in r for r in rows)
    assert undeclared(k for r in rows for k in r) == []  # every key the serial engine writes is in the schema
    if algo in ("vgaifo-so", "gaifo", "vgaifo"):
        assert 0.0 <= rows[-1]["discriminator_accuracy"] <= 1.0
    if algo == "vgaifo-so":
        assert rows[-1]["observer_l2_error_expert"] > 0 and "observer_loss" in rows[-1]
    policy, cfg, saved = load_run_policy(tmp_path)
    assert cfg.algo == algo and saved["env_steps"] == 512
    assert_same_tree(load_run_reward_model(tmp_path), trainer.engine.reward_model.state_dict())
    assert (tmp_path / "config.toml").is_file() and (tmp_path / "checkpoint.pt").is_file()


class NaNReward(gym.Wrapper):
    """The env's reward replaced by NaN: anything that learns from it would turn NaN or change."""

    def step(self, action):
        obs, _reward, terminated, truncated, info = self.env.step(action)
        return obs, float("nan"), terminated, truncated, info


def _remember(seen: dict, rollout):
    seen["rollout"] = rollout
    return rollout


def leak_reward_into_ppo(trainer) -> None:
    """Planted leak: PPO learns from the imitation reward plus the env's own."""
    engine = trainer.engine
    collect, update = engine.collector.collect, engine.learner.update
    seen: dict = {}
    engine.collector.collect = lambda *a, **k: _remember(seen, collect(*a, **k))
    engine.learner.update = lambda batch, rewards, *a: update(batch, rewards + seen["rollout"].env_rewards, *a)


def leak_reward_into_reward_model(trainer) -> None:
    """Planted leak: the reward model trains on next states whose first entry carries the env's reward."""
    engine = trainer.engine
    collect, update = engine.collector.collect, engine.reward_model.update
    seen: dict = {}
    engine.collector.collect = lambda *a, **k: _remember(seen, collect(*a, **k))

    def leaky(batch, rng, generator):
        leaked = batch.next_states.copy()
        leaked[:, 0] += seen["rollout"].env_rewards.reshape(-1)
        return update(replace(batch, next_states=leaked), rng, generator)

    engine.reward_model.update = leaky


def true_reward_changes(algo, ip_demos, tmp_path, plant=None) -> list[str]:
    """The learned tensors that differ after 2 iterations between a run on the env's reward and one on
    NaN rewards (with `plant` put into the NaN run): none, unless something learns from the reward."""
    plain = make_trainer(algo, ip_demos, tmp_path / "plain")
    poisoned = make_trainer(algo, ip_demos, tmp_path / "nan")
    for env in poisoned.engine.collector.envs:
        env.env = NaNReward(env.env)
    if plant is not None:
        plant(poisoned)
    for t in (plain, poisoned):
        for _ in range(2):
            t._iteration()
    return differing(weights(plain), weights(poisoned))


@pytest.mark.parametrize("algo", ALGORITHMS)
def test_true_reward_never_reaches_an_imitator(algo, ip_demos, tmp_path):
    assert true_reward_changes(algo, ip_demos, tmp_path) == []


@pytest.mark.parametrize("plant, algo, role", [
    (leak_reward_into_ppo, "control-constant", "learner."),
    (leak_reward_into_reward_model, "vgaifo-so", "reward_model.observer.observer."),
    (leak_reward_into_reward_model, "gaifo", "reward_model.discriminator."),
])
def test_a_planted_true_reward_leak_is_caught(plant, algo, role, ip_demos, tmp_path):
    """The comparison above fails when the env's reward is fed in: into PPO, or into the reward model
    (for VGAIfO-SO it shows in the observer's nested weights, which the test once never compared)."""
    changed = true_reward_changes(algo, ip_demos, tmp_path, plant)
    assert any(k.startswith(role) for k in changed), changed


def scrambled(states: ExpertStates) -> ExpertStates:
    return ExpertStates(env_id=states.env_id, episode_lengths=states.episode_lengths,
                        states=np.random.default_rng(0).normal(size=states.states.shape) * 100)


def leak_expert_states_into_observer(trainer) -> None:
    """Planted leak: the observer's target statistics also take in the expert's true states."""
    role = trainer.engine.reward_model.observer
    train = role.train

    def leaky(new_states, seed):
        role.observer.observe_states(role.analysis_states.states)
        return train(new_states, seed)

    role.train = leaky


def expert_states_changes(algo, ip_demos, tmp_path, plant=None) -> list[str]:
    """The learned tensors that differ after an iteration between runs given the real expert states and
    scrambled ones (with `plant` put into the scrambled run)."""
    video = load_demo_video(ip_demos)
    real = expert_states_for(algo, ip_demos, video, even_unread=True)
    a = make_trainer(algo, ip_demos, tmp_path / "a", expert_states=real)
    b = make_trainer(algo, ip_demos, tmp_path / "b", expert_states=scrambled(real))
    if plant is not None:
        plant(b)
    ma, mb = a._iteration(), b._iteration()
    if "observer_l2_error_expert" in ma:  # the one thing the states are for: measuring the observer
        assert ma["observer_l2_error_expert"] < 5 < mb["observer_l2_error_expert"]
    return differing(weights(a), weights(b))


@pytest.mark.parametrize("algo", [a for a in ALGORITHMS if a != "gaifo"])
def test_expert_states_never_train_an_imitator(algo, ip_demos, tmp_path):
    """The privileged states only measure the observer: scrambling them changes that metric and nothing else."""
    assert expert_states_changes(algo, ip_demos, tmp_path) == []


@pytest.mark.parametrize("plant, algo, role", [
    (None, "gaifo", "reward_model.discriminator."),  # the privileged baseline trains D on them, by design
    (leak_expert_states_into_observer, "vgaifo-so", "reward_model.observer.observer.target_rms"),
    (leak_expert_states_into_observer, "control-untrained-d", "reward_model.observer.observer.target_rms"),
])
def test_expert_states_that_do_train_are_caught(plant, algo, role, ip_demos, tmp_path):
    changed = expert_states_changes(algo, ip_demos, tmp_path, plant)
    assert any(k.startswith(role) for k in changed), changed


def test_control_untrained_d_keeps_its_discriminator_at_its_initial_weights(ip_demos, tmp_path):
    """The control's D never takes a step (its optimizer and input statistics stay untouched too),
    while its observer and policy do learn; flipped to training, the same check sees D move."""
    still, trained = (make_trainer("control-untrained-d", ip_demos, tmp_path / name) for name in ("still", "trained"))
    trained.engine.reward_model.train_discriminator = True  # the planted fault: D trains after all
    for t in (still, trained):
        before = weights(t)
        for _ in range(2):
            t._iteration()
        changed = differing(before, weights(t))
        moved = [k for k in changed if k.startswith("reward_model.discriminator.")]
        assert any(k.startswith("reward_model.observer.observer.network.") for k in changed)
        assert any(k.startswith("learner.network.") for k in changed)
        if t is still:
            assert moved == [] and t.engine.reward_model.discriminator.updates == 0
        else:
            assert "reward_model.discriminator.updates" in moved and len(moved) > 3


def test_same_seed_same_run_other_seed_other_run(ip_demos, tmp_path):
    runs = [make_trainer("vgaifo-so", ip_demos, tmp_path / str(i), seed=s) for i, s in enumerate((5, 5, 6))]
    metrics = [[t._iteration() for _ in range(2)] for t in runs]
    timed = lambda k: k.startswith("time_") or k.endswith("_per_s")  # noqa: E731
    strip = lambda rows: [{k: v for k, v in r.items() if not timed(k)} for r in rows]  # noqa: E731
    assert strip(metrics[0]) == strip(metrics[1])
    assert_same_weights(weights(runs[0]), weights(runs[1]))
    assert strip(metrics[0]) != strip(metrics[2])


def test_gaifo_needs_the_states_file(ip_demos, tmp_path):
    cfg = tiny_config("gaifo")
    with pytest.raises(ValueError, match="true states"):
        ImitationTrainer(cfg, load_demo_video(ip_demos), None, tmp_path, log=lambda _l: None)


def test_restore_continues_counters_weights_and_curve(ip_demos, tmp_path):
    first = make_trainer("gaifo", ip_demos, tmp_path, total_steps=1024)
    with open(tmp_path / METRICS_FILE, "w") as f:
        for _ in range(3):
            f.write(json.dumps(first._iteration()) + "\n")
            if first.iteration == 2:
                first.save()  # the last checkpoint; iteration 3 is logged after it, then the run "dies"
                saved = weights(first)
    second = make_trainer("gaifo", ip_demos, tmp_path, total_steps=1024)
    second.restore(load_checkpoint(tmp_path / "checkpoint.pt"))
    assert (second.iteration, second.engine.env_steps) == (2, 512)
    assert_same_weights(weights(second), saved)
    second.run()
    rows = [json.loads(line) for line in (tmp_path / METRICS_FILE).read_text().splitlines()]
    assert [r["iteration"] for r in rows] == [1, 2, 3, 4] and rows[-1]["env_steps"] == 1024


@pytest.mark.parametrize("fails_in, intact, holds", [(4, True, 3), (4, False, 2), (1, False, None)])
def test_an_engine_fault_stops_the_run_with_a_checkpoint_and_one_line(fails_in, intact, holds, ip_demos, tmp_path):
    """A fault before any learner moved is checkpointed where it hit; one after leaves the last periodic
    checkpoint (every 2 iterations here). Either way one line says which iteration --resume continues
    from, only whole iterations are logged, and the run is not marked finished."""
    t = make_trainer("gaifo", ip_demos, tmp_path, total_steps=1024, checkpoint_every=2)
    iterate = t.engine.iterate

    def failing(iteration: int):
        if iteration + 1 == fails_in:
            raise EngineFault("the policy learner died during the policy update and cannot be restarted", intact)
        return iterate(iteration)

    t.engine.iterate = failing
    with pytest.raises(RunStopped) as stopped:
        t.run()
    message = str(stopped.value)
    assert message.startswith(f"stopped in iteration {fails_in}: the policy learner died") and "\n" not in message
    rows = [json.loads(line) for line in (tmp_path / METRICS_FILE).read_text().splitlines()]
    assert [r["iteration"] for r in rows] == list(range(1, fails_in)) and not (tmp_path / "summary.json").exists()
    if holds is None:
        assert message.endswith("no checkpoint was written yet: start the run again")
        assert not (tmp_path / "checkpoint.pt").exists()
    else:
        assert message.endswith(f"holds iteration {holds}: `vgaifoso train --resume {tmp_path}` continues from it")
        assert load_checkpoint(tmp_path / "checkpoint.pt")["iteration"] == holds


def test_restore_swaps_metrics_in_whole(ip_demos, tmp_path):
    """restore() cuts metrics.jsonl to the checkpoint's iteration by writing it beside and renaming:
    no temp file is left, and the rows kept are byte for byte the ones before."""
    first = make_trainer("gaifo", ip_demos, tmp_path, total_steps=1024)
    rows = [json.dumps({"iteration": i, "env_steps": 256 * i}) for i in (1, 2, 3)]
    (tmp_path / METRICS_FILE).write_text("".join(r + "\n" for r in rows))
    first._iteration()
    first.save()
    inode = (tmp_path / METRICS_FILE).stat().st_ino
    make_trainer("gaifo", ip_demos, tmp_path, total_steps=1024).restore(load_checkpoint(tmp_path / "checkpoint.pt"))
    assert (tmp_path / METRICS_FILE).read_text() == rows[0] + "\n"
    assert (tmp_path / METRICS_FILE).stat().st_ino != inode  # a new file swapped in, not the old one rewritten
    assert not [p.name for p in tmp_path.iterdir() if p.name.endswith(".tmp")]


def test_a_checkpoint_from_before_the_per_role_generators_still_resumes(ip_demos, tmp_path):
    """Runs saved before rollouts, PPO and the observer had generators of their own (their trees lack
    them, and the observer's state is the bare network state) resume with their weights and counters."""
    first = make_trainer("vgaifo-so", ip_demos, tmp_path, total_steps=1024)
    first._iteration()
    first.save()
    tree = load_checkpoint(tmp_path / "checkpoint.pt")
    engine = tree["engine"]
    del engine["rollout_generator"], engine["policy_generator"]
    engine["reward_model"]["observer"] = engine["reward_model"]["observer"]["observer"]
    second = make_trainer("vgaifo-so", ip_demos, tmp_path, total_steps=1024)
    second.restore(tree)
    assert (second.iteration, second.engine.env_steps) == (1, 256)
    assert_same_weights(weights(second), weights(first))
    for name, param in first.engine.reward_model.observer.observer.state_dict()["network"].items():
        assert torch.equal(second.engine.reward_model.observer.observer.state_dict()["network"][name], param)
    second.run()
    assert second.engine.env_steps == 1024


def test_learner_throughput_by_hand():
    from vgaifoso_core.trainer import learner_throughput

    cfg = tiny_config("vgaifo-so")
    ocfg, dcfg, steps = cfg.observer, cfg.discriminator, cfg.batch_steps
    mb = min(dcfg.batch_size, steps)
    got = learner_throughput(cfg, {"time_observer_train_s": 2.0, "time_discriminator_s": 0.5, "discriminator_loss": 0.7,
                                   "time_ppo_s": 4.0, "ppo_policy_loss": 0.0})
    assert got == pytest.approx({
        "observer_samples_per_s": ocfg.epochs * ocfg.minibatches_per_epoch * ocfg.batch_size / 2.0,
        "discriminator_samples_per_s": dcfg.epochs * 2 * (steps // mb) * mb / 0.5,
        "policy_samples_per_s": cfg.ppo.epochs * steps / 4.0,
    })
    # no PPO update in a warm-up iteration, no discriminator for the constant control: no throughput
    assert learner_throughput(cfg, {"time_ppo_s": 4.0, "time_reward_model_update_s": 0.1}) == {}


def test_a_finished_run_trained_on_is_not_complete_until_it_finishes_again(ip_demos, tmp_path):
    """`--resume RUN --total-steps N` on a finished run: stopped on the way, the folder must read as
    interrupted (a sweep resumes it), not complete with the old summary."""
    make_trainer("gaifo", ip_demos, tmp_path, total_steps=512).run()
    assert RunFolder(tmp_path).status() is RunStatus.COMPLETE

    def stop(_metrics: dict) -> None:
        raise KeyboardInterrupt

    longer = make_trainer("gaifo", ip_demos, tmp_path, total_steps=2048)
    longer.restore(load_checkpoint(tmp_path / "checkpoint.pt"))
    longer.listeners.append(stop)
    with pytest.raises(KeyboardInterrupt):
        longer.run()
    assert RunFolder(tmp_path).status() is RunStatus.INTERRUPTED
