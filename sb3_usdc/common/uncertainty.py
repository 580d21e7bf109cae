"""Epistemic, aleatoric and joint uncertainty of an ensemble of quantile critics (paper E20-E22).

Pure functions work on per-member quantiles shaped ``(batch, n_critics, n_quantiles)`` (torch tensors, or numpy
arrays where noted);
:class:`UncertaintyTracker` keeps the running buffers of the last ``M`` values that E22 normalises with and
that the critic vote (E31) takes its percentile from; :class:`UncertaintyEstimator` is the small, picklable
object the safety filter calls (it is what :class:`~sb3_usdc.usdc.USDC` hands to every wrapped environment).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.preprocessing import is_image_space
from torch.optim.optimizer import register_optimizer_step_post_hook

from sb3_usdc.common.policies import QuantileEnsemblePolicy
from sb3_usdc.common.quantiles import cvar_weights

ArrayT = TypeVar("ArrayT", th.Tensor, np.ndarray)

# optimiser steps taken in this process (any optimiser): part of the key of UncertaintyEstimator's memo, because a
# fused optimiser (the policies' default Adam) updates the parameters without incrementing their version counters
_OPTIMIZER_STEPS = [0]


def _count_optimizer_step(optimizer: th.optim.Optimizer, args: Any, kwargs: Any) -> None:
    _OPTIMIZER_STEPS[0] += 1


register_optimizer_step_post_hook(_count_optimizer_step)


def epistemic_uncertainty(cvar: ArrayT) -> ArrayT:
    """
    sigma_EU (E20): standard deviation over ensemble members of each member's CVaR.

    :param cvar: per-member CVaR, shape (..., n_critics): a torch tensor or a numpy array
    :return: shape (...,), same type; the population standard deviation (0 when all members agree)
    """
    if isinstance(cvar, np.ndarray):
        return cvar.std(axis=-1)
    return cvar.var(dim=-1, unbiased=False).sqrt()


def aleatoric_uncertainty(quantiles: ArrayT) -> ArrayT:
    """
    sigma_AU (E21): mean over members of the standard deviation of each member's return distribution.

    :param quantiles: per-member quantiles at the fixed midpoints, shape (..., n_critics, n_quantiles)
        (equal probability mass ``1 / n_quantiles`` each): a torch tensor or a numpy array
    :return: shape (...,), same type
    """
    if isinstance(quantiles, np.ndarray):
        return quantiles.std(axis=-1).mean(axis=-1)
    return quantiles.var(dim=-1, unbiased=False).sqrt().mean(dim=-1)


def all_finite(observation: Any) -> bool:
    """
    Whether every entry of an observation (an array, or a dict or tuple of them) is finite: no NaN, no inf.

    Integer and boolean entries are always finite. The critics map a non-finite observation to non-finite quantiles,
    so sigma_JU (E22) and the percentile of E31 would be meaningless (NaN is at or below no buffer value: ``p = 0``).
    """
    if isinstance(observation, dict):
        return all(all_finite(value) for value in observation.values())
    if isinstance(observation, tuple):
        return all(all_finite(value) for value in observation)
    array = np.asarray(observation)
    return not np.issubdtype(array.dtype, np.inexact) or bool(np.isfinite(array).all())


def critic_actions(policy: QuantileEnsemblePolicy, actions: np.ndarray) -> np.ndarray:
    """
    Env-space actions as the critic takes them: float32, scaled to [-1, 1] by the policy.

    :param policy: the policy
    :param actions: env-space actions, shape (K, action_dim)
    :return: shape (K, action_dim)
    """
    return policy.scale_action(np.asarray(actions, dtype=np.float32).reshape(len(actions), -1))


def tanh_normalize(x: np.ndarray, mean: float, std: float) -> np.ndarray:
    """
    U(x) of E22, read as ``0.5 * (tanh((x - mean) / std) + 1)`` with the running mean and std of the signal.

    A buffer without spread (``std`` 0 or infinite, i.e. fewer than two values) gives 0.5.
    """
    x = np.asarray(x, dtype=np.float64)
    if not np.isfinite(std) or std <= 0.0:
        return np.full_like(x, 0.5)
    return 0.5 * (np.tanh((x - mean) / std) + 1.0)


def joint_uncertainty(
    sigma_au: np.ndarray, sigma_eu: np.ndarray, au_stats: tuple[float, float], eu_stats: tuple[float, float]
) -> np.ndarray:
    """
    sigma_JU (E22): ``softmax(U(sigma_AU), U(sigma_EU)) . [sigma_AU, sigma_EU]``.

    :param sigma_au: aleatoric uncertainty, shape (K,)
    :param sigma_eu: epistemic uncertainty, shape (K,)
    :param au_stats: running (mean, std) of sigma_AU
    :param eu_stats: running (mean, std) of sigma_EU
    :return: shape (K,)
    """
    u_au = tanh_normalize(sigma_au, *au_stats)
    u_eu = tanh_normalize(sigma_eu, *eu_stats)
    # softmax over the two scores, written for two inputs: w_au = 1 / (1 + exp(u_eu - u_au))
    w_au = 1.0 / (1.0 + np.exp(u_eu - u_au))
    return w_au * np.asarray(sigma_au, dtype=np.float64) + (1.0 - w_au) * np.asarray(sigma_eu, dtype=np.float64)


class RunningBuffer:
    """
    The last ``size`` values of a scalar signal (a ring buffer), with mean, std and percentile.

    :param size: capacity ``M``
    """

    # (count, stats()) of the last statistics computed: the values change only in add(), which increments count (a
    # class default, so buffers pickled before the cache existed load with an empty one)
    _stats_cache: tuple[int, tuple[float, float]] = (-1, (0.0, float("inf")))

    def __init__(self, size: int):
        if size < 1:
            raise ValueError(f"RunningBuffer size must be >= 1, got {size}")
        self.size = size
        self.values = np.zeros(size, dtype=np.float64)
        self.count = 0  # values ever added
        self.pos = 0

    def __len__(self) -> int:
        return min(self.count, self.size)

    @property
    def filled(self) -> np.ndarray:
        """The stored values (at most ``size``), oldest first."""
        if self.count < self.size:
            return self.values[: self.count]
        return np.roll(self.values, -self.pos)

    @property
    def _unordered(self) -> np.ndarray:
        """The stored values in storage order (statistics and percentiles do not need the time order)."""
        return self.values[: len(self)]

    def add(self, values: np.ndarray) -> None:
        """Append values (scalar or 1-D), overwriting the oldest once full."""
        for value in np.atleast_1d(np.asarray(values, dtype=np.float64)):
            self.values[self.pos] = value
            self.pos = (self.pos + 1) % self.size
            self.count += 1

    def stats(self) -> tuple[float, float]:
        """(mean, std) of the stored values; (0, inf) with fewer than two values. Kept until the next :meth:`add`."""
        if self._stats_cache[0] != self.count:
            data = self._unordered
            stats = (float(data.mean()), float(data.std())) if len(data) >= 2 else (0.0, float("inf"))
            self._stats_cache = (self.count, stats)
        return self._stats_cache[1]

    def percentile(self, x: np.ndarray) -> np.ndarray:
        """
        Fraction of stored values that are <= ``x``, in [0, 1] (the percentile ``p`` of E31).

        An empty buffer gives 0.5 (no evidence either way).
        """
        x = np.atleast_1d(np.asarray(x, dtype=np.float64))
        if len(self) == 0:
            return np.full(x.shape, 0.5)
        data = self._unordered
        return (data <= x[:, None]).sum(axis=1) / len(data)


class UncertaintyTracker:
    """
    Running buffers of sigma_EU, sigma_AU and sigma_JU over the last ``M`` collected steps (E22).

    :param buffer_size: ``M``
    """

    def __init__(self, buffer_size: int):
        self.eu = RunningBuffer(buffer_size)
        self.au = RunningBuffer(buffer_size)
        self.ju = RunningBuffer(buffer_size)

    def joint(self, sigma_au: np.ndarray, sigma_eu: np.ndarray) -> np.ndarray:
        """sigma_JU of new values, normalised with the current buffers (E22)."""
        return joint_uncertainty(sigma_au, sigma_eu, self.au.stats(), self.eu.stats())

    def update(self, sigma_au: np.ndarray, sigma_eu: np.ndarray) -> np.ndarray:
        """Compute sigma_JU with the current statistics, then add all three signals to their buffers."""
        sigma_ju = self.joint(sigma_au, sigma_eu)
        self.au.add(sigma_au)
        self.eu.add(sigma_eu)
        self.ju.add(sigma_ju)
        return sigma_ju


@dataclass
class UncertaintyEstimate:
    """
    What the ensemble critic says about K (observation, action) pairs. All arrays have leading size K.

    :param cvar: per-member CVaR_beta, shape (K, n_critics)
    :param sigma_eu: epistemic uncertainty (E20)
    :param sigma_au: aleatoric uncertainty (E21)
    :param sigma_ju: joint uncertainty (E22)
    :param ju_percentile: fraction of the running sigma_JU buffer that is <= sigma_ju, in [0, 1] (``p`` of E31)
    """

    cvar: np.ndarray
    sigma_eu: np.ndarray
    sigma_au: np.ndarray
    sigma_ju: np.ndarray
    ju_percentile: np.ndarray


class UncertaintyEstimator:
    """
    Evaluates the ensemble critic of a USDC policy on (observation, action) pairs.

    It holds the policy (for observation preprocessing, action scaling and the critic) and a tracker of the
    running uncertainty buffers. It is picklable (torch modules and numpy arrays only), so it can be sent to the
    workers of a ``SubprocVecEnv``; build it with :meth:`sb3_usdc.usdc.USDC.uncertainty_estimator`.

    The policy's device and the CVaR weights of its critic are looked up once, here (build a new estimator for a
    policy moved to another device). The critic runs in torch (its inference path,
    :meth:`~sb3_usdc.common.policies.QuantileEnsembleCritic.predict_quantiles`); everything after it in numpy
    (float64), from one device-to-host copy of the quantiles (small numpy operations cost less than small torch ones).

    :param policy: a :class:`~sb3_usdc.common.policies.QuantileEnsemblePolicy` (USDC's, or a copy of one)
    :param tracker: the running buffers
    :param cvar_beta: CVaR level beta
    """

    def __init__(self, policy: QuantileEnsemblePolicy, tracker: UncertaintyTracker, cvar_beta: float):
        self.policy = policy
        self.tracker = tracker
        self.cvar_beta = cvar_beta
        self.device = policy.device
        self.cvar_weights = cvar_weights(policy.critic.n_quantiles, cvar_beta).numpy().astype(np.float64)
        space = policy.observation_space
        self._box_shape = space.shape if isinstance(space, spaces.Box) and not is_image_space(space) else None
        self._forget()

    def _forget(self) -> None:
        """Empty the memo of :meth:`_member_statistics` (and look the critic's tensors up again)."""
        self._critic_tensors = [*self.policy.critic.parameters(), *self.policy.critic.buffers()]
        # (observation key, the critic's inputs for it, {scaled action bytes: (cvar, sigma_eu, sigma_au)})
        self._memo: tuple[tuple, tuple[th.Tensor, th.Tensor | None], dict[bytes, tuple[np.ndarray, ...]]] | None = None

    def __getstate__(self) -> dict[str, Any]:
        """Pickled without the memo (the unpickled copy's tensors are new objects, with their own version counters)."""
        return {key: value for key, value in self.__dict__.items() if key not in ("_critic_tensors", "_memo")}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._forget()

    def _obs_tensor(self, observations: Any) -> th.Tensor | dict[str, th.Tensor]:
        """
        A batch of observations as the critic takes it: a batch of plain Box observations goes to the device as it
        is (as ``policy.obs_to_tensor`` does, less its lookup of the device); anything else through
        ``policy.obs_to_tensor``.
        """
        if self._box_shape is not None and isinstance(observations, np.ndarray) and observations.shape[1:] == self._box_shape:
            return th.as_tensor(observations, device=self.device)
        return self.policy.obs_to_tensor(observations)[0]

    def _critic_inputs(self, observations: Any, actions: np.ndarray) -> tuple[th.Tensor | dict[str, th.Tensor], np.ndarray]:
        """
        The observations as the critic takes them and the scaled actions (numpy), after the checks of :meth:`quantiles`.
        """
        actions = np.asarray(actions)
        shape = self.policy.action_space.shape
        if actions.ndim != 1 + len(shape) or actions.shape[1:] != shape:
            raise ValueError(f"actions must have shape (K, *{shape}), one action per observation, got {actions.shape}")
        if not all_finite(actions):
            raise ValueError(f"actions must be finite (no NaN or inf), got {actions}")
        if not all_finite(observations):
            raise ValueError("observations must be finite (no NaN or inf): the critics would give NaN quantiles")
        obs_tensor = self._obs_tensor(observations)
        batch = {len(value) for value in (obs_tensor.values() if isinstance(obs_tensor, dict) else [obs_tensor])}
        if batch != {len(actions)}:
            raise ValueError(f"{len(actions)} actions need a batch of {len(actions)} observations, got {sorted(batch)}")
        return obs_tensor, critic_actions(self.policy, actions)

    def _scaled_tensor(self, scaled: np.ndarray) -> th.Tensor:
        return th.as_tensor(scaled, device=self.device, dtype=th.float32)

    def quantiles(self, observations: Any, actions: np.ndarray) -> th.Tensor:
        """
        Per-member quantiles for a batch of observations and env-space actions (an inference tensor: no autograd).

        :param observations: a batch of observations (as a VecEnv returns them)
        :param actions: env-space actions, shape (K, action_dim)
        :return: shape (K, n_critics, n_quantiles)
        :raises ValueError: for actions not shaped (K, action_dim), a batch of observations that is not K long, or a
            NaN / inf in either (the critics would answer NaN, and sigma_JU with them)
        """
        obs_tensor, scaled = self._critic_inputs(observations, actions)
        return self.policy.critic.predict_quantiles(obs_tensor, self._scaled_tensor(scaled))

    def _statistics(self, quantiles: th.Tensor) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per-member CVaR (E15, with the weights of ``__init__``), sigma_EU and sigma_AU of quantiles (K, N, N_q)."""
        quantiles = quantiles.cpu().numpy().astype(np.float64)
        cvar = quantiles @ self.cvar_weights
        return cvar, epistemic_uncertainty(cvar), aleatoric_uncertainty(quantiles)

    def _member_statistics(self, observations: Any, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """
        :meth:`_statistics` of the critic's quantiles of K (observation, action) pairs.

        One plain Box observation (K = 1, the filter's and ``USDC._store_transition``'s calls) is memoised while the
        critic's parameters and buffers are unchanged: while no optimiser of this process has taken a step and the
        version counters of the critic's tensors (which in-place updates such as ``load_state_dict`` increment) are
        the same. Memoised are its features, so that the vote's ``u_CBF`` runs only the ensemble heads after
        ``u_RL``, and each action's statistics, so that the executed action, which the filter evaluated already, is
        not evaluated again by ``_store_transition``. The same operations on the same inputs: the same numbers. (An
        edit through ``tensor.data`` bypasses the version counters: build a new estimator after one.)
        """
        obs_tensor, scaled = self._critic_inputs(observations, actions)
        critic = self.policy.critic
        if len(scaled) != 1 or not isinstance(obs_tensor, th.Tensor) or self._box_shape is None:
            return self._statistics(critic.predict_quantiles(obs_tensor, self._scaled_tensor(scaled)))
        observations = np.asarray(observations)
        key = (
            critic.training,
            _OPTIMIZER_STEPS[0],
            tuple(tensor._version for tensor in self._critic_tensors),
            observations.dtype.str,
            observations.tobytes(),
        )
        if self._memo is None or self._memo[0] != key:
            self._memo = (key, critic.predict_features(obs_tensor), {})
        _, features, rows = self._memo
        action_key = scaled.tobytes()
        if action_key not in rows:
            rows[action_key] = self._statistics(critic.predict_quantiles(None, self._scaled_tensor(scaled), features))
        return rows[action_key]

    def evaluate_batch(self, observations: Any, actions: np.ndarray) -> UncertaintyEstimate:
        """Uncertainty of K (observation, action) pairs given as a batch of K observations and K actions."""
        cvar, sigma_eu, sigma_au = self._member_statistics(observations, actions)
        sigma_ju = self.tracker.joint(sigma_au, sigma_eu)
        return UncertaintyEstimate(
            cvar=cvar.copy(),
            sigma_eu=sigma_eu.copy(),
            sigma_au=sigma_au.copy(),
            sigma_ju=sigma_ju,
            ju_percentile=self.tracker.ju.percentile(sigma_ju),
        )

    def evaluate(self, observation: Any, actions: np.ndarray) -> UncertaintyEstimate:
        """
        Uncertainty of K candidate actions in one (unbatched) observation, e.g. ``[u_RL, u_CBF]``.

        :param observation: one observation as the (non-vectorised) environment returns it
        :param actions: env-space actions, shape (K, action_dim)
        """
        actions = np.asarray(actions, dtype=np.float32)
        actions = actions.reshape(-1, actions.shape[-1])
        n = len(actions)
        if isinstance(observation, dict):
            batch = {key: np.repeat(np.asarray(value)[None], n, axis=0) for key, value in observation.items()}
        else:
            batch = np.repeat(np.asarray(observation)[None], n, axis=0)
        return self.evaluate_batch(batch, actions)
