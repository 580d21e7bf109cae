"""
Fast paths of the ensemble critic: the chunked fused quantile-Huber loss of the update against the plain formula, and
the inference path (``predict_quantiles``) against the module forward.
"""

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from sb3_contrib.common.utils import quantile_huber_loss
from torch import nn

from sb3_usdc.common import quantiles
from sb3_usdc.common.ensemble import EnsembleLayerNorm, create_ensemble_mlp
from sb3_usdc.common.policies import (
    AttentionQuantileEnsemblePolicy,
    MultiInputQuantileEnsemblePolicy,
    QuantileEnsemblePolicy,
)
from sb3_usdc.common.quantiles import masked_quantile_huber_loss, pairwise_quantile_huber, quantile_midpoints
from sb3_usdc.envs.layout import ObservationLayout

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


ACTIONS = spaces.Box(-1, 1, (2,), np.float32)
DICT_OBS = spaces.Dict({"state": spaces.Box(-1, 1, (3,), np.float32), "goal": spaces.Box(-1, 1, (2,), np.float32)})
FLAT_OBS = spaces.Box(-np.inf, np.inf, (ObservationLayout().size,), np.float32)


@pytest.mark.parametrize(
    "policy_class, observation_space, kwargs, direct_features",
    [
        (QuantileEnsemblePolicy, spaces.Box(-1, 1, (3, 2), np.float32), dict(prior_scale=1.0), True),
        (QuantileEnsemblePolicy, spaces.Box(-1, 1, (5,), np.float32), dict(prior_scale=0.0), True),
        (QuantileEnsemblePolicy, spaces.Box(-1, 1, (5,), np.float32), dict(prior_scale=0.5, activation_fn=nn.Tanh), True),
        (QuantileEnsemblePolicy, spaces.Box(0, 255, (8, 8, 1), np.uint8), dict(prior_scale=1.0), False),
        (MultiInputQuantileEnsemblePolicy, DICT_OBS, dict(prior_scale=1.0), False),
        (MultiInputQuantileEnsemblePolicy, DICT_OBS, dict(prior_scale=0.0), False),
        (AttentionQuantileEnsemblePolicy, FLAT_OBS, dict(prior_scale=1.0), False),
        (QuantileEnsemblePolicy, spaces.Box(-1, 1, (5,), np.float32), dict(prior_scale=1.0, critic_layer_norm=True), True),
    ],
)
def test_predict_quantiles_matches_the_module_forward(policy_class, observation_space, kwargs, direct_features):
    """
    The inference path against ``forward``, before and after the parameters and the prior's buffers change in place (as
    in an optimiser step) and by ``load_state_dict``: it follows the live tensors. Only a FlattenExtractor on a non-image Box
    has its features computed directly; the other extractors run as modules (their forward hook fires).
    """
    th.manual_seed(0)
    policy = policy_class(observation_space, ACTIONS, lambda _: 1e-3, net_arch=[16, 16], n_critics=3, n_quantiles=8, **kwargs)
    critic = policy.critic
    extractor_calls = []
    critic.features_extractor.register_forward_hook(lambda *_: extractor_calls.append(1))
    for batch_size in (1, 4):
        observations = [observation_space.sample() for _ in range(batch_size)]
        if isinstance(observation_space, spaces.Dict):
            obs = {key: th.as_tensor(np.stack([o[key] for o in observations])) for key in observation_space.spaces}
        else:
            obs = th.as_tensor(np.stack(observations))
        actions = th.rand(batch_size, 2) * 2 - 1
        for change in ("none", "in place", "load_state_dict"):
            if change == "in place":
                with th.no_grad():
                    for tensor in [*critic.parameters(), *critic.buffers()]:
                        if tensor.is_floating_point():
                            tensor.add_(0.1 * th.randn_like(tensor))
            elif change == "load_state_dict":
                critic.load_state_dict(policy.critic_target.state_dict())
            with th.no_grad():
                expected = critic(obs, actions)
            extractor_calls.clear()
            result = critic.predict_quantiles(obs, actions)
            assert len(extractor_calls) == (0 if direct_features else 1)
            assert result.shape == (batch_size, 3, 8) and result.is_inference()
            assert th.allclose(result, expected, rtol=1e-5, atol=1e-6)


def test_ensemble_layer_norm_is_one_layer_norm_per_member():
    """Each member's slice equals ``nn.LayerNorm`` with that member's scale and shift."""
    th.manual_seed(0)
    norm = EnsembleLayerNorm(3, 6)
    with th.no_grad():
        norm.weight.normal_()
        norm.bias.normal_()
    x = 5 * th.randn(3, 4, 6) + 2
    out = norm(x)
    for member in range(3):
        reference = nn.LayerNorm(6)
        reference.load_state_dict({"weight": norm.weight[member, 0], "bias": norm.bias[member, 0]})
        assert th.allclose(out[member], reference(x[member]), atol=1e-6)


def test_critic_layer_norm_layout_and_save_load(tmp_path):
    """``critic_layer_norm`` puts a norm before every hidden activation of the trainable members only, and survives
    ``save`` / ``load``; the fixed priors cannot carry one."""
    th.manual_seed(0)
    policy = QuantileEnsemblePolicy(
        spaces.Box(-1, 1, (5,), np.float32),
        ACTIONS,
        lambda _: 1e-3,
        net_arch=[16, 8],
        n_critics=3,
        n_quantiles=4,
        prior_scale=1.0,
        critic_layer_norm=True,
    )
    layers = [type(layer).__name__ for layer in policy.critic.quantile_net]
    assert layers == ["EnsembleLinear", "EnsembleLayerNorm", "ReLU"] * 2 + ["EnsembleLinear"]
    assert not any(isinstance(layer, EnsembleLayerNorm) for layer in policy.critic.prior_net)
    policy.save(tmp_path / "policy.pt")
    loaded = QuantileEnsemblePolicy.load(tmp_path / "policy.pt")
    obs, actions = th.rand(4, 5), th.rand(4, 2)
    assert loaded.critic_layer_norm and th.equal(loaded.critic(obs, actions), policy.critic(obs, actions))
    with pytest.raises(ValueError, match="layer_norm needs trainable"):
        create_ensemble_mlp(2, 3, 1, [4], trainable=False, layer_norm=True)
