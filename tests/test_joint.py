"""Joint observer + discriminator training (option observer.joint_weight): at weight 0 a joint step
is the observer's plain MSE step, above 0 D's gradient reaches the observer, a non-finite step undoes
both, and a run with the option trains end to end (serial only)."""

from __future__ import annotations

import copy
import json
from dataclasses import replace

import numpy as np
import pytest
import torch

from conftest import tiny_config
from test_trainer import make_trainer
from vgaifoso_core.metric_schema import undeclared
from vgaifoso_core.config import DiscriminatorConfig, ObserverConfig
from vgaifoso_core.discriminator import Discriminator
from vgaifoso_core.divergence import SKIPPED
from vgaifoso_core.joint import joint_steps
from vgaifoso_core.observer import StateObserver
from vgaifoso_core.run_folder import METRICS_FILE

STATE_DIM, K, H = 3, 2, 64


def parts(seed: int = 0):
    torch.manual_seed(seed)
    observer = StateObserver(3 * K, H, H, STATE_DIM, ObserverConfig())
    discriminator = Discriminator.over_states(STATE_DIM, DiscriminatorConfig())
    rng = np.random.default_rng(seed)
    states = rng.standard_normal((64, STATE_DIM))
    observer.observe_states(states)
    discriminator.input_rms.update(np.concatenate([states, states], axis=1))
    frames = lambda: rng.integers(0, 256, size=(8, H, H, 3 * K), dtype=np.uint8)  # noqa: E731
    minibatch = (frames(), frames(), states[:8], frames(), frames())
    return observer, discriminator, minibatch


def observer_weights(observer):
    return {k: v.clone() for k, v in observer.net.state_dict().items()}


def test_at_weight_zero_a_joint_step_is_the_plain_observer_step():
    joint_obs, joint_d, mb = parts()
    plain_obs, _, _ = parts()
    d_before = {k: v.clone() for k, v in joint_d.net.state_dict().items()}
    joint_steps(joint_obs, joint_d, [mb], weight=0.0)
    plain_obs.train_step(mb[1], mb[2])  # the MSE step on the same frames and states (no augmentation)
    for k, v in observer_weights(plain_obs).items():
        torch.testing.assert_close(observer_weights(joint_obs)[k], v)
    for k, v in joint_d.net.state_dict().items():
        assert torch.equal(v, d_before[k])  # D's loss weighs 0: no gradient, so Adam does not move it


def test_above_zero_the_discriminator_gradient_reaches_the_observer():
    joint_obs, joint_d, mb = parts()
    plain_obs, _, _ = parts()
    d_before = {k: v.clone() for k, v in joint_d.net.state_dict().items()}
    metrics = joint_steps(joint_obs, joint_d, [mb], weight=1.0)
    plain_obs.train_step(mb[1], mb[2])
    assert any(not torch.allclose(observer_weights(joint_obs)[k], v) for k, v in observer_weights(plain_obs).items())
    assert any(not torch.equal(v, d_before[k]) for k, v in joint_d.net.state_dict().items())
    assert metrics["loss"] == pytest.approx(metrics["observer_mse"] + metrics["discriminator_loss"], rel=1e-5)


def test_a_non_finite_step_undoes_observer_and_discriminator_both():
    observer, discriminator, mb = parts()
    with torch.no_grad():
        next(discriminator.net.parameters()).fill_(float("nan"))
    obs_before = copy.deepcopy(observer.state_dict())
    d_before = copy.deepcopy(discriminator.state_dict())
    out = joint_steps(observer, discriminator, [mb, mb], weight=1.0)
    assert out[SKIPPED] == 1.0 and "joint" in out["skip_reason"]
    for k, v in observer.net.state_dict().items():
        assert torch.equal(v, obs_before["network"][k])
    assert observer.optimizer.state_dict()["state"] == obs_before["optimizer"]["state"] == {}
    for k, v in discriminator.net.state_dict().items():
        torch.testing.assert_close(v, d_before["network"][k], equal_nan=True)


@pytest.mark.slow
def test_a_serial_run_trains_jointly(ip_demos, tmp_path):
    base = tiny_config("vgaifo-so")
    trainer = make_trainer("vgaifo-so", ip_demos, tmp_path, observer=replace(base.observer, joint_weight=0.5))
    trainer.run()
    rows = [json.loads(line) for line in (tmp_path / METRICS_FILE).read_text().splitlines()]
    assert all(np.isfinite(r["joint_loss"]) and r["joint_observer_mse"] > 0 for r in rows)
    assert undeclared(k for r in rows for k in r) == []


def test_the_option_is_refused_where_it_cannot_work(ip_demos, tmp_path):
    from services.coordinator import RayEngine, RuntimeOptions

    cfg = tiny_config("vgaifo-so")
    joint = replace(cfg, observer=replace(cfg.observer, joint_weight=0.5))
    with pytest.raises(ValueError, match="--serial"):
        RayEngine(joint, None, None, torch.device("cpu"), RuntimeOptions(workers=1, envs_per_worker=1))
    with pytest.raises(ValueError, match="absorbing_state"):
        make_trainer("vgaifo-so", ip_demos, tmp_path / "a", observer=joint.observer,
                     discriminator=replace(cfg.discriminator, absorbing_state=True))
    with pytest.raises(ValueError, match="joint_weight"):
        make_trainer("gaifo", ip_demos, tmp_path / "b", observer=joint.observer)
