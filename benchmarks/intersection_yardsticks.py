"""
Yardsticks of the intersection environment (issue "a fair, solvable intersection"), with fixed seeds.

* ``traffic``: the ego parked at the far end of its arm (full braking), ``--episodes`` episodes of 20 s at the
  default and at double density (``initial_vehicle_count`` and ``spawn_probability`` doubled): collisions between
  surrounding vehicles (crashed vehicles / 2), and the lowest speed any surrounding vehicle ever had.
* ``stopped``: a lane follower that stops and stays at the stop line, halfway through the box or 8 m into the exit
  lane (``LaneFollower(stop_at=...)``), random tasks: share of episodes in which the stopped ego is hit.
* ``drivers``: the rule-based expert, a never-yielding lane follower (8 m/s) and uniform random actions on each task:
  SR / FR / CR, mean return by outcome, and failures by cause (``off road``; ``hit while stopped``: ego speed below
  0.5 m/s at the collision; ``at spawn``: in the first second; ``blocked junction``: frozen with a crashed vehicle in
  or near the box; ``no gap``: frozen otherwise; ``own mistake``: any other collision).

Usage::

    python benchmarks/intersection_yardsticks.py traffic --episodes 100
    python benchmarks/intersection_yardsticks.py stopped --episodes 200
    python benchmarks/intersection_yardsticks.py drivers --episodes 200 --policy-frequency 10
    python benchmarks/intersection_yardsticks.py traffic --env-config '{"traffic_model": "highway-env"}'
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import Counter, defaultdict

import gymnasium as gym
import numpy as np

from sb3_usdc.envs import ENV_ID, TASKS, register_envs
from sb3_usdc.envs.drivers import LaneFollower
from sb3_usdc.envs.road import BOX_HALF_SIZE
from sb3_usdc.evaluate import SCRIPTED_POLICIES

EXTRA_CONFIG: dict = {}


def make(config: dict) -> gym.Env:
    register_envs()
    return gym.make(ENV_ID, config={**config, **EXTRA_CONFIG})


def traffic(episodes: int, density: float, seed: int) -> dict:
    """Collisions between surrounding vehicles with the ego parked far back."""
    env = make(
        {
            "policy_frequency": 5,
            "ego_longitudinal_range": [2.0, 3.0],
            "ego_speed_range": [0.0, 0.0],
            "initial_vehicle_count": round(10 * density),
            "spawn_probability": min(0.1 * density, 1.0),
        }
    )
    crashed, min_speed, vehicle_steps = 0, np.inf, 0
    for episode in range(episodes):
        env.reset(seed=seed + episode)
        seen: set[int] = set()
        done = False
        while not done:
            _, _, terminated, truncated, _ = env.step(np.array([-1.0, 0.0]))
            done = terminated or truncated
            base = env.unwrapped
            for vehicle in base.road.vehicles:
                if vehicle is base.vehicle:
                    continue
                vehicle_steps += 1
                min_speed = min(min_speed, vehicle.speed)
                if vehicle.crashed:
                    seen.add(id(vehicle))
        crashed += len(seen)
    return {
        "density": density,
        "episodes": episodes,
        "crashed_vehicles": crashed,
        "collisions_per_100_episodes": 100 * crashed / 2 / episodes,
        "min_speed": float(min_speed),
        "vehicle_steps": vehicle_steps,
    }


def outcome(info: dict) -> str:
    return "success" if info["arrived"] else ("collision" if info["crashed"] else "frozen")


def stopped(episodes: int, seed: int, policy_frequency: int, settle: float = 2.0) -> dict:
    """
    Share of episodes in which an ego standing still at each place is hit.

    The lane follower drives there without yielding, so some episodes end in a collision on the way (``crashed
    before``) or while it brakes in front of traffic or within ``settle`` seconds of standing still (``hit while
    stopping``: it cut in and braked); ``hit_rate`` counts the collisions after it has stood still (below 0.5 m/s,
    within 2 m of its stop place) for ``settle`` seconds, over the episodes in which it did (``stood``).
    """
    results = {}
    for place in LaneFollower.STOP_PLACES:
        env = make({"policy_frequency": policy_frequency})
        driver = LaneFollower(env, stop_at=place)
        counts = Counter()
        for episode in range(episodes):
            obs, _ = env.reset(seed=seed + episode)
            still, done = 0.0, False
            while not done:
                obs, _, terminated, truncated, info = env.step(driver.predict(obs)[0])
                done = terminated or truncated
                at_place = info["speed"] < 0.5 and abs(driver.stop_arc() - driver.ego_arc()) < 2.0
                still = still + 1.0 / policy_frequency if at_place else 0.0
            stood = still >= settle or (not info["crashed"] and still > 0.0)
            counts["stood"] += stood
            if info["crashed"]:
                counts["hit" if stood else ("hit while stopping" if still > 0.0 else "crashed before")] += 1
        results[place] = {"episodes": episodes, **counts, "hit_rate": counts["hit"] / max(counts["stood"], 1)}
    return results


def failure_cause(info: dict, base) -> str:
    if info["crashed"]:
        if info["offroad"]:
            return "off road"
        if info["speed"] < 0.5:
            return "hit while stopped"
        return "at spawn" if base.time <= 1.0 else "own mistake"
    wrecks = [v for v in base.road.vehicles if v.crashed and np.all(np.abs(v.position) <= BOX_HALF_SIZE + 10.0)]
    return "blocked junction" if wrecks else "no gap"


def drivers(episodes: int, seed: int, policy_frequency: int, names: list[str]) -> dict:
    """SR / FR / CR, return by outcome and (expert) failure causes per driver and task."""
    results: dict = {}
    for name in names:
        for task in TASKS:
            env = make({"task": task, "policy_frequency": policy_frequency})
            rng = np.random.default_rng(seed)
            driver = SCRIPTED_POLICIES[name][1](env) if name in SCRIPTED_POLICIES else None  # else: random actions
            counts, returns, causes = Counter(), defaultdict(list), Counter()
            start = time.perf_counter()
            for episode in range(episodes):
                obs, _ = env.reset(seed=seed + episode)
                total, done = 0.0, False
                while not done:
                    action = driver.predict(obs)[0] if driver is not None else rng.uniform(-1.0, 1.0, 2)
                    obs, reward, terminated, truncated, info = env.step(action)
                    total += reward
                    done = terminated or truncated
                result = outcome(info)
                counts[result] += 1
                returns[result].append(total)
                if result != "success":
                    causes[failure_cause(info, env.unwrapped)] += 1
            results[f"{name}/{task}"] = {
                "SR": counts["success"] / episodes,
                "FR": counts["frozen"] / episodes,
                "CR": counts["collision"] / episodes,
                "return_by_outcome": {k: float(np.mean(v)) for k, v in returns.items()},
                "failure_causes": dict(causes),
                "seconds": time.perf_counter() - start,
            }
            print(name, task, json.dumps(results[f"{name}/{task}"]), flush=True)
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("what", choices=("traffic", "stopped", "drivers"))
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--seed", type=int, default=10_000, help="episode i is reset with seed + i")
    parser.add_argument("--policy-frequency", type=int, default=10)
    parser.add_argument("--drivers", nargs="+", default=["expert", "never-yield", "random"])
    parser.add_argument(
        "--env-config", type=json.loads, default={}, help='JSON dict, e.g. \'{"traffic_model": "highway-env"}\''
    )
    parser.add_argument("--out", help="write the results as JSON")
    args = parser.parse_args()
    EXTRA_CONFIG.update(args.env_config)
    start = time.perf_counter()
    if args.what == "traffic":
        results = {f"density x{d:g}": traffic(args.episodes, d, args.seed) for d in (1.0, 2.0)}
    elif args.what == "stopped":
        results = stopped(args.episodes, args.seed, args.policy_frequency)
    else:
        results = drivers(args.episodes, args.seed, args.policy_frequency, args.drivers)
    results["command"] = "python benchmarks/intersection_yardsticks.py " + " ".join(
        f"'{a}'" if " " in a else a for a in sys.argv[1:]
    )
    results["wall_seconds"] = time.perf_counter() - start
    print(json.dumps(results, indent=2))
    if args.out:
        with open(args.out, "w") as file:
            json.dump(results, file, indent=2)


if __name__ == "__main__":
    main()
