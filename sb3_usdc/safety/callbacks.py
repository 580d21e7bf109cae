"""Hand the model's uncertainty estimator to every :class:`HOCBFSafetyFilter` of a (vectorised) environment."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv, VecEnvWrapper

from sb3_usdc.safety.wrapper import HOCBFSafetyFilter, set_process_default_estimator


def find_safety_filter(env: gym.Env) -> HOCBFSafetyFilter | None:
    """The first :class:`HOCBFSafetyFilter` in the wrapper chain of ``env`` (outermost first), or None."""
    while isinstance(env, gym.Wrapper):
        if isinstance(env, HOCBFSafetyFilter):
            return env
        env = env.env
    return None


def _innermost_vec_env(env: VecEnv) -> VecEnv:
    while isinstance(env, VecEnvWrapper):
        env = env.venv
    return env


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
        local = isinstance(_innermost_vec_env(env), DummyVecEnv)
        estimator = model.uncertainty_estimator(copy=(not local) if copy is None else copy)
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
    training env (:func:`attach_model`): the live estimator for ``DummyVecEnv``, CPU copies for ``SubprocVecEnv``
    that are refreshed every ``update_freq`` calls of ``env.step`` (the live one needs no refresh). During
    ``learn()`` the live estimator is also the process default for filters that have none, e.g. the evaluation env
    of rl-zoo3's ``EvalCallback`` (a ``DummyVecEnv`` in the training process).

    :param update_freq: refresh period of the copies, in vectorised steps (0: never refresh)
    :param verbose: verbosity
    """

    def __init__(self, update_freq: int = 1000, verbose: int = 0):
        super().__init__(verbose)
        if update_freq < 0:
            raise ValueError(f"update_freq must be >= 0, got {update_freq}")
        self.update_freq = update_freq
        self.n_filters = 0
        self.n_refreshes = 0
        self._shares_live = True

    def _on_training_start(self) -> None:
        self.n_filters = attach_model(self.training_env, self.model)
        set_process_default_estimator(self.model.uncertainty_estimator())
        self._shares_live = isinstance(_innermost_vec_env(self.training_env), DummyVecEnv)
        if self.verbose >= 1:
            print(f"SafetyFilterCallback: estimator attached to {self.n_filters} filter(s)")

    def _on_step(self) -> bool:
        if not self._shares_live and self.update_freq > 0 and self.n_calls % self.update_freq == 0:
            attach_model(self.training_env, self.model)
            self.n_refreshes += 1
        return True

    def _on_training_end(self) -> None:
        set_process_default_estimator(None)
