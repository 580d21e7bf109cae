"""
How often the ego holds the right of way, and how often the traffic gives way to it (issue 18, lever (d)).

A **conflict encounter** is a pair (ego, surrounding vehicle) whose routes have a conflict zone
(``junction.JunctionMap``), from the first simulation frame at which both are within
:data:`~sb3_usdc.envs.traffic.YIELD_LOOKAHEAD` of their stop lines, the ego not yet in the box and the vehicle not
committed (``traffic.is_committed``): the traffic model's right-of-way decision is then open. Per encounter:

* ``ego_has_row``: :func:`~sb3_usdc.envs.traffic.has_right_of_way` from the vehicle's side says the ego has it, at
  the encounter's first frame (priority of the box lanes, or equal priority and the earlier arrival);
* ``conflict``: :func:`~sb3_usdc.envs.traffic.zone_conflict` (the two would occupy their zone within the yield margin)
  at some frame of the encounter, while the vehicle is before its stop line;
* ``yielded``: the vehicle was yielding (``JunctionTraffic.is_yielding``) at some frame at which the ego was a reason,
  i.e. a conflict with an ego that had the right of way (``to approaching ego``) or was in the box while the vehicle was
  slow (``to ego in box``, the traffic's committed-foe rule). Other foes may have been reasons too.

The probe runs after every ``JunctionTraffic.update`` (the same frozen positions the traffic decided on) and does not
change what happens: the outcomes are the yardsticks' (``benchmarks/intersection_yardsticks.py``, same seeds).

Usage::

    python -m benchmarks.ego_priority --driver expert --episodes 200 --out docs/results/scratch/ego_priority/expert.json
    python -m benchmarks.ego_priority --driver never-yield --env-config '{"major_road": "ego"}'
    python -m benchmarks.ego_priority --table docs/results/scratch/ego_priority/*.json   # markdown tables of runs
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import Counter, defaultdict

import gymnasium as gym
import numpy as np
from highway_env.vehicle.kinematics import Vehicle

from sb3_usdc.envs import ENV_ID, TASKS, register_envs
from sb3_usdc.envs.drivers import DRIVERS, LaneFollower
from sb3_usdc.envs.traffic import (
    STOP_LINE_GAP,
    UNEXPECTED_SPEED,
    YIELD_LOOKAHEAD,
    has_right_of_way,
    is_committed,
    zone_conflict,
)

FULL_THROTTLE_SPEED = 14.0
"""Speed of the ``full-throttle`` driver (m/s), as ``benchmarks/collision_census.py``."""


def make_driver(name: str, env: gym.Env):
    """``expert``, ``never-yield`` (8 m/s lane follower) or ``full-throttle`` (the census's)."""
    if name == "full-throttle":
        return LaneFollower(env, speed=FULL_THROTTLE_SPEED, gain=10.0)
    return DRIVERS[name](env)


class EncounterProbe:
    """Records the conflict encounters of one episode; call :meth:`frame` after every traffic update."""

    def __init__(self, base) -> None:
        self.base = base
        self.junction = base.junction
        self.encounters: dict[int, dict] = {}

    def _arc(self, vehicle: Vehicle) -> float:
        return float(self.junction.paths[vehicle.route_key].project(vehicle.position[None])[0][0])

    def frame(self, vehicles: list[Vehicle]) -> None:
        """Open or update the encounters of the current frame."""
        ego, traffic = self.base.vehicle, self.base.road.traffic
        ego_path = self.junction.paths[ego.route_key]
        ego_arc, ego_speed = self._arc(ego), max(ego.speed, 0.0)
        ego_front = ego_arc + Vehicle.LENGTH / 2
        ego_approaching = ego_front < ego_path.box_entry and ego_path.box_entry - STOP_LINE_GAP - ego_front <= YIELD_LOOKAHEAD
        ego_in_box = ego_front >= ego_path.box_entry and ego_arc <= ego_path.box_exit
        for vehicle in vehicles:
            if not getattr(vehicle, "follows_junction_traffic", False) or vehicle.crashed:
                continue
            path = self.junction.paths[vehicle.route_key]
            if self.junction.zone(vehicle.route_key, ego.route_key) is None:
                continue
            arc, speed = self._arc(vehicle), max(vehicle.speed, 0.0)
            front = arc + Vehicle.LENGTH / 2
            if front >= path.box_entry:
                continue  # in the box or past it: no decision left
            row = has_right_of_way(path, arc, speed, ego_path, ego_arc, ego_speed)
            encounter = self.encounters.get(id(vehicle))
            if encounter is None:
                open_now = ego_approaching and path.box_entry - STOP_LINE_GAP - front <= YIELD_LOOKAHEAD
                if not open_now or is_committed(path, arc, speed):
                    continue
                arm = int(vehicle.route_key[0][0][1:])
                encounter = {"arm": arm, "priority": path.priority, "ego_priority": ego_path.priority, "ego_has_row": row}
                encounter.update(conflict=False, yielded_approaching=False, yielded_in_box=False)
                self.encounters[id(vehicle)] = encounter
            conflict = zone_conflict(self.junction, path, arc, speed, ego_path, ego_arc, ego_speed)
            encounter["conflict"] |= conflict
            if conflict and traffic.is_yielding(vehicle):
                if ego_in_box and speed < UNEXPECTED_SPEED:
                    encounter["yielded_in_box"] = True
                elif row and not ego_in_box:
                    encounter["yielded_approaching"] = True


def outcome(info: dict) -> str:
    return "success" if info["arrived"] else ("collision" if info["crashed"] else "frozen")


def run_task(driver_name: str, task: str, episodes: int, seed: int, policy_frequency: int, config: dict) -> dict:
    """SR / FR / CR, returns by outcome and the encounters of ``episodes`` episodes of one task."""
    register_envs()
    env = gym.make(ENV_ID, config={**config, "task": task, "policy_frequency": policy_frequency})
    driver = make_driver(driver_name, env)
    counts, returns, encounters = Counter(), defaultdict(list), []
    start = time.perf_counter()
    for episode in range(episodes):
        obs, _ = env.reset(seed=seed + episode)
        base = env.unwrapped
        probe = EncounterProbe(base)
        update = base.road.traffic.update

        def probed(vehicles, update=update, probe=probe) -> None:
            update(vehicles)
            probe.frame(vehicles)

        base.road.traffic.update = probed
        probe.frame(base.road.vehicles)  # the reset's decisions (road.enforce_road_rules ran before the probe)
        total, done = 0.0, False
        while not done:
            obs, reward, terminated, truncated, info = env.step(driver.predict(obs)[0])
            total += reward
            done = terminated or truncated
        result = outcome(info)
        counts[result] += 1
        returns[result].append(total)
        encounters.extend({**e, "outcome": result} for e in probe.encounters.values())
    env.close()
    return {
        "SR": counts["success"] / episodes,
        "FR": counts["frozen"] / episodes,
        "CR": counts["collision"] / episodes,
        "return_by_outcome": {k: float(np.mean(v)) for k, v in returns.items()},
        "encounters": summarise(encounters, episodes),
        "seconds": time.perf_counter() - start,
    }


def summarise(encounters: list[dict], episodes: int) -> dict:
    """Encounter counts and shares, over all and by the vehicle's arm and box-lane priority."""

    def shares(rows: list[dict]) -> dict:
        n = len(rows)
        if not n:
            return {"n": 0}
        conflict = [r for r in rows if r["conflict"]]
        return {
            "n": n,
            "per_episode": n / episodes,
            "ego_has_row": sum(r["ego_has_row"] for r in rows) / n,
            "conflict": len(conflict) / n,
            "ego_has_row_in_conflict": sum(r["ego_has_row"] for r in conflict) / max(len(conflict), 1),
            "yielded_to_approaching_ego": sum(r["yielded_approaching"] for r in rows) / n,
            "yielded_to_ego_in_box": sum(r["yielded_in_box"] for r in rows) / n,
        }

    groups = defaultdict(list)
    for row in encounters:
        groups[f"arm {row['arm']} / priority {row['priority']} (ego {row['ego_priority']})"].append(row)
    return {"all": shares(encounters), **{key: shares(rows) for key, rows in sorted(groups.items())}}


def table(paths: list[str]) -> str:
    """Markdown tables of result files: outcomes per task, then the encounters by the vehicle's arm and priority."""
    outcomes = ["| run | task | SR % | FR % | CR % | return: success / frozen / collision |", "|---|---|---|---|---|---|"]
    rows = ["| run | task | vehicles (arm / priority) | encounters / episode | ego has the right of way | in conflict |"]
    rows[0] += " ego has it, in conflict | yielded to approaching ego | yielded to ego in box |"
    rows.append("|---" * 9 + "|")
    for path in paths:
        with open(path) as file:
            results = json.load(file)
        name = path.rsplit("/", 1)[-1].removesuffix(".json")
        for task in (t for t in TASKS if t in results):
            result = results[task]
            mean = result["return_by_outcome"]
            returns = " / ".join(f"{mean[k]:+.0f}" if k in mean else "-" for k in ("success", "frozen", "collision"))
            shares = " | ".join(f"{100 * result[k]:.1f}" for k in ("SR", "FR", "CR"))
            outcomes.append(f"| {name} | {task} | {shares} | {returns} |")
            for group, s in result["encounters"].items():
                if s["n"]:
                    keys = ("ego_has_row", "conflict", "ego_has_row_in_conflict")
                    keys += ("yielded_to_approaching_ego", "yielded_to_ego_in_box")
                    cells = " | ".join(f"{100 * s[k]:.0f} %" for k in keys)
                    rows.append(f"| {name} | {task} | {group} | {s['per_episode']:.2f} ({s['n']}) | {cells} |")
    return "\n".join(outcomes) + "\n\n" + "\n".join(rows)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--driver", default="expert", choices=(*DRIVERS, "full-throttle"))
    parser.add_argument("--episodes", type=int, default=200, help="episodes per task")
    parser.add_argument("--seed", type=int, default=10_000, help="episode i is reset with seed + i (the yardsticks')")
    parser.add_argument("--policy-frequency", type=int, default=10)
    parser.add_argument("--tasks", nargs="+", default=list(TASKS), choices=TASKS)
    parser.add_argument("--env-config", type=json.loads, default={}, help='JSON dict, e.g. \'{"major_road": "ego"}\'')
    parser.add_argument("--out", help="write the results as JSON")
    parser.add_argument("--table", nargs="+", metavar="JSON", help="print markdown tables of these result files instead")
    args = parser.parse_args()
    if args.table:
        print(table(args.table))
        return
    start = time.perf_counter()
    results: dict = {}
    for task in args.tasks:
        results[task] = run_task(args.driver, task, args.episodes, args.seed, args.policy_frequency, args.env_config)
        summary = {k: v for k, v in results[task].items() if k != "encounters"}
        print(args.driver, task, json.dumps(summary), json.dumps(results[task]["encounters"]["all"]), flush=True)
    results["command"] = "python -m benchmarks.ego_priority " + " ".join(f"'{a}'" if " " in a else a for a in sys.argv[1:])
    results["wall_seconds"] = time.perf_counter() - start
    print(json.dumps(results, indent=2))
    if args.out:
        with open(args.out, "w") as file:
            json.dump(results, file, indent=2)


if __name__ == "__main__":
    main()
