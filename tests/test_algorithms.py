"""The algorithm registry: entries that agree with what their reward models do, and a baseline added
by one entry alone."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from conftest import tiny_config
from vgaifoso_core import algorithms
from vgaifoso_core.algorithms import ALGORITHMS, CONTROLS, REGISTRY, Algorithm, algorithm
from vgaifoso_core.config import ConfigError, validate
from vgaifoso_core.demos import StatesPurpose, load_demo_video
from vgaifoso_core.imitation import RewardModel
from vgaifoso_core.run_folder import METRICS_FILE
from vgaifoso_core.trainer import ImitationTrainer


def test_entries_are_consistent():
    assert ALGORITHMS == ("vgaifo-so", "gaifo", "vgaifo", "tcn", "control-constant", "control-untrained-d")
    assert CONTROLS == ("control-constant", "control-untrained-d")
    for a in REGISTRY.values():
        assert not a.has_observer or a.needs_frames, a.name  # an observer reads the imitator's frames
        assert not a.expert_states_required or a.expert_states is not None, a.name
        assert a.learners == (3 if a.has_observer else 2)
    # the observer options belong to the method alone: its control has the observer and an untrained D
    assert [a.name for a in REGISTRY.values() if a.trains_on_observed_states] == ["vgaifo-so"]
    # the only reader of privileged states for training is GAIfO; the observer's analysis only measures
    assert [a.name for a in REGISTRY.values() if a.expert_states is StatesPurpose.GAIFO_PRIVILEGED] == ["gaifo"]
    with pytest.raises(KeyError, match="choose from vgaifo-so, gaifo"):
        algorithm("gail")


def test_which_expert_states_an_algorithm_reads():
    assert algorithm("gaifo").reads_expert_states(False) is StatesPurpose.GAIFO_PRIVILEGED  # then refused
    assert algorithm("vgaifo-so").reads_expert_states(True) is StatesPurpose.OBSERVER_ANALYSIS
    assert algorithm("vgaifo-so").reads_expert_states(False) is None
    assert algorithm("tcn").reads_expert_states(True) is None
    assert algorithm("control-constant").reads_expert_states(True) is None


class HalfReward(RewardModel):
    """A stand-in baseline: 0.5 per step."""

    def rewards(self, batch):
        return np.full(len(batch), 0.5)


def test_a_baseline_is_one_registry_entry(ip_demos, tmp_path, monkeypatch):
    """Adding an entry is all it takes: config validation accepts the name and the trainer runs it,
    with the entry's needs (no frames here) respected."""
    entry = Algorithm("half", needs_frames=False, has_observer=False, state_discriminator=False, expert_states=None,
                      expert_states_required=False, control=True, build=lambda ctx: HalfReward())
    cfg = tiny_config("control-constant")
    with pytest.raises(ConfigError, match="config key 'algo' must be one of"):
        validate(replace(cfg, algo="half"))
    monkeypatch.setitem(algorithms.REGISTRY, "half", entry)
    cfg = replace(cfg, algo="half")
    validate(cfg)
    assert not cfg.is_visual
    video = load_demo_video(ip_demos, expect=cfg.env)
    trainer = ImitationTrainer(cfg, video, None, tmp_path, log=lambda _line: None)
    assert isinstance(trainer.engine.reward_model, HalfReward) and trainer.engine.replay is None
    trainer.run()
    rows = [json.loads(line) for line in (tmp_path / METRICS_FILE).read_text().splitlines()]
    assert [r["env_steps"] for r in rows] == [256, 512]
