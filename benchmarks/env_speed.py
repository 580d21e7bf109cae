"""
Environment stepping speed: stock highway-env ``intersection-v1`` beside ``sb3_usdc/Intersection-v0`` on its plain
(stock highway-env code paths) and fast paths, measured side by side in one run.

Usage (``PYTHONPATH=.`` measures this checkout: otherwise ``sys.path`` starts at ``benchmarks/`` and the installed
``sb3_usdc`` is imported, whichever tree it points to; the first line printed names the one measured)::

    PYTHONPATH=. python benchmarks/env_speed.py [--steps 150] [--rounds 5] [--policy-frequencies 5 10] \
        [--simulation-frequency 10] [--traffic-models junction highway-env]

Every environment is stepped for ``--steps`` control steps with seeded random actions, resetting (seeded) when an
episode ends (reset time is included since training pays it too); the environments take turns in ``--rounds``
interleaved rounds so that load changes on a shared machine affect them alike. Prints a markdown table.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import time
import warnings
from pathlib import Path

import gymnasium as gym
import highway_env  # noqa: F401  (registers intersection-v1)
import numpy as np

import sb3_usdc
from sb3_usdc.envs import ENV_ID, register_envs
from sb3_usdc.envs.fast_paths import fast_paths_available


class Runner:
    """
    Steps one environment with seeded random actions, resetting (seeded) when an episode ends, and keeps the time.

    :param env: environment to step
    :param seed: seed of the first reset and of the actions
    :param continuous: draw ``[a_lon, delta_f]`` actions biased forward (our env) instead of ``action_space.sample()``
    """

    def __init__(self, env: gym.Env, seed: int, continuous: bool) -> None:
        self.env, self.continuous = env, continuous
        self.rng = np.random.default_rng(seed)
        self.next_seed = seed + 1
        env.action_space.seed(seed)
        env.reset(seed=seed)
        self.elapsed, self.steps, self.vehicles = 0.0, 0, 0

    def run(self, steps: int) -> None:
        """Step ``steps`` times, adding the wall time (resets included) to :attr:`elapsed`."""
        start = time.perf_counter()
        for _ in range(steps):
            action = self.rng.uniform([-0.3, -0.2], [1.0, 0.2]) if self.continuous else self.env.action_space.sample()
            _, _, terminated, truncated, _ = self.env.step(action)
            self.vehicles += len(self.env.unwrapped.road.vehicles)
            if terminated or truncated:
                self.env.reset(seed=self.next_seed)
                self.next_seed += 1
        self.elapsed += time.perf_counter() - start
        self.steps += steps

    @property
    def speed(self) -> float:
        """Steps per second so far."""
        return self.steps / self.elapsed

    @property
    def mean_vehicles(self) -> float:
        """Mean number of vehicles on the road so far."""
        return self.vehicles / self.steps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=150, help="control steps per environment")
    parser.add_argument("--policy-frequencies", type=int, nargs="+", default=[5, 10])
    parser.add_argument("--simulation-frequency", type=int, default=10, help="of sb3_usdc/Intersection-v0")
    parser.add_argument("--rounds", type=int, default=5, help="interleaved rounds the steps are split into")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--traffic-models", nargs="+", default=["junction", "highway-env"], help="traffic_model values to measure"
    )
    args = parser.parse_args()
    register_envs()
    warnings.filterwarnings("ignore", message=".*out of date.*")

    rows = []
    for policy_frequency in args.policy_frequencies:
        runners = {
            "stock `intersection-v1`": Runner(
                gym.make("intersection-v1", config={"policy_frequency": policy_frequency}), args.seed, continuous=False
            )
        }
        for traffic in args.traffic_models:
            for fast in (False, True):
                config = {
                    "fast_paths": fast,
                    "policy_frequency": policy_frequency,
                    "simulation_frequency": args.simulation_frequency,
                    "traffic_model": traffic,
                }
                name = f"`sb3_usdc/Intersection-v0` {traffic} traffic, {'fast' if fast else 'plain'} paths"
                runners[name] = Runner(gym.make(ENV_ID, config=config), args.seed, continuous=True)
        # Interleave the environments in rounds so that load changes on a shared machine hit them alike
        for _ in range(args.rounds):
            for runner in runners.values():
                runner.run(args.steps // args.rounds)
        for name, runner in runners.items():
            simulation_frequency = runner.env.unwrapped.config["simulation_frequency"]
            traffic = runner.env.unwrapped.config.get("traffic_model")
            plain = runners.get(f"`sb3_usdc/Intersection-v0` {traffic} traffic, plain paths")
            ratio = None if name.startswith("stock") else runner.speed / plain.speed
            rows.append((name, policy_frequency, simulation_frequency, runner.speed, runner.mean_vehicles, ratio))

    fast = "fast paths available" if fast_paths_available() else "fast paths fall back to the stock paths"
    print(f"sb3_usdc from {Path(sb3_usdc.__file__).parent}, highway-env {importlib.metadata.version('highway-env')} ({fast})")
    print(f"steps per environment: {args.steps} in {args.rounds} interleaved rounds, seed {args.seed}\n")
    print("| environment | policy Hz | simulation Hz | mean vehicles | steps/s | fast / plain (same traffic) |")
    print("|---|---|---|---|---|---|")
    for name, policy_frequency, simulation_frequency, speed, count, ratio in rows:
        ratio_text = "" if ratio is None else f"{ratio:.1f}x"
        print(f"| {name} | {policy_frequency} | {simulation_frequency} | {count:.1f} | {speed:.1f} | {ratio_text} |")


if __name__ == "__main__":
    main()
