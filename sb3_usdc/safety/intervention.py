"""``InterventionCost``: a reward cost for the safety filter's corrections of the policy's action (ours, not the paper's)."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from sb3_usdc.safety.wrapper import find_safety_filter


def intervention_cost(rl_action: np.ndarray, executed_action: np.ndarray, weight: float) -> float:
    """
    ``weight * ||u_executed - u_RL||^2`` on the normalised actions (both in ``[-1, 1]^2``): 0 where the filter let
    ``u_RL`` through, up to ``8 * weight`` where it turned full throttle and full steering into their opposites.

    :param rl_action: the policy's action ``u_RL`` (normalised)
    :param executed_action: the action the filter executed (normalised)
    :param weight: the cost per squared unit of correction
    :return: the cost (>= 0), subtracted from the reward by :class:`InterventionCost`
    """
    correction = np.asarray(executed_action, dtype=np.float64) - np.asarray(rl_action, dtype=np.float64)
    return weight * float(correction @ correction)


class InterventionCost(gym.Wrapper):
    """
    Subtracts :func:`intervention_cost` of each step's filter correction from the reward, so that a policy trained
    behind the filter learns what the filter corrects instead of leaning on it (ours: the paper's reward has no such
    term; ``docs/safety_filter.md``, "Intervention cost").

    Wrap it around a :class:`~sb3_usdc.safety.HOCBFSafetyFilter` (outside it: it reads ``info["safety"]``) and
    train a model that stores the **policy's** action in its replay buffer (``USDC(store_executed_action=False)``;
    SAC / DSAC do): the cost is a consequence of asking for ``u_RL``, so it must be learnt as the value of ``u_RL``.
    With the executed action stored the cost would be credited to an action that did not cause it; ``learn()`` of
    DSAC / USDC refuses that combination (:func:`~sb3_usdc.safety.callbacks.check_filter_estimators`). The monitor
    inside the filter (rl-zoo3's, ``make_vec_env``'s) records the environment's return without the cost;
    ``info["intervention_cost"]`` holds each step's.

    :param env: an environment wrapped in :class:`~sb3_usdc.safety.HOCBFSafetyFilter`
    :param weight: cost per squared unit of correction of the normalised action (>= 0; 0 leaves the reward as it is)
    """

    def __init__(self, env: gym.Env, weight: float = 0.5):
        super().__init__(env)
        if not (np.isfinite(weight) and weight >= 0.0):
            raise ValueError(f"InterventionCost needs a finite weight >= 0, got {weight}")
        if find_safety_filter(env) is None:
            raise ValueError(
                "InterventionCost must wrap an environment wrapped in HOCBFSafetyFilter (it reads info['safety']); "
                "put it after the filter in the wrapper list"
            )
        self.weight = float(weight)

    def step(self, action: np.ndarray) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        safety = info["safety"]
        cost = intervention_cost(safety["rl_action"], safety["executed_action"], self.weight)
        info["intervention_cost"] = cost
        return obs, float(reward) - cost, terminated, truncated, info
