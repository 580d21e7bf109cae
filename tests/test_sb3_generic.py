"""Stable-Baselines3's generic algorithm tests (``tests/test_run.py``, ``test_save_load.py``, ``test_predict.py``,
``test_deterministic.py``, ``test_dict_env.py``, ``test_custom_policy.py``, ``test_callbacks.py`` of SB3 2.9), adapted
with USDC (and DSAC) in SAC's place: code written for SAC should run with them unchanged.

The cheapest ones run in the fast suite; the others are marked ``slow`` (``pytest -m slow``).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.callbacks import (
    CallbackList,
    CheckpointCallback,
    EvalCallback,
    EveryNTimesteps,
    StopTrainingOnMaxEpisodes,
    StopTrainingOnNoModelImprovement,
    StopTrainingOnRewardThreshold,
)
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.envs import FakeImageEnv, SimpleMultiObsEnv
from stable_baselines3.common.noise import NormalActionNoise
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.common.vec_env import DummyVecEnv, VecFrameStack, VecNormalize, VecTransposeImage
from torch import nn

from sb3_usdc import DSAC, USDC

ALGOS = [USDC, DSAC]
# small networks and buffers: these tests check that things run and round-trip, not that they learn
SMALL = dict(
    learning_starts=50,
    batch_size=16,
    buffer_size=1000,
    n_quantiles=8,
    policy_kwargs=dict(net_arch=[16, 16]),
    seed=0,
)


# --- test_run.py ----------------------------------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("algo", ALGOS)
@pytest.mark.parametrize("n_envs", [1, 2])
def test_run(algo, n_envs):
    env = make_vec_env("Pendulum-v1", n_envs=n_envs, seed=0)
    action_noise = NormalActionNoise(np.zeros(1), 0.1 * np.ones(1))
    model = algo("MlpPolicy", env, action_noise=action_noise, ent_coef="auto_0.01", verbose=0, **SMALL)
    model.learn(200)


@pytest.mark.slow
@pytest.mark.parametrize("train_freq", [4, (4, "step"), (1, "episode")])
def test_run_train_freq_and_gradient_steps(train_freq):
    model = USDC("MlpPolicy", "Pendulum-v1", train_freq=train_freq, gradient_steps=-1, **SMALL)
    model.learn(250)


@pytest.mark.slow
def test_run_sde_and_image_observations():
    USDC("MlpPolicy", "Pendulum-v1", use_sde=True, use_sde_at_warmup=True, **SMALL).learn(100)
    env = FakeImageEnv(screen_height=36, screen_width=36, n_channels=1, discrete=False)
    model = USDC("CnnPolicy", env, **{**SMALL, "buffer_size": 100, "learning_starts": 20, "policy_kwargs": None})
    model.learn(40)
    assert isinstance(model.policy.critic.features_extractor, BaseFeaturesExtractor)


# --- test_save_load.py ----------------------------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("algo", ALGOS)
def test_save_load(algo, tmp_path):
    env = DummyVecEnv([lambda: gym.make("Pendulum-v1")])
    model = algo("MlpPolicy", env, **SMALL)
    model.learn(100)
    obs = env.observation_space.sample()[None]
    params = {key: value.clone() for key, value in model.policy.state_dict().items()}
    action, _ = model.predict(obs, deterministic=True)
    model.save(tmp_path / "model")
    del model

    model = algo.load(tmp_path / "model", env=env)
    for key, value in model.policy.state_dict().items():
        assert th.equal(value, params[key]), key
    new_action, _ = model.predict(obs, deterministic=True)
    assert np.array_equal(action, new_action)
    # learning goes on; and the replay buffer round-trips on its own
    model.learn(60, reset_num_timesteps=False)
    model.save_replay_buffer(tmp_path / "buffer")
    size = model.replay_buffer.size()
    model.load_replay_buffer(tmp_path / "buffer")
    assert model.replay_buffer.size() == size
    # load without an env, then set one of another kind: refused as in SB3
    model = algo.load(tmp_path / "model")
    with pytest.raises(ValueError):
        model.set_env(make_vec_env("MountainCarContinuous-v0", n_envs=1))


def test_save_load_parameters_only(tmp_path):
    model = USDC("MlpPolicy", "Pendulum-v1", **SMALL)
    other = USDC("MlpPolicy", "Pendulum-v1", **{**SMALL, "seed": 1})
    model.save(tmp_path / "model")
    other.set_parameters(str(tmp_path / "model"), exact_match=True)
    for (key, value), expected in zip(other.policy.state_dict().items(), model.policy.state_dict().values(), strict=True):
        assert th.equal(value, expected), key


# --- test_predict.py ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("algo", ALGOS)
def test_predict(algo):
    env = gym.make("Pendulum-v1")
    model = algo("MlpPolicy", env, **SMALL)
    obs, _ = env.reset(seed=0)
    action, state = model.predict(obs)
    assert action.shape == env.action_space.shape and state is None
    assert env.action_space.contains(action)
    vec_env = make_vec_env("Pendulum-v1", n_envs=3)
    actions, _ = model.predict(vec_env.reset())
    assert actions.shape == (3, *env.action_space.shape)
    assert all(env.action_space.contains(a) for a in actions)
    with pytest.raises(ValueError):
        model.predict(np.zeros(5, dtype=np.float32))  # wrong observation shape


# --- test_deterministic.py ------------------------------------------------------------------------------------


@pytest.mark.parametrize("algo", ALGOS)
def test_deterministic_training_is_reproducible(algo):
    results = []
    for _ in range(2):
        model = algo("MlpPolicy", "Pendulum-v1", **{**SMALL, "learning_starts": 20})
        model.learn(60)
        obs = np.linspace(-1.0, 1.0, 9, dtype=np.float32).reshape(3, 3)
        results.append((model.predict(obs, deterministic=True)[0], model.replay_buffer.actions[:60].copy()))
    assert np.array_equal(results[0][0], results[1][0])
    assert np.array_equal(results[0][1], results[1][1])


# --- test_dict_env.py -----------------------------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("algo", ALGOS)
def test_dict_env(algo, tmp_path):
    env = DummyVecEnv([lambda: SimpleMultiObsEnv(random_start=True, discrete_actions=False)])
    env = VecFrameStack(env, n_stack=2)  # stacking Dict observations, as in SB3's test
    kwargs = {**SMALL, "buffer_size": 200, "learning_starts": 20, "policy_kwargs": dict(net_arch=[16])}
    model = algo("MultiInputPolicy", env, **kwargs)
    model.learn(60)
    model.save(tmp_path / "model")
    loaded = algo.load(tmp_path / "model", env=env)
    obs = env.reset()
    assert np.array_equal(model.predict(obs, deterministic=True)[0], loaded.predict(obs, deterministic=True)[0])


@pytest.mark.slow
def test_dict_env_vec_normalize():
    env = VecNormalize(DummyVecEnv([lambda: SimpleMultiObsEnv(random_start=True, discrete_actions=False)]))
    kwargs = {**SMALL, "buffer_size": 200, "learning_starts": 20, "policy_kwargs": dict(net_arch=[16])}
    USDC("MultiInputPolicy", env, **kwargs).learn(60)


def test_dict_env_image_is_transposed():
    env = DummyVecEnv([lambda: SimpleMultiObsEnv(random_start=True, discrete_actions=False, channel_last=True)])
    model = USDC("MultiInputPolicy", env, **{**SMALL, "buffer_size": 10})
    assert isinstance(model.get_env(), VecTransposeImage)


# --- test_custom_policy.py ------------------------------------------------------------------------------------


class TinyExtractor(BaseFeaturesExtractor):
    """A custom features extractor: one linear layer."""

    def __init__(self, observation_space: gym.spaces.Box, features_dim: int = 8) -> None:
        super().__init__(observation_space, features_dim)
        self.linear = nn.Sequential(nn.Linear(int(np.prod(observation_space.shape)), features_dim), nn.Tanh())

    def forward(self, observations: th.Tensor) -> th.Tensor:
        return self.linear(observations)


@pytest.mark.slow
@pytest.mark.parametrize(
    "policy_kwargs",
    [
        dict(net_arch=[12]),
        dict(net_arch=dict(pi=[8], qf=[12, 12])),
        dict(activation_fn=nn.Tanh, net_arch=[8, 8]),
        dict(features_extractor_class=TinyExtractor, features_extractor_kwargs=dict(features_dim=6)),
        dict(features_extractor_class=TinyExtractor, share_features_extractor=True),
        dict(optimizer_class=th.optim.RMSprop, optimizer_kwargs=dict(alpha=0.9)),
        dict(n_critics=2, prior_net_arch=[4]),  # SAC's spelling of the critic count
    ],
)
def test_custom_policy(policy_kwargs):
    model = USDC("MlpPolicy", "Pendulum-v1", **{**SMALL, "policy_kwargs": policy_kwargs})
    model.learn(80)
    if "qf" in policy_kwargs.get("net_arch", ()):
        assert model.critic.quantile_net[0].out_features == 12
    if "optimizer_class" in policy_kwargs:
        assert isinstance(model.critic.optimizer, th.optim.RMSprop)


# --- test_callbacks.py ----------------------------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("algo", ALGOS)
def test_callbacks(algo, tmp_path):
    eval_env = gym.make("Pendulum-v1")
    checkpoint = CheckpointCallback(save_freq=50, save_path=str(tmp_path / "checkpoints"), save_replay_buffer=True)
    stop_on_reward = StopTrainingOnRewardThreshold(reward_threshold=-1e6, verbose=1)  # stops at the first eval
    no_improvement = StopTrainingOnNoModelImprovement(max_no_improvement_evals=1, min_evals=1)
    eval_callback = EvalCallback(
        eval_env,
        callback_on_new_best=stop_on_reward,
        callback_after_eval=no_improvement,
        best_model_save_path=str(tmp_path / "best"),
        log_path=str(tmp_path / "eval"),
        eval_freq=100,
        n_eval_episodes=1,
        warn=False,
    )
    every = EveryNTimesteps(n_steps=40, callback=CheckpointCallback(save_freq=1, save_path=str(tmp_path / "every")))
    max_episodes = StopTrainingOnMaxEpisodes(max_episodes=3)
    model = algo("MlpPolicy", "Pendulum-v1", **SMALL)
    model.learn(400, callback=CallbackList([checkpoint, eval_callback, every, max_episodes]))
    assert (tmp_path / "best" / "best_model.zip").exists()
    assert model.num_timesteps <= 200  # stopped by the reward threshold at the first evaluation
    saved = sorted((tmp_path / "checkpoints").glob("rl_model_*_steps.zip"))
    assert saved and sorted((tmp_path / "checkpoints").glob("rl_model_replay_buffer_*_steps.pkl"))
    algo.load(saved[-1]).predict(eval_env.observation_space.sample())
