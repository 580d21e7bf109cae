"""Uncertainty-embedded HOCBF safety filter (paper section III-B): TTCBF rows, QP back-ends, wrapper, callback."""

from sb3_usdc.safety.callbacks import SafetyFilterCallback, attach_model, find_safety_filter
from sb3_usdc.safety.cvxpy_backend import CvxpyQP
from sb3_usdc.safety.daqp_backend import DaqpQP
from sb3_usdc.safety.filter import FilterResult, SafetyFilter, critic_vote, uncertainty_margin
from sb3_usdc.safety.intervention import InterventionCost, intervention_cost
from sb3_usdc.safety.qp import ExactQP, ExactSoftQP
from sb3_usdc.safety.wrapper import HOCBFSafetyFilter, SafetyReport
from sb3_usdc.scene import Scene

__all__ = [
    "CvxpyQP",
    "DaqpQP",
    "ExactQP",
    "ExactSoftQP",
    "FilterResult",
    "HOCBFSafetyFilter",
    "InterventionCost",
    "SafetyFilter",
    "SafetyFilterCallback",
    "SafetyReport",
    "Scene",
    "attach_model",
    "critic_vote",
    "find_safety_filter",
    "intervention_cost",
    "uncertainty_margin",
]
