"""Hand the model's uncertainty estimator to every :class:`HOCBFSafetyFilter` of a (vectorised) environment."""

from __future__ import annotations

from typing import Any, TypeVar

import gymnasium as gym
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, EvalCallback, EventCallback
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv, VecEnvWrapper

from sb3_usdc.safety.intervention import InterventionCost
from sb3_usdc.safety.wrapper import HOCBFSafetyFilter, find_safety_filter, find_wrapper, set_process_default_estimator

CallbackT = TypeVar("CallbackT", bound=BaseCallback)


def _innermost_vec_env(env: VecEnv) -> VecEnv:
    while isinstance(env, VecEnvWrapper):
        env = env.venv
    return env


def _in_this_process(env: gym.Env | VecEnv) -> bool:
    """Whether the filters of ``env`` run in this process (single env, ``DummyVecEnv``): they share the live estimator."""
    return not isinstance(env, VecEnv) or isinstance(_innermost_vec_env(env), DummyVecEnv)


def _holds(env: gym.Env | VecEnv, wrapper_class: type[gym.Wrapper]) -> bool:
    """Whether ``env`` (or an environment of the ``VecEnv``) is wrapped in ``wrapper_class``."""
    if isinstance(env, VecEnv):
        return any(env.env_is_wrapped(wrapper_class))
    return find_wrapper(env, wrapper_class) is not None


def find_callbacks(callback: BaseCallback | list | None, kind: type[CallbackT]) -> list[CallbackT]:
    """
    Every callback of class ``kind`` in ``callback`` (as ``learn()`` takes it: a callback, a list of them or None),
    looked for through lists, ``CallbackList`` and the child callbacks of ``EventCallback``.
    """
    found, stack = [], [callback]
    while stack:
        current = stack.pop()
        if isinstance(current, list):
            stack.extend(current)
        if isinstance(current, CallbackList):
            stack.extend(current.callbacks)
        if isinstance(current, EventCallback):
            stack.append(current.callback)
        if isinstance(current, kind):
            found.append(current)
    return found


def evaluation_envs(callback: BaseCallback | list | None) -> list[gym.Env | VecEnv]:
    """
    The evaluation environments of every ``EvalCallback`` in ``callback`` (:func:`find_callbacks`), e.g. the one
    rl-zoo3's ``train`` adds.
    """
    return [found.eval_env for found in find_callbacks(callback, EvalCallback)]


def filters_without_estimator(env: gym.Env | VecEnv) -> int:
    """
    Number of :class:`HOCBFSafetyFilter` in ``env`` that would raise ``RuntimeError`` at their first step: mode
    ``"usdc"`` with no estimator of their own and no process default in the process that steps them
    (:meth:`HOCBFSafetyFilter.needs_estimator`, asked in ``SubprocVecEnv`` workers through ``env_method``).
    """
    if isinstance(env, VecEnv):
        indices = [i for i, wrapped in enumerate(env.env_is_wrapped(HOCBFSafetyFilter)) if wrapped]
        return sum(env.env_method("needs_estimator", indices=indices)) if indices else 0
    wrapper = find_safety_filter(env)
    return int(wrapper is not None and wrapper.needs_estimator())


def check_filter_estimators(model: Any, env: gym.Env | VecEnv | None, callback: BaseCallback | list | None) -> None:
    """
    Check in the main process, before ``learn()`` collects anything, that every filter of the training env and of the
    evaluation envs of ``callback`` in mode ``"usdc"`` will have an estimator: one of its own (:func:`attach_model`),
    a process default, or a :class:`SafetyFilterCallback` in ``callback``. In a ``SubprocVecEnv`` the filter's own
    ``RuntimeError`` would surface only in the worker's stderr, the main process seeing SB3's bare ``EOFError``.

    :param model: the model about to learn
    :param env: its training environment
    :param callback: the callback(s) passed to ``learn()``
    :raises RuntimeError: naming the fix, where a filter would have no estimator
    :raises ValueError: where the training env has an :class:`~sb3_usdc.safety.InterventionCost` but the model
        stores the filter's executed action (``USDC(store_executed_action=True)``): the cost would be credited to an
        action that did not cause it
    """
    if env is not None and getattr(model, "store_executed_action", False) and _holds(env, InterventionCost):
        raise ValueError(
            "InterventionCost charges the policy's action u_RL for the filter's correction, but this model stores the "
            "executed action in its replay buffer: use USDC(store_executed_action=False) with InterventionCost"
        )
    envs = [env, *evaluation_envs(callback)] if env is not None else evaluation_envs(callback)
    missing = sum(filters_without_estimator(e) for e in envs)
    if missing == 0:
        return
    if not callable(getattr(model, "uncertainty_estimator", None)):
        raise RuntimeError(
            f"{missing} HOCBFSafetyFilter(mode='usdc') in the training or evaluation env need the uncertainty of a "
            f"USDC model's ensemble critics, which {type(model).__name__} does not have: train with USDC, or use "
            "mode='direct' (the Dir-CBF baseline)"
        )
    if not find_callbacks(callback, SafetyFilterCallback):
        raise RuntimeError(
            f"{missing} HOCBFSafetyFilter(mode='usdc') in the training or evaluation env have no uncertainty "
            "estimator: pass callback=SafetyFilterCallback() to learn() (or call "
            "sb3_usdc.safety.attach_model(env, model) before it)"
        )


def attach_model(env: gym.Env | VecEnv, model: Any, copy: bool | None = None) -> int:
    """
    Give every safety filter in ``env`` the uncertainty estimator of ``model`` (e.g. for evaluation after loading).

    :param env: a single environment or a ``VecEnv`` (``VecEnvWrapper``s are looked through)
    :param model: anything with ``uncertainty_estimator(copy: bool)``, e.g. :class:`~sb3_usdc.usdc.USDC`
    :param copy: send a CPU copy instead of the live estimator; None (default) shares the live one within this
        process (single env, ``DummyVecEnv``) and sends copies to other processes (``SubprocVecEnv``)
    :return: number of filters attached
    :raises ValueError: when ``env`` holds no :class:`HOCBFSafetyFilter`
    """
    if isinstance(env, VecEnv):
        indices = [i for i, wrapped in enumerate(env.env_is_wrapped(HOCBFSafetyFilter)) if wrapped]
        if not indices:
            raise ValueError("attach_model: no environment of this VecEnv is wrapped in HOCBFSafetyFilter")
        estimator = model.uncertainty_estimator(copy=(not _in_this_process(env)) if copy is None else copy)
        env.env_method("set_safety_estimator", estimator, indices=indices)
        return len(indices)
    wrapper = find_safety_filter(env)
    if wrapper is None:
        raise ValueError("attach_model: the environment is not wrapped in HOCBFSafetyFilter")
    wrapper.set_safety_estimator(model.uncertainty_estimator(copy=bool(copy)))
    return 1


class SafetyFilterCallback(BaseCallback):
    """
    At training start, hands ``model.uncertainty_estimator()`` to every :class:`HOCBFSafetyFilter` of the
    training env and of the evaluation envs of every ``EvalCallback`` passed to the same ``learn()`` call (e.g.
    rl-zoo3's; :func:`attach_model`): the live estimator where the filters run in this process (single env,
    ``DummyVecEnv``), CPU copies for ``SubprocVecEnv`` that are refreshed every ``update_freq`` calls of
    ``env.step`` (the live one needs no refresh).

    :param update_freq: refresh period of the copies, in vectorised steps (0: never refresh)
    :param process_default: also make the live estimator the process default for filters that have none during
        ``learn()`` (:func:`~sb3_usdc.safety.wrapper.set_process_default_estimator`; they warn once), e.g. for
        evaluation envs that no ``EvalCallback`` holds; off by default
    :param verbose: verbosity
    """

    def __init__(self, update_freq: int = 1000, process_default: bool = False, verbose: int = 0):
        super().__init__(verbose)
        if update_freq < 0:
            raise ValueError(f"update_freq must be >= 0, got {update_freq}")
        self.update_freq = update_freq
        self.process_default = process_default
        self.n_filters = 0
        self.n_evaluation_filters = 0
        self.n_refreshes = 0
        self._copied: list[gym.Env | VecEnv] = []

    def _on_training_start(self) -> None:
        self.n_filters = attach_model(self.training_env, self.model)
        evaluation = [env for env in evaluation_envs(self.locals.get("callback")) if _holds(env, HOCBFSafetyFilter)]
        self.n_evaluation_filters = sum(attach_model(env, self.model) for env in evaluation)
        self._copied = [env for env in (self.training_env, *evaluation) if not _in_this_process(env)]
        if self.process_default:
            set_process_default_estimator(self.model.uncertainty_estimator())
        if self.verbose >= 1:
            print(
                f"SafetyFilterCallback: estimator attached to {self.n_filters} training and "
                f"{self.n_evaluation_filters} evaluation filter(s)"
            )

    def _on_step(self) -> bool:
        if self._copied and self.update_freq > 0 and self.n_calls % self.update_freq == 0:
            for env in self._copied:
                attach_model(env, self.model)
            self.n_refreshes += 1
        return True

    def _on_training_end(self) -> None:
        if self.process_default:
            set_process_default_estimator(None)
