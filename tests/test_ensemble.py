"""Fast paths of the ensemble critic update: the chunked fused quantile-Huber loss against the plain formula."""

import pytest
import torch as th
from sb3_contrib.common.utils import quantile_huber_loss

from sb3_usdc.common import quantiles
from sb3_usdc.common.quantiles import masked_quantile_huber_loss, pairwise_quantile_huber, quantile_midpoints

N_MEMBERS, N_QUANTILES, BATCH, CHUNK_ROWS = 5, 32, 60, 25


@pytest.fixture(autouse=True)
def chunks_of_25_samples(monkeypatch):
    """Chunks of 25 samples whatever the thread count: 60 samples give chunks of 25, 25 and 10."""
    pairs = N_MEMBERS * N_QUANTILES**2
    monkeypatch.setattr(quantiles, "_CHUNK_ELEMENTS", -(-CHUNK_ROWS * pairs // th.get_num_threads()))
    assert quantiles._CHUNK_ELEMENTS * th.get_num_threads() // pairs == CHUNK_ROWS


def reference_pairwise_loss(current: th.Tensor, target: th.Tensor, kappa: float) -> th.Tensor:
    """E4-E6 written out with autograd: (B, N) losses."""
    taus = quantile_midpoints(current.shape[-1], device=current.device).to(current.dtype).view(-1, 1)
    delta = target.unsqueeze(-2) - current.unsqueeze(-1)
    huber = th.where(delta.abs() <= kappa, 0.5 * delta**2, kappa * (delta.abs() - 0.5 * kappa)) / kappa
    weight = (taus - (delta < 0).to(delta.dtype)).abs()
    return (weight * huber).sum(dim=-2).mean(dim=-1)


@pytest.mark.parametrize("kappa", [1.0, 0.7, 5.0])
@pytest.mark.parametrize("shared_target", [True, False])
def test_chunked_loss_and_gradient_match_reference(kappa, shared_target):
    generator = th.Generator().manual_seed(0)
    # the critic returns a transposed (non-contiguous) view: use one here too
    current = (th.randn(N_MEMBERS, BATCH, N_QUANTILES, generator=generator, dtype=th.float64) * 2).transpose(0, 1)
    current.requires_grad_(True)
    target = th.randn(BATCH, 1 if shared_target else N_MEMBERS, N_QUANTILES, generator=generator, dtype=th.float64) * 3
    ours = pairwise_quantile_huber(current, target, kappa)
    reference = reference_pairwise_loss(current, target, kappa)
    assert th.allclose(ours, reference, rtol=1e-12, atol=1e-12)
    weights = th.rand(BATCH, N_MEMBERS, generator=generator, dtype=th.float64)
    (grad_ours,) = th.autograd.grad((ours * weights).sum(), current)
    (grad_reference,) = th.autograd.grad((reference * weights).sum(), current)
    assert th.allclose(grad_ours, grad_reference, rtol=1e-12, atol=1e-12)


def test_chunked_loss_float32_matches_sb3_contrib():
    th.manual_seed(3)
    current = th.randn(BATCH, N_MEMBERS, N_QUANTILES, requires_grad=True)
    target = th.randn(BATCH, 1, N_QUANTILES) * 100  # returns far outside kappa, as early in training
    ours = masked_quantile_huber_loss(current, target)
    reference = quantile_huber_loss(current, target, sum_over_quantiles=True)
    assert ours.item() == pytest.approx(reference.item(), rel=1e-6)
    (grad_ours,) = th.autograd.grad(ours, current)
    (grad_reference,) = th.autograd.grad(reference, current)
    assert th.allclose(grad_ours, grad_reference, rtol=1e-5, atol=1e-9)


def test_mismatched_target_raises():
    with pytest.raises(ValueError, match="do not match"):
        pairwise_quantile_huber(th.zeros(4, 3, 8), th.zeros(4, 2, 8))
