from sb3_usdc.dsac.dsac import DSAC
from sb3_usdc.dsac.policies import AttentionPolicy, DSACPolicy, MlpPolicy, MultiInputPolicy

__all__ = ["DSAC", "AttentionPolicy", "DSACPolicy", "MlpPolicy", "MultiInputPolicy"]
