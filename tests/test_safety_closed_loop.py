"""Closed loop on synthetic scenes with the exact E23 dynamics: naive u_RL collides, the filtered rollout does not.

The barriers checked here are the paper's (E24-E27), so every filter names ``constraints="paper"``; the path rows
(the default) are tested in ``test_safety_path_rows.py``."""

import numpy as np
import pytest

from sb3_usdc.safety.filter import SafetyFilter
from sb3_usdc.safety.synthetic import SyntheticSceneEnv

EDGE = np.stack([np.linspace(-10.0, 60.0, 141), np.full(141, 4.0)], axis=1)  # a road edge 4 m left, points 0.5 m apart

# name: (env, naive normalised u_RL)
SCENES = {
    "stopped car, 10 Hz": (dict(vehicles=((25.0, 0.0, 0.0, 0.0),), dt=0.1, max_steps=80), (0.5, 0.0)),
    "stopped car, 5 Hz": (dict(vehicles=((25.0, 0.0, 0.0, 0.0),), dt=0.2, max_steps=40), (0.5, 0.0)),
    "stopped car, close": (dict(vehicles=((15.0, 0.0, 0.0, 0.0),), dt=0.1, max_steps=60), (1.0, 0.0)),
    "crossing traffic": (dict(vehicles=((30.0, -25.2, np.pi / 2, 7.0), (30.0, -40.0, np.pi / 2, 7.0)), dt=0.1), (0.25, 0.0)),
    "road edge, 10 Hz": (dict(vehicles=np.zeros((0, 4)), boundary_points=EDGE, dt=0.1), (0.25, 0.6)),
    "road edge, 5 Hz": (dict(vehicles=np.zeros((0, 4)), boundary_points=EDGE, dt=0.2, max_steps=30), (0.25, 0.6)),
    "kerb projections": (dict(vehicles=np.zeros((0, 4)), kerb_y=4.0, dt=0.1), (0.25, 0.6)),
}


def rollout(env: SyntheticSceneEnv, u_rl: np.ndarray, safety_filter: SafetyFilter | None) -> tuple[float, dict[str, int]]:
    """Minimum h over the episode (every ego circle vs every obstacle circle and boundary point) and stage counts."""
    env.reset()
    min_h, stages = env.min_barrier(), {}
    for _ in range(env.max_steps):
        scene = env.scene()
        action = u_rl
        if safety_filter is not None:
            result = safety_filter.solve(scene, scene.to_physical(u_rl))
            stages[result.stage] = stages.get(result.stage, 0) + 1
            action = scene.to_normalized(result.action)
            assert np.all(np.abs(action) <= 1.0 + 1e-9)
        _, _, terminated, truncated, info = env.step(action)
        min_h = min(min_h, info["min_h"])
        if terminated or truncated:
            break
    return min_h, stages


@pytest.mark.parametrize("name", list(SCENES))
def test_filtered_rollout_keeps_every_barrier_positive(name, record_property):
    kwargs, u_rl = SCENES[name]
    env = SyntheticSceneEnv(ego_state=(0.0, 0.0, 8.0, 0.0), **kwargs)
    naive_min_h, _ = rollout(env, np.array(u_rl), None)
    assert naive_min_h < 0.0, "the naive action must collide for the test to mean anything"
    min_h, stages = rollout(env, np.array(u_rl), SafetyFilter(constraints="paper"))
    record_property("min_h", min_h)
    record_property("stages", stages)
    print(f"{name}: naive min h {naive_min_h:.3f}, filtered min h {min_h:.3f}, stages {stages}")
    assert min_h >= 0.0
    assert stages.get("hard", 0) > 0 and "emergency" not in stages


def test_close_start_takes_the_ladder_and_recovers():
    env = SyntheticSceneEnv(ego_state=(0.0, 0.0, 8.0, 0.0), vehicles=((15.0, 0.0, 0.0, 0.0),), dt=0.1, max_steps=60)
    min_h, stages = rollout(env, np.array([1.0, 0.0]), SafetyFilter(constraints="paper"))
    assert stages.get("soft", 0) > 0 and stages.get("hard", 0) > 0 and min_h >= 0.0


def test_soft_stage_keeps_the_ego_on_the_road():
    """
    A stopped car too close to stop for (hard QP infeasible) while u_RL steers towards a road edge: the soft stage
    brakes with a steering that meets the road rows (braking with u_RL's steering, as before, left the road).
    """
    env = SyntheticSceneEnv(
        ego_state=(0.0, 0.0, 8.0, 0.0), vehicles=((15.0, 0.0, 0.0, 0.0),), boundary_points=EDGE, dt=0.1, max_steps=40
    )
    naive_min_h, _ = rollout(env, np.array([1.0, 0.6]), None)
    min_h, stages = rollout(env, np.array([1.0, 0.6]), SafetyFilter(constraints="paper"))
    rl_steering_min_h, _ = rollout(env, np.array([1.0, 0.6]), SafetyFilter(constraints="paper", soft_steering="rl"))
    assert naive_min_h < 0.0 and stages.get("soft", 0) > 0
    assert min_h >= 0.0 > rl_steering_min_h


def test_cvxpy_backend_gives_the_same_rollout():
    kwargs, u_rl = SCENES["crossing traffic"]
    env = SyntheticSceneEnv(ego_state=(0.0, 0.0, 8.0, 0.0), **kwargs)
    fast = rollout(env, np.array(u_rl), SafetyFilter(constraints="paper", backend="fast"))
    reference = rollout(env, np.array(u_rl), SafetyFilter(constraints="paper", backend="cvxpy"))
    assert fast[1] == reference[1]
    assert fast[0] == pytest.approx(reference[0], rel=1e-4)  # Clarabel at its default accuracy (~1e-6 per solve)


def test_constant_velocity_prediction_is_at_least_as_safe_as_static_obstacles():
    """The reason constant-velocity obstacle motion is the default: static obstacles collide with crossing traffic."""
    for name in ("crossing traffic", "stopped car, 10 Hz"):
        kwargs, u_rl = SCENES[name]
        env = SyntheticSceneEnv(ego_state=(0.0, 0.0, 8.0, 0.0), **kwargs)
        moving, _ = rollout(env, np.array(u_rl), SafetyFilter(constraints="paper", constant_velocity=True))
        static, _ = rollout(env, np.array(u_rl), SafetyFilter(constraints="paper", constant_velocity=False))
        assert moving >= static - 1e-9
        if name == "crossing traffic":
            assert static < 0.0 <= moving


def test_half_plane_road_rows_keep_off_the_kerb_where_point_rows_do_not():
    """
    The reason the half-plane road model is the default: E24's fixed-point barrier counts driving along the kerb as
    moving away from it; with the closest kerb point reported afresh every step (as the intersection environment
    does) and M = 4 rows it drives into the kerb.
    """
    for name in ("road edge, 10 Hz", "road edge, 5 Hz", "kerb projections"):
        kwargs, u_rl = SCENES[name]
        env = SyntheticSceneEnv(ego_state=(0.0, 0.0, 8.0, 0.0), **kwargs)
        for n_boundary in (4, 8):
            flt = SafetyFilter(constraints="paper", road_model="half_plane", n_boundary=n_boundary)
            assert rollout(env, np.array(u_rl), flt)[0] >= 0.0
    kwargs, u_rl = SCENES["kerb projections"]
    env = SyntheticSceneEnv(ego_state=(0.0, 0.0, 8.0, 0.0), **kwargs)
    assert rollout(env, np.array(u_rl), SafetyFilter(constraints="paper", road_model="point", n_boundary=4))[0] < 0.0
