"""
Deprecated location of the scripted drivers: they are drivers of the intersection and live in
:mod:`sb3_usdc.envs.drivers`. This module re-exports their public names for code written against 0.x releases and
warns once on import; import from ``sb3_usdc.envs.drivers`` instead.
"""

import warnings

from sb3_usdc.envs.drivers import DRIVERS, LaneFollower, RuleBasedExpert, ScriptedDriver

warnings.warn(
    "sb3_usdc.experts is deprecated: import the scripted drivers from sb3_usdc.envs.drivers",
    DeprecationWarning,
    stacklevel=2,
)

__all__ = ["DRIVERS", "LaneFollower", "RuleBasedExpert", "ScriptedDriver"]
