"""A traffic-density curriculum for the intersection (ours, not the paper's; label such runs "+ density curriculum").

:class:`DensityCurriculum` starts training in sparse traffic and raises the density linearly with the number of
finished training episodes up to the environment's default, through ``configure`` of every training environment.
The environment reads ``initial_vehicle_count`` and ``spawn_probability`` at reset (``docs/environment.md``), so new
values take effect at an episode's start, never in the middle of one.
"""

from __future__ import annotations

import math
import numbers

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

from sb3_usdc.common.utils import check_integer, is_integer
from sb3_usdc.envs.intersection import UnsignalizedIntersectionEnv

Value = int | float


def _check_values(name: str, values: dict[str, Value]) -> None:
    """Raise a ``ValueError`` unless ``values`` maps configuration keys of the intersection to finite numbers."""
    valid = UnsignalizedIntersectionEnv.default_config()
    if not isinstance(values, dict) or not values:
        raise ValueError(f"{name} must be a non-empty dict of configuration keys and numbers, got {values!r}")
    for key, value in values.items():
        if key not in valid:
            raise ValueError(f"{name}: {key!r} is not a configuration key of {UnsignalizedIntersectionEnv.__name__}")
        if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value):
            raise ValueError(f"{name}[{key!r}] must be a finite number, got {value!r}")


class DensityCurriculum(BaseCallback):
    """
    Interpolate configuration keys of the training environments linearly against finished training episodes.

    Episode ``k`` (counted over the run, from 0) runs with ``start + (end - start) * min(k / end_episode, 1)`` for every
    key, rounded half up to an integer where both ends are integers (``initial_vehicle_count``): the schedule depends
    on ``k`` alone, so a run stays reproducible. As an episode ends, the vectorised environment has already reset the
    next one; the callback therefore configures each environment one episode ahead, and at the start of a fresh
    ``learn()`` it configures episode ``k``'s values and resets the environments once, so that the episode in progress
    has them too. With ``n`` environments the count is their total and each configures the values of the count plus
    ``n`` (exact for one environment). The values of the episode in progress are logged as ``curriculum/<key>``, the
    count as ``curriculum/episodes``. In an rl-zoo3 YAML (or ``-params callback:"[...]"``)::

        callback:
          - sb3_usdc.common.curriculum.DensityCurriculum:
              start: {initial_vehicle_count: 2, spawn_probability: 0.02}
              end_episode: 1000

    :param start: values of episode 0, for numeric keys of the intersection's ``default_config``
    :param end_episode: first episode with the ``end`` values (kept from then on)
    :param end: values from ``end_episode`` on, for the same keys (``None``: the environment's defaults, 10 vehicles
        and 0.1 for the density keys)
    :param initial_episodes: episodes finished before this ``learn()`` (``None``: the model's count, 0 for a new run and
        the checkpoint's for ``load_checkpoint`` with ``learn(..., reset_num_timesteps=False)``); give it when
        resuming through rl-zoo3's ``-i``, which restarts the model's count at 0
    :param verbose: 1 prints every change of the values
    :raises ValueError: on an unknown or non-numeric key, ``end`` with other keys than ``start``, an ``end_episode``
        that is not an integer >= 1 or an ``initial_episodes`` that is not an integer >= 0
    """

    def __init__(
        self,
        start: dict[str, Value],
        end_episode: int,
        end: dict[str, Value] | None = None,
        initial_episodes: int | None = None,
        verbose: int = 0,
    ) -> None:
        super().__init__(verbose)
        _check_values("start", start)
        if end is None:
            defaults = UnsignalizedIntersectionEnv.default_config()
            end = {key: defaults[key] for key in start}
            _check_values("end (the environment's defaults)", end)
        else:
            _check_values("end", end)
        if set(end) != set(start):
            raise ValueError(f"end must have the keys of start, {sorted(start)}, got {sorted(end)}")
        check_integer("end_episode", end_episode, 1)
        if initial_episodes is not None:
            check_integer("initial_episodes", initial_episodes, 0)
        self.start = dict(start)
        self.end = {key: end[key] for key in start}
        self.end_episode = end_episode
        self.initial_episodes = initial_episodes
        self.episodes = 0
        """Training episodes finished so far (over the run, all environments)."""
        self._configured: dict[str, Value] | None = None

    def values(self, episode: int) -> dict[str, Value]:
        """
        The schedule: configuration values of training episode ``episode``.

        :param episode: index of the episode over the run, from 0
        """
        fraction = min(max(episode, 0) / self.end_episode, 1.0)
        values = {}
        for key, low in self.start.items():
            high = self.end[key]
            value = low + (high - low) * fraction
            values[key] = math.floor(value + 0.5) if is_integer(low) and is_integer(high) else float(value)
        return values

    def _configure(self, values: dict[str, Value]) -> None:
        """``configure`` every training environment with ``values`` (if they changed), effective at its next reset."""
        if values != self._configured:
            self.training_env.env_method("configure", values)
            self._configured = values
            if self.verbose >= 1:
                print(f"DensityCurriculum: {values} from the next reset (episode {self.episodes})")

    def _init_callback(self) -> None:
        self.episodes = self.model._episode_num if self.initial_episodes is None else self.initial_episodes
        self._configured = None

    def _on_training_start(self) -> None:
        model = self.model
        if model.num_timesteps == 0:  # learn() has just reset the environments with their previous configuration
            self._configure(self.values(self.episodes))
            model._last_obs = self.training_env.reset()
            if model._vec_normalize_env is not None:
                model._last_original_obs = model._vec_normalize_env.get_original_obs()
        self._configure(self.values(self.episodes + self.training_env.num_envs))

    def _on_step(self) -> bool:
        finished = int(np.sum(self.locals["dones"]))
        if finished:
            self.episodes += finished
            self._configure(self.values(self.episodes + self.training_env.num_envs))
        for key, value in self.values(self.episodes).items():
            self.logger.record(f"curriculum/{key}", value)
        self.logger.record("curriculum/episodes", self.episodes)
        return True
