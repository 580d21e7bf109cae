"""
Trace the failures of a model's right turns in mode ``usdc`` at 10 Hz (seeds 10000-10019): per failed episode, the
last 8 steps as (stage, executed label, vote share, p, u_RL, u_CBF, speed).

    python docs/results/scratch/usdc_mlp_filter_cost/diagnosis/trace_right_turn.py MODEL [MODE]
"""

import collections
import sys

import numpy as np

from sb3_usdc.evaluate import load_model, make_test_env

model = load_model(sys.argv[1], "usdc")
env = make_test_env("right", sys.argv[2] if len(sys.argv) > 2 else "usdc", model)
labels = collections.Counter()
for seed in range(10000, 10020):
    obs, info = env.reset(seed=seed)
    steps, done = [], False
    while not done:
        action, _ = model.predict(obs, deterministic=True)
        obs, _, terminated, truncated, info = env.step(action)
        s = info["safety"]
        row = (s["stage"], s["executed"], round(s["vote_share"], 2), round(s["p"], 2))
        steps.append((*row, np.round(s["rl_action"], 2), np.round(s["cbf_action"], 2), round(info["speed"], 1)))
        done = terminated or truncated
    outcome = "success" if info.get("arrived") else "frozen"
    if info.get("crashed"):
        outcome = "offroad" if info.get("offroad") else "crash"
    print(seed, outcome, len(steps), dict(collections.Counter(x[1] for x in steps)))
    if outcome in ("offroad", "crash"):
        for x in steps[-8:]:
            print("   ", x)
        labels.update(x[1] for x in steps[-10:])
print("last 10 steps of the failures:", dict(labels))
