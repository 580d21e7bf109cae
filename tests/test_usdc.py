"""USDC / DSAC algorithms: construction checks, critic ensemble with fixed priors, bootstrap masks, learning smoke
tests, uncertainty, save/load."""

import subprocess
import sys
import textwrap
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_usdc import DSAC, USDC
from sb3_usdc.common.buffers import BootstrapReplayBuffer, DictBootstrapReplayBuffer, NStepBootstrapReplayBuffer
from sb3_usdc.common.quantiles import member_cvar
from sb3_usdc.common.uncertainty import (
    RunningBuffer,
    UncertaintyTracker,
    aleatoric_uncertainty,
    epistemic_uncertainty,
    joint_uncertainty,
)

SMALL = dict(learning_starts=20, batch_size=16, buffer_size=500, policy_kwargs=dict(net_arch=[16, 16]), seed=0)


def small_usdc(env="Pendulum-v1", **kwargs):
    return USDC("MlpPolicy", env, n_critics=3, n_quantiles=8, **{**SMALL, **kwargs})


class DictObsEnv(gym.Env):
    """Dict observations, 1-D Box action; reward for matching the goal."""

    observation_space = spaces.Dict(
        {"state": spaces.Box(-1, 1, (3,), np.float32), "goal": spaces.Box(-1, 1, (2,), np.float32)}
    )
    action_space = spaces.Box(-1, 1, (2,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return self.observation_space.sample(), {}

    def step(self, action):
        self.t += 1
        return self.observation_space.sample(), -float(np.square(action).sum()), False, self.t >= 10, {}


@pytest.mark.parametrize(
    "kwargs, name",
    [
        (dict(cvar_beta=0.0), "cvar_beta"),
        (dict(cvar_beta=1.2), "cvar_beta"),
        (dict(prior_scale=-1.0), "prior_scale"),
        (dict(bootstrap_prob=0.0), "bootstrap_prob"),
        (dict(bootstrap_prob=1.5), "bootstrap_prob"),
        (dict(huber_kappa=0.0), "huber_kappa"),
        (dict(n_critics=0), "n_critics"),
        (dict(n_quantiles=0), "n_quantiles"),
        (dict(uncertainty_buffer_size=0), "uncertainty_buffer_size"),
        (dict(target_mode="max"), "target_mode"),
        (dict(prior_scale=float("nan")), "prior_scale"),
        (dict(policy_kwargs=dict(prior_scale=float("nan"))), "prior_scale"),
        (dict(n_critics=2.0), "n_critics"),
        (dict(policy_kwargs=dict(n_critics=2.5)), "n_critics"),
        (dict(n_quantiles=8.0), "n_quantiles"),
        (dict(uncertainty_buffer_size=10.5), "uncertainty_buffer_size"),
    ],
)
def test_bad_hyperparameters_raise(kwargs, name):
    with pytest.raises(ValueError, match=name):
        USDC("MlpPolicy", "Pendulum-v1", **kwargs)


def test_sac_spelling_of_the_critic_count_is_accepted():
    with pytest.warns(UserWarning, match=r"policy_kwargs\['n_critics'\]=1 overrides n_critics=5"):
        model = USDC("MlpPolicy", "Pendulum-v1", policy_kwargs=dict(n_critics=1), buffer_size=100)
    assert model.n_critics == model.critic.n_critics == model.replay_buffer.masks.shape[-1] == 1
    with pytest.warns(UserWarning) as record:
        USDC("MlpPolicy", "Pendulum-v1", policy_kwargs=dict(n_quantiles=8), buffer_size=100)
    assert len(record) == 1  # once, not again by DSAC
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the same values in both places: no warning
        dsac = DSAC("MlpPolicy", "Pendulum-v1", n_quantiles=8, policy_kwargs=dict(n_critics=2, n_quantiles=8), buffer_size=100)
    assert (dsac.critic.n_critics, dsac.critic.n_quantiles) == (2, 8)


def test_n_step_returns_keep_the_bootstrap_masks():
    model = small_usdc(n_steps=3, gamma=0.9)
    assert isinstance(model.replay_buffer, NStepBootstrapReplayBuffer)
    assert (model.replay_buffer.n_steps, model.replay_buffer.gamma) == (3, 0.9)
    model.learn(40)
    samples = model.replay_buffer.sample(16)
    assert samples.masks.shape == (16, 3) and samples.discounts.shape == (16, 1)
    assert th.all((samples.discounts == 0.9**3) | (samples.discounts < 0.9**2 + 1e-6))  # episode ends shorten n
    dsac = DSAC("MlpPolicy", "Pendulum-v1", n_steps=3, **SMALL)  # SB3's own n-step buffer
    dsac.learn(40)


def test_loading_the_other_algorithm_raises(tmp_path):
    small_usdc().save(tmp_path / "usdc")
    DSAC("MlpPolicy", "Pendulum-v1", buffer_size=100).save(tmp_path / "dsac")
    with pytest.raises(ValueError, match=r"load it with USDC\.load"):
        DSAC.load(tmp_path / "usdc")
    with pytest.raises(ValueError, match=r"DSAC\.load"):
        USDC.load(tmp_path / "dsac")


def test_models_saved_before_the_compact_defaults_load(tmp_path):
    """A zip without the sizes new models write into policy_kwargs gets the class defaults: the layout of before."""
    from stable_baselines3.common.save_util import load_from_zip_file, save_to_zip_file

    old_layout = dict(
        net_arch=[256, 256],
        features_extractor_kwargs=dict(embed_dim=64, n_heads=4, features_dim=128, layer_norm=False),
        prior_net_arch=[256, 256],
        critic_layer_norm=False,
    )
    env = gym.make("Pendulum-v1")
    env.observation_space = spaces.Box(-1.0, 1.0, (95,), np.float32)  # the intersection layout, never stepped
    model = USDC("AttentionPolicy", env, n_critics=2, n_quantiles=4, buffer_size=10, policy_kwargs=old_layout)
    model.save(tmp_path / "new")
    data, params, variables = load_from_zip_file(tmp_path / "new")
    for key in old_layout:
        del data["policy_kwargs"][key]
    save_to_zip_file(tmp_path / "old", data=data, params=params, pytorch_variables=variables)
    loaded = USDC.load(tmp_path / "old")
    assert loaded.critic.features_extractor.features_dim == 128 and loaded.critic.prior_net[0].out_features == 256
    obs = np.random.default_rng(0).uniform(-1, 1, (4, 95)).astype(np.float32)
    assert np.array_equal(loaded.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0])
    compact = USDC("AttentionPolicy", env, n_critics=2, n_quantiles=4, buffer_size=10)
    assert compact.critic.features_extractor.features_dim == 64 and compact.critic.prior_net[0].out_features == 64
    assert compact.policy.critic_layer_norm and isinstance(compact.critic.features_extractor.head[1], th.nn.LayerNorm)


def test_wrong_replay_buffer_and_action_space_raise():
    from stable_baselines3.common.buffers import ReplayBuffer

    with pytest.raises(ValueError, match="bootstrap masks"):
        USDC("MlpPolicy", "Pendulum-v1", replay_buffer_class=ReplayBuffer)
    with pytest.raises(AssertionError, match="only supports"):
        USDC("MlpPolicy", "CartPole-v1")


def test_priors_fixed_shared_with_target_and_members_differ():
    model = small_usdc()
    critic, target = model.critic, model.critic_target
    assert critic.prior_net is not None
    prior_state = {k: v.clone() for k, v in critic.prior_net.state_dict().items()}
    assert all(not p.requires_grad for p in critic.prior_net.state_dict().values())
    assert not any("prior_net" in name for name, _ in critic.named_parameters())
    for key, value in prior_state.items():
        assert th.equal(value, target.prior_net.state_dict()[key])
    # members are independently initialised: trainable and prior weights differ between members
    first = critic.quantile_net[0].weight
    assert not th.allclose(first[0], first[1])
    assert not th.allclose(critic.prior_net[0].weight[0], critic.prior_net[0].weight[1])
    obs = th.as_tensor(model.env.observation_space.sample()[None])
    out = critic(obs, th.zeros(1, 1))
    assert out.shape == (1, 3, 8)
    assert not th.allclose(out[0, 0], out[0, 1])

    model.learn(80)
    for key, value in prior_state.items():
        assert th.equal(value, critic.prior_net.state_dict()[key])
        assert th.equal(value, target.prior_net.state_dict()[key])


def test_training_changes_trainable_weights_only():
    model = small_usdc()
    before = model.critic.quantile_net[0].weight.detach().clone()
    model.learn(60)
    assert not th.allclose(before, model.critic.quantile_net[0].weight.detach())


def test_prior_scale_zero_has_no_prior():
    model = small_usdc(prior_scale=0.0)
    assert model.critic.prior_net is None


def test_masks_drawn_per_transition_and_aligned_with_samples():
    space = spaces.Box(-1, 1, (1,), np.float32)
    buffer = BootstrapReplayBuffer(200, space, space, device="cpu", n_envs=2, n_critics=4, bootstrap_prob=0.5)
    for i in range(100):
        obs = np.full((2, 1), i, dtype=np.float32)
        buffer.add(obs, obs, np.zeros((2, 1)), np.array([i, -i], dtype=np.float32), np.zeros(2), [{}, {}])
    assert 0.35 < buffer.masks.mean() < 0.65
    samples = buffer.sample(64)
    # recover (position, env) of each sample from its reward and check its mask is the one stored there
    rewards = samples.rewards.numpy().ravel()
    positions, envs = np.abs(rewards).astype(int), (rewards < 0).astype(int)
    zero = positions == 0
    assert np.array_equal(samples.masks.numpy()[~zero], buffer.masks[positions[~zero], envs[~zero]])


def test_dict_buffer_and_memory_optimised_buffer():
    model = USDC("MultiInputPolicy", DictObsEnv(), n_critics=2, n_quantiles=4, **SMALL)
    assert isinstance(model.replay_buffer, DictBootstrapReplayBuffer)
    model.learn(60)
    assert model.replay_buffer.sample(8).masks.shape == (8, 2)
    model = small_usdc(optimize_memory_usage=True, replay_buffer_kwargs=dict(handle_timeout_termination=False))
    model.learn(60)
    assert model.replay_buffer.sample(8).masks.shape == (8, 3)


@pytest.mark.parametrize("n_envs", [1, 2])
def test_learn_smoke_and_logging(n_envs):
    env = make_vec_env("Pendulum-v1", n_envs=n_envs, seed=0)
    model = small_usdc(env)
    model.learn(60)
    logged = model.logger.name_to_value
    for key in (
        "train/critic_loss",
        "train/actor_loss",
        "train/ent_coef",
        "train/sigma_eu",
        "train/sigma_au",
        "train/sigma_ju",
    ):
        assert key in logged and np.isfinite(logged[key]), key
    assert len(model.uncertainty_tracker.ju) == 60 // n_envs * n_envs


def test_target_modes_differ():
    next_quantiles = th.tensor([[[0.0, 1.0], [2.0, 5.0]]])
    usdc = small_usdc()
    assert th.equal(usdc._reduce_target_quantiles(next_quantiles), th.tensor([[[1.0, 3.0]]]))
    usdc.target_mode = "member"
    assert th.equal(usdc._reduce_target_quantiles(next_quantiles), next_quantiles)
    dsac = DSAC("MlpPolicy", "Pendulum-v1", **SMALL)
    assert th.equal(dsac._reduce_target_quantiles(next_quantiles), th.tensor([[[0.0, 1.0]]]))
    # DSAC actor: min over critics of the mean; USDC: mean over members of CVaR
    assert dsac._actor_value(next_quantiles).item() == pytest.approx(0.5)
    usdc.cvar_beta = 0.5
    assert usdc._actor_value(next_quantiles).item() == pytest.approx(1.0)


def test_dsac_is_twin_without_priors_or_masks():
    model = DSAC("MlpPolicy", "Pendulum-v1", **SMALL)
    assert model.critic.n_critics == 2 and model.critic.prior_net is None
    assert not hasattr(model.replay_buffer, "masks")
    model.learn(60)
    assert np.isfinite(model.logger.name_to_value["train/critic_loss"])


def test_predict_uncertainty_shapes_and_running_percentile():
    model = small_usdc()
    model.learn(50)
    obs = np.stack([model.observation_space.sample() for _ in range(4)])
    estimate = model.predict_uncertainty(obs)
    assert estimate.cvar.shape == (4, 3)
    for name in ("sigma_eu", "sigma_au", "sigma_ju", "ju_percentile"):
        value = getattr(estimate, name)
        assert value.shape == (4,) and np.all(np.isfinite(value))
    assert np.all((estimate.ju_percentile >= 0) & (estimate.ju_percentile <= 1))
    assert np.allclose(estimate.sigma_eu, estimate.cvar.std(axis=1))
    # an estimator copy is independent and picklable
    import pickle

    copy = pickle.loads(pickle.dumps(model.uncertainty_estimator(copy=True)))
    again = copy.evaluate(obs[0], np.zeros((2, 1)))
    assert again.cvar.shape == (2, 3)
    assert np.allclose(again.cvar[0], model.predict_uncertainty(obs[:1], np.zeros((1, 1))).cvar[0], atol=1e-5)


def test_estimator_matches_the_torch_formulas():
    """
    The estimator (statistics in numpy after one copy of the quantiles, CVaR weights and running statistics computed
    once) against E15 and E20-E22 in torch on the critic's quantiles, with statistics computed afresh.
    """
    model = small_usdc(prior_scale=1.0)
    model.learn(50)  # fills the running buffers
    rng = np.random.default_rng(0)
    obs = np.stack([model.observation_space.sample() for _ in range(6)])
    actions = rng.uniform(-2.0, 2.0, size=(6, 1)).astype(np.float32)
    estimate = model.uncertainty_estimator().evaluate_batch(obs, actions)
    with th.no_grad():
        quantiles = model.critic(th.as_tensor(obs), th.as_tensor(model.policy.scale_action(actions)))
    cvar = member_cvar(quantiles, model.cvar_beta)
    sigma_eu, sigma_au = epistemic_uncertainty(cvar).numpy(), aleatoric_uncertainty(quantiles).numpy()
    tracker = model.uncertainty_tracker
    au, eu, ju = tracker.au.filled, tracker.eu.filled, tracker.ju.filled
    sigma_ju = joint_uncertainty(sigma_au, sigma_eu, (au.mean(), au.std()), (eu.mean(), eu.std()))
    np.testing.assert_allclose(estimate.cvar, cvar.numpy(), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(estimate.sigma_eu, sigma_eu, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(estimate.sigma_au, sigma_au, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(estimate.sigma_ju, sigma_ju, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(estimate.ju_percentile, np.mean(ju[None] <= estimate.sigma_ju[:, None], axis=1))
    # one observation and K actions: the same as the batch of K copies
    single = model.uncertainty_estimator().evaluate(obs[2], actions[:3])
    batch = model.uncertainty_estimator().evaluate_batch(obs[[2, 2, 2]], actions[:3])
    for name in ("cvar", "sigma_eu", "sigma_au", "sigma_ju", "ju_percentile"):
        np.testing.assert_array_equal(getattr(single, name), getattr(batch, name))
    # Dict observations go through the policy's obs_to_tensor
    model = USDC("MultiInputPolicy", DictObsEnv(), n_critics=2, n_quantiles=4, **SMALL)
    obs = model.observation_space.sample()
    single = model.uncertainty_estimator().evaluate(obs, actions[:2].repeat(2, axis=1))
    with th.no_grad():
        obs_tensor = {key: th.as_tensor(value[None]).repeat(2, 1) for key, value in obs.items()}
        quantiles = model.critic(obs_tensor, th.as_tensor(model.policy.scale_action(actions[:2].repeat(2, axis=1))))
    np.testing.assert_allclose(single.cvar, member_cvar(quantiles, model.cvar_beta).numpy(), rtol=1e-5, atol=1e-6)


def test_running_statistics_follow_every_update():
    tracker = UncertaintyTracker(5)
    rng = np.random.default_rng(0)
    for size in (1, 1, 3, 4, 1):
        tracker.update(rng.uniform(size=size), rng.uniform(size=size))
        for buffer in (tracker.au, tracker.eu):
            data = buffer.filled
            expected = (data.mean(), data.std()) if len(data) > 1 else (0.0, float("inf"))
            assert buffer.stats() == pytest.approx(expected, rel=1e-12)
    # a buffer pickled before the statistics were cached has no cache of its own
    old = RunningBuffer.__new__(RunningBuffer)
    old.__dict__.update({key: value for key, value in tracker.au.__dict__.items() if key != "_stats_cache"})
    assert old.stats() == pytest.approx((tracker.au.filled.mean(), tracker.au.filled.std()), rel=1e-12)


def test_executed_action_replaces_policy_action():
    model = small_usdc()
    executed = model._executed_buffer_actions(
        np.array([[0.5], [0.2]]), [{"safety": {"executed_action": np.array([-1.0])}}, {}]
    )
    # Pendulum's action space is [-2, 2]: env action -1 is -0.5 scaled
    assert np.allclose(executed, [[-0.5], [0.2]])


def test_save_load_roundtrip_in_fresh_process(tmp_path):
    model = small_usdc(DummyVecEnv([lambda: gym.make("Pendulum-v1")]))
    model.learn(60)
    path = tmp_path / "usdc.zip"
    model.save(path)
    obs = np.stack([model.observation_space.sample() for _ in range(5)])
    np.save(tmp_path / "obs.npy", obs)
    actions, _ = model.predict(obs, deterministic=True)
    quantiles = model.critic(th.as_tensor(obs), th.as_tensor(actions / 2.0)).detach().numpy()
    script = textwrap.dedent(
        f"""
        import numpy as np, torch as th
        from sb3_usdc import USDC
        model = USDC.load({str(path)!r})
        obs = np.load({str(tmp_path / "obs.npy")!r})
        actions, _ = model.predict(obs, deterministic=True)
        q = model.critic(th.as_tensor(obs), th.as_tensor(actions / 2.0)).detach().numpy()
        np.savez({str(tmp_path / "out.npz")!r}, actions=actions, q=q, ju=model.uncertainty_tracker.ju.filled,
                 n=model.critic.n_critics, prior=model.critic.prior_net[0].weight.numpy())
        """
    )
    subprocess.run([sys.executable, "-c", script], check=True, timeout=120)
    out = np.load(tmp_path / "out.npz")
    assert np.array_equal(out["actions"], actions)
    assert np.allclose(out["q"], quantiles, atol=1e-6)
    assert int(out["n"]) == 3
    assert np.array_equal(out["prior"], model.critic.prior_net[0].weight.numpy())
    assert np.array_equal(out["ju"], model.uncertainty_tracker.ju.filled)


def test_replay_buffer_save_load_keeps_masks(tmp_path):
    model = small_usdc()
    model.learn(40)
    model.save_replay_buffer(tmp_path / "buffer.pkl")
    masks = model.replay_buffer.masks.copy()
    other = small_usdc()
    other.load_replay_buffer(tmp_path / "buffer.pkl")
    assert np.array_equal(other.replay_buffer.masks, masks)
