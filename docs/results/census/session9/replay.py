import sys

import numpy as np

from benchmarks.collision_census import row_vehicles
from sb3_usdc.evaluate import load_model, make_test_env

task, seed, mode = sys.argv[1], int(sys.argv[2]), sys.argv[3]
every = int(sys.argv[4]) if len(sys.argv) > 4 else 5
model = load_model(sys.argv[5] if len(sys.argv) > 5 else "sb3_usdc/data/usdc_intersection.zip", "usdc")
env = make_test_env(task, mode, model, {"policy_frequency": 10})
obs, info = env.reset(seed=seed)
base = env.unwrapped
done, k = False, 0
while not done:
    action, _ = model.predict(obs, deterministic=True)
    rows = row_vehicles(env) if mode != "off" else set()
    ego = base.vehicle
    path = base.junction.paths[ego.route_key]
    arc = float(path.project(ego.position[None])[0][0] - path.box_entry)
    obs, r, term, trunc, info = env.step(action)
    done = term or trunc
    s = info.get("safety", {})
    if k % every == 0 or done:
        near = [
            v
            for v in base.measurements.others
            if np.linalg.norm(v.position - ego.position) < base.config["perception_distance"]
        ]
        rv = [v for v in near if id(v) in rows]
        desc = "; ".join(
            f"{getattr(v, 'route_key', None) and str(v.route_key)[:40]} "
            f"p=({v.position[0]:.0f},{v.position[1]:.0f}) v={v.speed:.1f}"
            for v in rv
        )
        nan = float("nan")
        print(
            f"t={base.time:5.1f} arc={arc:6.1f} v={ego.speed:4.1f} stage={s.get('stage')} ex={s.get('executed')} "
            f"rl={np.round(s.get('rl_action', action), 2)} x={np.round(s.get('executed_action', action), 2)} "
            f"vote={s.get('vote_share', nan):.2f} p={s.get('p', nan):.2f} margin={s.get('margin', nan):.2f} "
            f"rows[{len(rv)}]: {desc}"
        )
    k += 1
print("arrived", info["arrived"], "crashed", info["crashed"])
