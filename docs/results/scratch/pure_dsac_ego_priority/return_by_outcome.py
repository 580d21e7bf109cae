"""Return by outcome per 250 training episodes (episodes / mean return / mean length): python return_by_outcome.py MONITOR."""

import sys

import pandas as pd

df = pd.read_csv(sys.argv[1], skiprows=1)
df["outcome"] = df.apply(lambda r: "success" if r.arrived else ("collision" if r.crashed else "frozen"), axis=1)
df["block"] = (df.index // 250) * 250
print("| episodes | success | frozen | collision |\n|---|---|---|---|")
for b, g in df.groupby("block"):
    cells = []
    for o in ("success", "frozen", "collision"):
        x = g[g.outcome == o]
        cells.append(f"{len(x)} / {x.r.mean():.0f} / {x.l.mean():.0f}" if len(x) else "0 / - / -")
    print(f"| {b}-{b + len(g) - 1} | " + " | ".join(cells) + " |")
