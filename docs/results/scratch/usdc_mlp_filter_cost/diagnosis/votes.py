"""
What the critic vote (E31) did in a model's test episodes: votes held, won by u_RL, won by u_RL with a minority of the
critics (share <= 0.5, passing only because p, the percentile of sigma_JU, is lower), and what each episode ended in.

    python docs/results/scratch/usdc_mlp_filter_cost/diagnosis/votes.py MODEL --task right --episodes 20 --seed 10000

Deterministic, 10 Hz, the test's seeds (10000 +) and environment (``sb3_usdc.evaluate.make_test_env``), mode ``usdc``.
"""

import argparse
import collections

from sb3_usdc.evaluate import load_model, make_test_env


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("model")
    parser.add_argument("--task", default="right")
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--seed", type=int, default=10000)
    args = parser.parse_args()
    model = load_model(args.model, "usdc")
    env = make_test_env(args.task, "usdc", model)
    totals = {outcome: collections.Counter() for outcome in ("success", "frozen", "offroad", "collision")}
    episodes = collections.Counter()
    for seed in range(args.seed, args.seed + args.episodes):
        obs, info = env.reset(seed=seed)
        counts, done = collections.Counter(), False
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            obs, _, terminated, truncated, info = env.step(action)
            safety = info["safety"]
            counts["steps"] += 1
            counts["intervened"] += bool(safety["intervened"])
            if safety["vote_share"] == safety["vote_share"]:  # a vote was held (not NaN)
                counts["votes"] += 1
                if safety["executed"] == "rl-unsafe":
                    counts["won by u_RL"] += 1
                    counts["won by u_RL, share <= 0.5"] += safety["vote_share"] <= 0.5
            done = terminated or truncated
        outcome = "success" if info.get("arrived") else "frozen"
        if info.get("crashed"):
            outcome = "offroad" if info.get("offroad") else "collision"
        episodes[outcome] += 1
        totals[outcome].update(counts)
    keys = ("steps", "intervened", "votes", "won by u_RL", "won by u_RL, share <= 0.5")
    print(f"{args.model}, task {args.task}, {args.episodes} episodes from seed {args.seed}, mode usdc, 10 Hz\n")
    print("| outcome | episodes | " + " | ".join(f"{k} (per episode)" for k in keys) + " |")
    print("|---" * (len(keys) + 2) + "|")
    for outcome, counts in totals.items():
        n = episodes[outcome]
        if n:
            print(f"| {outcome} | {n} | " + " | ".join(f"{counts[k] / n:.1f}" for k in keys) + " |")


if __name__ == "__main__":
    main()
