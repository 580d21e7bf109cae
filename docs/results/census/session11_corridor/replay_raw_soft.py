"""
Replay one closed-loop episode (shipped model behind the filter, mode ``usdc``, path rows, 10 Hz) and print each step
whose soft stage passes the raw ``u_RL``: the speed, ``u_RL`` (physical) and the broken rows (kind, ``h``, linear
coefficients). Run from the repository root: ``python -m docs.results.census.session11_corridor.replay_raw_soft 960077
left`` or with ``PYTHONPATH=.``.
"""

import sys

import numpy as np
import torch

from sb3_usdc.evaluate import load_model, make_test_env
from sb3_usdc.safety import HOCBFSafetyFilter, attach_model


def replay(seed: int, task: str) -> None:
    """Print the raw soft ``u_RL`` steps of episode ``seed`` of ``task``."""
    torch.set_num_threads(1)
    model = load_model("sb3_usdc/data/usdc_intersection.zip", "usdc")
    env = HOCBFSafetyFilter(make_test_env(task, "off", model), mode="usdc")
    attach_model(env, model)
    obs, _ = env.reset(seed=seed)
    done, step = False, 0
    while not done:
        action = model.predict(obs, deterministic=True)[0]
        scene = env.unwrapped.scene()
        obs, _, terminated, truncated, info = env.step(action)
        done = terminated or truncated
        if info["safety"]["stage"] == "soft" and not info["safety"]["intervened"]:
            flt = env.safety_filter
            u = scene.to_physical(np.clip(action, -1.0, 1.0))
            rows, road, lane, _, _ = flt._rows(scene)
            q = np.array([u[0], np.tan(u[1])])
            matrix, _ = rows.linearize(q)
            norms = np.maximum(np.hypot(matrix[:, 0], matrix[:, 1]), 1e-12)
            broken = np.flatnonzero((rows.values(q) - flt.margin(scene.dt, 0.0)) / norms < -flt.tol)
            kind = np.where(lane, "lane", np.where(road, "kerb", "obstacle"))
            described = [(str(kind[i]), round(float(rows.h[i]), 3), np.round(matrix[i], 3).tolist()) for i in broken]
            print(step, f"v={scene.ego_state[2]:.2f}", "u_RL", np.round(u, 3), described)
        step += 1
    print("crashed", info["crashed"], "arrived", info["arrived"], "steps", step)


if __name__ == "__main__":
    replay(int(sys.argv[1]), sys.argv[2])
