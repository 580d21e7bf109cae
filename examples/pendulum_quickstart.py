"""Quickstart on ``Pendulum-v1``: a short USDC training (no safety filter) that saves a zip, reloads it and prints
the evaluation return and the uncertainty of the reloaded model.

    python examples/pendulum_quickstart.py --steps 2000
"""

from __future__ import annotations

import argparse
from pathlib import Path

import gymnasium as gym
import torch as th
from stable_baselines3.common.evaluation import evaluate_policy

from sb3_usdc import USDC


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=2000, help="environment steps of training")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("runs/usdc_pendulum.zip"), help="where to save the model")
    parser.add_argument("--eval-episodes", type=int, default=5)
    args = parser.parse_args(argv)
    th.set_num_threads(2)

    env = gym.make("Pendulum-v1")
    model = USDC(
        "MlpPolicy",
        env,
        learning_rate=1e-3,
        learning_starts=200,
        batch_size=128,
        policy_kwargs=dict(net_arch=[64, 64]),
        seed=args.seed,
        verbose=0,
    )
    model.learn(total_timesteps=args.steps, progress_bar=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    model.save(args.out)

    loaded = USDC.load(args.out)
    mean_return, std_return = evaluate_policy(
        loaded, gym.make("Pendulum-v1"), n_eval_episodes=args.eval_episodes, deterministic=True
    )
    estimate = loaded.predict_uncertainty(env.reset(seed=args.seed)[0])
    print(f"saved {args.out} after {args.steps} steps; reloaded model: mean return {mean_return:.1f} +/- {std_return:.1f}")
    print(
        f"uncertainty at a start state: sigma_EU {estimate.sigma_eu[0]:.3f}, sigma_AU {estimate.sigma_au[0]:.3f}, "
        f"sigma_JU {estimate.sigma_ju[0]:.3f} (percentile {estimate.ju_percentile[0]:.2f})"
    )


if __name__ == "__main__":
    main()
