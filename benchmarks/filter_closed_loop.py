"""
Closed loop of the HOCBF safety filter on the intersection environment with scripted policies.

For every policy, the same seeded episodes (default traffic) run without the filter (``off``), with the Dir-CBF
baseline (``direct``) and in mode ``usdc`` with an untrained tiny USDC model attached (its critics vote, so
``usdc`` executes ``u_RL`` at some interventions), once per constraint set (``--constraints``: the paper's rows,
our path rows). Prints a Markdown table of collisions, off-road exits, arrivals, lane exits caused by the filter
(the ego's centre more than 2 m from its route's centre line within 1 s of a step where the filter changed the
steering), the smallest ``h`` of a hard/relaxed step (and how many such steps had a row with ``h < 0``) and the ladder stages
used.

Policies (``u = [a_lon, delta_f]`` normalised; positive steering turns to the driver's right):

* ``const-straight``: ``[0.6, 0]`` on the straight task (no lane keeping: any heading change persists)
* ``const-left`` / ``const-right``: ``[0.3, -0.3]`` / ``[0.3, 0.3]`` on the left / right task (circles off the road)
* ``pursuit-<task>``: throttle 0.3 and pure-pursuit steering on the observed waypoint 6 m ahead, per task
* ``random``: uniform random actions (seeded), random task
* ``follower-<task>``: ``LaneFollower(env, speed=10)``, pure pursuit along the route at 10 m/s, never yields
* ``expert-<task>``: ``RuleBasedExpert(env)`` (IDM and gap acceptance)
* ``model-<task>``: a trained USDC model (``--model``, deterministic actions), per task

Usage::

    python benchmarks/filter_closed_loop.py --episodes 10
    python benchmarks/filter_closed_loop.py --episodes 10 --policies const-straight random --modes off direct
    python benchmarks/filter_closed_loop.py --episodes 12 --policies model-left --model M.zip --policy-frequency 10
    python benchmarks/filter_closed_loop.py --episodes 20 --policies follower-left expert-left random \
        --policy-frequency 10 --constraints paper path
"""

from __future__ import annotations

import argparse
import time
from collections import Counter
from collections.abc import Callable

import gymnasium as gym
import numpy as np
import torch

from sb3_usdc.envs import ENV_ID, TASKS, register_envs
from sb3_usdc.envs.drivers import LaneFollower, RuleBasedExpert
from sb3_usdc.safety import HOCBFSafetyFilter, attach_model

Policy = Callable[[np.ndarray, np.random.Generator], np.ndarray]


def constant(action: tuple[float, float]) -> Policy:
    """A policy that always returns ``action``."""
    return lambda obs, rng: np.array(action, dtype=np.float32)


def pursuit(env: gym.Env, throttle: float = 0.3, waypoint: int = 1) -> Policy:
    """
    Constant throttle and pure-pursuit steering ``delta = atan(2 L sin(alpha) / l_d)`` on one observed waypoint.

    :param env: the (wrapped) intersection environment, for its observation layout and bounds
    :param throttle: normalised ``a_lon``
    :param waypoint: index of the waypoint (0 is 3 m ahead of the ego's projection)
    """
    base = env.unwrapped
    layout, wheelbase, max_steer = base.observation_layout, base.vehicle.WHEELBASE, base.action_high[1]

    def act(obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        blocks = layout.split(obs)
        heading = float(blocks["ego"][5]) * np.pi
        dx, dy = blocks["waypoints"][waypoint] * 50.0
        alpha = np.arctan2(dy, dx) - heading
        delta = np.arctan(2.0 * wheelbase * np.sin(alpha) / max(np.hypot(dx, dy), 1.0))
        return np.array([throttle, np.clip(delta / max_steer, -1.0, 1.0)], dtype=np.float32)

    return act


def driver(scripted: LaneFollower | RuleBasedExpert) -> Policy:
    """A scripted driver (SB3's ``predict``) as a policy."""
    return lambda obs, rng: scripted.predict(obs)[0]


POLICIES: dict[str, tuple[str, Callable[[gym.Env], Policy]]] = {
    "const-straight": ("straight", lambda env: constant((0.6, 0.0))),
    "const-left": ("left", lambda env: constant((0.3, -0.3))),
    "const-right": ("right", lambda env: constant((0.3, 0.3))),
    "pursuit-straight": ("straight", pursuit),
    "pursuit-left": ("left", pursuit),
    "pursuit-right": ("right", pursuit),
    "random": ("random", lambda env: lambda obs, rng: rng.uniform(-1.0, 1.0, 2).astype(np.float32)),
    **{f"follower-{task}": (task, lambda env: driver(LaneFollower(env, speed=10.0))) for task in TASKS},
    **{f"expert-{task}": (task, lambda env: driver(RuleBasedExpert(env))) for task in TASKS},
}
LANE_HALF_WIDTH = 2.0
"""The ego has left its route's lanes when its centre is farther than this from the route's centre line (m)."""
STEERING_MEMORY = 10
"""A lane exit counts as caused by the filter when the filter changed the steering in the last this many steps."""
MODEL_POLICIES = ("model-left", "model-straight", "model-right")
MODES = ("off", "direct", "usdc")


def tiny_model(env: gym.Env):
    """An untrained small USDC model (its critics only serve the vote of mode ``usdc``)."""
    from sb3_usdc.usdc import USDC

    return USDC("MlpPolicy", env, n_critics=3, n_quantiles=8, policy_kwargs=dict(net_arch=[32, 32]), seed=0, device="cpu")


def run(policy_name: str, mode: str, episodes: int, filter_kwargs: dict, env_config: dict | None = None) -> dict:
    """Outcomes and stage counts of ``episodes`` seeded episodes (seeds 0 .. episodes - 1)."""
    task, make_policy = POLICIES[policy_name]
    env = HOCBFSafetyFilter(gym.make(ENV_ID, config={"task": task, **(env_config or {})}), mode=mode, **filter_kwargs)
    if mode == "usdc":
        attach_model(env, tiny_model(env))
    outcomes, stages, steps, start = Counter(), Counter(), 0, time.perf_counter()
    min_h, negative, lane_exits, base = float("inf"), 0, 0, env.unwrapped
    for seed in range(episodes):
        obs, _ = env.reset(seed=seed)
        policy, rng = make_policy(env), np.random.default_rng(seed)
        path, since_steering, left_lane = base.junction.paths[base.vehicle.route_key], STEERING_MEMORY + 1, False
        while True:
            obs, _, terminated, truncated, info = env.step(policy(obs, rng))
            report = info["safety"]
            stages[report["stage"]] += 1
            if report["stage"] in ("hard", "relaxed"):
                min_h = min(min_h, report["min_h"])
                negative += report["min_h"] < 0.0
            steered = abs(report["executed_action"][1] - report["rl_action"][1]) > 1e-3
            since_steering = 0 if steered else since_steering + 1
            lateral = abs(path.project(base.vehicle.position[None])[1][0])
            left_lane |= bool(lateral > LANE_HALF_WIDTH and since_steering <= STEERING_MEMORY)
            steps += 1
            if terminated or truncated:
                break
        lane_exits += left_lane
        outcome = (
            "offroad" if info["offroad"] else "collision" if info["crashed"] else "arrived" if info["arrived"] else "frozen"
        )
        outcomes[outcome] += 1
    return {
        "outcomes": outcomes,
        "stages": stages,
        "steps": steps,
        "seconds": time.perf_counter() - start,
        "min_h": min_h,
        "negative": negative,
        "lane_exits": lane_exits,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--policies", nargs="+", default=list(POLICIES), choices=[*POLICIES, *MODEL_POLICIES])
    parser.add_argument("--modes", nargs="+", default=list(MODES), choices=list(MODES))
    parser.add_argument("--decay", type=float, default=None, help="lambda of the filter (default: the filter's)")
    parser.add_argument("--gamma", type=float, default=None, help="Gamma of the TTCBF margin (default: the filter's)")
    parser.add_argument("--static", action="store_true", help="static obstacles in the derivatives (constant_velocity=False)")
    parser.add_argument("--soft-steering", choices=("road", "rl"), default=None, help="steering of the soft stage")
    parser.add_argument("--model", default=None, help="USDC zip: adds the policies model-left/-straight/-right")
    parser.add_argument("--constraints", nargs="+", default=["path"], choices=["paper", "path"], help="constraint sets")
    parser.add_argument("--policy-frequency", type=int, default=None, help="policy Hz (default: the env's, 5)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    register_envs()
    filter_kwargs = {key: value for key, value in (("decay", args.decay), ("gamma", args.gamma)) if value is not None}
    if args.static:
        filter_kwargs["constant_velocity"] = False
    if args.soft_steering:
        filter_kwargs["soft_steering"] = args.soft_steering
    env_config = {} if args.policy_frequency is None else {"policy_frequency": args.policy_frequency}
    if args.model:
        from sb3_usdc.usdc import USDC

        model = USDC.load(args.model, buffer_size=1, device="cpu")

        def model_policy(env: gym.Env) -> Policy:
            return lambda obs, rng: model.predict(obs, deterministic=True)[0]

        for name in MODEL_POLICIES:
            POLICIES[name] = (name.removeprefix("model-"), model_policy)
        args.policies += [name for name in MODEL_POLICIES if name not in args.policies]
    settings = filter_kwargs or "defaults"
    print(f"{args.episodes} episodes per row (seeds 0-{args.episodes - 1}), default traffic, filter {settings}\n")
    print(
        "| policy | mode | rows | collision | off-road | arrived | frozen | lane exits (filter) "
        "| min h hard/relaxed (steps h < 0) "
        "| stages (none/hard/relaxed/soft/emergency) | s |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for policy_name in args.policies:
        for mode in args.modes:
            for constraints in ["-"] if mode == "off" else args.constraints:
                kwargs = filter_kwargs if mode == "off" else {**filter_kwargs, "constraints": constraints}
                r = run(policy_name, mode, args.episodes, kwargs, env_config)
                o, s = r["outcomes"], r["stages"]
                stage_text = (
                    "-" if mode == "off" else "/".join(str(s[k]) for k in ("none", "hard", "relaxed", "soft", "emergency"))
                )
                min_h = "-" if mode == "off" or r["min_h"] == float("inf") else f"{r['min_h']:.2f} ({r['negative']})"
                print(
                    f"| {policy_name} | {mode} | {constraints} | {o['collision']} | {o['offroad']} | {o['arrived']} "
                    f"| {o['frozen']} | {r['lane_exits']} | {min_h} | {stage_text} | {r['seconds']:.0f} |",
                    flush=True,
                )


if __name__ == "__main__":
    main()
