"""sb3-usdc: uncertainty-aware safety-critical decision and control for Stable-Baselines3."""

from sb3_usdc.version import __version__

__all__ = ["__version__"]
