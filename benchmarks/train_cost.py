"""
Training cost per environment step and per gradient update on the intersection, for budgeting long runs.

For each configuration: a fresh model collects ``--steps`` environment steps (random actions before
``learning_starts``, so no update runs) through ``learn()`` with the safety filter where the method has one, then
``model.train`` is timed over ``--updates`` gradient steps on that data, then ``learn()`` goes on for
``--learn-steps`` steps with one update per step (the policy acting, the filter and the updates together: the
steps/s of a long run). One torch thread (as the long runs use).

Usage::

    OMP_NUM_THREADS=1 python benchmarks/train_cost.py
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import torch as th

from sb3_usdc import DSAC, USDC
from sb3_usdc.envs import ENV_ID, register_envs
from sb3_usdc.safety import HOCBFSafetyFilter, SafetyFilterCallback

USDC_KWARGS = dict(n_critics=5, n_quantiles=32)
DSAC_KWARGS = dict(n_critics=2, n_quantiles=32)
# name: (algorithm, policy, safety filter in training, policy_kwargs, algorithm kwargs, batch size)
CONFIGS = {
    "usdc, AttentionPolicy, filter": (USDC, "AttentionPolicy", True, None, USDC_KWARGS, 256),
    "usdc, AttentionPolicy, filter, batch 128": (USDC, "AttentionPolicy", True, None, USDC_KWARGS, 128),
    "usdc, MlpPolicy [128, 128], filter": (USDC, "MlpPolicy", True, dict(net_arch=[128, 128]), USDC_KWARGS, 256),
    "usdc, MlpPolicy [256, 256], filter": (USDC, "MlpPolicy", True, dict(net_arch=[256, 256]), USDC_KWARGS, 256),
    "dsac, AttentionPolicy": (DSAC, "AttentionPolicy", False, None, DSAC_KWARGS, 256),
    "dsac, MlpPolicy [128, 128]": (DSAC, "MlpPolicy", False, dict(net_arch=[128, 128]), DSAC_KWARGS, 256),
}


def measure(name: str, steps: int, updates: int, learn_steps: int) -> tuple[float, float, float]:
    """
    Milliseconds per environment step (acting included) and per gradient update of configuration ``name``, and
    environment steps per second through ``learn()`` at one update per step.
    """
    algo, policy, with_filter, policy_kwargs, kwargs, batch_size = CONFIGS[name]
    env = gym.make(ENV_ID)
    if with_filter:
        env = HOCBFSafetyFilter(env, mode="usdc")
    model = algo(policy, env, learning_starts=steps, batch_size=batch_size, policy_kwargs=policy_kwargs, seed=0, **kwargs)
    start = time.perf_counter()
    callback = SafetyFilterCallback() if with_filter else None
    model.learn(steps, callback=callback)
    per_step = (time.perf_counter() - start) / steps
    model.train(2, batch_size)  # warm-up
    start = time.perf_counter()
    model.train(updates, batch_size)
    per_update = (time.perf_counter() - start) / updates
    start = time.perf_counter()
    model.learn(learn_steps, callback=callback, reset_num_timesteps=False)  # past learning_starts: updates run
    return 1e3 * per_step, 1e3 * per_update, learn_steps / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=400)
    parser.add_argument("--updates", type=int, default=20)
    parser.add_argument("--learn-steps", type=int, default=200)
    parser.add_argument("--configs", nargs="+", default=list(CONFIGS), choices=list(CONFIGS))
    args = parser.parse_args()
    th.set_num_threads(1)
    register_envs()
    print(
        "| configuration | batch | env step + act (ms) | update (ms) | 100k steps at 1 / 0.5 updates per step (h) "
        "| learn() at 1 update per step (steps/s) |"
    )
    print("|---|---|---|---|---|---|")
    for name in args.configs:
        step_ms, update_ms, learn_rate = measure(name, args.steps, args.updates, args.learn_steps)
        hours = [1e5 * (step_ms + ratio * update_ms) / 3.6e6 for ratio in (1.0, 0.5)]
        batch = CONFIGS[name][5]
        print(
            f"| {name} | {batch} | {step_ms:.1f} | {update_ms:.1f} | {hours[0]:.1f} / {hours[1]:.1f} | {learn_rate:.1f} |",
            flush=True,
        )


if __name__ == "__main__":
    main()
