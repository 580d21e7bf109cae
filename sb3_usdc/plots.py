"""Figures: learning curves over seeds (paper Fig. 4) and the per-episode uncertainty timeline (the paper's case study).

``python -m sb3_usdc.plots curves logs/usdc/Intersection-v0_1 logs/usdc/Intersection-v0_2 --out curves.png``
reads SB3 ``Monitor`` files (``*.monitor.csv``, written by rl-zoo3 and by ``Monitor(env, filename)``) and draws
collision, frozen and success rate and episode reward against training episodes (``--x steps``: environment steps),
as the paper's Fig. 4: the mean over seeds and a 95 %
interval (normal approximation of the mean over seeds, ``1.96 * std / sqrt(n_seeds)``).
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

import numpy as np

CURVES = (("collision", "collision rate"), ("frozen", "frozen rate"), ("success", "success rate"), ("r", "episode reward"))


def read_monitor(run_dir: Path) -> dict[str, np.ndarray]:
    """
    Episodes of all ``*.monitor.csv`` files of one run, in time order.

    :return: ``t_steps`` (cumulative environment steps at each episode's end), ``r`` (reward), and the 0/1 outcome
        columns ``success``, ``collision``, ``frozen`` (from the info keys Monitor was told to keep, or inferred
        from ``is_success`` and the episode length otherwise)
    """
    rows: list[dict[str, str]] = []
    for path in sorted(Path(run_dir).glob("**/*monitor.csv")):
        with path.open() as handle:
            handle.readline()  # the JSON header line
            rows.extend(csv.DictReader(handle))
    if not rows:
        raise FileNotFoundError(f"no *monitor.csv under {run_dir}")
    rows.sort(key=lambda row: float(row["t"]))
    lengths = np.array([int(row["l"]) for row in rows])

    def column(name: str) -> np.ndarray:
        return np.array([float(row.get(name) in ("True", "1", "1.0")) for row in rows])

    success = column("arrived") if "arrived" in rows[0] else column("is_success")
    collision = column("crashed") if "crashed" in rows[0] else np.zeros(len(rows))
    return {
        "t_steps": np.cumsum(lengths),
        "r": np.array([float(row["r"]) for row in rows]),
        "success": success,
        "collision": collision,
        "frozen": np.clip(1.0 - success - collision, 0.0, 1.0),
    }


def binned_curve(steps: np.ndarray, values: np.ndarray, grid: np.ndarray, window: int) -> np.ndarray:
    """Mean of the last ``window`` episodes finished by each grid step (NaN before the first episode)."""
    out = np.full(len(grid), np.nan)
    for i, step in enumerate(grid):
        done = np.searchsorted(steps, step, side="right")
        if done:
            out[i] = values[max(0, done - window) : done].mean()
    return out


AXES = {"episodes": "training episodes", "steps": "environment steps"}


def plot_learning_curves(run_dirs: list[Path], out: Path, window: int = 50, points: int = 100, axis: str = "episodes") -> Path:
    """
    Fig. 4: the four curves, mean and 95 % interval over the given runs (seeds).

    :param axis: ``"episodes"`` (the paper's Fig. 4 axis) or ``"steps"`` (environment steps)
    """
    if axis not in AXES:
        raise ValueError(f"axis must be one of {sorted(AXES)}, got {axis!r}")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = [read_monitor(Path(d)) for d in run_dirs]
    if axis == "episodes":
        runs = [{**run, "t_steps": np.arange(1, len(run["r"]) + 1)} for run in runs]
    # from the step where every run has finished an episode (no empty windows) to where the shortest run ends
    grid = np.linspace(max(run["t_steps"][0] for run in runs), min(run["t_steps"][-1] for run in runs), points)
    fig, axes = plt.subplots(1, 4, figsize=(16, 3.5))
    for ax, (key, title) in zip(axes, CURVES, strict=True):
        curves = np.array([binned_curve(run["t_steps"], run[key], grid, window) for run in runs])
        mean = np.nanmean(curves, axis=0)
        half = 1.96 * np.nanstd(curves, axis=0) / np.sqrt(len(runs))
        ax.plot(grid, mean)
        ax.fill_between(grid, mean - half, mean + half, alpha=0.3)
        ax.set_title(title)
        ax.set_xlabel(AXES[axis])
    fig.suptitle(f"mean and 95 % interval over {len(runs)} seed(s), moving window of {window} episodes")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out


def plot_uncertainty_timeline(steps: list[dict], out: Path, dt: float) -> Path:
    """
    The case-study figure for one episode: RL / CBF / executed acceleration and steering, and sigma_EU, sigma_AU,
    sigma_JU, with the steps where the filtered action was executed shaded.

    :param steps: one dict per step with ``rl_action``, ``cbf_action``, ``executed_action`` (normalised, 2 values),
        ``executed`` (``"rl"``, ``"cbf"``, ``"rl-unsafe"`` or ``"cbf-unsafe"``), ``sigma_eu``, ``sigma_au``, ``sigma_ju``
    :param out: PNG path
    :param dt: policy step (s)
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    time = np.arange(len(steps)) * dt
    cbf_used = np.array([s["executed"].startswith("cbf") for s in steps])
    fig, axes = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
    for ax, index, label in ((axes[0], 0, "a_lon (normalised)"), (axes[1], 1, "delta_f (normalised)")):
        for key, style in (("rl_action", "--"), ("cbf_action", ":"), ("executed_action", "-")):
            ax.plot(time, [s[key][index] for s in steps], style, label=key.replace("_action", ""))
        ax.set_ylabel(label)
        ax.legend(loc="upper right")
    for key in ("sigma_eu", "sigma_au", "sigma_ju"):
        axes[2].plot(time, [s[key] for s in steps], label=key)
    axes[2].set_ylabel("uncertainty")
    axes[2].set_xlabel("time (s)")
    axes[2].legend(loc="upper right")
    for ax in axes:
        for t in time[cbf_used]:
            ax.axvspan(t, t + dt, color="orange", alpha=0.15, lw=0)
    axes[0].set_title("shaded: the filtered (CBF) action was executed")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    curves = sub.add_parser("curves", help="learning curves from monitor logs, one directory per seed")
    curves.add_argument("runs", nargs="+", type=Path)
    curves.add_argument("--out", type=Path, default=Path("learning_curves.png"))
    curves.add_argument("--window", type=int, default=50)
    curves.add_argument("--x", choices=sorted(AXES), default="episodes", help="x-axis (default: episodes, as Fig. 4)")
    timeline = sub.add_parser("timeline", help="uncertainty timeline from a JSON list of step records")
    timeline.add_argument("steps", type=Path)
    timeline.add_argument("--out", type=Path, default=Path("timeline.png"))
    timeline.add_argument("--dt", type=float, default=0.1)
    args = parser.parse_args(argv)
    if args.command == "curves":
        print(plot_learning_curves(args.runs, args.out, args.window, axis=args.x))
    else:
        print(plot_uncertainty_timeline(json.loads(args.steps.read_text()), args.out, args.dt))


if __name__ == "__main__":
    main()
