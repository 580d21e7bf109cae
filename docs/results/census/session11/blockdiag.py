"""Census episodes (model, usdc): which turning cars stop for the ego only because of the widened test, and on which
side of their route the ego stands (inside or outside of the curve)."""

import sys
from collections import Counter

import numpy as np

from sb3_usdc.envs.perception import curvature
from sb3_usdc.envs.traffic import CIRCLE_OFFSETS, PATH_HALF_WIDTH
from sb3_usdc.evaluate import load_model, make_test_env

model = load_model("sb3_usdc/data/usdc_intersection.zip", "usdc")
env = make_test_env("left", "usdc", model, {"policy_frequency": 10})
sides = Counter()
for seed in map(int, sys.argv[1:]):
    obs, _ = env.reset(seed=seed)
    base = env.unwrapped
    done, t = False, 0
    while not done:
        action, _ = model.predict(obs, deterministic=True)
        obs, _, te, tr, info = env.step(action)
        done = te or tr
        t += 1
        ego = base.vehicle
        ec = ego.position + CIRCLE_OFFSETS[:, None] * ego.direction
        for v in base.road.vehicles:
            if v is ego or getattr(v, "route_key", None) not in base.junction.paths:
                continue
            p = base.junction.paths[v.route_key]
            if not p.turning:
                continue
            arcs, lat, _ = p.project(ec)
            varc = p.project(v.position[None])[0][0]
            m = p.tracking_margin(arcs)
            ahead = arcs > varc
            new = ahead & (np.abs(lat) >= PATH_HALF_WIDTH) & (np.abs(lat) < PATH_HALF_WIDTH + m)
            old = ahead & (np.abs(lat) < PATH_HALF_WIDTH)
            if new.any() and not old.any():
                k = np.flatnonzero(new)[0]
                side = "inside" if np.sign(lat[k]) == np.sign(curvature(p, float(arcs[k]))) else "outside"
                sides[side] += 1
                if v.speed < 0.5:
                    sides[side + " (car stopped)"] += 1
                if t % 20 == 0:
                    print(seed, t, v.route_key[1], f"lat {lat[k]:+.2f} side {side} car v {v.speed:.1f} ego v {ego.speed:.1f}")
    print(seed, "end", info["arrived"], info["crashed"], info["frozen"])
print(sides)
