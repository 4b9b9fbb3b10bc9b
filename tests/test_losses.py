"""Losses and rewards in closed form, and the discriminator's sign convention."""

import math

import numpy as np
import torch

from vgaifoso_core.losses import (behaviour_weights, discriminator_loss, effective_sample_fraction, ensemble_observer_loss,
                                  expert_sampling_probabilities, gradient_penalty, head_disagreement, imitation_reward,
                                  novelty_bonus,
                                  observer_loss, ppo_policy_loss, ppo_value_loss, tcn_reward, triplet_loss)


def test_ppo_policy_loss_clips_by_hand():
    old = torch.zeros(3)
    new = torch.log(torch.tensor([1.5, 0.5, 1.1]))  # ratios 1.5, 0.5, 1.1
    adv = torch.tensor([1.0, -1.0, 2.0])
    loss, m = ppo_policy_loss(new, old, adv, clip_coef=0.2)
    # per sample max(-A r, -A clip(r)): A=1,r=1.5 -> max(-1.5,-1.2)=-1.2 ; A=-1,r=0.5 -> max(0.5,0.8)=0.8 ;
    # A=2, r=1.1 -> max(-2.2,-2.2) = -2.2
    assert loss.item() == pytest_approx((-1.2 + 0.8 - 2.2) / 3)
    assert m["clip_fraction"] == pytest_approx(2 / 3)
    ratio = np.array([1.5, 0.5, 1.1])
    assert m["approx_kl"] == pytest_approx(np.mean((ratio - 1) - np.log(ratio)))


def test_behaviour_weights_and_the_weighted_surrogate_by_hand():
    proximal = torch.log(torch.tensor([0.2, 0.1, 0.6]))
    acting = torch.log(torch.tensor([0.2, 0.4, 0.3]))  # the older policy that took the actions
    w = behaviour_weights(proximal, acting)
    assert w.tolist() == pytest_approx([1.0, 0.25, 1.0])  # 0.6 / 0.3 = 2, truncated at 1
    new = torch.log(torch.tensor([1.5, 0.5, 1.1])) + proximal  # ratios to the proximal policy 1.5, 0.5, 1.1
    loss, m = ppo_policy_loss(new, proximal, torch.tensor([1.0, -1.0, 2.0]), clip_coef=0.2, sample_weight=w)
    # the per-sample surrogates of the test above (-1.2, 0.8, -2.2), weighted 1, 0.25, 1
    assert loss.item() == pytest_approx((-1.2 + 0.25 * 0.8 - 2.2) / 3)
    assert m["clip_fraction"] == pytest_approx(2 / 3)


def pytest_approx(x, rel=1e-5):
    import pytest

    return pytest.approx(x, rel=rel)


def test_value_loss_plain_and_clipped():
    new, old, tgt = torch.tensor([2.0]), torch.tensor([0.0]), torch.tensor([3.0])
    assert ppo_value_loss(new, old, tgt, None).item() == pytest_approx(0.5 * 1.0)
    # clipped value = 0 + clamp(2, -0.5, 0.5) = 0.5 -> error 6.25 > 1: the max takes 6.25
    assert ppo_value_loss(new, old, tgt, 0.5).item() == pytest_approx(0.5 * 6.25)


def test_discriminator_loss_closed_form_and_sign():
    on_im, on_ex = torch.tensor([2.0, 0.0]), torch.tensor([-1.0])
    loss, m = discriminator_loss(on_im, on_ex)
    sig = lambda z: 1 / (1 + math.exp(-z))  # noqa: E731
    expected = -(math.log(sig(2.0)) + math.log(sig(0.0))) / 2 - math.log(1 - sig(-1.0))
    assert loss.item() == pytest_approx(expected)
    assert m["accuracy_imitator"] == 0.5 and m["accuracy_expert"] == 1.0


def test_discriminator_loss_falls_when_labels_are_right_way_round():
    right, _ = discriminator_loss(torch.tensor([5.0]), torch.tensor([-5.0]))
    flipped, _ = discriminator_loss(torch.tensor([-5.0]), torch.tensor([5.0]))
    assert right.item() < 0.02 < 9.0 < flipped.item()


def test_imitation_reward_is_minus_log_d_and_positive():
    logits = torch.tensor([-30.0, -1.0, 0.0, 3.0, 30.0])
    r = imitation_reward(logits)
    d = torch.sigmoid(logits.double())
    np.testing.assert_allclose(r[1:4].numpy(), (-torch.log(d[1:4])).numpy(), rtol=1e-5)
    assert torch.all(r > 0) and torch.isfinite(r).all()
    # an imitator the discriminator takes for the expert (logit << 0) earns more than one it spots
    assert r[0] > r[2] > r[4]
    assert r[2].item() == pytest_approx(math.log(2.0))


def test_gradient_penalty_of_linear_discriminator():
    lin = torch.nn.Linear(2, 1, bias=False)
    with torch.no_grad():
        lin.weight.copy_(torch.tensor([[3.0, 4.0]]))  # ||grad|| = 5 everywhere
    gp = gradient_penalty(lambda x: lin(x).squeeze(-1), torch.randn(8, 2), torch.randn(8, 2))
    assert gp.item() == pytest_approx(16.0)


def test_observer_triplet_and_tcn_by_hand():
    assert observer_loss(torch.tensor([[1.0, 2.0]]), torch.tensor([[0.0, 0.0]])).item() == pytest_approx(2.5)
    a, p, n = torch.tensor([[0.0, 0.0]]), torch.tensor([[1.0, 0.0]]), torch.tensor([[0.0, 2.0]])
    assert triplet_loss(a, p, n, margin=0.5).item() == 0.0  # 1 - 4 + 0.5 < 0
    assert triplet_loss(a, n, p, margin=0.5).item() == pytest_approx(3.5)  # 4 - 1 + 0.5
    assert tcn_reward(torch.tensor([[1.0, 1.0]]), torch.tensor([[0.0, 3.0]])).item() == pytest_approx(-5.0)


def test_ensemble_observer_loss_and_head_disagreement_by_hand():
    # two samples, two heads, one state dimension; targets 0 and 1
    pred = torch.tensor([[[1.0], [3.0]], [[1.0], [1.0]]])  # [B=2, K=2, D=1]
    target = torch.tensor([[0.0], [1.0]])
    # squared errors: sample 0: heads 1, 9; sample 1: heads 0, 0
    assert ensemble_observer_loss(pred, target).item() == pytest_approx((1 + 9 + 0 + 0) / 4)
    # head 0 sees sample 0 twice and sample 1 once: (2*1 + 0) / 3; head 1 sees only sample 1: 0 / 1
    resample = torch.tensor([[2.0, 0.0], [1.0, 1.0]])
    assert ensemble_observer_loss(pred, target, resample).item() == pytest_approx((2 / 3 + 0.0) / 2)
    # a head that sees no sample of the minibatch adds 0, not nan
    assert ensemble_observer_loss(pred, target, torch.tensor([[0.0, 0.0], [1.0, 0.0]])).item() == pytest_approx(0.0)
    # one head: the single-head MSE, exactly
    one = pred[:, :1]
    assert ensemble_observer_loss(one, target).item() == observer_loss(one[:, 0], target).item()
    # variance over heads: sample 0 heads 1 and 3 -> 1; sample 1 agrees -> 0; averaged over dimensions
    assert head_disagreement(pred).tolist() == pytest_approx([1.0, 0.0])
    two_dims = torch.tensor([[[0.0, 0.0], [2.0, 4.0]]])  # variances 1 and 4 -> mean 2.5
    assert head_disagreement(two_dims).tolist() == pytest_approx([2.5])
    assert head_disagreement(pred[:, :1]).tolist() == [0.0, 0.0]


def test_expert_sampling_probabilities_by_hand():
    u = np.array([0.5, 1.0, 2.0, 4.0])  # reference 1: confidences 1, 1, 1/2, 1/4
    p = expert_sampling_probabilities(u, reference=1.0, power=1.0)
    assert p.tolist() == pytest_approx([1 / 2.75, 1 / 2.75, 0.5 / 2.75, 0.25 / 2.75])
    p2 = expert_sampling_probabilities(u, reference=1.0, power=2.0)  # 1, 1, 1/4, 1/16
    assert p2.tolist() == pytest_approx(np.array([1, 1, 0.25, 0.0625]) / 2.3125)
    assert expert_sampling_probabilities(u, 1.0, 0.0).tolist() == pytest_approx([0.25] * 4)
    # reference 0: only exact agreement weighs; none here... then uniform rather than nan
    assert expert_sampling_probabilities(np.array([0.0, 1.0]), 0.0, 1.0).tolist() == pytest_approx([1.0, 0.0])
    assert expert_sampling_probabilities(np.array([1.0, 2.0]), 0.0, 1.0).tolist() == pytest_approx([0.5, 0.5])
    # Kish: uniform -> 1; (1/2, 1/2, 0, 0) -> 2 effective of 4
    assert effective_sample_fraction(np.full(4, 0.25)) == pytest_approx(1.0)
    assert effective_sample_fraction(np.array([0.5, 0.5, 0.0, 0.0])) == pytest_approx(0.5)


def test_novelty_bonus_by_hand():
    u = np.array([0.5, 1.0, 2.0, 50.0])  # median reference 1: 0.5, 1, 2, capped at 10
    assert novelty_bonus(u, 1.0, 0.2).tolist() == pytest_approx([0.1, 0.2, 0.4, 2.0])
    assert novelty_bonus(u, 0.0, 0.2).tolist() == [0.0] * 4
