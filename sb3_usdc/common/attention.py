"""Attention features extractor for the intersection observation (paper IV-C, Fig. 3).

The paper (IV-C) feeds the states of the surrounding vehicles (SVs), the ego vehicle (EV), the reference waypoints
and the control signal into their own encoding layers, applies a cosine positional encoding with learnable
per-waypoint weights to the waypoints, and reuses the 2-hop attention of the authors' earlier work
(``prior-work-network.png``): FC embeddings of EV and SV states, multi-head *self*-attention over all vehicles
(hop 1), then a multi-head *ego*-attention in which the EV slice queries the hop-1 outputs (hop 2), each followed by
"Concat & Linear" and a residual connection.

:class:`IntersectionAttentionExtractor` implements that as a Stable-Baselines3 features extractor reading the flat
observation through :class:`~sb3_usdc.envs.layout.ObservationLayout`. Vehicle slots are encoded with shared weights
and only ever combined by masked attention, so the features are invariant to the order of the slots, and slots whose
presence flag is 0 have exactly no influence (their inputs are zeroed and they are masked out as attention keys).
The ego token is always a valid key, so no softmax row is ever fully masked, even when no vehicle is observed.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import gymnasium as gym
import torch as th
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn

from sb3_usdc.envs.layout import (
    CONTROL_FEATURES,
    EGO_FEATURES,
    TASKS,
    VEHICLE_FEATURES,
    WAYPOINT_FEATURES,
    ObservationLayout,
)


def _mlp(in_dim: int, out_dim: int) -> nn.Sequential:
    """Two-layer FC embedding ``Linear -> ReLU -> Linear -> ReLU`` (the "FC Embedding Layers" of Fig. 3)."""
    return nn.Sequential(nn.Linear(in_dim, out_dim), nn.ReLU(), nn.Linear(out_dim, out_dim), nn.ReLU())


def cosine_positional_encoding(n_positions: int, dim: int) -> th.Tensor:
    """
    Fixed sinusoidal positional encoding (Vaswani et al.), the "cosine position encoding" of the waypoints (IV-C).

    ``pe[k, 2i] = sin(k * w_i)`` and ``pe[k, 2i + 1] = cos(k * w_i)`` with ``w_i = 10000 ** (-2i / dim)``.

    :param n_positions: number of positions (waypoint indices ``0 .. n_positions - 1``)
    :param dim: encoding size
    :return: tensor of shape (n_positions, dim)
    """
    position = th.arange(n_positions, dtype=th.float32)[:, None]
    frequency = th.exp(th.arange(0, dim, 2, dtype=th.float32) * (-math.log(10000.0) / dim))
    angle = position * frequency
    return th.stack([th.sin(angle), th.cos(angle)], dim=-1).reshape(n_positions, -1)[:, :dim]


# Exponents below this are clamped in :func:`masked_softmax`: exp(-80) ~ 2e-35 is still a normal float32, and the
# weights it stands for are below that, so the result is the softmax to float rounding without ever computing exp(-inf)
# or a subnormal (both take a slow path on CPU).
_MIN_EXPONENT = -80.0


class _MaskedSoftmax(th.autograd.Function):
    """
    Forward and backward of :func:`masked_softmax` in a few in-place passes: the backward pass is the softmax's own,
    ``w * (g - sum(g * w))``, from the saved weights (autograd of the composite form takes twice as long).
    """

    @staticmethod
    def forward(ctx, scores: th.Tensor, mask: th.Tensor) -> th.Tensor:  # type: ignore[override]
        # the max over the valid entries: the shift cancels out of the softmax
        shift = scores.masked_fill(~mask, float("-inf")).amax(dim=-1, keepdim=True)
        weights = (scores - shift).clamp_(_MIN_EXPONENT, 0.0).exp_().mul_(mask)
        weights = weights.div_(weights.sum(dim=-1, keepdim=True))
        ctx.save_for_backward(weights)
        return weights

    @staticmethod
    def backward(ctx, grad_output: th.Tensor):  # type: ignore[override]
        (weights,) = ctx.saved_tensors
        grad = grad_output * weights
        return grad.sub_(weights * grad.sum(dim=-1, keepdim=True)), None


def masked_softmax(scores: th.Tensor, mask: th.Tensor) -> th.Tensor:
    """
    Softmax over the last dimension, restricted to the entries where ``mask`` is True (the others get exactly 0).

    Computed as ``exp(s - max) * mask / sum``, with the max taken over the valid entries and the exponent clamped to
    ``[-80, 0]``: this avoids ``exp(-inf)`` and subnormal results (slow on CPU), and ``torch.softmax`` over a last
    dimension as short as the attention's number of tokens (several times slower than these element-wise passes on
    CPU, see ``benchmarks/RESULTS.md``). Every row needs at least one valid entry.

    :param scores: shape (..., n)
    :param mask: bool, broadcastable to ``scores``, True where the entry takes part
    :return: weights, shape (..., n), summing to 1 over the valid entries of each row
    """
    return _MaskedSoftmax.apply(scores, mask)


class MaskedMultiHeadAttention(nn.Module):
    """
    Multi-head scaled dot-product attention with a key mask, followed by "Concat & Linear" (Fig. 3).

    Masked keys get a weight of exactly 0, so their values have no influence. The caller must leave at least one
    valid key per row (the extractor always keeps the ego token), otherwise the softmax is undefined.

    A single query (the ego-attention of hop 2) is computed with the key and value projections folded into the
    query side: ``q_h . (W_k t_j + b_k) = (W_k^T q_h) . t_j + const`` (the constant cancels in the softmax) and
    ``sum_j a_j (W_v t_j + b_v) = W_v (sum_j a_j t_j) + b_v``. The same function and parameters, without projecting
    every token (several times fewer operations for one query over ``1 + N_SV`` tokens).

    :param embed_dim: token size (must be divisible by ``n_heads``)
    :param n_heads: number of attention heads ``h``
    """

    def __init__(self, embed_dim: int, n_heads: int) -> None:
        super().__init__()
        if embed_dim % n_heads:
            raise ValueError(f"embed_dim ({embed_dim}) must be divisible by n_heads ({n_heads})")
        self.n_heads = n_heads
        self.head_dim = embed_dim // n_heads
        self.query = nn.Linear(embed_dim, embed_dim)
        self.key_value = nn.Linear(embed_dim, 2 * embed_dim)
        self.out = nn.Linear(embed_dim, embed_dim)

    def forward(self, queries: th.Tensor, tokens: th.Tensor, key_mask: th.Tensor) -> th.Tensor:
        """
        :param queries: shape (batch, n_queries, embed_dim)
        :param tokens: keys and values, shape (batch, n_tokens, embed_dim)
        :param key_mask: bool, shape (batch, n_tokens), True where the token may be attended to
        :return: shape (batch, n_queries, embed_dim)
        """
        batch, n_queries, embed_dim = queries.shape
        q = (self.query(queries) / math.sqrt(self.head_dim)).view(batch, n_queries, self.n_heads, self.head_dim)
        heads = self._attend_one(q[:, 0], tokens, key_mask) if n_queries == 1 else self._attend(q, tokens, key_mask)
        return self.out(heads.reshape(batch, n_queries, embed_dim))

    def _attend(self, q: th.Tensor, tokens: th.Tensor, key_mask: th.Tensor) -> th.Tensor:
        """
        :param q: scaled queries, shape (batch, n_queries, n_heads, head_dim)
        :return: the heads, shape (batch, n_queries, n_heads, head_dim)
        """
        batch, n_tokens, _ = tokens.shape
        k, v = self.key_value(tokens).view(batch, n_tokens, 2, self.n_heads, self.head_dim).permute(2, 0, 3, 1, 4).unbind(0)
        weights = masked_softmax(q.transpose(1, 2) @ k.transpose(-2, -1), key_mask[:, None, None, :])
        return (weights @ v).transpose(1, 2)  # (batch, heads, n_queries, head_dim) -> (batch, n_queries, heads, head_dim)

    def _attend_one(self, q: th.Tensor, tokens: th.Tensor, key_mask: th.Tensor) -> th.Tensor:
        """
        One query with the projections folded (see the class docstring).

        :param q: scaled query, shape (batch, n_heads, head_dim)
        :return: the heads, shape (batch, n_heads, head_dim)
        """
        embed_dim = tokens.shape[-1]
        key_weight, value_weight = self.key_value.weight.view(2, self.n_heads, self.head_dim, embed_dim)
        value_bias = self.key_value.bias.view(2, self.n_heads, self.head_dim)[1]
        query_keys = th.einsum("bhd,hde->bhe", q, key_weight)  # W_k^T q per head
        weights = masked_softmax(query_keys @ tokens.transpose(1, 2), key_mask[:, None, :])  # (batch, heads, n_tokens)
        return th.einsum("bhe,hde->bhd", weights @ tokens, value_weight) + value_bias


class WaypointEncoder(nn.Module):
    """
    Waypoint branch (IV-C): per-waypoint FC encoding with a cosine positional encoding and learnable
    per-waypoint importance weights.

    The positional encoding is added after the first linear layer and *before* a non-linearity, so that it changes
    how each waypoint is processed (added after the last layer, the weighted sum would reduce it to a constant bias).
    The weights are a softmax over learnable logits (initialised uniform), so the output stays on the scale of one
    waypoint's encoding whatever ``n_waypoints`` is.

    :param n_waypoints: number of waypoints ``N_wp``
    :param embed_dim: output size
    """

    def __init__(self, n_waypoints: int, embed_dim: int) -> None:
        super().__init__()
        self.embed = nn.Linear(len(WAYPOINT_FEATURES), embed_dim)
        self.mlp = nn.Sequential(nn.ReLU(), nn.Linear(embed_dim, embed_dim), nn.ReLU())
        self.register_buffer("positional_encoding", cosine_positional_encoding(n_waypoints, embed_dim), persistent=False)
        self.weight_logits = nn.Parameter(th.zeros(n_waypoints))

    def forward(self, waypoints: th.Tensor) -> th.Tensor:
        """
        :param waypoints: shape (batch, n_waypoints, 2)
        :return: shape (batch, embed_dim)
        """
        encoded = self.mlp(self.embed(waypoints) + self.positional_encoding)
        weights = self.weight_logits.softmax(dim=0)
        return th.einsum("w,bwe->be", weights, encoded)


class IntersectionAttentionExtractor(BaseFeaturesExtractor):
    """
    Features extractor of the USDC networks (paper IV-C, Fig. 3) for the flat intersection observation.

    * EV state (10) and each SV state (6) go through their own FC embedding (shared across SV slots);
    * hop 1: multi-head self-attention over the tokens ``[EV; SV_1 .. SV_N]`` (absent SVs masked as keys),
      "Concat & Linear", residual;
    * hop 2: the EV slice of the hop-1 output queries all hop-1 tokens (multi-head ego-attention, absent SVs
      masked), "Concat & Linear", residual with the EV slice;
    * waypoints: :class:`WaypointEncoder` (cosine positional encoding, learnable per-waypoint weights);
    * task one-hot (3) and previous control ``[a_lon, delta_f]`` (2): one FC layer each;
    * the four ``embed_dim`` vectors are concatenated and mapped to ``features_dim`` by ``Linear -> ReLU``
      (``Linear -> LayerNorm -> ReLU`` with ``layer_norm``).

    An SV slot is present where its presence flag (column 0) is above 0.5, so the flag must reach the network
    unnormalised (do not wrap the environment in ``VecNormalize(norm_obs=True)``).

    :param observation_space: flat ``Box`` of size ``layout.size``
    :param layout: observation layout; ``None`` infers it with :meth:`ObservationLayout.from_size` (10 waypoints).
        A mapping of ``ObservationLayout`` fields (e.g. ``{"n_vehicles": 10, "n_waypoints": 20}``) is accepted too,
        for hyperparameter files.
    :param embed_dim: size of every embedding and attention token
    :param n_heads: attention heads of both hops (must divide ``embed_dim``)
    :param features_dim: size of the output features
    :param layer_norm: normalise the output layer before its activation (not in the paper: with it a critic fits the
        expert's returns 2.6x more closely after 3,000 supervised steps, 3.8x with ``critic_layer_norm`` too;
        ``benchmarks/critic_fit.py``, ``docs/results/levers/README.md``)
    """

    def __init__(
        self,
        observation_space: gym.Space,
        layout: ObservationLayout | Mapping[str, int] | None = None,
        embed_dim: int = 64,
        n_heads: int = 4,
        features_dim: int = 128,
        layer_norm: bool = False,
    ) -> None:
        if not isinstance(observation_space, gym.spaces.Box) or len(observation_space.shape) != 1:
            raise ValueError(f"IntersectionAttentionExtractor needs a flat (1-D) Box space, not {observation_space}")
        size = observation_space.shape[0]
        if layout is None:
            layout = ObservationLayout.from_size(size)
        elif isinstance(layout, Mapping):
            layout = ObservationLayout(**layout)
        if layout.size != size:
            raise ValueError(f"an observation space of size {size} does not fit {layout} (size {layout.size})")
        super().__init__(observation_space, features_dim)
        self.layout = layout
        self.ego_encoder = _mlp(len(EGO_FEATURES), embed_dim)
        self.vehicle_encoder = _mlp(len(VEHICLE_FEATURES), embed_dim)
        self.self_attention = MaskedMultiHeadAttention(embed_dim, n_heads)
        self.ego_attention = MaskedMultiHeadAttention(embed_dim, n_heads)
        self.waypoint_encoder = WaypointEncoder(layout.n_waypoints, embed_dim)
        self.task_encoder = nn.Sequential(nn.Linear(len(TASKS), embed_dim), nn.ReLU())
        self.control_encoder = nn.Sequential(nn.Linear(len(CONTROL_FEATURES), embed_dim), nn.ReLU())
        norm: list[nn.Module] = [nn.LayerNorm(features_dim)] if layer_norm else []
        self.head = nn.Sequential(nn.Linear(4 * embed_dim, features_dim), *norm, nn.ReLU())

    def forward(self, observations: th.Tensor) -> th.Tensor:
        """
        :param observations: flat observations, shape (batch, layout.size)
        :return: features, shape (batch, features_dim)
        """
        blocks = self.layout.split(observations)
        vehicles = blocks["vehicles"]
        present = vehicles[..., 0] > 0.5  # (batch, n_vehicles)
        # Absent slots are zeroed before encoding and masked as keys below: they cannot influence anything.
        vehicles = th.where(present[..., None], vehicles, th.zeros_like(vehicles))
        ego = self.ego_encoder(blocks["ego"])[:, None]  # (batch, 1, embed_dim)
        tokens = th.cat([ego, self.vehicle_encoder(vehicles)], dim=1)  # (batch, 1 + n_vehicles, embed_dim)
        # The ego key is always valid, so no attention row is fully masked (no NaN when all SVs are absent).
        key_mask = th.cat([th.ones_like(present[:, :1]), present], dim=1)
        # Hop 1 (Fig. 3): multi-head self-attention, Concat & Linear, residual.
        tokens = tokens + self.self_attention(tokens, tokens, key_mask)
        # Hop 2 (Fig. 3): slice the ego token, multi-head ego-attention over all tokens, residual with the slice.
        ego = tokens[:, :1]
        ego = (ego + self.ego_attention(ego, tokens, key_mask))[:, 0]
        features = th.cat(
            [
                ego,
                self.waypoint_encoder(blocks["waypoints"]),
                self.task_encoder(blocks["task"]),
                self.control_encoder(blocks["control"]),
            ],
            dim=1,
        )
        return self.head(features)
