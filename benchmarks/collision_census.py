"""
Collision census of the intersection (issue "the left turn: every remaining collision traced to its cause").

Two experiments, fixed seeds (episode ``i`` of a task is reset with ``--seed + i``), policy at ``--policy-frequency``:

* ``stops``: a lane follower that never yields brakes (at most 5 m/s^2) to a stop point on its route and waits
  there; the stop points lie every ``--spacing`` m from the front at the stop line to the rear at the box exit
  (episode ``i`` takes point ``i mod n``), on its route's centre line or shifted sideways by ``--offsets`` (episode
  ``i`` takes offset ``(i // n) mod k``: every point at every offset in turn). A **hit** is a collision after the ego
  has stood still (below :data:`STILL_SPEED`) for :data:`SETTLE` s with a vehicle that was farther than its own
  braking distance (``v^2 / (2 * 5 m/s^2)``, bumper to bumper) when the ego came to rest: the traffic could have
  stopped. Collisions on the way there, while stopping or with a vehicle too close to stop are counted apart.
* ``census``: every collision of a driver classified by cause: ``off road``; ``ego into vehicle`` (the ego's
  closing speed towards the other is the larger); ``vehicle into stopped ego`` (ego below 0.5 m/s) or ``vehicle into
  moving ego``; with the filter's stage and executed label on the last step and the most severe stage in the last
  second, and whether the colliding vehicle had a row in the filter (``in rows``) at any step of the last second.
  Drivers: a model zip (``--model`` with ``--filter-mode off|usdc|direct``), ``expert``, ``never-yield`` and
  ``stop-anywhere`` (the ``stops`` driver at a random stop point of the whole route, from 10 m before the stop line)
  and ``full-throttle`` (a lane follower that never yields, at full throttle up to :data:`FULL_THROTTLE_SPEED`).

Usage::

    python -m benchmarks.collision_census stops --episodes 200
    python -m benchmarks.collision_census census --driver expert --episodes 200
    python -m benchmarks.collision_census table "expert:now=expert.json" "model usdc:before=a.json" "model usdc:after=b.json"
    python -m benchmarks.collision_census census --driver model --model sb3_usdc/data/usdc_intersection.zip \\
        --filter-mode usdc --episodes 200 --seed 777000 --out docs/results/census/usdc.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import Counter

import gymnasium as gym
import numpy as np

from sb3_usdc.envs import TASKS
from sb3_usdc.envs.drivers import DRIVERS, LaneFollower
from sb3_usdc.envs.traffic import CIRCLE_RADIUS, STOP_BRAKING
from sb3_usdc.evaluate import load_model, make_test_env
from sb3_usdc.safety.ladder import STAGES

STILL_SPEED = 0.1
"""The ego stands still below this speed (m/s)."""
SETTLE = 0.5
"""A collision counts as a hit once the ego has stood still this long (s)."""
FULL_THROTTLE_SPEED = 14.0
"""Speed of the ``full-throttle`` driver (m/s): its speed tracking saturates at the full acceleration below it."""
HOLD_MARGIN = 0.05
"""The filter holds the ego on a step where its executed action accelerates this much less than u_RL (normalised)."""
SLOW_SPEED = 1.0
"""A frozen episode's waiting: the steps below this speed or held by the filter (m/s)."""
LATE_SPEED = 2.0
"""A frozen episode is ``late`` where the ego still drove at least this fast when the time ran out (m/s)."""


def stop_arcs(path, length: float, spacing: float, start: float | None = None) -> np.ndarray:
    """
    Arc lengths of the ego's centre at the stop points of its route.

    :param path: the ego's route (``junction.RoutePath``)
    :param length: the ego's length (m)
    :param spacing: distance between stop points (m)
    :param start: first stop arc; None: the front at the stop line
    :return: arcs from ``start`` to the rear at the box exit
    """
    first = path.box_entry - length / 2 if start is None else start
    return np.arange(first, path.box_exit + length / 2 + 1e-9, spacing)


def circle_gap(a, b) -> float:
    """Smallest gap between the three-circle envelopes of two vehicles (m, bumper to bumper approximately)."""
    offsets = np.array([-1.0, 0.0, 1.0]) * a.LENGTH / 3
    ca = a.position + offsets[:, None] * a.direction
    cb = b.position + offsets[:, None] * b.direction
    return float(np.min(np.linalg.norm(ca[:, None] - cb[None], axis=2)) - 2 * CIRCLE_RADIUS)


def colliding_vehicle(base):
    """The crashed surrounding vehicle nearest to the crashed ego (None when the ego left the road alone)."""
    ego = base.vehicle
    crashed = [
        v for v in base.road.vehicles if v is not ego and v.crashed and getattr(v, "crash_time", base.time) >= base.time - 1e-6
    ]
    crashed = crashed or [v for v in base.road.vehicles if v is not ego and v.crashed]
    return min(crashed, key=lambda v: circle_gap(ego, v)) if crashed else None


def stops(
    episodes: int,
    seed: int,
    policy_frequency: int,
    spacing: float,
    tasks: tuple[str, ...],
    offsets: tuple[float, ...] = (0.0,),
) -> dict:
    """The ``stops`` experiment (module docstring): hits per task, stop point and lateral offset."""
    results = {}
    for task in tasks:
        env = make_test_env(task, "off", None, {"policy_frequency": policy_frequency})
        driver = LaneFollower(env)
        counts, hits, offset_hits = Counter(), [], Counter()
        start = time.perf_counter()
        for episode in range(episodes):
            env.reset(seed=seed + episode)
            base = env.unwrapped
            arcs = stop_arcs(driver.path, base.vehicle.LENGTH, spacing)
            driver.stop_at = float(arcs[episode % len(arcs)])
            driver.lateral_offset = float(offsets[(episode // len(arcs)) % len(offsets)])
            still, rest_state, done = 0.0, None, False
            while not done:
                _, _, terminated, truncated, info = env.step(driver.predict(np.zeros(1))[0])
                done = terminated or truncated
                if base.vehicle.speed < STILL_SPEED and not base.vehicle.crashed:
                    if rest_state is None:  # the moment it came to rest: every vehicle's gap and braking distance
                        rest_state = {
                            id(v): (circle_gap(base.vehicle, v), v.speed**2 / (2 * STOP_BRAKING))
                            for v in base.road.vehicles
                            if v is not base.vehicle
                        }
                    still += 1.0 / policy_frequency
                elif not base.vehicle.crashed:
                    still, rest_state = 0.0, None
            if not info["crashed"]:
                counts["stood" if rest_state is not None else "never stopped"] += 1
                continue
            other = colliding_vehicle(base)
            if rest_state is None:
                counts["crashed before stopping"] += 1
            elif still < SETTLE - 1e-9:
                counts["hit while settling"] += 1
            elif other is None or id(other) not in rest_state:
                counts["hit by a vehicle spawned later"] += 1
                offset_hits[driver.lateral_offset] += 1
                hits.append(
                    {"seed": seed + episode, "stop_arc": driver.stop_at, "offset": driver.lateral_offset, "spawned": True}
                )
            else:
                gap, braking = rest_state[id(other)]
                if gap > braking:
                    counts["hit"] += 1
                    offset_hits[driver.lateral_offset] += 1
                    hits.append(
                        {
                            "seed": seed + episode,
                            "stop_arc": round(driver.stop_at - driver.path.box_entry, 1),
                            "offset": driver.lateral_offset,
                            "still_s": round(still, 2),
                            "gap_at_rest": round(gap, 2),
                            "braking_distance_at_rest": round(braking, 2),
                            "other_speed": round(float(other.speed), 2),
                            "other_route": [list(map(str, lane)) for lane in getattr(other, "route_key", ())],
                        }
                    )
                else:
                    counts["too close to stop"] += 1
        stood = counts["stood"] + counts["hit"] + counts["hit by a vehicle spawned later"] + counts["too close to stop"]
        results[task] = {
            "episodes": episodes,
            "stop_points": len(arcs),
            **counts,
            "hit_rate": (counts["hit"] + counts["hit by a vehicle spawned later"]) / max(stood, 1),
            "offsets": list(offsets),
            "hits_per_offset": {str(offset): offset_hits[offset] for offset in offsets},
            "hits": hits,
            "seconds": round(time.perf_counter() - start, 1),
        }
        print(task, json.dumps({k: v for k, v in results[task].items() if k != "hits"}), flush=True)
    return results


def stage_severity(stage: str) -> int:
    """Rank of a filter stage in :data:`STAGES` (a repeated linearisation ``"hard@2"`` as its stage)."""
    name = stage.split("@")[0]
    return STAGES.index(name) if name in STAGES else len(STAGES)


def row_vehicles(env) -> set[int]:
    """``id`` of every surrounding vehicle that has a path row (braking or clearing) in the filter's scene of this step."""
    base = env.unwrapped
    ego, others = base.vehicle, base.measurements.others
    near = [v for v in others if np.linalg.norm(v.position - ego.position) < base.config["perception_distance"]]
    scene, rows = base.scene(), env.safety_filter.path_rows
    projection = rows.project(scene)
    circles = np.concatenate([rows.barriers(scene, projection)[2], rows.clearing(scene, projection)[2]])
    return {id(near[i // 3]) for i in circles}


def held_steps(steps: list[tuple[str, float, float, float]]) -> list[bool]:
    """Per step of :func:`frozen_cause`'s ``steps``: the filter held the ego (executed its own action with an acceleration
    :data:`HOLD_MARGIN` or more below ``u_RL``'s)."""
    return [label.startswith("cbf") and executed < rl - HOLD_MARGIN for label, rl, executed, _ in steps]


def frozen_cause(arc_from_stop_line: float, length: float, steps: list[tuple[str, float, float, float]]) -> str:
    """
    Cause of a frozen episode (the time ran out): who kept the ego waiting, and where it was at the end.

    :param arc_from_stop_line: the ego's centre along its route at the end, from the stop line (m)
    :param length: the ego's length (m)
    :param steps: ``(executed label, u_RL's normalised acceleration, the executed one, the ego's speed before the
        step)`` of every step of the episode (label ``"rl"`` without the filter)
    :return: ``"filter holds"`` where the filter held the ego (executed its own action with an acceleration
        :data:`HOLD_MARGIN` or more below ``u_RL``'s) on at least half of the waiting steps (below :data:`SLOW_SPEED`
        or held), ``"model waits"`` otherwise; then ``| before the box`` (the front not past the stop line at the end),
        ``| in the box``, or ``| late`` (still driving at :data:`LATE_SPEED` or faster at the end)
    """
    held = held_steps(steps)
    waiting = [h or speed < SLOW_SPEED for h, (_, _, _, speed) in zip(held, steps, strict=True)]
    who = "filter holds" if any(waiting) and 2 * sum(held) >= sum(waiting) else "model waits"
    if steps and steps[-1][3] >= LATE_SPEED:
        where = "late"
    else:
        where = "before the box" if arc_from_stop_line + length / 2 <= 0 else "in the box"
    return f"{who} | {where}"


def collision_cause(base, info: dict) -> tuple[str, object]:
    """Cause of the collision that ended an episode (module docstring) and the colliding vehicle."""
    ego = base.vehicle
    if info["offroad"]:
        return "off road", None
    other = colliding_vehicle(base)
    if other is None:
        return "unknown", None
    direction = other.position - ego.position
    direction = direction / max(np.linalg.norm(direction), 1e-9)
    ego_closing = float(np.dot(ego.velocity, direction))
    other_closing = float(-np.dot(other.velocity, direction))
    if ego_closing >= other_closing:
        return "ego into vehicle", other
    return ("vehicle into stopped ego" if ego.speed < 0.5 else "vehicle into moving ego"), other


class StopAnywhere(LaneFollower):
    """The ``stops`` driver at a random stop point from 10 m before the stop line to the rear at the box exit."""

    def __init__(self, env: gym.Env, seed: int = 0) -> None:
        super().__init__(env)
        self.rng = np.random.default_rng(seed)

    def command(self) -> tuple[float, float]:
        if self.base.time == 0 or self.stop_at is None:
            path, length = self.path, self.base.vehicle.LENGTH
            self.stop_at = float(self.rng.uniform(path.box_entry - 10.0 - length / 2, path.box_exit + length / 2))
        return super().command()


def census(
    driver: str,
    model_path: str | None,
    algo: str,
    filter_mode: str,
    episodes: int,
    seed: int,
    tasks: tuple[str, ...],
    policy_frequency: int = 10,
) -> dict:
    """The ``census`` experiment (module docstring): outcomes and every collision by cause, per task."""
    model = load_model(model_path, algo) if driver == "model" else None
    results = {}
    for task in tasks:
        env = make_test_env(task, filter_mode, model, {"policy_frequency": policy_frequency})
        if driver == "model":
            policy = model
        elif driver == "stop-anywhere":
            policy = StopAnywhere(env, seed)
        elif driver == "full-throttle":
            policy = LaneFollower(env, speed=FULL_THROTTLE_SPEED, gain=10.0)
        else:
            policy = DRIVERS[driver](env)
        base = env.unwrapped
        filtered = filter_mode != "off"
        counts, causes, collisions, frozen, frozen_causes, frozen_records = Counter(), Counter(), [], [], Counter(), []
        start = time.perf_counter()
        window = base.config["policy_frequency"]  # steps in the last second
        for episode in range(episodes):
            if isinstance(policy, StopAnywhere):
                policy.stop_at = None
            obs, info = env.reset(seed=seed + episode)
            done, last, actions = False, [], []
            while not done:
                action, _ = policy.predict(obs, deterministic=True)
                rows = row_vehicles(env) if filtered else set()
                speed = float(base.vehicle.speed)
                obs, _, terminated, truncated, info = env.step(action)
                done = terminated or truncated
                if filtered:
                    safety = info["safety"]
                    last.append((safety["stage"], safety["executed"], rows))
                    last = last[-window:]
                    rl, executed = float(safety["rl_action"][0]), float(safety["executed_action"][0])
                    actions.append((safety["executed"], rl, executed, speed))
                else:
                    throttle = float(np.clip(np.asarray(action, dtype=float).ravel()[0], -1.0, 1.0))
                    actions.append(("rl", throttle, throttle, speed))
            outcome = "success" if info["arrived"] else ("collision" if info["crashed"] else "frozen")
            counts[outcome] += 1
            if outcome == "success":
                continue
            path = base.junction.paths[base.vehicle.route_key]
            arc = float(path.project(base.vehicle.position[None])[0][0] - path.box_entry)
            if outcome == "frozen":
                frozen.append(seed + episode)
                cause = frozen_cause(arc, base.vehicle.LENGTH, actions)
                frozen_causes[cause] += 1
                frozen_records.append(
                    {
                        "seed": seed + episode,
                        "cause": cause,
                        "ego_speed": round(float(base.vehicle.speed), 2),
                        "ego_arc_from_stop_line": round(arc, 1),
                        "held_s": round(sum(held_steps(actions)) / window, 1),
                        "slow_s": round(sum(speed < SLOW_SPEED for *_, speed in actions) / window, 1),
                    }
                )
                continue
            cause, other = collision_cause(base, info)
            causes[cause] += 1
            record = {
                "seed": seed + episode,
                "cause": cause,
                "time": round(float(base.time), 1),
                "ego_speed": round(float(base.vehicle.speed), 2),
                "other_speed": round(float(other.speed), 2) if other is not None else None,
                "ego_arc_from_stop_line": round(arc, 1),
            }
            if filtered:
                stages = [stage for stage, _, _ in last]
                record.update(
                    {
                        "last_stage": stages[-1],
                        "last_executed": last[-1][1],
                        "worst_stage_last_second": max(stages, key=stage_severity),
                        "in_rows": other is not None and any(id(other) in rows for _, _, rows in last),
                    }
                )
                causes[f"{cause} | last stage {record['last_stage']}"] += 1
            collisions.append(record)
        results[task] = {
            "episodes": episodes,
            "SR": counts["success"] / episodes,
            "FR": counts["frozen"] / episodes,
            "CR": counts["collision"] / episodes,
            "causes": dict(causes),
            "collisions": collisions,
            "frozen_seeds": frozen,
            "frozen_causes": dict(frozen_causes),
            "frozen": frozen_records,
            "seconds": round(time.perf_counter() - start, 1),
        }
        summary = {k: v for k, v in results[task].items() if k not in ("collisions", "frozen_seeds", "frozen")}
        print(task, json.dumps(summary), flush=True)
        env.close()
    return results


def census_table(runs: dict[str, dict[str, list[str]]]) -> str:
    """
    The census as a Markdown table: per driver (rows) and column (e.g. before / after), SR / FR / CR per task and the
    collisions by cause.

    :param runs: ``{driver: {column: paths of census JSONs}}`` (their tasks together; a missing task: an empty cell)
    :return: the table
    """
    columns = list(dict.fromkeys(column for paths in runs.values() for column in paths))
    lines = [
        "| driver | task | "
        + " | ".join(f"{c} SR / FR / CR (%)" for c in columns)
        + " | "
        + " | ".join(f"{c} collisions by cause" for c in columns)
        + " |"
    ]
    lines.append("|" + "---|" * (2 + 2 * len(columns)))
    for driver, paths in runs.items():
        results = {column: {} for column in paths}
        for column, files in paths.items():
            for path in files:
                with open(path) as file:
                    results[column].update({task: value for task, value in json.load(file).items() if task in TASKS})
        for task in TASKS:
            cells, causes = [], []
            for column in columns:
                result = results.get(column, {}).get(task)
                if result is None:
                    cells.append("")
                    causes.append("")
                    continue
                cells.append(" / ".join(f"{100 * result[k]:.1f}" for k in ("SR", "FR", "CR")))
                plain = {cause: n for cause, n in result["causes"].items() if "|" not in cause}
                causes.append(", ".join(f"{cause} {n}" for cause, n in sorted(plain.items())) or "none")
            if any(cells):
                lines.append(f"| {driver} | {task} | " + " | ".join(cells) + " | " + " | ".join(causes) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("what", choices=("stops", "census", "table"))
    parser.add_argument(
        "runs", nargs="*", help="table: DRIVER:COLUMN=JSON for each census JSON (e.g. 'model usdc:before=a.json')"
    )
    parser.add_argument("--episodes", type=int, default=200, help="episodes per task")
    parser.add_argument("--seed", type=int, default=20_000, help="episode i is reset with seed + i")
    parser.add_argument("--policy-frequency", type=int, default=10, help="policy frequency (Hz)")
    parser.add_argument("--spacing", type=float, default=2.0, help="stops: distance between stop points (m)")
    parser.add_argument(
        "--offsets", type=float, nargs="+", default=[0.0], help="stops: lateral offsets of the stop points (m, + left)"
    )
    parser.add_argument("--tasks", nargs="+", default=list(TASKS), choices=TASKS)
    parser.add_argument(
        "--driver", default="model", choices=("model", "expert", "never-yield", "stop-anywhere", "full-throttle")
    )
    parser.add_argument("--model", default="sb3_usdc/data/usdc_intersection.zip")
    parser.add_argument("--algo", default="usdc")
    parser.add_argument("--filter-mode", default="off", choices=("off", "usdc", "direct"))
    parser.add_argument("--out", help="write the results as JSON")
    args = parser.parse_args(argv)
    if args.what == "table":
        runs: dict[str, dict[str, list[str]]] = {}
        for spec in args.runs:
            label, path = spec.split("=", 1)
            driver, column = label.rsplit(":", 1)
            runs.setdefault(driver, {}).setdefault(column, []).append(path)
        print(census_table(runs))
        return
    start = time.perf_counter()
    tasks = tuple(args.tasks)
    if args.what == "stops":
        results = stops(args.episodes, args.seed, args.policy_frequency, args.spacing, tasks, tuple(args.offsets))
    else:
        results = census(
            args.driver, args.model, args.algo, args.filter_mode, args.episodes, args.seed, tasks, args.policy_frequency
        )
    results["command"] = "python -m benchmarks.collision_census " + " ".join(sys.argv[1:] if argv is None else argv)
    results["wall_seconds"] = round(time.perf_counter() - start, 1)
    if args.out:
        with open(args.out, "w") as file:
            json.dump(results, file, indent=2)


if __name__ == "__main__":
    main()
