"""Environments of sb3-usdc: the unsignalized four-lane intersection of the paper (section IV).

``import sb3_usdc`` registers ``sb3_usdc/Intersection-v0`` with gymnasium; highway-env itself is imported only when
the environment is made (or :class:`UnsignalizedIntersectionEnv` is accessed).
"""

from typing import Any

from gymnasium.envs.registration import register, registry

from sb3_usdc.envs.layout import TASKS, ObservationLayout

ENV_ID = "sb3_usdc/Intersection-v0"


def register_envs() -> None:
    """Register ``sb3_usdc/Intersection-v0`` with gymnasium (idempotent)."""
    if ENV_ID not in registry:
        register(id=ENV_ID, entry_point="sb3_usdc.envs.intersection:UnsignalizedIntersectionEnv")


def __getattr__(name: str) -> Any:
    if name == "UnsignalizedIntersectionEnv":
        from sb3_usdc.envs.intersection import UnsignalizedIntersectionEnv

        return UnsignalizedIntersectionEnv
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = ["ENV_ID", "TASKS", "ObservationLayout", "UnsignalizedIntersectionEnv", "register_envs"]
