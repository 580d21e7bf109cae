"""Table I metrics and the evaluation command."""

import json
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from sb3_usdc import ENV_ID, USDC, evaluate
from sb3_usdc.evaluate import evaluate_model
from sb3_usdc.metrics import EpisodeResult, aggregate_seeds, episode_outcome, format_table, table_rows, task_metrics

ROOT = Path(__file__).resolve().parents[1]


def episodes_of(task, outcomes, rewards, speeds):
    return [EpisodeResult(task, o, r, v, 10, i) for i, (o, r, v) in enumerate(zip(outcomes, rewards, speeds, strict=True))]


def test_task_metrics_by_hand():
    metrics = task_metrics(
        episodes_of("left", ["success", "success", "frozen", "collision"], [100, 60, -20, -40], [8, 6, 2, 4])
    )
    assert (metrics["SR"], metrics["FR"], metrics["CR"]) == (50.0, 25.0, 25.0)
    assert metrics["AER"] == pytest.approx(25.0) and metrics["AER_std"] == pytest.approx(3275**0.5)
    assert metrics["AEV"] == pytest.approx(5.0) and metrics["AEV_std"] == pytest.approx(5**0.5)
    with pytest.raises(ValueError):
        task_metrics([])
    with pytest.raises(ValueError, match="outcome"):
        EpisodeResult("left", "crashed", 0.0, 0.0, 1, 0)


def test_outcome_from_info():
    assert episode_outcome({"arrived": True, "crashed": False}) == "success"
    assert episode_outcome({"arrived": False, "crashed": True}) == "collision"
    assert episode_outcome({"arrived": False, "crashed": False, "frozen": True}) == "frozen"


def test_mean_row_and_seed_aggregation():
    seed0 = table_rows(
        episodes_of("left", ["success", "collision"], [10, 0], [5, 5])
        + episodes_of("right", ["success"] * 2, [30, 30], [7, 9])
    )
    assert list(seed0) == ["left", "right", "MEAN"]
    assert seed0["MEAN"]["SR"] == 75.0 and seed0["MEAN"]["AER"] == pytest.approx(17.5)
    assert seed0["MEAN"]["AER_std"] == pytest.approx((5.0 + 0.0) / 2)
    seed1 = table_rows(
        episodes_of("left", ["success"] * 2, [10, 10], [5, 5]) + episodes_of("right", ["frozen"] * 2, [0, 0], [1, 1])
    )
    agg = aggregate_seeds([seed0, seed1])
    assert agg["left"]["SR"] == (75.0, 25.0)
    for row in agg.values():
        assert sum(row[m][0] for m in ("SR", "FR", "CR")) == pytest.approx(100.0)
    text = format_table({"USDC": agg}, {"USDC": 2})
    assert "| LT | USDC | 75.0 ± 25.0 |" in text and "| MEAN | USDC |" in text


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory):
    path = tmp_path_factory.mktemp("model") / "tiny.zip"
    model = USDC(
        "MlpPolicy",
        gym.make(ENV_ID),
        n_critics=2,
        n_quantiles=4,
        learning_starts=10,
        batch_size=8,
        buffer_size=100,
        policy_kwargs=dict(net_arch=[8]),
        seed=0,
    )
    model.learn(20)
    model.save(path)
    return path


def test_evaluation_is_reproducible(tiny_model):
    model = USDC.load(tiny_model, buffer_size=1)
    first = evaluate_model(model, episodes=1, seed=3, filter_mode="off", tasks=("right",), progress=False)
    again = evaluate_model(model, episodes=1, seed=3, filter_mode="off", tasks=("right",), progress=False)
    assert first == again and first[0].task == "right" and first[0].seed == 3


def test_episodes_count_the_filters_interventions(tiny_model):
    model = USDC.load(tiny_model, buffer_size=1)
    (unfiltered,) = evaluate_model(model, episodes=1, seed=3, filter_mode="off", tasks=("left",), progress=False)
    (filtered,) = evaluate_model(model, episodes=1, seed=3, filter_mode="direct", tasks=("left",), progress=False)
    assert unfiltered.interventions == 0
    assert 0 < filtered.interventions <= filtered.length


def test_test_env_takes_the_filters_arguments(tiny_model):
    model = USDC.load(tiny_model, buffer_size=1)
    env = evaluate.make_test_env("left", "usdc", model, filter_config={"vote": False})
    assert env.vote is False and env.mode == "usdc" and env.estimator is not None
    assert evaluate.make_test_env("left", "usdc", model).vote is True


def test_evaluate_command_writes_table(tiny_model, tmp_path):
    out = tmp_path / "usdc_direct"
    cmd = [
        sys.executable,
        "-m",
        "sb3_usdc.evaluate",
        str(tiny_model),
        "--episodes",
        "1",
        "--tasks",
        "left",
        "--filter-mode",
        "direct",
        "--name",
        "Dir-CBF",
        "--out",
        str(out),
        "--no-progress",
    ]
    result = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "| LT | Dir-CBF |" in result.stdout and "| MEAN | Dir-CBF |" in result.stdout
    record = json.loads(out.with_suffix(".json").read_text())
    assert record["filter_mode"] == "direct" and record["n_seeds"] == 1
    lines = out.with_suffix(".csv").read_text().splitlines()
    assert len(lines) == 2 and lines[0].endswith(",seed,interventions")
    merged = subprocess.run(
        [sys.executable, "-m", "sb3_usdc.evaluate", "--table", str(out.with_suffix(".json"))],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert "| LT | Dir-CBF |" in merged.stdout


def test_baseline_arguments(tmp_path):
    from sb3_usdc.baselines import zoo_arguments

    args = zoo_arguments("pure-dsac", 3, 1000, ROOT / "hyperparams")
    assert args[:2] == ["--algo", "dsac"] and args[-4:] == ["--seed", "3", "-n", "1000"]
    assert args[args.index("--conf-file") + 1].endswith("pure_dsac.yml")
    with pytest.raises(ValueError, match="direct"):
        zoo_arguments("dir-cbf", 0, None, ROOT / "hyperparams")
    with pytest.raises(ValueError, match="not found"):
        zoo_arguments("usdc", 0, None, tmp_path)


def test_learning_curves_from_monitor_files(tmp_path):
    from sb3_usdc.plots import plot_learning_curves, read_monitor

    for seed in range(2):
        run = tmp_path / f"run{seed}"
        run.mkdir()
        lines = ['#{"t_start": 0, "env_id": "x"}', "r,l,t,arrived,crashed"]
        lines += [f"{10.0 * i},{20 + i},{i},{i % 2 == 0},{i % 3 == 0 and i % 2 != 0}" for i in range(30)]
        (run / "0.monitor.csv").write_text("\n".join(lines) + "\n")
    data = read_monitor(tmp_path / "run0")
    assert data["t_steps"][0] == 20 and data["success"].sum() == 15
    assert np.all(data["success"] + data["collision"] + data["frozen"] == 1)
    out = plot_learning_curves([tmp_path / "run0", tmp_path / "run1"], tmp_path / "curves.png", window=5)
    assert out.exists() and out.stat().st_size > 1000
    steps = plot_learning_curves([tmp_path / "run0"], tmp_path / "steps.png", window=5, axis="steps")
    assert steps.exists()
    with pytest.raises(ValueError, match="axis"):
        plot_learning_curves([tmp_path / "run0"], tmp_path / "x.png", axis="seconds")


def test_expert_row(tmp_path, capsys):
    out = tmp_path / "expert"
    evaluate.main(["--policy", "expert", "--episodes", "2", "--tasks", "straight", "--out", str(out), "--no-progress"])
    printed = capsys.readouterr().out
    assert "| GS | Rule-based expert (not in the paper) | 100.0 |" in printed
    record = json.loads(out.with_suffix(".json").read_text())
    assert record["algo"] == "expert" and record["table"]["straight"]["SR"][0] == 100.0
    with pytest.raises(SystemExit):
        evaluate.main(["--policy", "expert", "--filter-mode", "usdc"])


def test_learning_curves_of_several_methods_and_the_outcome_table(tmp_path):
    from sb3_usdc.plots import outcome_table, parse_groups, plot_learning_curves

    for name in ("a", "b"):
        run = tmp_path / name
        run.mkdir()
        lines = ['#{"t_start": 0, "env_id": "x"}', "r,l,t,arrived,crashed"]
        lines += [f"{float(i)},10,{i},{i >= 5},{i < 2}" for i in range(10)]
        (run / "0.monitor.csv").write_text("\n".join(lines) + "\n")
    groups = parse_groups([f"A={tmp_path / 'a'},{tmp_path / 'b'}", f"B={tmp_path / 'b'}"])
    assert list(groups) == ["A", "B"] and len(groups["A"]) == 2
    assert parse_groups([str(tmp_path / "a")]) == [tmp_path / "a"]
    with pytest.raises(ValueError, match="LABEL"):
        parse_groups([str(tmp_path / "a"), f"B={tmp_path / 'b'}"])
    assert plot_learning_curves(groups, tmp_path / "methods.png", window=3).stat().st_size > 1000
    table = outcome_table(tmp_path / "a", every=5).splitlines()
    # episodes 0-4: 2 collisions, 3 frozen; 5-9: all arrived; 10 steps each
    assert table[2] == "| 0-4 | 0.00 | 0.60 | 0.40 | 2 | 50 |"
    assert table[3] == "| 5-9 | 1.00 | 0.00 | 0.00 | 7 | 100 |"


def test_record_episode_writes_a_gif(tmp_path):
    from PIL import Image

    from sb3_usdc.envs.drivers import LaneFollower
    from sb3_usdc.evaluate import make_test_env, record_episode

    env = make_test_env("right", "direct", None, env_config={"duration": 2}, render_mode="rgb_array")
    outcome, executed = record_episode(LaneFollower(env), env, seed=0, path=tmp_path / "gif" / "e.gif", every=2, size=64)
    env.close()
    assert outcome == "frozen" and len(executed) == 20  # 2 s at 10 Hz, not yet through the junction
    assert set(executed) <= {"rl", "cbf", "rl-unsafe", "cbf-unsafe"}
    with Image.open(tmp_path / "gif" / "e.gif") as gif:
        assert gif.size == (64, 64) and gif.n_frames == 11  # the reset frame and every second step


def test_main_job_evaluates_a_model_and_prints_the_papers_row(tmp_path, capsys):
    import gymnasium as gym

    from sb3_usdc import USDC
    from sb3_usdc.__main__ import main

    model = USDC("MlpPolicy", gym.make("sb3_usdc/Intersection-v0"), policy_kwargs=dict(net_arch=[8]), n_quantiles=4)
    model.save(tmp_path / "tiny.zip")
    main(["--model", str(tmp_path / "tiny.zip"), "--episodes", "1", "--no-gif", "--out", str(tmp_path / "out")])
    printed = capsys.readouterr().out
    assert "| MEAN | paper: USDC | 93.2 | 4.7 | 3.7 | 207.3 ± 35.6 | 7.77 ± 0.34 |" in printed
    assert "| LT | ours: USDC (tiny.zip) |" in printed
    record = json.loads((tmp_path / "out" / "table.json").read_text())
    assert set(record["table"]) == {"left", "straight", "right", "MEAN"}
    with pytest.raises(SystemExit):
        main(["--train", "--model", str(tmp_path / "tiny.zip")])


def test_main_job_trains_with_the_from_scratch_recipe_and_tests_behind_its_filter(tmp_path, monkeypatch, capsys):
    import sb3_usdc.__main__ as main_job
    from sb3_usdc import USDC

    seen = []

    def evaluate_model(model, episodes, **kwargs):
        seen.append(kwargs)
        return real(model, episodes, tasks=("right",), **kwargs)

    real = main_job.evaluate_model
    monkeypatch.setattr(main_job, "evaluate_model", evaluate_model)
    main_job.main(["--train", "--steps", "40", "--episodes", "1", "--no-gif", "--out", str(tmp_path)])
    assert seen == [dict(seed=10_000, filter_mode="usdc", filter_config={"vote": False})]
    assert "trained 40 steps" in capsys.readouterr().out
    model = USDC.load(tmp_path / "usdc_intersection.zip", buffer_size=1)
    assert model.num_timesteps == 40 and model.store_executed_action is False


def test_shipped_model_loads_and_fits_the_environment():
    import gymnasium as gym

    from sb3_usdc import USDC
    from sb3_usdc.__main__ import shipped_model_path

    model = USDC.load(shipped_model_path(), device="cpu", buffer_size=1)
    env = gym.make("sb3_usdc/Intersection-v0", config={"policy_frequency": 10})
    assert model.observation_space == env.observation_space and model.action_space == env.action_space
    obs, _ = env.reset(seed=0)
    action, _ = model.predict(obs, deterministic=True)
    assert env.action_space.contains(action)
