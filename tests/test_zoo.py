"""rl-zoo3 integration: the real commands, in subprocesses (train, enjoy, optimize, python -m sb3_usdc.train)."""

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TINY = """
Pendulum-v1:
  n_timesteps: 300
  policy: 'MlpPolicy'
  learning_starts: 100
  batch_size: 32
  buffer_size: 100000
  n_critics: 3
  n_quantiles: 8
  policy_kwargs: "dict(net_arch=[16, 16])"
"""


def run(args, cwd, timeout=240):
    # the repository's sources, whatever copy of sb3_usdc is installed
    env = {**os.environ, "CUDA_VISIBLE_DEVICES": "", "PYTHONPATH": str(ROOT)}
    result = subprocess.run([sys.executable, *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    return result.stdout + result.stderr


@pytest.fixture(scope="module")
def conf(tmp_path_factory):
    path = tmp_path_factory.mktemp("conf") / "tiny.yml"
    path.write_text(TINY)
    return path


def hook_installed() -> bool:
    import importlib.util

    return importlib.util.find_spec("sb3_usdc_zoo_hook") is not None and any(
        (Path(p) / "sb3_usdc_zoo.pth").exists() for p in sys.path
    )


@pytest.mark.skipif(not hook_installed(), reason="sb3_usdc_zoo.pth is installed by a regular (non-editable) pip install")
@pytest.mark.parametrize("algo", ["usdc", "dsac"])
def test_rl_zoo3_train_and_enjoy_unmodified(algo, conf, tmp_path):
    logs = tmp_path / "logs"
    run(
        [
            "-m",
            "rl_zoo3.train",
            "--algo",
            algo,
            "--env",
            "Pendulum-v1",
            "--conf-file",
            str(conf),
            "-f",
            str(logs),
            "--seed",
            "0",
        ],
        tmp_path,
    )
    assert (logs / algo / "Pendulum-v1_1" / "Pendulum-v1.zip").exists()
    out = run(
        [
            "-m",
            "rl_zoo3.enjoy",
            "--algo",
            algo,
            "--env",
            "Pendulum-v1",
            "-f",
            str(logs),
            "--exp-id",
            "1",
            "-n",
            "20",
            "--no-render",
        ],
        tmp_path,
    )
    assert "Error" not in out


def test_sb3_usdc_train_entry_and_optimize(conf, tmp_path):
    logs = tmp_path / "logs"
    args = ["-m", "sb3_usdc.train", "--algo", "usdc", "--env", "Pendulum-v1", "--conf-file", str(conf), "-f", str(logs)]
    run([*args, "--seed", "0"], tmp_path)
    assert (logs / "usdc" / "Pendulum-v1_1" / "Pendulum-v1.zip").exists()
    optimize = "-optimize --n-trials 2 --n-jobs 1 --sampler random --pruner none --n-evaluations 1 --eval-episodes 1 -n 120"
    out = run([*args, *optimize.split()], tmp_path, timeout=600)
    assert re.search(r"Number of finished trials:\s+2", out), out[-2000:]


def test_enjoy_load_does_not_commit_the_replay_buffer(tmp_path):
    # rl-zoo3's enjoy reloads USDC with the saved buffer_size (its off-policy shortcut is a hard-coded list)
    script = f"""
import resource, gymnasium as gym
from sb3_usdc import USDC
USDC("MlpPolicy", "Pendulum-v1", buffer_size=2_000_000, n_critics=5).save({str(tmp_path / "m.zip")!r})
before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
model = USDC.load({str(tmp_path / "m.zip")!r})
assert model.replay_buffer.buffer_size == 2_000_000
print((resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) // 1024)
"""
    out = run(["-c", script], tmp_path)
    # 2M transitions of Pendulum with 5 masks each would be > 100 MB if the pages were touched
    assert int(out.strip().splitlines()[-1]) < 60


@pytest.mark.skipif(not hook_installed(), reason="sb3_usdc_zoo.pth is installed by a regular (non-editable) pip install")
def test_rl_zoo3_intersection_with_safety_filter_train_eval_enjoy(tmp_path):
    # hyperparams/usdc.yml as shipped (filter via env_wrapper, callback), made tiny from the command line
    logs = tmp_path / "logs"
    tiny = ["learning_starts:20", "batch_size:8", "buffer_size:500", "n_critics:2", "n_quantiles:4", "policy:'MlpPolicy'",
            "policy_kwargs:dict(net_arch=[16])"]  # fmt: skip
    env_id = "sb3_usdc/Intersection-v0"
    conf = str(ROOT / "hyperparams" / "usdc.yml")
    train = ["-m", "rl_zoo3.train", "--algo", "usdc", "--env", env_id, "--conf-file", conf, "-f", str(logs), "-n", "60",
             "--eval-freq", "40", "--eval-episodes", "1", "--seed", "0", "--hyperparams", *tiny]  # fmt: skip
    run(train, tmp_path, timeout=600)
    run_dir = logs / "usdc" / "sb3_usdc-Intersection-v0_1"
    assert (run_dir / "evaluations.npz").exists()  # the evaluation env (same filter wrapper) ran
    out = run(["-m", "rl_zoo3.enjoy", "--algo", "usdc", "--env", env_id, "-f", str(logs), "--exp-id", "1", "-n", "30",
               "--no-render"], tmp_path)  # fmt: skip
    assert "Traceback" not in out


def test_register_with_an_unknown_rl_zoo3_layout_warns_and_changes_nothing(monkeypatch):
    import types

    from sb3_usdc.zoo import register

    algos: dict = {}
    monkeypatch.setitem(sys.modules, "rl_zoo3.utils", types.SimpleNamespace(ALGOS=algos))
    monkeypatch.setitem(
        sys.modules, "rl_zoo3.hyperparams_opt", types.SimpleNamespace(HYPERPARAMS_SAMPLER={}, HYPERPARAMS_CONVERTER={})
    )
    with pytest.warns(RuntimeWarning, match="could not register"):
        register()  # no SAC converter to copy
    assert algos == {}
    monkeypatch.setitem(sys.modules, "rl_zoo3.utils", types.SimpleNamespace())  # no ALGOS
    with pytest.warns(RuntimeWarning, match="AttributeError"):
        register()


def test_import_hook_never_breaks_rl_zoo3(tmp_path):
    """Whatever fails while registering, ``import rl_zoo3`` works (with a RuntimeWarning), in a fresh interpreter."""
    script = (
        "import warnings, sb3_usdc_zoo_hook, sb3_usdc.zoo\n"
        "def broken(): raise ImportError('simulated')\n"
        "sb3_usdc.zoo.register = broken\n"
        "with warnings.catch_warnings(record=True) as caught:\n"
        "    warnings.simplefilter('always')\n"
        "    import rl_zoo3.utils\n"
        "assert 'usdc' not in rl_zoo3.utils.ALGOS\n"
        "assert any('could not register' in str(w.message) for w in caught), caught\n"
    )
    run(["-c", script], cwd=tmp_path)
