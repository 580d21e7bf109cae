"""The ``major_road`` option: which road has the right of way, and traffic that gives way to an ego holding it."""

import gymnasium as gym
import numpy as np
import pytest

from sb3_usdc.envs import ENV_ID, register_envs
from sb3_usdc.envs.drivers import LaneFollower
from sb3_usdc.envs.road import MAJOR_ROADS, make_network, route_for
from sb3_usdc.envs.traffic import JunctionIDMVehicle


def box_priorities(network) -> dict[int, tuple[int, int]]:
    """(straight, left) priorities of the box lanes of every arm."""
    return {
        arm: (
            network.get_lane(route_for(arm, "straight", 0)[1]).priority,
            network.get_lane(route_for(arm, "left", 0)[1]).priority,
        )
        for arm in range(4)
    }


def test_major_road_sets_the_priorities():
    assert box_priorities(make_network()) == {0: (1, 0), 1: (3, 2), 2: (1, 0), 3: (3, 2)}  # highway-env's, the default
    assert box_priorities(make_network(major_road="ego")) == {0: (3, 2), 1: (1, 0), 2: (3, 2), 3: (1, 0)}
    assert box_priorities(make_network(major_road="none")) == {arm: (1, 0) for arm in range(4)}
    assert set(MAJOR_ROADS) == {"crossing", "ego", "none"}
    with pytest.raises(ValueError, match="unknown major_road 'side'"):
        make_network(major_road="side")


def test_major_road_config_is_checked_and_rebuilds_the_junction():
    register_envs()
    with pytest.raises(ValueError, match="unknown major_road"):
        gym.make(ENV_ID, config={"major_road": "minor"})
    env = gym.make(ENV_ID, config={"task": "straight"})
    env.reset(seed=0)
    ego_priority = env.unwrapped.junction.paths[env.unwrapped.vehicle.route_key].priority
    env.unwrapped.configure({"major_road": "ego"})
    env.reset(seed=0)
    assert (ego_priority, env.unwrapped.junction.paths[env.unwrapped.vehicle.route_key].priority) == (1, 3)


def cross_at_the_ego(major_road: str) -> tuple[dict, bool]:
    """A never-yielding ego (8 m/s, straight, 30 m before its line) and a car on the crossing road (10 m/s, 35 m
    before its line) that would meet it in the box: the episode's last info and whether the car ever yielded."""
    register_envs()
    config = {"task": "straight", "initial_vehicle_count": 0, "spawn_probability": 0.0, "policy_frequency": 10}
    config.update(major_road=major_road, ego_longitudinal_range=[70.0, 70.0], ego_speed_range=[8.0, 8.0])
    env = gym.make(ENV_ID, config=config)
    obs, _ = env.reset(seed=0)
    base = env.unwrapped
    route = route_for(1, "straight", 0)
    crossing = JunctionIDMVehicle.make_on_lane(base.road, route[0], longitudinal=65.0, speed=10.0)
    crossing.route, crossing.route_key = list(route), tuple(route)
    base.road.vehicles.insert(0, crossing)
    driver, yielded = LaneFollower(env), False
    for _ in range(100):
        obs, _, terminated, truncated, info = env.step(driver.predict(obs)[0])
        yielded |= base.road.traffic.is_yielding(crossing)
        if terminated or truncated:
            break
    return info, yielded


def test_a_minor_road_car_yields_at_its_stop_line_to_an_approaching_ego_on_the_major_road():
    info, yielded = cross_at_the_ego("ego")
    assert yielded and info["arrived"] and not info["crashed"]


def test_by_default_the_major_road_car_does_not_give_way_to_an_approaching_ego():
    info, yielded = cross_at_the_ego("crossing")
    assert not yielded and info["crashed"]
    info, yielded = cross_at_the_ego("none")  # equal priorities: the car arrives first and keeps its right of way
    assert not yielded and info["crashed"]


def test_the_default_is_the_crossing_road():
    register_envs()
    env = gym.make(ENV_ID)
    assert env.unwrapped.config["major_road"] == "crossing"
    env.reset(seed=3)
    assert box_priorities(env.unwrapped.road.network) == box_priorities(make_network())
    assert np.isclose(env.unwrapped.junction.paths[tuple(route_for(1, "straight", 0))].priority, 3)
