"""Feature alignment (Deep CORAL) for the observer: the expert's frames, unlabeled, pull the encoder's
features on them towards those on the imitator's frames, and no expert state is read for it."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from conftest import expert_states_for, tiny_config
from test_observer_ensemble import square_frames
from vgaifoso_core.config import ConfigError, ObserverConfig, validate
from vgaifoso_core.demos import load_demo_video
from vgaifoso_core.losses import coral_loss
from vgaifoso_core.metric_schema import undeclared
from vgaifoso_core.observer import StateObserver
from vgaifoso_core.trainer import ImitationTrainer


def test_coral_loss_by_hand():
    """a = {(0,0), (2,0)}: covariance diag(2, 0); b = {(0,0), (0,2)}: diag(0, 2). The difference has
    squared Frobenius norm 4 + 4 = 8, over 4 d^2 = 16: 0.5. A shift of either batch changes nothing."""
    a = torch.tensor([[0.0, 0.0], [2.0, 0.0]])
    b = torch.tensor([[0.0, 0.0], [0.0, 2.0]])
    assert coral_loss(a, b).item() == pytest.approx(0.5)
    assert coral_loss(a, b + 5.0).item() == pytest.approx(0.5)
    assert coral_loss(a, a + 3.0).item() == 0.0


def test_alignment_brings_the_expert_features_near_the_imitator_ones():
    """Imitator frames: squares on the left half; expert frames: squares on the right half, no labels.
    The same seed and steps with feature_alignment = 10 end with a much smaller CORAL distance
    between the two sets' features than without, and the observer still reads the imitator's squares."""
    rng = np.random.default_rng(0)
    left = np.stack([rng.integers(0, 56, 1000), rng.integers(0, 24, 1000)], axis=1).astype(np.float64)
    right = np.stack([rng.integers(0, 56, 1000), rng.integers(32, 56, 1000)], axis=1).astype(np.float64)
    imitator, expert = square_frames(left), square_frames(right)
    distances, errors = {}, {}
    for weight in (0.0, 10.0):
        torch.manual_seed(0)
        observer = StateObserver(3, 64, 64, 2, ObserverConfig(learning_rate=1e-3, feature_alignment=weight))
        observer.observe_states(left)
        draw, generator = np.random.default_rng(1), torch.Generator().manual_seed(0)
        for _ in range(150):
            i, e = draw.integers(0, len(left), 32), draw.integers(0, len(right), 32)
            observer.train_step(imitator[i], left[i], generator, expert[e] if weight > 0 else None)
        with torch.no_grad():
            features = [observer.net.encoder(observer._input(f[:256]).clone()) for f in (imitator, expert)]
        distances[weight] = coral_loss(*features).item()
        errors[weight] = np.abs(observer.predict(imitator[:256]) - left[:256]).mean()
    assert distances[10.0] < 0.25 * distances[0.0], distances
    assert errors[10.0] < 1.0, errors  # pixels (0.25 either way here): it still reads the imitator's squares
    assert np.isnan(StateObserver(3, 64, 64, 2, ObserverConfig()).last_alignment_loss)


def test_alignment_needs_an_observer_and_no_joint_loss():
    base = tiny_config("vgaifo-so")
    with pytest.raises(ConfigError, match="observer.feature_alignment.*gaifo"):
        gaifo = tiny_config("gaifo")
        validate(replace(gaifo, observer=replace(gaifo.observer, feature_alignment=1.0)))
    with pytest.raises(ConfigError, match="observer.feature_alignment.*joint_weight"):
        validate(replace(base, observer=replace(base.observer, feature_alignment=1.0, joint_weight=0.5)))
    validate(replace(base, observer=replace(base.observer, feature_alignment=1.0)))


def test_a_run_with_alignment_logs_its_distance(ip_demos, tmp_path):
    """Serial VGAIfO-SO with feature_alignment: every row carries the CORAL distance, declared."""
    cfg = tiny_config("vgaifo-so")
    cfg = replace(cfg, observer=replace(cfg.observer, feature_alignment=1.0))
    video = load_demo_video(ip_demos, expect=cfg.env)
    trainer = ImitationTrainer(cfg, video, expert_states_for("vgaifo-so", ip_demos, video), tmp_path, log=lambda _l: None)
    trainer.run()
    rows = trainer.folder.metrics_rows()
    assert len(rows) == 2 and all(r["observer_alignment_loss"] >= 0 for r in rows)
    assert undeclared(k for r in rows for k in r) == []
