"""The flat normalised observation of paper section IV-B-1 (``docs/environment.md``, "Observation")."""

from __future__ import annotations

import numpy as np
import pandas as pd
from gymnasium import spaces
from highway_env import utils
from highway_env.envs.common.abstract import AbstractEnv
from highway_env.envs.common.observation import ObservationType

from sb3_usdc.envs.layout import TASKS, ObservationLayout

# Observation normalisation scales (docs/environment.md, "Observation")
POSITION_SCALE = 100.0  # ego x, y (m)
RELATIVE_SCALE = 50.0  # vehicle and waypoint dx, dy (m)
SPEED_SCALE = 10.0  # all velocities (m/s)
YAW_RATE_SCALE = 2.0  # ego yaw rate (rad/s)
D_VEH_SCALE = 20.0  # d_veh is capped at this distance (m)
D_ROAD_SCALE = 10.0  # d_road is capped at this distance (m)
OBS_BOUND = 2.0  # every feature is clipped to [-OBS_BOUND, OBS_BOUND]


class IntersectionObservation(ObservationType):
    """
    The flat normalised observation of paper section IV-B-1 (``docs/environment.md``, "Observation").

    Ego features, the closest surrounding vehicles, waypoints of the reference line, the task one-hot and the
    previous action, in the observation frame F (x along the ego's approach direction), clipped to
    ``[-OBS_BOUND, OBS_BOUND]``; blocks as in ``layout``.

    :param env: the intersection environment, whose measurements of the current state it reads
    :param layout: sizes of the vehicle and waypoint blocks
    """

    def __init__(self, env: AbstractEnv, layout: ObservationLayout) -> None:
        super().__init__(env)
        self.layout = layout

    def space(self) -> spaces.Box:
        """Box of ``layout.size`` features in ``[-OBS_BOUND, OBS_BOUND]``, float32."""
        return spaces.Box(-OBS_BOUND, OBS_BOUND, shape=(self.layout.size,), dtype=np.float32)

    def _to_frame(self, vectors: np.ndarray) -> np.ndarray:
        """Rotate world vectors (..., 2) into the observation frame F (x along the ego's approach direction)."""
        return vectors @ self.env.frame_rotation.T

    def _observed_vehicles(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Relative positions, relative velocities (world frame) and headings of the observed vehicles, closest first."""
        env = self.env
        ego = env.vehicle
        others = env.measurements.others
        n = env.config["n_vehicles"]
        if not others:
            return np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0)
        if env.use_fast_paths:
            positions = np.array([v.position for v in others])
            distances = np.linalg.norm(positions - ego.position, axis=1)
            order = [i for i in np.argsort(distances, kind="stable") if distances[i] < env.config["perception_distance"]][:n]
            chosen = [others[i] for i in order]
            if not chosen:
                return np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0)
            velocities = np.array([v.velocity for v in chosen])
            return positions[order] - ego.position, velocities - ego.velocity, np.array([v.heading for v in chosen])
        # Plain path: highway-env's observation route (per-vehicle dictionaries through pandas)
        close = [v for v in others if np.linalg.norm(v.position - ego.position) < env.config["perception_distance"]]
        close = sorted(close, key=lambda v: np.linalg.norm(v.position - ego.position))[:n]
        if not close:
            return np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0)
        df = pd.DataFrame.from_records([v.to_dict(ego) for v in close])[["x", "y", "vx", "vy", "heading"]]
        values = df.values
        return values[:, 0:2], values[:, 2:4], values[:, 4]

    def observe(self) -> np.ndarray:
        """The observation of the current state (the environment's measurements of it)."""
        env = self.env
        ego = env.vehicle
        m = env.measurements
        layout = self.layout
        yaw_rate = ego.yaw_rate
        ego_features = np.array(
            [
                1.0,
                *(self._to_frame(ego.position) / POSITION_SCALE),
                ego.speed / SPEED_SCALE,  # longitudinal velocity v_x of the centre (body frame)
                ego.lateral_speed / SPEED_SCALE,  # lateral velocity v_y of the centre (body frame)
                utils.wrap_to_pi(ego.heading - env.frame_heading) / np.pi,
                yaw_rate / YAW_RATE_SCALE,
                min(m.d_veh, D_VEH_SCALE) / D_VEH_SCALE,
                min(m.d_road, D_ROAD_SCALE) / D_ROAD_SCALE,
                m.remaining / env.initial_remaining,
            ]
        )
        vehicles = np.zeros((layout.n_vehicles, 6))
        rel_positions, rel_velocities, headings = self._observed_vehicles()
        k = len(headings)
        vehicles[:k, 0] = 1.0
        vehicles[:k, 1:3] = self._to_frame(rel_positions) / RELATIVE_SCALE
        vehicles[:k, 3:5] = self._to_frame(rel_velocities) / SPEED_SCALE
        vehicles[:k, 5] = utils.wrap_to_pi(headings - env.frame_heading) / np.pi
        line = m.line
        waypoints = line.point_at(m.arc + env.config["waypoint_spacing"] * np.arange(1, layout.n_waypoints + 1))
        waypoints = self._to_frame(waypoints - ego.position) / RELATIVE_SCALE
        task = np.array([float(env.task == turn) for turn in TASKS])
        obs = np.concatenate([ego_features, vehicles.ravel(), waypoints.ravel(), task, env.previous_action])
        return np.clip(obs, -OBS_BOUND, OBS_BOUND).astype(np.float32)
