"""The main job on its embedded defaults: ``python -m sb3_usdc``.

A short USDC training on the unsignalized intersection (``sb3_usdc/Intersection-v0``, random tasks, policy at 5 Hz)
with the HOCBF safety filter in ``usdc`` mode, wired to the model by :class:`~sb3_usdc.safety.SafetyFilterCallback`;
it saves the zip, then evaluates it on the three tasks (policy at 10 Hz, filter on) and prints the paper's Table I
rows for it. The defaults finish in about 5 minutes on 2 CPU cores; a result worth reading needs far longer
training (``examples/`` and ``docs/results/``).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import gymnasium as gym
import torch as th
from stable_baselines3.common.monitor import Monitor

from sb3_usdc import USDC
from sb3_usdc.envs import ENV_ID, register_envs
from sb3_usdc.evaluate import evaluate_model
from sb3_usdc.evaluation import aggregate_seeds, format_table, table_rows, write_results
from sb3_usdc.safety import HOCBFSafetyFilter, SafetyFilterCallback


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=5000, help="training environment steps (5 Hz)")
    parser.add_argument("--episodes", type=int, default=10, help="test episodes per task (10 Hz)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("runs/usdc_intersection.zip"), help="where to save the model")
    parser.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch threads (default 1: small networks gain little from more, and extra threads spin against other "
        "processes on a loaded machine; use more only on idle cores)",
    )
    args = parser.parse_args(argv)
    th.set_num_threads(args.threads)
    register_envs()

    env = HOCBFSafetyFilter(Monitor(gym.make(ENV_ID, config={"task": "random", "policy_frequency": 5})), mode="usdc")
    model = USDC(
        "MlpPolicy",
        env,
        learning_starts=min(1000, args.steps // 2),
        batch_size=128,
        buffer_size=100_000,
        policy_kwargs=dict(net_arch=[128, 128]),
        seed=args.seed,
    )
    start = time.perf_counter()
    model.learn(total_timesteps=args.steps, callback=SafetyFilterCallback(), progress_bar=True)
    train_time = time.perf_counter() - start
    args.out.parent.mkdir(parents=True, exist_ok=True)
    model.save(args.out)
    print(f"trained {args.steps} steps in {train_time / 60:.1f} min, saved {args.out}")

    loaded = USDC.load(args.out, device="cpu", buffer_size=1)
    results = evaluate_model(loaded, args.episodes, seed=10_000, filter_mode="usdc")
    table = aggregate_seeds([table_rows(results)])
    name = f"USDC ({args.steps} steps)"
    write_results(args.out.with_suffix(""), {str(args.out): results}, {"name": name, "n_seeds": 1, "table": table})
    print(format_table({name: table}, {name: 1}))


if __name__ == "__main__":
    main()
