"""``python -m sb3_usdc.table1``: the paper's Table I as one grid, methods x seeds x protocols, trained and evaluated.

Every run of the grid trains one method (``python -m sb3_usdc.baselines``, i.e. rl-zoo3) for one seed and protocol in
its own folder, ``<runs-dir>/<protocol>/<method>_s<seed>/`` (rl-zoo3's ``logs/``, the run's log ``run.log``), then
tests the model (``sb3_usdc.evaluate``: ``--episodes`` per task at 10 Hz, episode ``i`` of every task reset with
``--eval-seed + i``) into ``eval_<filter mode>.csv`` / ``.json``. Dir-CBF trains nothing: it is the ``usdc`` runs'
models tested in ``direct`` mode. Protocols: ``paper`` (from scratch) and ``expert`` (``--demonstrations`` episodes
of the rule-based expert in every batch: ours, not in the paper, labelled "+ expert data").

Resumable (:mod:`sb3_usdc.grid`): ``train.json`` (written once training has done all its steps) and the tests'
JSON files are the done-markers, so a rerun of the same command skips what is finished and does the rest; a run
killed while training starts again from step 0. Markers written with other training settings (steps,
demonstrations, YAML, rl-zoo3 arguments) stop the grid before it starts.

Runs go to ``--workers`` local processes (one torch thread each; default: one per CPU) or, with ``--ray ADDRESS``, to
a Ray cluster as tasks of one CPU each (``pip install 'sb3-usdc[cluster]'``; the runs' folders must be on a file
system that the cluster's nodes share). A run that fails is reported, with its log, and the others go on. At the end
``--out`` gets ``README.md`` (Table I per protocol beside the paper's rows, mean ± std over the seeds, and the runs)
and one JSON per method and protocol (``python -m sb3_usdc.evaluate --table`` reads them). Arguments that the
command does not know go to every run's rl-zoo3 ``train``.

Examples::

    python -m sb3_usdc.table1 --runs-dir runs/table1 --out docs/results/table1          # the full grid
    python -m sb3_usdc.table1 --methods pure-dsac dsac --seeds 0 1 --steps 300 --episodes 2 --workers 2
    python -m sb3_usdc.table1 --ray auto                                                 # on a Ray cluster
"""

from __future__ import annotations

import argparse
import hashlib
import shlex
import sys
from collections import Counter
from pathlib import Path
from typing import Any

from sb3_usdc.baselines import BASELINES, HYPERPARAMS, PAPER_NAMES, hyperparameters
from sb3_usdc.envs import TASKS
from sb3_usdc.grid import Run, import_ray, pending, read_marker, run_grid, write_json
from sb3_usdc.metrics import PAPER_TABLE_I, aggregate_seeds, format_table
from sb3_usdc.version import __version__

PROTOCOLS = {"paper": "from scratch (the paper's protocol)", "expert": "+ expert data (ours, not in the paper)"}


def label(method: str, protocol: str) -> str:
    """The method's name in our tables (``USDC (ours)``, ``USDC + expert data (ours)``)."""
    return f"{PAPER_NAMES[method]}{' + expert data' if protocol == 'expert' else ''} (ours)"


def plan_grid(
    methods: list[str],
    seeds: list[int],
    protocols: list[str],
    runs_dir: Path,
    steps: int | None = None,
    demonstrations: int = 200,
    episodes: int = 200,
    eval_seed: int = 10_000,
    tasks: tuple[str, ...] = TASKS,
    conf_dir: Path = HYPERPARAMS,
    zoo_args: tuple[str, ...] = (),
) -> list[Run]:
    """
    The grid's runs: one per trained method, seed and protocol (Dir-CBF adds a test to the ``usdc`` runs).

    :param methods: keys of :data:`~sb3_usdc.baselines.BASELINES`
    :param seeds: training seeds
    :param protocols: keys of :data:`PROTOCOLS`
    :param runs_dir: folder of the runs' folders
    :param steps: training steps per run (``None``: the YAML's ``n_timesteps``)
    :param demonstrations: expert episodes of the ``expert`` protocol
    :param episodes: test episodes per task
    :param eval_seed: reset seed of the first test episode of every task
    :param tasks: the tasks tested
    :param conf_dir: folder of the YAML files
    :param zoo_args: extra rl-zoo3 ``train`` arguments for every run
    :raises ValueError: for an unknown method or protocol, no seeds, a budget below 1, or a finished run in
        ``runs_dir`` that was trained with other settings
    """
    unknown = sorted(set(methods) - set(BASELINES)) + sorted(set(protocols) - set(PROTOCOLS))
    if unknown or not methods or not protocols:
        raise ValueError(
            f"unknown or no methods / protocols {unknown}: methods {list(BASELINES)}, protocols {list(PROTOCOLS)}"
        )
    if not seeds or len(set(seeds)) != len(seeds):
        raise ValueError(f"give distinct seeds, got {seeds}")
    if (steps is not None and steps < 1) or episodes < 1 or demonstrations < 1:
        raise ValueError(f"steps, episodes and demonstrations must be >= 1, got {steps}, {episodes}, {demonstrations}")
    trained: dict[str, list[tuple[str, str]]] = {}
    for method in methods:
        trained.setdefault("usdc" if method == "dir-cbf" else method, []).append((method, BASELINES[method][2]))
    evaluation = {"episodes": episodes, "seed": eval_seed, "tasks": list(tasks)}
    runs, stale = [], []
    for protocol in protocols:
        for method, tests in trained.items():
            yaml_settings = hyperparameters(method, conf_dir)  # checks that the file is there
            budget = steps or int(yaml_settings["n_timesteps"])
            conf = conf_dir / BASELINES[method][1]
            for seed in seeds:
                settings = {
                    "method": method,
                    "seed": seed,
                    "protocol": protocol,
                    "steps": budget,
                    "demonstrations": demonstrations if protocol == "expert" else 0,
                    "conf_sha256": hashlib.sha256(conf.read_bytes()).hexdigest(),
                    "zoo_args": list(zoo_args),
                }
                folder = Path(runs_dir).resolve() / protocol / f"{method}_s{seed}"
                run = Run(method, seed, protocol, folder, settings, tuple(tests), evaluation, Path(conf_dir).resolve())
                marker = read_marker(folder / "train.json")
                done = (marker or {}).get("settings")
                if marker is not None and done != settings:
                    stale.append(f"{folder} ({', '.join(k for k in settings if (done or {}).get(k) != settings[k])})")
                runs.append(run)
    if stale:
        raise ValueError(
            "finished runs trained with other settings: " + "; ".join(stale) + ". Delete them or pass another --runs-dir"
        )
    return runs


def summarize(runs: list[Run], out: Path, results: list[dict[str, Any]], command: str = "") -> Path:
    """
    Write ``out/README.md`` (Table I per protocol beside the paper's rows, then the runs) and one JSON per method and
    protocol, ``<method>_<protocol>.json`` (``python -m sb3_usdc.evaluate --table`` reads them).

    Reads the runs' done-markers: every finished test counts, whichever invocation of the grid made it.

    :param runs: from :func:`plan_grid`
    :param out: the output folder
    :param results: :func:`run_grid`'s results (for the failures' messages)
    :param command: the command line, for the README
    :return: the README's path
    """
    out.mkdir(parents=True, exist_ok=True)
    errors = {result["run"]: result["error"] for result in results if result["status"] == "failed"}
    tested: dict[tuple[str, str], list[tuple[Run, dict]]] = {}
    expected = Counter((run.protocol, method) for run in runs for method, _ in run.evaluations)
    rows = ["| run | status | steps | training episodes | training success, last 500 | training (h) | model |"]
    rows.append("|---|---|---|---|---|---|---|")
    for run in runs:
        trained = read_marker(run.folder / "train.json")
        for method, mode in run.evaluations:
            record = read_marker(run.folder / f"eval_{mode}.json")
            if trained and record and record.get("settings") == run.evaluation:
                tested.setdefault((run.protocol, method), []).append((run, record))
        status = f"failed: {errors[run.name]}" if run.name in errors else "not finished" if pending(run) else "done"
        cells = ["-"] * 5
        if trained:
            success = "-" if trained["success_last_500"] is None else f"{trained['success_last_500']:.2f}"
            cells = [trained["num_timesteps"], trained["episodes"], success, f"{trained['seconds'] / 3600:.2f}"]
            cells.append(f"`{trained['model']}`")
        rows.append("| " + " | ".join(str(cell) for cell in [run.name, status, *cells]) + " |")
    test = runs[0].evaluation
    lines = [f"# Table I: {len(runs)} training runs (sb3-usdc {__version__})", "", f"`{command}`", ""]
    lines += [
        f"Test: {test['episodes']} episodes per task ({', '.join(test['tasks'])}) at 10 Hz per seed, episode i reset with "
        f"seed {test['seed']} + i, behind the filter each model was trained behind (its YAML's `HOCBFSafetyFilter` "
        "arguments, in the JSON's `filter_config`). SR / FR / CR: mean ± std over the seeds; AER / AEV: the seeds' "
        "mean of the mean ± std over episodes, as the paper's. The paper's rows (3 seeds, 200 episodes per task) print "
        "no std over seeds. Our AER is on the calibrated reward, not the paper's scale (`docs/environment.md`): the "
        "outcome shares and AEV compare. Training: the runs table (steps, episodes, success over the last 500 training "
        "episodes).",
        "",
    ]
    for protocol in PROTOCOLS:
        tables: dict[str, Any] = {}
        n_seeds: dict[str, int] = {}
        for method in BASELINES:
            done = tested.get((protocol, method))
            if not done:
                continue
            name = label(method, protocol)
            if len(done) < expected[(protocol, method)]:
                name += f", {len(done)} of {expected[(protocol, method)]} seeds"
            per_seed = [record["per_seed"][0] for _, record in done]
            first = done[0][0]
            record = {
                "name": name,
                "method": method,
                "protocol": protocol,
                "n_seeds": len(done),
                "seeds": [run.seed for run, _ in done],
                "models": [record["models"][0] for _, record in done],
                "algo": BASELINES[method][0],
                "filter_mode": BASELINES[method][2],
                "filter_config": done[0][1].get("filter_config", {}),
                "episodes_per_task": first.evaluation["episodes"],
                "seed": first.evaluation["seed"],
                "tasks": first.evaluation["tasks"],
                "steps": first.train["steps"],
                "demonstrations": first.train["demonstrations"],
                "table": aggregate_seeds(per_seed),
                "per_seed": per_seed,
            }
            write_json(out / f"{method}_{protocol}.json", record)
            paper = PAPER_NAMES[method]
            paper_rows = {row: cells for row, cells in PAPER_TABLE_I[paper].items() if row in record["table"]}
            tables.update({name: record["table"], f"paper: {paper}": paper_rows})
            n_seeds.update({name: len(done), f"paper: {paper}": 1})
        if tables:
            demonstrations = max(run.train["demonstrations"] for run in runs if run.protocol == protocol)
            expert = f", {demonstrations} episodes of the rule-based expert, half of every batch" if demonstrations else ""
            lines += [f"## Protocol `{protocol}`: {PROTOCOLS[protocol]}{expert}", "", format_table(tables, n_seeds), ""]
    lines += ["## Runs", "", *rows, ""]
    readme = out / "README.md"
    readme.write_text("\n".join(lines))
    return readme


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--methods", nargs="+", default=list(BASELINES), choices=list(BASELINES))
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--protocols", nargs="+", default=list(PROTOCOLS), choices=list(PROTOCOLS))
    parser.add_argument("--steps", type=int, default=None, help="training steps per run (default: the YAML's n_timesteps)")
    parser.add_argument("--demonstrations", type=int, default=200, help="expert episodes of the 'expert' protocol")
    parser.add_argument("--episodes", type=int, default=200, help="test episodes per task")
    parser.add_argument("--eval-seed", type=int, default=10_000, help="reset seed of the first test episode of every task")
    parser.add_argument("--tasks", nargs="+", default=list(TASKS), choices=TASKS)
    parser.add_argument("--conf-dir", type=Path, default=HYPERPARAMS, help="folder of the YAML files")
    parser.add_argument("--runs-dir", type=Path, default=Path("runs/table1"), help="the runs' folders")
    parser.add_argument("--out", type=Path, default=None, help="README.md and the JSON files (default: --runs-dir)")
    where = parser.add_mutually_exclusive_group()
    where.add_argument("--workers", type=int, default=None, help="local worker processes (default: one per CPU)")
    where.add_argument("--ray", metavar="ADDRESS", default=None, help="run on Ray: ray.init(address=ADDRESS), e.g. auto")
    parser.add_argument("--dry-run", action="store_true", help="print what each run still has to do, and stop")
    args, zoo_args = parser.parse_known_args(argv)
    if args.workers is not None and args.workers < 1:
        parser.error(f"--workers must be >= 1, got {args.workers}")
    if args.ray is not None:
        try:
            import_ray()
        except ImportError as error:
            parser.error(str(error))
    try:
        runs = plan_grid(
            args.methods,
            args.seeds,
            args.protocols,
            args.runs_dir,
            args.steps,
            args.demonstrations,
            args.episodes,
            args.eval_seed,
            tuple(args.tasks),
            args.conf_dir,
            tuple(zoo_args),
        )
    except ValueError as error:
        parser.error(str(error))
    if args.dry_run:
        for run in runs:
            print(f"{run.name}: {', '.join(pending(run)) or 'finished'} ({run.folder})")
        return
    count = iter(range(1, len(runs) + 1))

    def report(result: dict[str, Any]) -> None:
        error = f": {result['error']} (log: {result.get('log')})" if result["status"] == "failed" else ""
        seconds = f" in {result['seconds']:.0f} s" if "seconds" in result else ""
        print(f"[{next(count)}/{len(runs)}] {result['run']} {result['status']}{seconds}{error}", flush=True)

    results = run_grid(runs, args.workers, args.ray, report)
    command = shlex.join(["python", "-m", "sb3_usdc.table1", *(argv if argv is not None else sys.argv[1:])])
    readme = summarize(runs, args.out or args.runs_dir, results, command)
    failed = [result for result in results if result["status"] == "failed"]
    print(f"\n{readme}: {len(results) - len(failed)} of {len(runs)} runs finished, {len(failed)} failed")
    if failed:
        raise SystemExit(1)


if __name__ == "__main__":
    main()
