"""Who holds the ego in the filter-held frozen episodes: per held waiting step, the row vehicles by arm, whether their
actual route conflicts with the ego's, whether they are yielding (traffic ground truth) now or within the next 3 s."""

import json
import sys
from collections import Counter

from benchmarks.collision_census import HOLD_MARGIN, row_vehicles
from sb3_usdc.evaluate import load_model, make_test_env

task, mode, seeds = sys.argv[1], sys.argv[2], [int(s) for s in sys.argv[3].split(",")]
model = load_model("sb3_usdc/data/usdc_intersection.zip", "usdc")
env = make_test_env(task, mode, model, {"policy_frequency": 10})
total = Counter()
per_seed = {}
for seed in seeds:
    obs, info = env.reset(seed=seed)
    base = env.unwrapped
    done, steps = False, []
    traffic = base.road.traffic
    ego_path = base.junction.paths[base.vehicle.route_key]
    yield_log = []
    while not done:
        action, _ = model.predict(obs, deterministic=True)
        rows = row_vehicles(env)
        near = {id(v): v for v in base.measurements.others}
        speed = float(base.vehicle.speed)
        yielding_now = {id(v) for v in base.road.vehicles if traffic.is_yielding(v)}
        desc = {}
        for vid in rows:
            v = near[vid]
            vp = base.junction.paths[v.route_key]
            conflicts = base.junction.zone(ego_path.route, vp.route) is not None or ego_path.route[-1] == vp.route[-1]
            desc[vid] = (str(v.route_key[0][0]), int(vp.priority), bool(conflicts))
        obs, _, term, trunc, info = env.step(action)
        done = term or trunc
        s = info["safety"]
        held = s["executed"].startswith("cbf") and float(s["executed_action"][0]) < float(s["rl_action"][0]) - HOLD_MARGIN
        steps.append((held, speed, desc, s["stage"]))
        yield_log.append(yielding_now)
    c = Counter()
    for k, (held, _speed, desc, stage) in enumerate(steps):
        if not held:
            continue
        c["held"] += 1
        c[f"stage {stage}"] += 1
        soon = set().union(*yield_log[k : k + 31])
        kinds = []
        for vid, (arm, prio, conf) in desc.items():
            kind = "no-conflict-route" if not conf else ("yields<=3s" if vid in soon else f"{arm}/p{prio}")
            kinds.append(kind)
            c[f"row {kind}"] += 1
        if not kinds:
            c["held with no row vehicle"] += 1
        elif all(k in ("no-conflict-route", "yields<=3s") for k in kinds):
            c["held only by non-conflicting or yielding"] += 1
    per_seed[seed] = dict(c)
    total.update(c)
    print(seed, info["arrived"], info["crashed"], dict(c), flush=True)
print("TOTAL", json.dumps(dict(total)))
