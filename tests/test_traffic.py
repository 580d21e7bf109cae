"""Junction geometry, the junction traffic model and the scripted drivers."""

import gymnasium as gym
import numpy as np
import pytest
from highway_env.vehicle.objects import Obstacle

from sb3_usdc.envs import ENV_ID, register_envs
from sb3_usdc.envs.drivers import LaneFollower, RuleBasedExpert
from sb3_usdc.envs.junction import JunctionMap
from sb3_usdc.envs.road import make_network, route_for
from sb3_usdc.envs.traffic import JunctionIDMVehicle, idm_acceleration, zone_conflict


def make_env(**config) -> gym.Env:
    register_envs()
    return gym.make(ENV_ID, config=config)


@pytest.fixture(scope="module")
def junction() -> JunctionMap:
    return JunctionMap(make_network())


def run(env: gym.Env, driver, seed: int) -> dict:
    obs, info = env.reset(seed=seed)
    done = False
    while not done:
        obs, _, terminated, truncated, info = env.step(driver.predict(obs)[0])
        done = terminated or truncated
    return info


def test_route_projection_matches_every_path(junction):
    points = np.random.default_rng(0).uniform(-40.0, 40.0, (64, 2))
    arcs, distances = junction.project_all(points)
    for row, key in enumerate(junction.keys):
        path = junction.paths[key]
        arc, offset, _ = path.project(points)
        np.testing.assert_allclose(arcs[row], arc)
        np.testing.assert_allclose(distances[row], np.abs(offset))
        # a point on the path projects onto itself
        on_path = path.point_at(np.array([10.0, path.box_entry + 3.0, path.length - 5.0]))
        np.testing.assert_allclose(path.project(on_path)[0], [10.0, path.box_entry + 3.0, path.length - 5.0], atol=1e-6)


def test_conflict_zones(junction):
    ego_straight = tuple(route_for(0, "straight", 0))
    crossing = tuple(route_for(1, "straight", 0))
    parallel = tuple(route_for(0, "straight", 1))
    oncoming = tuple(route_for(2, "straight", 0))
    assert junction.zone(ego_straight, crossing) is not None and junction.zone(crossing, ego_straight) is not None
    assert junction.zone(ego_straight, parallel) is None  # adjacent lanes, 4 m apart
    assert junction.zone(ego_straight, oncoming) is None  # opposite directions on their own lanes
    assert all((b, a) in junction.zones for a, b in junction.zones)
    enter, leave = junction.zone(ego_straight, crossing)
    path = junction.paths[ego_straight]
    assert path.box_entry <= enter < leave <= path.box_exit
    assert {tuple(k) for k in junction.possible_routes(("o0", "ir0", 0))} == {
        tuple(route_for(0, "left", 0)),
        tuple(route_for(0, "straight", 0)),
    }


def test_zone_conflict_timing(junction):
    ego = junction.paths[tuple(route_for(0, "straight", 0))]
    foe = junction.paths[tuple(route_for(1, "straight", 0))]
    # stopped at the line: a foe 10 m before its box entry at 10 m/s conflicts, one 150 m away does not
    assert zone_conflict(junction, ego, ego.box_entry - 3.0, 0.0, foe, foe.box_entry - 10.0, 10.0)
    assert not zone_conflict(junction, ego, ego.box_entry - 3.0, 0.0, foe, foe.box_entry - 150.0, 10.0)
    # a foe that has left the zone is no conflict
    assert not zone_conflict(junction, ego, ego.box_entry - 3.0, 0.0, foe, foe.box_exit + 20.0, 10.0)


def test_no_vehicle_ever_reverses_and_towed_wrecks():
    env = make_env(policy_frequency=5, crash_clear_time=1.0)
    base = env.unwrapped
    for seed in range(3):
        env.reset(seed=seed)
        for _ in range(60):
            env.step(np.array([-1.0, 0.0]))
            assert all(v.speed >= 0.0 for v in base.road.vehicles)
    others = [v for v in base.road.vehicles if v is not base.vehicle]
    wreck = others[0]
    wreck.crashed = True
    env.step(np.array([-1.0, 0.0]))
    assert wreck in base.road.vehicles
    for _ in range(5):
        env.step(np.array([-1.0, 0.0]))
    assert wreck not in base.road.vehicles


def test_traffic_stops_for_a_stopped_ego_in_the_box():
    env = make_env(task="straight", initial_vehicle_count=0, spawn_probability=0.0, policy_frequency=10)
    base = env.unwrapped
    env.reset(seed=0)
    ego = base.vehicle
    ego_path = base.junction.paths[ego.route_key]
    route = route_for(1, "straight", 0)
    # park the ego across the major road, where the two routes cross, then send a vehicle with the right of way at it
    enter, leave = base.junction.zone(ego.route_key, tuple(route))
    ego.position = ego_path.point_at(np.array([0.5 * (enter + leave)]))[0]
    ego.speed = 0.0
    ego.on_state_update()
    other = JunctionIDMVehicle.make_on_lane(base.road, route[0], longitudinal=50.0, speed=10.0)
    other.route, other.route_key = list(route), tuple(route)
    base.road.vehicles.insert(0, other)
    for _ in range(100):
        info = env.step(np.array([-1.0, 0.0]))[-1]
        assert not info["crashed"]
    gap, _ = base.road.traffic.leader(other)
    assert other.speed < 1.0 and 1.0 < gap < 5.0 and not other.crashed  # creeping up to the IDM's jam distance


def test_minor_road_vehicle_yields_at_its_stop_line():
    env = make_env(task="right", initial_vehicle_count=0, spawn_probability=0.0, policy_frequency=10)
    base = env.unwrapped
    env.reset(seed=0)
    base.vehicle.position = np.array([200.0, 200.0])  # out of the way
    major = route_for(1, "straight", 0)
    minor = route_for(2, "straight", 0)
    priority = JunctionIDMVehicle.make_on_lane(base.road, major[0], longitudinal=70.0, speed=10.0)
    yielding = JunctionIDMVehicle.make_on_lane(base.road, minor[0], longitudinal=85.0, speed=8.0)
    for vehicle, route in ((priority, major), (yielding, minor)):
        vehicle.route, vehicle.route_key = list(route), tuple(route)
        base.road.vehicles.insert(0, vehicle)
    path = base.junction.paths[tuple(minor)]
    yielded, closest = False, np.inf
    for _ in range(100):
        env.step(np.array([0.0, 0.0]))
        yielded |= base.road.traffic.is_yielding(yielding)
        closest = min(closest, float(np.linalg.norm(priority.position - yielding.position)))
        assert not (priority.crashed or yielding.crashed)
    assert yielded and closest > 6.0  # it slowed at its stop line and let the priority vehicle pass well clear
    assert priority.speed > 9.0  # which never had to brake for it
    assert path.project(yielding.position[None])[0][0] > path.box_exit  # and went once the major road was clear


@pytest.mark.parametrize("task", ["left", "straight", "right"])
def test_expert_arrives_on_an_empty_road(task):
    env = make_env(task=task, initial_vehicle_count=0, spawn_probability=0.0, policy_frequency=10)
    info = run(env, RuleBasedExpert(env), seed=1)
    assert info["arrived"]


def test_expert_in_traffic_and_predict_interface():
    env = make_env(task="straight", policy_frequency=10)
    expert = RuleBasedExpert(env)
    obs, _ = env.reset(seed=3)
    action, state = expert.predict(obs)
    assert action.shape == (2,) and action.dtype == np.float32 and state is None and np.all(np.abs(action) <= 1.0)
    assert expert.predict(obs[None])[0].shape == (1, 2)
    outcomes = [run(env, expert, seed) for seed in range(6)]
    assert sum(info["arrived"] for info in outcomes) >= 5 and not any(info["crashed"] for info in outcomes)


def test_lane_follower_stops_and_stays():
    env = make_env(task="straight", initial_vehicle_count=0, spawn_probability=0.0, policy_frequency=10, duration=8.0)
    follower = LaneFollower(env, stop_at="line")
    info = run(env, follower, seed=0)
    base = env.unwrapped
    path = base.junction.paths[base.vehicle.route_key]
    arc = path.project(base.vehicle.position[None])[0][0]
    assert info["frozen"] and info["speed"] < 0.1 and arc + base.vehicle.LENGTH / 2 <= path.box_entry
    with pytest.raises(ValueError, match="stop_at"):
        LaneFollower(env, stop_at="kerb")


def test_return_ordering_success_frozen_collision():
    """A success scores far above waiting out the clock, and waiting above a collision (docs/environment.md)."""
    returns = {}
    env = make_env(task="straight", policy_frequency=10)
    for name, driver in (("success", RuleBasedExpert(env)), ("frozen", LaneFollower(env, stop_at="line"))):
        obs, _ = env.reset(seed=5)
        total, done = 0.0, False
        while not done:
            obs, reward, terminated, truncated, info = env.step(driver.predict(obs)[0])
            total, done = total + reward, terminated or truncated
        assert info["arrived"] if name == "success" else info["frozen"]
        returns[name] = total
    # a collision: drive into an obstacle in the ego's lane just before the box
    env.reset(seed=5)
    base = env.unwrapped
    base.road.objects.append(Obstacle(base.road, base.road.network.get_lane(base.vehicle.lane_index).position(97.0, 0.0)))
    total, done = 0.0, False
    follower = LaneFollower(env, speed=10.0)
    obs = None
    while not done:
        obs, reward, terminated, truncated, info = env.step(follower.predict(obs)[0])
        total, done = total + reward, terminated or truncated
    assert info["crashed"]
    returns["collision"] = total
    assert returns["success"] > returns["frozen"] + 100.0
    assert returns["frozen"] > returns["collision"]
    assert returns["frozen"] < 0.0


def test_idm_acceleration_by_hand():
    # free road: a (1 - (v / v0)^delta)
    assert idm_acceleration(5.0, 10.0, np.inf, 0.0, 2.0, 3.0, 2.0, 1.5) == pytest.approx(2.0 * (1 - 0.5**4))
    # standing behind a standing leader at the jam distance: s* = s0, so a (1 - 0) - a (s0 / s0)^2 = 0
    assert idm_acceleration(0.0, 10.0, 2.0, 0.0, 2.0, 3.0, 2.0, 1.5) == pytest.approx(0.0)
    # v = 10, v_lead = 5, s = 20: s* = 2 + 15 + 10 * 5 / (2 sqrt(6)) = 27.206...
    desired = 2.0 + 15.0 + 50.0 / (2 * np.sqrt(6.0))
    expected = 2.0 * (1 - 1.0) - 2.0 * (desired / 20.0) ** 2
    assert idm_acceleration(10.0, 10.0, 20.0, 5.0, 2.0, 3.0, 2.0, 1.5) == pytest.approx(expected)


def yield_counts(share: float, seed: int = 3, steps: int = 60) -> tuple[int, int]:
    """(vehicle-steps spent yielding, vehicles that do not yield) of a waiting ego's episode with ``yielding_share``."""
    env = make_env(yielding_share=share, policy_frequency=10, initial_vehicle_count=14, spawn_probability=0.2)
    env.reset(seed=seed)
    base = env.unwrapped
    yielding, non_yielding = 0, set()
    for _ in range(steps):
        env.step(np.array([-1.0, 0.0]))  # the ego brakes and waits before the box
        others = [v for v in base.road.vehicles if v is not base.vehicle]
        yielding += sum(base.road.traffic.is_yielding(v) for v in others)
        non_yielding |= {id(v) for v in others if not v.yields}
    env.close()
    return yielding, len(non_yielding)


def test_yielding_share_makes_vehicles_that_never_give_way():
    yielding, non_yielding = yield_counts(1.0)
    assert yielding > 0 and non_yielding == 0  # the default: everybody gives way where the rules say
    yielding, non_yielding = yield_counts(0.0)
    assert yielding == 0 and non_yielding > 0
    with pytest.raises(ValueError, match="yielding_share must be in"):
        make_env(yielding_share=1.5)
    with pytest.raises(ValueError, match="needs traffic_model 'junction'"):
        make_env(yielding_share=0.5, traffic_model="highway-env")
