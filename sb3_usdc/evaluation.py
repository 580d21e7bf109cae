"""The paper's test metrics (Table I) for our own runs: SR, FR, CR, AER and AEV per task, their mean over tasks,
and their aggregation over training seeds.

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
    """

    task: str
    outcome: str
    reward: float
    mean_speed: float
    length: int
    seed: int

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
