"""Replay the hits of a stops JSON (`PYTHONPATH=<repo> python hitdiag.py stops.json`): the ego circle nearest the
hitting car's route and that car's own circles' deviation from it, over its last 15 steps."""

import json
import sys

import numpy as np

from benchmarks.collision_census import colliding_vehicle
from sb3_usdc.envs.drivers import LaneFollower
from sb3_usdc.envs.perception import curvature
from sb3_usdc.envs.traffic import CIRCLE_OFFSETS
from sb3_usdc.evaluate import make_test_env

d = json.load(open(sys.argv[1]))
for task in ("left", "straight", "right"):
    env = make_test_env(task, "off", None, {"policy_frequency": 10})
    driver = LaneFollower(env)
    for h in d[task]["hits"]:
        env.reset(seed=h["seed"])
        base = env.unwrapped
        driver.stop_at = h["stop_arc"] + driver.path.box_entry
        driver.lateral_offset = h["offset"]
        hist = []
        done = False
        while not done:
            _, _, te, tr, info = env.step(driver.predict(np.zeros(1))[0])
            done = te or tr
            ego = base.vehicle
            ec = ego.position + CIRCLE_OFFSETS[:, None] * ego.direction
            rows = []
            for v in base.road.vehicles:
                if v is ego or getattr(v, "route_key", None) not in base.junction.paths:
                    continue
                p = base.junction.paths[v.route_key]
                a, lat, _ = p.project(ec)
                va, vl, _ = p.project(v.position + CIRCLE_OFFSETS[:, None] * v.direction)
                rows.append(
                    (
                        id(v),
                        np.abs(lat).min(),
                        np.abs(vl).max(),
                        curvature(p, float(va[1])),
                        float(np.linalg.norm(v.position - ego.position)),
                    )
                )
            hist.append(rows)
        other = colliding_vehicle(base)
        trace = [[r for r in rows if r[0] == id(other)] for rows in hist[-15:]]
        print(task, h["seed"], h["offset"], "route", h["other_route"][1])
        for t in trace:
            if t:
                _, elat, own, k, dist = t[0]
                print(f"   ego-circle lateral {elat:.2f}  car-circle dev {own:.2f}  curv {k:.3f}  dist {dist:.1f}")
