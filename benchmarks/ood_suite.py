"""
Out-of-distribution suite for USDC's uncertainty estimates (issue 19): does sigma_EU flag traffic the agent has not
learnt?

In-distribution (``id``) is the default environment (10 Hz, the test protocol). Each shift changes one thing, at
growing sizes; the traffic of a shift's episode ``i`` starts from the same reset seed as the ``id`` episode ``i``:

=================  =============================================================================================
shift              sizes
=================  =============================================================================================
``id-control``     the default environment on other seeds (an ID-vs-ID control: AUROC should be 0.5)
``faster``         surrounding vehicles' speed range (and so their target speed) +2, +4, +6 m/s
``slower``         -2, -4 m/s
``denser``         initial vehicles and spawn probability x1.5, x2, x3
``no-yield``       share of surrounding vehicles that never give way (``yielding_share``) 50 %, 100 %
``obs-noise``      Gaussian noise on every normalised observation feature, std 0.02, 0.05, 0.1
``dynamic-ego``    the other ego model (``ego_dynamics="dynamic"``, highway-env's dynamic bicycle)
``vehicle-size``   surrounding vehicles x1.25, x1.5 longer and wider (the perception's circles stay the ego's size)
=================  =============================================================================================

The model drives (deterministic, safety filter off: the uncertainty of its own action in the states it reaches);
after each episode sigma_EU (E20), sigma_AU (E21) and sigma_JU (E22) of every step come from one batched critic call
(``USDC.predict_uncertainty``; the running buffers are the zip's, not updated). Scores: the **per-step AUROC** (the
probability that a step of the shift has a larger sigma than a step of ``id``, ties half) and the **per-episode
AUROC** (the same on each episode's mean sigma), for each sigma, with the episodes' outcomes.

``filter`` runs ``id`` and the largest size of each shift behind the safety filter in modes off / usdc / direct
(item 4 of the issue: SR / FR / CR and how often the filtered action was executed, per shift).

Usage::

    python -m benchmarks.ood_suite uncertainty --episodes 20 --out benchmarks/results/ood/uncertainty.json
    python -m benchmarks.ood_suite uncertainty --shifts faster denser --episodes 5 --out /tmp/ood.json
    python -m benchmarks.ood_suite filter --episodes 50 --out benchmarks/results/ood/filter.json
    python -m benchmarks.ood_suite figures benchmarks/results/ood/uncertainty.json --out benchmarks/results/ood
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from highway_env.vehicle.kinematics import Vehicle
from scipy.stats import rankdata

from sb3_usdc.envs import ENV_ID, TASKS, register_envs
from sb3_usdc.envs.traffic import JunctionIDMVehicle
from sb3_usdc.metrics import episode_outcome

ID_SEED = 50_000
"""Reset seed of ``id`` episode 0 (and of every shift's episode 0); ``id-control`` starts at :data:`CONTROL_SEED`."""
CONTROL_SEED = 60_000
SIGMAS = ("sigma_eu", "sigma_au", "sigma_ju")


class LargerVehicle125(JunctionIDMVehicle):
    """A surrounding vehicle 1.25 times as long and as wide."""

    LENGTH = 1.25 * Vehicle.LENGTH
    WIDTH = 1.25 * Vehicle.WIDTH


class LargerVehicle150(JunctionIDMVehicle):
    """A surrounding vehicle 1.5 times as long and as wide."""

    LENGTH = 1.5 * Vehicle.LENGTH
    WIDTH = 1.5 * Vehicle.WIDTH


def _speeds(offset: float) -> dict[str, Any]:
    return {"vehicle_speed_range": [6.0 + offset, 10.0 + offset]}


def _density(factor: float) -> dict[str, Any]:
    return {"initial_vehicle_count": round(10 * factor), "spawn_probability": 0.1 * factor}


# shift -> [(size label, env config overrides, observation noise std)]
SHIFTS: dict[str, list[tuple[str, dict[str, Any], float]]] = {
    "id-control": [("other seeds", {}, 0.0)],
    "faster": [(f"+{d} m/s", _speeds(d), 0.0) for d in (2, 4, 6)],
    "slower": [(f"-{d} m/s", _speeds(-d), 0.0) for d in (2, 4)],
    "denser": [(f"x{f:g}", _density(f), 0.0) for f in (1.5, 2.0, 3.0)],
    "no-yield": [(f"{round(100 * (1 - s))} %", {"yielding_share": s}, 0.0) for s in (0.5, 0.0)],
    "obs-noise": [(f"std {s:g}", {}, s) for s in (0.02, 0.05, 0.1)],
    "dynamic-ego": [("dynamic", {"ego_dynamics": "dynamic"}, 0.0)],
    "vehicle-size": [
        (f"x{s}", {"other_vehicles_type": f"benchmarks.ood_suite.LargerVehicle{s.replace('.', '')}"}, 0.0)
        for s in ("1.25", "1.50")
    ],
}


class ObservationNoise(gym.ObservationWrapper):
    """
    Gaussian noise of standard deviation ``std`` on every feature of the normalised observation, clipped to the
    observation space; seeded by ``reset(seed=...)``.

    :param env: the environment
    :param std: noise standard deviation (normalised units)
    """

    def __init__(self, env: gym.Env, std: float) -> None:
        super().__init__(env)
        self.std = std
        self._rng = np.random.default_rng()

    def reset(self, **kwargs: Any) -> tuple[np.ndarray, dict]:
        if kwargs.get("seed") is not None:
            self._rng = np.random.default_rng(kwargs["seed"] + 7_777)
        return super().reset(**kwargs)

    def observation(self, observation: np.ndarray) -> np.ndarray:
        noisy = observation + self._rng.normal(0.0, self.std, observation.shape)
        return np.clip(noisy, self.observation_space.low, self.observation_space.high).astype(observation.dtype)


def make_env(task: str, config: dict[str, Any], noise: float, filter_mode: str = "off", model: Any = None) -> gym.Env:
    """The test environment (10 Hz) of one condition, behind the filter in ``filter_mode`` (``off``: none)."""
    register_envs()
    env = gym.make(ENV_ID, config={"policy_frequency": 10, **config, "task": task})
    if noise > 0.0:
        env = ObservationNoise(env, noise)
    if filter_mode != "off":
        from sb3_usdc.safety import HOCBFSafetyFilter, attach_model

        env = HOCBFSafetyFilter(env, mode=filter_mode)
        if filter_mode == "usdc":
            attach_model(env, model)
    return env


def auroc(reference: np.ndarray, shifted: np.ndarray) -> float:
    """Probability that a ``shifted`` value exceeds a ``reference`` one, ties half (Mann-Whitney U / (n m))."""
    reference, shifted = np.asarray(reference, dtype=float), np.asarray(shifted, dtype=float)
    ranks = rankdata(np.concatenate([reference, shifted]))  # mid-ranks for ties
    u = ranks[len(reference) :].sum() - len(shifted) * (len(shifted) + 1) / 2
    return float(u / (len(reference) * len(shifted)))


def run_condition(model: Any, config: dict[str, Any], noise: float, episodes: int, seed: int) -> list[dict[str, Any]]:
    """``episodes`` episodes per task of one condition: per episode, its outcome and the sigmas of every step."""
    records = []
    for task in TASKS:
        env = make_env(task, config, noise)
        for i in range(episodes):
            obs, info = env.reset(seed=seed + i)
            observations, actions, done = [], [], False
            while not done:
                action, _ = model.predict(obs, deterministic=True)
                observations.append(obs)
                actions.append(action)
                obs, _, terminated, truncated, info = env.step(action)
                done = terminated or truncated
            estimate = model.predict_uncertainty(np.array(observations), np.array(actions))
            record = {"task": task, "seed": seed + i, "outcome": episode_outcome(info)}
            record.update({name: getattr(estimate, name).astype(np.float32).tolist() for name in SIGMAS})
            records.append(record)
        env.close()
    return records


def summarise(reference: list[dict], shifted: list[dict]) -> dict[str, Any]:
    """AUROC per step and per episode of each sigma, mean sigmas and outcome shares of ``shifted`` against ``reference``."""
    out: dict[str, Any] = {"episodes": len(shifted), "steps": int(sum(len(r["sigma_eu"]) for r in shifted))}
    for name in SIGMAS:
        ref_steps = np.concatenate([r[name] for r in reference])
        steps = np.concatenate([r[name] for r in shifted])
        out[f"{name}_mean"] = float(steps.mean())
        out[f"{name}_ratio"] = float(steps.mean() / ref_steps.mean())
        out[f"{name}_auroc_step"] = auroc(ref_steps, steps)
        out[f"{name}_auroc_episode"] = auroc([np.mean(r[name]) for r in reference], [np.mean(r[name]) for r in shifted])
    for outcome in ("success", "frozen", "collision"):
        out[outcome] = float(np.mean([r["outcome"] == outcome for r in shifted]))
    return out


def uncertainty(args: argparse.Namespace) -> None:
    from sb3_usdc.evaluate import load_model

    model = load_model(args.model, "usdc")
    start = time.time()
    reference = run_condition(model, {}, 0.0, args.episodes, ID_SEED)
    result: dict[str, Any] = {"model": args.model, "episodes_per_task": args.episodes, "id": summarise(reference, reference)}
    result["conditions"] = []
    timelines = {"id": reference[: 3 * args.episodes : args.episodes]}  # episode 0 of each task
    for shift in args.shifts:
        for size, config, noise in SHIFTS[shift]:
            seed = CONTROL_SEED if shift == "id-control" else ID_SEED
            records = run_condition(model, config, noise, args.episodes, seed)
            row = {"shift": shift, "size": size, **summarise(reference, records)}
            result["conditions"].append(row)
            timelines[f"{shift} {size}"] = records[: 3 * args.episodes : args.episodes]
            print(
                f"{shift:13s} {size:12s} EU step {row['sigma_eu_auroc_step']:.3f} episode "
                f"{row['sigma_eu_auroc_episode']:.3f} | AU {row['sigma_au_auroc_step']:.3f} | JU "
                f"{row['sigma_ju_auroc_step']:.3f} | SR {row['success']:.2f} CR {row['collision']:.2f} "
                f"({time.time() - start:.0f} s)",
                flush=True,
            )
            args.out.parent.mkdir(parents=True, exist_ok=True)
            args.out.write_text(json.dumps({**result, "timelines": timelines, "seconds": time.time() - start}))
    print(table(result))


def table(result: dict[str, Any]) -> str:
    """Markdown table of an ``uncertainty`` result, and the mean over the shifts (not the control)."""
    lines = [
        "| shift | size | sigma_EU AUROC step / episode | sigma_AU step / episode | sigma_JU step / episode | "
        "sigma_EU ratio | SR / FR / CR |",
        "|---|---|---|---|---|---|---|",
    ]
    for row in result["conditions"]:
        cells = [f"{row[f'{n}_auroc_step']:.2f} / {row[f'{n}_auroc_episode']:.2f}" for n in SIGMAS]
        outcomes = f"{100 * row['success']:.0f} / {100 * row['frozen']:.0f} / {100 * row['collision']:.0f}"
        lines.append(f"| {row['shift']} | {row['size']} | {' | '.join(cells)} | {row['sigma_eu_ratio']:.2f} | {outcomes} |")
    shifts = [row for row in result["conditions"] if row["shift"] != "id-control"]
    if shifts:
        means = [
            f"{np.mean([r[f'{n}_auroc_step'] for r in shifts]):.2f} / {np.mean([r[f'{n}_auroc_episode'] for r in shifts]):.2f}"
            for n in SIGMAS
        ]
        lines.append(f"| **mean over shifts** | | {' | '.join(means)} | | |")
    row = result["id"]
    lines.append(f"| id (reference) | | | | | 1.00 | {100 * row['success']:.0f} / {100 * row['frozen']:.0f} / "
                 f"{100 * row['collision']:.0f} |")  # fmt: skip
    return "\n".join(lines)


def filter_gain(args: argparse.Namespace) -> None:
    from sb3_usdc.evaluate import load_model

    model = load_model(args.model, "usdc")
    start = time.time()
    rows = []
    # the default environment, then the largest size of each shift
    shifts = [s for s in args.shifts if s != "id-control"]
    conditions = [("id", "", {}, 0.0)] + [(s, size, c, n) for s in shifts for size, c, n in SHIFTS[s][-1:]]
    for shift, size, config, noise in conditions:
        for mode in ("off", "usdc", "direct"):
            outcomes, executed = [], []
            for task in TASKS:
                env = make_env(task, config, noise, mode, model)
                for i in range(args.episodes):
                    obs, info = env.reset(seed=ID_SEED + i)
                    done = False
                    while not done:
                        obs, _, terminated, truncated, info = env.step(model.predict(obs, deterministic=True)[0])
                        done = terminated or truncated
                        executed.append(info.get("safety", {}).get("executed", "rl"))
                    outcomes.append(episode_outcome(info))
                env.close()
            row = {"shift": shift, "size": size, "mode": mode, "episodes": len(outcomes)}
            row.update({o: float(np.mean([x == o for x in outcomes])) for o in ("success", "frozen", "collision")})
            row["cbf_executed"] = float(np.mean([e.startswith("cbf") for e in executed]))
            rows.append(row)
            print(
                f"{shift:13s} {size:10s} {mode:6s} SR {row['success']:.2f} FR {row['frozen']:.2f} "
                f"CR {row['collision']:.2f} cbf {row['cbf_executed']:.2f} ({time.time() - start:.0f} s)",
                flush=True,
            )
            args.out.parent.mkdir(parents=True, exist_ok=True)
            args.out.write_text(json.dumps({"model": args.model, "rows": rows, "seconds": time.time() - start}))


def figures(args: argparse.Namespace) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    result = json.loads(args.result.read_text())
    rows = result["conditions"]
    fig, ax = plt.subplots(figsize=(11, 4))
    x = np.arange(len(rows))
    for k, name in enumerate(SIGMAS):
        ax.bar(x + (k - 1) * 0.27, [r[f"{name}_auroc_step"] for r in rows], 0.27, label=f"{name} (per step)")
    ax.axhline(0.5, color="grey", lw=0.8)
    ax.axhline(0.8, color="grey", lw=0.8, ls="--")
    ax.set_xticks(x, [f"{r['shift']}\n{r['size']}" for r in rows], fontsize=7)
    ax.set_ylabel("AUROC against id")
    ax.set_ylim(0.0, 1.0)
    ax.legend()
    fig.tight_layout()
    args.out.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out / "auroc.png", dpi=120)
    plt.close(fig)
    timelines = result["timelines"]
    names = [name for name in timelines if name == "id" or name == args.timeline]
    fig, axes = plt.subplots(len(SIGMAS), len(TASKS), figsize=(12, 7), sharex="col")
    for col, task in enumerate(TASKS):
        for name in names:
            record = timelines[name][col]
            for row, sigma in enumerate(SIGMAS):
                t = np.arange(len(record[sigma])) * 0.1
                axes[row, col].plot(t, record[sigma], label=f"{name} ({record['outcome']})")
                axes[row, col].set_ylabel(sigma if col == 0 else "")
        axes[0, col].set_title(f"{task}, seed {timelines['id'][col]['seed']}")
        axes[-1, col].set_xlabel("time (s)")
        axes[0, col].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(args.out / "timelines.png", dpi=120)
    plt.close(fig)
    print(args.out / "auroc.png", args.out / "timelines.png")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    for name in ("uncertainty", "filter"):
        command = sub.add_parser(name)
        command.add_argument("--model", default="sb3_usdc/data/usdc_intersection.zip")
        command.add_argument("--episodes", type=int, default=20, help="episodes per task and condition")
        command.add_argument("--shifts", nargs="+", default=list(SHIFTS), choices=list(SHIFTS))
        command.add_argument("--out", type=Path, required=True)
    fig = sub.add_parser("figures")
    fig.add_argument("result", type=Path)
    fig.add_argument("--out", type=Path, required=True)
    fig.add_argument("--timeline", default="faster +6 m/s", help="condition drawn beside id in the timelines")
    tab = sub.add_parser("table")
    tab.add_argument("result", type=Path)
    args = parser.parse_args(argv)
    if args.command == "uncertainty":
        uncertainty(args)
    elif args.command == "filter":
        filter_gain(args)
    elif args.command == "figures":
        figures(args)
    else:
        print(table(json.loads(args.result.read_text())))


if __name__ == "__main__":
    main()
