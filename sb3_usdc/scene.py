"""Plain scene description consumed by the HOCBF safety filter, filled by the environment (numpy only).

The environment (or any other simulator) fills a :class:`Scene` once per control step; the
safety filter needs nothing else, so it can be tested on synthetic scenes without highway-env.

Conventions (SI units, world frame, angles in radians):

* ``ego_state = [x, y, v, phi]`` is the state of the kinematic bicycle of the paper (E23): ``(x, y)``
  is the *reference point* whose velocity is ``v * (cos phi, sin phi)`` (the rear axle of E23, for
  which ``phi_dot = v * tan(delta_f) / L``).
* The ego envelope is three circles of radius ``ego_radius`` centred at
  ``(x, y) + ego_circle_offsets[i] * (cos phi, sin phi)``: offsets are signed distances along the
  heading from the reference point.
* Obstacles are circles (three per surrounding vehicle) with centre, radius and the centre's
  velocity over ground (``obstacle_velocities``, used for constant-velocity prediction).
* Road-boundary points are points on the drivable-area edge near the ego (radius 0: the constraint
  keeps each ego circle ``ego_radius`` away from them, E24).
* ``action_low`` / ``action_high`` are the physical bounds ``[a_lon (m/s^2), delta_f (rad)]`` that
  the normalised action ``[-1, 1]^2`` maps to linearly.
* ``dt`` is the real duration of one control step (s), i.e. ``1 / policy_frequency``.
* ``path_points`` (optional) is the centre line of the ego's route as a polyline, and ``path_box_entry`` the arc
  length along it (from its first point) of the junction box entry (the stop line); the path rows of the filter
  (``constraints="path"``) measure distances along it. Without a path they use the straight line along the heading.
  ``path_first_conflict`` (optional) is the arc length where the route's first conflict zone with another route
  begins (the junction map's), where the path rows with ``PathRows(wait_point="conflict")`` wait for a conflict
  further on.
* ``obstacle_predictions`` (optional) are predicted obstacle circle centres at ``prediction_times`` (s from now,
  the first 0), e.g. along the lane a vehicle is on; the path rows predict at constant velocity without them. One
  trajectory per obstacle circle, or several (one per manoeuvre a vehicle may make: straight on or turning), with
  ``prediction_owners`` naming the circle of each.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields

import numpy as np

from sb3_usdc.geometry import to_normalized, to_physical

MAX_MAGNITUDE = 1e9
"""Largest magnitude of any entry of a :class:`Scene` (SI units): the rows multiply up to four such numbers, which
stays far from float64's overflow (1e308); a million kilometres, velocities and times alike are far below it."""


@dataclass(frozen=True)
class Scene:
    """
    One control step's geometry for the safety filter (see the module docstring for conventions).

    Immutable: the arrays are read-only copies of the arguments, so a validated scene cannot be changed afterwards
    (writing into one raises numpy's ``ValueError: assignment destination is read-only``).

    :param ego_state: ``[x, y, v, phi]`` of the E23 reference point, shape (4,)
    :param wheelbase: wheelbase ``L`` (m)
    :param ego_circle_offsets: signed offsets of the three ego circle centres along the heading (m), shape (3,)
    :param ego_radius: radius of each ego circle (m)
    :param obstacle_centers: obstacle circle centres (m), shape (K, 2)
    :param obstacle_radii: obstacle circle radii (m), shape (K,)
    :param obstacle_velocities: velocity of each obstacle centre (m/s), shape (K, 2)
    :param boundary_points: road-boundary points near the ego (m), shape (B, 2)
    :param action_low: physical lower bounds ``[a_lon, delta_f]``, shape (2,)
    :param action_high: physical upper bounds ``[a_lon, delta_f]``, shape (2,)
    :param dt: duration of one control step (s)
    :param path_points: the ego route's centre line, shape (P, 2) with P = 0 (none) or P >= 2
    :param path_box_entry: arc length of the box entry along ``path_points`` (m), None: no box
    :param path_first_conflict: arc length along ``path_points`` where the route's first conflict zone with another
        route begins (m), None: not known (the path rows then wait at the box entry)
    :param prediction_times: times of ``obstacle_predictions`` (s, increasing from 0), shape (T,) (T = 0: none)
    :param obstacle_predictions: predicted centre trajectories of the obstacle circles, shape (T, M, 2): one per circle
        (M = K) without ``prediction_owners``
    :param prediction_owners: the obstacle circle (index into ``obstacle_centers``) of each predicted trajectory, shape
        (M,) (empty: trajectory ``k`` is circle ``k``'s)
    :raises ValueError: for arrays of the wrong shape or with non-finite entries (or entries beyond
        :data:`MAX_MAGNITUDE`), obstacle arrays of different lengths, a non-positive (or non-finite) wheelbase, radius or
        ``dt``, ``action_low >= action_high`` or steering bounds outside ``(-pi/2, pi/2)``
    """

    ego_state: np.ndarray
    wheelbase: float
    ego_circle_offsets: np.ndarray
    ego_radius: float
    obstacle_centers: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    obstacle_radii: np.ndarray = field(default_factory=lambda: np.zeros(0))
    obstacle_velocities: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    boundary_points: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    action_low: np.ndarray = field(default_factory=lambda: np.array([-5.0, -np.pi / 4]))
    action_high: np.ndarray = field(default_factory=lambda: np.array([3.0, np.pi / 4]))
    dt: float = 0.2
    path_points: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    path_box_entry: float | None = None
    path_first_conflict: float | None = None
    prediction_times: np.ndarray = field(default_factory=lambda: np.zeros(0))
    obstacle_predictions: np.ndarray = field(default_factory=lambda: np.zeros((0, 0, 2)))
    prediction_owners: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))

    def __post_init__(self) -> None:
        self._validate()
        self._freeze()

    def _validate(self) -> None:
        """The checks of the class docstring; array fields become float64 arrays (``prediction_owners`` int64)."""

        def as_array(name: str, shape: tuple[int | None, ...]) -> None:
            value = np.asarray(getattr(self, name), dtype=np.float64)
            if value.ndim != len(shape) or any(s is not None and s != v for s, v in zip(shape, value.shape, strict=True)):
                raise ValueError(f"Scene.{name} must have shape {shape} (None = any), got {value.shape}")
            if value.size and not (-MAX_MAGNITUDE <= value.min() and value.max() <= MAX_MAGNITUDE):  # NaN fails too
                raise ValueError(f"Scene.{name} must be finite, every entry within +-{MAX_MAGNITUDE:g}, got {value}")
            object.__setattr__(self, name, value)

        as_array("ego_state", (4,))
        as_array("ego_circle_offsets", (3,))
        as_array("obstacle_centers", (None, 2))
        as_array("obstacle_radii", (None,))
        as_array("obstacle_velocities", (None, 2))
        as_array("boundary_points", (None, 2))
        as_array("action_low", (2,))
        as_array("action_high", (2,))
        as_array("path_points", (None, 2))
        if len(self.path_points) == 1:
            raise ValueError("Scene.path_points must hold no point or at least 2")
        as_array("prediction_times", (None,))
        as_array("obstacle_predictions", (len(self.prediction_times), None, 2))
        owners = np.asarray(self.prediction_owners)
        if owners.ndim != 1 or (len(owners) and not np.issubdtype(owners.dtype, np.integer)):
            raise ValueError(f"Scene.prediction_owners must be a 1-D array of obstacle indices, got {owners!r}")
        object.__setattr__(self, "prediction_owners", owners.astype(np.int64))
        if len(self.prediction_times) and (
            len(self.obstacle_predictions[0]) != (len(owners) if len(owners) else len(self.obstacle_centers))
            or self.prediction_times[0] != 0.0
            or np.any(np.diff(self.prediction_times) <= 0.0)
        ):
            raise ValueError(
                "Scene.obstacle_predictions must predict every obstacle circle (or one trajectory per entry of "
                "prediction_owners) at prediction_times increasing from 0"
            )
        if len(owners) and (
            not len(self.prediction_times)
            or owners.min() < 0
            or owners.max() >= len(self.obstacle_centers)
            or len(np.unique(owners)) != len(self.obstacle_centers)
        ):
            raise ValueError(
                "Scene.prediction_owners must come with obstacle_predictions and name every obstacle circle "
                f"(indices 0 to {len(self.obstacle_centers) - 1}), got {owners}"
            )
        for name in ("path_box_entry", "path_first_conflict"):
            value = getattr(self, name)
            if value is not None and not abs(value) <= MAX_MAGNITUDE:
                raise ValueError(f"Scene.{name} must be None or within +-{MAX_MAGNITUDE:g}, got {value}")
        n_obstacles = len(self.obstacle_centers)
        if len(self.obstacle_radii) != n_obstacles or len(self.obstacle_velocities) != n_obstacles:
            raise ValueError(
                "Scene.obstacle_centers, obstacle_radii and obstacle_velocities must have the same length, "
                f"got {n_obstacles}, {len(self.obstacle_radii)}, {len(self.obstacle_velocities)}"
            )
        if not all(0 < value <= MAX_MAGNITUDE for value in (self.wheelbase, self.ego_radius, self.dt)):  # NaN fails
            raise ValueError(
                f"Scene.wheelbase, ego_radius and dt must be finite and positive (at most {MAX_MAGNITUDE:g}), "
                f"got {self.wheelbase}, {self.ego_radius}, {self.dt}"
            )
        if n_obstacles and self.obstacle_radii.min() <= 0:
            raise ValueError(f"Scene.obstacle_radii must be positive, got {self.obstacle_radii}")
        if np.any(self.action_low >= self.action_high):
            raise ValueError(f"Scene.action_low must be below action_high, got {self.action_low} and {self.action_high}")
        if not -np.pi / 2 < self.action_low[1] < self.action_high[1] < np.pi / 2:  # (the order is checked above)
            raise ValueError(
                f"Scene steering bounds must lie inside (-pi/2, pi/2), got {self.action_low[1]} and {self.action_high[1]}"
            )

    def _freeze(self) -> None:
        """
        Replace every array field (whatever its name or dtype) by a read-only copy: a validated record cannot be
        changed afterwards, neither through its own arrays nor through the caller's.
        """
        for name in (f.name for f in fields(self)):
            value = getattr(self, name)
            if isinstance(value, np.ndarray):
                frozen = value.copy()
                frozen.flags.writeable = False
                object.__setattr__(self, name, frozen)

    def predicted_trajectories(self) -> tuple[np.ndarray, np.ndarray]:
        """
        The predicted obstacle trajectories and the circle of each (``prediction_owners``, or one per circle).

        :return: predictions, shape (T, M, 2), and owners, shape (M,); T = 0 without predictions
        """
        if len(self.prediction_owners):
            return self.obstacle_predictions, self.prediction_owners
        return self.obstacle_predictions, np.arange(self.obstacle_predictions.shape[1])

    def ego_circle_centers(self) -> np.ndarray:
        """Centres of the three ego circles (m), shape (3, 2)."""
        x, y, _, phi = self.ego_state
        heading = np.array([np.cos(phi), np.sin(phi)])
        return np.array([x, y]) + self.ego_circle_offsets[:, None] * heading

    def to_physical(self, action: np.ndarray) -> np.ndarray:
        """Map a normalised action in ``[-1, 1]^2`` to ``[a_lon, delta_f]``."""
        return to_physical(action, self.action_low, self.action_high)

    def to_normalized(self, physical: np.ndarray) -> np.ndarray:
        """Map ``[a_lon, delta_f]`` back to ``[-1, 1]^2`` (inverse of :meth:`to_physical`)."""
        return to_normalized(physical, self.action_low, self.action_high)
