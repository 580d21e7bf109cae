"""Tests of the unsignalized intersection environment (sb3_usdc/envs)."""

import copy
import importlib.metadata
import os
import warnings

import gymnasium as gym
import numpy as np
import pytest
from highway_env.envs.common.abstract import AbstractEnv
from highway_env.road.road import RoadNetwork
from highway_env.vehicle.kinematics import Vehicle
from stable_baselines3.common.env_checker import check_env

from sb3_usdc.envs import ENV_ID, ObservationLayout, UnsignalizedIntersectionEnv, fast_paths, register_envs
from sb3_usdc.envs.action import IntersectionAction
from sb3_usdc.envs.fast_paths import FastRoadNetwork
from sb3_usdc.envs.observation import IntersectionObservation
from sb3_usdc.envs.road import DrivableArea, IntersectionRoad, make_network, route_for
from sb3_usdc.envs.traffic import CIRCLE_RADIUS, JunctionIDMVehicle
from sb3_usdc.envs.vehicles import IntersectionIDMVehicle
from sb3_usdc.scene import Scene

register_envs()


def make_env(**config) -> UnsignalizedIntersectionEnv:
    return gym.make(ENV_ID, config=config).unwrapped


def rollout(env: gym.Env, seed: int, steps: int) -> tuple[list, list]:
    """Fixed-seed rollout with fixed pseudo-random actions, resetting (unseeded) at episode ends."""
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    observations, transitions = [obs], []
    for _ in range(steps):
        action = rng.uniform([-0.3, -0.2], [1.0, 0.2])
        obs, reward, terminated, truncated, info = env.step(action)
        observations.append(obs)
        transitions.append((reward, terminated, truncated, info["crashed"], info["arrived"], info["rewards"]))
        if terminated or truncated:
            obs, _ = env.reset()
            observations.append(obs)
    return observations, transitions


def test_registration_and_spaces():
    register_envs()  # idempotent
    env = gym.make(ENV_ID, config={"n_vehicles": 6, "n_waypoints": 4})
    obs, info = env.reset(seed=0)
    layout = env.unwrapped.observation_layout
    assert layout == ObservationLayout(n_vehicles=6, n_waypoints=4)
    assert obs.shape == (layout.size,) and obs.dtype == np.float32
    assert env.observation_space.contains(obs)
    assert env.action_space.shape == (2,)
    blocks = layout.split(obs)
    assert blocks["ego"][0] == 1.0
    assert blocks["task"].sum() == 1.0
    np.testing.assert_array_equal(blocks["control"], 0.0)
    for key in ("crashed", "arrived", "frozen", "task", "speed", "is_success"):
        assert key in info
    action_space = env.action_space
    env.reset(seed=1)
    assert env.action_space is action_space  # not rebuilt at reset, so seeding it works


def test_check_env():
    check_env(gym.make(ENV_ID), warn=True)


def test_highway_env_contract():
    # AbstractEnv's reset and step run unchanged, on the env's observation and action types and reward/end hooks
    assert UnsignalizedIntersectionEnv.reset is AbstractEnv.reset and UnsignalizedIntersectionEnv.step is AbstractEnv.step
    env = make_env()
    obs, info = env.reset(seed=9)
    assert isinstance(env.observation_type, IntersectionObservation) and isinstance(env.action_type, IntersectionAction)
    assert env.observation_type.space() == env.observation_space and env.action_type.space() == env.action_space
    assert isinstance(env.vehicle, env.action_type.vehicle_class)
    np.testing.assert_array_equal(env.observation_type.observe(), obs)
    assert info["rewards"] == {} and not env._is_terminated() and not env._is_truncated()
    action = np.array([0.3, -0.1])
    obs, reward, terminated, truncated, info = env.step(action)
    assert reward == env._reward(action) == sum(env._rewards(action).values())
    assert info == env._info(obs, action)
    assert (terminated, truncated) == (env._is_terminated(), env._is_truncated())


def test_action_space_seed_leaves_episodes_unchanged():
    # highway-env's reset samples the action space for its info; that draws on the space's own generator only
    envs = [make_env(), make_env()]
    envs[1].action_space.seed(123)
    firsts = [rollout(env, seed=2, steps=15) for env in envs]
    np.testing.assert_array_equal(np.array(firsts[0][0]), np.array(firsts[1][0]))
    assert firsts[0][1] == firsts[1][1]


def test_bad_config_raises():
    with pytest.raises(ValueError, match="'left', 'straight', 'right', 'random'"):
        make_env(task="u-turn")
    with pytest.raises(ValueError, match="must divide"):
        make_env(simulation_frequency=15, policy_frequency=10)
    env = make_env()
    with pytest.raises(ValueError, match="unknown task"):
        env.reset(options={"config": {"task": "backwards"}})


def test_unknown_config_key_raises():
    typo = r"unknown configuration key.*'initial_vehicles_count' \(did you mean 'initial_vehicle_count'\?\)"
    with pytest.raises(ValueError, match=typo):
        make_env(initial_vehicles_count=3)
    env = make_env()
    with pytest.raises(ValueError, match=typo):
        env.reset(options={"config": {"initial_vehicles_count": 3}})
    with pytest.raises(ValueError, match=r"'spawn_probabilty' \(did you mean 'spawn_probability'\?\)"):
        env.configure({"task": "left", "spawn_probabilty": 0.5})
    assert env.config["task"] == "random" and "spawn_probabilty" not in env.config  # left unchanged
    with pytest.raises(ValueError, match=r"'observation' \(highway-env's observation and action factories"):
        env.configure({"observation": {"type": "Kinematics"}})
    # highway-env's own keys are configuration keys too
    env.configure({"scaling": 4.0, "show_trajectories": False, "real_time_rendering": False, "offscreen_rendering": True})
    assert env.reset(seed=0)[0].shape == env.observation_space.shape


def test_seeding_reproduces_episodes():
    first = rollout(make_env(), seed=3, steps=30)
    second = rollout(make_env(), seed=3, steps=30)
    np.testing.assert_array_equal(np.array(first[0]), np.array(second[0]))
    assert first[1] == second[1]
    other = make_env().reset(seed=4)[0]
    assert not np.array_equal(other, first[0][0])


@pytest.mark.parametrize("policy_frequency, connected_lanes", [(5, False), (10, False), (5, True)])
def test_fast_paths_match_plain_paths(policy_frequency, connected_lanes):
    config = {"policy_frequency": policy_frequency, "neighbour_vehicles_connected_lanes": connected_lanes}
    fast = rollout(make_env(fast_paths=True, **config), seed=11, steps=40)
    plain = rollout(make_env(fast_paths=False, **config), seed=11, steps=40)
    np.testing.assert_array_equal(np.array(fast[0]), np.array(plain[0]))
    assert fast[1] == plain[1]


def test_closest_lane_matches_stock():
    fast, stock = make_network(FastRoadNetwork), make_network(RoadNetwork)
    rng = np.random.default_rng(0)
    for _ in range(300):
        position = rng.uniform(-60, 60, size=2)
        heading = rng.uniform(-np.pi, np.pi)
        assert fast.get_closest_lane_index(position, heading) == stock.get_closest_lane_index(position, heading)
    # exact ties: the shared start of the box lanes
    lane = stock.get_lane(("o0", "ir0", 1))
    end = lane.position(lane.length, 0)
    assert fast.get_closest_lane_index(end, lane.heading_at(0)) == stock.get_closest_lane_index(end, lane.heading_at(0))


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_action_raises(bad):
    env = make_env()
    env.reset(seed=0)
    position, speed = env.vehicle.position.copy(), env.vehicle.speed
    with pytest.raises(ValueError, match="must be finite"):
        env.step(np.array([0.2, bad]))
    np.testing.assert_array_equal(env.vehicle.position, position)
    assert env.vehicle.speed == speed and np.isfinite(env.step(np.array([0.2, 0.0]))[0]).all()


def test_fast_paths_run_in_this_suite():
    assert importlib.metadata.version("highway-env") in fast_paths.MIRRORED_VERSIONS  # the fast paths run in this suite
    env = make_env()
    assert env.use_fast_paths and isinstance(env.road, fast_paths.FastIntersectionRoad)


@pytest.fixture
def other_highway_env_version(monkeypatch):
    """Pretend that highway-env 1.13.0 is installed (fast_paths_available() is cached per process: cleared around)."""
    real_version = importlib.metadata.version
    monkeypatch.setattr(importlib.metadata, "version", lambda name: "1.13.0" if name == "highway-env" else real_version(name))
    fast_paths.fast_paths_available.cache_clear()
    yield
    fast_paths.fast_paths_available.cache_clear()


def test_fast_paths_fall_back_on_another_highway_env_version(other_highway_env_version):
    with pytest.warns(UserWarning, match="highway-env 1.13.0 is installed: running the stock highway-env code paths"):
        env = make_env(fast_paths=True)
    assert not env.use_fast_paths and type(env.road) is IntersectionRoad and type(env.road.network) is RoadNetwork
    assert all(type(v) is JunctionIDMVehicle for v in env.road.vehicles if v is not env.vehicle)  # stock IDM code
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # warned once per process
        fallback = rollout(make_env(fast_paths=True), seed=11, steps=15)
    plain = rollout(make_env(fast_paths=False), seed=11, steps=15)
    np.testing.assert_array_equal(np.array(fallback[0]), np.array(plain[0]))
    assert fallback[1] == plain[1]


def test_ego_follows_e23():
    env = make_env(initial_vehicle_count=0, spawn_probability=0.0, simulation_frequency=10, policy_frequency=5)
    env.reset(seed=0)
    scene = env.scene()
    x, y, v, phi = scene.ego_state
    action = np.array([0.5, 0.3])
    a, delta = scene.to_physical(action)
    env.step(action)
    dt = 0.1
    for _ in range(2):  # two frames of E23 with dt = 1 / simulation_frequency
        x, y, v, phi = x + dt * v * np.cos(phi), y + dt * v * np.sin(phi), v + dt * a, phi + dt * v * np.tan(delta) / 3.0
    np.testing.assert_allclose(env.scene().ego_state, [x, y, v, phi], atol=1e-12)


def test_ego_prediction_matches_stock_deepcopy():
    env = make_env()
    env.reset(seed=1)
    env.step(np.array([0.2, 0.5]))
    times = np.arange(0.25, 2.25, 0.25)
    fast = env.vehicle.predict_constant_steering(times)
    stock = Vehicle.predict_trajectory_constant_speed(env.vehicle, times)
    np.testing.assert_array_equal(np.array(fast[0]), np.array(stock[0]))
    assert fast[1] == list(stock[1])


def test_scene_geometry():
    env = make_env()
    env.reset(seed=2)
    scene = env.scene()
    assert isinstance(scene, Scene)
    assert scene.dt == pytest.approx(0.2)
    np.testing.assert_allclose(scene.action_low, [-5.0, -np.pi / 4])
    np.testing.assert_allclose(scene.action_high, [3.0, np.pi / 4])
    assert len(scene.obstacle_centers) % 3 == 0 and len(scene.obstacle_centers) > 0
    # the reference point is the rear axle, 1.5 m behind the rectangle centre
    ego = env.vehicle
    np.testing.assert_allclose(scene.ego_state[:2] + 1.5 * ego.direction, ego.position)
    # the three circles cover the ego rectangle
    corners = ego.polygon()[:4]
    centres = scene.ego_circle_centers()
    assert np.all(np.min(np.linalg.norm(corners[:, None] - centres[None], axis=-1), axis=1) <= scene.ego_radius + 1e-9)
    assert scene.ego_radius == pytest.approx(CIRCLE_RADIUS)
    # boundary points lie on the kerbs, near the ego
    assert len(scene.boundary_points) > 0
    assert np.all(np.linalg.norm(scene.boundary_points - ego.position, axis=1) < 10.0 + 5.0)
    # predictions: a vehicle before the box along each manoeuvre its lane allows, one in or after the box along its route
    predictions, owners = scene.predicted_trajectories()
    assert predictions.shape == (len(scene.prediction_times), len(owners), 2)
    np.testing.assert_array_equal(np.unique(owners), np.arange(len(scene.obstacle_centers)))
    np.testing.assert_allclose(predictions[0], scene.obstacle_centers[owners], atol=0.1)  # tau = 0: where they are
    counts = np.bincount(owners)
    assert set(counts) <= {1, 2} and 2 in counts


def test_drivable_area():
    area = DrivableArea()
    inside = np.array([[0.0, 0.0], [7.9, 50.0], [-50.0, -7.9], [9.0, 9.0]])
    outside = np.array([[8.1, 50.0], [13.0, 13.0], [0.0, 115.0], [30.0, 30.0]])
    assert area.contains(inside).all()
    assert not area.contains(outside).any()
    _, distances = area.closest_points(np.array([[6.0, 50.0], [14.0 - 6.0 / np.sqrt(2) - 1.0, 14.0 - 6.0 / np.sqrt(2) - 1.0]]))
    assert distances[0].min() == pytest.approx(2.0)
    assert distances[1].min() == pytest.approx(np.sqrt(2.0))


def test_arrival_terminates_with_success():
    env = make_env(task="straight", initial_vehicle_count=0, spawn_probability=0.0, ego_speed_range=[8.0, 8.0])
    env.reset(seed=0)
    total = 0.0
    for _ in range(100):
        _, reward, terminated, truncated, info = env.step(np.array([0.25, 0.0]))  # a = -3 + 0.625 * 8 = 0
        total += reward
        if terminated or truncated:
            break
    assert terminated and info["arrived"] and info["is_success"] and not info["crashed"]
    assert info["rewards"]["arrival"] == env.reward_weights["arrived_reward"] == 100.0
    assert reward == pytest.approx(sum(info["rewards"].values()))
    assert 100.0 < total < 400.0


def test_leaving_the_road_is_a_collision():
    env = make_env(task="left", initial_vehicle_count=0, spawn_probability=0.0)
    env.reset(seed=0)
    for _ in range(100):
        *_, terminated, truncated, info = env.step(np.array([0.5, 0.3]))
        if terminated or truncated:
            break
    assert terminated and info["crashed"] and info["offroad"] and not info["is_success"]
    assert info["rewards"]["collision"] == env.reward_weights["collision_reward"] == -250.0


def test_time_limit_truncates_and_freezes():
    env = make_env(duration=1.0, initial_vehicle_count=0, spawn_probability=0.0)
    env.reset(seed=0)
    for k in range(5):
        _, _, terminated, truncated, info = env.step(np.array([-1.0, 0.0]))
        assert not terminated
        assert truncated == (k == 4) == info["frozen"]


def test_observation_blocks_are_consistent():
    env = make_env(task="right")
    obs, _ = env.reset(seed=5)
    blocks = env.observation_layout.split(obs)
    np.testing.assert_array_equal(blocks["task"], [0.0, 0.0, 1.0])
    present = blocks["vehicles"][:, 0] == 1.0
    assert present.any()
    # absent slots are all zero, present slots come first and are sorted by distance
    assert np.all(blocks["vehicles"][~present] == 0.0)
    distances = np.linalg.norm(blocks["vehicles"][present, 1:3], axis=1)
    assert np.all(np.diff(distances) >= -1e-6)
    # waypoints are ahead of the ego, spaced by 3 m (0.06 in units of 50 m)
    steps = np.linalg.norm(np.diff(blocks["waypoints"], axis=0), axis=1)
    np.testing.assert_allclose(steps, 3.0 / 50.0, atol=1e-3)  # chords of the turn arcs are slightly shorter
    obs, *_ = env.step(np.array([0.4, -0.6]))
    np.testing.assert_allclose(env.observation_layout.split(obs)["control"], [0.4, -0.6], atol=1e-6)


def test_reward_terms():
    env = make_env()
    env.reset(seed=6)
    _, reward, _, _, info = env.step(np.array([0.0, 0.0]))
    terms = info["rewards"]
    assert set(terms) == {"collision", "arrival", "reference", "action", "destination", "safety"}
    assert reward == pytest.approx(sum(terms.values()))
    assert 0.0 < terms["reference"] <= 3.0
    assert terms["safety"] <= 0.0 and terms["destination"] <= 0.0 and terms["action"] <= 0.0


@pytest.mark.parametrize("weight", [0.1, 1.0])
def test_destination_reward_weight(weight):
    # r_des = -w_des * d_des^2 with d_des = remaining route / route at reset (E33c with the weight of docs/environment.md)
    env = make_env(destination_reward_weight=weight)
    env.reset(seed=6)
    _, _, _, _, info = env.step(np.array([0.0, 0.0]))
    d_des = env.unwrapped.measurements.remaining / env.unwrapped.initial_remaining
    assert 0.9 < d_des <= 1.0
    assert info["rewards"]["destination"] == pytest.approx(-weight * d_des**2)


@pytest.mark.parametrize("weight", [-0.1, float("nan"), float("inf")])
def test_destination_reward_weight_is_checked(weight):
    with pytest.raises(ValueError, match="destination_reward_weight"):
        make_env(destination_reward_weight=weight).reset(seed=0)


def test_waiting_scores_above_a_collision():
    # a stopped ego on its route must not lose more per episode than a collision costs (docs/environment.md)
    env = make_env()
    env.reset(seed=6)
    total, steps = 0.0, 0
    for _ in range(30):
        _, reward, terminated, truncated, info = env.step(np.array([-1.0, 0.0]))
        total += reward - info["rewards"]["safety"]  # traffic may pass close by; the sign of the rest is the point
        steps += 1
        if terminated or truncated:
            break
    per_step = total / steps
    horizon = env.unwrapped.config["duration"] * env.unwrapped.config["policy_frequency"]
    assert per_step * horizon > env.unwrapped.reward_weights["collision_reward"]


def test_reward_presets():
    base = make_env()
    assert base.reward_weights == {"collision_reward": -250.0, "arrived_reward": 100.0, "destination_reward_weight": 1.0}
    paper = make_env(reward_preset="paper")
    assert paper.reward_weights == {"collision_reward": -50.0, "arrived_reward": 50.0, "destination_reward_weight": 1.0}
    mixed = make_env(reward_preset="paper", collision_reward=-100)
    assert mixed.reward_weights["collision_reward"] == -100.0 and mixed.reward_weights["arrived_reward"] == 50.0
    with pytest.raises(ValueError, match="reward_preset"):
        make_env(reward_preset="literal")


@pytest.mark.parametrize("driver", [None, "dummy", ""])
def test_render_rgb_array_draws_under_any_video_driver(monkeypatch, driver):
    # highway-env alone draws nothing under "dummy" and fails under "" (read as "windows"): the env's viewer is made
    # on SDL's offscreen driver, and SDL_VIDEODRIVER is left as it was
    if driver is None:
        monkeypatch.delenv("SDL_VIDEODRIVER", raising=False)
    else:
        monkeypatch.setenv("SDL_VIDEODRIVER", driver)
    env = gym.make(ENV_ID, render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (600, 600, 3) and len(np.unique(frame.reshape(-1, 3), axis=0)) > 3  # a blank frame has one colour
    env.step(np.array([1.0, 0.0]))
    assert not np.array_equal(env.render(), frame)
    assert os.environ.get("SDL_VIDEODRIVER") == driver
    env.close()


def test_deepcopy_keeps_stepping():
    env = make_env()
    env.reset(seed=7)
    clone = copy.deepcopy(env)
    a = env.step(np.array([0.1, 0.1]))[0]
    b = clone.step(np.array([0.1, 0.1]))[0]
    np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("fast_paths", [True, False])
def test_surrounding_vehicles_yield_to_the_ego_by_priority(fast_paths):
    env = make_env(
        task="straight", initial_vehicle_count=0, spawn_probability=0.0, fast_paths=fast_paths, traffic_model="highway-env"
    )
    env.reset(seed=0)
    road, ego = env.road, env.vehicle
    lane = road.network.get_lane(("o0", "ir0", 0))
    ego.position, ego.heading, ego.speed = lane.position(98.0, 0.0), lane.heading_at(98.0), 10.0
    ego.on_state_update()
    # a vehicle starting its left turn from the north arm (priority 0) crosses the ego's path (priority 1) within 2 s
    other = IntersectionIDMVehicle.make_on_lane(road, ("ir2", "il3", 0), longitudinal=1.0, speed=8.0)
    other.route = route_for(2, "left", 0)[1:]
    road.vehicles.insert(0, other)
    road.enforce_road_rules()
    assert getattr(other, "is_yielding", False) and other.target_speed == 0


def test_dynamic_bicycle_ego():
    env = make_env(ego_dynamics="dynamic")
    obs, _ = env.reset(seed=8)
    for _ in range(10):
        obs, _, terminated, truncated, _ = env.step(np.array([0.3, 0.05]))
        assert env.observation_space.contains(obs)
        if terminated or truncated:
            break
    scene = env.scene()
    np.testing.assert_allclose(scene.ego_state[:2] + 1.5 * env.vehicle.direction, env.vehicle.position)
    with pytest.raises(ValueError, match="'kinematic', 'dynamic'"):
        make_env(ego_dynamics="magic")


@pytest.mark.slow
@pytest.mark.parametrize("policy_frequency", [5, 10])
def test_fast_paths_match_plain_paths_long(policy_frequency):
    fast = rollout(make_env(fast_paths=True, policy_frequency=policy_frequency), seed=12, steps=600)
    plain = rollout(make_env(fast_paths=False, policy_frequency=policy_frequency), seed=12, steps=600)
    np.testing.assert_array_equal(np.array(fast[0]), np.array(plain[0]))
    assert fast[1] == plain[1]
