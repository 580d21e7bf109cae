"""Learning check: USDC (no safety filter) and SAC on Pendulum-v1, same budget, seeds and hyper-parameters.

Each run trains for ``--steps`` environment steps (one gradient step each), saves its model to
``<output>/learning_pendulum/<algo>_seed<seed>.zip`` (a run without its zip crashed or is still going), then
evaluates it on 10 deterministic episodes of a fresh ``Monitor``-wrapped env. Prints a markdown table per seed
and a summary, and writes ``<output>/learning_pendulum.json`` after every run.

Pass criterion (issue 2): USDC's mean evaluation return >= -250 for at least 2 of 3 seeds.

Hyper-parameters follow rl-zoo3's SAC ``Pendulum-v1`` entry (learning_rate 1e-3, every other value SB3's SAC
default: batch 256, learning_starts 100, tau 0.005, gamma 0.99, automatic entropy), for both algorithms.
``net_arch=[64, 64]`` instead of the default [256, 256]: Pendulum's 3-D observation needs no more, and it makes
the 5-member USDC update several times cheaper on CPU. USDC keeps its own defaults (5 x 32 quantiles, CVaR 0.25,
priors 1.0, bootstrap 0.8).

    python benchmarks/learning_pendulum.py [--seeds 0 1 2] [--steps 20000] [--algos usdc sac] [--threads 1]
"""

from __future__ import annotations

import argparse
import copy
import json
import platform
import statistics
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_usdc import USDC

ENV_ID = "Pendulum-v1"
ALGOS = {"usdc": USDC, "sac": SAC}
HYPERPARAMS: dict[str, Any] = dict(learning_rate=1e-3, policy_kwargs=dict(net_arch=[64, 64]))
THRESHOLD = -250.0
N_EVAL_EPISODES = 10
EVAL_SEED_OFFSET = 10_000
DEFAULT_OUTPUT = Path(__file__).resolve().parent / "results"


def train_and_evaluate(algo: str, seed: int, steps: int, checkpoint_dir: Path) -> dict[str, Any]:
    """
    Train one model, save it, evaluate it with ``N_EVAL_EPISODES`` deterministic episodes.

    :param algo: a key of ``ALGOS``
    :param seed: seed of the model and of its training env (the evaluation env gets ``seed + EVAL_SEED_OFFSET``)
    :param steps: environment steps
    :param checkpoint_dir: where the zip goes
    :return: the run's record (algorithm, seed, steps, mean/std return, episode returns, train time, zip path)
    """
    start = time.perf_counter()
    # a copy: SB3 writes into policy_kwargs
    model = ALGOS[algo]("MlpPolicy", ENV_ID, seed=seed, device="cpu", **copy.deepcopy(HYPERPARAMS))
    model.learn(total_timesteps=steps)
    train_s = time.perf_counter() - start
    checkpoint_dir.mkdir(parents=True, exist_ok=True)
    path = checkpoint_dir / f"{algo}_seed{seed}.zip"
    model.save(path)

    eval_env = DummyVecEnv([lambda: Monitor(gym.make(ENV_ID))])
    eval_env.seed(seed + EVAL_SEED_OFFSET)
    returns, _ = evaluate_policy(
        model, eval_env, n_eval_episodes=N_EVAL_EPISODES, deterministic=True, return_episode_rewards=True
    )
    eval_env.close()
    return dict(
        algo=algo,
        seed=seed,
        steps=steps,
        mean_return=float(statistics.fmean(returns)),
        std_return=float(statistics.pstdev(returns)),
        episode_returns=[float(r) for r in returns],
        train_s=train_s,
        checkpoint=str(path),
    )


def passes(runs: list[dict[str, Any]], algo: str = "usdc") -> int:
    """Number of ``algo``'s runs whose mean evaluation return reaches ``THRESHOLD``."""
    return sum(run["mean_return"] >= THRESHOLD for run in runs if run["algo"] == algo)


def markdown_tables(runs: list[dict[str, Any]]) -> str:
    """Per-seed table and per-algorithm summary of the finished runs."""
    lines = ["| algorithm | seed | mean return (10 ep.) | std | train time (min) |", "|---|---|---|---|---|"]
    for run in runs:
        returns = f"{run['mean_return']:.1f} | {run['std_return']:.1f}"
        lines.append(f"| {run['algo']} | {run['seed']} | {returns} | {run['train_s'] / 60:.1f} |")
    lines += ["", f"| algorithm | runs | mean of means | min | max | seeds >= {THRESHOLD:g} |", "|---|---|---|---|---|---|"]
    for algo in dict.fromkeys(run["algo"] for run in runs):
        means = [run["mean_return"] for run in runs if run["algo"] == algo]
        lines.append(
            f"| {algo} | {len(means)} | {statistics.fmean(means):.1f} | {min(means):.1f} | {max(means):.1f} "
            f"| {passes(runs, algo)}/{len(means)} |"
        )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--steps", type=int, default=20_000)
    parser.add_argument("--algos", nargs="+", choices=list(ALGOS), default=list(ALGOS))
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--output", type=Path, default=DEFAULT_OUTPUT, help="folder of the JSON and the checkpoints")
    args = parser.parse_args()
    th.set_num_threads(args.threads)

    result_file = args.output / "learning_pendulum.json"
    header = dict(
        env=ENV_ID,
        hyperparams=HYPERPARAMS,
        threshold=THRESHOLD,
        n_eval_episodes=N_EVAL_EPISODES,
        torch=th.__version__,
        threads=args.threads,
        machine=platform.platform(),
    )
    runs: list[dict[str, Any]] = []
    for seed in args.seeds:
        for algo in args.algos:
            run = train_and_evaluate(algo, seed, args.steps, args.output / "learning_pendulum")
            runs.append(run)
            print(
                f"{algo} seed {seed}: {run['mean_return']:.1f} +/- {run['std_return']:.1f}, {run['train_s']:.0f} s", flush=True
            )
            args.output.mkdir(parents=True, exist_ok=True)
            result_file.write_text(json.dumps({**header, "runs": runs}, indent=2))

    print(f"\n{ENV_ID}, {args.steps} steps, {N_EVAL_EPISODES} deterministic evaluation episodes per run\n")
    print(markdown_tables(runs))
    if "usdc" in args.algos:
        n_usdc = sum(run["algo"] == "usdc" for run in runs)
        print(f"\nUSDC: {passes(runs)}/{n_usdc} seeds reach {THRESHOLD:g} (criterion: at least 2 of 3)")
    print(f"results: {result_file}")


if __name__ == "__main__":
    main()
