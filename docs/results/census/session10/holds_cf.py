"""Counterfactual at the held waiting steps of filter-held frozen episodes: had the ego gone now at full throttle along
its route (LaneFollower 14 m/s, gain 10, no yielding, no filter), would it have collided within 8 s? With the critics'
vote (E31) that the wrapper would hold there. Usage: python holds_cf.py TASK MODE SEEDS EVERY OUT.json"""

import copy
import json
import sys
from collections import Counter

import numpy as np

from benchmarks.collision_census import FULL_THROTTLE_SPEED, HOLD_MARGIN
from sb3_usdc.envs.drivers import LaneFollower
from sb3_usdc.evaluate import load_model, make_test_env
from sb3_usdc.safety.filter import critic_vote

task, mode, seeds, every = sys.argv[1], sys.argv[2], [int(s) for s in sys.argv[3].split(",")], int(sys.argv[4])
model = load_model("sb3_usdc/data/usdc_intersection.zip", "usdc")
env = make_test_env(task, mode, model, {"policy_frequency": 10})
total = Counter()
samples = []
for seed in seeds:
    obs, info = env.reset(seed=seed)
    done, k, c = False, 0, Counter()
    while not done:
        action, _ = model.predict(obs, deterministic=True)
        base = env.unwrapped
        speed = float(base.vehicle.speed)
        snapshot = copy.deepcopy(base) if speed < 1.0 else None
        last_obs = obs
        obs, _, term, trunc, info = env.step(action)
        done = term or trunc
        s = info["safety"]
        held = s["executed"].startswith("cbf") and float(s["executed_action"][0]) < float(s["rl_action"][0]) - HOLD_MARGIN
        if held and snapshot is not None:
            c["held waiting"] += 1
            if c["held waiting"] % every == 1 or every == 1:
                c["sampled"] += 1
                cf = copy.deepcopy(snapshot)

                class Shim:
                    unwrapped = cf

                driver = LaneFollower(Shim(), speed=FULL_THROTTLE_SPEED, gain=10.0)
                cobs = None
                for _ in range(80):
                    a, _ = driver.predict(cobs, deterministic=True)
                    cobs, _, t2, tr2, i2 = cf.step(a)
                    if t2 or tr2:
                        break
                c["go crashes"] += bool(i2["crashed"])
                c["go arrives"] += bool(i2["arrived"])
                est = env._estimator()
                e_rl = est.evaluate(last_obs, np.asarray(s["rl_action"], np.float32)[None])
                e_cbf = est.evaluate(last_obs, np.asarray(s["cbf_action"], np.float32)[None])
                share, use_rl = critic_vote(np.asarray(e_rl.cvar[0]), np.asarray(e_cbf.cvar[0]), float(e_rl.ju_percentile[0]))
                samples.append(
                    {
                        "seed": seed,
                        "crash": bool(i2["crashed"]),
                        "arrive": bool(i2["arrived"]),
                        "vote_share": float(share),
                        "use_rl": bool(use_rl),
                        "p": float(e_rl.ju_percentile[0]),
                        "cvar_gap": float(np.mean(e_rl.cvar[0]) - np.mean(e_cbf.cvar[0])),
                        "sigma_eu": float(e_rl.sigma_eu[0]),
                        "stage": s["stage"],
                    }
                )
        k += 1
    total.update(c)
    print(seed, info["arrived"], info["crashed"], dict(c), flush=True)
print("TOTAL", json.dumps(dict(total)))
json.dump(samples, open(sys.argv[5], "w"), indent=0)


def auroc(pos, neg):
    pos, neg = np.asarray(pos), np.asarray(neg)
    return (
        float((pos[:, None] > neg[None]).mean() + 0.5 * (pos[:, None] == neg[None]).mean())
        if len(pos) and len(neg)
        else float("nan")
    )


arr = [x for x in samples if x["arrive"]]
crs = [x for x in samples if x["crash"]]
for key in ("vote_share", "cvar_gap", "sigma_eu"):
    print(
        key,
        "AUROC arrive vs crash",
        round(auroc([x[key] for x in arr], [x[key] for x in crs]), 3),
        "mean arrive",
        round(float(np.mean([x[key] for x in arr])), 3),
        "mean crash",
        round(float(np.mean([x[key] for x in crs])), 3),
    )
print(
    "vote would release: arrive",
    sum(x["use_rl"] for x in arr),
    "/",
    len(arr),
    " crash",
    sum(x["use_rl"] for x in crs),
    "/",
    len(crs),
)
