"""
Do the QP back-ends ``"fast"`` and ``"cvxpy"`` (Clarabel) make the same decision behind the wrapper (issue 23)?

Every problem (scene, ``u_RL``) is stepped through :meth:`HOCBFSafetyFilter.action` once per back-end, each wrapper
around a :class:`ReplayEnv` that serves the problem's scene and observation, and the two ``info["safety"]`` reports
are compared on three decisions:

* ``stage``: the ladder stage;
* ``intervened``: whether the filter changed the action;
* ``executed``: the executed label (``rl`` / ``cbf`` / ``rl-unsafe`` / ``cbf-unsafe``), in mode ``usdc`` after the
  critics' vote (E31).

Problems are those of :mod:`benchmarks.filter_fuzz` (its helpers): real intersection scenes (scripted drivers at 5
and 10 Hz, each step with the driver's action and a uniform random one, and the step's observation) and synthetic
scenes with random actions. Modes, for both row sets (``"path"``, ``"paper"``):

* ``direct``: margin ``W(0)``, no vote; real and synthetic problems;
* ``usdc``: the shipped model (``sb3_usdc/data/usdc_intersection.zip``) attached: its critics give sigma_JU of
  ``u_RL``, its running buffer (1,000 values saved with it, not updated here) the percentile ``p`` of the margin
  ``W(p)`` (the wrapper's default ``margin_signal``) and of the vote, held where the ``hard`` or ``relaxed`` stage
  changed the action; ``margin_gain`` 1 (the default) and 20 (more problems at the ``relaxed`` stage). Real problems
  only: the model reads the intersection's observation.

Usage (one core; ``benchmarks/RESULTS.md``, "Back-end agreement")::

    OMP_NUM_THREADS=1 python -m benchmarks.backend_agreement --real 6000 --synthetic 2000 \\
        --out benchmarks/results/backend_agreement.json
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

from benchmarks.filter_fuzz import ROW_SETS, real_problems, synthetic_problems
from sb3_usdc import USDC
from sb3_usdc.safety import HOCBFSafetyFilter, attach_model

PAIR = ("fast", "cvxpy")
MODES = (("direct", 1.0), ("usdc", 1.0), ("usdc", 20.0))
"""(wrapper mode, ``margin_gain``)."""
DECISIONS = ("stage", "intervened", "executed")


class ReplayEnv(gym.Env):
    """
    Serves one stored problem to :class:`HOCBFSafetyFilter`: ``reset(options={"scene": ..., "observation": ...})``
    returns the observation, :meth:`scene` the scene. Never stepped: only the wrapper's ``action`` is called.

    :param observation_space: the space of the stored observations
    """

    def __init__(self, observation_space: gym.spaces.Space):
        self.observation_space = observation_space
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self._scene = None

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        super().reset(seed=seed)
        self._scene = options["scene"]
        return options["observation"], {}

    def scene(self):
        """The stored problem's scene."""
        return self._scene

    def step(self, action: np.ndarray):
        raise NotImplementedError("ReplayEnv serves one scene to HOCBFSafetyFilter.action; it is never stepped")


def compare(
    problems: list[tuple[Any, np.ndarray, np.ndarray, str]], space: gym.spaces.Space, rows: str, mode: str, gain: float, model
) -> dict[str, Any]:
    """
    Step every problem through one wrapper per back-end of :data:`PAIR`; count agreement per decision and source.

    :param problems: (scene, physical ``u_RL``, observation, source)
    :param model: the USDC model whose estimator mode ``usdc`` uses (None for ``direct``)
    """
    wrappers = {}
    for backend in PAIR:
        wrappers[backend] = HOCBFSafetyFilter(ReplayEnv(space), mode=mode, constraints=rows, margin_gain=gain, backend=backend)
        if model is not None:
            attach_model(wrappers[backend], model)
    counts: Counter = Counter()
    max_action_diff, disagreements, start = 0.0, [], time.perf_counter()
    for k, (scene, u_rl, observation, source) in enumerate(problems):
        reports = {}
        for backend, wrapper in wrappers.items():
            wrapper.reset(options={"scene": scene, "observation": observation})
            wrapper.action(scene.to_normalized(u_rl))
            reports[backend] = wrapper.last_report
        fast, reference = (reports[b] for b in PAIR)
        same = {d: getattr(fast, d) == getattr(reference, d) for d in DECISIONS}
        counts[f"{source}:problems"] += 1
        for decision, agrees in same.items():
            counts[f"{source}:agree:{decision}"] += agrees
        counts[f"{source}:agree:all"] += all(same.values())
        counts[f"{source}:fast:stage:{fast.stage}"] += 1
        counts[f"{source}:fast:executed:{fast.executed}"] += 1
        counts[f"{source}:votes"] += bool(np.isfinite(fast.vote_share))
        if all(same.values()):
            max_action_diff = max(max_action_diff, float(np.max(np.abs(fast.executed_action - reference.executed_action))))
        elif len(disagreements) < 20:
            disagreements.append(
                {"index": k, "source": source}
                | {b: {d: getattr(r, d) for d in (*DECISIONS, "p", "vote_share")} for b, r in reports.items()}
            )
    return {
        "counts": dict(counts),
        "max_action_diff_when_agreeing": max_action_diff,
        "disagreements": disagreements,
        "seconds": time.perf_counter() - start,
    }


def summary_line(key: str, result: dict[str, Any]) -> str:
    """One printed line: agreement per decision and source."""
    counts = result["counts"]
    parts = []
    for source in ("real", "synthetic"):
        n = counts.get(f"{source}:problems", 0)
        if n:
            agree = ", ".join(f"{d} {counts[f'{source}:agree:{d}']}" for d in (*DECISIONS, "all"))
            parts.append(f"{source} {n}: {agree} ({100 * counts[f'{source}:agree:all'] / n:.3f} % all)")
    return (
        f"{key:18s} " + "; ".join(parts) + f"; votes {counts.get('real:votes', 0)}; "
        f"max |du| {result['max_action_diff_when_agreeing']:.1e}; {result['seconds']:.0f} s"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--real", type=int, default=6000, help="environment steps to collect (2 problems each)")
    parser.add_argument("--synthetic", type=int, default=2000, help="synthetic problems (mode direct only)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--model", default="sb3_usdc/data/usdc_intersection.zip", help="USDC model for mode usdc")
    parser.add_argument("--out", type=Path, default=None, help="JSON file for the results")
    args = parser.parse_args()
    torch.set_num_threads(1)
    start = time.perf_counter()
    model = USDC.load(args.model, device="cpu")
    real = [(s, u, obs, "real") for s, u, obs in real_problems(args.real, args.seed)]
    zeros = np.zeros(model.observation_space.shape, dtype=np.float32)  # synthetic scenes have no observation
    synthetic = [(s, u, zeros, "synthetic") for s, u in synthetic_problems(args.synthetic, args.seed)]
    print(f"{len(real)} real and {len(synthetic)} synthetic problems in {time.perf_counter() - start:.0f} s", flush=True)
    results = {}
    for rows in ROW_SETS:
        for mode, gain in MODES:
            key = f"{rows}/{mode}" if mode == "direct" else f"{rows}/{mode}/gain{gain:g}"
            if mode == "direct":
                results[key] = compare(real + synthetic, model.observation_space, rows, mode, gain, None)
            else:
                results[key] = compare(real, model.observation_space, rows, mode, gain, model)
            print(summary_line(key, results[key]), flush=True)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        record = {"args": vars(args) | {"out": str(args.out)}, "results": results}
        args.out.write_text(json.dumps(record, indent=1, default=str))


if __name__ == "__main__":
    main()
