"""A model census episode (left, usdc): the last 2 s of the car that hits the ego, relative to its route."""

import sys

import numpy as np

from benchmarks.collision_census import colliding_vehicle
from sb3_usdc.envs.traffic import CIRCLE_OFFSETS
from sb3_usdc.evaluate import load_model, make_test_env

model = load_model("sb3_usdc/data/usdc_intersection.zip", "usdc")
env = make_test_env(sys.argv[2] if len(sys.argv) > 2 else "left", "usdc", model, {"policy_frequency": 10})
obs, _ = env.reset(seed=int(sys.argv[1]))
base = env.unwrapped
hist, done = [], False
while not done:
    obs, _, te, tr, info = env.step(model.predict(obs, deterministic=True)[0])
    done = te or tr
    ego = base.vehicle
    ec = ego.position + CIRCLE_OFFSETS[:, None] * ego.direction
    rows = {}
    for v in base.road.vehicles:
        if v is ego or getattr(v, "route_key", None) not in base.junction.paths:
            continue
        p = base.junction.paths[v.route_key]
        a, lat, _ = p.project(ec)
        va, vl, _ = p.project(v.position + CIRCLE_OFFSETS[:, None] * v.direction)
        k = int(np.argmin(np.abs(lat)))
        rows[id(v)] = (
            v.route_key[1],
            lat[k],
            a[k] - p.box_entry,
            p.box_exit - p.box_entry,
            vl[np.argmax(np.abs(vl))],
            va[1] - p.box_entry,
            v.speed,
            base.road.traffic.leader(v),
        )
    hist.append((base.time, ego.speed, rows))
other = colliding_vehicle(base)
print("outcome crashed", info["crashed"], "other", other and other.route_key)
for t, es, rows in hist[-25:]:
    if other is not None and id(other) in rows:
        r = rows[id(other)]
        print(
            f"t {t:.1f} ego v {es:.1f} | car {r[0]} ego-circle lat {r[1]:+.2f} at arc {r[2]:.1f} (box 0-{r[3]:.1f}) "
            f"car dev {r[4]:+.2f} car arc {r[5]:.1f} v {r[6]:.1f} leader {r[7]}"
        )
