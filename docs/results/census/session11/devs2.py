"""Tracking deviation of surrounding vehicles' circles from their route centre line, by manoeuvre and region."""

from collections import defaultdict

import numpy as np

from sb3_usdc.envs.drivers import LaneFollower
from sb3_usdc.envs.traffic import CIRCLE_OFFSETS
from sb3_usdc.evaluate import make_test_env

dev = defaultdict(list)
for task in ("left", "straight", "right"):
    env = make_test_env(task, "off", None, {"policy_frequency": 10})
    driver = LaneFollower(env, stop_at="line")
    for ep in range(15):
        env.reset(seed=50000 + ep)
        base = env.unwrapped
        done = False
        while not done:
            _, _, te, tr, info = env.step(driver.predict(np.zeros(1))[0])
            done = te or tr
            for v in base.road.vehicles:
                if v is base.vehicle or getattr(v, "route_key", None) not in base.junction.paths:
                    continue
                p = base.junction.paths[v.route_key]
                kind = "straight" if v.route_key[0][0][1:] == str((int(v.route_key[2][1][1:]) + 2) % 4) else "turn"
                circ = v.position + CIRCLE_OFFSETS[:, None] * v.direction
                a, lat, _ = p.project(circ)
                for ai, li in zip(a, lat, strict=False):
                    region = (
                        "before"
                        if ai < p.box_entry
                        else "box"
                        if ai <= p.box_exit
                        else ("exit<15" if ai < p.box_exit + 15 else "exit>15")
                    )
                    dev[kind, region].append(abs(li))
for k in sorted(dev):
    x = np.array(dev[k])
    print(
        k,
        len(x),
        f"p50 {np.median(x):.2f} p99 {np.percentile(x, 99):.2f} p99.9 {np.percentile(x, 99.9):.2f} max {x.max():.2f}",
    )
