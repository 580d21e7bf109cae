"""Ablation of the issue-17 rows: python ablate.py OUT.json N SEED FOE_ACC TURNS(0/1) [mode]"""

import dataclasses
import json
import sys

import benchmarks.collision_census as cc

out, n, seed, foe_acc, turns = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), float(sys.argv[4]), int(sys.argv[5])
mode = sys.argv[6] if len(sys.argv) > 6 else "usdc"
make = cc.make_test_env


def patched(task, filter_mode, model):
    env = make(task, filter_mode, model)
    sf = env.safety_filter
    sf.path_rows = dataclasses.replace(sf.path_rows, foe_acceleration=foe_acc)
    return env


if not turns:  # one route per incoming lane: the scene predicts no turn (only scene() and the experts read it)
    import sb3_usdc.envs.junction as jn

    init = jn.JunctionMap.__init__

    def one_route(self, *a, **k):
        init(self, *a, **k)
        self.incoming = {key: routes[:1] for key, routes in self.incoming.items()}

    jn.JunctionMap.__init__ = one_route
cc.make_test_env = patched
r = cc.census("model", "sb3_usdc/data/usdc_intersection.zip", "usdc", mode, n, seed, ("left",))
json.dump(r, open(out, "w"), indent=1)
