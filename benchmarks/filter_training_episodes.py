"""
The safety filter in training conditions: a USDC checkpoint acting stochastically at 5 Hz (as in ``learn()``), the
filter in ``usdc`` mode, random tasks, the same seeded episodes for every filter setting. Prints the outcomes
(arrived / off-road / collision / frozen), the ladder stages and the executed labels per setting.

Usage::

    python benchmarks/filter_training_episodes.py MODEL.zip --episodes 30
    python benchmarks/filter_training_episodes.py MODEL.zip --settings "{}" "{'margin_signal': 'sigma_ju'}"

Each setting is a dict of ``HOCBFSafetyFilter`` keyword arguments (Python literal).
"""

from __future__ import annotations

import argparse
import ast
import collections

import gymnasium as gym
import torch as th

from sb3_usdc import USDC
from sb3_usdc.envs import ENV_ID, register_envs
from sb3_usdc.safety import HOCBFSafetyFilter, attach_model


def run(model: USDC, settings: dict, episodes: int, seed: int) -> tuple[dict, dict, dict]:
    """Outcomes, stages and executed labels of ``episodes`` stochastic episodes behind the filter with ``settings``."""
    env = HOCBFSafetyFilter(gym.make(ENV_ID, config={"task": "random"}), mode="usdc", **settings)
    attach_model(env, model)
    outcomes, stages, labels = collections.Counter(), collections.Counter(), collections.Counter()
    for episode in range(episodes):
        th.manual_seed(episode)  # the policy's sampling, alike for every setting
        obs, info = env.reset(seed=seed + episode)
        done = False
        while not done:
            action, _ = model.predict(obs, deterministic=False)
            obs, _, terminated, truncated, info = env.step(action)
            stages[info["safety"]["stage"]] += 1
            labels[info["safety"]["executed"]] += 1
            done = terminated or truncated
        # the environment's own outcome flags, in the order of filter_closed_loop.py
        flags = ("off-road", info["offroad"]), ("collision", info["crashed"]), ("arrived", info["arrived"])
        outcomes[next((name for name, flag in flags if flag), "frozen")] += 1
    env.close()
    return dict(outcomes), dict(stages), dict(labels)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("model", help="a USDC zip")
    parser.add_argument("--episodes", type=int, default=30)
    parser.add_argument("--seed", type=int, default=500, help="reset seed of the first episode")
    parser.add_argument("--settings", nargs="+", default=["{}"], help="HOCBFSafetyFilter kwargs per setting")
    args = parser.parse_args()
    th.set_num_threads(1)
    register_envs()
    model = USDC.load(args.model, device="cpu", buffer_size=1)
    print("| setting | outcomes | stages | executed |\n|---|---|---|---|")
    for text in args.settings:
        outcomes, stages, labels = run(model, ast.literal_eval(text), args.episodes, args.seed)
        print(f"| `{text}` | {outcomes} | {stages} | {labels} |")


if __name__ == "__main__":
    main()
