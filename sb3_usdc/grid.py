"""Run a grid of training runs, each trained and tested in its own folder, resumable, in local worker processes or on
a Ray cluster: the engine of ``python -m sb3_usdc.table1``.

A :class:`Run` trains one baseline (:func:`sb3_usdc.baselines.main`, i.e. rl-zoo3) for one seed into
``<folder>/logs/`` and tests its model (:func:`sb3_usdc.evaluate.evaluate_model`) once per filter mode into
``<folder>/eval_<mode>.csv`` / ``.json``; everything it prints goes to ``<folder>/run.log``. ``train.json``, written
once training has done all its steps, and the tests' JSON files are the done-markers: :func:`run_grid` skips what is
finished, and a run killed while training starts again from step 0 (rl-zoo3's ``-i`` continues a model with a new
step counter, new random warm-up steps, a reset environment and new random generators; not the run it was).

:func:`run_grid` gives the unfinished runs to a ``ProcessPoolExecutor`` (spawned processes, a fresh one per run, one
torch thread each) or, with a Ray address, to Ray as tasks of one CPU each (``ray.remote(num_cpus=1)``, a fresh
worker process per task; the runs' folders must be on a file system that the driver and the nodes share). A run that
raises is reported as ``failed`` with its error and log and the others go on.
"""

from __future__ import annotations

import contextlib
import json
import multiprocessing
import os
import shutil
import sys
import time
import traceback
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sb3_usdc import baselines
from sb3_usdc.baselines import BASELINES, PAPER_NAMES
from sb3_usdc.envs import ENV_ID
from sb3_usdc.evaluate import evaluate_model, evaluation_record, load_model
from sb3_usdc.metrics import write_results
from sb3_usdc.version import __version__

CLUSTER_EXTRA = "pip install 'sb3-usdc[cluster]'"
MODEL_NAME = ENV_ID.replace("/", "-")  # rl-zoo3's name of the run's folder and zip


@dataclass(frozen=True)
class Run:
    """
    One training run of the grid and the tests of its model.

    :param method: the trained baseline (a key of :data:`~sb3_usdc.baselines.BASELINES` but ``dir-cbf``)
    :param seed: training seed
    :param protocol: a key of :data:`sb3_usdc.table1.PROTOCOLS`
    :param folder: the run's folder (absolute)
    :param train: training settings, stored in ``train.json`` (a marker with other settings is stale)
    :param evaluations: ``(table entry, filter mode)`` of each test of the model (``("dir-cbf", "direct")`` too for
        the ``usdc`` runs when Dir-CBF is in the grid)
    :param evaluation: test settings (episodes per task, first reset seed, tasks)
    :param conf_dir: folder of the YAML files (its file's hash is in ``train``)
    """

    method: str
    seed: int
    protocol: str
    folder: Path
    train: dict[str, Any]
    evaluations: tuple[tuple[str, str], ...]
    evaluation: dict[str, Any]
    conf_dir: Path = baselines.HYPERPARAMS

    @property
    def name(self) -> str:
        return f"{self.protocol}/{self.method}_s{self.seed}"


def read_marker(path: Path) -> dict[str, Any] | None:
    """A done-marker's content, ``None`` if it is missing or unreadable (a write that was killed)."""
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def pending(run: Run) -> list[str]:
    """What the run still has to do: ``train`` and / or ``eval_<mode>`` (nothing: finished)."""
    todo = [] if read_marker(run.folder / "train.json") else ["train"]
    for _, mode in run.evaluations:
        marker = read_marker(run.folder / f"eval_{mode}.json")
        if todo or marker is None or marker.get("settings") != run.evaluation:
            todo.append(f"eval_{mode}")
    return todo


def limit_threads() -> None:
    """One torch / OpenMP thread in this process (one run per core)."""
    import torch as th

    for name in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ[name] = "1"
    th.set_num_threads(1)


def run_task(run: Run) -> dict[str, Any]:
    """
    Train the run (unless ``train.json`` says it is done) and test its model, with every output in ``run.log``.

    :return: ``run``, ``status`` (``done`` or ``failed``), ``error``, ``log`` and ``seconds``; never raises for a
        failure of the run (the exception's traceback goes to the log)
    """
    limit_threads()
    run.folder.mkdir(parents=True, exist_ok=True)
    log, start = run.folder / "run.log", time.time()
    result = {"run": run.name, "status": "done", "error": None, "log": str(log)}
    with log.open("a") as handle, contextlib.redirect_stdout(handle), contextlib.redirect_stderr(handle):
        print(f"=== {time.strftime('%Y-%m-%d %H:%M:%S')} {run.name}: {', '.join(pending(run))} ===", flush=True)
        try:
            model, zip_path = train_run(run)
            for method, mode in run.evaluations:
                evaluate_run(run, model, zip_path, method, mode)
        except (Exception, SystemExit) as error:  # rl-zoo3 exits on bad arguments
            traceback.print_exc()
            result = failure(run, error)
    result["seconds"] = round(time.time() - start, 1)
    return result


def train_run(run: Run) -> tuple[Any, Path]:
    """Train the run through :func:`sb3_usdc.baselines.main` unless ``train.json`` says it is done; load its model."""
    algo, marker = BASELINES[run.method][0], read_marker(run.folder / "train.json")
    if marker is not None:
        zip_path = run.folder / marker["model"]
        return load_model(str(zip_path), algo), zip_path
    logs = run.folder / "logs"
    if logs.exists():
        print(f"{logs}: an unfinished training run, restarted from step 0", flush=True)
        shutil.rmtree(logs)
    for old in run.folder.glob("eval_*"):
        old.unlink()
    settings, start = run.train, time.time()
    argv = [run.method, "--seed", str(run.seed), "--steps", str(settings["steps"])]
    argv += ["--demonstrations", str(settings["demonstrations"]), "-f", str(logs), "--eval-freq", "-1"]
    argv += ["--conf-dir", str(run.conf_dir), "--num-threads", "1", *settings["zoo_args"]]
    saved_argv = sys.argv
    try:
        baselines.main(argv)
    finally:
        sys.argv = saved_argv
    zips = sorted(logs.glob(f"*/{MODEL_NAME}_*/{MODEL_NAME}.zip"))
    if len(zips) != 1:
        raise RuntimeError(f"expected one trained model under {logs}, found {len(zips)}")
    model = load_model(str(zips[0]), algo)
    if model.num_timesteps < settings["steps"]:  # rl-zoo3 saves the model of an interrupted run too
        raise RuntimeError(f"training stopped at {model.num_timesteps} of {settings['steps']} steps")
    marker = {
        "settings": settings,
        "model": str(zips[0].relative_to(run.folder)),
        "num_timesteps": model.num_timesteps,
        "seconds": round(time.time() - start, 1),
        "version": __version__,
        **training_outcomes(zips[0].parent),
    }
    write_json(run.folder / "train.json", marker)
    return model, zips[0]


def training_outcomes(folder: Path) -> dict[str, Any]:
    """Training episodes and the success share of the last 500 of them (rl-zoo3's monitor file)."""
    from sb3_usdc.plots import read_monitor

    try:
        success = read_monitor(folder)["success"]
    except FileNotFoundError:
        return {"episodes": 0, "success_last_500": None}
    return {"episodes": len(success), "success_last_500": float(success[-500:].mean()) if len(success) else None}


def evaluate_run(run: Run, model: Any, zip_path: Path, method: str, mode: str) -> None:
    """Test the run's model in filter mode ``mode`` into ``eval_<mode>.csv`` / ``.json`` unless that is done."""
    stem = run.folder / f"eval_{mode}"
    marker = read_marker(stem.with_suffix(".json"))
    if marker is not None and marker.get("settings") == run.evaluation:
        return
    settings = run.evaluation
    tasks = tuple(settings["tasks"])
    # behind the filter the model was trained behind (the YAML's HOCBFSafetyFilter arguments, e.g. vote: False)
    config = baselines.filter_config(run.method, run.conf_dir) if mode != "off" else {}
    results = evaluate_model(model, settings["episodes"], settings["seed"], mode, tasks, progress=False, filter_config=config)
    name = f"{PAPER_NAMES[method]}, {run.name}"
    algo = BASELINES[method][0]
    model_name = f"{run.name}/{zip_path.relative_to(run.folder)}"  # relative to the runs' folder
    record = evaluation_record(name, {model_name: results}, algo, mode, settings["episodes"], settings["seed"], tasks)
    write_results(stem, {run.name: results}, {**record, "filter_config": config, "settings": settings})
    print(f"{stem}.json: MEAN SR {record['table']['MEAN']['SR'][0]:.1f} %", flush=True)


def write_json(path: Path, data: Any) -> None:
    """Write ``data`` as JSON in one step (a temporary file renamed), so a killed write leaves no half marker."""
    temporary = path.with_name(path.name + ".tmp")
    temporary.write_text(json.dumps(data, indent=2))
    os.replace(temporary, path)


def run_grid(
    runs: list[Run], workers: int | None = None, ray_address: str | None = None, report: Callable[[dict], None] = print
) -> list[dict[str, Any]]:
    """
    Do every unfinished run of ``runs``: in local worker processes, or as Ray tasks.

    :param runs: from :func:`sb3_usdc.table1.plan_grid`
    :param workers: local worker processes (``None``: one per CPU); ignored with Ray
    :param ray_address: ``ray.init(address=...)`` (``"auto"``, ``"ray://host:10001"``, ``"local"``); an initialised
        Ray is used as it is. ``None``: local workers
    :param report: called with each run's result as it finishes
    :return: one result per run (:func:`run_task`'s; ``status`` ``skipped`` for a finished run)
    :raises ValueError: for workers < 1
    :raises ImportError: for Ray asked for but not installed
    """
    if workers is not None and workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    results = [{"run": run.name, "status": "skipped", "error": None} for run in runs if not pending(run)]
    todo = [run for run in runs if pending(run)]
    for result in results:
        report(result)
    if not todo:
        return results
    if ray_address is not None:
        ray = import_ray()
        if not ray.is_initialized():
            ray.init(address=ray_address)
        task = ray.remote(num_cpus=1, max_calls=1)(run_task)
        futures = {task.remote(run): run for run in todo}
        while futures:
            (ready,), _ = ray.wait(list(futures), num_returns=1)
            run = futures.pop(ready)
            try:
                result = ray.get(ready)
            except Exception as error:  # the worker died (out of memory, node lost)
                result = failure(run, error)
            report(result)
            results.append(result)
        return results
    per_child = {"max_tasks_per_child": 1} if sys.version_info >= (3, 11) else {}  # a fresh process per run
    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(min(workers or os.cpu_count() or 1, len(todo)), mp_context=context, **per_child) as pool:
        futures = {pool.submit(run_task, run): run for run in todo}
        for future in as_completed(futures):
            try:
                result = future.result()
            except Exception as error:  # a worker killed (out of memory, a signal) breaks the pool
                result = failure(futures[future], error)
            report(result)
            results.append(result)
    return results


def failure(run: Run, error: BaseException) -> dict[str, Any]:
    """A failed run's result (its error as ``"Type: message"``)."""
    error_text = f"{type(error).__name__}: {error}"
    return {"run": run.name, "status": "failed", "error": error_text, "log": str(run.folder / "run.log")}


def import_ray() -> Any:
    """Ray, or an ``ImportError`` that says how to install it."""
    try:
        import ray
    except ImportError as error:
        raise ImportError(f"--ray needs Ray, which is not installed: {CLUSTER_EXTRA}") from error
    return ray
