"""Path rows (``constraints="path"``, ours): braking-feasibility barriers along the ego's path."""

import numpy as np
import pytest

from sb3_usdc.geometry import Polyline
from sb3_usdc.safety.filter import SafetyFilter, uncertainty_margin
from sb3_usdc.safety.path_rows import PathRows
from sb3_usdc.safety.synthetic import SyntheticSceneEnv
from sb3_usdc.scene import Scene
from tests.test_safety_closed_loop import rollout

# the ego drives along +x; arc lengths start at x = -50 m: the box entry (stop line, arc 70 m) is 20 m ahead of the rear axle
PATH = np.array([[-50.0, 0.0], [150.0, 0.0]])


def scene(vehicles=(), speed: float = 8.0, **kwargs) -> Scene:
    """A synthetic scene with the straight path above (ego rear axle at the origin)."""
    env = SyntheticSceneEnv(ego_state=(0.0, 0.0, speed, 0.0), vehicles=np.reshape(vehicles, (-1, 4)))
    base = env.scene()
    fields = {name: getattr(base, name) for name in base.__dataclass_fields__}
    return Scene(**{**fields, "path_points": PATH, "path_box_entry": 70.0, **kwargs})


def test_scene_validates_the_path():
    with pytest.raises(ValueError, match="path_points"):
        scene(path_points=np.zeros((1, 2)))
    with pytest.raises(ValueError, match="path_box_entry"):
        scene(path_box_entry=float("nan"))


def test_traffic_off_the_path_gives_no_row():
    # a fast car on the neighbouring lane (4 m beside the path) and one driving away behind: no row, no intervention,
    # where the paper's rows ask the ego to brake for the oncoming car
    oncoming = ((25.0, 4.0, np.pi, 12.0), (-15.0, 0.0, np.pi, 5.0))
    assert len(PathRows()(scene(oncoming)).h) == 0
    u_rl = np.array([2.0, 0.0])
    assert SafetyFilter(constraints="path").solve(scene(oncoming), u_rl).stage == "none"
    assert SafetyFilter(constraints="paper").solve(scene(oncoming), u_rl).stage != "none"


def test_leader_row_is_the_braking_distance_and_does_not_steer():
    # a car 30 m ahead at 5 m/s: h = s_j - s_f - R - buffer - (v^2 - w^2) / (2 a_b)
    rows = PathRows(n_rows=1)(scene(((30.0, 0.0, 0.0, 5.0),), speed=10.0))
    settings, base = PathRows(), scene()
    # the leader's rear circle is 1.55 m behind its centre; R = 2 * 1.1 (synthetic circles)
    expected = (
        (30.0 - 1.55) - base.ego_circle_offsets.max() - 2.2 - settings.buffer - (100.0 - 25.0) / (2.0 * settings.braking)
    )
    np.testing.assert_allclose(rows.h, [expected])
    np.testing.assert_array_equal(rows.coefficients[:, 2:], 0.0)  # no steering term: the rows never swerve
    assert rows.coefficients[0, 1] < 0.0  # braking helps (the soft stage keeps the row)


def crossing(arrival: float, speed: float = 8.0) -> tuple[float, float, float, float]:
    """A car crossing the path at x = 30 m from y < 0, its front circle at the path after ``arrival`` seconds."""
    return (30.0, -(speed * arrival + 1.55 + 2.2), np.pi / 2, speed)


def test_crossing_traffic_row_depends_on_who_arrives_first():
    # ego at 8 m/s reaches x = 30 m in ~3 s: a car arriving then conflicts, one arriving after the ego has cleared
    # (with the pass gap) or one that has left before the ego gets there does not
    assert len(PathRows()(scene((crossing(3.0),))).h) > 0
    assert len(PathRows()(scene((crossing(5.9),))).h) == 0
    assert len(PathRows()(scene((crossing(-2.0),))).h) == 0


def test_conflict_in_the_box_stops_the_ego_before_the_box_and_a_committed_ego_keeps_going():
    settings = PathRows()
    base = scene()
    front = base.ego_circle_offsets.max()
    # box entry 20 m ahead, conflict 30 m ahead: the row stops the ego's front circle r_ego + buffer before the box
    rows = settings(scene((crossing(3.0),)))
    expected = 20.0 - front - base.ego_radius - settings.buffer - 64.0 / (2.0 * settings.braking)
    np.testing.assert_allclose(rows.h, expected)
    # too close to stop before the box (box entry 8 m ahead at 8 m/s): stop before the conflict point instead
    rows = settings(scene((crossing(3.0),), path_box_entry=58.0))
    np.testing.assert_allclose(rows.h, 30.0 - front - 2 * base.ego_radius - settings.buffer - 8.0)
    # too close to stop before the conflict point (6 m ahead at 14 m/s): committed, no braking row; and no clearing
    # row either: the car's front circle arrives (0.75 s) before the ego's rear can clear it even at full throttle
    # (0.94 s), which also makes clearing its later circles pointless
    committed = scene(((11.0, -9.0, np.pi / 2, 8.0),), speed=14.0, path_box_entry=None)
    assert len(settings.barriers(committed)[0]) == 0 and len(settings.clearing(committed)[0]) == 0
    assert len(settings(committed).h) == 0


def test_wait_point_conflict_waits_before_the_first_conflict_zone_instead_of_the_box():
    # box entry 20 m ahead, the route's first conflict zone 24 m ahead, the crossing car's conflict at 30 m:
    # wait_point="conflict" stops the front circle r_ego + buffer before the first conflict zone, 4 m further
    base = scene()
    front = base.ego_circle_offsets.max()
    at_conflict = PathRows(wait_point="conflict")
    rows = at_conflict(scene((crossing(3.0),), path_first_conflict=74.0))
    expected = 24.0 - front - base.ego_radius - at_conflict.buffer - 64.0 / (2.0 * at_conflict.braking)
    np.testing.assert_allclose(rows.h, expected)
    # the default waits at the box entry, and so does "conflict" where the scene has no first conflict zone
    box = 20.0 - front - base.ego_radius - at_conflict.buffer - 64.0 / (2.0 * at_conflict.braking)
    np.testing.assert_allclose(PathRows()(scene((crossing(3.0),), path_first_conflict=74.0)).h, box)
    np.testing.assert_allclose(at_conflict(scene((crossing(3.0),))).h, box)
    with pytest.raises(ValueError, match="wait_point"):
        PathRows(wait_point="stop line")
    with pytest.raises(ValueError, match="path_first_conflict"):
        scene(path_first_conflict=float("inf"))


def test_first_conflict_of_each_route_is_its_nearest_conflict_zone_and_comes_earlier_off_the_centre_line():
    import gymnasium as gym

    from sb3_usdc.envs import ENV_ID, register_envs
    from sb3_usdc.envs.road import route_for
    from sb3_usdc.envs.scene_builder import first_conflict

    register_envs()
    base = gym.make(ENV_ID, config={"task": "left"}).unwrapped
    base.reset(seed=0)
    junction = base.junction
    for key, path in junction.paths.items():
        starts = [zone[0] for (route, _), zone in junction.zones.items() if route == key]
        assert junction.first_conflict(key) == min(starts, default=path.box_exit)
        assert path.box_entry <= junction.first_conflict(key) <= path.box_exit
    # the ego's left turn: 3 m past the stop line on its centre line; a car cutting the corner 1.5 m to the left meets
    # the routes turning into its own arm's exit lane earlier, and an offset is rounded away from the centre line
    left = tuple(route_for(0, "left", 0))
    entry = junction.paths[left].box_entry
    assert junction.first_conflict(left) - entry == pytest.approx(3.0)
    assert junction.first_conflict(left, 1.5) < junction.first_conflict(left)
    assert junction.first_conflict(left, 1.4) == junction.first_conflict(left, 1.5)
    # the scene's value is the front circle's (the ego on its centre line, heading along it)
    assert base.scene().path_first_conflict == pytest.approx(first_conflict(junction, junction.paths[left], base.vehicle))


STOPPED_AHEAD = dict(vehicles=((25.0, 0.0, 0.0, 0.0),), dt=0.1, max_steps=80)


@pytest.mark.parametrize(
    "kwargs, u_rl",
    [
        (STOPPED_AHEAD, (0.5, 0.0)),
        (dict(vehicles=((15.0, 0.0, 0.0, 0.0),), dt=0.1, max_steps=60), (1.0, 0.0)),
        (dict(vehicles=((30.0, -25.2, np.pi / 2, 7.0), (30.0, -40.0, np.pi / 2, 7.0)), dt=0.1), (0.25, 0.0)),
        (dict(vehicles=((25.0, 0.0, 0.0, 0.0),), dt=0.2, max_steps=40), (0.5, 0.0)),
    ],
    ids=["stopped car", "stopped car, close", "crossing traffic", "stopped car, 5 Hz"],
)
def test_path_rows_keep_the_synthetic_closed_loop_safe(kwargs, u_rl):
    env = SyntheticSceneEnv(ego_state=(0.0, 0.0, 8.0, 0.0), **kwargs)
    assert rollout(env, np.array(u_rl), None)[0] < 0.0
    min_h, stages = rollout(env, np.array(u_rl), SafetyFilter(constraints="path"))
    assert min_h >= 0.0
    assert stages.get("hard", 0) > 0


def test_uncertainty_margin_brakes_harder_on_path_rows():
    # the margin W(sigma_JU) of E29-E30 enters the path rows unchanged: more uncertainty, earlier braking
    situation = scene(((22.0, 0.0, 0.0, 0.0),), speed=10.0)
    safety_filter = SafetyFilter(constraints="path", margin_gain=5.0)
    plain = safety_filter.solve(situation, np.array([3.0, 0.0]), sigma_ju=0.0)
    uncertain = safety_filter.solve(situation, np.array([3.0, 0.0]), sigma_ju=1.0)
    assert plain.stage == uncertain.stage == "hard"
    assert uncertain.action[0] < plain.action[0] < 3.0
    assert uncertain.margin == pytest.approx(uncertainty_margin(50.0, 0.1, 1.0, gain=5.0))


def test_unknown_constraint_set_and_bad_settings_raise():
    with pytest.raises(ValueError, match="constraint set"):
        SafetyFilter(constraints="highway")
    with pytest.raises(ValueError, match="decay"):
        PathRows(decay=0.0)
    with pytest.raises(ValueError, match="braking"):
        PathRows(braking=-1.0)


def test_scene_validates_the_predictions():
    base = scene(((30.0, 0.0, 0.0, 5.0),))
    with pytest.raises(ValueError, match="obstacle_predictions"):
        scene(((30.0, 0.0, 0.0, 5.0),), prediction_times=np.array([0.0, 1.0]), obstacle_predictions=np.zeros((2, 2, 2)))
    with pytest.raises(ValueError, match="obstacle_predictions"):
        scene(((30.0, 0.0, 0.0, 5.0),), prediction_times=np.array([0.5, 1.0]), obstacle_predictions=np.zeros((2, 3, 2)))
    # a car parked beside the path that the scene predicts to pull into it gets a row; at constant velocity it does not
    parked = scene(((30.0, 5.0, 0.0, 0.0),))
    assert len(PathRows()(parked).h) == 0
    times = np.array([0.0, 1.0, 2.0])
    pulling_in = parked.obstacle_centers[None] + np.array([0.0, -2.5, -5.0])[:, None, None] * np.array([0.0, 1.0])
    fields = {name: getattr(parked, name) for name in parked.__dataclass_fields__}
    predicted = Scene(**{**fields, "prediction_times": times, "obstacle_predictions": pulling_in})
    assert len(PathRows()(predicted).h) > 0
    assert len(base.prediction_times) == 0


def test_corridor_rows_keep_the_ego_in_its_lane():
    # u_RL steers steadily to the left (into the next lane): the corridor rows steer back, the paper's rows do not
    env = SyntheticSceneEnv(ego_state=(0.0, 0.0, 8.0, 0.0), vehicles=np.zeros((0, 4)), dt=0.1, max_steps=60)
    settings = PathRows()
    offsets = {}
    for constraints in ("paper", "path"):
        safety_filter, largest = SafetyFilter(constraints=constraints), 0.0
        env.reset()
        for _ in range(env.max_steps):
            base = env.scene()
            fields = {name: getattr(base, name) for name in base.__dataclass_fields__}
            situation = Scene(**{**fields, "path_points": PATH})
            result = safety_filter.solve(situation, situation.to_physical(np.array([0.2, -0.15])))
            env.step(situation.to_normalized(result.action))
            largest = max(largest, float(np.abs(Polyline(PATH).project(situation.ego_circle_centers())[1]).max()))
        offsets[constraints] = largest
    assert offsets["path"] <= settings.corridor_half_width + 0.05
    assert offsets["paper"] > 3.0
    assert len(settings.corridor_pairs(scene())) == 6
    assert len(PathRows(corridor_half_width=None).corridor_pairs(scene())) == 0


def test_a_slow_crossing_car_that_may_speed_up_gets_a_row_with_foe_acceleration():
    # census case (left turn, seed 777016): a car crossing at 2 m/s would arrive at constant speed 4.5 s from now,
    # after the ego has cleared; speeding up (foe_acceleration, off by default) it can arrive first
    slow = scene((crossing(4.5, speed=2.0),))
    assert len(PathRows()(slow).h) == 0
    assert len(PathRows(foe_acceleration=3.0)(slow).h) > 0
    assert len(PathRows(foe_acceleration=3.0, foe_top_speed=2.0)(slow).h) == 0  # it cannot speed up: no earlier
    with pytest.raises(ValueError, match="foe_acceleration"):
        PathRows(foe_acceleration=0.0)
    with pytest.raises(ValueError, match="foe_top_speed"):
        PathRows(foe_top_speed=-1.0)


def test_a_car_that_may_turn_in_gets_a_row_from_its_turning_trajectory():
    # census case (left turn, seed 777017): a car 30 m ahead to the right, driving parallel to the path on its own lane
    # 8 m aside, may turn across it; the scene predicts both manoeuvres, prediction_owners names the circle of each
    parallel = scene(((30.0, -8.0, 0.0, 8.0),))
    times = np.arange(0.0, 6.01, 0.5)
    straight_on = parallel.obstacle_centers[None] + times[:, None, None] * parallel.obstacle_velocities[None]
    turning = parallel.obstacle_centers[None] + times[:, None, None] * np.array([0.0, 3.0])  # across the path at 2-3.4 s
    fields = {name: getattr(parallel, name) for name in parallel.__dataclass_fields__}
    only_straight = Scene(**{**fields, "prediction_times": times, "obstacle_predictions": straight_on})
    assert len(PathRows()(only_straight).h) == 0
    both = Scene(
        **{
            **fields,
            "prediction_times": times,
            "obstacle_predictions": np.concatenate([straight_on, turning], axis=1),
            "prediction_owners": np.tile(np.arange(3), 2),
        }
    )
    np.testing.assert_array_equal(both.predicted_trajectories()[1], [0, 1, 2, 0, 1, 2])
    h, _, owners = PathRows().barriers(both)
    assert len(h) > 0 and set(owners) <= {0, 1, 2}
    assert len(set(owners)) == len(owners)  # one row per circle, whichever trajectory gave it
    with pytest.raises(ValueError, match="prediction_owners"):
        Scene(**{**fields, "prediction_times": times, "obstacle_predictions": straight_on, "prediction_owners": [0, 0, 0]})
    with pytest.raises(ValueError, match="prediction_owners"):
        Scene(**{**fields, "prediction_owners": np.arange(3)})


def merger(x: float, speed: float, ego_speed: float = 6.0) -> Scene:
    """A car 6 m to the right of the path, at ``x``, driving along it at ``speed`` and pulling onto it from 1.5 to 2.5 s."""
    base = scene(((x, -6.0, 0.0, speed),), speed=ego_speed)
    times = np.arange(0.0, 6.01, 0.25)
    shift = np.stack([speed * times, 6.0 * np.clip(times - 1.5, 0.0, 1.0)], axis=1)
    fields = {name: getattr(base, name) for name in base.__dataclass_fields__}
    return Scene(**{**fields, "prediction_times": times, "obstacle_predictions": base.obstacle_centers[None] + shift[:, None]})


def test_a_faster_merger_close_behind_cuts_in_and_one_with_room_follows():
    # census case (right turn, seed 20037): a major-road car goes straight into the exit lane the ego turns into, 4 m/s
    # faster, virtually just behind the ego's rear: it cannot follow (it reacts to the ego only later), so it is a
    # conflict; 12 m behind, or no faster than the ego and clear of its rear, it has the room to follow: no row
    settings = PathRows()
    assert len(settings(merger(-3.0, speed=10.0)).h) > 0
    assert len(settings(merger(-12.0, speed=10.0)).h) == 0
    assert len(settings(merger(-6.0, speed=5.0)).h) == 0
    assert len(settings(merger(-3.0, speed=5.0)).h) > 0  # its front virtually beside the ego's rear: no room even slower
    assert len(PathRows(merge_headway=1e-6)(merger(-9.0, speed=10.0)).h) == 0  # gap 9 m: room without the headway
    with pytest.raises(ValueError, match="merge_headway"):
        PathRows(merge_headway=0.0)


def sweeper(x: float, arrival: float, speed: float = 8.0) -> tuple[float, float, float, float]:
    """A car crossing the path at ``x`` from y < 0 at 8 m/s, its front circle ``R = 2.2`` m from the path at ``arrival``."""
    return (x, -(speed * arrival + 1.55 + 2.2), np.pi / 2, speed)


def test_a_committed_conflict_gets_a_clearing_row_that_asks_for_acceleration():
    # ego at 10 m/s, a car crossing at x = 14 m, its front circle on the path between 1.5 and 1.75 s (first sample
    # 1.75 s): the ego cannot stop before it (9 m < 10 m at 5 m/s^2) but can clear it. Its rear circle (arc -0.3 m)
    # must pass the conflict's far end plus R = 14 + 2.2 m (D = 16.5 m) clearing_gap (0.25 s) before: T = 1.5 s and
    # h = v T + a_c T^2 / 2 - D = 15 + 2.8125 - 16.5 (a_c = 2.5 m/s^2). The later circles get rows with more time.
    settings = PathRows()
    situation = scene((sweeper(14.0, 1.6),), speed=10.0, path_box_entry=None)
    assert len(settings.barriers(situation)[0]) == 0  # committed: no braking row
    h, times, owners = settings.clearing(situation)
    np.testing.assert_allclose(h[0], 1.3125)
    np.testing.assert_allclose(times, [1.5, 1.75, 1.75])  # its middle and rear circles arrive at 1.79 and 1.99 s
    assert owners[0] == 2 and sorted(owners) == [0, 1, 2]  # one row per circle, the front circle's first (smallest h)
    rows = settings(situation)
    assert np.all(rows.coefficients[:, 1] > 0.0)  # accelerating helps: the filter can tell them from braking rows
    # g(a) = (a - a_c) (dt T - dt^2 / 2) + decay h (the TTCBF of E25 for h_dot = T (a - a_c), h_ddot = -(a - a_c))
    a = 1.0
    slope = 0.1 * 1.5 - 0.5 * 0.1**2
    np.testing.assert_allclose(rows.values(np.array([a, 0.0]))[0], (a - 2.5) * slope + 0.5 * 1.3125)

    # h_dot by finite differences along the profile the barrier assumes (T falls at 1, D at v, v grows at a)
    def h_at(t):
        v, T, D = 10.0 + a * t, 1.5 - t, 16.5 - (10.0 * t + 0.5 * a * t**2)
        return v * T + 1.25 * T**2 - D

    np.testing.assert_allclose((h_at(1e-6) - h_at(-1e-6)) / 2e-6, 1.5 * (a - 2.5), rtol=1e-6)
    assert len(PathRows(n_clearing=0).clearing(situation)[0]) == 0
    with pytest.raises(ValueError, match="n_clearing"):
        PathRows(n_clearing=1.5)
    with pytest.raises(ValueError, match="clearing_gap"):
        PathRows(clearing_gap=-0.1)


def test_first_contact_follows_the_braking_and_the_accelerating_profile():
    # the car sweeps x = 4 m (within the ego's footprint widened by R: -2.5 to 5 m) from 0.7 s on (first sample 0.75 s)
    settings = PathRows()
    situation = scene((sweeper(4.0, 0.7, speed=6.0),), speed=8.56, path_box_entry=None)
    times = settings.first_contact(situation, settings.project(situation), np.array([-5.0, -0.6, 3.0]))
    # braking or nearly holding speed, the ego's rear circle (-0.3 + travelled - R) is still short of x = 4 at 0.75 s:
    # -0.3 + 8.56 * 0.75 - 0.3 * 0.75^2 - 2.2 = 3.75; full throttle gets it to 4.76, past the car, which passes behind
    np.testing.assert_allclose(times, [0.75, 0.75, np.inf])
    assert np.all(np.isinf(settings.first_contact(scene(), settings.project(scene()), np.zeros(2))))  # no traffic


def test_the_filter_keeps_moving_out_of_a_sweeping_car_s_way_instead_of_braking_in_it():
    # census case (straight, seed 20151): leaving the box at 8.6 m/s, the model brakes gently while a car from the side
    # will sweep the ego's rear; braking (no path row before this issue) left the ego in its way
    situation = scene((sweeper(4.0, 0.7, speed=6.0),), speed=8.56, path_box_entry=None)
    u_rl = np.array([-0.6, 0.0])
    before = SafetyFilter(path_rows=PathRows(n_clearing=0)).solve(situation, u_rl)
    assert before.stage == "none" and not before.intervened
    result = SafetyFilter().solve(situation, u_rl)
    assert result.stage == "soft" and any(status.startswith("soft:clear") for status in result.statuses)
    assert result.action[0] == pytest.approx(3.0)  # no acceleration meets the clearing rows with their gap: full throttle
    # with the car further away the clearing row is feasible: the hard QP asks for just enough acceleration
    relaxed = SafetyFilter().solve(scene((sweeper(14.0, 1.6),), speed=10.0, path_box_entry=None), np.array([-3.0, 0.0]))
    assert relaxed.stage == "hard" and -3.0 < relaxed.action[0] < 3.0
