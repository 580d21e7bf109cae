"""The faster paths of issue 22 give the numbers of the paths they replace (bit for bit), and are taken."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.utils import polyak_update as sb3_polyak_update

from sb3_usdc import USDC
from sb3_usdc.common.policies import QuantileEnsembleCritic
from sb3_usdc.common.uncertainty import UncertaintyEstimator
from sb3_usdc.dsac.dsac import polyak_update
from sb3_usdc.envs import ENV_ID, register_envs
from sb3_usdc.safety import HOCBFSafetyFilter, SafetyFilterCallback


@pytest.fixture(scope="module")
def model() -> USDC:
    register_envs()
    model = USDC("AttentionPolicy", gym.make(ENV_ID), n_critics=3, n_quantiles=8, learning_starts=0, seed=0, device="cpu")
    model.learn(40)
    return model


def _fresh(model: USDC) -> UncertaintyEstimator:
    return UncertaintyEstimator(model.policy, model.uncertainty_tracker, model.cvar_beta)


def _same(a, b) -> None:
    for name in ("cvar", "sigma_eu", "sigma_au", "sigma_ju", "ju_percentile"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))


def test_live_estimator_is_one_object(model):
    assert model.uncertainty_estimator() is model.uncertainty_estimator()
    assert model.uncertainty_estimator(copy=True) is not model.uncertainty_estimator()
    model.cvar_beta, beta = 0.5, model.cvar_beta
    try:
        assert model.uncertainty_estimator().cvar_beta == 0.5
    finally:
        model.cvar_beta = beta


def test_memo_gives_the_numbers_of_a_fresh_evaluation(model):
    model.observation_space.seed(1)
    estimator, obs = model.uncertainty_estimator(), model.observation_space.sample()
    actions = np.float32([[0.3, -0.2], [-1.0, 0.5]])
    for action in [actions[0], actions[1], actions[0]]:  # the third one is a memo hit
        _same(estimator.evaluate(obs, action[None]), _fresh(model).evaluate(obs, action[None]))
    batch = estimator.evaluate(obs, actions)  # K = 2: no memo, one batched pass
    # float32 kernels may round a batch of 2 and a batch of 1 differently (seen: 1e-7 on a CVaR of 0.012, AVX512)
    np.testing.assert_allclose(batch.cvar[1], _fresh(model).evaluate(obs, actions[1:]).cvar[0], rtol=1e-6, atol=1e-6)


def test_memo_is_forgotten_when_the_critic_changes(model):
    estimator, obs, action = model.uncertainty_estimator(), model.observation_space.sample(), np.float32([[0.1, 0.1]])
    before = estimator.evaluate(obs, action).cvar
    model.train(1, 32)  # a fused Adam step: no version counter moves
    after = estimator.evaluate(obs, action).cvar
    assert not np.array_equal(before, after)
    np.testing.assert_array_equal(after, _fresh(model).evaluate(obs, action).cvar)
    state = {key: value.clone() for key, value in model.policy.state_dict().items()}
    with th.no_grad():
        next(model.critic.parameters()).mul_(2.0)  # an in-place edit: its version counter moves
    np.testing.assert_array_equal(estimator.evaluate(obs, action).cvar, _fresh(model).evaluate(obs, action).cvar)
    model.policy.load_state_dict(state)
    np.testing.assert_array_equal(estimator.evaluate(obs, action).cvar, after)


def test_memo_is_not_pickled(model):
    import pickle

    estimator = model.uncertainty_estimator(copy=True)
    obs, action = model.observation_space.sample(), np.float32([[0.2, 0.0]])
    first = estimator.evaluate(obs, action)
    copy = pickle.loads(pickle.dumps(estimator))
    assert copy._memo is None
    _same(copy.evaluate(obs, action), first)


def test_one_extractor_pass_per_filtered_step(monkeypatch):
    register_envs()
    env = HOCBFSafetyFilter(gym.make(ENV_ID, config={"task": "left"}), mode="usdc")
    model = USDC("AttentionPolicy", env, n_critics=3, n_quantiles=8, learning_starts=1_000, seed=0, device="cpu")
    calls = {"features": 0, "heads": 0}
    features, heads = QuantileEnsembleCritic.predict_features, QuantileEnsembleCritic.predict_quantiles

    def count_features(self, *args, **kwargs):
        calls["features"] += 1
        return features(self, *args, **kwargs)

    def count_heads(self, *args, **kwargs):
        calls["heads"] += 1
        return heads(self, *args, **kwargs)

    monkeypatch.setattr(QuantileEnsembleCritic, "predict_features", count_features)
    monkeypatch.setattr(QuantileEnsembleCritic, "predict_quantiles", count_heads)
    model.learn(60, callback=SafetyFilterCallback())
    assert calls["features"] == 60  # one per control step: u_RL, the vote's u_CBF and _store_transition share it
    # the heads for u_RL at every step, for u_CBF where it differs (vote, soft stage); before: u_RL and the executed
    # action at every step, and u_CBF for every vote
    assert 60 <= calls["heads"] < 2 * 60


def test_actor_forward_matches_forward(model):
    data = model.replay_buffer.sample(16)
    actions = data.actions.clone().requires_grad_()
    reference = model.critic(data.observations, actions)
    (grad,) = th.autograd.grad(reference.sum(), actions, retain_graph=True)
    fast_actions = data.actions.clone().requires_grad_()
    fast = model.critic.actor_forward(data.observations, fast_actions)
    extractor = list(model.critic.features_extractor.parameters())
    *unused, fast_grad = th.autograd.grad(fast.sum(), [*extractor, fast_actions], allow_unused=True)
    assert th.equal(fast, reference) and th.equal(fast_grad, grad)
    assert all(g is None for g in unused)  # no graph of the extractor was recorded
    assert any(g is not None for g in th.autograd.grad(reference.sum(), extractor, allow_unused=True))


def test_polyak_update_is_sb3s():
    rng = th.Generator().manual_seed(0)
    params = [th.randn(5, 7, generator=rng), th.randn(3, generator=rng)]
    targets = [th.randn(5, 7, generator=rng), th.randn(3, generator=rng)]
    expected = [target.clone() for target in targets]
    sb3_polyak_update(params, expected, 0.005)
    polyak_update(params, targets, 0.005)
    assert all(th.equal(a, b) for a, b in zip(targets, expected, strict=True))
    polyak_update([], [], 1.0)  # no batch-norm statistics
    with pytest.raises(ValueError, match="parameters"):
        polyak_update(params, targets[:1], 0.5)
