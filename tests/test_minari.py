"""Demos from and to Minari, on small datasets made here by Minari's own DataCollector (no hub access).

The datasets are real: the shipped InvertedPendulum-v5 expert (or random actions) acting in a real
MuJoCo env wrapped in `minari.DataCollector`, written by `DataCollector.create_dataset`.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest

from vgaifoso_core.config import EnvConfig, load_toml
from vgaifoso_core.demos import (NO_SEED, StatesPurpose, frames_sha256, load_demo_video, load_expert_states,
                                 save_demos, states_path_for)

REPO = Path(__file__).resolve().parent.parent
IP = "InvertedPendulum-v5"
SEED = 2024  # the seeds `vgaifoso demos record` starts from by default
EPISODES = 10  # configs/main.toml trains on 10 demos


def vgaifoso(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "vgaifoso_cli.commands", *args], capture_output=True, text=True,
                          cwd=REPO, timeout=600)


def ok(proc: subprocess.CompletedProcess) -> dict:
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


def refused(proc: subprocess.CompletedProcess, *phrases: str) -> str:
    """Exit 2 and one error line naming each phrase."""
    errors = [line for line in proc.stderr.splitlines() if line.startswith("vgaifoso: error:")]
    assert proc.returncode == 2 and len(errors) == 1, proc.stderr[-3000:]
    for phrase in phrases:
        assert phrase in errors[0], errors[0]
    return errors[0]


@pytest.fixture(scope="module", autouse=True)
def minari_home(tmp_path_factory) -> Iterator[Path]:
    """Minari's local datasets folder for this module (and the commands it runs), never the user's."""
    path = tmp_path_factory.mktemp("minari")
    before = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(path)
    yield path
    if before is None:
        os.environ.pop("MINARI_DATASETS_PATH")
    else:
        os.environ["MINARI_DATASETS_PATH"] = before


def collect(dataset_id: str, env_id: str, seeds: list[int | None], act: Callable[[np.ndarray], np.ndarray] | None,
            max_steps: int | None = None, edit_model: Callable | None = None, edit_from: int = 0,
            record_state: bool = False):
    """A Minari dataset of one episode per seed (None: an unseeded reset), acting with `act` (None: random);
    `edit_model` changes the model in place before episode `edit_from`."""
    import gymnasium as gym
    import minari

    class QposQvel(minari.StepDataCallback):
        def __call__(self, env, **kwargs):
            data = super().__call__(env, **kwargs)
            data["info"] = {"qpos": env.unwrapped.data.qpos.copy(), "qvel": env.unwrapped.data.qvel.copy()}
            return data

    inner = gym.make(env_id)
    env = minari.DataCollector(inner, record_infos=record_state,
                               step_data_callback=QposQvel if record_state else minari.StepDataCallback)
    space = env.action_space
    space.seed(0)
    for episode, seed in enumerate(seeds):
        if edit_model is not None and episode == edit_from:
            edit_model(inner.unwrapped.model)
        obs, _ = env.reset(seed=seed, options=None if seed is not None else {"minari_autoseed": False})
        for t in range(max_steps or 10**9):
            action = space.sample() if act is None else act(np.asarray(obs, dtype=np.float64))
            obs, _, terminated, truncated, _ = env.step(np.clip(action, space.low, space.high).astype(space.dtype))
            if terminated or truncated:
                break
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # Minari's reminders to name an author, a code link and so on
        dataset = env.create_dataset(dataset_id, algorithm_name="test", eval_env=env_id)
    env.close()
    return dataset


@pytest.fixture(scope="module")
def expert_act():
    from vgaifoso_demonstrators.experts import load_expert

    return load_expert(IP).act


@pytest.fixture(scope="module")
def expert_dataset(expert_act) -> str:
    """10 episodes of the shipped expert, reset with the seeds `demos record` uses."""
    collect("test/ip-expert-v0", IP, list(range(SEED, SEED + EPISODES)), expert_act)
    return "test/ip-expert-v0"


@pytest.fixture(scope="module")
def own_recording(tmp_path_factory, expert_act) -> Path:
    """Our own recording of the same expert, episodes and seeds."""
    from vgaifoso_demonstrators.experts import record_demos

    path = tmp_path_factory.mktemp("own") / "ip.npz"
    save_demos(path, *record_demos(expert_act, EnvConfig(), EPISODES, SEED))
    return path


@pytest.fixture(scope="module")
def minari_made(tmp_path_factory, expert_dataset) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("from") / "ip.npz"
    return out, ok(vgaifoso("demos", "from-minari", expert_dataset, "--env", IP, "--out", str(out)))


def test_rebuilt_expert_dataset_is_our_recording(minari_made, own_recording):
    out, result = minari_made
    assert result["episodes"] == EPISODES and result["frames"] == EPISODES * 1001 and result["mean_return"] == 1000.0
    assert result["max_drift"] == 0.0 and [c["seed"] for c in result["checks"]] == list(range(SEED, SEED + EPISODES))
    assert all(c["start"] == "seed" for c in result["checks"]) and result["dropped"] == []
    made, own = load_demo_video(out, expect=EnvConfig()), load_demo_video(own_recording)
    assert made == own  # every frame byte, and the metadata: seeds, returns, lengths, camera
    assert frames_sha256(made) == frames_sha256(own)
    states = load_expert_states(out, made, StatesPurpose.OBSERVER_ANALYSIS)
    assert states == load_expert_states(own_recording, own, StatesPurpose.OBSERVER_ANALYSIS)


def test_round_trip_to_minari_and_back_is_byte_identical(minari_made, tmp_path):
    import minari

    src, _ = minari_made
    video = load_demo_video(src)
    exported = ok(vgaifoso("demos", "to-minari", str(src), "--out", str(tmp_path / "ds")))
    assert exported["episodes"] == EPISODES and exported["steps"] == EPISODES * 1000
    dataset = minari.MinariDataset(tmp_path / "ds" / "data")  # readable by Minari itself
    episode = dataset[3]
    assert episode.observations.dtype == np.uint8 and episode.observations.shape == (1001, 64, 64, 3)
    assert np.array_equal(episode.observations, video.frames[3 * 1001: 4 * 1001])
    assert np.isnan(episode.actions).all() and np.isnan(episode.rewards).all()  # missing, not made up
    record = json.loads(dataset.storage.metadata["vgaifoso"])
    assert record["actions"].startswith("missing") and "no actions" in dataset.storage.metadata["description"]
    assert episode.truncations[-1] and not episode.terminations[-1]  # 1000 steps: the time limit
    back = tmp_path / "back.npz"
    result = ok(vgaifoso("demos", "from-minari", str(tmp_path / "ds"), "--env", IP, "--out", str(back)))
    assert result["rebuilt"] is False and not states_path_for(back).exists()
    assert load_demo_video(back) == video and np.load(back)["frames"].tobytes() == video.frames.tobytes()
    again = vgaifoso("demos", "to-minari", str(src), "--out", str(tmp_path / "ds"))
    refused(again, "--out", "already exists")


def test_a_drifting_episode_is_refused_with_how_far(expert_act, tmp_path):
    def heavier_pole(factor: float) -> Callable:
        """The data of another model: the pole `factor` times as heavy."""
        def edit(model) -> None:
            import mujoco

            model.body_mass[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "pole")] *= factor
        return edit

    mixed = collect("test/ip-mixed-v0", IP, [5, 6, 7], expert_act, max_steps=25, edit_model=heavier_pole(1.05),
                    edit_from=2)
    assert mixed.total_episodes == 3
    out = tmp_path / "d.npz"
    line = refused(vgaifoso("demos", "from-minari", "test/ip-mixed-v0", "--env", IP, "--out", str(out)),
                   "episode 2 refused", "drift", "--tolerance")
    drift = float(line.split("by up to ")[1].split()[0])
    assert drift > 1e-3  # far past rounding: the motion differs
    assert not out.exists() and not states_path_for(out).exists()
    kept = ok(vgaifoso("demos", "from-minari", "test/ip-mixed-v0", "--env", IP, "--out", str(out), "--drop-drifting"))
    assert kept["episodes"] == 2 and [d["episode"] for d in kept["dropped"]] == [2]
    assert kept["dropped"][0]["max_drift"] == pytest.approx(drift, rel=1e-2) and kept["max_drift"] == 0.0
    # a tolerance above the drift takes it: the figure is the real distance, not a flag
    loose = ok(vgaifoso("demos", "from-minari", "test/ip-mixed-v0", "--env", IP, "--out", str(tmp_path / "l.npz"),
                        "--tolerance", str(drift * 1.01)))
    assert loose["episodes"] == 3 and loose["max_drift"] == pytest.approx(drift, rel=1e-2)
    # replayed open-loop in our model, the actions of a 30% heavier pole's episode let it fall early
    collect("test/ip-falls-v0", IP, [8], expert_act, max_steps=100, edit_model=heavier_pole(1.3))
    falls = tmp_path / "f.npz"
    refused(vgaifoso("demos", "from-minari", "test/ip-falls-v0", "--env", IP, "--out", str(falls)),
            "episode 0 refused", "the rebuilt episode ended at step", "goes on to 100", "drifted by up to")
    assert not falls.exists()


def test_episodes_without_seeds_start_from_their_recorded_state(expert_act, tmp_path):
    collect("test/ip-state-v0", IP, [None, None], expert_act, max_steps=150, record_state=True)
    out = tmp_path / "s.npz"
    result = ok(vgaifoso("demos", "from-minari", "test/ip-state-v0", "--env", IP, "--out", str(out)))
    assert [c["start"] for c in result["checks"]] == ["state", "state"] and result["max_drift"] <= 1e-9
    video = load_demo_video(out)
    assert video.seeds == (NO_SEED, NO_SEED) and video.episode_lengths == (151, 151)
    assert not np.array_equal(video.frames[0], video.frames[151])  # two different random starts


def test_an_episode_with_neither_seed_nor_state_is_refused(tmp_path):
    collect("test/ip-unseeded-v0", IP, [None], act=None, max_steps=10)
    out = tmp_path / "u.npz"
    refused(vgaifoso("demos", "from-minari", "test/ip-unseeded-v0", "--env", IP, "--out", str(out)),
            "DATASET episode 0", "no reset seed and no recorded qpos/qvel")
    assert not out.exists()


def test_a_dataset_of_another_env_is_refused(tmp_path):
    collect("test/idp-random-v0", "InvertedDoublePendulum-v5", [0], act=None, max_steps=20)
    out = tmp_path / "w.npz"
    refused(vgaifoso("demos", "from-minari", "test/idp-random-v0", "--env", IP, "--out", str(out)),
            "collected on InvertedDoublePendulum-v5", "--env")
    assert not out.exists()


@pytest.mark.parametrize("args, phrases", [
    (["test/no-such-dataset-v0", "--env", IP, "--out", "{tmp}/a.npz"], ["DATASET", "no such local Minari dataset"]),
    (["{tmp}", "--env", IP, "--out", "{tmp}/a.npz"], ["DATASET", "no Minari dataset in it"]),
    (["test/ip-expert-v0", "--env", IP, "--out", "{tmp}/a.mp4"], ["must end in .npz"]),
    (["test/ip-expert-v0", "--env", "NoSuchEnv-v0", "--out", "{tmp}/a.npz"], ["unknown env id"]),
    (["test/ip-expert-v0", "--env", IP, "--out", "{tmp}/a.npz", "--tolerance", "-1"], ["--tolerance"]),
    (["test/ip-expert-v0", "--env", IP, "--out", "{tmp}/a.npz", "--episodes", "0"], ["--episodes"]),
])
def test_from_minari_bad_input_is_one_line(args, phrases, tmp_path, expert_dataset):
    refused(vgaifoso("demos", "from-minari", *[a.format(tmp=tmp_path) for a in args]), *phrases)
    assert not (tmp_path / "a.npz").exists()


def test_to_minari_bad_input_is_one_line(tmp_path):
    refused(vgaifoso("demos", "to-minari", str(tmp_path / "none.npz"), "--out", str(tmp_path / "ds")),
            "does not exist")
    assert not (tmp_path / "ds").exists()


@pytest.mark.slow
def test_training_on_minari_made_demos_is_the_run_on_our_recording(minari_made, own_recording, tmp_path):
    """configs/main.toml (VGAIfO-SO, 10 demos) for two iterations on each file, same seed: the same run,
    metric for metric. The files hold the same bytes (the test above); this checks that the trainer reads
    nothing else from them. Learning from such demos is test_learning's."""
    from vgaifoso_core.trainer import ImitationTrainer

    from dataclasses import replace

    base = load_toml(REPO / "configs" / "main.toml")
    cfg = replace(base, seed=1, total_steps=2 * base.env.num_envs * base.ppo.rollout_steps)
    runs = {}
    for name, path in (("minari", minari_made[0]), ("own", own_recording)):
        video = load_demo_video(path, expect=cfg.env)
        states = load_expert_states(path, video, StatesPurpose.OBSERVER_ANALYSIS)
        summary = ImitationTrainer(cfg, video, states, tmp_path / name, log=lambda _line: None).run()
        lines = [json.loads(line) for line in (tmp_path / name / "metrics.jsonl").read_text().splitlines()]
        untimed = [{k: v for k, v in line.items() if "time" not in k and "per_s" not in k} for line in lines]
        runs[name] = (summary["env_steps"], summary["final_eval"]["normalized_return"], untimed)
    assert runs["minari"][0] == cfg.total_steps and len(runs["minari"][2]) >= 2, runs["minari"][:2]
    assert runs["minari"] == runs["own"]
