"""
The fixed data of the sigma_EU screen (``benchmarks/sigma_screen.py``, issue 19 item 2): transitions with their
discounted Monte-Carlo returns, in-distribution (a training split and held-back splits) and in every shift of the OOD
suite at its largest size, from one of two drivers:

* ``expert``: the rule-based expert (``RuleBasedExpert``) in the default environment (5 Hz, random tasks), training
  split on seeds 3,000,000 + i, held-back ID and shifts on seeds 3,100,000 + i;
* ``learner``: the shipped model's own episodes (deterministic, safety filter off) in the OOD suite's conditions
  (``benchmarks.ood_suite.make_env``: 10 Hz, every task), training split on seeds 3,000,000 + i, held-back ID
  (``test``) and the shifts on the suite's seeds 50,000 + i (the same seed starts the same traffic in ``test`` and in
  every shift), ``id-control`` on the suite's 60,000 + i (the ID-vs-ID control).

Every part holds ``obs``, ``actions`` (environment actions), ``returns`` (discounted returns-to-go), ``episode`` (the
index of the transition's episode within the part) and ``step`` (its index within the episode). Collected once and
cached in an .npz.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from benchmarks.ood_suite import CONTROL_SEED, ID_SEED, SHIFTS, ObservationNoise, make_env
from sb3_usdc.common.demonstrations import collect_demonstrations
from sb3_usdc.envs import ENV_ID, TASKS
from sb3_usdc.envs.drivers import RuleBasedExpert

GAMMA = 0.99
TRAIN_SEED = 3_000_000
EXPERT_TEST_SEED = 3_100_000
#: the shifts the screen scores against (the largest size of each in the OOD suite)
SCREEN_SHIFTS = ("faster", "slower", "denser", "no-yield", "obs-noise", "dynamic-ego", "vehicle-size")
KEYS = ("obs", "actions", "returns", "episode", "step")


def transition_arrays(transitions: list[tuple], first_episode: int = 0) -> dict[str, np.ndarray]:
    """
    The arrays of a part from :func:`~sb3_usdc.common.demonstrations.collect_demonstrations`'s transitions, with the
    discounted return-to-go of every transition (``GAMMA``; an episode's last transition returns its reward).

    :param transitions: ``(observation, next_observation, action, reward, done, info)`` tuples, whole episodes
    :param first_episode: index of the first episode
    """
    dones = np.array([t[4] for t in transitions], dtype=bool)
    returns, to_go = np.zeros(len(transitions), dtype=np.float32), 0.0
    for i in range(len(transitions) - 1, -1, -1):
        reward = transitions[i][3]
        to_go = reward if dones[i] else reward + GAMMA * to_go
        returns[i] = to_go
    episode = first_episode + np.concatenate([[0], np.cumsum(dones[:-1])]).astype(np.int32)
    starts = np.flatnonzero(np.concatenate([[True], dones[:-1]]))
    step = (np.arange(len(transitions)) - starts[episode - first_episode]).astype(np.int32)
    return {
        "obs": np.array([t[0] for t in transitions], dtype=np.float32),
        "actions": np.array([t[2] for t in transitions], dtype=np.float32),
        "returns": returns,
        "episode": episode,
        "step": step,
    }


def concatenate(parts: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """One part from several (their episode indices must already be distinct)."""
    return {key: np.concatenate([part[key] for part in parts]) for key in KEYS}


def expert_episodes(config: dict[str, Any], noise: float, n_episodes: int, seed: int) -> dict[str, np.ndarray]:
    """The expert's transitions (5 Hz, random tasks) in one condition."""
    env = gym.make(ENV_ID, config=config)
    driver = RuleBasedExpert(env.unwrapped)
    if noise > 0.0:
        env = ObservationNoise(env, noise)  # the expert drives on the true state; the critic sees the noisy one
    transitions, _ = collect_demonstrations(env, driver, n_episodes, seed=seed)
    env.close()
    return transition_arrays(transitions)


def learner_episodes(model: Any, config: dict[str, Any], noise: float, episodes: int, seed: int) -> dict[str, np.ndarray]:
    """
    ``model``'s transitions (deterministic, filter off) in one condition of the OOD suite: ``episodes`` per task,
    episode ``i`` of every task on reset seed ``seed + i`` (as ``benchmarks.ood_suite.run_condition``).
    """
    parts = []
    for k, task in enumerate(TASKS):
        env = make_env(task, config, noise)
        transitions, _ = collect_demonstrations(env, model, episodes, seed=seed)
        env.close()
        parts.append(transition_arrays(transitions, first_episode=k * episodes))
    return concatenate(parts)


def load_parts(path: Path) -> dict[str, dict[str, np.ndarray]]:
    """The parts cached in ``path``."""
    flat = np.load(path)
    names = {key.split("/")[0] for key in flat.files}
    return {name: {key: flat[f"{name}/{key}"] for key in KEYS if f"{name}/{key}" in flat.files} for name in names}


def save_parts(path: Path, data: dict[str, dict[str, np.ndarray]]) -> None:
    """Cache ``data`` in ``path`` (an .npz, ``part/key`` entries)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, **{f"{name}/{key}": value for name, part in data.items() for key, value in part.items()})


def screen_data(
    path: Path, states: str, n_train: int, n_test: int, n_shifted: int, model_path: str | Path | None = None
) -> dict[str, dict[str, np.ndarray]]:
    """
    The screen's parts, collected once and cached in ``path``: ``train``, ``test`` and every shift of
    :data:`SCREEN_SHIFTS`, and for ``states="learner"`` also ``id-control``.

    :param path: the cache (.npz); read when it exists, whatever the other arguments
    :param states: ``"expert"`` or ``"learner"``
    :param n_train: training episodes (expert: in all; learner: per task)
    :param n_test: held-back ID episodes (expert: in all; learner: per task, and as many in ``id-control``)
    :param n_shifted: episodes of every shift (expert: in all; learner: per task)
    :param model_path: the learner (a USDC zip; default: the shipped model)
    """
    if states not in ("expert", "learner"):
        raise ValueError(f"states must be 'expert' or 'learner', got {states!r}")
    if path.exists():
        return load_parts(path)
    conditions = {name: SHIFTS[name][-1][1:] for name in SCREEN_SHIFTS}  # name -> (config, noise)
    if states == "expert":
        data = {
            "train": expert_episodes({}, 0.0, n_train, TRAIN_SEED),
            "test": expert_episodes({}, 0.0, n_test, EXPERT_TEST_SEED),
        }
        data.update({name: expert_episodes(*conditions[name], n_shifted, EXPERT_TEST_SEED) for name in SCREEN_SHIFTS})
    else:
        from sb3_usdc.__main__ import shipped_model_path
        from sb3_usdc.evaluate import load_model

        model = load_model(str(model_path or shipped_model_path()), "usdc")
        data = {
            "train": learner_episodes(model, {}, 0.0, n_train, TRAIN_SEED),
            "test": learner_episodes(model, {}, 0.0, n_test, ID_SEED),
            "id-control": learner_episodes(model, {}, 0.0, n_test, CONTROL_SEED),
        }
        data.update({name: learner_episodes(model, *conditions[name], n_shifted, ID_SEED) for name in SCREEN_SHIFTS})
    save_parts(path, data)
    return data


def twin_share(reference: dict[str, np.ndarray], shifted: dict[str, np.ndarray]) -> float:
    """
    Share of ``shifted``'s transitions whose observation equals, to the last bit, the ``reference`` observation of the
    same episode index and step (the same reset seed): steps no function of the observation can tell apart.
    """
    index = {(e, s): k for k, (e, s) in enumerate(zip(reference["episode"], reference["step"], strict=True))}
    same = [
        k_ref is not None and np.array_equal(reference["obs"][k_ref], shifted["obs"][k])
        for k, k_ref in enumerate(index.get((e, s)) for e, s in zip(shifted["episode"], shifted["step"], strict=True))
    ]
    return float(np.mean(same))
