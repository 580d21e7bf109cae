"""The traffic-density curriculum (sb3_usdc.common.curriculum, ours, not the paper's)."""

import gymnasium as gym
import numpy as np
import pytest
from rl_zoo3.utils import get_callback_list
from stable_baselines3.common.logger import configure as configure_logger
from stable_baselines3.common.monitor import Monitor

from sb3_usdc import DSAC
from sb3_usdc.common.curriculum import DensityCurriculum
from sb3_usdc.envs import ENV_ID

START = {"initial_vehicle_count": 2, "spawn_probability": 0.02}


def test_schedule_interpolates_linearly_and_rounds_integers_half_up():
    curriculum = DensityCurriculum(START, end_episode=1000)
    assert curriculum.end == {"initial_vehicle_count": 10, "spawn_probability": 0.1}  # the environment's defaults
    assert curriculum.values(0) == {"initial_vehicle_count": 2, "spawn_probability": 0.02}
    assert curriculum.values(250) == pytest.approx({"initial_vehicle_count": 4, "spawn_probability": 0.04})
    assert curriculum.values(500) == pytest.approx({"initial_vehicle_count": 6, "spawn_probability": 0.06})
    # 2 + 8 * 0.0625 = 2.5 -> 3 (half up), 2 + 8 * 0.06 = 2.48 -> 2
    assert curriculum.values(62)["initial_vehicle_count"] == 2
    assert curriculum.values(63)["initial_vehicle_count"] == 3
    assert curriculum.values(62.5)["initial_vehicle_count"] == 3
    for episode in (1000, 1001, 10_000):
        assert curriculum.values(episode) == {"initial_vehicle_count": 10, "spawn_probability": 0.1}
    assert isinstance(curriculum.values(333)["initial_vehicle_count"], int)
    down = DensityCurriculum({"initial_vehicle_count": 8}, end_episode=4, end={"initial_vehicle_count": 0})
    assert [down.values(k)["initial_vehicle_count"] for k in range(6)] == [8, 6, 4, 2, 0, 0]
    floats = DensityCurriculum({"initial_vehicle_count": 0.0}, end_episode=4, end={"initial_vehicle_count": 1})
    assert floats.values(1)["initial_vehicle_count"] == 0.25  # a float end: not rounded


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"start": {}}, "non-empty dict"),
        ({"start": [("initial_vehicle_count", 2)]}, "non-empty dict"),
        ({"start": {"initial_vehicle_cout": 2}}, "'initial_vehicle_cout' is not a configuration key"),
        ({"start": {"initial_vehicle_count": True}}, "must be a finite number"),
        ({"start": {"spawn_probability": float("nan")}}, "must be a finite number"),
        ({"start": {"spawn_probability": "0.1"}}, "must be a finite number"),
        ({"start": {"vehicle_speed_range": 5.0}}, r"end \(the environment's defaults\)\['vehicle_speed_range'\]"),
        ({"end": {"initial_vehicle_count": 10}}, "end must have the keys of start"),
        ({"end_episode": 0}, "end_episode must be an integer >= 1"),
        ({"end_episode": 100.0}, "end_episode must be an integer >= 1"),
        ({"initial_episodes": -1}, "initial_episodes must be an integer >= 0"),
    ],
)
def test_invalid_arguments_raise_at_construction(kwargs, message):
    with pytest.raises(ValueError, match=message):
        DensityCurriculum(**{"start": START, "end_episode": 10, **kwargs})


def test_the_start_values_put_fewer_vehicles_on_the_road_and_take_effect_at_the_next_reset():
    env = gym.make(ENV_ID, config={"task": "straight"})
    counts = {}
    for label, config in (("default", {}), ("start", DensityCurriculum(START, end_episode=10).values(0))):
        env.unwrapped.configure(config)
        counts[label] = []
        for seed in range(5):
            env.reset(seed=seed)
            counts[label].append(len(env.unwrapped.road.vehicles) - 1)  # all but the ego
    assert counts["start"] == [2] * 5
    assert min(counts["default"]) > 5
    # Mid-episode, a new spawn probability waits for the next reset
    env.unwrapped.configure({"initial_vehicle_count": 0, "spawn_probability": 0.0})
    env.reset(seed=0)
    env.unwrapped.configure({"spawn_probability": 1.0})
    for _ in range(5):
        env.step(np.zeros(2, np.float32))
    assert len(env.unwrapped.road.vehicles) == 1
    env.reset(seed=0)
    env.step(np.zeros(2, np.float32))
    assert len(env.unwrapped.road.vehicles) == 2
    env.close()


class ResetRecorder(gym.Wrapper):
    """Records the density configuration of every reset."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.configs = []

    def reset(self, **kwargs):
        config = self.env.unwrapped.config
        self.configs.append({key: config[key] for key in START})
        return self.env.reset(**kwargs)


def test_learn_runs_every_episode_with_its_scheduled_values():
    monitor = Monitor(gym.make(ENV_ID, config={"duration": 1.0}))
    env = ResetRecorder(monitor)
    model = DSAC("MlpPolicy", env, learning_starts=10, batch_size=8, policy_kwargs={"net_arch": [8]}, seed=0)
    model.set_logger(configure_logger(None, ["csv"]))
    curriculum = DensityCurriculum(START, end_episode=8)
    model.learn(60, callback=curriculum)
    episodes = len(monitor.get_episode_rewards())
    assert curriculum.episodes == episodes == model._episode_num >= 12  # 5 steps per episode at most
    # the reset of learn()'s setup (the environment's defaults), then episodes 0, 1, ... with the schedule's values
    assert env.configs[0] == {"initial_vehicle_count": 10, "spawn_probability": 0.1}
    assert env.configs[1:] == [curriculum.values(k) for k in range(episodes + 1)]
    assert env.configs[1] == START
    logged = model.logger.name_to_value
    assert logged["curriculum/episodes"] == episodes
    assert logged["curriculum/initial_vehicle_count"] == 10
    # a second learn() goes on from the count of the first: the end values, no reset
    model.learn(10, callback=DensityCurriculum(START, end_episode=8), reset_num_timesteps=False)
    assert env.configs[-1] == {"initial_vehicle_count": 10, "spawn_probability": 0.1}
    # rl-zoo3 resumes (-i) with a count of 0: initial_episodes tells the curriculum where the run is
    before = len(env.configs)
    resumed = DensityCurriculum(START, end_episode=8, initial_episodes=4)
    model.learn(10, callback=resumed)
    assert resumed.episodes > 4
    assert env.configs[before + 1 :] == [resumed.values(k) for k in range(4, resumed.episodes + 1)]
    assert env.configs[before + 1]["initial_vehicle_count"] == 6
    env.close()


def test_rl_zoo3_builds_it_from_a_yaml_entry():
    entry = {"sb3_usdc.common.curriculum.DensityCurriculum": {"start": START, "end_episode": 800}}
    (callback,) = get_callback_list({"callback": [entry]})
    assert isinstance(callback, DensityCurriculum)
    assert callback.values(400) == pytest.approx({"initial_vehicle_count": 6, "spawn_probability": 0.06})
