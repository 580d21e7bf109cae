"""
The speed targets of issue 22 in one run, for the code on ``PYTHONPATH`` (run it on the code before and after, back to
back or alternating, and compare within a machine and a load).

* ``grad``: ms per gradient step, one thread, process CPU clock, median of ``--rounds`` interleaved rounds of
  ``--updates`` steps: SAC MlpPolicy [256, 256] and USDC MlpPolicy [256, 256] on Pendulum-v1, USDC AttentionPolicy on
  random observations of the intersection layout (as ``benchmarks/update_speed.py``), batch 256;
* ``learn``: environment steps per second through ``learn()`` at one update per step, USDC AttentionPolicy on the
  intersection without and behind the filter (mode ``usdc``), after ``--warmup`` random steps, CPU clock; and the
  ensemble-critic evaluations per control step on the action path (filter and ``_store_transition``:
  ``QuantileEnsembleCritic.predict_quantiles`` calls) and, where the code can reuse the features of an observation,
  the features extractor's passes among them (``predict_features``).

Usage::

    OMP_NUM_THREADS=1 python benchmarks/speed_targets.py [--parts grad learn] [--rounds 5] [--learn-steps 300]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3 import SAC
from update_speed import BATCH, NET, LayoutEnv, fill

from sb3_usdc import USDC
from sb3_usdc.common.policies import QuantileEnsembleCritic
from sb3_usdc.envs import ENV_ID, register_envs
from sb3_usdc.safety import HOCBFSafetyFilter, SafetyFilterCallback

clock = time.process_time


def gradient_models() -> dict[str, object]:
    """The three models of the gradient-step targets, their buffers filled with the same random transitions."""
    common = dict(batch_size=BATCH, learning_starts=0, buffer_size=20_000, seed=0, device="cpu")
    models = {
        "SAC MlpPolicy [256, 256]": SAC("MlpPolicy", gym.make("Pendulum-v1"), policy_kwargs=NET, **common),
        "USDC MlpPolicy [256, 256]": USDC("MlpPolicy", gym.make("Pendulum-v1"), policy_kwargs=NET, **common),
        "USDC AttentionPolicy": USDC("AttentionPolicy", LayoutEnv(), **common),
    }
    for model in models.values():
        fill(model)
        model.train(gradient_steps=3, batch_size=BATCH)  # warm-up
    return models


def gradient_steps(rounds: int, updates: int) -> dict[str, float]:
    """Median ms per gradient step of each model."""
    models = gradient_models()
    times: dict[str, list[float]] = {name: [] for name in models}
    for _ in range(rounds):
        for name, model in models.items():
            start = clock()
            model.train(gradient_steps=updates, batch_size=BATCH)
            times[name].append((clock() - start) / updates * 1e3)
    return {name: statistics.median(values) for name, values in times.items()}


class Counter:
    """Counts calls of ``owner.name`` (patched for the whole process)."""

    def __init__(self, owner: type, name: str):
        self.calls = 0
        function = getattr(owner, name)

        def counted(*args, **kwargs):
            self.calls += 1
            return function(*args, **kwargs)

        setattr(owner, name, counted)


def learn_rate(with_filter: bool, warmup: int, steps: int, counters: dict[str, Counter]) -> dict[str, float]:
    """Steps/s through ``learn()`` at one update per step, and the critic calls per step on the action path."""
    env = gym.make(ENV_ID)
    if with_filter:
        env = HOCBFSafetyFilter(env, mode="usdc")
    model = USDC("AttentionPolicy", env, learning_starts=warmup, seed=0, device="cpu")
    callback = SafetyFilterCallback() if with_filter else None
    model.learn(warmup, callback=callback)
    model.train(2, model.batch_size)  # warm-up
    for counter in counters.values():
        counter.calls = 0
    start = clock()
    model.learn(steps, callback=callback, reset_num_timesteps=False)
    rate = steps / (clock() - start)
    return {"steps/s": rate, **{name: counter.calls / steps for name, counter in counters.items()}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--parts", nargs="+", choices=["grad", "learn"], default=["grad", "learn"])
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--updates", type=int, default=20, help="gradient steps per round")
    parser.add_argument("--warmup", type=int, default=300, help="random steps before learn() updates (not timed)")
    parser.add_argument("--learn-steps", type=int, default=300)
    parser.add_argument("--label", default=os.environ.get("PYTHONPATH", ""), help="what the rows are called")
    args = parser.parse_args()
    th.set_num_threads(1)
    np.random.seed(0)
    print(f"code {args.label}; torch {th.__version__}; load average {os.getloadavg()[0]:.2f} at the start")
    if "grad" in args.parts:
        ms = gradient_steps(args.rounds, args.updates)
        sac = ms["SAC MlpPolicy [256, 256]"]
        for name, value in ms.items():
            print(f"| {args.label} | {name} | {value:.1f} ms | {value / sac:.2f}x SAC |")
    if "learn" in args.parts:
        register_envs()
        # every evaluation on the action path runs predict_quantiles (heads, and the features where none are given);
        # code that can reuse features counts its extractor passes in predict_features
        counters = {"critic evaluations / step": Counter(QuantileEnsembleCritic, "predict_quantiles")}
        if hasattr(QuantileEnsembleCritic, "predict_features"):
            counters["extractor passes / step"] = Counter(QuantileEnsembleCritic, "predict_features")
        for with_filter in (False, True):
            result = learn_rate(with_filter, args.warmup, args.learn_steps, counters)
            cells = " | ".join(f"{name} {value:.2f}" for name, value in result.items())
            print(f"| {args.label} | learn(), USDC AttentionPolicy, {'filter' if with_filter else 'no filter'} | {cells} |")
    print(f"load average {os.getloadavg()[0]:.2f} at the end", flush=True)


if __name__ == "__main__":
    main()
