"""Junction geometry, the junction traffic model and the scripted drivers."""

import gymnasium as gym
import numpy as np
import pytest
from highway_env.vehicle.objects import Obstacle

from sb3_usdc.envs import ENV_ID, register_envs
from sb3_usdc.envs.drivers import LaneFollower, RuleBasedExpert
from sb3_usdc.envs.junction import TURN_TRACKING_MARGIN, JunctionMap
from sb3_usdc.envs.perception import YAW_RATE_TOLERANCE, YawTracker, clears_path, curvature, route_candidates
from sb3_usdc.envs.road import make_network, route_for
from sb3_usdc.envs.traffic import (
    PATH_HALF_WIDTH,
    PREDICTION_TIMES,
    JunctionIDMVehicle,
    foe_occupancy,
    idm_acceleration,
    path_obstacles,
    zone_conflict,
)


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


def test_in_turn_is_the_box_part_of_a_turning_route(junction):
    left, straight = junction.paths[tuple(route_for(3, "left", 0))], junction.paths[tuple(route_for(3, "straight", 0))]
    assert left.turning and not straight.turning
    arcs = np.array([left.box_entry - 0.1, left.box_entry, left.box_exit, left.box_exit + 0.1])
    assert left.in_turn(arcs).tolist() == [False, True, True, False]
    assert straight.in_turn(arcs).tolist() == [False] * 4


def test_a_circle_beside_a_turning_route_is_in_the_way_only_of_a_widened_test(junction):
    """A stopped circle 2.54 m from a left turn's centre line in the box (session 10's miss by 4 cm): an obstacle for
    the widened test (the ego), none for the plain one; beside a straight route no widening applies."""
    empty = np.zeros((len(PREDICTION_TIMES), 0, 3))
    for route, expected in ((route_for(3, "left", 0), 1), (route_for(3, "straight", 0), 0)):
        path = junction.paths[tuple(route)]
        arc = 0.5 * (path.box_entry + path.box_exit)
        arcs, laterals = np.full((1, 3), arc + 10.0), np.full((1, 3), PATH_HALF_WIDTH + 0.04)
        args = (path, arc, arcs, laterals, np.zeros((1, 2)), np.zeros(1, dtype=bool), empty, empty)
        plain, _ = path_obstacles(*args)
        unset, _ = path_obstacles(*args, widened=np.ones(1, dtype=bool))
        widened, _ = path_obstacles(*args, widened=np.ones(1, dtype=bool), turn_margin=TURN_TRACKING_MARGIN)
        assert np.isinf(plain[0]) and np.isinf(unset[0])
        assert np.isfinite(widened[0]) == bool(expected)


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


def place(base, route: list, front_from_line: float, speed: float) -> JunctionIDMVehicle:
    """A surrounding vehicle on ``route`` with its front ``front_from_line`` past its stop line (m), at ``speed``."""
    path = base.junction.paths[tuple(route)]
    lane, longitudinal = route[0], path.box_entry + front_from_line - JunctionIDMVehicle.LENGTH / 2
    if longitudinal > path.box_entry:
        lane, longitudinal = route[1], longitudinal - path.box_entry
    vehicle = JunctionIDMVehicle.make_on_lane(base.road, lane, longitudinal=longitudinal, speed=speed)
    vehicle.route, vehicle.route_key = list(route), tuple(route)
    base.road.vehicles.insert(0, vehicle)
    return vehicle


def put_ego(base, front_from_line: float, speed: float) -> None:
    """The ego on its route with its front ``front_from_line`` past its stop line (m), at ``speed``."""
    ego = base.vehicle
    path = base.junction.paths[ego.route_key]
    centre = np.array([path.box_entry + front_from_line - ego.LENGTH / 2])
    tangent = path.tangent_at(centre)[0]
    ego.position, ego.heading, ego.speed = path.point_at(centre)[0], float(np.arctan2(tangent[1], tangent[0])), speed
    ego.on_state_update()


def expert_episode(setup, steps: int = 200) -> tuple[dict, np.ndarray, np.ndarray, float]:
    """The expert's left turn on an empty road after ``setup(base)``: last info, its fronts past the stop line and
    speeds per step, and its smallest distance to any other vehicle (m)."""
    env = make_env(task="left", initial_vehicle_count=0, spawn_probability=0.0, policy_frequency=10)
    obs, _ = env.reset(seed=0)
    base = env.unwrapped
    setup(base)
    expert = RuleBasedExpert(env)
    path = base.junction.paths[base.vehicle.route_key]
    fronts, speeds, closest = [], [], np.inf
    for _ in range(steps):
        obs, _, terminated, truncated, info = env.step(expert.predict(obs)[0])
        ego = base.vehicle
        fronts.append(path.project(ego.position[None])[0][0] + ego.LENGTH / 2 - path.box_entry)
        speeds.append(ego.speed)
        others = [v for v in base.road.vehicles if v is not ego]
        closest = min([closest] + [float(np.linalg.norm(v.position - ego.position)) for v in others])
        if terminated or truncated:
            break
    return info, np.array(fronts), np.array(speeds), closest


def test_expert_waits_inside_the_box_just_before_the_first_conflict_zone():
    """A stream on the major road: the expert creeps 2.5 m past its stop line (0.5 m before the first conflict zone of
    the left turn, clear of every route) and waits there, then turns in time (issue 17, item 5). The rule before
    waited 0.5 m before the line and timed out."""

    def stream(base):
        for front in (-20.0, -45.0, -70.0, -95.0):  # 2.8 s apart: no gap for a left turn from a standstill
            place(base, route_for(1, "straight", 0), front, 9.0)

    info, fronts, speeds, closest = expert_episode(stream)
    stopped = fronts[speeds < 0.1]
    assert len(stopped) and np.all((stopped > 2.0) & (stopped < 3.0))
    assert info["arrived"] and not info["crashed"] and closest > 5.0


def test_expert_takes_a_gap_at_full_throttle_and_times_its_arrival():
    """Rolling towards the box at 8 m/s, 25 m before it, with one car on the major road at 9 m/s: 47.5 m before its
    line the expert turns in front of it without slowing (its full-throttle crossing clears the zone), 22.5 m before
    it brakes just enough to arrive behind it and crosses without stopping. The rule before slowed to 0.7 and 4.0 m/s
    and arrived 5.5 s and 1 s later."""
    for distance, lowest, arrival in ((47.5, 7.5, 8.0), (22.5, 5.0, 9.5)):

        def one_car(base, distance=distance):
            put_ego(base, -25.0, 8.0)
            place(base, route_for(1, "straight", 0), -distance, 9.0)

        info, _, speeds, closest = expert_episode(one_car)
        assert info["arrived"] and not info["crashed"] and closest > 4.0
        assert speeds.min() > lowest and len(speeds) / 10.0 < arrival


def test_expert_expects_a_car_waiting_at_its_line_to_give_way_once_it_is_in_the_box():
    """The oncoming car (minor road, it has the right of way over a left turn) waits at its stop line: with the ego
    inside the box it gives way (the traffic: nobody pulls out in front of a car that is crossing), so the expert
    goes; from its stop line it does not count on that. Closed loop: the car waits until the ego has passed."""
    env = make_env(task="left", initial_vehicle_count=0, spawn_probability=0.0, policy_frequency=10)
    obs, _ = env.reset(seed=0)
    base = env.unwrapped
    expert = RuleBasedExpert(env)
    oncoming = place(base, route_for(2, "straight", 0), -0.5, 0.0)
    put_ego(base, -0.5, 0.0)
    assert expert.plan(expert.ego_arc(), 0.0, [oncoming], 10.0) is None  # at its stop line: it waits
    put_ego(base, expert.wait_front() - expert.path.box_entry, 0.0)
    assert expert.plan(expert.ego_arc(), 0.0, [oncoming], 10.0) == np.inf  # at the waiting point: it goes
    yielded, closest = False, np.inf
    for _ in range(80):
        obs, _, terminated, _, info = env.step(expert.predict(obs)[0])
        yielded |= base.road.traffic.is_yielding(oncoming)
        closest = min(closest, float(np.linalg.norm(oncoming.position - base.vehicle.position)))
        assert not info["crashed"]
        if terminated:
            break
    assert info["arrived"] and yielded and closest > 5.0


def test_expert_expects_a_crossing_car_to_keep_its_speed():
    """A car crossing the box at 6 m/s ahead of the waiting ego: the traffic's own estimate (it speeds up to the
    limit) has it gone in time for the ego's full-throttle crossing, as the rule before assumed; at its own speed it
    is not (census seed 20067: the ego then braked for it in the box and was hit by the next stream). The expert
    waits."""
    env = make_env(task="left", initial_vehicle_count=0, spawn_probability=0.0, policy_frequency=10)
    env.reset(seed=0)
    base = env.unwrapped
    expert = RuleBasedExpert(env)
    put_ego(base, expert.wait_front() - expert.path.box_entry, 0.0)
    route = route_for(1, "straight", 0)
    crossing = place(base, route, 7.0, 6.0)
    foe_path = base.junction.paths[tuple(route)]
    foe_arc = float(foe_path.project(crossing.position[None])[0][0])
    arc = expert.ego_arc()
    acceleration, margin = expert.crossing_acceleration, expert.yield_margin
    assert not zone_conflict(base.junction, expert.path, arc, 0.0, foe_path, foe_arc, 6.0, acceleration, margin, 10.0)
    _, _, _, last, merge = foe_occupancy(base.junction, expert.path, foe_path, foe_arc, 6.0)
    leave = base.junction.zone(tuple(route), expert.path.route)[1]
    assert not merge and last == pytest.approx((leave - foe_arc + crossing.LENGTH / 2) / 6.0)
    assert expert.plan(arc, 0.0, [crossing], 10.0) is None


def test_route_candidates_inside_the_box_follow_the_yaw_rate(junction):
    """Just inside the box a car on the inner lane of arm 1 may go straight or turn left (same position, same
    heading); once its yaw rate is tracked, one that turns is not going straight on, one that does not is not turning."""
    left, straight = tuple(route_for(1, "left", 0)), tuple(route_for(1, "straight", 0))
    path = junction.paths[left]
    arc = path.box_entry + 1.0
    tangent = path.tangent_at(np.array([arc]))[0]

    class Car:
        lane_index, position, speed = left[1], path.point_at(np.array([arc]))[0], 6.0
        heading = float(np.arctan2(tangent[1], tangent[0]))

    car = Car()
    routes = lambda rates: {p.route for p, _ in route_candidates(junction, [car], rates)[0]}  # noqa: E731
    assert {left, straight} <= routes(None)
    assert straight not in routes({id(car): car.speed * curvature(path, arc)})  # turning like the left turn
    assert routes({id(car): 0.0}) >= {left, straight}  # its own box lane stays a candidate (the lane it is on)
    tracker = YawTracker()
    assert tracker.update(0.0, [car]) == {}
    car.heading += 0.05
    assert tracker.update(0.1, [car]) == {id(car): pytest.approx(0.5)}
    assert tracker.interval == pytest.approx(0.1)  # the rate is the mean over the last 0.1 s


def test_a_car_starting_its_turn_at_the_fork_may_still_be_turning(junction):
    """Yardstick seed 10188 (straight task, 5 Hz): a car 0.2 m into the box of arm 1's inner lane starts its left turn;
    where the two connectors still coincide the map puts it on the straight one, and its heading has turned only a
    little in the last 0.2 s (the tracked rate is the mean over that time). Compared with the curve's rate where it is
    now the left turn was ruled out, the car taken for going straight, and the expert drove into its path. Over the
    arc it drove in those 0.2 s the route's rate goes from 0 to the curve's: it may still be turning. A car driving
    straight on 2.5 m into the box (within reach of the left turn's line and heading) is not turning left."""
    left, straight = tuple(route_for(1, "left", 0)), tuple(route_for(1, "straight", 0))
    path = junction.paths[left]

    class Car:
        lane_index, speed = straight[1], 7.7

        def __init__(self, arc: float, heading_path) -> None:
            tangent = heading_path.tangent_at(np.array([arc]))[0]
            self.position = heading_path.point_at(np.array([arc]))[0]
            self.heading = float(np.arctan2(tangent[1], tangent[0]))

    turning = Car(path.box_entry + 0.2, path)
    curve = turning.speed * curvature(path, path.box_entry + 0.2)
    rates = {id(turning): 0.45 * curve}  # it has started to turn, its heading lags the curve
    assert abs(rates[id(turning)] - curve) > YAW_RATE_TOLERANCE  # the old test (the rate at its arc) fails
    routes = {p.route for p, _ in route_candidates(junction, [turning], rates, interval=0.2)[0]}
    assert routes == {left, straight}
    going_straight = Car(path.box_entry + 2.5, junction.paths[straight])
    assert {p.route for p, _ in route_candidates(junction, [going_straight])[0]} == {left, straight}
    rates = {id(going_straight): 0.0}
    assert {p.route for p, _ in route_candidates(junction, [going_straight], rates, interval=0.2)[0]} == {straight}


def test_the_expert_lets_a_car_starting_its_left_turn_pass():
    """The episode of the test above: the expert at 5 Hz waits for the turning car instead of driving into it."""
    env = make_env(task="straight", policy_frequency=5)
    info = run(env, RuleBasedExpert(env), seed=10188)
    assert not info["crashed"]


def test_a_car_crossing_in_front_that_will_be_gone_is_no_obstacle():
    """clears_path: a car crossing the ego's path 8 m ahead at 9.5 m/s leaves it long before the ego gets there; one
    crossing at 0.5 m/s, or one driving along the path, stays an obstacle (perception.py)."""
    tangent = np.array([1.0, 0.0])  # the ego's path along x, the ego's centre at arc 0
    gaps = np.array([8.0, 8.0, 8.0, np.inf])
    centres = np.array([10.0, 10.0, 10.0, 30.0])
    arcs = np.repeat(centres, 3) + np.tile([-1.67, 0.0, 1.67], 4) * np.repeat([0.0, 0.0, 1.0, 1.0], 3)
    offsets = np.repeat([0.0, 0.0, 0.0, 5.0], 3) + np.tile([-1.67, 0.0, 1.67], 4) * np.repeat([1.0, 1.0, 0.0, 0.0], 3)
    velocities = np.array([[0.0, 9.5], [0.0, 0.5], [8.0, 0.0], [0.0, 9.5]])
    clears = clears_path(gaps, 0.0, 5.0, 3.0, 10.0, 3.0, arcs, offsets, np.tile(tangent, (12, 1)), velocities)
    assert clears.tolist() == [True, False, False, False]
    # it will be gone, but only just before the ego arrives: it stays an obstacle
    fast = clears_path(gaps[:1], 0.0, 10.0, 3.0, 10.0, 3.0, arcs[:3], offsets[:3], np.tile(tangent, (3, 1)), velocities[:1])
    assert not fast[0]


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


@pytest.mark.parametrize("offset", [-1.5, 1.5])
def test_lane_follower_stops_at_a_lateral_offset(offset):
    """The ``stops`` census at lateral offsets: the follower holds the shifted line (within 0.25 m) and stops on it."""
    env = make_env(task="left", initial_vehicle_count=0, spawn_probability=0.0, policy_frequency=10, duration=8.0)
    follower = LaneFollower(env, lateral_offset=offset)
    env.reset(seed=0)
    follower.stop_at = follower.path.box_entry + 8.0
    info = run(env, follower, seed=0)
    base = env.unwrapped
    arc, lateral, _ = follower.path.project(base.vehicle.position[None])
    assert info["frozen"] and info["speed"] < 0.1
    assert lateral[0] == pytest.approx(offset, abs=0.25) and arc[0] == pytest.approx(follower.stop_at, abs=0.5)
    with pytest.raises(ValueError, match="lateral_offset"):
        LaneFollower(env, lateral_offset=float("nan"))


@pytest.mark.parametrize("seed", [20082, 20146])
@pytest.mark.parametrize("margin", [0.0, TURN_TRACKING_MARGIN])
def test_a_turning_car_stops_for_an_ego_beside_its_route_with_the_tracking_margin(seed, margin):
    """The ``stops`` census hits of session 11: the ego stands 1.5 m into the box, 0.75 m right of its left-turn
    route; a left turner of arm 3, straying 0.5 m from its own route in the curve, drives into it by default (the
    2.5 m path test misses the ego's circle at 2.69 m) and stops with ``turn_tracking_margin`` 1.1 m."""
    env = make_env(task="left", policy_frequency=10, turn_tracking_margin=margin)
    follower = LaneFollower(env, lateral_offset=-0.75)
    env.reset(seed=seed)
    follower.stop_at = follower.path.box_entry + 1.5
    info = run(env, follower, seed=seed)
    assert info["crashed"] == (margin == 0.0)
    if margin:
        assert info["frozen"]
    with pytest.raises(ValueError, match="turn_tracking_margin"):
        make_env(turn_tracking_margin=-1.0).reset(seed=0)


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
