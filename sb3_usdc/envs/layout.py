"""Layout of the flat intersection observation (paper IV-B-1).

The observation is one flat ``Box(float32)`` so that ``MlpPolicy`` works; the attention features
extractor reads the blocks back through :class:`ObservationLayout`. Blocks, in order:

* ``ego`` (10): ``[presence, x, y, v_x, v_y, phi, omega, d_veh, d_road, d_des]``
* ``vehicles`` (``n_vehicles`` x 6): ``[presence, dx, dy, dv_x, dv_y, phi]`` relative to the ego,
  absent slots are all zeros (presence 0)
* ``waypoints`` (``n_waypoints`` x 2): ``[dx, dy]`` of the next reference waypoints relative to the ego
* ``task`` (3): one-hot ``[left, straight, right]``
* ``control`` (2): the previous normalised action ``[a_lon, delta_f]``
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

EGO_FEATURES = ("presence", "x", "y", "vx", "vy", "heading", "yaw_rate", "d_veh", "d_road", "d_des")
VEHICLE_FEATURES = ("presence", "dx", "dy", "dvx", "dvy", "heading")
WAYPOINT_FEATURES = ("dx", "dy")
TASKS = ("left", "straight", "right")
"""The tasks (manoeuvres through the junction), in the order of the one-hot task block."""
CONTROL_FEATURES = ("a_lon", "delta_f")


@dataclass(frozen=True)
class ObservationLayout:
    """
    Sizes and slices of the flat observation vector.

    :param n_vehicles: number of surrounding-vehicle slots ``N_SV``
    :param n_waypoints: number of reference waypoints ``N_wp``
    """

    n_vehicles: int = 10
    n_waypoints: int = 10

    def __post_init__(self) -> None:
        if self.n_vehicles < 1 or self.n_waypoints < 1:
            raise ValueError(f"n_vehicles and n_waypoints must be >= 1, got {self.n_vehicles}, {self.n_waypoints}")

    @property
    def block_sizes(self) -> dict[str, int]:
        """Flat size of every block, in observation order."""
        return {
            "ego": len(EGO_FEATURES),
            "vehicles": self.n_vehicles * len(VEHICLE_FEATURES),
            "waypoints": self.n_waypoints * len(WAYPOINT_FEATURES),
            "task": len(TASKS),
            "control": len(CONTROL_FEATURES),
        }

    @property
    def slices(self) -> dict[str, slice]:
        """``slice`` of every block in the flat observation."""
        out, start = {}, 0
        for name, size in self.block_sizes.items():
            out[name] = slice(start, start + size)
            start += size
        return out

    @property
    def size(self) -> int:
        """Total length of the flat observation."""
        return sum(self.block_sizes.values())

    def split(self, obs):
        """
        Split a batch of flat observations (numpy array or torch tensor, shape (..., size)) into blocks.

        :return: dict with ``ego`` (..., 10), ``vehicles`` (..., n_vehicles, 6), ``waypoints`` (..., n_waypoints, 2),
            ``task`` (..., 3) and ``control`` (..., 2)
        """
        if obs.shape[-1] != self.size:
            raise ValueError(f"observation has {obs.shape[-1]} features, layout {self} expects {self.size}")
        s = self.slices
        lead = tuple(obs.shape[:-1])
        return {
            "ego": obs[..., s["ego"]],
            "vehicles": obs[..., s["vehicles"]].reshape(*lead, self.n_vehicles, len(VEHICLE_FEATURES)),
            "waypoints": obs[..., s["waypoints"]].reshape(*lead, self.n_waypoints, len(WAYPOINT_FEATURES)),
            "task": obs[..., s["task"]],
            "control": obs[..., s["control"]],
        }

    @classmethod
    def from_size(cls, size: int, n_waypoints: int = 10) -> ObservationLayout:
        """Infer ``n_vehicles`` from a flat observation size, given ``n_waypoints``."""
        rest = size - len(EGO_FEATURES) - n_waypoints * len(WAYPOINT_FEATURES) - len(TASKS) - len(CONTROL_FEATURES)
        if rest <= 0 or rest % len(VEHICLE_FEATURES):
            raise ValueError(
                f"an observation of size {size} does not fit the intersection layout with {n_waypoints} waypoints"
            )
        return cls(n_vehicles=rest // len(VEHICLE_FEATURES), n_waypoints=n_waypoints)


def flat_concat(blocks: dict[str, np.ndarray]) -> np.ndarray:
    """Concatenate blocks (as returned by :meth:`ObservationLayout.split`) back into one float32 vector."""
    return np.concatenate([np.ravel(blocks[name]) for name in ObservationLayout().block_sizes]).astype(np.float32)
