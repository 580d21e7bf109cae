"""Return by outcome per block of training episodes (issue 18 item 1).

    python docs/results/scratch/usdc_mlp_filter_scratch/outcomes.py --every 500 LABEL=RUN_DIR [LABEL=RUN_DIR ...]

Prints, per run (a folder of ``*.monitor.csv`` files, read by :func:`sb3_usdc.plots.read_monitor`) and block, the share
of each outcome (success / frozen / collision) and the mean training return of the episodes with that outcome.
"""

import argparse
from pathlib import Path

from sb3_usdc.plots import read_monitor

OUTCOMES = ("success", "frozen", "collision")


def outcome_table(run_dir: Path, every: int) -> str:
    """Markdown table, one row per block of ``every`` episodes: share (mean return) of each outcome."""
    run = read_monitor(run_dir)
    lines = ["| episodes | " + " | ".join(OUTCOMES) + " |", "|---|" + "---|" * len(OUTCOMES)]
    for start in range(0, len(run["r"]), every):
        block = slice(start, min(start + every, len(run["r"])))
        cells = []
        for name in OUTCOMES:
            hit = run[name][block] > 0.5
            mean = f"{run['r'][block][hit].mean():.0f}" if hit.any() else "-"
            cells.append(f"{hit.mean():.2f} ({mean})")
        lines.append(f"| {start}-{block.stop - 1} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", nargs="+", help="LABEL=RUN_DIR")
    parser.add_argument("--every", type=int, default=500)
    args = parser.parse_args()
    if bad := [run for run in args.runs if "=" not in run]:
        parser.error(f"runs must be LABEL=RUN_DIR, got {bad}")
    for run in args.runs:
        label, path = run.split("=", 1)
        print(f"\n{label}: share (mean return) per outcome\n\n{outcome_table(Path(path), args.every)}")


if __name__ == "__main__":
    main()
