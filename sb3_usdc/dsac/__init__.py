from sb3_usdc.dsac.dsac import DSAC
from sb3_usdc.dsac.policies import AttentionPolicy, CnnPolicy, DSACPolicy, MlpPolicy, MultiInputPolicy

__all__ = ["DSAC", "AttentionPolicy", "CnnPolicy", "DSACPolicy", "MlpPolicy", "MultiInputPolicy"]
