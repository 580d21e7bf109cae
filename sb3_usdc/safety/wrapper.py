"""``HOCBFSafetyFilter``: the uncertainty-embedded HOCBF safety filter and critic vote (paper III-B) as a gym wrapper."""

from __future__ import annotations

import time
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from typing import Any, Protocol, TypeVar

import gymnasium as gym
import numpy as np
import torch as th

from sb3_usdc.common.uncertainty import UncertaintyEstimate, all_finite
from sb3_usdc.safety.filter import SafetyFilter, critic_vote

MARGIN_SIGNALS = ("percentile", "sigma_ju")
"""What the margin ``W`` of mode ``"usdc"`` grows with (:class:`HOCBFSafetyFilter`)."""
MODES = ("usdc", "direct", "off")


class Estimator(Protocol):
    """What the wrapper needs from :class:`~sb3_usdc.common.uncertainty.UncertaintyEstimator`."""

    def evaluate(self, observation: Any, actions: np.ndarray) -> UncertaintyEstimate: ...


# ladder stages whose u_CBF satisfies every row with a margin (hard: W(sigma_JU), relaxed: W(0)): only there may the
# critics vote for u_RL
VOTING_STAGES = ("hard", "relaxed")

# labels of info["safety"]["executed"]: whose action was executed, and "-unsafe" where it breaks a row of the filter
EXECUTED = ("rl", "cbf", "rl-unsafe", "cbf-unsafe")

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


@dataclass
class SafetyReport:
    """
    One filter step, as ``info["safety"]`` (``dataclasses.asdict``): see ``docs/safety_filter.md``.

    :param mode: the wrapper's mode
    :param stage: ladder stage (:data:`~sb3_usdc.safety.ladder.STAGES`), or ``"off"``
    :param executed: one of :data:`EXECUTED`: ``"rl"`` (``u_RL``, which meets every row; in mode ``"off"``
        unchecked), ``"cbf"`` (``u_CBF``, which differs from ``u_RL`` and meets every row of its stage on the exact
        condition), ``"rl-unsafe"`` (``u_RL`` although it breaks a row: chosen by the vote, or the soft/emergency
        stage could not do better), ``"cbf-unsafe"`` (``u_CBF`` that still breaks a row: soft/emergency stages)
    :param executed_action: the normalised action sent to the environment (store it in the replay buffer)
    :param rl_action: ``u_RL``, normalised and clipped to [-1, 1]
    :param cbf_action: ``u_CBF``, normalised (``u_RL`` itself where the filter did not change it)
    :param intervened: the filter changed the action (``u_CBF != u_RL``)
    :param max_violation: largest normalised linear-row violation of ``u_CBF`` for its stage's margin
    :param ttcbf_residual: ``min_i g_i(u_CBF) - W`` on the exact (nonlinear) TTCBF condition (m^2, negative: violated)
    :param linearizations: linearisations of the rows used by the stage (0: none needed)
    :param min_h: smallest ``h`` over the rows now
    :param n_rows: rows used
    :param solve_time: seconds in QP back-ends
    :param filter_time: seconds for the whole filter step (rows + QP + vote)
    :param margin: ``W(sigma_JU)``
    :param sigma_ju: joint uncertainty of ``u_RL`` (mode ``"usdc"``; NaN otherwise)
    :param p: its percentile in the running buffer (mode ``"usdc"``; NaN otherwise)
    :param vote_share: share of critics for ``u_RL`` (E31; NaN where no vote was held)
    """

    mode: str
    stage: str
    executed: str
    executed_action: np.ndarray
    rl_action: np.ndarray
    cbf_action: np.ndarray
    intervened: bool
    max_violation: float
    ttcbf_residual: float
    linearizations: int
    min_h: float
    n_rows: int
    solve_time: float
    filter_time: float
    margin: float
    sigma_ju: float
    p: float
    vote_share: float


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

    * ``"usdc"``: the rows' margin is ``W`` of the uncertainty of ``u_RL`` (E29-E30): of ``p``, the percentile of its
      sigma_JU in the running buffer (``margin_signal="percentile"``, the default: in [0, 1] whatever the reward
      scale), or of sigma_JU itself (``"sigma_ju"``, in the critic's return units); when the QP changes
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

    Every step adds ``info["safety"]``, a :class:`SafetyReport` as a dict (the record itself is
    :attr:`last_report`): ``executed_action`` (the normalised action sent to the environment: store it in the
    replay buffer), ``executed`` (:data:`EXECUTED`), ``rl_action``, ``cbf_action``, ``intervened``, ``stage``,
    ``max_violation``, ``ttcbf_residual``, ``linearizations``, ``min_h``, ``n_rows``, ``solve_time``, ``filter_time``,
    ``margin``, ``sigma_ju``, ``p`` and ``vote_share``. A non-finite action or observation raises ``ValueError`` in
    every mode, and so does a non-finite sigma_JU, percentile or CVaR of ``u_RL`` in mode ``"usdc"`` (a sensor fault or
    diverged critics must stop the filter, not shrink its margin: ``docs/safety_filter.md``, "Reliability").

    The environment must offer ``env.unwrapped.scene()`` returning a :class:`~sb3_usdc.scene.Scene`.
    The cvxpy problems are built lazily in the process that steps the environment and are never pickled; nor is the
    estimator (:meth:`__getstate__`): with both back-ends a filtered environment pickles (checkpoints store it), and
    after unpickling mode ``"usdc"`` needs ``SafetyFilterCallback`` or :func:`~sb3_usdc.safety.callbacks.attach_model`
    again.

    :param env: environment with a 2-D ``Box(-1, 1)`` action space
    :param mode: ``"usdc"``, ``"direct"`` or ``"off"``
    :param estimator: uncertainty estimator (``evaluate(observation, actions) -> UncertaintyEstimate``)
    :param margin_signal: what ``W`` grows with in mode ``"usdc"``: ``"percentile"`` (``p`` of sigma_JU, ours: with
        ``margin_gain`` 1 the margin goes from ``W(0)`` to ``2 W(0)``) or ``"sigma_ju"`` (sigma_JU in return units,
        the paper's wording; with the calibrated reward sigma_JU is 5-30, which makes ``W`` 5-30 times ``W(0)`` and the
        hard QP infeasible at most steps: ``docs/safety_filter.md``, "Margin W")
    :param vote: hold the critic vote (E31) in mode ``"usdc"`` (default, the paper's USDC); False executes ``u_CBF``
        wherever the filter corrected ``u_RL``, keeping the uncertainty margin ``W``: for critics that learnt the
        value of *asking* for an action behind the filter (``USDC(store_executed_action=False)``, e.g. with
        :class:`~sb3_usdc.safety.InterventionCost`), whose ``CVaR(s, u_RL)`` is not the value of executing ``u_RL``
        unfiltered (``docs/safety_filter.md``, "Intervention cost")
    :param filter_kwargs: keyword arguments of :class:`~sb3_usdc.safety.filter.SafetyFilter` (every one of its
        parameters, e.g. ``constraints``, ``path_rows``, ``backend``, ``margin_gain``); see ``docs/safety_filter.md``
    """

    def __init__(
        self,
        env: gym.Env,
        mode: str = "usdc",
        estimator: Estimator | None = None,
        margin_signal: str = "percentile",
        vote: bool = True,
        **filter_kwargs: Any,
    ):
        super().__init__(env)
        if mode not in MODES:
            raise ValueError(f"Unknown safety-filter mode {mode!r}, expected one of {MODES}")
        if margin_signal not in MARGIN_SIGNALS:
            raise ValueError(f"Unknown margin_signal {margin_signal!r}, expected one of {MARGIN_SIGNALS}")
        space = env.action_space
        if not isinstance(space, gym.spaces.Box) or space.shape != (2,):
            raise ValueError(f"HOCBFSafetyFilter needs a Box action space of shape (2,) [a_lon, delta_f], got {space}")
        if not (np.allclose(space.low, -1.0) and np.allclose(space.high, 1.0)):
            raise ValueError(f"HOCBFSafetyFilter needs a normalised action space [-1, 1]^2, got {space.low}, {space.high}")
        if not callable(getattr(env.unwrapped, "scene", None)):
            raise ValueError("HOCBFSafetyFilter needs env.unwrapped.scene() returning a sb3_usdc.scene.Scene")
        self.mode = mode
        self.estimator = estimator
        self.margin_signal = margin_signal
        if not isinstance(vote, (bool, np.bool_)):
            raise ValueError(f"vote must be True or False, got {vote!r}")
        self.vote = bool(vote)
        self.safety_filter = SafetyFilter(**filter_kwargs)
        self._last_obs: Any = None
        self.last_report: SafetyReport | None = None
        self._warned_default = False

    def set_safety_estimator(self, estimator: Estimator | None) -> None:
        """Attach (or, with None, detach) the uncertainty estimator used in mode ``"usdc"``."""
        self.estimator = estimator

    def __getstate__(self) -> dict[str, Any]:
        """
        Pickled without its estimator (and, through :class:`~sb3_usdc.safety.cvxpy_backend.CvxpyQP`, without built
        cvxpy problems): a pickled estimator would be a frozen copy of the model's critics and running buffers, which
        the unpickled filter (a checkpoint's environment, a copy sent to another process) would go on using, stale,
        without a word. Unpickled, a filter in mode ``"usdc"`` needs an estimator again (``learn()`` says so).
        """
        return {**self.__dict__, "estimator": None, "_warned_default": False}

    def needs_estimator(self) -> bool:
        """Whether stepping would raise for want of an estimator: mode ``"usdc"``, none of its own, no process default."""
        return self.mode == "usdc" and self.estimator is None and _PROCESS_DEFAULT["estimator"] is None

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(**kwargs)
        self._last_obs = obs
        return obs, info

    def step(self, action: np.ndarray) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(self.action(action))
        self._last_obs = obs
        info = dict(info)
        info["safety"] = asdict(self.last_report)
        return obs, reward, terminated, truncated, info

    def action(self, action: np.ndarray) -> np.ndarray:
        """
        The executed normalised action for ``u_RL = action`` (also fills :attr:`last_report`).

        :raises ValueError: for an action that is not two numbers or not finite, or a non-finite observation (in
            every mode), and in mode ``"usdc"`` where the critics' uncertainty of ``u_RL`` is not finite
        :raises RuntimeError: before the first ``reset()``
        """
        start = time.perf_counter()
        raw = np.asarray(action, dtype=np.float64)
        if raw.size != 2:
            raise ValueError(
                f"HOCBFSafetyFilter needs an action of shape (2,), [a_lon, delta_f] normalised to [-1, 1], got shape "
                f"{raw.shape}"
            )
        raw = raw.reshape(2)
        if not np.all(np.isfinite(raw)):
            raise ValueError(
                f"HOCBFSafetyFilter got a non-finite action {raw}: the policy's output is NaN or inf (diverged "
                "training?); the filter needs a finite u_RL"
            )
        if self._last_obs is None:
            raise RuntimeError("HOCBFSafetyFilter stepped before reset(): call env.reset() first")
        if not all_finite(self._last_obs):
            # a sensor fault must not loosen the filter: the critics would give a NaN sigma_JU, whose percentile p is
            # 0 (at or below no buffer value) and whose margin W is then the smallest, W(0)
            raise ValueError(
                "HOCBFSafetyFilter got a non-finite observation (NaN or inf: a sensor fault?): u_RL was computed "
                "from it, and its uncertainty (the margin W of mode 'usdc') cannot be; fix the observation"
            )
        u_rl = np.clip(raw, -1.0, 1.0)
        nan = float("nan")
        if self.mode == "off":
            return self._finish(
                start, u_rl, mode=self.mode, stage="off", executed="rl", rl_action=u_rl, cbf_action=u_rl,
                intervened=False, max_violation=nan, ttcbf_residual=nan, linearizations=0, min_h=nan, n_rows=0,
                solve_time=0.0, margin=nan, sigma_ju=nan, p=nan, vote_share=nan,
            )  # fmt: skip

        cvar_rl = None
        sigma_ju, percentile = 0.0, nan
        if self.mode == "usdc":
            estimator = self._estimator()
            with one_torch_thread():
                estimate = estimator.evaluate(self._last_obs, u_rl[None].astype(np.float32))
            sigma_ju, percentile = float(estimate.sigma_ju[0]), float(estimate.ju_percentile[0])
            cvar_rl = np.asarray(estimate.cvar[0])
            if not (np.isfinite(sigma_ju) and np.isfinite(percentile) and np.all(np.isfinite(cvar_rl))):
                raise ValueError(
                    f"HOCBFSafetyFilter(mode='usdc'): the critics' uncertainty of u_RL is not finite (sigma_JU "
                    f"{sigma_ju}, p {percentile}, CVaR {cvar_rl}): diverged critics? The margin W and the vote "
                    "(E31) need finite values"
                )

        scene = self.env.unwrapped.scene()
        uncertainty = percentile if self.margin_signal == "percentile" and cvar_rl is not None else sigma_ju
        result = self.safety_filter.solve(scene, scene.to_physical(u_rl), uncertainty)
        u_cbf = np.clip(scene.to_normalized(result.action), -1.0, 1.0) if result.intervened else u_rl
        owner = "cbf" if result.intervened else "rl"  # without an intervention u_cbf is u_RL itself
        executed, label = u_cbf, owner if result.meets_rows else f"{owner}-unsafe"
        vote_share = nan
        # the vote (E31) chooses between u_RL and a u_CBF that satisfies the hard rows; when the QP had to leave them
        # (soft / emergency stages) the filtered action is executed: an infeasible QP never lets u_RL through
        if cvar_rl is not None and self.vote and result.intervened and result.stage in VOTING_STAGES:
            with one_torch_thread():
                estimate_cbf = estimator.evaluate(self._last_obs, u_cbf[None].astype(np.float32))
            vote_share, use_rl = critic_vote(cvar_rl, np.asarray(estimate_cbf.cvar[0]), percentile)
            if use_rl:  # u_RL broke the stage's rows (else no intervention): executed on the critics' word
                executed, label = u_rl, "rl-unsafe"
        return self._finish(
            start, executed, mode=self.mode, stage=result.stage, executed=label, rl_action=u_rl, cbf_action=u_cbf,
            intervened=result.intervened, max_violation=result.max_violation, ttcbf_residual=result.ttcbf_residual,
            linearizations=result.linearizations, min_h=result.min_h, n_rows=result.n_rows,
            solve_time=result.solve_time, margin=result.margin, sigma_ju=sigma_ju if cvar_rl is not None else nan,
            p=percentile, vote_share=vote_share,
        )  # fmt: skip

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

    def _finish(self, start: float, action: np.ndarray, **report: Any) -> np.ndarray:
        out = action.astype(self.action_space.dtype)
        for key in ("rl_action", "cbf_action"):
            report[key] = report[key].astype(np.float32)
        self.last_report = SafetyReport(executed_action=out.copy(), filter_time=time.perf_counter() - start, **report)
        return out


WrapperT = TypeVar("WrapperT", bound=gym.Wrapper)


def find_wrapper(env: gym.Env, wrapper_class: type[WrapperT]) -> WrapperT | None:
    """The first ``wrapper_class`` in the wrapper chain of ``env`` (outermost first), or None."""
    while isinstance(env, gym.Wrapper):
        if isinstance(env, wrapper_class):
            return env
        env = env.env
    return None


def find_safety_filter(env: gym.Env) -> HOCBFSafetyFilter | None:
    """The first :class:`HOCBFSafetyFilter` in the wrapper chain of ``env`` (outermost first), or None."""
    return find_wrapper(env, HOCBFSafetyFilter)
