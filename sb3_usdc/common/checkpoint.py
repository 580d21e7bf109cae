"""Checkpoints that resume a run exactly: model, replay buffer (with the bootstrap masks), running uncertainty
buffers, the environment and every random number generator the run draws from.

A checkpoint is a folder: ``model.zip`` (``model.save``: networks, optimisers, the uncertainty buffers, counters and
the last observation), ``replay_buffer.pkl`` (``save_replay_buffer``: transitions and masks) and ``state.pkl`` (the
environment, pickled with cloudpickle, and the states of Python's, numpy's and torch's global generators and of the
model's action space). :class:`ResumableCheckpointCallback` writes one every ``save_freq`` steps, between a training
phase and the next collection, where the run has nothing half done; :func:`load_checkpoint` gives the model back, and
``model.learn(total_timesteps - model.num_timesteps, reset_num_timesteps=False)`` then continues as the uninterrupted
run would (``tests/test_checkpoint.py``).

An environment wrapped in the safety filter pickles with both QP back-ends (the cvxpy back-end drops its built
problems and rebuilds them at its next solve; the filter drops its uncertainty estimator), so it is stored, and a run
behind the filter resumes exactly as well (``tests/test_reliability.py``); in mode ``"usdc"`` pass
``SafetyFilterCallback`` to the resumed ``learn()`` again (``learn()`` raises otherwise). An environment that cannot
be pickled is not stored (with a warning): pass ``env`` to :func:`load_checkpoint`; the run then goes on from a reset
of that environment, not exactly.
"""

from __future__ import annotations

import pickle
import random
import warnings
from pathlib import Path
from typing import Any, TypeVar

import cloudpickle
import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.vec_env import VecEnv

from sb3_usdc.common.utils import check_integer

AlgorithmT = TypeVar("AlgorithmT", bound=OffPolicyAlgorithm)


def save_checkpoint(model: OffPolicyAlgorithm, path: str | Path) -> Path:
    """
    Write a checkpoint of ``model`` into the folder ``path`` (created if needed).

    :param model: an off-policy model (USDC, DSAC, SAC, ...) between two calls of its training loop
    :param path: the checkpoint's folder
    :return: ``path`` as a ``Path``
    """
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    model.save(path / "model.zip")
    model.save_replay_buffer(path / "replay_buffer.pkl")
    try:
        env = cloudpickle.dumps(model.get_env())
    except Exception as error:  # cloudpickle raises whatever the object's own pickling raises
        warnings.warn(f"the environment is not stored in the checkpoint ({error!r}): it cannot be pickled", stacklevel=2)
        env = None
    state = dict(
        env=env,
        python=random.getstate(),
        numpy=np.random.get_state(),
        torch=th.get_rng_state(),
        cuda=th.cuda.get_rng_state_all() if th.cuda.is_available() else None,
        action_space=model.action_space.np_random.bit_generator.state,
    )
    with open(path / "state.pkl", "wb") as file:
        pickle.dump(state, file)
    return path


def load_checkpoint(algorithm: type[AlgorithmT], path: str | Path, env: VecEnv | None = None, **kwargs: Any) -> AlgorithmT:
    """
    Load a checkpoint written by :func:`save_checkpoint` and restore the generators' states.

    :param algorithm: the model's class (``USDC``, ``DSAC``, ...)
    :param path: the checkpoint's folder
    :param env: the environment to go on with, from a reset; ``None``: the stored one, from where it was
    :param kwargs: passed to ``algorithm.load`` (``device``, ``custom_objects``, ...; not ``force_reset``)
    :return: the model, with its replay buffer
    """
    path = Path(path)
    with open(path / "state.pkl", "rb") as file:
        state = pickle.load(file)
    stored_env = env is None
    if stored_env:
        if state["env"] is None:
            raise ValueError(f"the checkpoint {path} holds no environment (it could not be pickled): pass env")
        env = pickle.loads(state["env"])
    # the stored environment is in the state of the stored last observation: go on from there; another one is reset.
    # load() seeds every generator from the saved seed: their states are restored afterwards
    model = algorithm.load(path / "model.zip", env=env, force_reset=not stored_env, **kwargs)
    model.load_replay_buffer(path / "replay_buffer.pkl")
    random.setstate(state["python"])
    np.random.set_state(state["numpy"])
    th.set_rng_state(state["torch"])
    if state["cuda"] is not None and th.cuda.is_available():
        th.cuda.set_rng_state_all(state["cuda"])
    model.action_space.np_random.bit_generator.state = state["action_space"]
    return model


class ResumableCheckpointCallback(BaseCallback):
    """
    :func:`save_checkpoint` every ``save_freq`` environment steps, into ``save_path / f"{name_prefix}_{steps}_steps"``.

    Written when a collection phase starts (the training phase before it is complete and the environment is at the
    last stored observation), as soon as ``save_freq`` more steps have passed since the last multiple of it: with
    ``train_freq`` steps per collection, at the first collection start at or after each multiple. Not for ``use_sde``
    (the exploration noise is redrawn before the callback runs).

    :param save_freq: environment steps (summed over environments) between checkpoints
    :param save_path: folder of the checkpoints
    :param name_prefix: prefix of every checkpoint's folder name
    :param verbose: 1 prints where each checkpoint goes
    :raises ValueError: for a ``save_freq`` that is not an integer >= 1
    """

    def __init__(self, save_freq: int, save_path: str | Path, name_prefix: str = "checkpoint", verbose: int = 0):
        super().__init__(verbose)
        check_integer("save_freq", save_freq, 1)
        self.save_freq = save_freq
        self.save_path = Path(save_path)
        self.name_prefix = name_prefix
        self._saved = 0

    def _init_callback(self) -> None:
        self._saved = self.model.num_timesteps // self.save_freq  # a resumed run does not write its start again

    def _on_rollout_start(self) -> None:
        if self.model.num_timesteps // self.save_freq > self._saved:
            self._saved = self.model.num_timesteps // self.save_freq
            path = save_checkpoint(self.model, self.save_path / f"{self.name_prefix}_{self.model.num_timesteps}_steps")
            if self.verbose >= 1:
                print(f"Saving checkpoint to {path}")

    def _on_step(self) -> bool:
        return True
