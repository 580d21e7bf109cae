"""Quantile maths: CVaR weights, masked pairwise quantile-Huber loss, uncertainty formulas (E4-E6, E15-E22)."""

import numpy as np
import pytest
import torch as th
from sb3_contrib.common.utils import quantile_huber_loss

from sb3_usdc.common.quantiles import (
    cvar_weights,
    masked_quantile_huber_loss,
    member_cvar,
    pairwise_quantile_huber,
    quantile_midpoints,
)
from sb3_usdc.common.uncertainty import (
    RunningBuffer,
    UncertaintyTracker,
    aleatoric_uncertainty,
    epistemic_uncertainty,
    joint_uncertainty,
    tanh_normalize,
)


@pytest.mark.parametrize("n_quantiles", [1, 7, 25, 32])
@pytest.mark.parametrize("beta", [0.05, 0.1, 0.25, 0.5, 0.77, 1.0])
def test_cvar_weights_sum_to_one_and_match_integral(n_quantiles, beta):
    weights = cvar_weights(n_quantiles, beta).double()
    assert weights.sum().item() == pytest.approx(1.0, abs=1e-6)
    assert (weights >= 0).all()
    # Piecewise-constant quantile function: Z(tau) = q_j on [j/N, (j+1)/N). CVaR = (1/beta) * int_0^beta Z(tau) dtau.
    q = np.sort(np.random.default_rng(0).normal(size=n_quantiles))
    taus = (np.arange(200_000) + 0.5) / 200_000 * beta
    brute = q[np.minimum((taus * n_quantiles).astype(int), n_quantiles - 1)].mean()
    assert float(weights.numpy() @ q) == pytest.approx(brute, abs=1e-4)


def test_cvar_weights_indicator_bias_fixed():
    # the indicator form 1[tau_hat < beta] / beta would only sum to 0.8 here (DESIGN.md section 2)
    weights = cvar_weights(25, 0.1)
    assert weights.sum().item() == pytest.approx(1.0, abs=1e-6)
    assert weights[2].item() == pytest.approx(0.5 / 2.5)  # quantile 2 covers [0.08, 0.12): half of it is below beta


def test_cvar_beta_one_is_mean_and_bad_beta_raises():
    quantiles = th.randn(4, 3, 16)
    assert th.allclose(member_cvar(quantiles, 1.0), quantiles.mean(-1), atol=1e-6)
    for beta in (0.0, -0.1, 1.5):
        with pytest.raises(ValueError, match="cvar_beta"):
            cvar_weights(8, beta)


def test_cvar_of_known_distribution():
    # uniform(0, 1) return: quantile midpoints tau_hat, CVaR_beta = beta / 2 exactly when beta*N is an integer
    quantiles = quantile_midpoints(40).view(1, 1, -1)
    assert member_cvar(quantiles, 0.25).item() == pytest.approx(0.125, abs=1e-6)


@pytest.mark.parametrize("shared_target", [True, False])
def test_loss_equals_sb3_contrib_when_masks_are_one(shared_target):
    th.manual_seed(0)
    current = th.randn(8, 5, 12, requires_grad=True)
    target = th.randn(8, 1 if shared_target else 5, 12) * 3
    ours = masked_quantile_huber_loss(current, target, th.ones(8, 5), kappa=1.0)
    reference = quantile_huber_loss(current, target, sum_over_quantiles=True)
    assert ours.item() == pytest.approx(reference.item(), rel=1e-5)
    (grad_ours,) = th.autograd.grad(ours, current)
    (grad_ref,) = th.autograd.grad(reference, current)
    assert th.allclose(grad_ours, grad_ref, atol=1e-6)


def test_fused_gradient_matches_autograd_for_kappa():
    th.manual_seed(1)
    current = th.randn(6, 3, 10, dtype=th.float64, requires_grad=True)
    target = th.randn(6, 3, 10, dtype=th.float64) * 2
    kappa = 0.7
    assert th.autograd.gradcheck(lambda c: pairwise_quantile_huber(c, target, kappa), (current,))


def test_loss_hand_computed():
    # one sample, one member, one quantile (tau_hat = 0.5), one target: delta = 3 - 1 = 2 > kappa = 1
    current = th.tensor([[[1.0]]])
    target = th.tensor([[[3.0]]])
    # rho = |0.5 - 0| * kappa * (|d| - kappa / 2) / kappa = 0.5 * 1.5
    assert pairwise_quantile_huber(current, target, 1.0).item() == pytest.approx(0.75)
    # kappa = 4: quadratic part, 0.5 * 0.5 * 4 / 4
    assert pairwise_quantile_huber(current, target, 4.0).item() == pytest.approx(0.25)
    # negative delta uses 1 - tau: tau_hat = 0.25 and 0.75 with N_q = 2, delta = -1 for both current quantiles
    current = th.tensor([[[1.0, 1.0]]])
    target = th.tensor([[[0.0]]])
    # j=0: |0.25 - 1| * 0.5 = 0.375; j=1: |0.75 - 1| * 0.5 = 0.125 -> sum 0.5
    assert pairwise_quantile_huber(current, target, 1.0).item() == pytest.approx(0.5)


def test_masked_members_contribute_nothing():
    th.manual_seed(2)
    current = th.randn(16, 4, 8, requires_grad=True)
    target = th.randn(16, 1, 8)
    masks = th.ones(16, 4)
    masks[:, 2] = 0.0
    masks[:5, 0] = 0.0
    loss = masked_quantile_huber_loss(current, target, masks)
    (grad,) = th.autograd.grad(loss, current)
    assert th.all(grad[:, 2] == 0) and th.all(grad[:5, 0] == 0)
    assert th.any(grad[5:, 0] != 0)
    # per-member normalisation: member 0 averages over its 11 active samples
    per_sample = pairwise_quantile_huber(current, target)
    expected = (per_sample[5:, 0].mean() + per_sample[:, 1].mean() + 0.0 + per_sample[:, 3].mean()) / 4
    assert loss.item() == pytest.approx(expected.item(), rel=1e-5)


def test_uncertainty_formulas_by_hand():
    # two members, two quantiles
    quantiles = th.tensor([[[0.0, 2.0], [1.0, 5.0]]])
    cvar = member_cvar(quantiles, 1.0)  # means: 1 and 3
    assert epistemic_uncertainty(cvar).item() == pytest.approx(1.0)  # std of {1, 3}
    assert aleatoric_uncertainty(quantiles).item() == pytest.approx((1.0 + 2.0) / 2)  # stds 1 and 2
    same = th.tensor([[[0.0, 2.0], [0.0, 2.0], [0.0, 2.0]]])
    assert epistemic_uncertainty(member_cvar(same, 0.3)).item() == 0.0


def test_joint_uncertainty_by_hand():
    # U(au) = 0.5 (tanh(0) + 1) = 0.5; U(eu) = 0.5 (tanh(1) + 1)
    sigma_au, sigma_eu = np.array([2.0]), np.array([3.0])
    u_au, u_eu = 0.5, 0.5 * (np.tanh(1.0) + 1)
    w = np.exp([u_au, u_eu]) / np.exp([u_au, u_eu]).sum()
    got = joint_uncertainty(sigma_au, sigma_eu, au_stats=(2.0, 1.0), eu_stats=(2.0, 1.0))
    assert got[0] == pytest.approx(w[0] * 2.0 + w[1] * 3.0)
    assert tanh_normalize(np.array([5.0]), 0.0, float("inf"))[0] == 0.5


def test_running_buffer_keeps_last_m_and_percentile():
    buffer = RunningBuffer(4)
    assert buffer.percentile(1.0)[0] == 0.5 and buffer.stats() == (0.0, float("inf"))
    buffer.add(np.arange(6.0))  # keeps 2, 3, 4, 5
    assert list(buffer.filled) == [2.0, 3.0, 4.0, 5.0]
    assert buffer.stats() == pytest.approx((3.5, np.std([2, 3, 4, 5])))
    assert list(buffer.percentile(np.array([1.0, 3.0, 9.0]))) == [0.0, 0.5, 1.0]
    with pytest.raises(ValueError, match="size"):
        RunningBuffer(0)


def test_tracker_normalises_with_previous_statistics():
    tracker = UncertaintyTracker(10)
    tracker.update(np.array([1.0, 2.0]), np.array([1.0, 1.0]))
    expected = joint_uncertainty(np.array([3.0]), np.array([2.0]), tracker.au.stats(), tracker.eu.stats())
    assert tracker.update(np.array([3.0]), np.array([2.0]))[0] == pytest.approx(expected[0])
    assert len(tracker.ju) == 3
