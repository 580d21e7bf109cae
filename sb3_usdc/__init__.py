"""sb3-usdc: uncertainty-aware safety-critical decision and control for Stable-Baselines3.

``import sb3_usdc`` registers the intersection environment with gymnasium and loads nothing heavier: the algorithms
(``sb3_usdc.DSAC``, ``sb3_usdc.USDC``, which load torch and SB3) are imported on first access, so that the
environment (``sb3_usdc.envs``, numpy and highway-env only) can be made in processes that never train.
"""

from typing import Any

from sb3_usdc.envs import ENV_ID, register_envs
from sb3_usdc.version import __version__

register_envs()

_ALGORITHMS = {"DSAC": "sb3_usdc.dsac", "USDC": "sb3_usdc.usdc"}


def __getattr__(name: str) -> Any:
    if name in _ALGORITHMS:
        import importlib

        return getattr(importlib.import_module(_ALGORITHMS[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted([*globals(), *_ALGORITHMS])


__all__ = ["DSAC", "ENV_ID", "USDC", "__version__", "register_envs"]
