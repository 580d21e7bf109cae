"""Unsignalized four-lane intersection of the paper (section IV-A/B) on highway-env.

See ``docs/environment.md`` for the full description: road, traffic, ego dynamics, observation (with its
normalisation), reward (with every choice the paper leaves open), timing, episode end and the fast code paths.
"""

from __future__ import annotations

import difflib

import numpy as np
import pandas as pd
from gymnasium import spaces
from highway_env import utils
from highway_env.envs.common.abstract import AbstractEnv
from highway_env.envs.common.action import Action, ActionType
from highway_env.envs.common.observation import ObservationType
from highway_env.road.road import RoadNetwork
from highway_env.vehicle.graphics import VehicleGraphics
from highway_env.vehicle.kinematics import Vehicle

from sb3_usdc.envs.fast_paths import (
    FastIntersectionIDMVehicle,
    FastIntersectionRoad,
    FastJunctionIDMVehicle,
    FastRoadNetwork,
    fast_paths_available,
)
from sb3_usdc.envs.junction import JunctionMap
from sb3_usdc.envs.layout import ObservationLayout
from sb3_usdc.envs.road import (
    ARM_LENGTH,
    BOX_HALF_SIZE,
    LANE_WIDTH,
    TURNS,
    DrivableArea,
    IntersectionRoad,
    exit_arm,
    make_network,
    rotation,
    route_for,
)
from sb3_usdc.envs.traffic import CIRCLE_OFFSETS, CIRCLE_RADIUS, JunctionIDMVehicle, JunctionTraffic
from sb3_usdc.envs.vehicles import DynamicBicycleVehicle, IntersectionIDMVehicle, KinematicBicycleVehicle
from sb3_usdc.safety.scene import Scene

TASK_CHOICES = (*TURNS, "random")
TRAFFIC_MODELS = ("junction", "highway-env")
REWARD_PRESETS = {
    # E32-E33 as printed: -50 for a collision, +50 for an arrival, -d_des^2 (normalised d_des)
    "paper": {"collision_reward": -50.0, "arrived_reward": 50.0, "destination_reward_weight": 1.0},
    # Returns by outcome as Table I implies (docs/environment.md, "Reward calibration"): a collision episode clearly
    # negative at 5 and 10 Hz, waiting below zero and above a collision, an expert's success about +230 at 10 Hz
    "calibrated": {"collision_reward": -250.0, "arrived_reward": 100.0, "destination_reward_weight": 1.0},
}
EGO_DYNAMICS = {"kinematic": KinematicBicycleVehicle, "dynamic": DynamicBicycleVehicle}

# Observation normalisation scales (docs/environment.md, "Observation")
POSITION_SCALE = 100.0  # ego x, y (m)
RELATIVE_SCALE = 50.0  # vehicle and waypoint dx, dy (m)
SPEED_SCALE = 10.0  # all velocities (m/s)
YAW_RATE_SCALE = 2.0  # ego yaw rate (rad/s)
D_VEH_SCALE = 20.0  # d_veh is capped at this distance (m)
D_ROAD_SCALE = 10.0  # d_road is capped at this distance (m)
OBS_BOUND = 2.0  # every feature is clipped to [-OBS_BOUND, OBS_BOUND]

# Reward E33 weights of the paper, on the error [x, y, v_x, v_y, phi, omega] and on the normalised action
Q_WEIGHTS = np.array([400.0, 400.0, 30.0, 30.0, 2.0, 0.5])
R_U_WEIGHTS = np.array([0.05, 0.02])
R_DELTA_WEIGHTS = np.array([0.2, 0.3])


EGO_ARM = 0
POLYLINE_STEP = 0.5  # sampling of the reference lines (m)
PREDICTION_TIMES = tuple(0.25 * k for k in range(25))  # obstacle predictions of scene(): 0 to 6 s (s)


class ReferenceLine:
    """
    A reference line (lane centres along one route), sampled as a polyline, with projection and look-ahead queries.

    :param network: the road network
    :param route: lane indices of the route
    :param goal: arc length of the arrival point along the line (m)
    """

    def __init__(self, network: RoadNetwork, route: list[tuple[str, str, int]], goal: float) -> None:
        points = []
        for k, index in enumerate(route):
            lane = network.get_lane(index)
            s = np.arange(0.0 if k == 0 else POLYLINE_STEP, lane.length, POLYLINE_STEP)
            s = np.append(s, lane.length)
            points.extend(lane.position(si, 0.0) for si in s)
        self.points = np.array(points)
        segments = np.diff(self.points, axis=0)
        self.segment_lengths = np.linalg.norm(segments, axis=1)
        self.segment_headings = np.arctan2(segments[:, 1], segments[:, 0])
        self.arc = np.concatenate(([0.0], np.cumsum(self.segment_lengths)))
        self.goal = goal

    def project(self, position: np.ndarray) -> tuple[np.ndarray, float, float]:
        """
        Closest point of the polyline to ``position``.

        :return: the point, its arc length (m) and the heading of its segment (rad)
        """
        nearest = int(np.argmin(np.sum((self.points - position) ** 2, axis=1)))
        best = None
        for k in (nearest - 1, nearest):
            if 0 <= k < len(self.segment_lengths):
                segment = self.points[k + 1] - self.points[k]
                t = np.clip(np.dot(position - self.points[k], segment) / self.segment_lengths[k] ** 2, 0.0, 1.0)
                point = self.points[k] + t * segment
                distance = np.linalg.norm(position - point)
                if best is None or distance < best[0]:
                    best = (distance, point, self.arc[k] + t * self.segment_lengths[k], self.segment_headings[k])
        return best[1], best[2], best[3]

    def points_at(self, arc: np.ndarray) -> np.ndarray:
        """Points at the given arc lengths (clamped to the line), shape (len(arc), 2)."""
        arc = np.clip(arc, 0.0, self.arc[-1])
        return np.stack([np.interp(arc, self.arc, self.points[:, 0]), np.interp(arc, self.arc, self.points[:, 1])], axis=1)


class IntersectionObservation(ObservationType):
    """
    The flat normalised observation of paper section IV-B-1 (``docs/environment.md``, "Observation").

    Ego features, the closest surrounding vehicles, waypoints of the reference line, the task one-hot and the
    previous action, in the observation frame F (x along the ego's approach direction), clipped to
    ``[-OBS_BOUND, OBS_BOUND]``; blocks as in ``layout``.

    :param env: the intersection environment, whose measurements of the current state it reads
    :param layout: sizes of the vehicle and waypoint blocks
    """

    def __init__(self, env: UnsignalizedIntersectionEnv, layout: ObservationLayout) -> None:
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
        others = env._measurements["others"]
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
        m = env._measurements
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
                min(m["d_veh"], D_VEH_SCALE) / D_VEH_SCALE,
                min(m["d_road"], D_ROAD_SCALE) / D_ROAD_SCALE,
                m["remaining"] / env._initial_remaining,
            ]
        )
        vehicles = np.zeros((layout.n_vehicles, 6))
        rel_positions, rel_velocities, headings = self._observed_vehicles()
        k = len(headings)
        vehicles[:k, 0] = 1.0
        vehicles[:k, 1:3] = self._to_frame(rel_positions) / RELATIVE_SCALE
        vehicles[:k, 3:5] = self._to_frame(rel_velocities) / SPEED_SCALE
        vehicles[:k, 5] = utils.wrap_to_pi(headings - env.frame_heading) / np.pi
        line = m["line"]
        waypoints = line.points_at(m["arc"] + env.config["waypoint_spacing"] * np.arange(1, layout.n_waypoints + 1))
        waypoints = self._to_frame(waypoints - ego.position) / RELATIVE_SCALE
        task = np.array([float(env.task == turn) for turn in TURNS])
        obs = np.concatenate([ego_features, vehicles.ravel(), waypoints.ravel(), task, env.previous_action])
        return np.clip(obs, -OBS_BOUND, OBS_BOUND).astype(np.float32)


class IntersectionAction(ActionType):
    """
    Normalised continuous action ``[a_lon, delta_f]`` in ``[-1, 1]^2`` of the ego.

    Clipped to the box, then mapped linearly to the physical ranges ``acceleration_range`` (m/s^2) and
    ``steering_range`` (rad) of the environment (its ``action_low`` and ``action_high``).

    :param env: the intersection environment
    """

    def __init__(self, env: UnsignalizedIntersectionEnv, **kwargs) -> None:
        super().__init__(env, **kwargs)
        self.last_action = np.zeros(2)
        """The latest applied (clipped) normalised action."""

    def space(self) -> spaces.Box:
        """``[-1, 1]^2``, float32."""
        return spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)

    @property
    def vehicle_class(self) -> type[Vehicle]:
        """Ego class of the configured ``ego_dynamics``."""
        return EGO_DYNAMICS[self.env.config["ego_dynamics"]]

    def act(self, action: Action) -> None:
        """
        Clip, map to physical units and apply the action to the controlled vehicle.

        :param action: normalised ``[a_lon, delta_f]``
        :raises ValueError: on a NaN or infinite component
        """
        action = np.asarray(action, dtype=np.float64).reshape(2)
        if not np.all(np.isfinite(action)):
            raise ValueError(f"invalid action {action!r}: [a_lon, delta_f] must be finite (got NaN or infinity)")
        self.last_action = np.clip(action, -1.0, 1.0)
        low, high = self.env.action_low, self.env.action_high
        physical = low + 0.5 * (self.last_action + 1.0) * (high - low)
        self.controlled_vehicle.act({"acceleration": float(physical[0]), "steering": float(physical[1])})


class UnsignalizedIntersectionEnv(AbstractEnv):
    """
    Bidirectional four-lane unsignalized intersection with an E23 kinematic-bicycle ego (paper section IV).

    Configure through ``gym.make("sb3_usdc/Intersection-v0", config={...})``; see :meth:`default_config` and
    ``docs/environment.md``. A highway-env environment by contract: :class:`AbstractEnv`'s ``reset`` and ``step`` run
    unchanged, with the observation of :class:`IntersectionObservation` (layout :attr:`observation_layout`), the action
    of :class:`IntersectionAction`, and ``_reward``, ``_rewards``, ``_is_terminated``, ``_is_truncated`` and ``_info``
    below. ``reset(seed=s)`` reproduces an episode exactly. :meth:`scene` gives the safety filter's view of the current
    step.
    """

    @classmethod
    def default_config(cls) -> dict:
        """Default configuration (see ``docs/environment.md`` for every key)."""
        config = super().default_config()
        for key in ("observation", "action"):  # fixed spaces (define_spaces), not highway-env's factories
            config.pop(key)
        config.update(
            {
                "task": "random",
                "simulation_frequency": 10,  # [Hz]
                "policy_frequency": 5,  # [Hz]
                "duration": 20.0,  # [s]
                "initial_vehicle_count": 10,
                "initial_exit_share": 0.5,  # share of the initial vehicles placed on exit lanes (past the junction)
                "spawn_probability": 0.1,  # per policy step at 5 Hz, rescaled for other policy frequencies
                "vehicle_speed_range": [6.0, 10.0],  # [m/s]
                "traffic_model": "junction",  # or "highway-env" (its RegulatedRoad yielding, as before)
                "other_vehicles_type": None,  # None: the traffic model's own vehicle class
                "yield_horizon": 2.0,  # [s] ("highway-env" traffic model only)
                "crash_clear_time": 2.0,  # [s] crashed surrounding vehicles leave the road after this time
                "ego_dynamics": "kinematic",  # E23, or "dynamic" for highway-env's BicycleVehicle
                "ego_speed_range": [5.0, 9.0],  # [m/s]
                "ego_longitudinal_range": [60.0, 80.0],  # [m] along the 100 m incoming lane
                "acceleration_range": [-5.0, 3.0],  # [m/s^2]
                "steering_range": [-np.pi / 4, np.pi / 4],  # [rad]
                "n_vehicles": 10,
                "n_waypoints": 10,
                "waypoint_spacing": 3.0,  # [m]
                "perception_distance": 100.0,  # [m]
                "reference_speed": 8.0,  # [m/s]
                "arrival_distance": 20.0,  # [m] into the exit arm
                "boundary_radius": 10.0,  # [m]
                "reward_preset": "calibrated",  # or "paper" (E32-E33 literally); see REWARD_PRESETS
                "collision_reward": None,  # None: the preset's
                "arrived_reward": None,  # None: the preset's
                "destination_reward_weight": None,  # w_des in -w_des * d_des^2; None: the preset's
                "reward_position_scale": 20.0,  # [m]
                "reward_speed_scale": 10.0,  # [m/s]
                "fast_paths": True,
                "screen_width": 600,
                "screen_height": 600,
                "centering_position": [0.5, 0.5],
                "scaling": 3.0,
            }
        )
        return config

    def define_spaces(self) -> None:
        """
        Create the observation and action types and their spaces.

        They are kept across resets (so are the seeds given to the spaces); the observation is rebuilt only when its
        layout (``n_vehicles``, ``n_waypoints``) changes.
        """
        layout = ObservationLayout(self.config["n_vehicles"], self.config["n_waypoints"])
        if self.observation_type is None or self.observation_type.layout != layout:
            self.observation_type = IntersectionObservation(self, layout)
            self.observation_space = self.observation_type.space()
        if self.action_type is None:
            self.action_type = IntersectionAction(self)
            self.action_space = self.action_type.space()

    @property
    def observation_layout(self) -> ObservationLayout:
        """Blocks of the flat observation."""
        return self.observation_type.layout

    # ------------------------------------------------------------------ configuration

    def configure(self, config: dict | None) -> None:
        """
        Update the configuration and check it: at construction, at ``reset(options={"config": ...})`` and when called.

        :param config: keys of :meth:`default_config` (highway-env's own included) and their new values
        :raises ValueError: on a key that is not a configuration key (naming the closest valid one), leaving the
            configuration unchanged, or on an invalid value
        """
        if config:
            self._check_keys(config)
        super().configure(config)
        self._check_config()

    def _check_keys(self, config: dict) -> None:
        """Raise a ``ValueError`` naming every key of ``config`` missing from :meth:`default_config`, with a hint each."""
        valid = type(self).default_config()
        unknown = [key for key in config if key not in valid]
        if not unknown:
            return
        fixed = AbstractEnv.default_config().keys() - valid.keys()  # highway-env keys this environment does not use
        hints = []
        for key in unknown:
            if key in fixed:
                hints.append(f"{key!r} (highway-env's observation and action factories are not used: the spaces are fixed)")
            else:
                close = difflib.get_close_matches(str(key), list(valid), n=1)
                hints.append(f"{key!r}" + (f" (did you mean {close[0]!r}?)" if close else ""))
        raise ValueError(
            f"unknown configuration key(s) of {type(self).__name__}: {', '.join(hints)}; "
            "valid keys are those of default_config() (docs/environment.md, 'Configuration keys')"
        )

    def _check_config(self) -> None:
        config = self.config
        if config["task"] not in TASK_CHOICES:
            raise ValueError(f"unknown task {config['task']!r}, valid tasks are {', '.join(map(repr, TASK_CHOICES))}")
        if config["ego_dynamics"] not in EGO_DYNAMICS:
            valid = ", ".join(map(repr, EGO_DYNAMICS))
            raise ValueError(f"unknown ego_dynamics {config['ego_dynamics']!r}, valid ones are {valid}")
        sim, pol = config["simulation_frequency"], config["policy_frequency"]
        if not (isinstance(sim, int | np.integer) and isinstance(pol, int | np.integer)) or sim <= 0 or pol <= 0:
            raise ValueError(f"simulation_frequency and policy_frequency must be positive integers, got {sim!r} and {pol!r}")
        if sim % pol:
            raise ValueError(
                f"policy_frequency {pol} Hz must divide simulation_frequency {sim} Hz: otherwise highway-env runs "
                f"{sim // pol} frame(s) of 1/{sim} s per step while the clock advances 1/{pol} s"
            )
        ranges = ("vehicle_speed_range", "ego_speed_range", "ego_longitudinal_range", "acceleration_range", "steering_range")
        for key in ranges:
            low, high = config[key]
            if not low <= high:
                raise ValueError(f"{key} must be [low, high] with low <= high, got {config[key]!r}")
        if not config["acceleration_range"][0] < config["acceleration_range"][1]:
            raise ValueError(f"acceleration_range must not be empty, got {config['acceleration_range']!r}")
        if not config["steering_range"][0] < config["steering_range"][1]:
            raise ValueError(f"steering_range must not be empty, got {config['steering_range']!r}")
        if not 0.0 <= config["spawn_probability"] <= 1.0:
            raise ValueError(f"spawn_probability must be in [0, 1], got {config['spawn_probability']!r}")
        if not 0.0 <= config["initial_exit_share"] <= 1.0:
            raise ValueError(f"initial_exit_share must be in [0, 1], got {config['initial_exit_share']!r}")
        if config["initial_vehicle_count"] < 0 or config["duration"] <= 0:
            raise ValueError("initial_vehicle_count must be >= 0 and duration > 0")
        if config["reward_preset"] not in REWARD_PRESETS:
            valid = ", ".join(map(repr, REWARD_PRESETS))
            raise ValueError(f"unknown reward_preset {config['reward_preset']!r}, valid ones are {valid}")
        weights = self._reward_weights(config)
        for key in ("collision_reward", "arrived_reward"):
            if not np.isfinite(weights[key]):
                raise ValueError(f"{key} must be finite, got {weights[key]!r}")
        weight = weights["destination_reward_weight"]
        if not (np.isfinite(weight) and weight >= 0.0):
            raise ValueError(f"destination_reward_weight must be finite and >= 0 (a cost on the distance), got {weight!r}")
        if config["traffic_model"] not in TRAFFIC_MODELS:
            valid = ", ".join(map(repr, TRAFFIC_MODELS))
            raise ValueError(f"unknown traffic_model {config['traffic_model']!r}, valid ones are {valid}")
        if not config["crash_clear_time"] >= 0.0:
            raise ValueError(f"crash_clear_time must be >= 0 (s), got {config['crash_clear_time']!r}")
        self._vehicle_type()

    @staticmethod
    def _reward_weights(config: dict) -> dict[str, float]:
        """The sparse rewards and w_des of ``config``: its ``reward_preset``, overridden by keys that are not None."""
        weights = dict(REWARD_PRESETS[config["reward_preset"]])
        weights.update({key: float(config[key]) for key in weights if config[key] is not None})
        return weights

    @property
    def reward_weights(self) -> dict[str, float]:
        """``collision_reward``, ``arrived_reward`` and ``destination_reward_weight`` in force (preset and overrides)."""
        return self._reward_weights(self.config)

    @property
    def action_low(self) -> np.ndarray:
        """Physical lower bounds ``[a_lon (m/s^2), delta_f (rad)]`` of the action."""
        return np.array([self.config["acceleration_range"][0], self.config["steering_range"][0]], dtype=np.float64)

    @property
    def action_high(self) -> np.ndarray:
        """Physical upper bounds ``[a_lon (m/s^2), delta_f (rad)]`` of the action."""
        return np.array([self.config["acceleration_range"][1], self.config["steering_range"][1]], dtype=np.float64)

    @property
    def dt(self) -> float:
        """Duration of one control step (s)."""
        return 1.0 / self.config["policy_frequency"]

    @property
    def use_fast_paths(self) -> bool:
        """Whether the fast paths run: config ``fast_paths`` and an installed highway-env they mirror (``fast_paths.py``)."""
        return bool(self.config["fast_paths"]) and fast_paths_available()

    # ------------------------------------------------------------------ reset

    def _reset(self) -> None:
        fast = self.use_fast_paths
        network_class = FastRoadNetwork if fast else RoadNetwork
        if type(getattr(self, "_network", None)) is not network_class:  # the lanes never change: build them once
            self._network = make_network(network_class)
            self.drivable_area = DrivableArea()
            self.junction = JunctionMap(self._network)
        road_class = FastIntersectionRoad if fast else IntersectionRoad
        self.road = road_class(
            network=self._network,
            np_random=self.np_random,
            record_history=self.config["show_trajectories"],
            neighbour_vehicles_connected_lanes=self.config["neighbour_vehicles_connected_lanes"],
            yield_horizon=self.config["yield_horizon"],
            traffic=JunctionTraffic(self.junction, 1.0 / self.config["simulation_frequency"])
            if self.config["traffic_model"] == "junction"
            else None,
        )
        rng = self.np_random
        self.task = TURNS[rng.integers(3)] if self.config["task"] == "random" else self.config["task"]
        lane_id = {"left": 0, "right": 1}.get(self.task, int(rng.integers(2)))
        route = route_for(EGO_ARM, self.task, lane_id)
        ego_lane = self.road.network.get_lane(route[0])
        longitudinal = rng.uniform(*self.config["ego_longitudinal_range"])
        ego = EGO_DYNAMICS[self.config["ego_dynamics"]](
            self.road,
            ego_lane.position(longitudinal, 0.0),
            ego_lane.heading_at(longitudinal),
            rng.uniform(*self.config["ego_speed_range"]),
        )
        ego.route = list(route)
        ego.route_key = tuple(route)
        ego.color = VehicleGraphics.EGO_COLOR
        self.frame_heading = ego_lane.heading_at(0.0)  # observation frame F: x along the ego's approach direction
        cos_h, sin_h = np.cos(self.frame_heading), np.sin(self.frame_heading)
        self.frame_rotation = np.array([[cos_h, sin_h], [-sin_h, cos_h]])
        # Reference lines: lane centres of every route that performs the task (both lanes when going straight)
        lanes = (0, 1) if self.task == "straight" else (lane_id,)
        self.reference_lines = []
        for lane in lanes:
            line_route = route_for(EGO_ARM, self.task, lane)
            goal = sum(self.road.network.get_lane(index).length for index in line_route[:2]) + self.config["arrival_distance"]
            self.reference_lines.append(ReferenceLine(self.road.network, line_route, goal))
        self.exit_arm = exit_arm(EGO_ARM, self.task)
        # The traffic density of an episode is fixed at its reset: a configure() during an episode takes effect at the next
        self._spawn_probability = 1.0 - (1.0 - self.config["spawn_probability"]) ** (5.0 / self.config["policy_frequency"])

        for _ in range(self.config["initial_vehicle_count"]):
            on_exit = bool(rng.uniform() < self.config["initial_exit_share"])
            for _attempt in range(20):
                if self._spawn_vehicle((0.0, ARM_LENGTH - 10.0), avoid=ego, on_exit=on_exit) is not None:
                    break
        self.road.vehicles.append(ego)
        self.controlled_vehicles = [ego]
        self.previous_action = np.zeros(2)
        self.road.enforce_road_rules()  # yielding decisions from the first frame on
        self._measurements = self._measure()
        self._initial_remaining = max(self._measurements["remaining"], 1.0)

    def _spawn_vehicle(
        self,
        longitudinal_range: tuple[float, float],
        avoid: Vehicle | None = None,
        min_gap: float = 15.0,
        ego_clearance: float = 20.0,
        on_exit: bool = False,
    ) -> Vehicle | None:
        """
        Try to place one surrounding vehicle on a random route at a random speed.

        :param longitudinal_range: range of the position along the incoming lane (or the exit lane) (m)
        :param avoid: a vehicle not yet on the road to keep ``ego_clearance`` away from
        :param min_gap: minimum distance to every vehicle on the road (m)
        :param ego_clearance: minimum distance to ``avoid`` (m)
        :param on_exit: place it on the route's exit lane (past the junction) instead of its incoming lane
        :return: the vehicle, or None when the spot was taken
        """
        rng = self.np_random
        arm = int(rng.integers(4))
        turn = TURNS[rng.integers(3)]
        lane_id = {"left": 0, "right": 1}.get(turn, int(rng.integers(2)))
        route = route_for(arm, turn, lane_id)
        longitudinal = rng.uniform(*longitudinal_range)
        speed = rng.uniform(*self.config["vehicle_speed_range"])
        start = 2 if on_exit else 0
        vehicle = self._vehicle_type().make_on_lane(self.road, route[start], longitudinal=longitudinal, speed=speed)
        if any(np.linalg.norm(v.position - vehicle.position) < min_gap for v in self.road.vehicles):
            return None
        if avoid is not None and np.linalg.norm(avoid.position - vehicle.position) < ego_clearance:
            return None
        vehicle.route = list(route[start:])
        vehicle.route_key = tuple(route)
        vehicle.randomize_behavior()
        self.road.vehicles.append(vehicle)
        return vehicle

    def _vehicle_type(self) -> type[Vehicle]:
        """Class of the surrounding vehicles: ``other_vehicles_type``, or the traffic model's own."""
        path = self.config["other_vehicles_type"]
        if path is not None:
            vehicle_type = utils.class_from_path(path)
        elif self.config["traffic_model"] == "junction":
            vehicle_type = JunctionIDMVehicle
        else:
            vehicle_type = IntersectionIDMVehicle
        fast = {IntersectionIDMVehicle: FastIntersectionIDMVehicle, JunctionIDMVehicle: FastJunctionIDMVehicle}
        return fast.get(vehicle_type, vehicle_type) if self.use_fast_paths else vehicle_type

    def _clear_vehicles(self) -> None:
        """
        Remove surrounding vehicles near the end of their exit lane (as highway-env's intersection), and those that
        crashed ``crash_clear_time`` ago or more (wrecks are towed instead of blocking the junction).
        """
        for v in self.road.vehicles:
            if v.crashed and getattr(v, "crash_time", None) is None:
                v.crash_time = self.time

        def is_leaving(vehicle: Vehicle) -> bool:
            return (
                "il" in vehicle.lane_index[0]
                and "o" in vehicle.lane_index[1]
                and vehicle.lane.local_coordinates(vehicle.position)[0] >= vehicle.lane.length - 4 * vehicle.LENGTH
            )

        def is_towed(vehicle: Vehicle) -> bool:
            return vehicle.crashed and self.time - vehicle.crash_time >= self.config["crash_clear_time"] - 1e-9

        self.road.vehicles = [
            v
            for v in self.road.vehicles
            if v in self.controlled_vehicles or not (is_leaving(v) or is_towed(v) or v.route is None)
        ]

    # ------------------------------------------------------------------ step

    def _simulate(self, action: Action | None = None) -> None:
        """
        One control step: highway-env's ``simulation / policy`` frames (the action applied by :class:`IntersectionAction`
        on the first), then vehicles leave and enter, and the new state is measured for observation and reward.

        :param action: normalised action ``[a_lon, delta_f]``
        """
        previous = self.previous_action
        super()._simulate(action)
        self.previous_action = self.action_type.last_action
        self._action_change = self.previous_action - previous
        self._clear_vehicles()
        if self.np_random.uniform() < self._spawn_probability:
            self._spawn_vehicle((0.0, 10.0))
        self._measurements = self._measure()

    def _is_crashed(self) -> bool:
        """Collision with a vehicle, or the ego rectangle off the drivable area."""
        return bool(self.vehicle.crashed or not self._measurements["on_road"])

    def _has_arrived(self) -> bool:
        """The ego reached the arrival zone of its exit arm without crashing."""
        return bool(not self._is_crashed() and self._measurements["arrived"])

    def _is_terminated(self) -> bool:
        """The episode ends on a crash (collision or off the road) or on arrival."""
        return self._is_crashed() or self._has_arrived()

    def _is_truncated(self) -> bool:
        """The ego is frozen: ``duration`` s of control steps without termination (counted in frames, exactly)."""
        frames_per_step = self.config["simulation_frequency"] // self.config["policy_frequency"]
        max_steps = round(self.config["duration"] * self.config["policy_frequency"])
        return not self._is_terminated() and self.steps >= max_steps * frames_per_step

    def _info(self, obs: np.ndarray, action: Action | None = None) -> dict:
        """
        Outcome flags, task, ego speed and the reward terms of the step (empty after ``reset``).

        :param obs: the observation of the current state
        :param action: the action of the step (highway-env's ``reset`` passes a sample, unused)
        """
        arrived = self._has_arrived()
        return {
            "crashed": self._is_crashed(),
            "offroad": not self._measurements["on_road"],
            "arrived": arrived,
            "frozen": self._is_truncated(),
            "is_success": arrived,
            "task": self.task,
            "speed": float(self.vehicle.speed),
            "rewards": self._rewards(action) if self.steps else {},
        }

    # ------------------------------------------------------------------ geometry shared by obs, reward and scene

    def _circles(self, vehicles: list[Vehicle]) -> tuple[np.ndarray, np.ndarray]:
        """Three circle centres per vehicle and their velocities over ground, shapes (len, 3, 2)."""
        if not vehicles:
            return np.zeros((0, 3, 2)), np.zeros((0, 3, 2))
        centres, velocities = [], []
        for v in vehicles:
            direction = v.direction
            normal = np.array([-direction[1], direction[0]])
            if isinstance(v, tuple(EGO_DYNAMICS.values())):
                centre_velocity, yaw_rate = v.velocity, v.yaw_rate
            else:  # highway-env's kinematic model: the centre moves along heading + slip angle beta
                beta = np.arctan(0.5 * np.tan(v.action["steering"]))
                centre_velocity = v.speed * np.array([np.cos(v.heading + beta), np.sin(v.heading + beta)])
                yaw_rate = v.speed * np.sin(beta) / (v.LENGTH / 2)
            centres.append(v.position + CIRCLE_OFFSETS[:, None] * direction)
            velocities.append(centre_velocity + (yaw_rate * CIRCLE_OFFSETS)[:, None] * normal)
        return np.array(centres), np.array(velocities)

    def _measure(self) -> dict:
        """Distances, reference-line projections and termination geometry of the current state."""
        ego = self.vehicle
        others = [v for v in self.road.vehicles if v is not ego]
        ego_circles = ego.position + CIRCLE_OFFSETS[:, None] * ego.direction
        other_circles, other_velocities = self._circles(others)
        if others:
            gaps = np.linalg.norm(ego_circles[None, :, None] - other_circles[:, None, :], axis=-1) - 2 * CIRCLE_RADIUS
            d_veh = float(gaps.min())
        else:
            d_veh = np.inf
        boundary, boundary_distances = self.drivable_area.closest_points(ego_circles)
        d_road = float(boundary_distances.min()) - CIRCLE_RADIUS
        corners = ego.polygon()[:4]
        on_road = bool(np.all(self.drivable_area.contains(corners)))
        local = rotation(self.exit_arm).T @ ego.position
        arrived = bool(local[1] >= BOX_HALF_SIZE + self.config["arrival_distance"] and -2 * LANE_WIDTH <= local[0] <= 0.0)

        errors, projections = [], []
        yaw_rate = ego.yaw_rate
        for line in self.reference_lines:
            point, arc, heading = line.project(ego.position)
            error = np.array(
                [
                    (point[0] - ego.position[0]) / self.config["reward_position_scale"],
                    (point[1] - ego.position[1]) / self.config["reward_position_scale"],
                    (self.config["reference_speed"] - ego.speed) / self.config["reward_speed_scale"],
                    (0.0 - ego.lateral_speed) / self.config["reward_speed_scale"],
                    utils.wrap_to_pi(heading - ego.heading),
                    0.0 - yaw_rate,
                ]
            )
            errors.append(float(error @ (Q_WEIGHTS * error)))
            projections.append(arc)
        best = int(np.argmin(errors))
        line = self.reference_lines[best]
        return {
            "others": others,
            "other_circles": other_circles,
            "other_velocities": other_velocities,
            "ego_circles": ego_circles,
            "d_veh": d_veh,
            "d_road": d_road,
            "boundary": boundary.reshape(-1, 2)[boundary_distances.ravel() <= self.config["boundary_radius"]],
            "on_road": on_road,
            "arrived": arrived,
            "r_ref": errors[best],
            "line": line,
            "arc": projections[best],
            "remaining": max(line.goal - projections[best], 0.0),
        }

    # ------------------------------------------------------------------ reward (E32-E33)

    def _reward(self, action: Action) -> float:
        """
        Reward E32-E33 of the step just taken: the sum of :meth:`_rewards`.

        :param action: the action of the step
        """
        return float(sum(self._rewards(action).values()))

    def _rewards(self, action: Action) -> dict[str, float]:
        """
        Every term of E32-E33; the reward is their sum (choices in docs/environment.md, "Paper mapping: reward").

        :param action: the action of the step; the terms use it as applied (clipped), with its change since the last step
        """
        m = self._measurements
        action = self.previous_action  # as applied this step (the next observation's "previous action")
        delta_u = self._action_change
        crashed, arrived = self._is_crashed(), self._has_arrived()
        d_veh = m["d_veh"]
        if d_veh > 5.0:
            r_safe = 0.0
        elif d_veh > 0.5:
            r_safe = -(1.0 - d_veh / 5.0)
        else:
            r_safe = -3.0 * (1.0 - d_veh / 5.0)
        d_des = m["remaining"] / self._initial_remaining
        weights = self.reward_weights
        return {
            "collision": weights["collision_reward"] if crashed else 0.0,  # E32b
            "arrival": weights["arrived_reward"] if arrived else 0.0,  # E32c
            "reference": 3.0 / (1.0 + m["r_ref"]),  # E33a-b
            "action": -float(action @ (R_U_WEIGHTS * action) + delta_u @ (R_DELTA_WEIGHTS * delta_u)),  # E33c, r_act
            "destination": -weights["destination_reward_weight"] * d_des**2,  # E33c, r_des (weighted)
            "safety": r_safe,  # E33d
        }

    # ------------------------------------------------------------------ safety-filter view

    def scene(self) -> Scene:
        """
        Plain description of the current step for the safety filter (conventions in ``sb3_usdc/safety/scene.py``).

        Obstacles: three circles (radius :data:`CIRCLE_RADIUS`) per surrounding vehicle within
        ``perception_distance``, with the velocity over ground of each circle centre. Boundary points: for every kerb
        element (8 straight kerbs, 4 corner arcs) its closest point to each ego circle centre, kept when within
        ``boundary_radius``. Path: the centre line of the ego's route (``junction.RoutePath``) and the arc length of its
        box entry (stop line), for the filter's path rows. Predictions at :data:`PREDICTION_TIMES`, at each vehicle's
        current speed along the routes its lane allows (perception, not the vehicle's own route): before the box one
        trajectory per manoeuvre of its lane (straight on and a turn), in the box and after it the one route its lane
        is on (``prediction_owners`` names the circle of each trajectory).
        """
        ego = self.vehicle
        path = self.junction.paths[ego.route_key]
        m = self._measurements
        near = [
            i
            for i, v in enumerate(m["others"])
            if np.linalg.norm(v.position - ego.position) < self.config["perception_distance"]
        ]
        centres, velocities = m["other_circles"][near], m["other_velocities"][near]
        times = np.asarray(PREDICTION_TIMES)
        trajectories, owners = [], []
        for k, i in enumerate(near):
            vehicle = m["others"][i]
            # every manoeuvre its lane allows before the box (straight on or turning), the one its lane tells after
            routes = self.junction.incoming.get(vehicle.lane_index) or self.junction.possible_routes(vehicle.lane_index)[:1]
            for key in routes:
                route = self.junction.paths[key]
                arc = route.project(vehicle.position[None])[0][0] + vehicle.speed * times
                trajectories.append(route.point_at((arc[:, None] + CIRCLE_OFFSETS[None]).ravel()).reshape(-1, 3, 2))
            if not routes:  # off every route: constant velocity
                trajectories.append(centres[k][None] + times[:, None, None] * velocities[k][None])
            owners.extend([3 * k + np.arange(3)] * max(len(routes), 1))
        predictions = np.concatenate(trajectories, axis=1) if trajectories else np.zeros((len(times), 0, 2))
        return Scene(
            ego_state=np.array([*ego.rear_axle, ego.speed, ego.heading]),
            wheelbase=ego.WHEELBASE,
            ego_circle_offsets=ego.REAR_AXLE_OFFSET + CIRCLE_OFFSETS,
            ego_radius=CIRCLE_RADIUS,
            obstacle_centers=centres.reshape(-1, 2),
            obstacle_radii=np.full(3 * len(near), CIRCLE_RADIUS),
            obstacle_velocities=velocities.reshape(-1, 2),
            boundary_points=np.unique(m["boundary"], axis=0),
            action_low=self.action_low,
            action_high=self.action_high,
            dt=self.dt,
            path_points=path.points,
            path_box_entry=path.box_entry,
            prediction_times=times,
            obstacle_predictions=predictions,
            prediction_owners=np.concatenate(owners) if owners else np.zeros(0, dtype=int),
        )
