"""``HOCBFSafetyFilter``: the uncertainty-embedded HOCBF safety filter and critic vote (paper III-B) as a gym wrapper."""

from __future__ import annotations

import time
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any, Protocol

import gymnasium as gym
import numpy as np
import torch as th

from sb3_usdc.common.uncertainty import UncertaintyEstimate
from sb3_usdc.safety.filter import SafetyFilter, critic_vote

MODES = ("usdc", "direct", "off")


class Estimator(Protocol):
    """What the wrapper needs from :class:`~sb3_usdc.common.uncertainty.UncertaintyEstimator`."""

    def evaluate(self, observation: Any, actions: np.ndarray) -> UncertaintyEstimate: ...


# ladder stages whose u_CBF satisfies every row with a margin (hard: W(sigma_JU), relaxed: W(0)): only there may the
# critics vote for u_RL
VOTING_STAGES = ("hard", "relaxed")

# Estimator for filters that were given none, set only by an explicit set_process_default_estimator() call (e.g.
# sb3_usdc.zoo.ZooUSDC.load for rl-zoo3's enjoy, or SafetyFilterCallback(process_default=True)); filters that use
# it warn once.
_PROCESS_DEFAULT: dict[str, Estimator | None] = {"estimator": None}


def set_process_default_estimator(estimator: Estimator | None) -> None:
    """
    Estimator used by every :class:`HOCBFSafetyFilter` of this process that has none of its own (None clears it).

    Opt-in and process-wide: prefer :func:`~sb3_usdc.safety.callbacks.attach_model` on the environment. A filter
    that falls back on this default warns once.
    """
    _PROCESS_DEFAULT["estimator"] = estimator


@contextmanager
def one_torch_thread() -> Iterator[None]:
    """
    Run torch on one intra-op thread inside the block, then restore the previous setting.

    The filter evaluates the critics on one observation and one action: a batch of 1, where extra threads only add
    synchronisation. On the shared 2-core machine one call took ~48 ms with 2 threads and ~1 ms with 1, in the
    training process (``DummyVecEnv``) as in every ``SubprocVecEnv`` worker (which would otherwise start with one
    thread per core each). Switching costs ~0.5 us and leaves the training updates on their own thread count.
    """
    previous = th.get_num_threads()
    if previous == 1:
        yield
        return
    th.set_num_threads(1)
    try:
        yield
    finally:
        th.set_num_threads(previous)


class HOCBFSafetyFilter(gym.ActionWrapper):
    """
    Filters the (normalised, ``[-1, 1]^2``) action ``u_RL`` through the TTCBF QP of E28 before the environment.

    Modes:

    * ``"usdc"``: the rows' margin is ``W(sigma_JU)`` with sigma_JU of ``u_RL`` (E29-E30); when the QP changes
      the action, the ensemble critics vote (E31): ``u_RL`` is executed iff the share of members with
      ``CVaR(s, u_RL) >= CVaR(s, u_CBF)`` is above ``p``, the percentile of sigma_JU in its running buffer, else
      ``u_CBF``. The vote is held only when the QP met its rows (ladder stages ``hard`` / ``relaxed``); at the
      ``soft`` and ``emergency`` stages the filtered action is executed. Needs an estimator (``estimator=`` or
      :meth:`set_safety_estimator`, which
      :class:`~sb3_usdc.safety.callbacks.SafetyFilterCallback` and
      :func:`~sb3_usdc.safety.callbacks.attach_model` call); a filter without one uses the process default where
      one was set explicitly (:func:`set_process_default_estimator`, with a warning, once per filter); stepping
      with neither raises ``RuntimeError``.
    * ``"direct"``: always ``u_CBF`` with the plain margin ``W(0) = Gamma * dt^3`` (the paper's Dir-CBF baseline).
    * ``"off"``: ``u_RL`` unchanged (the report is still written).

    Every step adds ``info["safety"]`` with ``executed_action`` (the normalised action sent to the environment:
    store it in the replay buffer), ``executed`` (``"rl"`` or ``"cbf"``), ``rl_action``, ``cbf_action``,
    ``intervened`` (``u_CBF != u_RL``), ``stage`` (ladder stage, see :mod:`sb3_usdc.safety.filter`, or ``"off"``),
    ``max_violation``, ``ttcbf_residual``, ``min_h``, ``n_rows``, ``solve_time`` (QP seconds), ``filter_time``
    (rows + QP + vote seconds), ``margin``, ``sigma_ju``, ``p`` and ``vote_share`` (NaN where not computed).

    The environment must offer ``env.unwrapped.scene()`` returning a :class:`~sb3_usdc.safety.scene.Scene`.
    The cvxpy problems are built lazily in the process that steps the environment and are never pickled.

    :param env: environment with a 2-D ``Box(-1, 1)`` action space
    :param mode: ``"usdc"``, ``"direct"`` or ``"off"``
    :param estimator: uncertainty estimator (``evaluate(observation, actions) -> UncertaintyEstimate``)
    :param filter_kwargs: keyword arguments of :class:`~sb3_usdc.safety.filter.SafetyFilter` (``n_obstacles``,
        ``n_boundary``, ``decay``, ``gamma``, ``margin_form``, ``margin_gain``, ``constant_velocity``,
        ``road_model``, ``backend``, ``n_linearizations``, ``soft_penalty``, ``max_lateral_acceleration``, ``soft_steering``,
        ``tol``); see ``docs/safety_filter.md``
    """

    def __init__(self, env: gym.Env, mode: str = "usdc", estimator: Estimator | None = None, **filter_kwargs: Any):
        super().__init__(env)
        if mode not in MODES:
            raise ValueError(f"Unknown safety-filter mode {mode!r}, expected one of {MODES}")
        space = env.action_space
        if not isinstance(space, gym.spaces.Box) or space.shape != (2,):
            raise ValueError(f"HOCBFSafetyFilter needs a Box action space of shape (2,) [a_lon, delta_f], got {space}")
        if not (np.allclose(space.low, -1.0) and np.allclose(space.high, 1.0)):
            raise ValueError(f"HOCBFSafetyFilter needs a normalised action space [-1, 1]^2, got {space.low}, {space.high}")
        if not callable(getattr(env.unwrapped, "scene", None)):
            raise ValueError("HOCBFSafetyFilter needs env.unwrapped.scene() returning a sb3_usdc.safety.scene.Scene")
        self.mode = mode
        self.estimator = estimator
        self.safety_filter = SafetyFilter(**filter_kwargs)
        self._last_obs: Any = None
        self._report: dict[str, Any] = {}
        self._warned_default = False

    def set_safety_estimator(self, estimator: Estimator | None) -> None:
        """Attach (or, with None, detach) the uncertainty estimator used in mode ``"usdc"``."""
        self.estimator = estimator

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(**kwargs)
        self._last_obs = obs
        return obs, info

    def step(self, action: np.ndarray) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(self.action(action))
        self._last_obs = obs
        info = dict(info)
        info["safety"] = self._report
        return obs, reward, terminated, truncated, info

    def action(self, action: np.ndarray) -> np.ndarray:
        """The executed normalised action for ``u_RL = action`` (also fills the step report)."""
        start = time.perf_counter()
        u_rl = np.clip(np.asarray(action, dtype=np.float64).reshape(2), -1.0, 1.0)
        nan = float("nan")
        report: dict[str, Any] = {
            "mode": self.mode,
            "rl_action": u_rl.astype(np.float32),
            "sigma_ju": nan,
            "p": nan,
            "vote_share": nan,
        }
        if self.mode == "off":
            report.update(
                stage="off", executed="rl", cbf_action=u_rl.astype(np.float32), intervened=False, max_violation=nan,
                ttcbf_residual=nan, min_h=nan, n_rows=0, solve_time=0.0, margin=nan,
            )  # fmt: skip
            return self._finish(report, u_rl, start)

        cvar_rl = None
        sigma_ju = 0.0
        if self.mode == "usdc":
            estimator = self._estimator()
            with one_torch_thread():
                estimate = estimator.evaluate(self._last_obs, u_rl[None].astype(np.float32))
            sigma_ju = float(estimate.sigma_ju[0])
            cvar_rl = np.asarray(estimate.cvar[0])
            report.update(sigma_ju=sigma_ju, p=float(estimate.ju_percentile[0]))

        scene = self.env.unwrapped.scene()
        result = self.safety_filter.solve(scene, scene.to_physical(u_rl), sigma_ju)
        u_cbf = np.clip(scene.to_normalized(result.action), -1.0, 1.0)
        intervened = result.stage != "none"
        report.update(
            stage=result.stage, cbf_action=u_cbf.astype(np.float32), intervened=intervened,
            max_violation=result.max_violation, ttcbf_residual=result.ttcbf_residual, min_h=result.min_h,
            n_rows=result.n_rows, solve_time=result.solve_time, margin=result.margin,
        )  # fmt: skip
        executed = u_cbf if intervened else u_rl
        # the vote (E31) chooses between u_RL and a u_CBF that satisfies the hard rows; when the QP had to leave them
        # (soft / emergency stages) the filtered action is executed: an infeasible QP never lets u_RL through
        if cvar_rl is not None and result.stage in VOTING_STAGES:
            with one_torch_thread():
                estimate_cbf = estimator.evaluate(self._last_obs, u_cbf[None].astype(np.float32))
            share, use_rl = critic_vote(cvar_rl, np.asarray(estimate_cbf.cvar[0]), report["p"])
            report["vote_share"] = share
            executed = u_rl if use_rl else u_cbf
        report["executed"] = "rl" if executed is u_rl else "cbf"
        return self._finish(report, executed, start)

    def _estimator(self) -> Estimator:
        """This filter's estimator, else the process default (with a warning, once), else ``RuntimeError``."""
        if self.estimator is not None:
            return self.estimator
        default = _PROCESS_DEFAULT["estimator"]
        if default is None:
            raise RuntimeError(
                "HOCBFSafetyFilter(mode='usdc') has no uncertainty estimator: train with SafetyFilterCallback, "
                "call sb3_usdc.safety.attach_model(env, model) or set_safety_estimator(...) first"
            )
        if not self._warned_default:
            warnings.warn(
                "HOCBFSafetyFilter(mode='usdc') has no estimator of its own and uses the process default "
                "(set_process_default_estimator, e.g. by sb3_usdc.zoo.ZooUSDC.load); attach one explicitly with "
                "sb3_usdc.safety.attach_model(env, model)",
                stacklevel=3,
            )
            self._warned_default = True
        return default

    def _finish(self, report: dict[str, Any], executed: np.ndarray, start: float) -> np.ndarray:
        out = executed.astype(self.action_space.dtype)
        report["executed_action"] = out.copy()
        report["filter_time"] = time.perf_counter() - start
        self._report = report
        return out
