"""Compare two census JSONs episode by episode: the outcome per seed (S, F, C) and the episodes whose outcome changed."""

import json
import sys


def outcomes(path: str) -> tuple[str, dict, dict[int, str]]:
    """The task, its census record and the outcome of every episode of the census JSON at ``path``."""
    with open(path) as file:
        data = json.load(file)
    task = next(key for key in data if key not in ("command", "wall_seconds"))
    record = data[task]
    first = int(data["command"].split("--seed ")[1].split()[0])
    out = {seed: "S" for seed in range(first, first + record["episodes"])}
    out.update({seed: "F" for seed in record["frozen_seeds"]})
    out.update({collision["seed"]: "C" for collision in record["collisions"]})
    return task, record, out


if __name__ == "__main__":
    task, before, a = outcomes(sys.argv[1])
    _, after, b = outcomes(sys.argv[2])
    print(task, "before SR/FR/CR", before["SR"], before["FR"], before["CR"], "| after", after["SR"], after["FR"], after["CR"])
    print("  changed episodes:", {seed: (a[seed], b.get(seed)) for seed in a if a[seed] != b.get(seed)} or "none")
