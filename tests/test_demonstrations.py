"""Demonstrations mixed into the replay buffer (sb3_usdc.common.demonstrations, RLPD-style, not in the paper)."""

import pickle
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.buffers import DictReplayBuffer, ReplayBuffer
from stable_baselines3.common.monitor import Monitor

from sb3_usdc import DSAC
from sb3_usdc.common.buffers import BootstrapReplayBuffer, MixedReplayBuffer, concatenate_samples
from sb3_usdc.common.demonstrations import DemonstrationCallback, collect_demonstrations, fill_buffer

ROOT = Path(__file__).resolve().parents[1]
OBS = gym.spaces.Box(-1.0, 1.0, (3,), np.float32)
ACT = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)


def filled(buffer_class: type, reward: float, n: int = 20, **kwargs) -> ReplayBuffer:
    buffer = buffer_class(64, OBS, ACT, device="cpu", **kwargs)
    for i in range(n):
        obs = np.full((1, 3), i / n, np.float32)
        buffer.add(obs, obs, np.zeros((1, 2), np.float32), np.array([reward]), np.array([False]), [{}])
    return buffer


def test_concatenate_samples_joins_tensors_dicts_and_none():
    a = filled(ReplayBuffer, 0.0).sample(3)
    b = filled(ReplayBuffer, 1.0).sample(2)
    joined = concatenate_samples(a, b)
    assert joined.rewards.shape == (5, 1) and joined.discounts is None
    assert th.equal(joined.rewards[:, 0], th.tensor([0.0, 0.0, 0.0, 1.0, 1.0]))
    space = gym.spaces.Dict({"x": OBS})
    dict_buffer = DictReplayBuffer(8, space, ACT, device="cpu")
    for _ in range(4):
        obs = {"x": np.zeros((1, 3), np.float32)}
        dict_buffer.add(obs, obs, np.zeros((1, 2), np.float32), np.array([0.0]), np.array([False]), [{}])
    dict_joined = concatenate_samples(dict_buffer.sample(2), dict_buffer.sample(3))
    assert dict_joined.observations["x"].shape == (5, 3)
    with pytest.raises(TypeError, match="cannot join"):
        concatenate_samples(a, dict_buffer.sample(2))


def test_mixed_buffer_draws_its_share_from_the_demonstrations_and_stores_into_the_agents():
    online, demos = filled(BootstrapReplayBuffer, 0.0, n_critics=3), filled(BootstrapReplayBuffer, 1.0, n_critics=3)
    mixed = MixedReplayBuffer(online, demos, demo_fraction=0.3)
    assert isinstance(mixed, ReplayBuffer)  # SB3's load_replay_buffer asserts it
    batch = mixed.sample(10)
    assert th.equal(batch.rewards[:, 0], th.tensor([0.0] * 7 + [1.0] * 3))
    assert batch.masks.shape == (10, 3)  # the bootstrap masks come with demonstrations too
    obs = np.zeros((1, 3), np.float32)
    mixed.add(obs, obs, np.zeros((1, 2), np.float32), np.array([5.0]), np.array([False]), [{}])
    assert online.size() == mixed.size() == 21 and demos.size() == 20 and mixed.pos == online.pos
    mixed.device = th.device("cpu")  # what SB3 sets after loading a buffer: the agent's buffer's attribute
    assert "device" not in vars(mixed)
    restored = pickle.loads(pickle.dumps(mixed))
    assert restored.size() == 21 and restored.demonstrations.size() == 20 and restored.demo_fraction == 0.3
    assert th.all(MixedReplayBuffer(online, demos, demo_fraction=0.0).sample(50).rewards != 1.0)


def test_mixed_buffer_rejects_bad_configurations():
    online = filled(ReplayBuffer, 0.0)
    with pytest.raises(ValueError, match="demo_fraction"):
        MixedReplayBuffer(online, filled(ReplayBuffer, 1.0), demo_fraction=1.0)
    with pytest.raises(ValueError, match="empty"):
        MixedReplayBuffer(online, ReplayBuffer(8, OBS, ACT, device="cpu"))
    with pytest.raises(TypeError, match="BootstrapReplayBuffer"):
        MixedReplayBuffer(online, filled(BootstrapReplayBuffer, 1.0))


class ConstantPolicy:
    def predict(self, observation, deterministic=True):
        return np.array([0.5], np.float32), None


def test_collect_demonstrations_records_transitions_as_sb3_stores_them():
    env = gym.make("Pendulum-v1", max_episode_steps=7)
    transitions, episodes = collect_demonstrations(env, ConstantPolicy(), n_episodes=2, seed=3)
    assert len(transitions) == 14 and [e["length"] for e in episodes] == [7, 7]
    dones = [t[4] for t in transitions]
    assert dones == ([False] * 6 + [True]) * 2
    assert transitions[6][5]["TimeLimit.truncated"] and not transitions[5][5]["TimeLimit.truncated"]
    assert np.isclose(episodes[0]["return"], sum(t[3] for t in transitions[:7]))
    again, _ = collect_demonstrations(env, ConstantPolicy(), n_episodes=1, seed=3)
    assert np.array_equal(again[0][0], transitions[0][0])  # seeded resets
    buffer = ReplayBuffer(14, env.observation_space, env.action_space, device="cpu")
    fill_buffer(buffer, transitions, lambda action: action * 0.5)  # Pendulum's box is [-2, 2]
    assert buffer.size() == 14 and np.allclose(buffer.actions[:14], 0.25) and buffer.timeouts[6, 0] == 1.0


def test_callback_fills_demonstrations_from_the_expert_once():
    env = Monitor(gym.make("sb3_usdc/Intersection-v0", config={"task": "right"}))
    model = DSAC("MlpPolicy", env, learning_starts=20, batch_size=16, buffer_size=500, seed=0, n_quantiles=8)
    callback = DemonstrationCallback(n_episodes=2, demo_fraction=0.25, verbose=0)
    model.learn(40, callback=callback)
    mixed = model.replay_buffer
    assert isinstance(mixed, MixedReplayBuffer) and mixed.online.size() == 40
    assert mixed.demonstrations.size() == sum(e["length"] for e in callback.episodes)
    assert all(e["info"]["arrived"] for e in callback.episodes)  # the rule-based expert turns right
    assert np.all(np.abs(mixed.demonstrations.actions[: mixed.demonstrations.size()]) <= 1.0)
    model.learn(20, callback=callback, reset_num_timesteps=False)  # resumed: the same demonstrations
    assert model.replay_buffer is mixed and mixed.online.size() == 60


def test_callback_rejects_bad_arguments():
    with pytest.raises(ValueError, match="n_episodes"):
        DemonstrationCallback(n_episodes=0)
    with pytest.raises(ValueError, match="demo_fraction"):
        DemonstrationCallback(demo_fraction=0.0)
    with pytest.raises(ValueError, match="unknown driver"):
        DemonstrationCallback(driver="human")


def test_baselines_add_the_callback_to_the_yaml_callbacks():
    from sb3_usdc.baselines import zoo_arguments

    args = zoo_arguments("usdc", 0, None, ROOT / "hyperparams", demonstrations=50)
    callbacks = eval(args[args.index("-params") + 1].split(":", 1)[1])  # as rl-zoo3 reads it
    assert callbacks[0] == "sb3_usdc.safety.SafetyFilterCallback"  # the filter stays
    assert callbacks[1] == {"sb3_usdc.common.demonstrations.DemonstrationCallback": {"n_episodes": 50}}
    assert "-params" not in zoo_arguments("pure-dsac", 0, None, ROOT / "hyperparams")
    with pytest.raises(ValueError, match="demonstrations"):
        zoo_arguments("pure-dsac", 0, None, ROOT / "hyperparams", demonstrations=-1)


def test_baselines_merge_the_callback_into_a_users_params(monkeypatch):
    import sys

    import sb3_usdc.train
    from sb3_usdc.baselines import main

    seen = []
    monkeypatch.setattr(sb3_usdc.train, "main", lambda: seen.append(list(sys.argv)))
    monkeypatch.chdir(ROOT)
    main(["pure-dsac", "--demonstrations", "5", "-params", "gamma:0.9", "-f", "logs"])
    argv = seen[0]
    assert argv.count("-params") == 1  # rl-zoo3 would keep only the last list
    values = argv[argv.index("-params") + 1 : argv.index("-f")]
    assert values[1] == "gamma:0.9" and values[0].startswith("callback:")
