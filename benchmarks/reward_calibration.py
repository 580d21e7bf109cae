"""
Return by outcome under candidate reward scales, from one set of rollouts (the drivers do not read the reward).

Rolls out the rule-based expert, a never-yielding lane follower and uniform random actions on every task at 5 and
10 Hz, records every reward term of every episode (``info["rewards"]``), and recomputes the mean return by outcome for
each candidate ``collision_reward`` / ``destination_reward_weight`` / ``arrived_reward``: the destination term is
linear in its weight, the sparse terms are indicators.

Usage::

    python benchmarks/reward_calibration.py --episodes 30
"""

from __future__ import annotations

import argparse
import itertools
import json
from collections import defaultdict

import gymnasium as gym
import numpy as np

from sb3_usdc.envs import ENV_ID, TASKS, register_envs
from sb3_usdc.evaluate import SCRIPTED_POLICIES


def rollouts(episodes: int, policy_frequency: int, seed: int) -> list[dict]:
    """Per episode: driver, outcome and the sum of every reward term (destination term per unit weight)."""
    register_envs()
    records = []
    for task in TASKS:
        env = gym.make(ENV_ID, config={"task": task, "policy_frequency": policy_frequency})
        weight = env.unwrapped.reward_weights["destination_reward_weight"]
        for name in ("expert", "never-yield", "random"):
            driver = SCRIPTED_POLICIES[name][1](env) if name in SCRIPTED_POLICIES else None  # else: random actions
            rng = np.random.default_rng(seed)
            for episode in range(episodes):
                obs, _ = env.reset(seed=seed + episode)
                sums, done = defaultdict(float), False
                while not done:
                    action = driver.predict(obs)[0] if driver else rng.uniform(-1, 1, 2)
                    obs, _, terminated, truncated, info = env.step(action)
                    for key, value in info["rewards"].items():
                        sums[key] += value
                    done = terminated or truncated
                outcome = "success" if info["arrived"] else ("collision" if info["crashed"] else "frozen")
                dense = sums["reference"] + sums["action"] + sums["safety"]
                records.append(
                    {
                        "driver": name,
                        "task": task,
                        "outcome": outcome,
                        "dense": dense,
                        "distance": sums["destination"] / weight,
                    }
                )
    return records


def table(records: list[dict], collision: float, weight: float, arrival: float) -> dict:
    """Mean return by driver and outcome for one candidate."""
    out: dict = defaultdict(lambda: defaultdict(list))
    for r in records:
        ret = r["dense"] + weight * r["distance"] + (collision if r["outcome"] == "collision" else 0.0)
        ret += arrival if r["outcome"] == "success" else 0.0
        out[r["driver"]][r["outcome"]].append(ret)
    return {d: {o: [round(float(np.mean(v)), 1), len(v)] for o, v in outcomes.items()} for d, outcomes in out.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=30)
    parser.add_argument("--seed", type=int, default=20_000)
    parser.add_argument("--collision", type=float, nargs="+", default=[-50.0, -150.0, -250.0])
    parser.add_argument("--weight", type=float, nargs="+", default=[0.1, 0.5, 1.0])
    parser.add_argument("--arrival", type=float, nargs="+", default=[50.0])
    parser.add_argument("--out")
    args = parser.parse_args()
    results = {}
    for frequency in (10, 5):
        records = rollouts(args.episodes, frequency, args.seed)
        for collision, weight, arrival in itertools.product(args.collision, args.weight, args.arrival):
            key = f"{frequency} Hz, collision {collision:g}, w_des {weight:g}, arrival {arrival:g}"
            results[key] = table(records, collision, weight, arrival)
            print(key, json.dumps(results[key]), flush=True)
    if args.out:
        with open(args.out, "w") as file:
            json.dump(results, file, indent=2)


if __name__ == "__main__":
    main()
