"""sb3-usdc: uncertainty-aware safety-critical decision and control for Stable-Baselines3."""

from sb3_usdc.dsac import DSAC
from sb3_usdc.envs import ENV_ID, register_envs
from sb3_usdc.usdc import USDC
from sb3_usdc.version import __version__

register_envs()

__all__ = ["DSAC", "ENV_ID", "USDC", "__version__", "register_envs"]
