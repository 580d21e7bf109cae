"""Unsignalized four-lane intersection of the paper (section IV-A/B) on highway-env.

See ``docs/environment.md`` for the full description: road, traffic, ego dynamics, observation (with its
normalisation), reward (with every choice the paper leaves open), timing, episode end and the fast code paths.
"""

from __future__ import annotations

import difflib

import numpy as np
from highway_env import utils
from highway_env.envs.common.abstract import AbstractEnv
from highway_env.envs.common.action import Action
from highway_env.road.road import RoadNetwork
from highway_env.vehicle.graphics import VehicleGraphics
from highway_env.vehicle.kinematics import Vehicle

from sb3_usdc.envs.action import IntersectionAction
from sb3_usdc.envs.fast_paths import (
    FastIntersectionIDMVehicle,
    FastIntersectionRoad,
    FastJunctionIDMVehicle,
    FastRoadNetwork,
    fast_paths_available,
)
from sb3_usdc.envs.junction import JunctionMap, ReferenceLine
from sb3_usdc.envs.layout import TASKS, ObservationLayout
from sb3_usdc.envs.measurements import Measurements, measure
from sb3_usdc.envs.observation import IntersectionObservation
from sb3_usdc.envs.rendering import offscreen_video_driver
from sb3_usdc.envs.road import ARM_LENGTH, MAJOR_ROADS, DrivableArea, IntersectionRoad, exit_arm, make_network, route_for
from sb3_usdc.envs.scene_builder import build_scene
from sb3_usdc.envs.traffic import JunctionIDMVehicle, JunctionTraffic
from sb3_usdc.envs.vehicles import EGO_DYNAMICS, IntersectionIDMVehicle
from sb3_usdc.scene import Scene

TASK_CHOICES = (*TASKS, "random")
TRAFFIC_MODELS = ("junction", "highway-env")
REWARD_PRESETS = {
    # E32-E33 as printed: -50 for a collision, +50 for an arrival, -d_des^2 (normalised d_des)
    "paper": {"collision_reward": -50.0, "arrived_reward": 50.0, "destination_reward_weight": 1.0},
    # Returns by outcome as Table I implies (docs/environment.md, "Reward calibration"): a collision episode clearly
    # negative at 5 and 10 Hz, waiting below zero and above a collision, an expert's success about +230 at 10 Hz
    "calibrated": {"collision_reward": -250.0, "arrived_reward": 100.0, "destination_reward_weight": 1.0},
}
# Reward E33 weights of the paper on the normalised action and its change
R_U_WEIGHTS = np.array([0.05, 0.02])
R_DELTA_WEIGHTS = np.array([0.2, 0.3])

EGO_ARM = 0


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
                "traffic_model": "junction",  # or "highway-env" (its RegulatedRoad yielding)
                "other_vehicles_type": None,  # None: the traffic model's own vehicle class
                "yield_horizon": 2.0,  # [s] ("highway-env" traffic model only)
                "crash_clear_time": 2.0,  # [s] crashed surrounding vehicles leave the road after this time
                "yielding_share": 1.0,  # share of surrounding vehicles that give way at all ("junction" traffic)
                "major_road": "crossing",  # the road with the right of way: "crossing", "ego" or "none" (road.MAJOR_ROADS)
                "turn_tracking_margin": 0.0,  # widening of a turning car's path test for the ego in the box [m] (traffic)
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
        choices = {"task": TASK_CHOICES, "ego_dynamics": EGO_DYNAMICS, "reward_preset": REWARD_PRESETS}
        choices.update(traffic_model=TRAFFIC_MODELS, major_road=MAJOR_ROADS)
        for key, valid in choices.items():
            if config[key] not in valid:
                raise ValueError(f"unknown {key} {config[key]!r}, valid ones are {', '.join(map(repr, valid))}")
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
            if not config[key][0] <= config[key][1]:
                raise ValueError(f"{key} must be [low, high] with low <= high, got {config[key]!r}")
        for key in ("acceleration_range", "steering_range"):
            if not config[key][0] < config[key][1]:
                raise ValueError(f"{key} must not be empty, got {config[key]!r}")
        for key in ("spawn_probability", "initial_exit_share", "yielding_share"):
            if not 0.0 <= config[key] <= 1.0:
                raise ValueError(f"{key} must be in [0, 1], got {config[key]!r}")
        if config["initial_vehicle_count"] < 0 or config["duration"] <= 0:
            raise ValueError("initial_vehicle_count must be >= 0 and duration > 0")
        weights = self._reward_weights(config)
        for key in ("collision_reward", "arrived_reward"):
            if not np.isfinite(weights[key]):
                raise ValueError(f"{key} must be finite, got {weights[key]!r}")
        weight = weights["destination_reward_weight"]
        if not (np.isfinite(weight) and weight >= 0.0):
            raise ValueError(f"destination_reward_weight must be finite and >= 0 (a cost on the distance), got {weight!r}")
        if config["yielding_share"] < 1.0 and config["traffic_model"] != "junction":
            raise ValueError("yielding_share < 1 needs traffic_model 'junction' (highway-env's road decides its yielding)")
        for key in ("crash_clear_time", "turn_tracking_margin"):  # s, m
            if isinstance(config[key], bool) or not (isinstance(config[key], int | float) and 0.0 <= config[key] < np.inf):
                raise ValueError(f"{key} must be a finite number >= 0, got {config[key]!r}")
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

    def render(self) -> np.ndarray | None:
        """highway-env's ``render``; for ``"rgb_array"`` its viewer is made headless (``rendering.py``) whatever SDL says."""
        if self.render_mode == "rgb_array" and self.viewer is None:
            with offscreen_video_driver():
                return super().render()
        return super().render()

    @property
    def use_fast_paths(self) -> bool:
        """Whether the fast paths run: config ``fast_paths`` and an installed highway-env they mirror (``fast_paths.py``)."""
        return bool(self.config["fast_paths"]) and fast_paths_available()

    def _reset(self) -> None:
        fast = self.use_fast_paths
        network_class = FastRoadNetwork if fast else RoadNetwork
        if getattr(self, "_network_key", None) != (network_class, self.config["major_road"]):  # build the lanes once
            self._network_key = (network_class, self.config["major_road"])
            self._network = make_network(network_class, self.config["major_road"])
            self.drivable_area = DrivableArea()
            self.junction = JunctionMap(self._network)
        road_class = FastIntersectionRoad if fast else IntersectionRoad
        frame = 1.0 / self.config["simulation_frequency"]
        self.road = road_class(
            network=self._network,
            np_random=self.np_random,
            record_history=self.config["show_trajectories"],
            neighbour_vehicles_connected_lanes=self.config["neighbour_vehicles_connected_lanes"],
            yield_horizon=self.config["yield_horizon"],
            traffic=JunctionTraffic(self.junction, frame, turn_margin=float(self.config["turn_tracking_margin"]))
            if self.config["traffic_model"] == "junction"
            else None,
        )
        rng = self.np_random
        self.task = TASKS[rng.integers(3)] if self.config["task"] == "random" else self.config["task"]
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
        self.measurements = self._measure()
        self.initial_remaining = max(self.measurements.remaining, 1.0)
        """Distance to the goal at reset (m, at least 1): the scale of ``d_des``."""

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
        turn = TASKS[rng.integers(3)]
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
        if self.config["yielding_share"] < 1.0:  # no draw at the default: the traffic of 1.0 stays as it was
            vehicle.yields = bool(rng.uniform() < self.config["yielding_share"])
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
        self.measurements = self._measure()

    def _is_crashed(self) -> bool:
        """Collision with a vehicle, or the ego rectangle off the drivable area."""
        return bool(self.vehicle.crashed or not self.measurements.on_road)

    def _has_arrived(self) -> bool:
        """The ego reached the arrival zone of its exit arm without crashing."""
        return bool(not self._is_crashed() and self.measurements.arrived)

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
            "offroad": not self.measurements.on_road,
            "arrived": arrived,
            "frozen": self._is_truncated(),
            "is_success": arrived,
            "task": self.task,
            "speed": float(self.vehicle.speed),
            "rewards": self._rewards(action) if self.steps else {},
        }

    # ------------------------------------------------------------------ geometry shared by obs, reward and scene
    def _measure(self) -> Measurements:
        """The measurements of the current state (:func:`~sb3_usdc.envs.measurements.measure`)."""
        return measure(self.vehicle, self.road.vehicles, self.drivable_area, self.reference_lines, self.exit_arm, self.config)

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
        m = self.measurements
        action = self.previous_action  # as applied this step (the next observation's "previous action")
        delta_u = self._action_change
        crashed, arrived = self._is_crashed(), self._has_arrived()
        d_veh = m.d_veh
        if d_veh > 5.0:
            r_safe = 0.0
        elif d_veh > 0.5:
            r_safe = -(1.0 - d_veh / 5.0)
        else:
            r_safe = -3.0 * (1.0 - d_veh / 5.0)
        d_des = m.remaining / self.initial_remaining
        weights = self.reward_weights
        return {
            "collision": weights["collision_reward"] if crashed else 0.0,  # E32b
            "arrival": weights["arrived_reward"] if arrived else 0.0,  # E32c
            "reference": 3.0 / (1.0 + m.r_ref),  # E33a-b
            "action": -float(action @ (R_U_WEIGHTS * action) + delta_u @ (R_DELTA_WEIGHTS * delta_u)),  # E33c, r_act
            "destination": -weights["destination_reward_weight"] * d_des**2,  # E33c, r_des (weighted)
            "safety": r_safe,  # E33d
        }

    # ------------------------------------------------------------------ safety-filter view

    def scene(self) -> Scene:
        """The safety filter's view of the current step (:func:`~sb3_usdc.envs.scene_builder.build_scene`)."""
        return build_scene(
            self.vehicle,
            self.measurements,
            self.junction,
            self.config["perception_distance"],
            self.action_low,
            self.action_high,
            self.dt,
        )
