"""
Latency of the HOCBF safety filter: per-QP time of both back-ends, the whole filter step, and env steps/s.

Scenes come from the intersection environment (``sb3_usdc/Intersection-v0``, rolled out under the filter in mode
``"direct"`` with a random policy) and from random synthetic scenes. The environments of the steps/s table are stepped
in turn, one step each with the same actions and in a random order, so that the machine's load hits them alike.
Prints Markdown tables.

Mode ``"usdc"`` uses an untrained default-size USDC model whose running uncertainty buffers are full and, as in
training, get one new value per step (outside the timings). ``--estimator`` adds the uncertainty estimator as it
was before its lean evaluation (:class:`LegacyEstimator`) and before the critic's inference path
(:class:`ModuleCriticEstimator`: the critic's module forward), both kept here as the "before" of those changes: the
time of one ``evaluate`` call of each and of the critic alone, and the env with the filter in mode ``"usdc"`` with
each estimator.

Usage::

    python benchmarks/filter_speed.py --steps 300
    python benchmarks/filter_speed.py --steps 300 --no-env   # synthetic scenes only
    python benchmarks/filter_speed.py --steps 300 --estimator   # with the estimators before their changes
    python benchmarks/filter_speed.py --steps 300 --constraints paper   # the paper's rows instead of our path rows
"""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Callable
from functools import partial
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th

from sb3_usdc.common.quantiles import member_cvar
from sb3_usdc.common.uncertainty import (
    RunningBuffer,
    UncertaintyEstimate,
    UncertaintyEstimator,
    UncertaintyTracker,
    aleatoric_uncertainty,
    critic_actions,
    epistemic_uncertainty,
    joint_uncertainty,
)
from sb3_usdc.safety import HOCBFSafetyFilter, SafetyFilter
from sb3_usdc.safety.constraints import linearize_rows, normalize_rows, select_pairs
from sb3_usdc.safety.synthetic import random_scenes
from sb3_usdc.safety.wrapper import one_torch_thread
from sb3_usdc.scene import Scene

# (label, wrapper mode or None for the bare env, back-end, estimator class); "usdc" adds the critic calls of an
# (untrained) USDC model
ENV_CONFIGS = [
    ("no filter", None, None, None),
    ("direct, fast", "direct", "fast", None),
    ("direct, cvxpy", "direct", "cvxpy", None),
    ("usdc, fast", "usdc", "fast", UncertaintyEstimator),
]


def legacy_stats(buffer: RunningBuffer) -> tuple[float, float]:
    """``RunningBuffer.stats`` before its cache: recomputed at every call."""
    if len(buffer) < 2:
        return 0.0, float("inf")
    data = buffer.values[: len(buffer)]
    return float(data.mean()), float(data.std())


class LegacyEstimator(UncertaintyEstimator):
    """
    :class:`~sb3_usdc.common.uncertainty.UncertaintyEstimator` before its lean evaluation: the policy's device looked
    up and the CVaR weights built at every call, the statistics in torch with three device-to-host copies, the
    running statistics recomputed at every call.
    """

    @th.no_grad()
    def quantiles(self, observations: Any, actions: np.ndarray) -> th.Tensor:
        obs_tensor, _ = self.policy.obs_to_tensor(observations)
        scaled = self.policy.scale_action(np.asarray(actions, dtype=np.float32).reshape(len(actions), -1))
        act_tensor = th.as_tensor(scaled, device=self.policy.device, dtype=th.float32)
        return self.policy.critic(obs_tensor, act_tensor)

    def evaluate_batch(self, observations: Any, actions: np.ndarray) -> UncertaintyEstimate:
        quantiles = self.quantiles(observations, actions)
        cvar = member_cvar(quantiles, self.cvar_beta)
        sigma_eu = epistemic_uncertainty(cvar).cpu().numpy().astype(np.float64)
        sigma_au = aleatoric_uncertainty(quantiles).cpu().numpy().astype(np.float64)
        tracker = self.tracker
        sigma_ju = joint_uncertainty(sigma_au, sigma_eu, legacy_stats(tracker.au), legacy_stats(tracker.eu))
        data = tracker.ju.values[: len(tracker.ju)]
        percentile = (
            np.count_nonzero(data <= sigma_ju[:, None], axis=1) / len(data) if len(data) else np.full(sigma_ju.shape, 0.5)
        )
        return UncertaintyEstimate(
            cvar=cvar.cpu().numpy().astype(np.float64),
            sigma_eu=sigma_eu,
            sigma_au=sigma_au,
            sigma_ju=sigma_ju,
            ju_percentile=percentile,
        )


class ModuleCriticEstimator(UncertaintyEstimator):
    """The current estimator with the critic's module forward instead of its inference path ``predict_quantiles``."""

    @th.inference_mode()
    def quantiles(self, observations: Any, actions: np.ndarray) -> th.Tensor:
        scaled = th.as_tensor(critic_actions(self.policy, actions), device=self.device, dtype=th.float32)
        return self.policy.critic(self._obs_tensor(observations), scaled)


def filled_tracker(size: int, rng: np.random.Generator) -> UncertaintyTracker:
    """Running buffers holding ``size`` values (as after ``size`` collected steps)."""
    tracker = UncertaintyTracker(size)
    tracker.update(rng.uniform(0, 1, size), rng.uniform(0, 1, size))
    return tracker


def usdc_estimator(
    env: gym.Env, estimator_class: type[UncertaintyEstimator], rng: np.random.Generator
) -> UncertaintyEstimator:
    """The estimator of an untrained default-size USDC model (seed 0) with full running buffers."""
    from sb3_usdc.usdc import USDC

    model = USDC("MlpPolicy", env, seed=0)
    return estimator_class(model.policy, filled_tracker(model.uncertainty_buffer_size, rng), model.cvar_beta)


def env_scenes(n: int, seed: int = 0) -> tuple[list[Scene], list[np.ndarray]]:
    """Scenes and observations met along filtered (mode ``"direct"``) random-policy rollouts of the intersection
    environment."""
    from sb3_usdc.envs import ENV_ID, register_envs

    register_envs()
    env = HOCBFSafetyFilter(gym.make(ENV_ID), mode="direct")
    obs, _ = env.reset(seed=seed)
    env.action_space.seed(seed)
    scenes, observations = [], []
    for _ in range(n):
        scenes.append(env.unwrapped.scene())
        observations.append(obs)
        obs, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            obs, _ = env.reset()
    return scenes, observations


def timed(fn: Callable[[], object]) -> tuple[float, float]:
    """Wall-clock and CPU seconds of one call (CPU time is less affected by other processes on the machine)."""
    wall, cpu = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - wall, time.process_time() - cpu


def percentiles(samples: list[tuple[float, float]]) -> str:
    """``p50 | p99 | mean CPU`` in microseconds."""
    values = np.asarray(samples) * 1e6
    return f"{np.percentile(values[:, 0], 50):8.1f} | {np.percentile(values[:, 0], 99):8.1f} | {values[:, 1].mean():8.1f}"


def binding_problem(
    scene: Scene, u_rl: np.ndarray, reference: SafetyFilter
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
    """
    The hard QP ``(A, b, lo, hi, target)`` of ``scene`` for the physical action ``u_rl``, with the rows as
    ``reference`` builds them (linearised at the clipped ``u_rl``, normalised, plain margin ``W(0)``); None where the
    scene gives no rows or ``u_rl`` already meets them.
    """
    low, high = reference.qp_box(scene)
    target = np.clip(np.array([u_rl[0], np.tan(u_rl[1])]), low, high)
    pairs = select_pairs(scene, reference.n_obstacles, reference.n_boundary)
    if len(pairs) == 0:
        return None
    matrix, rhs = linearize_rows(scene.ego_state, pairs, target, scene.wheelbase, scene.dt, reference.decay)
    matrix, rhs, norms = normalize_rows(matrix, rhs)
    rhs = rhs + reference.margin(scene.dt, 0.0) / norms
    if np.all(matrix @ target >= rhs):
        return None
    return matrix, rhs, low, high, target


def qp_latency(scenes: list[Scene], u_rl: np.ndarray) -> dict[str, list[tuple[float, float]]]:
    """
    Time of one hard-QP solve per back-end on every scene where the rows bind, split by feasibility, and of one
    soft solve (the ladder's next stage: steering of ``u_RL``, ``a_min <= a <= a_RL``) where the hard QP is
    infeasible. The paper's rows (E24-E27), whose QPs :func:`binding_problem` builds.
    """
    reference = SafetyFilter(constraints="paper")
    filters = {name: SafetyFilter(constraints="paper", backend=name) for name in ("fast", "cvxpy")}
    backends = {name: flt.backend for name, flt in filters.items()}
    times: dict[str, list[tuple[float, float]]] = {}
    for scene in scenes:
        problem = binding_problem(scene, u_rl, reference)
        if problem is None:
            continue
        matrix, rhs, low, high, target = problem
        for name, backend in backends.items():
            status = backend.solve(matrix, rhs, low, high, target).status  # warm-up (cvxpy builds its problem once)
            key = f"{name}, {'feasible' if status in ('optimal', 'inaccurate') else 'infeasible'}"
            times.setdefault(key, []).append(timed(partial(backend.solve, matrix, rhs, low, high, target)))
        if backends["fast"].solve(matrix, rhs, low, high, target).status == "infeasible":
            soft_low = np.array([low[0], target[1]])
            for name, flt in filters.items():
                solve = partial(flt.ladder.soft_backend.solve_soft, matrix, rhs, soft_low, target, target)
                solve()
                times.setdefault(f"{name}, soft stage", []).append(timed(solve))
    return times


def filter_latency(
    scenes: list[Scene], u_rl: np.ndarray, backend: str, constraints: str = "path"
) -> tuple[list[tuple[float, float]], dict[str, int]]:
    """Whole :meth:`SafetyFilter.solve` (rows + QP ladder) per scene, and the stages used."""
    flt = SafetyFilter(backend=backend, constraints=constraints)
    flt.solve(scenes[0], u_rl)
    times, stages = [], {}
    for scene in scenes:
        times.append(timed(partial(flt.solve, scene, u_rl)))
        stage = flt.solve(scene, u_rl).stage
        stages[stage] = stages.get(stage, 0) + 1
    return times, stages


def estimator_latency(observations: list[np.ndarray], u_rl: np.ndarray) -> dict[str, list[tuple[float, float]]]:
    """
    One ``evaluate(observation, [u_RL])`` of :class:`LegacyEstimator`, :class:`ModuleCriticEstimator` and the current
    estimator, and the critic alone (module forward, ``predict_quantiles``), called in turn on every observation, on
    one torch thread (as the filter does). All share the policy and running buffers, which get one new value before
    every observation (outside the timings), as in training.
    """
    from sb3_usdc.envs import ENV_ID

    rng = np.random.default_rng(0)
    after = usdc_estimator(gym.make(ENV_ID), UncertaintyEstimator, rng)
    estimators = {
        "before lean evaluation (LegacyEstimator)": LegacyEstimator(after.policy, after.tracker, after.cvar_beta),
        "module critic forward (ModuleCriticEstimator)": ModuleCriticEstimator(after.policy, after.tracker, after.cvar_beta),
        "current (predict_quantiles)": after,
    }
    actions = u_rl[None].astype(np.float32)
    scaled = th.as_tensor(critic_actions(after.policy, actions))
    critic = after.policy.critic

    def module_forward(observation: np.ndarray) -> None:
        with th.inference_mode():
            critic(th.as_tensor(observation[None]), scaled)

    def predict_quantiles(observation: np.ndarray) -> None:
        critic.predict_quantiles(th.as_tensor(observation[None]), scaled)

    calls = {f"evaluate(s, [u_RL]), {name}": partial(e.evaluate, actions=actions) for name, e in estimators.items()}
    calls.update({"critic alone, module forward": module_forward, "critic alone, predict_quantiles": predict_quantiles})
    times: dict[str, list[tuple[float, float]]] = {name: [] for name in calls}
    with one_torch_thread():
        for call in calls.values():
            call(observations[0])
        for observation in observations:
            after.tracker.update(rng.uniform(0, 1, 1), rng.uniform(0, 1, 1))
            for name, call in calls.items():
                times[name].append(timed(partial(call, observation)))
    return times


def steps_per_second(
    make_envs: dict[str, Callable[[], gym.Env]], n_steps: int, seed: int = 0
) -> dict[str, tuple[float, list[float]]]:
    """
    Env steps/s under a random policy, and the wrapper's filter_time per step (if filtered), of every environment;
    they are stepped in turn, one step each, with the same actions, in a new random order at every step (so that no
    environment always follows the same one, e.g. the cvxpy back-end, which leaves the caches cold). Filters in mode
    ``"usdc"`` add one value to their running buffers after every step, outside the time, the same sequence for each
    (filters with the same critic then take the same decisions: their filter times are paired step by step).
    """
    envs = {label: make_env() for label, make_env in make_envs.items()}
    for env in envs.values():
        env.reset(seed=seed)
        env.action_space.seed(seed)
    labels = list(envs)
    order_rng = np.random.default_rng(seed + 1)
    tracker_rngs = {label: np.random.default_rng(seed) for label in labels}
    elapsed = dict.fromkeys(labels, 0.0)
    filter_times: dict[str, list[float]] = {label: [] for label in labels}
    for _ in range(n_steps):
        for index in order_rng.permutation(len(labels)):
            label = labels[index]
            env = envs[label]
            start = time.perf_counter()
            _, _, terminated, truncated, info = env.step(env.action_space.sample())
            if terminated or truncated:
                env.reset()
            elapsed[label] += time.perf_counter() - start
            if "safety" in info:
                filter_times[label].append(info["safety"]["filter_time"])
            if isinstance(env, HOCBFSafetyFilter) and env.estimator is not None:
                rng = tracker_rngs[label]
                env.estimator.tracker.update(rng.uniform(0, 1, 1), rng.uniform(0, 1, 1))
    return {label: (n_steps / elapsed[label], filter_times[label]) for label in labels}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=300, help="scenes / env steps per measurement")
    parser.add_argument("--no-env", action="store_true", help="synthetic scenes only")
    parser.add_argument("--estimator", action="store_true", help="add the uncertainty estimators before their speed-ups")
    parser.add_argument("--constraints", choices=("paper", "path"), default="path", help="the filter's constraint set")
    parser.add_argument(
        "--torch-threads", type=int, default=2, help="torch threads of the process (the filter's critic calls use one)"
    )
    args = parser.parse_args()
    th.set_num_threads(args.torch_threads)  # as a training process would; the wrapper scopes its critic calls to 1
    u_rl = np.array([3.0, 0.0])  # full throttle, straight: the filter has work to do

    sources = {"synthetic": random_scenes(args.steps)}
    if not args.no_env:
        sources["intersection"], observations = env_scenes(args.steps)

    load = ", ".join(f"{x:.1f}" for x in os.getloadavg())
    print(
        f"{os.cpu_count()} cores, load average {load}, torch threads {args.torch_threads}, constraints "
        f"{args.constraints!r} (wall-clock times)\n"
    )
    print("| scenes | what | n | p50 (us) | p99 (us) | mean CPU (us) |\n|---|---|---|---|---|---|")
    for source, scenes in sources.items():
        for name, samples in qp_latency(scenes, u_rl).items():
            kind = "one soft QP" if name.endswith("soft stage") else "one hard QP"
            print(f"| {source} | {kind}, {name.removesuffix(', soft stage')} | {len(samples)} | {percentiles(samples)} |")
        for backend in ("fast", "cvxpy"):
            samples, stages = filter_latency(scenes, u_rl, backend, args.constraints)
            print(f"| {source} | filter step (rows + ladder), {backend} | {len(samples)} | {percentiles(samples)} |")
        print(f"| {source} | stages ({backend}) | {stages} | | | |")

    if args.no_env:
        return
    from sb3_usdc.envs import ENV_ID

    configs = list(ENV_CONFIGS)
    if args.estimator:
        print("\n| estimator | n | p50 (us) | p99 (us) | mean CPU (us) |\n|---|---|---|---|---|")
        for name, samples in estimator_latency(observations, u_rl).items():
            print(f"| {name} | {len(samples)} | {percentiles(samples)} |")
        configs.append(("usdc, fast, module critic forward", "usdc", "fast", ModuleCriticEstimator))
        configs.append(("usdc, fast, before lean evaluation", "usdc", "fast", LegacyEstimator))

    def make_env(mode: str | None, backend: str | None, estimator_class: type[UncertaintyEstimator] | None) -> gym.Env:
        env = gym.make(ENV_ID)
        if mode is None:
            return env
        env = HOCBFSafetyFilter(env, mode=mode, backend=backend, constraints=args.constraints)
        if estimator_class is not None:
            env.set_safety_estimator(usdc_estimator(env, estimator_class, np.random.default_rng(0)))
        return env

    results = steps_per_second({label: partial(make_env, *config) for label, *config in configs}, args.steps)
    print("\n| env | steps/s | filter_time p50 (us) | filter_time p99 (us) | filter share of a step (p50) |")
    print("|---|---|---|---|---|")
    for label, (rate, filter_times) in results.items():
        if filter_times:
            p50, p99 = np.percentile(filter_times, [50, 99]) * 1e6
            print(f"| {label} | {rate:.1f} | {p50:8.1f} | {p99:8.1f} | {100 * p50 * 1e-6 * rate:.1f} % |")
        else:
            print(f"| {label} | {rate:.1f} | - | - | - |")
    # the environments take the same actions in the same scenes, step by step: per-step differences are paired
    current = np.asarray(results["usdc, fast"][1])
    for label, (_, filter_times) in results.items():
        if label.startswith("usdc, fast, "):
            difference = (np.asarray(filter_times) - current) * 1e6
            median, mean = np.median(difference), difference.mean()
            print(f"\nfilter_time per step, {label} minus usdc, fast: median {median:.1f} us, mean {mean:.1f} us")


if __name__ == "__main__":
    main()
