"""
The speed targets of issue 22, for the code on ``PYTHONPATH`` and, with ``--before PATH``, for the package of another
checkout (e.g. a worktree of the commit before a change) in the same process, interleaved round by round: that
package is copied to a temporary folder as ``sb3_usdc_before`` (every ``sb3_usdc`` name in it renamed, its
environment id too), so that both load side by side and every round hits both with the same load.

* ``grad``: ms per gradient step, one thread, process CPU clock, median of ``--rounds`` interleaved rounds of
  ``--updates`` steps: SAC MlpPolicy [256, 256] and USDC MlpPolicy [256, 256] on Pendulum-v1, USDC AttentionPolicy on
  random observations of the intersection layout (as ``benchmarks/update_speed.py``), batch 256;
* ``learn``: environment steps per second through ``learn()`` at one update per step (CPU clock), USDC
  AttentionPolicy on the intersection without and behind the filter (mode ``usdc``), after ``--warmup`` random steps,
  median of ``--learn-rounds`` interleaved rounds of ``--learn-steps`` steps; and the ensemble-critic evaluations per
  control step on the action path (filter and ``_store_transition``: ``QuantileEnsembleCritic.predict_quantiles``
  calls) and, where the code can reuse the features of an observation, the features extractor's passes among them
  (``predict_features``);
* ``levers``: ms per gradient step (as ``grad``, this code only) of the USDC AttentionPolicy with one change each that
  is *not* bit-identical (other sizes, a shared extractor, SAC's own update with the same attention network): what
  the targets would take, for deciding; none of them is a default.

Usage::

    OMP_NUM_THREADS=1 python benchmarks/speed_targets.py [--before ../wt_before] [--parts grad learn] [--rounds 5]
"""

from __future__ import annotations

import argparse
import importlib
import os
import re
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path
from types import ModuleType

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3 import SAC
from update_speed import BATCH, NET, LayoutEnv, fill

import sb3_usdc

clock = time.process_time


def load_before(checkout: Path) -> ModuleType:
    """The ``sb3_usdc`` package of ``checkout``, imported as ``sb3_usdc_before`` from a renamed temporary copy."""
    folder = Path(tempfile.mkdtemp(prefix="speed_targets_"))
    copy = folder / "sb3_usdc_before"
    shutil.copytree(checkout / "sb3_usdc", copy, ignore=shutil.ignore_patterns("__pycache__"))
    for path in copy.rglob("*.py"):
        path.write_text(re.sub(r"\bsb3_usdc\b", "sb3_usdc_before", path.read_text()))
    sys.path.insert(0, str(folder))
    return importlib.import_module("sb3_usdc_before")


def submodule(package: ModuleType, name: str) -> ModuleType:
    """``package.name`` (e.g. ``"safety"``), imported."""
    return importlib.import_module(f"{package.__name__}.{name}")


#: the keyword arguments of every timed model
COMMON = dict(batch_size=BATCH, learning_starts=0, buffer_size=20_000, seed=0, device="cpu")
#: the anchor of the gradient-step targets
SAC_MLP = "SAC MlpPolicy [256, 256]"


def sac_mlp() -> dict[str, object]:
    """The anchor model, under its name :data:`SAC_MLP`."""
    return {SAC_MLP: SAC("MlpPolicy", gym.make("Pendulum-v1"), policy_kwargs=NET, **COMMON)}


def gradient_models(packages: dict[str, ModuleType]) -> dict[str, object]:
    """The models of the gradient-step targets."""
    models = sac_mlp()
    for code, package in packages.items():
        models[f"{code}: USDC MlpPolicy [256, 256]"] = package.USDC(
            "MlpPolicy", gym.make("Pendulum-v1"), policy_kwargs=NET, **COMMON
        )
        models[f"{code}: USDC AttentionPolicy"] = package.USDC("AttentionPolicy", LayoutEnv(), **COMMON)
    return models


def gradient_steps(packages: dict[str, ModuleType], rounds: int, updates: int) -> dict[str, float]:
    """Median ms per gradient step of each model (interleaved rounds)."""
    return timed_steps(gradient_models(packages), rounds, updates)


#: ``levers``: row name -> (algorithm, policy_kwargs, algorithm kwargs)
LEVERS: dict[str, tuple[str, dict, dict]] = {
    "USDC AttentionPolicy (default)": ("USDC", {}, {}),
    "USDC, 3 members": ("USDC", {}, dict(n_critics=3)),
    "USDC, no LayerNorm": ("USDC", dict(critic_layer_norm=False, features_extractor_kwargs=dict(layer_norm=False)), {}),
    "USDC, no priors": ("USDC", {}, dict(prior_scale=0.0)),
    "USDC, heads [64, 64]": ("USDC", dict(net_arch=[64, 64]), {}),
    "USDC, extractor shared by actor and critic": ("USDC", dict(share_features_extractor=True), {}),
    "USDC, 16 quantiles": ("USDC", {}, dict(n_quantiles=16)),
    "SAC, the same attention network (compact, heads [128, 128])": ("SAC", {}, {}),
}


def lever_steps(rounds: int, updates: int) -> dict[str, float]:
    """Median ms per gradient step of each ``LEVERS`` row and of SAC MlpPolicy [256, 256] (interleaved rounds)."""
    from sb3_usdc.common.attention import IntersectionAttentionExtractor
    from sb3_usdc.common.policies import AttentionQuantileEnsemblePolicy

    models = sac_mlp()
    compact = AttentionQuantileEnsemblePolicy.compact_kwargs
    for name, (algorithm, policy_kwargs, kwargs) in LEVERS.items():
        if algorithm == "SAC":
            policy_kwargs = dict(
                net_arch=compact["net_arch"],
                features_extractor_class=IntersectionAttentionExtractor,
                features_extractor_kwargs=compact["features_extractor_kwargs"],
            )
            models[name] = SAC("MlpPolicy", LayoutEnv(), policy_kwargs=policy_kwargs, **COMMON)
        else:
            models[name] = sb3_usdc.USDC("AttentionPolicy", LayoutEnv(), policy_kwargs=policy_kwargs, **kwargs, **COMMON)
    return timed_steps(models, rounds, updates)


def timed_steps(models: dict[str, object], rounds: int, updates: int) -> dict[str, float]:
    """Median ms per gradient step of each model, in interleaved rounds of ``updates`` steps (after a warm-up)."""
    for model in models.values():
        fill(model)
        model.train(gradient_steps=3, batch_size=BATCH)  # warm-up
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


def learn_model(package: ModuleType, with_filter: bool, warmup: int):
    """A USDC AttentionPolicy model of ``package`` past its random warm-up, and its callback."""
    envs, safety = submodule(package, "envs"), submodule(package, "safety")
    envs.register_envs()
    env = gym.make(envs.ENV_ID)
    if with_filter:
        env = safety.HOCBFSafetyFilter(env, mode="usdc")
    model = package.USDC("AttentionPolicy", env, learning_starts=warmup, seed=0, device="cpu")
    callback = safety.SafetyFilterCallback() if with_filter else None
    model.learn(warmup, callback=callback)
    model.train(2, model.batch_size)  # warm-up
    return model, callback


def learn_rates(packages: dict[str, ModuleType], rounds: int, warmup: int, steps: int) -> dict[str, dict[str, float]]:
    """Median steps/s through ``learn()`` per (code, filter) and the critic calls per step on the action path."""
    counters = {}
    for code, package in packages.items():
        critic = submodule(package, "common.policies").QuantileEnsembleCritic
        # every evaluation on the action path runs predict_quantiles (the heads, and the features where none are
        # given); code that can reuse features counts its extractor passes in predict_features
        counters[code] = {"critic evaluations / step": Counter(critic, "predict_quantiles")}
        if hasattr(critic, "predict_features"):
            counters[code]["extractor passes / step"] = Counter(critic, "predict_features")
    runs = {
        (code, with_filter): learn_model(package, with_filter, warmup)
        for code, package in packages.items()
        for with_filter in (False, True)
    }
    rates: dict[tuple[str, bool], list[float]] = {key: [] for key in runs}
    calls: dict[tuple[str, bool], dict[str, int]] = {key: {name: 0 for name in counters[key[0]]} for key in runs}
    for _ in range(rounds):
        for (code, with_filter), (model, callback) in runs.items():
            before = {name: counter.calls for name, counter in counters[code].items()}
            start = clock()
            model.learn(steps, callback=callback, reset_num_timesteps=False)
            rates[(code, with_filter)].append(steps / (clock() - start))
            for name, counter in counters[code].items():
                calls[(code, with_filter)][name] += counter.calls - before[name]
    return {
        f"{code}: learn(), USDC AttentionPolicy, {'filter' if with_filter else 'no filter'}": {
            "steps/s": statistics.median(rates[(code, with_filter)]),
            **{name: count / (rounds * steps) for name, count in calls[(code, with_filter)].items()},
        }
        for code, with_filter in runs
    }


def print_ratios(ms: dict[str, float]) -> None:
    """One Markdown row per model: ms per gradient step and its ratio to :data:`SAC_MLP`."""
    for name, value in ms.items():
        print(f"| {name} | {value:.1f} ms | {value / ms[SAC_MLP]:.2f}x SAC |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--before", type=Path, help="a checkout whose sb3_usdc package is timed beside this one")
    parser.add_argument("--parts", nargs="+", choices=["grad", "learn", "levers"], default=["grad", "learn"])
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--updates", type=int, default=20, help="gradient steps per round")
    parser.add_argument("--warmup", type=int, default=300, help="random steps before learn() updates (not timed)")
    parser.add_argument("--learn-rounds", type=int, default=3)
    parser.add_argument("--learn-steps", type=int, default=100, help="learn() steps per round")
    args = parser.parse_args()
    th.set_num_threads(1)
    np.random.seed(0)
    packages = {"after": sb3_usdc} if args.before is None else {"before": load_before(args.before), "after": sb3_usdc}
    print(f"torch {th.__version__}; load average {os.getloadavg()[0]:.2f} at the start")
    if "grad" in args.parts:
        ms = gradient_steps(packages, args.rounds, args.updates)
        print_ratios(ms)
    if "levers" in args.parts:
        print_ratios(lever_steps(args.rounds, args.updates))
    if "learn" in args.parts:
        for name, result in learn_rates(packages, args.learn_rounds, args.warmup, args.learn_steps).items():
            print(f"| {name} | {' | '.join(f'{key} {value:.2f}' for key, value in result.items())} |")
    print(f"load average {os.getloadavg()[0]:.2f} at the end", flush=True)


if __name__ == "__main__":
    main()
