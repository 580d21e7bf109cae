"""The ego's action type: the normalised ``[a_lon, delta_f]`` of paper section IV-B-2, mapped to physical units."""

from __future__ import annotations

import numpy as np
from gymnasium import spaces
from highway_env.envs.common.abstract import AbstractEnv
from highway_env.envs.common.action import Action, ActionType
from highway_env.vehicle.kinematics import Vehicle

from sb3_usdc.envs.vehicles import EGO_DYNAMICS
from sb3_usdc.geometry import to_physical


class IntersectionAction(ActionType):
    """
    Normalised continuous action ``[a_lon, delta_f]`` in ``[-1, 1]^2`` of the ego.

    Clipped to the box, then mapped linearly to the physical ranges ``acceleration_range`` (m/s^2) and
    ``steering_range`` (rad) of the environment (its ``action_low`` and ``action_high``).

    :param env: the intersection environment
    """

    def __init__(self, env: AbstractEnv, **kwargs) -> None:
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
        physical = to_physical(self.last_action, self.env.action_low, self.env.action_high)
        self.controlled_vehicle.act({"acceleration": float(physical[0]), "steering": float(physical[1])})
