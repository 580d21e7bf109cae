"""Demonstrations in the replay buffer, RLPD-style (not in the paper; off unless asked for, labelled in every table).

:class:`DemonstrationCallback` runs a scripted driver (by default the rule-based expert, ``sb3_usdc.envs.drivers``) for a
number of episodes in a copy of the training environment when training starts, stores its transitions in a second
replay buffer of the model's own buffer class, and puts a :class:`MixedReplayBuffer` in the model's place: every
gradient step then samples ``demo_fraction`` of its batch from the demonstrations and the rest from the agent's own
experience (RLPD's symmetric sampling, Ball et al. 2023, with ``demo_fraction=0.5``). Nothing else changes: the
losses, the targets and the bootstrap masks (USDC's buffers draw them for demonstrations too) are the algorithm's.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback

from sb3_usdc.common.buffers import MixedReplayBuffer

DEMONSTRATION_SEED = 1_000_000
"""Reset seed of the first demonstration episode (far from the evaluation seeds, 10,000 + i)."""


def collect_demonstrations(
    env: gym.Env, policy: Any, n_episodes: int, seed: int = DEMONSTRATION_SEED
) -> tuple[list[tuple], list[dict[str, Any]]]:
    """
    Run ``policy`` for ``n_episodes`` in ``env`` and record every transition as SB3's collection stores it (a
    time-out marked ``TimeLimit.truncated`` in its ``info``, the true final observation as the next one).

    :param env: a (non-vectorised) environment with the training environment's spaces
    :param policy: anything with SB3's ``predict(observation, deterministic=True)``
    :param n_episodes: episodes to run
    :param seed: reset seed of the first episode; episode ``i`` uses ``seed + i``
    :return: the transitions ``(observation, next_observation, action, reward, done, info)`` (environment actions,
        not scaled) and per episode its length, return and final ``info`` (e.g. ``arrived`` / ``crashed``)
    """
    transitions, episodes = [], []
    for i in range(n_episodes):
        observation, _ = env.reset(seed=seed + i)
        done, length, total = False, 0, 0.0
        while not done:
            action, _ = policy.predict(observation, deterministic=True)
            next_observation, reward, terminated, truncated, info = env.step(action)
            done = terminated or truncated
            info = {**info, "TimeLimit.truncated": truncated and not terminated}
            action = np.asarray(action, dtype=np.float32)
            transitions.append((observation, next_observation, action, float(reward), done, info))
            observation = next_observation
            length, total = length + 1, total + float(reward)
        episodes.append({"length": length, "return": total, "info": info})
    return transitions, episodes


def fill_buffer(buffer: ReplayBuffer, transitions: list[tuple], scale_action: Callable[[np.ndarray], np.ndarray]) -> None:
    """
    Add the transitions of :func:`collect_demonstrations` to ``buffer`` (``n_envs == 1``) in order.

    :param buffer: the demonstration buffer
    :param transitions: ``(observation, next_observation, action, reward, done, info)`` tuples
    :param scale_action: the model's ``policy.scale_action`` (environment action -> [-1, 1], as SB3 stores actions)
    """
    if buffer.n_envs != 1:
        raise ValueError(f"the demonstration buffer must have n_envs == 1, got {buffer.n_envs}")
    for observation, next_observation, action, reward, done, info in transitions:
        buffer.add(
            observation[None],
            next_observation[None],
            scale_action(action[None]),
            np.array([reward], dtype=np.float32),
            np.array([done]),
            [info],
        )


class DemonstrationCallback(BaseCallback):
    """
    Fill a demonstration buffer with a scripted driver's episodes when training starts and mix it into every batch.

    The driver runs in a fresh copy of the first training environment (``gym.make`` of its spec: same id and config),
    without wrappers, from reset seeds ``seed, seed + 1, ...``. A run resumed from a checkpoint whose buffer is already
    mixed keeps its demonstrations and collects none. In an rl-zoo3 YAML::

        callback:
          - sb3_usdc.common.demonstrations.DemonstrationCallback:
              n_episodes: 100

    :param n_episodes: demonstration episodes (at the training environment's policy frequency)
    :param driver: name of a scripted driver of :data:`sb3_usdc.envs.drivers.DRIVERS` (``"expert"``: the rule-based
        expert), or a callable ``env -> policy`` with SB3's ``predict``
    :param demo_fraction: share of every batch drawn from the demonstrations (RLPD: 0.5)
    :param seed: reset seed of the first demonstration episode
    :param verbose: 1 prints the demonstrations' outcomes
    """

    def __init__(
        self,
        n_episodes: int = 100,
        driver: str | Callable[[gym.Env], Any] = "expert",
        demo_fraction: float = 0.5,
        seed: int = DEMONSTRATION_SEED,
        verbose: int = 1,
    ) -> None:
        super().__init__(verbose)
        if not isinstance(n_episodes, int) or n_episodes < 1:
            raise ValueError(f"n_episodes must be a positive int, got {n_episodes!r}")
        if not 0.0 < demo_fraction < 1.0:
            raise ValueError(f"demo_fraction must be in (0, 1), got {demo_fraction!r}")
        if isinstance(driver, str):
            from sb3_usdc.envs.drivers import DRIVERS

            if driver not in DRIVERS:
                raise ValueError(f"unknown driver {driver!r}, expected one of {sorted(DRIVERS)} or a callable")
            driver = DRIVERS[driver]
        self.n_episodes = n_episodes
        self.make_driver = driver
        self.demo_fraction = demo_fraction
        self.seed = seed
        self.episodes: list[dict[str, Any]] = []

    def _on_training_start(self) -> None:
        model = self.model
        if isinstance(model.replay_buffer, MixedReplayBuffer):
            return
        online = model.replay_buffer
        spec = self.training_env.get_attr("spec", indices=[0])[0]
        if spec is None:
            raise ValueError("the training environment has no spec: DemonstrationCallback needs one made with gym.make")
        env = gym.make(dataclasses.replace(spec, additional_wrappers=()))  # the registered env, without Monitor etc.
        if env.observation_space != model.observation_space or env.action_space != model.action_space:
            raise ValueError(
                f"a fresh {spec.id} has spaces {env.observation_space} / {env.action_space}, the model "
                f"{model.observation_space} / {model.action_space}: wrappers that change them are not supported"
            )
        transitions, self.episodes = collect_demonstrations(env, self.make_driver(env), self.n_episodes, self.seed)
        env.close()
        demonstrations = type(online)(
            len(transitions),
            model.observation_space,
            model.action_space,
            device=model.device,
            n_envs=1,
            optimize_memory_usage=False,
            **getattr(model, "replay_buffer_kwargs", {}),
        )
        fill_buffer(demonstrations, transitions, model.policy.scale_action)
        model.replay_buffer = MixedReplayBuffer(online, demonstrations, self.demo_fraction)
        arrived = np.mean([bool(e["info"].get("arrived", False)) for e in self.episodes])
        crashed = np.mean([bool(e["info"].get("crashed", False)) for e in self.episodes])
        self.logger.record("demonstrations/episodes", len(self.episodes))
        self.logger.record("demonstrations/transitions", demonstrations.size())
        self.logger.record("demonstrations/success_rate", float(arrived))
        self.logger.record("demonstrations/collision_rate", float(crashed))
        if self.verbose:
            print(
                f"Demonstrations: {len(self.episodes)} episodes, {demonstrations.size()} transitions, "
                f"success {arrived:.2f}, collision {crashed:.2f}, {self.demo_fraction:.0%} of every batch"
            )

    def _on_step(self) -> bool:
        return True
