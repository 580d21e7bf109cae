"""Return by outcome per block of training episodes, from monitor files (issue 18 item 1).

    python docs/results/scratch/usdc_mlp_filter_scratch/outcomes.py --every 500 LABEL=MONITOR.csv [LABEL=MONITOR.csv ...]

Prints, per run and block, the share of each outcome (success / frozen / collision, `sb3_usdc.metrics`' labels from the
monitor's `arrived` / `crashed` columns) and the mean training return of the episodes with that outcome.
"""

import argparse

import pandas as pd

OUTCOMES = ("success", "frozen", "collision")


def outcome_table(monitor: str, every: int) -> pd.DataFrame:
    """One row per block of ``every`` episodes: outcome shares and mean return per outcome."""
    df = pd.read_csv(monitor, skiprows=1)
    df["outcome"] = ["success" if a else "collision" if c else "frozen" for a, c in zip(df.arrived, df.crashed, strict=True)]
    rows = []
    for start in range(0, len(df), every):
        block = df.iloc[start : start + every]
        row = {"episodes": f"{start}-{start + len(block) - 1}"}
        for name in OUTCOMES:
            part = block[block.outcome == name]
            row[name] = f"{len(part) / len(block):.2f} ({part.r.mean():.0f})" if len(part) else "0.00 (-)"
        rows.append(row)
    return pd.DataFrame(rows)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", nargs="+", help="LABEL=path/to/0.monitor.csv")
    parser.add_argument("--every", type=int, default=500)
    args = parser.parse_args()
    for run in args.runs:
        label, path = run.split("=", 1)
        print(f"\n{label}: share (mean return) per outcome\n")
        table = outcome_table(path, args.every)
        print("| " + " | ".join(table.columns) + " |\n|" + "---|" * len(table.columns))
        for row in table.itertuples(index=False):
            print("| " + " | ".join(map(str, row)) + " |")


if __name__ == "__main__":
    main()
