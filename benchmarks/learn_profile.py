"""
Where a ``learn()`` step's time goes: USDC with its AttentionPolicy on the intersection, with and without the filter.

Each configuration collects ``--warmup`` random steps (``learning_starts``, not timed), then runs ``learn()`` for
``--steps`` steps at one gradient update per step with manual timers around the parts of a step (each timer counts
its own time only: time inside a nested timer goes to the nested one). On the action path: the policy acting, the
environment's own step, the scene, the filter's rows, its QP ladder (and the solves within it), the critic calls
(``QuantileEnsembleCritic.predict_quantiles`` and ``predict_features``, counted), the numpy uncertainty maths, the
running buffers and the replay ``add``; in the update: replay sampling, the actor's and the critics' forward passes,
the quantile loss, the backward passes, the optimisers, the target update; "rest" is what no timer covers (SB3's loop,
logging, callbacks).

One torch thread. ``--clock cpu`` (default) times the process's CPU time: on a shared machine this is the time the
step itself took. The script runs on any version of the package that has the timed functions (pass the code to
time with ``PYTHONPATH``): a missing one is reported and skipped.

Usage::

    OMP_NUM_THREADS=1 python benchmarks/learn_profile.py [--steps 300] [--warmup 300] [--clock cpu]
"""

from __future__ import annotations

import argparse
import functools
import time
from collections import defaultdict
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import torch as th

import sb3_usdc.dsac.dsac as dsac_module
from sb3_usdc import USDC
from sb3_usdc.common.policies import QuantileEnsembleCritic
from sb3_usdc.common.uncertainty import UncertaintyEstimator, UncertaintyTracker
from sb3_usdc.envs import ENV_ID, register_envs
from sb3_usdc.safety import HOCBFSafetyFilter, SafetyFilterCallback
from sb3_usdc.safety.filter import SafetyFilter
from sb3_usdc.safety.ladder import InfeasibilityLadder
from sb3_usdc.safety.qp import ExactQP, ExactSoftQP

CLOCKS = {"wall": time.perf_counter, "cpu": time.process_time}


class Timers:
    """Exclusive time and call count per label: a timer running inside another pauses the outer one."""

    def __init__(self, clock: Callable[[], float]):
        self.clock = clock
        self.seconds: dict[str, float] = defaultdict(float)
        self.calls: dict[str, int] = defaultdict(int)
        self._stack: list[tuple[str, float]] = []

    def wrap(self, label: str, function: Callable) -> Callable:
        @functools.wraps(function)
        def timed(*args: Any, **kwargs: Any) -> Any:
            now = self.clock()
            if self._stack:
                outer, since = self._stack[-1]
                self.seconds[outer] += now - since
            self._stack.append((label, now))
            try:
                return function(*args, **kwargs)
            finally:
                end = self.clock()
                self.seconds[label] += end - self._stack.pop()[1]
                self.calls[label] += 1
                if self._stack:
                    self._stack[-1] = (self._stack[-1][0], end)

        return timed

    def patch(self, owner: Any, name: str, label: str) -> None:
        """Time ``owner.name`` (a class, module or instance attribute) under ``label``; skipped where it is missing."""
        if not hasattr(owner, name):
            print(f"(no {getattr(owner, '__name__', type(owner).__name__)}.{name} in this code: not timed)")
            return
        setattr(owner, name, self.wrap(label, getattr(owner, name)))


# (owner, attribute, label) patched for the whole run (classes and modules)
GLOBAL_PATCHES = [
    (QuantileEnsembleCritic, "predict_quantiles", "critic calls (action path)"),
    (QuantileEnsembleCritic, "predict_features", "critic extractor (action path)"),
    (UncertaintyEstimator, "evaluate_batch", "uncertainty maths (numpy)"),
    (UncertaintyTracker, "update", "uncertainty tracking"),
    (HOCBFSafetyFilter, "action", "filter (rest)"),
    (SafetyFilter, "_rows", "filter rows"),
    (InfeasibilityLadder, "run", "QP ladder (rest)"),
    (ExactQP, "solve", "QP solves"),
    (ExactSoftQP, "solve_soft", "QP solves"),
    (dsac_module, "masked_quantile_huber_loss", "quantile loss (forward)"),
    (dsac_module, "polyak_update", "target update"),
    (th.Tensor, "backward", "backward"),
]
COUNTED = ["critic calls (action path)", "critic extractor (action path)"]
LABELS = [
    "environment step",
    "scene",
    "filter rows",
    "QP solves",
    "QP ladder (rest)",
    "filter (rest)",
    "policy acting",
    "critic calls (action path)",
    "critic extractor (action path)",
    "uncertainty maths (numpy)",
    "uncertainty tracking",
    "replay add",
    "replay sampling",
    "actor forward",
    "critic forward",
    "target critic forward",
    "quantile loss (forward)",
    "backward",
    "optimiser",
    "target update",
    "update (rest)",
    "rest",
]


def profile(with_filter: bool, steps: int, warmup: int, timers: Timers) -> tuple[float, dict[str, float]]:
    """Seconds of ``steps`` timed ``learn()`` steps and the seconds per label."""
    env = gym.make(ENV_ID)
    if with_filter:
        env = HOCBFSafetyFilter(env, mode="usdc")
    model = USDC("AttentionPolicy", env, learning_starts=warmup, seed=0, device="cpu")
    callback = SafetyFilterCallback() if with_filter else None
    model.learn(warmup, callback=callback)
    unwrapped = env.unwrapped
    timers.patch(unwrapped, "step", "environment step")
    timers.patch(unwrapped, "scene", "scene")
    timers.patch(model, "_sample_action", "policy acting")
    timers.patch(model.replay_buffer, "add", "replay add")
    timers.patch(model.replay_buffer, "sample", "replay sampling")
    timers.patch(model.actor, "action_log_prob", "actor forward")
    timers.patch(model.critic, "forward", "critic forward")
    timers.patch(model.critic, "actor_forward", "critic forward")  # the actor step's (before: forward)
    timers.patch(model.critic_target, "forward", "target critic forward")
    for optimizer in (model.actor.optimizer, model.critic.optimizer, model.ent_coef_optimizer):
        timers.patch(optimizer, "step", "optimiser")
        timers.patch(optimizer, "zero_grad", "optimiser")
    timers.patch(model, "train", "update (rest)")
    timers.seconds.clear()
    timers.calls.clear()
    start = timers.clock()
    model.learn(steps, callback=callback, reset_num_timesteps=False)
    total = timers.clock() - start
    seconds = dict(timers.seconds)
    seconds["rest"] = total - sum(seconds.values())
    return total, seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=300, help="timed learn() steps per configuration")
    parser.add_argument("--warmup", type=int, default=300, help="random steps before the updates start (not timed)")
    parser.add_argument("--clock", choices=list(CLOCKS), default="cpu")
    args = parser.parse_args()
    th.set_num_threads(1)
    register_envs()
    timers = Timers(CLOCKS[args.clock])
    for owner, name, label in GLOBAL_PATCHES:
        timers.patch(owner, name, label)
    results, calls = {}, {}
    for with_filter in (False, True):
        results[with_filter] = profile(with_filter, args.steps, args.warmup, timers)
        calls[with_filter] = {label: timers.calls[label] / args.steps for label in COUNTED}
    print(f"\nUSDC AttentionPolicy, {args.steps} learn() steps at 1 update per step, 1 thread, {args.clock} clock")
    print("\n| part of a learn() step | no filter: ms / step | share | filter (usdc): ms / step | share |")
    print("|---|---|---|---|---|")
    for label in LABELS:
        cells = []
        for with_filter in (False, True):
            total, seconds = results[with_filter]
            value = seconds.get(label, 0.0)
            cells.append(f"{1e3 * value / args.steps:.2f} | {value / total:.0%}")
        print(f"| {label} | {' | '.join(cells)} |")
    totals = [results[flag][0] for flag in (False, True)]
    print(f"| **total** | {1e3 * totals[0] / args.steps:.2f} | | {1e3 * totals[1] / args.steps:.2f} | |")
    print(f"| steps/s | {args.steps / totals[0]:.1f} | | {args.steps / totals[1]:.1f} | |")
    for label in COUNTED:
        print(f"| {label}: calls per step | {calls[False][label]:.2f} | | {calls[True][label]:.2f} | |")
    print(
        "\n`predict_quantiles` (critic calls) runs the features extractor itself (before issue 22: always), unless it is"
        " given the features of a `predict_features` call (critic extractor), which is then timed apart."
    )


if __name__ == "__main__":
    main()
