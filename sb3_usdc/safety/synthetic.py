"""Synthetic scenes on the exact kinematic bicycle (E23): a tiny gym environment for tests, examples and benchmarks.

The ego follows E23 exactly (forward Euler with the control-step ``dt``); surrounding vehicles are three circles
each, moving at constant velocity; road edges are static boundary points. :meth:`SyntheticSceneEnv.scene` returns
the :class:`~sb3_usdc.scene.Scene` the safety filter consumes, like the intersection environment does.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from sb3_usdc.safety.constraints import BarrierPairs, barrier_values
from sb3_usdc.scene import Scene

EGO_OFFSETS = (-0.3, 1.25, 2.8)
EGO_RADIUS = 1.1
VEHICLE_OFFSETS = (-1.55, 0.0, 1.55)
VEHICLE_RADIUS = 1.1
WHEELBASE = 2.5


def bicycle_step(state: np.ndarray, action: np.ndarray, wheelbase: float, dt: float) -> np.ndarray:
    """
    One step of E23: ``[x, y, v, phi] -> [x + dt v cos phi, y + dt v sin phi, v + dt a, phi + dt v tan(delta) / L]``.

    :param state: ``[x, y, v, phi]``
    :param action: physical ``[a_lon, delta_f]``
    """
    x, y, v, phi = state
    a, delta = action
    return np.array([x + dt * v * np.cos(phi), y + dt * v * np.sin(phi), v + dt * a, phi + dt * v * np.tan(delta) / wheelbase])


def vehicle_circles(vehicles: np.ndarray, offsets: tuple[float, ...] = VEHICLE_OFFSETS) -> tuple[np.ndarray, np.ndarray]:
    """
    Circle centres and velocities of vehicles ``[x, y, heading, speed]`` (centre of the vehicle).

    :return: centres (3 n, 2) and velocities (3 n, 2)
    """
    vehicles = np.asarray(vehicles, dtype=np.float64).reshape(-1, 4)
    heading = np.stack([np.cos(vehicles[:, 2]), np.sin(vehicles[:, 2])], axis=1)
    centers = vehicles[:, None, :2] + np.asarray(offsets)[None, :, None] * heading[:, None, :]
    velocities = np.repeat((vehicles[:, 3:4] * heading)[:, None, :], len(offsets), axis=1)
    return centers.reshape(-1, 2), velocities.reshape(-1, 2)


class SyntheticSceneEnv(gym.Env):
    """
    Ego on E23 among constant-velocity vehicles and static road-boundary points; normalised actions in [-1, 1]^2.

    The observation is the ego state followed by every vehicle's ``[x, y, heading, speed]``; the reward is the
    distance travelled; an episode ends on contact (any ``h < 0``) or after ``max_steps``.

    :param ego_state: initial ``[x, y, v, phi]`` of the rear axle
    :param vehicles: initial vehicles ``[x, y, heading, speed]``, shape (n, 4)
    :param boundary_points: fixed road-boundary points, shape (B, 2)
    :param kerb_y: optional straight kerb ``y = kerb_y``: its closest point to each ego circle is added to the
        boundary points every step (how the intersection environment reports its kerbs)
    :param dt: control step (s)
    :param max_steps: episode length
    :param action_low: physical lower bounds ``[a_lon, delta_f]``
    :param action_high: physical upper bounds
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(
        self,
        ego_state: np.ndarray = (0.0, 0.0, 8.0, 0.0),
        vehicles: np.ndarray = ((25.0, 0.0, 0.0, 0.0),),
        boundary_points: np.ndarray = (),
        kerb_y: float | None = None,
        dt: float = 0.1,
        max_steps: int = 60,
        action_low: np.ndarray = (-5.0, -np.pi / 4),
        action_high: np.ndarray = (3.0, np.pi / 4),
    ):
        super().__init__()
        self.initial_ego = np.asarray(ego_state, dtype=np.float64)
        self.initial_vehicles = np.asarray(vehicles, dtype=np.float64).reshape(-1, 4)
        self.boundary_points = np.asarray(boundary_points, dtype=np.float64).reshape(-1, 2)
        self.kerb_y = kerb_y
        self.dt = dt
        self.max_steps = max_steps
        self.action_low = np.asarray(action_low, dtype=np.float64)
        self.action_high = np.asarray(action_high, dtype=np.float64)
        n_obs = 4 + 4 * len(self.initial_vehicles)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(n_obs,), dtype=np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self.ego = self.initial_ego.copy()
        self.vehicles = self.initial_vehicles.copy()
        self.steps = 0

    def _obs(self) -> np.ndarray:
        return np.concatenate([self.ego, self.vehicles.ravel()]).astype(np.float32)

    def scene(self) -> Scene:
        """The current :class:`~sb3_usdc.scene.Scene`."""
        centers, velocities = vehicle_circles(self.vehicles)
        boundary = self.boundary_points
        if self.kerb_y is not None:
            heading = np.array([np.cos(self.ego[3]), np.sin(self.ego[3])])
            feet = self.ego[:2] + np.asarray(EGO_OFFSETS)[:, None] * heading
            feet[:, 1] = self.kerb_y
            boundary = np.concatenate([boundary, feet])
        return Scene(
            ego_state=self.ego.copy(),
            wheelbase=WHEELBASE,
            ego_circle_offsets=np.array(EGO_OFFSETS),
            ego_radius=EGO_RADIUS,
            obstacle_centers=centers,
            obstacle_radii=np.full(len(centers), VEHICLE_RADIUS),
            obstacle_velocities=velocities,
            boundary_points=boundary,
            action_low=self.action_low,
            action_high=self.action_high,
            dt=self.dt,
        )

    def min_barrier(self) -> float:
        """Smallest ``h`` (E24) over every ego circle against every obstacle circle and boundary point."""
        return min_barrier(self.scene())

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self.ego = self.initial_ego.copy()
        self.vehicles = self.initial_vehicles.copy()
        self.steps = 0
        return self._obs(), {"min_h": self.min_barrier()}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        physical = self.scene().to_physical(action)
        previous = self.ego[:2].copy()
        self.ego = bicycle_step(self.ego, physical, WHEELBASE, self.dt)
        self.ego[2] = max(self.ego[2], 0.0)  # no reversing
        heading = np.stack([np.cos(self.vehicles[:, 2]), np.sin(self.vehicles[:, 2])], axis=1)
        self.vehicles[:, :2] += self.dt * self.vehicles[:, 3:4] * heading
        self.steps += 1
        min_h = self.min_barrier()
        reward = float(np.linalg.norm(self.ego[:2] - previous))
        return self._obs(), reward, min_h < 0.0, self.steps >= self.max_steps, {"min_h": min_h}


def min_barrier(scene: Scene) -> float:
    """Smallest ``h`` of E24 over all ego circles against all obstacle circles and boundary points of ``scene``."""
    n_points = len(scene.obstacle_centers) + len(scene.boundary_points)
    if n_points == 0:
        return float("inf")
    offsets = np.repeat(scene.ego_circle_offsets, n_points)
    points = np.tile(np.concatenate([scene.obstacle_centers, scene.boundary_points]), (3, 1))
    radii = np.concatenate([scene.ego_radius + scene.obstacle_radii, np.full(len(scene.boundary_points), scene.ego_radius)])
    radii = np.tile(radii, 3)
    pairs = BarrierPairs(offsets, points, np.zeros_like(points), radii, np.zeros(len(radii), dtype=bool))
    return float(np.min(barrier_values(scene.ego_state, pairs)))


def random_scenes(n: int, seed: int = 0) -> list[Scene]:
    """
    Random scenes (benchmarks, fuzz tests): the ego at 4-10 m/s heading +x among 1-5 vehicles 5-30 m ahead and up to
    12 m to either side, any heading, 0-9 m/s, with a kerb 2-4 m to the left.
    """
    rng = np.random.default_rng(seed)
    scenes = []
    for _ in range(n):
        n_vehicles = int(rng.integers(1, 6))
        vehicles = np.column_stack(
            [rng.uniform(5, 30, n_vehicles), rng.uniform(-12, 12, n_vehicles), rng.uniform(-np.pi, np.pi, n_vehicles)]
        )
        vehicles = np.column_stack([vehicles, rng.uniform(0, 9, n_vehicles)])
        env = SyntheticSceneEnv(ego_state=(0.0, 0.0, rng.uniform(4, 10), 0.0), vehicles=vehicles, kerb_y=rng.uniform(2, 4))
        scenes.append(env.scene())
    return scenes
