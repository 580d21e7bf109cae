"""Replay: stops episodes of a stops JSON's hits (a driver at the recorded stop and offset), and census seeds of the
model behind the filter; prints each episode's outcome. PYTHONPATH=<repo> python replay_seeds.py STOPS.json SEED..."""

import json
import sys

import numpy as np

from sb3_usdc.envs.drivers import LaneFollower
from sb3_usdc.evaluate import load_model, make_test_env
from sb3_usdc.metrics import episode_outcome

hits = json.load(open(sys.argv[1]))
for task in ("left", "straight", "right"):
    env = make_test_env(task, "off", None, {"policy_frequency": 10})
    driver = LaneFollower(env)
    for h in hits[task]["hits"]:
        env.reset(seed=h["seed"])
        driver.stop_at = h["stop_arc"] + driver.path.box_entry
        driver.lateral_offset = h["offset"]
        done = False
        while not done:
            _, _, te, tr, info = env.step(driver.predict(np.zeros(1))[0])
            done = te or tr
        print("stops", task, h["seed"], h["offset"], "crashed" if info["crashed"] else "ok")
model = load_model("sb3_usdc/data/usdc_intersection.zip", "usdc")
env = make_test_env("left", "usdc", model, {"policy_frequency": 10})
outcomes = {}
for seed in map(int, sys.argv[2:]):
    obs, _ = env.reset(seed=seed)
    done = False
    while not done:
        obs, _, te, tr, info = env.step(model.predict(obs, deterministic=True)[0])
        done = te or tr
    outcomes[seed] = episode_outcome(info)
print(outcomes)
