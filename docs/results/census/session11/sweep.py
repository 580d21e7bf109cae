"""Census with PathRows fields patched: python sweep.py OUT.json TASK MODE N SEED key=value ... (numbers as floats)"""

import dataclasses
import json
import sys

import benchmarks.collision_census as cc


def value(text):
    try:
        return float(text)
    except ValueError:
        return text


out, task, mode, n, seed = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4]), int(sys.argv[5])
fields = {k: value(v) for k, v in (a.split("=") for a in sys.argv[6:])}
make = cc.make_test_env


def patched(*args, **kwargs):
    env = make(*args, **kwargs)
    sf = env.safety_filter
    sf.path_rows = dataclasses.replace(sf.path_rows, **fields)
    return env


cc.make_test_env = patched
r = cc.census("model", "sb3_usdc/data/usdc_intersection.zip", "usdc", mode, n, seed, (task,))
r["command"] = "python sweep.py " + " ".join(sys.argv[1:])
json.dump(r, open(out, "w"), indent=1)
