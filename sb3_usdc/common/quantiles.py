"""Quantile maths of DSAC / USDC: fixed quantile fractions, exact CVaR weights and the masked pairwise
quantile-Huber loss (paper E3-E6, E15, E17-E19)."""

from __future__ import annotations

import torch as th


def quantile_midpoints(n_quantiles: int, device: th.device | str = "cpu") -> th.Tensor:
    """
    Fixed quantile fractions: ``tau_i = i / N_q`` and midpoints ``tau_hat_i = (tau_i + tau_{i+1}) / 2 = (i + 0.5) / N_q``.

    :param n_quantiles: ``N_q``
    :return: the midpoints, shape (n_quantiles,)
    """
    return (th.arange(n_quantiles, device=device, dtype=th.float32) + 0.5) / n_quantiles


def cvar_weights(n_quantiles: int, cvar_beta: float, device: th.device | str = "cpu") -> th.Tensor:
    """
    Weights ``w`` such that ``CVaR_beta(Z) = sum_j w_j Z_{tau_hat_j}`` over the fixed quantiles (E15).

    Quantile ``j`` represents the probability interval ``[j / N_q, (j + 1) / N_q)``; the weight is the
    share of that interval below ``beta``, divided by ``beta``. This is the exact integral of the
    distortion ``zeta(tau) = min(tau / beta, 1)`` over each interval, so the weights always sum to 1 (the
    indicator ``1[tau_hat < beta] / beta`` does not when ``beta * N_q`` is not an integer). ``beta = 1``
    gives the mean.

    :param n_quantiles: ``N_q``
    :param cvar_beta: ``beta`` in (0, 1]
    :return: shape (n_quantiles,)
    """
    if not 0.0 < cvar_beta <= 1.0:
        raise ValueError(f"cvar_beta must be in (0, 1], got {cvar_beta}")
    lower = th.arange(n_quantiles, device=device, dtype=th.float32) / n_quantiles
    covered = th.clamp((cvar_beta - lower) * n_quantiles, 0.0, 1.0)
    return covered / (cvar_beta * n_quantiles)


def member_cvar(quantiles: th.Tensor, cvar_beta: float) -> th.Tensor:
    """
    CVaR_beta of every ensemble member (E15, E19).

    :param quantiles: shape (..., n_quantiles), sorted or not (the fixed fraction of each output is its index)
    :param cvar_beta: ``beta`` in (0, 1]
    :return: shape (...,)
    """
    return quantiles @ cvar_weights(quantiles.shape[-1], cvar_beta, device=quantiles.device)


# Elements of the (B, N, N_q, N_q') pairwise tensors handled at once per CPU thread: the temporaries of one chunk
# stay in the cache, which makes the element-wise passes several times faster than over the whole tensor (see
# benchmarks/RESULTS.md). Other devices get the whole batch at once.
_CHUNK_ELEMENTS = 2**17


class _PairwiseQuantileHuber(th.autograd.Function):
    """
    Fused forward/backward of the pairwise quantile-Huber loss per (sample, member).

    The forward pass already has everything the gradient needs, so it keeps only the (B, N, N_q) gradient
    instead of the (B, N, N_q, N_q') intermediates autograd would store. It runs over chunks of the batch (see
    ``_CHUNK_ELEMENTS``) with as few element-wise passes as possible: with ``g = clamp(delta, -kappa, kappa)``,
    ``L_kappa(delta) / kappa = g (delta - g / 2) / kappa`` and ``|tau - 1{delta < 0}| g = tau g + (1 - 2 tau) min(g, 0)``
    (no comparison or ``where``, which are slow on CPU).
    """

    @staticmethod
    def forward(ctx, current: th.Tensor, target: th.Tensor, taus: th.Tensor, kappa: float) -> th.Tensor:  # type: ignore[override]
        batch_size, n_members, n_current = current.shape
        n_target = target.shape[-1]
        taus = taus.view(-1, 1)  # tau_hat_j of the current quantile j, broadcast over the target quantiles i
        negative_weights = 1.0 - 2.0 * taus
        loss = current.new_empty(batch_size, n_members)
        grad = th.empty_like(current, memory_format=th.contiguous_format) if ctx.needs_input_grad[0] else None
        rows = batch_size
        if current.device.type == "cpu":
            rows = max(1, _CHUNK_ELEMENTS * th.get_num_threads() // (n_members * n_current * n_target))
        rows = min(rows, batch_size)
        # the chunk's four pairwise temporaries, allocated once for all chunks (the same operations, written with out=)
        buffers = current.new_empty(4, rows, n_members, n_current, n_target)
        for start in range(0, batch_size, rows):
            chunk = slice(start, start + rows)
            delta, clipped, weighted, negative = buffers[:, : min(rows, batch_size - start)].unbind(0)
            # delta_ij = target_i - current_j (E3, E17): shape (rows, N, N_q current, N_q' target)
            th.sub(target[chunk].unsqueeze(-2), current[chunk].unsqueeze(-1), out=delta)
            th.clamp(delta, -kappa, kappa, out=clipped)
            # |tau_hat_j - 1{delta_ij < 0}| * clipped (E5): the Huber gradient times its quantile weight
            th.mul(clipped, taus, out=weighted).addcmul_(th.clamp(delta, -kappa, 0.0, out=negative), negative_weights)
            if grad is not None:
                # d huber / d delta = clipped / kappa, d delta / d current = -1 (scaled below)
                th.sum(weighted, dim=-1, out=grad[chunk])
            # weight * Huber L_kappa (E5-E6), times kappa: weighted * (delta - clipped / 2), summed over j and i (E4, E18)
            th.sum(delta.sub_(clipped, alpha=0.5).mul_(weighted), dim=(-2, -1), out=loss[chunk])
        # (tau_{i+1} - tau_i) = 1 / N_q' over target quantiles i; E5 divides the Huber loss by kappa
        scale = kappa * n_target
        if grad is not None:
            ctx.save_for_backward(grad.div_(-scale))
        return loss.div_(scale)

    @staticmethod
    def backward(ctx, grad_output: th.Tensor):  # type: ignore[override]
        (grad,) = ctx.saved_tensors
        return grad * grad_output.unsqueeze(-1), None, None, None


def pairwise_quantile_huber(current: th.Tensor, target: th.Tensor, kappa: float = 1.0) -> th.Tensor:
    """
    DSAC pairwise quantile-Huber loss of every sample and ensemble member (E4-E6, E18 without the mask).

    :param current: current quantiles ``Z_{n, tau_hat_j}(s, a)``, shape (B, N, N_q), with gradient
    :param target: target quantiles ``r + gamma (Z'_{tau_hat_i} - alpha log pi)``, shape (B, N, N_q') or
        (B, 1, N_q') for one target shared by all members (E17); treated as a constant
    :param kappa: Huber threshold ``kappa > 0``
    :return: shape (B, N)
    """
    if current.ndim != 3 or target.ndim != 3:
        raise ValueError(f"current and target quantiles must be 3-D (B, N, N_q), got {current.shape} and {target.shape}")
    if target.shape[0] != current.shape[0] or target.shape[1] not in (1, current.shape[1]):
        raise ValueError(f"target quantiles {target.shape} do not match current quantiles {current.shape}")
    taus = quantile_midpoints(current.shape[-1], device=current.device).to(current.dtype)
    return _PairwiseQuantileHuber.apply(current, target.detach(), taus, float(kappa))


def masked_quantile_huber_loss(
    current: th.Tensor, target: th.Tensor, masks: th.Tensor | None = None, kappa: float = 1.0
) -> th.Tensor:
    """
    Bootstrapped ensemble critic loss (E18): each member ``n`` learns only from the transitions whose mask
    ``m_n`` is 1, normalised by its own number of active transitions, then averaged over members.

    With all masks equal to 1 and ``kappa = 1`` this equals ``sb3_contrib.common.utils.quantile_huber_loss``.

    :param current: shape (B, N, N_q)
    :param target: shape (B, N, N_q') or (B, 1, N_q')
    :param masks: bootstrap masks, shape (B, N), or ``None`` for all ones
    :param kappa: Huber threshold
    :return: scalar loss
    """
    per_sample = pairwise_quantile_huber(current, target, kappa)
    if masks is None:
        return per_sample.mean()
    masks = masks.to(per_sample.dtype)
    per_member = (per_sample * masks).sum(dim=0) / masks.sum(dim=0).clamp(min=1.0)
    return per_member.mean()
