from sb3_usdc.usdc.policies import AttentionPolicy, CnnPolicy, MlpPolicy, MultiInputPolicy, USDCPolicy
from sb3_usdc.usdc.usdc import USDC

__all__ = ["USDC", "AttentionPolicy", "CnnPolicy", "MlpPolicy", "MultiInputPolicy", "USDCPolicy"]
