"""Policies of USDC: the SAC actor with an ensemble of quantile critics with fixed priors (E16)."""

from sb3_usdc.common.policies import (
    AttentionQuantileEnsemblePolicy,
    CnnQuantileEnsemblePolicy,
    MultiInputQuantileEnsemblePolicy,
    QuantileEnsemblePolicy,
)

USDCPolicy = QuantileEnsemblePolicy
MlpPolicy = QuantileEnsemblePolicy
CnnPolicy = CnnQuantileEnsemblePolicy
MultiInputPolicy = MultiInputQuantileEnsemblePolicy
AttentionPolicy = AttentionQuantileEnsemblePolicy
