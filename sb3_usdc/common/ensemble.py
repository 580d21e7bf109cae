"""Batched ensemble layers: N independent MLPs evaluated in one pass (weights shaped (N, in, out))."""

from __future__ import annotations

import math

import torch as th
from torch import nn


class EnsembleLinear(nn.Module):
    """
    ``N`` independent linear layers applied to a batch shaped (N, B, in_features) with one ``baddbmm``.

    Each member is initialised like ``nn.Linear`` (independently). With ``trainable=False`` the weights
    are registered as buffers: they are never optimised, but are saved, loaded and copied with the
    ``state_dict`` (this is how the fixed prior networks of E16 are stored).

    :param n_members: ensemble size ``N``
    :param in_features: input size
    :param out_features: output size
    :param trainable: register weights as parameters (``True``) or as fixed buffers (``False``)
    """

    def __init__(self, n_members: int, in_features: int, out_features: int, trainable: bool = True):
        super().__init__()
        self.n_members, self.in_features, self.out_features = n_members, in_features, out_features
        bound = 1.0 / math.sqrt(in_features)
        # nn.Linear's default init: kaiming_uniform(a=sqrt(5)) on the weight = U(-1/sqrt(in), 1/sqrt(in)), same for bias
        weight = th.empty(n_members, in_features, out_features).uniform_(-bound, bound)
        bias = th.empty(n_members, 1, out_features).uniform_(-bound, bound)
        if trainable:
            self.weight = nn.Parameter(weight)
            self.bias = nn.Parameter(bias)
        else:
            self.register_buffer("weight", weight)
            self.register_buffer("bias", bias)

    def forward(self, x: th.Tensor) -> th.Tensor:
        """:param x: shape (N, B, in_features) :return: shape (N, B, out_features)"""
        return th.baddbmm(self.bias, x, self.weight)

    def extra_repr(self) -> str:
        return f"n_members={self.n_members}, in_features={self.in_features}, out_features={self.out_features}"


class EnsembleLayerNorm(nn.Module):
    """
    Layer normalisation over the last dimension of (N, B, width), with a learnt scale and shift per member (an
    ``nn.LayerNorm`` per member, in one pass).

    :param n_members: ensemble size ``N``
    :param width: size of the normalised dimension
    :param eps: added to the variance
    """

    def __init__(self, n_members: int, width: int, eps: float = 1e-5):
        super().__init__()
        self.n_members, self.width, self.eps = n_members, width, eps
        self.weight = nn.Parameter(th.ones(n_members, 1, width))
        self.bias = nn.Parameter(th.zeros(n_members, 1, width))

    def forward(self, x: th.Tensor) -> th.Tensor:
        """:param x: shape (N, B, width) :return: the same shape"""
        return th.addcmul(self.bias, nn.functional.layer_norm(x, (self.width,), eps=self.eps), self.weight)

    def extra_repr(self) -> str:
        return f"n_members={self.n_members}, width={self.width}, eps={self.eps}"


def create_ensemble_mlp(
    n_members: int,
    input_dim: int,
    output_dim: int,
    net_arch: list[int],
    activation_fn: type[nn.Module] = nn.ReLU,
    trainable: bool = True,
    layer_norm: bool = False,
) -> nn.Sequential:
    """
    An ensemble of ``n_members`` MLPs (SB3's ``create_mlp`` layout) mapping (N, B, input_dim) to (N, B, output_dim).

    :param n_members: ensemble size
    :param input_dim: input size
    :param output_dim: output size
    :param net_arch: hidden layer sizes
    :param activation_fn: activation after every hidden layer
    :param trainable: whether the weights are parameters or fixed buffers
    :param layer_norm: put an :class:`EnsembleLayerNorm` between every hidden linear layer and its activation (the
        critics of RLPD / DroQ); needs ``trainable``
    """
    if layer_norm and not trainable:
        raise ValueError("layer_norm needs trainable=True (its scale and shift are parameters)")
    layers: list[nn.Module] = []
    last = input_dim
    for width in net_arch:
        layers.append(EnsembleLinear(n_members, last, width, trainable))
        if layer_norm:
            layers.append(EnsembleLayerNorm(n_members, width))
        layers.append(activation_fn())
        last = width
    layers.append(EnsembleLinear(n_members, last, output_dim, trainable))
    return nn.Sequential(*layers)


def sequential_forward(net: nn.Sequential, x: th.Tensor) -> th.Tensor:
    """
    ``net(x)`` with each layer's ``forward`` called directly: the same operations on the live parameters and buffers,
    hence the same result, without ``nn.Module.__call__`` (no hooks run). For small inference batches, where that
    dispatch is a large part of the time (one ensemble MLP of :func:`create_ensemble_mlp` has five modules).

    :param net: a sequence of modules
    :param x: input of the first module
    :return: output of the last module
    """
    for layer in net:
        x = layer.forward(x)
    return x
