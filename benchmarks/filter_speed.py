"""
Latency of the HOCBF safety filter: per-QP time of both back-ends, the whole filter step, and env steps/s.

Scenes come from the intersection environment (``sb3_usdc/Intersection-v0``, rolled out under the filter in mode
``"direct"`` with a random policy) and from random synthetic scenes. Prints Markdown tables.

Usage::

    python benchmarks/filter_speed.py --steps 300
    python benchmarks/filter_speed.py --steps 300 --no-env   # synthetic scenes only
"""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Callable
from functools import partial

import gymnasium as gym
import numpy as np

from sb3_usdc.safety import HOCBFSafetyFilter, SafetyFilter, attach_model
from sb3_usdc.safety.constraints import linearize_rows, normalize_rows, select_pairs
from sb3_usdc.safety.scene import Scene
from sb3_usdc.safety.synthetic import SyntheticSceneEnv

# (label, wrapper mode or None for the bare env, back-end); "usdc" adds the critic calls of an (untrained) USDC model
ENV_CONFIGS = [
    ("no filter", None, None),
    ("direct, fast", "direct", "fast"),
    ("direct, cvxpy", "direct", "cvxpy"),
    ("usdc, fast", "usdc", "fast"),
]


def synthetic_scenes(n: int, seed: int = 0) -> list[Scene]:
    """Random scenes: the ego at 4-10 m/s among 1-5 vehicles within 30 m, a kerb 2-4 m to the left."""
    rng = np.random.default_rng(seed)
    scenes = []
    for _ in range(n):
        n_vehicles = int(rng.integers(1, 6))
        vehicles = np.column_stack(
            [rng.uniform(5, 30, n_vehicles), rng.uniform(-12, 12, n_vehicles), rng.uniform(-np.pi, np.pi, n_vehicles)]
        )
        vehicles = np.column_stack([vehicles, rng.uniform(0, 9, n_vehicles)])
        env = SyntheticSceneEnv(ego_state=(0.0, 0.0, rng.uniform(4, 10), 0.0), vehicles=vehicles, kerb_y=rng.uniform(2, 4))
        scenes.append(env.scene())
    return scenes


def env_scenes(n: int, seed: int = 0) -> tuple[list[Scene], gym.Env]:
    """Scenes met along filtered (mode ``"direct"``) random-policy rollouts of the intersection environment."""
    from sb3_usdc.envs import ENV_ID, register_envs

    register_envs()
    env = HOCBFSafetyFilter(gym.make(ENV_ID), mode="direct")
    env.reset(seed=seed)
    env.action_space.seed(seed)
    scenes = []
    for _ in range(n):
        scenes.append(env.unwrapped.scene())
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            env.reset()
    return scenes, env


def timed(fn: Callable[[], object]) -> tuple[float, float]:
    """Wall-clock and CPU seconds of one call (CPU time is less affected by other processes on the machine)."""
    wall, cpu = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - wall, time.process_time() - cpu


def percentiles(samples: list[tuple[float, float]]) -> str:
    """``p50 | p99 | mean CPU`` in microseconds."""
    values = np.asarray(samples) * 1e6
    return f"{np.percentile(values[:, 0], 50):8.1f} | {np.percentile(values[:, 0], 99):8.1f} | {values[:, 1].mean():8.1f}"


def qp_latency(scenes: list[Scene], u_rl: np.ndarray) -> dict[str, list[tuple[float, float]]]:
    """
    Time of one hard-QP solve per back-end on every scene where the rows bind, split by feasibility, and of one
    soft solve (the ladder's next stage: steering of ``u_RL``, ``a_min <= a <= a_RL``) where the hard QP is
    infeasible.
    """
    reference = SafetyFilter()
    filters = {name: SafetyFilter(backend=name) for name in ("fast", "cvxpy")}
    backends = {name: flt.backend for name, flt in filters.items()}
    times: dict[str, list[tuple[float, float]]] = {}
    for scene in scenes:
        low, high = reference.qp_box(scene)
        target = np.clip(np.array([u_rl[0], np.tan(u_rl[1])]), low, high)
        pairs = select_pairs(scene, reference.n_obstacles, reference.n_boundary)
        if len(pairs) == 0:
            continue
        matrix, rhs = linearize_rows(scene.ego_state, pairs, target, scene.wheelbase, scene.dt, reference.decay)
        matrix, rhs, norms = normalize_rows(matrix, rhs)
        rhs = rhs + reference.margin(scene.dt, 0.0) / norms
        if np.all(matrix @ target >= rhs):
            continue
        for name, backend in backends.items():
            status = backend.solve(matrix, rhs, low, high, target).status  # warm-up (cvxpy builds its problem once)
            key = f"{name}, {'feasible' if status in ('optimal', 'inaccurate') else 'infeasible'}"
            times.setdefault(key, []).append(timed(partial(backend.solve, matrix, rhs, low, high, target)))
        if backends["fast"].solve(matrix, rhs, low, high, target).status == "infeasible":
            soft_low = np.array([low[0], target[1]])
            for name, flt in filters.items():
                solve = partial(flt.soft_backend.solve_soft, matrix, rhs, soft_low, target, target)
                solve()
                times.setdefault(f"{name}, soft stage", []).append(timed(solve))
    return times


def filter_latency(scenes: list[Scene], u_rl: np.ndarray, backend: str) -> tuple[list[tuple[float, float]], dict[str, int]]:
    """Whole :meth:`SafetyFilter.solve` (rows + QP ladder) per scene, and the stages used."""
    flt = SafetyFilter(backend=backend)
    flt.solve(scenes[0], u_rl)
    times, stages = [], {}
    for scene in scenes:
        times.append(timed(partial(flt.solve, scene, u_rl)))
        stage = flt.solve(scene, u_rl).stage
        stages[stage] = stages.get(stage, 0) + 1
    return times, stages


def steps_per_second(make_env: Callable[[], gym.Env], n_steps: int, seed: int = 0) -> tuple[float, list[float]]:
    """Env steps/s under a random policy, and the wrapper's filter_time per step (if filtered)."""
    env = make_env()
    env.reset(seed=seed)
    env.action_space.seed(seed)
    filter_times = []
    start = time.perf_counter()
    for _ in range(n_steps):
        _, _, terminated, truncated, info = env.step(env.action_space.sample())
        if "safety" in info:
            filter_times.append(info["safety"]["filter_time"])
        if terminated or truncated:
            env.reset()
    return n_steps / (time.perf_counter() - start), filter_times


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=300, help="scenes / env steps per measurement")
    parser.add_argument("--no-env", action="store_true", help="synthetic scenes only")
    parser.add_argument(
        "--torch-threads", type=int, default=2, help="torch threads of the process (the filter's critic calls use one)"
    )
    args = parser.parse_args()
    import torch as th

    th.set_num_threads(args.torch_threads)  # as a training process would; the wrapper scopes its critic calls to 1
    u_rl = np.array([3.0, 0.0])  # full throttle, straight: the filter has work to do

    sources = {"synthetic": synthetic_scenes(args.steps)}
    if not args.no_env:
        sources["intersection"] = env_scenes(args.steps)[0]

    load = ", ".join(f"{x:.1f}" for x in os.getloadavg())
    print(f"{os.cpu_count()} cores, load average {load}, torch threads {args.torch_threads} (wall-clock times)\n")
    print("| scenes | what | n | p50 (us) | p99 (us) | mean CPU (us) |\n|---|---|---|---|---|---|")
    for source, scenes in sources.items():
        for name, samples in qp_latency(scenes, u_rl).items():
            kind = "one soft QP" if name.endswith("soft stage") else "one hard QP"
            print(f"| {source} | {kind}, {name.removesuffix(', soft stage')} | {len(samples)} | {percentiles(samples)} |")
        for backend in ("fast", "cvxpy"):
            samples, stages = filter_latency(scenes, u_rl, backend)
            print(f"| {source} | filter step (rows + ladder), {backend} | {len(samples)} | {percentiles(samples)} |")
        print(f"| {source} | stages ({backend}) | {stages} | | | |")

    if args.no_env:
        return
    from sb3_usdc.envs import ENV_ID

    print("\n| env | steps/s | filter_time p50 (us) | filter_time p99 (us) | filter share of a step (p50) |")
    print("|---|---|---|---|---|")
    for label, mode, backend in ENV_CONFIGS:

        def make_env(mode: str | None = mode, backend: str | None = backend) -> gym.Env:
            env = gym.make(ENV_ID)
            if mode is None:
                return env
            env = HOCBFSafetyFilter(env, mode=mode, backend=backend)
            if mode == "usdc":
                from sb3_usdc.usdc import USDC

                attach_model(env, USDC("MlpPolicy", env, seed=0))
            return env

        rate, filter_times = steps_per_second(make_env, args.steps)
        if filter_times:
            p50, p99 = np.percentile(filter_times, [50, 99]) * 1e6
            print(f"| {label} | {rate:.1f} | {p50:8.1f} | {p99:8.1f} | {100 * p50 * 1e-6 * rate:.1f} % |")
        else:
            print(f"| {label} | {rate:.1f} | - | - | - |")


if __name__ == "__main__":
    main()
