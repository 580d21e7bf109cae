"""
Fuzz of the safety filter: do the two QP back-ends agree, and how often does the soft stage pass a raw u_RL through?

Problems (scene, u_RL, sigma) come from two sources:

* **real scenes**: rollouts of the intersection (no filter, default traffic, random tasks) with scripted drivers
  (``random``: uniform actions; ``follower``: ``LaneFollower(speed=10)``, never yields; ``expert``:
  ``RuleBasedExpert``), at 5 and 10 Hz; every step gives two problems, the driver's own action and a uniform random
  one (a policy that knows nothing);
* **synthetic scenes**: :func:`~sb3_usdc.safety.synthetic.random_scenes` with uniform random actions.

Each problem is solved by ``SafetyFilter.solve`` with every back-end (``"fast"`` against ``"cvxpy"``, and ``"daqp"``
against ``"fast"``), for both row sets
(``"paper"``, ``"path"``) and two margins: ``direct`` (``sigma = 0``, the Dir-CBF margin ``W(0)``) and ``usdc``
(``W`` of a percentile ``p`` drawn uniformly in [0, 1], the wrapper's default ``margin_signal``, with ``margin_gain``
1 and 20: the larger gain sends more problems to the ``relaxed`` stage). Agreement means the same ladder stage, the
same ``intervened`` and the same ``meets_rows``: then the wrapper's executed label (``rl`` / ``cbf`` / ``-unsafe``)
and whether a vote (E31) is held are the same, whatever the critics say. Also reported: the largest difference of
the returned actions where the stages agree, and the share of real problems where the soft stage returns ``u_RL`` as
it is although it breaks a row (``soft``, not intervened, not meeting the rows) per back-end, with the classes of
the rows it breaks.

With ``--closed-loop N`` it counts instead, among all filter calls of ``N`` closed-loop episodes per task (the
shipped model behind the filter, 10 Hz, episode ``i`` reset with seed ``--seed + i`` as in the collision census;
for each of ``--rows`` and ``--modes``, default ``usdc``), the stages, the outcomes and the raw soft ``u_RL``
(:func:`closed_loop`).

Usage (one core, ~5 minutes on the shared 2-core machine: 48 s to collect 14,000 problems, 27-66 s per
configuration; ``benchmarks/RESULTS.md``, "Safety-filter fuzz")::

    OMP_NUM_THREADS=1 python -m benchmarks.filter_fuzz --real 6000 --synthetic 2000 --out benchmarks/results/filter_fuzz.json
    OMP_NUM_THREADS=1 python -m benchmarks.filter_fuzz --closed-loop 50 --seed 20000 --rows path --out X.json
"""

from __future__ import annotations

import argparse
import json
import time
from collections import Counter
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from sb3_usdc.envs import ENV_ID, TASKS, register_envs
from sb3_usdc.envs.drivers import LaneFollower, RuleBasedExpert
from sb3_usdc.evaluate import load_model, make_test_env
from sb3_usdc.metrics import episode_outcome
from sb3_usdc.safety import HOCBFSafetyFilter, attach_model
from sb3_usdc.safety.filter import FilterResult, SafetyFilter
from sb3_usdc.safety.ladder import BACKENDS, LEAST_VIOLATION_SPEED, LinearRows
from sb3_usdc.safety.pareto import admissible_actions, lattice_violations
from sb3_usdc.safety.synthetic import random_scenes
from sb3_usdc.scene import Scene

DRIVERS = ("random", "follower", "expert")
FREQUENCIES = (5, 10)
CONFIGS = (("direct", 1.0), ("usdc", 1.0), ("usdc", 20.0))
"""(margin, margin_gain): ``direct`` solves with sigma 0, ``usdc`` with a uniform percentile."""
ROW_SETS = ("paper", "path")
GRID = 81
"""Lattice points per input of the search for an action better than a raw soft ``u_RL`` (:func:`raw_soft_evidence`)."""


def real_problems(n_steps: int, seed: int = 0) -> list[tuple[Scene, np.ndarray, np.ndarray]]:
    """
    ``2 * n_steps`` problems from rollouts of the intersection: each step's scene with the driver's action and with a
    uniform random one (physical units), and the step's observation (what a model's critics would read). Drivers and
    policy frequencies take turns by episode.
    """
    register_envs()
    rng = np.random.default_rng(seed)
    problems: list[tuple[Scene, np.ndarray, np.ndarray]] = []
    episode = 0
    while len(problems) < 2 * n_steps:
        name, frequency = DRIVERS[episode % len(DRIVERS)], FREQUENCIES[(episode // len(DRIVERS)) % len(FREQUENCIES)]
        env = gym.make(ENV_ID, config={"policy_frequency": frequency})
        obs, _ = env.reset(seed=seed * 100_000 + episode)
        scripted = LaneFollower(env, speed=10.0) if name == "follower" else RuleBasedExpert(env) if name == "expert" else None
        done = False
        while not done and len(problems) < 2 * n_steps:
            action = rng.uniform(-1.0, 1.0, 2) if scripted is None else scripted.predict(obs)[0]
            scene = env.unwrapped.scene()
            problems.append((scene, scene.to_physical(action), obs))
            problems.append((scene, scene.to_physical(rng.uniform(-1.0, 1.0, 2)), obs))
            obs, _, terminated, truncated, _ = env.step(np.asarray(action, dtype=np.float32))
            done = terminated or truncated
        env.close()
        episode += 1
    return problems


def synthetic_problems(n: int, seed: int = 0) -> list[tuple[Scene, np.ndarray]]:
    """``n`` synthetic scenes (:func:`random_scenes`) with uniform random actions."""
    rng = np.random.default_rng(seed + 1)
    return [(scene, scene.to_physical(rng.uniform(-1.0, 1.0, 2))) for scene in random_scenes(n, seed)]


def violated_classes(flt: SafetyFilter, scene: Scene, u: np.ndarray, margin: float) -> list[str]:
    """
    Which kinds of row the physical action ``u`` breaks at margin ``margin`` (exact condition, normalised, filter
    tolerance): ``road`` (kerb and lane-corridor rows), ``ahead`` (obstacle rows braking helps, ``A_i0 < 0``),
    ``behind`` (obstacle rows braking makes worse, ``A_i0 > 0``), ``fixed`` (obstacle rows the acceleration does not
    change).
    """
    rows, road = flt.rows(scene)
    q = np.array([u[0], np.tan(u[1])])
    matrix, _ = rows.linearize(q)
    norms = np.maximum(np.hypot(matrix[:, 0], matrix[:, 1]), 1e-12)
    broken = (rows.values(q) - margin) / norms < -flt.tol
    kinds = []
    for i in np.flatnonzero(broken):
        slope = matrix[i, 0] / norms[i]
        kinds.append("road" if road[i] else "ahead" if slope < -1e-9 else "behind" if slope > 1e-9 else "fixed")
    return sorted(set(kinds))


def raw_soft_evidence(flt: SafetyFilter, scene: Scene, u_rl: np.ndarray, grid: int = GRID) -> dict[str, Any]:
    """
    Is there a better action than ``u_RL`` where the soft stage returns it as it is? A search of the filter's own box
    (:meth:`SafetyFilter.qp_box` with its steering limits), of the actions that brake no harder than ``u_RL`` as the
    ego carries it out (:func:`~sb3_usdc.safety.pareto.admissible_actions`: the soft stage's search), on a ``grid x
    grid`` lattice plus ``u_RL``, on the exact rows at the soft stage's margin ``W(0)``, violations normalised by the
    rows' gradient norms at ``u_RL`` (the filter's units):

    * ``reachable``: some lattice action meets every row ``u_RL`` breaks;
    * ``best_gain``: the largest drop of the total violation (all rows) over the lattice, as a share of ``u_RL``'s;
    * ``pareto_gain``: the same among actions that make no row worse (a "better action" in every row's sense);
    * ``braking_pareto_gain``: ``pareto_gain`` over every action that does not reverse the ego (acceleration
      ``>= -v / dt``, harder braking than ``u_RL`` included);
    * ``overlapping``: a broken row's ``h`` is already negative (the ego is over the line now: no input undoes that
      within one step);
    * ``slow``: the ego moves below ``LEAST_VIOLATION_SPEED`` (the soft stage then keeps u_RL's steering).
    """
    low, high = flt.qp_box(scene)
    target = np.clip(np.array([u_rl[0], np.tan(u_rl[1])]), low, high)
    low, high = flt.steering_limits(low, high, target, scene.ego_state[2], scene.wheelbase)
    rows, _ = flt.rows(scene)
    margin = flt.margin(scene.dt, 0.0)
    norms = LinearRows.around(rows, target).norms
    search_low, carried_out = admissible_actions(low, high, target, float(scene.ego_state[2]), scene.dt)
    _, lattice, own = lattice_violations(rows, carried_out, search_low, high, margin, norms, grid)
    violation = np.hstack([lattice, own[:, None]])  # (rows, points), the last point u_RL
    broken = own > flt.tol
    total, own_total = violation.sum(axis=0), own.sum()
    no_worse = np.all(violation <= own[:, None] + 1e-12, axis=0)
    stopping_low = np.array([min(-scene.ego_state[2] / scene.dt, carried_out[0]), low[1]])
    _, braking, _ = lattice_violations(rows, carried_out, np.maximum(low, stopping_low), high, margin, norms, grid)
    braking_no_worse = np.all(braking <= own[:, None] + 1e-12, axis=0)
    braking_best = min(own_total, float(braking.sum(axis=0)[braking_no_worse].min(initial=np.inf)))
    return {
        "reachable": bool(np.any(np.all(violation[broken] <= flt.tol, axis=0))),
        "best_gain": float((own_total - total.min()) / own_total),
        "pareto_gain": float((own_total - total[no_worse].min()) / own_total),
        "braking_pareto_gain": float((own_total - braking_best) / own_total),
        "overlapping": bool(np.any(rows.h[broken] < 0.0)),
        "slow": bool(scene.ego_state[2] < LEAST_VIOLATION_SPEED),
    }


def executed_label(result: FilterResult) -> str:
    """The wrapper's ``info["safety"]["executed"]`` before the vote (``HOCBFSafetyFilter.action``)."""
    owner = "cbf" if result.intervened else "rl"
    return owner if result.meets_rows else f"{owner}-unsafe"


def summarise_evidence(cases: list[dict[str, Any]]) -> dict[str, Any]:
    """
    Per class of broken rows and speed (``slow``: below ``LEAST_VIOLATION_SPEED``, ``moving``): how many raw soft
    ``u_RL``, and what the search for a better action found.
    """
    summary: dict[str, Any] = {}
    for kind in sorted({(case["classes"], case["slow"]) for case in cases}):
        group = [case for case in cases if (case["classes"], case["slow"]) == kind]
        summary[f"{kind[0]}/{'slow' if kind[1] else 'moving'}"] = {
            "n": len(group),
            "reachable": sum(case["reachable"] for case in group),
            "overlapping": sum(case["overlapping"] for case in group),
            "max_best_gain": max(case["best_gain"] for case in group),
            "median_best_gain": float(np.median([case["best_gain"] for case in group])),
            "max_pareto_gain": max(case["pareto_gain"] for case in group),
            "median_pareto_gain": float(np.median([case["pareto_gain"] for case in group])),
            "max_braking_pareto_gain": max(case["braking_pareto_gain"] for case in group),
            "median_braking_pareto_gain": float(np.median([case["braking_pareto_gain"] for case in group])),
        }
    return summary


def fuzz(
    problems: list[tuple[Scene, np.ndarray, str]],
    seed: int = 0,
    row_sets: tuple[str, ...] = ROW_SETS,
    margins: tuple[str, ...] = ("direct", "usdc"),
) -> dict[str, Any]:
    """
    Solve every problem with both back-ends in every configuration: counts of agreement (stage and executed label),
    of stages and of raw soft ``u_RL`` (with :func:`raw_soft_evidence` for the real ones, fast back-end).

    :param margins: the margins of :data:`CONFIGS` to run (the raw soft ``u_RL`` do not depend on it: the soft stage
        uses ``W(0)``)
    """
    rng = np.random.default_rng(seed + 2)
    percentiles = rng.uniform(0.0, 1.0, len(problems))
    results: dict[str, Any] = {}
    for rows in row_sets:
        for margin, gain in (config for config in CONFIGS if config[0] in margins):
            key = f"{rows}/{margin}/gain{gain:g}"
            filters = {b: SafetyFilter(constraints=rows, margin_gain=gain, backend=b) for b in BACKENDS}
            counts: Counter = Counter()
            evidence: list[dict[str, Any]] = []
            max_action_diff, start = 0.0, time.perf_counter()
            disagreements = []
            for k, (scene, u_rl, source) in enumerate(problems):
                sigma = 0.0 if margin == "direct" else float(percentiles[k])
                out = {b: filters[b].solve(scene, u_rl, sigma) for b in BACKENDS}
                counts[f"{source}:problems"] += 1
                fast, reference = out["fast"], out["cvxpy"]
                same = fast.stage == reference.stage and executed_label(fast) == executed_label(reference)
                counts[f"{source}:agree"] += same
                daqp = out["daqp"]  # the C back-end against the exact one it stands in for
                counts[f"{source}:daqp:agree"] += daqp.stage == fast.stage and executed_label(daqp) == executed_label(fast)
                if same:
                    max_action_diff = max(max_action_diff, float(np.max(np.abs(fast.action - reference.action))))
                elif len(disagreements) < 20:
                    disagreements.append(
                        {b: (out[b].stage, executed_label(out[b]), out[b].statuses) for b in BACKENDS} | {"index": k}
                    )
                for b in BACKENDS:
                    r = out[b]
                    counts[f"{source}:{b}:stage:{r.stage}"] += 1
                    counts[f"{source}:{b}:executed:{executed_label(r)}"] += 1
                    if r.stage == "soft" and not r.intervened and not r.meets_rows:
                        counts[f"{source}:{b}:raw_soft"] += 1
                if source == "real" and fast.stage == "soft" and not fast.intervened and not fast.meets_rows:
                    kinds = violated_classes(filters["fast"], scene, u_rl, filters["fast"].margin(scene.dt, 0.0))
                    evidence.append({"index": k, "classes": "+".join(kinds)} | raw_soft_evidence(filters["fast"], scene, u_rl))
            real, synth = counts["real:problems"], counts["synthetic:problems"]
            results[key] = {
                "counts": dict(counts),
                "agreement_real": counts["real:agree"] / max(real, 1),
                "agreement_all": (counts["real:agree"] + counts["synthetic:agree"]) / max(real + synth, 1),
                "max_action_diff_when_agreeing": max_action_diff,
                "raw_soft_real": counts["real:fast:raw_soft"] / max(real, 1),
                "raw_soft_evidence_real": summarise_evidence(evidence),
                "raw_soft_cases_real": evidence,
                "disagreements": disagreements,
                "seconds": time.perf_counter() - start,
            }
            print(
                f"{key:22s} agree real {counts['real:agree']}/{real} ({100 * results[key]['agreement_real']:.3f} %), "
                f"synthetic {counts['synthetic:agree']}/{synth}; raw soft u_RL (real, fast/cvxpy) "
                f"{counts['real:fast:raw_soft']}/{counts['real:cvxpy:raw_soft']} "
                f"({100 * results[key]['raw_soft_real']:.3f} %); max |du| {max_action_diff:.1e}; daqp = fast "
                f"{counts['real:daqp:agree']}/{real} real, {counts['synthetic:daqp:agree']}/{synth} synthetic; "
                f"{time.perf_counter() - start:.0f} s",
                flush=True,
            )
            for kind, found in results[key]["raw_soft_evidence_real"].items():
                print(f"    {kind or '-'}: {found}", flush=True)
    return results


def closed_loop(
    episodes: int,
    seed: int,
    tasks: tuple[str, ...],
    model_path: str,
    rows: tuple[str, ...] = ("path",),
    modes: tuple[str, ...] = ("usdc",),
) -> dict[str, Any]:
    """
    Per row set, mode and task, the filter calls of ``episodes`` closed-loop episodes (the model of ``model_path``
    behind the filter, 10 Hz; episode ``i`` reset with seed ``seed + i``): their stages and executed labels, the
    episode outcomes, and the raw soft ``u_RL`` (stage ``soft``, not intervened: ``u_RL`` executed as it is although
    it breaks a row), per class of the rows it breaks with the search for a better action (:func:`raw_soft_evidence`,
    :func:`summarise_evidence`).

    :param rows: the filter's ``constraints`` to run ("path", the default, and/or "paper")
    :param modes: the filter's modes to run ("usdc" and/or "direct")
    """
    model = load_model(model_path, "usdc")
    results: dict[str, Any] = {}
    for constraints in rows:
        for mode in modes:
            for task in tasks:
                env = HOCBFSafetyFilter(make_test_env(task, "off", model), mode=mode, constraints=constraints)
                if mode == "usdc":
                    attach_model(env, model)
                counts: Counter = Counter()
                cases: list[dict[str, Any]] = []
                start = time.perf_counter()
                for episode in range(episodes):
                    obs, _ = env.reset(seed=seed + episode)
                    done, step = False, 0
                    while not done:
                        action = model.predict(obs, deterministic=True)[0]
                        scene = env.unwrapped.scene()
                        obs, _, terminated, truncated, info = env.step(action)
                        done = terminated or truncated
                        safety = info["safety"]
                        counts["calls"] += 1
                        counts[f"stage:{safety['stage']}"] += 1
                        counts[f"executed:{safety['executed']}"] += 1
                        if safety["stage"] == "soft" and not safety["intervened"]:
                            counts["raw_soft"] += 1
                            u_rl = scene.to_physical(np.clip(action, -1.0, 1.0))
                            flt = env.safety_filter
                            classes = "+".join(violated_classes(flt, scene, u_rl, flt.margin(scene.dt, 0.0)))
                            # the soft stage's decisions (statuses) again: they depend on W(0) only, not on sigma
                            statuses = flt.solve(scene, u_rl, 0.0).statuses
                            where = {"task": task, "seed": seed + episode, "step": step, "speed": float(scene.ego_state[2])}
                            evidence = raw_soft_evidence(flt, scene, u_rl)
                            cases.append({"classes": classes, **evidence, **where, "statuses": statuses})
                        step += 1
                    counts[f"outcome:{episode_outcome(info)}"] += 1
                env.close()
                key = f"{constraints}/{mode}/{task}"
                results[key] = {"counts": dict(counts), "raw_soft_share": counts["raw_soft"] / max(counts["calls"], 1)}
                results[key]["raw_soft_classes"] = summarise_evidence(cases) if cases else {}
                results[key]["raw_soft_cases"] = cases
                print(f"{key}: {counts['raw_soft']} raw soft u_RL in {counts['calls']} filter calls; {dict(counts)}; "
                      f"{time.perf_counter() - start:.0f} s", flush=True)  # fmt: skip
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--real", type=int, default=6000, help="environment steps to collect (2 problems each)")
    parser.add_argument("--synthetic", type=int, default=2000, help="synthetic problems")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=None, help="JSON file for the results")
    parser.add_argument("--rows", nargs="+", choices=ROW_SETS, default=list(ROW_SETS), help="row sets to fuzz")
    parser.add_argument(
        "--margins", nargs="+", choices=("direct", "usdc"), default=["direct", "usdc"], help="margins of CONFIGS to run"
    )
    parser.add_argument("--closed-loop", type=int, default=0, help="episodes per task of the closed-loop count instead")
    parser.add_argument("--tasks", nargs="+", choices=TASKS, default=["left", "straight"], help="closed-loop tasks")
    parser.add_argument("--model", default="sb3_usdc/data/usdc_intersection.zip", help="closed-loop model")
    parser.add_argument("--modes", nargs="+", choices=("usdc", "direct"), default=["usdc"], help="closed-loop filter modes")
    args = parser.parse_args()
    torch.set_num_threads(1)
    if args.closed_loop > 0:
        results = closed_loop(args.closed_loop, args.seed, tuple(args.tasks), args.model, tuple(args.rows), tuple(args.modes))
        if args.out is not None:
            args.out.parent.mkdir(parents=True, exist_ok=True)
            args.out.write_text(json.dumps({"args": vars(args) | {"out": str(args.out)}, "results": results}, indent=1))
        return
    start = time.perf_counter()
    problems = [(s, u, "real") for s, u, _ in real_problems(args.real, args.seed)]
    problems += [(s, u, "synthetic") for s, u in synthetic_problems(args.synthetic, args.seed)]
    print(f"{len(problems)} problems collected in {time.perf_counter() - start:.0f} s", flush=True)
    results = fuzz(problems, args.seed, tuple(args.rows), tuple(args.margins))
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        summary = {"args": vars(args) | {"out": str(args.out)}, "n_problems": len(problems), "results": results}
        args.out.write_text(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
