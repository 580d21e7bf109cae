"""The Table I grid (``python -m sb3_usdc.table1``, its engine ``sb3_usdc.grid``): the plan and its checks, failures,
resuming, and a tiny grid (two methods x two seeds, 200 steps, one test episode) in local workers and on Ray."""

import json
import shutil
import sys
from pathlib import Path

import gymnasium as gym
import pytest

from sb3_usdc import DSAC, ENV_ID, evaluate, grid, table1
from sb3_usdc.baselines import BASELINES, PAPER_NAMES, filter_config, hyperparameters
from sb3_usdc.grid import pending, run_grid, run_task
from sb3_usdc.metrics import PAPER_TABLE_I
from sb3_usdc.table1 import plan_grid

ROOT = Path(__file__).resolve().parents[1]
TINY = ["--steps", "200", "--episodes", "1", "--tasks", "right", "--protocols", "paper", "--seeds", "0", "1"]


def broken_conf(tmp_path: Path) -> Path:
    """The package's YAML files, with dsac's made invalid (0 quantiles: DSAC raises at construction)."""
    conf = tmp_path / "conf"
    shutil.copytree(ROOT / "hyperparams", conf)
    path = conf / "dsac.yml"
    path.write_text(path.read_text().replace("n_quantiles: 32", "n_quantiles: 0", 1))
    return conf


def test_plan_trains_each_method_once_and_dir_cbf_tests_the_usdc_runs(tmp_path):
    runs = plan_grid(["usdc", "dir-cbf", "dsac"], [0, 1], ["paper", "expert"], tmp_path, steps=100, demonstrations=7)
    assert sorted(run.name for run in runs) == sorted(
        f"{protocol}/{method}_s{seed}" for protocol in ("paper", "expert") for method in ("usdc", "dsac") for seed in (0, 1)
    )
    usdc = [run for run in runs if run.method == "usdc"]
    assert all(run.evaluations == (("usdc", "usdc"), ("dir-cbf", "direct")) for run in usdc)
    assert {run.train["demonstrations"] for run in runs if run.protocol == "expert"} == {7}
    assert {run.train["demonstrations"] for run in runs if run.protocol == "paper"} == {0}
    assert all(run.folder == tmp_path.resolve() / run.protocol / f"{run.method}_s{run.seed}" for run in runs)
    only_dir_cbf = plan_grid(["dir-cbf"], [0], ["paper"], tmp_path)
    assert only_dir_cbf[0].method == "usdc" and only_dir_cbf[0].evaluations == (("dir-cbf", "direct"),)
    assert only_dir_cbf[0].train["steps"] == 300_000  # the YAML's n_timesteps
    assert pending(only_dir_cbf[0]) == ["train", "eval_direct"]
    assert set(PAPER_NAMES) == set(BASELINES) and set(PAPER_NAMES.values()) == set(PAPER_TABLE_I)
    assert hyperparameters("dir-cbf")["env_wrapper"] == hyperparameters("usdc")["env_wrapper"]


def test_each_model_is_tested_behind_the_filter_it_was_trained_behind(tmp_path, monkeypatch):
    # the shipped YAMLs: usdc's filter without the vote, no filter for the others
    assert filter_config("usdc") == filter_config("dir-cbf") == {"vote": False}
    assert filter_config("dsac") == filter_config("usdc-nocbf") == {}
    conf = tmp_path / "conf"
    shutil.copytree(ROOT / "hyperparams", conf)
    path = conf / "usdc.yml"
    path.write_text(path.read_text().replace("        vote: False\n", "        vote: True\n        margin_gain: 2.0\n", 1))
    assert filter_config("usdc", conf) == {"vote": True, "margin_gain": 2.0}
    (run,) = plan_grid(["usdc", "dir-cbf"], [0], ["paper"], tmp_path / "runs", steps=100, conf_dir=conf)
    seen = []

    def evaluate_model(model, episodes, seed, mode, tasks, progress, filter_config):
        seen.append((mode, filter_config))
        raise StopIteration  # what happens after the call is tested by the tiny grids

    monkeypatch.setattr(grid, "evaluate_model", evaluate_model)
    for method, mode in run.evaluations:
        with pytest.raises(StopIteration):
            grid.evaluate_run(run, None, run.folder / "model.zip", method, mode)
    assert seen == [("usdc", {"vote": True, "margin_gain": 2.0}), ("direct", {"vote": True, "margin_gain": 2.0})]


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        (dict(methods=["sac"]), "unknown"),
        (dict(protocols=["fast"]), "unknown"),
        (dict(methods=[]), "no methods"),
        (dict(seeds=[]), "distinct seeds"),
        (dict(seeds=[1, 1]), "distinct seeds"),
        (dict(steps=0), ">= 1"),
        (dict(episodes=0), ">= 1"),
        (dict(demonstrations=0), ">= 1"),
    ],
)
def test_plan_rejects_bad_input(tmp_path, kwargs, match):
    arguments = {**dict(methods=["dsac"], seeds=[0], protocols=["paper"], runs_dir=tmp_path), **kwargs}
    with pytest.raises(ValueError, match=match):
        plan_grid(**arguments)


def test_a_finished_run_with_other_settings_stops_the_grid(tmp_path):
    (run,) = plan_grid(["dsac"], [0], ["paper"], tmp_path, steps=100)
    run.folder.mkdir(parents=True)
    (run.folder / "train.json").write_text(json.dumps({"settings": {**run.train, "steps": 50}}))
    with pytest.raises(ValueError, match=r"other settings: .*dsac_s0 \(steps\)"):
        plan_grid(["dsac"], [0], ["paper"], tmp_path, steps=100)


def test_command_line_errors(tmp_path, monkeypatch, capsys):
    common = ["--runs-dir", str(tmp_path), "--dry-run"]
    for bad in (["--methods", "sac"], ["--workers", "0"], ["--workers", "2", "--ray", "auto"], ["--seeds", "0", "0"]):
        with pytest.raises(SystemExit):
            table1.main([*bad, *common])
    monkeypatch.setitem(sys.modules, "ray", None)  # Ray not installed
    with pytest.raises(SystemExit):
        table1.main(["--ray", "auto", *common])
    assert "pip install 'sb3-usdc[cluster]'" in capsys.readouterr().err
    with pytest.raises(ValueError, match="workers"):
        run_grid(plan_grid(["dsac"], [0], ["paper"], tmp_path, steps=1), workers=0)
    table1.main(["--methods", "dsac", "dir-cbf", "--seeds", "3", *common])
    assert capsys.readouterr().out.splitlines() == [
        f"{protocol}/{method}_s3: train, eval_{mode} ({tmp_path.resolve()}/{protocol}/{method}_s3)"
        for protocol in ("paper", "expert")
        for method, mode in (("dsac", "off"), ("usdc", "direct"))
    ]


def fake_training(num_timesteps: int, calls: list):
    """A stand-in for ``sb3_usdc.baselines.main`` that saves a tiny DSAC model where rl-zoo3 would."""

    def train(argv: list[str]) -> None:
        calls.append(argv)
        folder = Path(argv[argv.index("-f") + 1]) / "dsac" / f"{grid.MODEL_NAME}_1"
        folder.mkdir(parents=True)
        model = DSAC("MlpPolicy", gym.make(ENV_ID), policy_kwargs=dict(net_arch=[8]), n_quantiles=4, buffer_size=10)
        model.num_timesteps = num_timesteps
        model.save(folder / f"{grid.MODEL_NAME}.zip")

    return train


def test_failures_restarts_and_skips_of_one_run(tmp_path, monkeypatch):
    (run,) = plan_grid(["dsac"], [0], ["paper"], tmp_path, steps=100, episodes=1, tasks=("right",))
    log = run.folder / "run.log"

    def boom(argv):
        raise RuntimeError("boom")

    monkeypatch.setattr(grid.baselines, "main", boom)
    result = run_task(run)
    assert result["status"] == "failed" and result["error"] == "RuntimeError: boom" and result["log"] == str(log)
    assert "Traceback" in log.read_text() and pending(run) == ["train", "eval_off"]
    calls: list = []
    monkeypatch.setattr(grid.baselines, "main", fake_training(10, calls))  # an interrupted run: rl-zoo3 saves it too
    result = run_task(run)
    assert result["status"] == "failed" and "training stopped at 10 of 100 steps" in result["error"]
    assert not (run.folder / "train.json").exists()
    assert calls[0][:4] == ["dsac", "--seed", "0", "--steps"] and "--demonstrations" in calls[0]
    assert calls[0][calls[0].index("--conf-dir") + 1] == str((ROOT / "hyperparams").resolve())
    monkeypatch.setattr(grid.baselines, "main", fake_training(100, calls))
    assert run_task(run)["status"] == "done" and pending(run) == []
    assert "an unfinished training run, restarted from step 0" in log.read_text()
    marker = json.loads((run.folder / "train.json").read_text())
    assert marker["num_timesteps"] == 100 and marker["settings"] == run.train
    record = json.loads((run.folder / "eval_off.json").read_text())
    assert record["settings"] == run.evaluation and record["models"] == [f"paper/dsac_s0/{marker['model']}"]
    # finished: skipped without a worker; a lost test is redone without training again
    monkeypatch.setattr(grid.baselines, "main", boom)
    assert run_grid([run], workers=1, report=lambda result: None)[0]["status"] == "skipped"
    (run.folder / "eval_off.json").unlink()
    assert pending(run) == ["eval_off"]
    assert run_task(run)["status"] == "done" and len(calls) == 2 and pending(run) == []


def check_tiny_grid(tmp_path: Path, where: list[str], capsys) -> None:
    """Two methods x two seeds, the second method's training raising in both; then again, and once done."""
    out, runs = tmp_path / "out", tmp_path / "runs"
    common = [*TINY, "--conf-dir", str(broken_conf(tmp_path)), "--runs-dir", str(runs), "--out", str(out), *where]
    with pytest.raises(SystemExit, match="1"):
        table1.main(["--methods", "pure-dsac", "dsac", *common])
    printed = capsys.readouterr().out
    assert printed.count(" done in ") == 2 and printed.count(" failed in ") == 2, printed
    assert "paper/dsac_s1 failed in" in printed and "n_quantiles must be an integer >= 1, got 0" in printed
    assert f"(log: {runs.resolve()}/paper/dsac_s1/run.log)" in printed
    assert "Traceback" in (runs / "paper" / "dsac_s0" / "run.log").read_text()
    readme = (out / "README.md").read_text()
    for row in ("| RT | Pure-DSAC (ours) |", "| RT | paper: Pure-DSAC | 88.5 |", "| MEAN | Pure-DSAC (ours) |"):
        assert row in readme
    assert "| paper/dsac_s0 | failed: ValueError: n_quantiles" in readme and "| paper/pure-dsac_s1 | done | 200 |" in readme
    assert "| LT |" not in readme and "DSAC (ours)" not in readme.replace("Pure-DSAC (ours)", "")
    record = json.loads((out / "pure-dsac_paper.json").read_text())
    assert record["n_seeds"] == 2 and record["seeds"] == [0, 1] and len(record["per_seed"]) == 2
    assert set(record["table"]) == {"right", "MEAN"} and not (out / "dsac_paper.json").exists()
    evaluate.main(["--table", str(out / "pure-dsac_paper.json")])
    assert "| RT | Pure-DSAC (ours) |" in capsys.readouterr().out
    # the same grid again (its finished runs are skipped, before any worker starts), and the finished part alone
    table1.main(["--methods", "pure-dsac", "dsac", *common, "--dry-run"])
    assert capsys.readouterr().out.count(": train, eval_off (") == 2
    table1.main(["--methods", "pure-dsac", *common])
    printed = capsys.readouterr().out
    assert printed.count(" skipped") == 2 and "2 of 2 runs finished, 0 failed" in printed, printed


def test_tiny_grid_in_local_workers(tmp_path, capsys):
    check_tiny_grid(tmp_path, ["--workers", "2"], capsys)


@pytest.mark.slow  # a local Ray instance takes 15-20 s to start and several processes: only on demand
def test_tiny_grid_on_ray(tmp_path, capsys):
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        check_tiny_grid(tmp_path, ["--ray", "auto"], capsys)  # the running local instance
    finally:
        ray.shutdown()
