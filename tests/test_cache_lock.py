"""Processes that fill one cache entry at once take turns, and a killed one blocks nobody.

Found when two `vgaifoso train` runs started together on a fresh cache: both recorded the default
demos, and the second failed with "demo file ... already exists". The other process here is real (a
Python process that takes the lock and waits), and so are the recordings and the measured returns.
"""

from __future__ import annotations

import json
import os
import shutil
import threading
from pathlib import Path

import pytest

from vgaifoso_cli import commands as core_cli
from vgaifoso_core.config import EnvConfig
from vgaifoso_core.demos import StatesPurpose, load_demo_video, load_expert_states, states_path_for
from vgaifoso_core.evaluation import RANDOM_RETURNS_FILE, random_return, random_return_key
from vgaifoso_core.paths import cache_dir, cache_entry_lock

from conftest import LockHolder

CACHE_LOCK = "vgaifoso_core.paths:cache_entry_lock"


class InThread:
    """Runs fn in a thread, keeping its result or its exception."""

    def __init__(self, fn):
        self.result = self.error = None

        def target():
            try:
                self.result = fn()
            except BaseException as exc:  # noqa: BLE001 - re-raised by join
                self.error = exc

        self.thread = threading.Thread(target=target, daemon=True)
        self.thread.start()

    def still_waiting_after(self, seconds: float) -> bool:
        self.thread.join(seconds)
        return self.thread.is_alive()

    def join(self, timeout: float = 120):
        self.thread.join(timeout)
        assert not self.thread.is_alive(), "still blocked after the other process let go"
        if self.error is not None:
            raise self.error
        return self.result


def test_a_second_holder_waits_says_so_and_gets_the_lock_when_the_first_is_killed(tmp_path):
    entry = tmp_path / "entry.npz"
    lines: list[str] = []
    order: list[str] = []

    def take():
        with cache_entry_lock(entry, lines.append):
            order.append("entered")

    other = LockHolder(CACHE_LOCK, entry)
    waiter = InThread(take)
    assert waiter.still_waiting_after(1.0) and order == []
    assert lines == [f"waiting for another process that is making {entry}"]
    other.kill()  # SIGKILL: no cleanup ran, and the kernel let go of the flock
    waiter.join(timeout=30)
    assert order == ["entered"]
    assert not entry.exists() and (tmp_path / ".entry.npz.lock").is_file()


def test_a_free_lock_is_taken_at_once_without_a_word(tmp_path):
    lines: list[str] = []
    with cache_entry_lock(tmp_path / "sub" / "entry.json", lines.append):
        pass
    assert lines == [] and (tmp_path / "sub" / ".entry.json.lock").is_file()


@pytest.fixture
def fresh_cache(tmp_path, monkeypatch) -> Path:
    """A cache of its own, so what other tests cached is not found here."""
    monkeypatch.setenv("VGAIFOSO_CACHE", str(tmp_path / "cache"))
    return cache_dir()


def test_default_demos_waits_for_the_process_recording_them_and_uses_its_file(ip_demos, fresh_cache):
    """The waiting run records nothing: it returns the file the other process put there, byte for byte."""
    env_cfg = EnvConfig(id="InvertedPendulum-v5")
    path = core_cli.default_demos_path(env_cfg)
    assert not path.exists()
    other = LockHolder(CACHE_LOCK, path)
    waiter = InThread(lambda: core_cli.default_demos(env_cfg))
    assert waiter.still_waiting_after(1.0) and not path.exists()
    shutil.copyfile(states_path_for(ip_demos), states_path_for(path))  # what the other process recorded
    shutil.copyfile(ip_demos, path)
    other.release()
    assert waiter.join() == path
    assert path.read_bytes() == ip_demos.read_bytes()
    assert states_path_for(path).read_bytes() == states_path_for(ip_demos).read_bytes()


def test_default_demos_records_again_over_a_recording_killed_between_its_two_files(fresh_cache, monkeypatch):
    """States are written first; a recording killed before its video left a states file, which made
    every later default_demos fail with "already exists". Recorded at one episode to stay short."""
    monkeypatch.setattr(core_cli, "DEFAULT_DEMO_EPISODES", 1)
    env_cfg = EnvConfig(id="InvertedPendulum-v5", frame_height=40, frame_width=40)
    path = core_cli.default_demos_path(env_cfg)
    path.parent.mkdir(parents=True)
    states_path_for(path).write_bytes(b"left by a killed recording")
    assert core_cli.default_demos(env_cfg) == path
    video = load_demo_video(path, expect=env_cfg)
    states = load_expert_states(path, video, StatesPurpose.OBSERVER_ANALYSIS)
    assert video.num_episodes == 1 and states.episode_lengths == video.episode_lengths


def test_random_return_waits_and_keeps_what_the_other_process_measured(fresh_cache):
    """The waiting process re-reads the table under the lock: it takes the other's value and keeps the
    other's entries, instead of measuring again and writing back the table it read before waiting."""
    env_cfg = EnvConfig(id="Swimmer-v5")
    table_path = fresh_cache / RANDOM_RETURNS_FILE
    other = LockHolder(CACHE_LOCK, table_path)
    waiter = InThread(lambda: random_return(env_cfg))
    assert waiter.still_waiting_after(1.0) and not table_path.exists()
    measured = {random_return_key(env_cfg): -1.25, random_return_key(EnvConfig(id="Hopper-v5")): 7.0}
    staged = table_path.with_suffix(".other")
    staged.write_text(json.dumps(measured))
    os.replace(staged, table_path)
    other.release()
    assert waiter.join() == -1.25  # Swimmer's random policy scores about 0: it did not measure its own
    assert json.loads(table_path.read_text()) == measured


def test_random_return_measures_once_and_caches(fresh_cache):
    env_cfg = EnvConfig(id="InvertedPendulum-v5")
    first = random_return(env_cfg, episodes=5)
    table = json.loads((fresh_cache / RANDOM_RETURNS_FILE).read_text())
    assert table == {random_return_key(env_cfg, 5): first}
    assert 1.0 <= first < 50.0  # a random pendulum falls within a few dozen steps, reward 1 per step
    assert random_return(env_cfg, episodes=5) == first
