"""Tests of the attention features extractor (paper IV-C, Fig. 3) on synthetic layout-sized observations."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3 import SAC

from sb3_usdc.common.attention import (
    IntersectionAttentionExtractor,
    MaskedMultiHeadAttention,
    cosine_positional_encoding,
    masked_softmax,
)
from sb3_usdc.envs.layout import ObservationLayout, flat_concat

SMALL = ObservationLayout(n_vehicles=4, n_waypoints=3)


def box(layout: ObservationLayout) -> gym.spaces.Box:
    return gym.spaces.Box(-np.inf, np.inf, shape=(layout.size,), dtype=np.float32)


def random_blocks(layout: ObservationLayout, batch: int, rng: np.random.Generator, p_present: float = 0.5) -> dict:
    """Blocks as :meth:`ObservationLayout.split` returns them, absent vehicle slots all zeros."""
    vehicles = rng.normal(size=(batch, layout.n_vehicles, 6))
    vehicles[..., 0] = rng.random((batch, layout.n_vehicles)) < p_present
    vehicles[..., 0][:, 0] = 1.0  # at least one vehicle present per sample
    vehicles *= vehicles[..., :1]
    ego = rng.normal(size=(batch, 10))
    ego[:, 0] = 1.0
    return {
        "ego": ego,
        "vehicles": vehicles,
        "waypoints": rng.normal(size=(batch, layout.n_waypoints, 2)),
        "task": np.eye(3)[rng.integers(3, size=batch)],
        "control": rng.uniform(-1, 1, size=(batch, 2)),
    }


def flatten(blocks: dict) -> th.Tensor:
    batch = blocks["ego"].shape[0]
    return th.as_tensor(np.stack([flat_concat({k: v[i] for k, v in blocks.items()}) for i in range(batch)]))


@pytest.fixture
def extractor() -> IntersectionAttentionExtractor:
    th.manual_seed(0)
    return IntersectionAttentionExtractor(box(SMALL), layout=SMALL, embed_dim=16, n_heads=4, features_dim=24).eval()


def test_default_layout_is_inferred_and_shapes():
    layout = ObservationLayout()
    net = IntersectionAttentionExtractor(box(layout))
    assert net.layout == layout
    obs = flatten(random_blocks(layout, 5, np.random.default_rng(0)))
    assert net(obs).shape == (5, net.features_dim) == (5, 128)
    # A mapping of layout fields (for hyperparameter files) works too.
    assert IntersectionAttentionExtractor(box(SMALL), layout={"n_vehicles": 4, "n_waypoints": 3}).layout == SMALL


def test_layer_norm_output_layer():
    """``layer_norm`` normalises the output layer before its ReLU: zero-mean pre-activations, non-negative features."""
    th.manual_seed(0)
    net = IntersectionAttentionExtractor(box(SMALL), layout=SMALL, embed_dim=16, n_heads=4, features_dim=24, layer_norm=True)
    assert [type(layer).__name__ for layer in net.head] == ["Linear", "LayerNorm", "ReLU"]
    obs = flatten(random_blocks(SMALL, 6, np.random.default_rng(1)))
    pre_activation = net.head[1](net.head[0](th.randn(6, 64)))
    assert th.allclose(pre_activation.mean(1), th.zeros(6), atol=1e-5)
    assert net(obs).shape == (6, 24) and (net(obs) >= 0).all()


def test_positional_encoding_distinguishes_waypoints():
    pe = cosine_positional_encoding(10, 16)
    assert pe.shape == (10, 16)
    assert th.allclose(pe[0], th.tensor([0.0, 1.0] * 8))
    assert th.cdist(pe, pe).add(th.eye(10)).min() > 0.1  # all positions distinct


def test_vehicle_slot_permutation_invariance(extractor):
    rng = np.random.default_rng(1)
    blocks = random_blocks(SMALL, 32, rng)
    permuted = dict(blocks, vehicles=np.stack([v[rng.permutation(SMALL.n_vehicles)] for v in blocks["vehicles"]]))
    with th.no_grad():
        assert th.allclose(extractor(flatten(blocks)), extractor(flatten(permuted)), atol=1e-5, rtol=0)


def test_absent_vehicles_have_no_influence(extractor):
    rng = np.random.default_rng(2)
    blocks = random_blocks(SMALL, 32, rng)
    absent = blocks["vehicles"][..., 0] == 0
    assert absent.any()
    noisy = blocks["vehicles"].copy()
    noisy[absent, 1:] = rng.normal(scale=100.0, size=(absent.sum(), 5))
    noisy[absent, 0] = rng.uniform(-3.0, 0.5, size=absent.sum())  # any flag <= 0.5 means absent
    noisy[np.nonzero(absent)[0][:2], np.nonzero(absent)[1][:2], 2:4] = [[np.nan, np.inf], [-np.inf, np.nan]]
    with th.no_grad():
        reference = extractor(flatten(blocks))
        assert th.equal(reference, extractor(flatten(dict(blocks, vehicles=noisy))))
        # ... while present vehicles do matter (the test above is not vacuous).
        moved = blocks["vehicles"].copy()
        moved[:, 0, 1:] += 1.0
        assert not th.allclose(reference, extractor(flatten(dict(blocks, vehicles=moved))))


def test_absent_slots_act_as_if_removed(extractor):
    """Features with absent slots equal those of a layout without those slots (same weights): masking, not zeroing."""
    fewer = ObservationLayout(n_vehicles=2, n_waypoints=SMALL.n_waypoints)
    small_net = IntersectionAttentionExtractor(box(fewer), layout=fewer, embed_dim=16, n_heads=4, features_dim=24).eval()
    small_net.load_state_dict(extractor.state_dict())
    rng = np.random.default_rng(5)
    blocks = random_blocks(fewer, 16, rng, p_present=0.7)
    blocks["vehicles"][::4] = 0.0  # some samples with no vehicle at all
    padded = np.zeros((16, SMALL.n_vehicles, 6))
    padded[:, [1, 3]] = blocks["vehicles"]  # present slots spread among absent ones
    with th.no_grad():
        expected = small_net(flatten(blocks))
        assert th.allclose(extractor(flatten(dict(blocks, vehicles=padded))), expected, atol=1e-6, rtol=0)


def test_all_vehicles_absent_is_finite(extractor):
    rng = np.random.default_rng(3)
    blocks = random_blocks(SMALL, 8, rng)
    blocks["vehicles"][:] = 0.0
    obs = flatten(blocks)
    features = extractor.train()(obs)
    assert th.isfinite(features).all()
    features.sum().backward()
    assert all(th.isfinite(p.grad).all() for p in extractor.parameters() if p.grad is not None)
    noisy = blocks["vehicles"] + rng.normal(size=blocks["vehicles"].shape) * (np.arange(6) > 0)
    with th.no_grad():
        assert th.equal(features.detach(), extractor(flatten(dict(blocks, vehicles=noisy))))


def test_masked_softmax_is_the_softmax_over_valid_entries():
    th.manual_seed(0)
    scores = th.randn(64, 4, 3, 11) * 30.0  # large spread: exponents below the clamp occur
    mask = th.rand(64, 1, 1, 11) < 0.5
    mask[..., 0] = True
    expected = scores.masked_fill(~mask, float("-inf")).softmax(dim=-1)
    weights = masked_softmax(scores, mask)
    assert th.allclose(weights, expected, atol=1e-6, rtol=0)
    assert th.equal(weights[~mask.expand_as(weights)], th.zeros(int((~mask.expand_as(weights)).sum())))
    # masked scores of any size, inf included, change nothing
    assert th.equal(masked_softmax(scores.masked_fill(~mask, float("inf")), mask), weights)
    # the softmax's gradient (masked entries get none)
    scores = (scores / 10.0).double().requires_grad_()
    grad_output = th.randn_like(scores)
    (grad,) = th.autograd.grad(masked_softmax(scores, mask), scores, grad_output)
    (expected,) = th.autograd.grad(scores.masked_fill(~mask, float("-inf")).softmax(dim=-1), scores, grad_output)
    assert th.allclose(grad, expected, atol=1e-12, rtol=0)


def test_single_query_attention_folds_the_projections():
    """The ego-attention (one query) computes the same function as the projected multi-query path."""
    th.manual_seed(0)
    attention = MaskedMultiHeadAttention(16, 4)
    tokens = th.randn(32, 5, 16, requires_grad=True)
    mask = th.rand(32, 5) < 0.5
    mask[:, 0] = True
    queries = tokens[:, :1]
    folded = attention(queries, tokens, mask)
    q = (attention.query(queries) / 2.0).view(32, 1, 4, 4)  # head_dim 4
    projected = attention.out(attention._attend(q, tokens, mask).reshape(32, 1, 16))
    assert th.allclose(folded, projected, atol=1e-6, rtol=0)
    grads = th.autograd.grad(folded.sum(), [tokens, *attention.parameters()])
    expected = th.autograd.grad(projected.sum(), [tokens, *attention.parameters()])
    assert all(th.allclose(g, e, atol=1e-5, rtol=0) for g, e in zip(grads, expected, strict=True))


@pytest.mark.parametrize(
    ("space", "kwargs", "match"),
    [
        (gym.spaces.Discrete(5), {}, "flat"),
        (gym.spaces.Box(-1, 1, shape=(SMALL.size, 1)), {}, "flat"),
        (gym.spaces.Dict({"obs": box(SMALL)}), {}, "flat"),
        (gym.spaces.Box(-1, 1, shape=(ObservationLayout().size + 1,)), {}, "does not fit"),
        (box(ObservationLayout()), {"layout": SMALL}, "does not fit"),
        (box(SMALL), {"layout": SMALL, "embed_dim": 10, "n_heads": 4}, "divisible"),
    ],
)
def test_bad_spaces_raise(space, kwargs, match):
    with pytest.raises(ValueError, match=match):
        IntersectionAttentionExtractor(space, **kwargs)


class TinyIntersectionEnv(gym.Env):
    """Random layout-sized observations; the reward asks for an action that depends on the task and vehicles."""

    def __init__(self, layout: ObservationLayout = SMALL) -> None:
        self.layout = layout
        self.observation_space = box(layout)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self._obs = np.zeros(layout.size, dtype=np.float32)
        self._t = 0

    def _draw(self) -> np.ndarray:
        self._obs = flatten(random_blocks(self.layout, 1, self.np_random))[0].numpy()
        return self._obs

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._t = 0
        return self._draw(), {}

    def step(self, action):
        blocks = self.layout.split(self._obs)
        target = np.array([blocks["task"].argmax() - 1.0, np.tanh(blocks["vehicles"][:, 1].sum())])
        reward = -float(np.square(action - target).sum())
        self._t += 1
        return self._draw(), reward, False, self._t >= 10, {}


def test_sac_learns_and_save_load_round_trips(tmp_path):
    policy_kwargs = dict(
        features_extractor_class=IntersectionAttentionExtractor,
        features_extractor_kwargs=dict(layout=SMALL, embed_dim=16, n_heads=2, features_dim=32),
        net_arch=[32],
    )
    model = SAC("MlpPolicy", TinyIntersectionEnv(), policy_kwargs=policy_kwargs, learning_starts=20, batch_size=16, seed=0)
    before = [p.detach().clone() for p in model.actor.features_extractor.parameters()]
    model.learn(60)
    after = list(model.actor.features_extractor.parameters())
    assert any(not th.equal(b, a) for b, a in zip(before, after, strict=True))
    assert isinstance(model.critic.features_extractor, IntersectionAttentionExtractor)

    model.save(tmp_path / "sac_attention")
    loaded = SAC.load(tmp_path / "sac_attention")
    assert loaded.actor.features_extractor.layout == SMALL
    obs = flatten(random_blocks(SMALL, 16, np.random.default_rng(4))).numpy()
    np.testing.assert_array_equal(model.predict(obs, deterministic=True)[0], loaded.predict(obs, deterministic=True)[0])
