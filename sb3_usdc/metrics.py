"""The paper's test metrics (Table I) for our own runs: SR, FR, CR, AER and AEV per task, their mean over tasks,
and their aggregation over training seeds (a library; the command that runs the test episodes is
``python -m sb3_usdc.evaluate``).

* An episode ends in exactly one outcome: ``success`` (the ego arrived at its task's exit), ``collision`` (a crash
  or leaving the road) or ``frozen`` (20 s elapsed, the paper's "runtime exceeding 20 seconds"), so
  SR + FR + CR = 100 %.
* AER is the mean episode reward, AEV the mean over episodes of the episode's mean speed; both +- the standard
  deviation over episodes.
* The MEAN row averages the per-task values (the paper's MEAN row averages the per-task standard deviations too).
* Over seeds, every metric is reported as the mean +- standard deviation of the per-seed values.
"""

from __future__ import annotations

import csv
import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

OUTCOMES = ("success", "frozen", "collision")
TASK_LABELS = {"left": "LT", "straight": "GS", "right": "RT"}
METRICS = ("SR", "FR", "CR", "AER", "AER_std", "AEV", "AEV_std")


@dataclass(frozen=True)
class EpisodeResult:
    """
    One test episode.

    :param task: ``"left"``, ``"straight"`` or ``"right"``
    :param outcome: ``"success"``, ``"frozen"`` or ``"collision"``
    :param reward: episode reward (sum over steps)
    :param mean_speed: mean ego speed over the episode (m/s)
    :param length: number of policy steps
    :param seed: the ``reset`` seed of the episode
    :param interventions: policy steps at which the safety filter changed the policy's action
        (``info["safety"]["intervened"]``; 0 without a filter): how much the policy leans on it
    """

    task: str
    outcome: str
    reward: float
    mean_speed: float
    length: int
    seed: int
    interventions: int = 0

    def __post_init__(self) -> None:
        if self.outcome not in OUTCOMES:
            raise ValueError(f"outcome must be one of {OUTCOMES}, got {self.outcome!r}")


def episode_outcome(info: dict) -> str:
    """The outcome of a finished episode from the environment's last ``info`` (``arrived`` / ``crashed`` / ``frozen``)."""
    if info.get("arrived") or info.get("is_success"):
        return "success"
    if info.get("crashed"):
        return "collision"
    return "frozen"


def task_metrics(episodes: list[EpisodeResult]) -> dict[str, float]:
    """SR, FR, CR (%), AER +- std and AEV +- std of a list of episodes (one task)."""
    if not episodes:
        raise ValueError("no episodes to compute metrics from")
    outcomes = np.array([e.outcome for e in episodes])
    rewards = np.array([e.reward for e in episodes], dtype=np.float64)
    speeds = np.array([e.mean_speed for e in episodes], dtype=np.float64)
    return {
        "SR": 100.0 * float(np.mean(outcomes == "success")),
        "FR": 100.0 * float(np.mean(outcomes == "frozen")),
        "CR": 100.0 * float(np.mean(outcomes == "collision")),
        "AER": float(rewards.mean()),
        "AER_std": float(rewards.std()),
        "AEV": float(speeds.mean()),
        "AEV_std": float(speeds.std()),
    }


def table_rows(episodes: list[EpisodeResult]) -> dict[str, dict[str, float]]:
    """Per-task metrics (tasks in LT, GS, RT order) plus the ``MEAN`` row over the tasks present."""
    rows = {}
    for task in TASK_LABELS:
        selected = [e for e in episodes if e.task == task]
        if selected:
            rows[task] = task_metrics(selected)
    if not rows:
        raise ValueError("no episodes of a known task")
    rows["MEAN"] = {metric: float(np.mean([row[metric] for row in rows.values()])) for metric in METRICS}
    return rows


def aggregate_seeds(per_seed: list[dict[str, dict[str, float]]]) -> dict[str, dict[str, tuple[float, float]]]:
    """Mean and standard deviation over seeds of every (row, metric) of :func:`table_rows` outputs."""
    if not per_seed:
        raise ValueError("no seeds to aggregate")
    out: dict[str, dict[str, tuple[float, float]]] = {}
    for row in per_seed[0]:
        out[row] = {}
        for metric in METRICS:
            values = np.array([table[row][metric] for table in per_seed], dtype=np.float64)
            out[row][metric] = (float(values.mean()), float(values.std()))
    return out


# Table I of the paper as printed (SR, FR, CR %, AER ± std, AEV ± std; 3 seeds, 200 episodes per task, 10 Hz). The
# paper does not give the std over seeds of SR / FR / CR. Most printed rows do not add up to 100 % (SR + FR + CR from
# 100.5 to 107.0, e.g. Dir-CBF GS 56.0 + 48.0 + 3.0): copied as printed.
_PAPER_ROWS = {
    "Pure-DSAC": {
        "left": (56.5, 0.5, 43.0, -22.7, 48.2, 7.99, 0.64),
        "straight": (62.5, 3.5, 34.0, 30.8, 52.4, 7.85, 0.74),
        "right": (88.5, 0.5, 11.5, 190.8, 30.1, 7.98, 0.57),
        "MEAN": (69.2, 1.5, 30.2, 66.3, 43.6, 7.94, 0.65),
    },
    "DSAC": {
        "left": (82.5, 1.0, 19.5, 100.9, 47.5, 7.00, 1.33),
        "straight": (73.0, 7.5, 23.0, 147.2, 53.4, 7.73, 0.53),
        "right": (98.0, 0.5, 1.5, 267.8, 19.5, 8.06, 0.42),
        "MEAN": (84.5, 3.0, 14.7, 172.0, 40.1, 7.60, 0.76),
    },
    "Dir-CBF": {
        "left": (72.0, 28.0, 4.5, 6.1, 64.0, 6.34, 1.51),
        "straight": (56.0, 48.0, 3.0, 58.8, 69.5, 6.81, 1.04),
        "right": (92.0, 7.5, 1.0, 232.0, 37.1, 7.21, 0.87),
        "MEAN": (73.3, 27.8, 2.8, 99.0, 56.8, 6.79, 1.14),
    },
    "USDC": {
        "left": (91.0, 5.0, 6.0, 129.9, 47.1, 7.71, 0.44),
        "straight": (88.5, 9.0, 5.0, 182.7, 47.7, 7.59, 0.37),
        "right": (100.0, 0.0, 0.0, 309.2, 12.1, 8.01, 0.22),
        "MEAN": (93.2, 4.7, 3.7, 207.3, 35.6, 7.77, 0.34),
    },
    "USDC w/o CBF": {
        "left": (86.5, 0.5, 15.5, 117.4, 46.8, 7.91, 0.45),
        "straight": (83.5, 3.0, 14.5, 172.4, 49.5, 7.57, 0.43),
        "right": (98.5, 0.0, 1.5, 278.9, 17.1, 7.99, 0.29),
        "MEAN": (89.5, 1.2, 10.5, 189.6, 37.8, 7.82, 0.39),
    },
}
PAPER_TABLE_I: dict[str, dict[str, dict[str, tuple[float, float]]]] = {
    method: {row: dict(zip(METRICS, ((v, 0.0) for v in values), strict=True)) for row, values in rows.items()}
    for method, rows in _PAPER_ROWS.items()
}
"""The paper's Table I in :func:`aggregate_seeds`' layout (std over seeds 0: not printed), for :func:`format_table`."""


def _rate(value: tuple[float, float], n_seeds: int) -> str:
    mean, std = value
    return f"{mean:.1f} ± {std:.1f}" if n_seeds > 1 else f"{mean:.1f}"


def format_table(results: dict[str, dict[str, dict[str, tuple[float, float]]]], n_seeds: dict[str, int]) -> str:
    """
    Markdown table in the paper's Table I layout. SR / FR / CR show mean ± std over seeds when there are several;
    AER and AEV show the (seed-mean) value ± the (seed-mean) standard deviation over episodes, as the paper does.

    :param results: ``{method: aggregate_seeds(...)}``
    :param n_seeds: ``{method: number of seeds}``
    """
    lines = [
        "| Task | Method | SR (%) | FR (%) | CR (%) | AER | AEV (m/s) |",
        "|---|---|---|---|---|---|---|",
    ]
    rows = list(dict.fromkeys(row for table in results.values() for row in table))
    for row in rows:
        for method, table in results.items():
            if row not in table:
                continue
            cell, seeds = table[row], n_seeds[method]
            lines.append(
                f"| {TASK_LABELS.get(row, row)} | {method} | {_rate(cell['SR'], seeds)} | {_rate(cell['FR'], seeds)} | "
                f"{_rate(cell['CR'], seeds)} | {cell['AER'][0]:.1f} ± {cell['AER_std'][0]:.1f} | "
                f"{cell['AEV'][0]:.2f} ± {cell['AEV_std'][0]:.2f} |"
            )
    return "\n".join(lines)


def write_results(path_stem: Path, episodes: dict[str, list[EpisodeResult]], table: dict) -> tuple[Path, Path]:
    """
    Write every episode as CSV and the aggregated table as JSON.

    :param path_stem: output path without suffix (``.csv`` and ``.json`` are added)
    :param episodes: ``{run name: episodes}``
    :param table: what :func:`format_table` takes
    """
    path_stem.parent.mkdir(parents=True, exist_ok=True)
    csv_path, json_path = path_stem.with_suffix(".csv"), path_stem.with_suffix(".json")
    with csv_path.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=["run", *EpisodeResult.__dataclass_fields__])
        writer.writeheader()
        for run, results in episodes.items():
            for result in results:
                writer.writerow({"run": run, **asdict(result)})
    json_path.write_text(json.dumps(table, indent=2))
    return csv_path, json_path
