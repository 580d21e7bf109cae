"""Right-turn collisions of lever (f) seed 0 in mode usdc at 10 Hz: what the filter and the vote did before each."""
import collections
import sys

import numpy as np

from sb3_usdc.evaluate import load_model, make_test_env

model = load_model(sys.argv[1], "usdc")
mode = sys.argv[2] if len(sys.argv) > 2 else "usdc"
env = make_test_env("right", mode, model)
labels = collections.Counter()
for seed in range(10000, 10020):
    obs, info = env.reset(seed=seed)
    steps, done = [], False
    while not done:
        action, _ = model.predict(obs, deterministic=True)
        obs, r, term, trunc, info = env.step(action)
        s = info["safety"]
        steps.append((s["stage"], s["executed"], round(s["vote_share"], 2), round(s["p"], 2), np.round(s["rl_action"], 2), np.round(s["cbf_action"], 2), round(info["speed"], 1)))
        done = term or trunc
    outcome = "success" if info.get("arrived") else ("offroad" if info.get("offroad") else ("crash" if info.get("crashed") else "frozen"))
    exec_counts = collections.Counter(x[1] for x in steps)
    print(seed, outcome, len(steps), dict(exec_counts))
    if outcome in ("offroad", "crash"):
        for x in steps[-8:]:
            print("   ", x)
        labels.update(x[1] for x in steps[-10:])
print("last 10 steps of the failures:", dict(labels))
