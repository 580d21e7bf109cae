"""Policies of DSAC: the SAC actor with a (twin, by default) quantile critic and no priors."""

from sb3_usdc.common.policies import (
    AttentionQuantileEnsemblePolicy,
    CnnQuantileEnsemblePolicy,
    MultiInputQuantileEnsemblePolicy,
    QuantileEnsemblePolicy,
)

DSACPolicy = QuantileEnsemblePolicy
MlpPolicy = QuantileEnsemblePolicy
CnnPolicy = CnnQuantileEnsemblePolicy
MultiInputPolicy = MultiInputQuantileEnsemblePolicy
AttentionPolicy = AttentionQuantileEnsemblePolicy
