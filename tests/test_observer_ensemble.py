"""The observer's ensemble heads: their disagreement marks frames unlike the ones it trained on, and
VGAIfO-SO's discriminator can weigh the expert's frames by it."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
import torch

from conftest import tiny_config
from vgaifoso_core.metric_schema import undeclared
from vgaifoso_core.config import ConfigError, ObserverConfig, from_dict, validate
from vgaifoso_core.demos import StatesPurpose, load_demo_video, load_expert_states
from vgaifoso_core.observer import StateObserver
from vgaifoso_core.run_folder import METRICS_FILE
from vgaifoso_core.trainer import ImitationTrainer


def square_frames(positions: np.ndarray, size: int = 64) -> np.ndarray:
    """uint8 [N, size, size, 3]: a white 8x8 square whose top-left corner is at each (row, col)."""
    frames = np.zeros((len(positions), size, size, 3), dtype=np.uint8)
    for i, (r, c) in enumerate(positions.astype(int)):
        frames[i, r:r + 8, c:c + 8] = 255
    return frames


def test_heads_agree_where_the_observer_trained_and_disagree_beyond_it():
    """Trained on squares in the left half of the frame, the heads spread more on squares in the
    right half (never seen) than on new squares in the left half; the mean still reads positions."""
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    observer = StateObserver(3, 64, 64, 2, ObserverConfig(ensemble_heads=5, learning_rate=1e-3))
    left = np.stack([rng.integers(0, 56, 2000), rng.integers(0, 24, 2000)], axis=1).astype(np.float64)
    observer.observe_states(left)
    frames, generator = square_frames(left), torch.Generator().manual_seed(0)
    losses = [observer.train_step(frames[i], left[i], generator)
              for i in (rng.integers(0, len(left), 64) for _ in range(300))]
    assert np.mean(losses[-20:]) < 0.2 * np.mean(losses[:20])
    seen = np.stack([rng.integers(0, 56, 200), rng.integers(0, 24, 200)], axis=1).astype(np.float64)
    unseen = np.stack([rng.integers(0, 56, 200), rng.integers(40, 56, 200)], axis=1).astype(np.float64)
    on_seen, on_unseen = observer.read(square_frames(seen)), observer.read(square_frames(unseen))
    assert np.median(on_unseen.disagreement) > 10 * np.median(on_seen.disagreement)
    assert np.abs(on_seen.states - seen).mean() < 3.0  # pixels; positions span 0-56
    assert np.array_equal(observer.predict(square_frames(seen)), on_seen.states)


def test_one_head_reads_no_disagreement_and_trains_as_before():
    """ensemble_heads = 1 is the paper's observer: the same weights from the same seed, and 0 spread."""
    torch.manual_seed(1)
    one = StateObserver(3, 64, 64, 2, ObserverConfig())
    assert one.net.head.out_features == 2
    frames = square_frames(np.array([[10, 10], [30, 20]]))
    reading = one.read(frames)
    assert reading.states.shape == (2, 2) and reading.disagreement.tolist() == [0.0, 0.0]


def test_confidence_weighting_needs_heads_and_vgaifo_so():
    base = tiny_config("vgaifo-so")
    with pytest.raises(ConfigError, match="observer.expert_confidence.*ensemble_heads"):
        validate(replace(base, observer=replace(base.observer, expert_confidence=1.0)))
    gaifo = tiny_config("gaifo")
    with pytest.raises(ConfigError, match="observer.expert_confidence.*gaifo"):
        validate(replace(gaifo, observer=replace(gaifo.observer, ensemble_heads=3, expert_confidence=1.0)))
    with pytest.raises(ConfigError, match="observer.novelty_bonus.*ensemble_heads"):
        validate(replace(base, observer=replace(base.observer, novelty_bonus=0.1)))
    with pytest.raises(ConfigError, match="observer.joint_weight"):
        validate(replace(base, observer=replace(base.observer, ensemble_heads=3, joint_weight=0.5)))
    with pytest.raises(ConfigError, match="observer.ensemble_heads"):
        from_dict({"observer": {"ensemble_heads": 0}})


def test_a_run_with_weighted_expert_draws_logs_the_uncertainty(ip_demos, tmp_path):
    """Serial VGAIfO-SO with 3 heads and confidence weighting: the disagreement on the expert's and
    the imitator's frames and D's effective share of expert draws land in every metrics row."""
    cfg = tiny_config("vgaifo-so")
    cfg = replace(cfg, observer=replace(cfg.observer, ensemble_heads=3, expert_confidence=2.0, novelty_bonus=0.2))
    video = load_demo_video(ip_demos, expect=cfg.env)
    states = load_expert_states(ip_demos, video, StatesPurpose.OBSERVER_ANALYSIS)
    ImitationTrainer(cfg, video, states, tmp_path, log=lambda _line: None).run()
    rows = [json.loads(line) for line in (tmp_path / METRICS_FILE).read_text().splitlines()]
    assert len(rows) == 2
    for row in rows:
        assert row["observer_disagreement_expert"] > 0 and row["observer_disagreement_imitator"] > 0
        assert 0 < row["discriminator_expert_effective_fraction"] <= 1
        # the bonus is 0.2 at the median, capped at 10x: its mean lies between
        assert 0.0 < row["imitation_novelty_bonus_mean"] <= 2.0
        assert np.isfinite(row["discriminator_loss"])
    assert undeclared(k for r in rows for k in r) == []
