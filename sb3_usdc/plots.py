"""Figures: learning curves over seeds (paper Fig. 4) and the per-episode uncertainty timeline (the paper's case study).

``python -m sb3_usdc.plots curves logs/usdc/Intersection-v0_1 logs/usdc/Intersection-v0_2 --out curves.png``
(or ``curves USDC=run1,run2 DSAC=run3,run4`` for several methods in one figure) reads SB3 ``Monitor`` files
(``*.monitor.csv``, written by rl-zoo3 and by ``Monitor(env, filename)``) and draws collision, frozen and success rate
and episode reward against training episodes (``--x steps``: environment steps), as the paper's Fig. 4: the mean over
seeds and a 95 % interval (normal approximation of the mean over seeds, ``1.96 * std / sqrt(n_seeds)``).
``python -m sb3_usdc.plots summary RUN --every 200`` prints a run's training outcomes per block of episodes.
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


def plot_learning_curves(
    run_dirs: list[Path] | dict[str, list[Path]],
    out: Path,
    window: int = 50,
    points: int = 100,
    axis: str = "episodes",
) -> Path:
    """
    Fig. 4: the four curves, mean and 95 % interval over the runs (seeds) of each method, all methods in one figure.

    :param run_dirs: the runs of one method, or ``{method label: its runs}``
    :param axis: ``"episodes"`` (the paper's Fig. 4 axis) or ``"steps"`` (environment steps)
    """
    if axis not in AXES:
        raise ValueError(f"axis must be one of {sorted(AXES)}, got {axis!r}")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = run_dirs if isinstance(run_dirs, dict) else {"": list(run_dirs)}
    fig, axes = plt.subplots(1, 4, figsize=(16, 3.8))
    for label, dirs in groups.items():
        runs = [read_monitor(Path(d)) for d in dirs]
        if axis == "episodes":
            runs = [{**run, "t_steps": np.arange(1, len(run["r"]) + 1)} for run in runs]
        # from the step where every run has finished an episode (no empty windows) to where the shortest run ends
        grid = np.linspace(max(run["t_steps"][0] for run in runs), min(run["t_steps"][-1] for run in runs), points)
        for ax, (key, title) in zip(axes, CURVES, strict=True):
            curves = np.array([binned_curve(run["t_steps"], run[key], grid, window) for run in runs])
            mean = np.nanmean(curves, axis=0)
            half = 1.96 * np.nanstd(curves, axis=0) / np.sqrt(len(runs))
            ax.plot(grid, mean, label=f"{label} ({len(runs)})" if label else None)
            ax.fill_between(grid, mean - half, mean + half, alpha=0.25)
            ax.set_title(title)
            ax.set_xlabel(AXES[axis])
    if any(groups):
        axes[0].legend(fontsize=7)
    fig.suptitle(f"mean and 95 % interval over the seeds (in brackets), moving window of {window} episodes")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out


def outcome_table(run_dir: Path, every: int = 200) -> str:
    """
    Markdown table of one run's training episodes in blocks of ``every``: success, frozen and collision shares, mean
    return and the environment steps done by the block's end.
    """
    run = read_monitor(Path(run_dir))
    lines = ["| episodes | success | frozen | collision | mean return | env steps |", "|---|---|---|---|---|---|"]
    for start in range(0, len(run["r"]), every):
        block = slice(start, min(start + every, len(run["r"])))
        lines.append(
            f"| {start}-{block.stop - 1} | {run['success'][block].mean():.2f} | {run['frozen'][block].mean():.2f} | "
            f"{run['collision'][block].mean():.2f} | {run['r'][block].mean():.0f} | {run['t_steps'][block.stop - 1]:,} |"
        )
    return "\n".join(lines)


def parse_groups(specs: list[str]) -> list[Path] | dict[str, list[Path]]:
    """``DIR`` arguments (the seeds of one method) or ``LABEL=DIR[,DIR...]`` arguments (one method each)."""
    if not any("=" in spec for spec in specs):
        return [Path(spec) for spec in specs]
    if not all("=" in spec for spec in specs):
        raise ValueError("give either run folders only or LABEL=DIR[,DIR...] only")
    groups: dict[str, list[Path]] = {}
    for spec in specs:
        label, dirs = spec.split("=", 1)
        groups.setdefault(label, []).extend(Path(d) for d in dirs.split(","))
    return groups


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
    curves.add_argument("runs", nargs="+", help="run folders (seeds of one method), or LABEL=DIR[,DIR...] per method")
    curves.add_argument("--out", type=Path, default=Path("learning_curves.png"))
    curves.add_argument("--window", type=int, default=50)
    curves.add_argument("--x", choices=sorted(AXES), default="episodes", help="x-axis (default: episodes, as Fig. 4)")
    summary = sub.add_parser("summary", help="Markdown table of one run's training outcomes per block of episodes")
    summary.add_argument("run", type=Path)
    summary.add_argument("--every", type=int, default=200)
    timeline = sub.add_parser("timeline", help="uncertainty timeline from a JSON list of step records")
    timeline.add_argument("steps", type=Path)
    timeline.add_argument("--out", type=Path, default=Path("timeline.png"))
    timeline.add_argument("--dt", type=float, default=0.1)
    args = parser.parse_args(argv)
    if args.command == "curves":
        print(plot_learning_curves(parse_groups(args.runs), args.out, args.window, axis=args.x))
    elif args.command == "summary":
        print(outcome_table(args.run, args.every))
    else:
        print(plot_uncertainty_timeline(json.loads(args.steps.read_text()), args.out, args.dt))


if __name__ == "__main__":
    main()
