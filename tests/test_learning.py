"""Learning check of issue 2 (slow, excluded from the default run): USDC without the safety filter reaches a mean
evaluation return >= -250 on Pendulum-v1 within 20,000 steps for at least 2 of 3 seeds. Same code, hyper-parameters
and criterion as ``benchmarks/learning_pendulum.py`` (which also trains SAC beside it)."""

import importlib.util
from pathlib import Path

import pytest
import torch as th

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "learning_pendulum.py"


def load_benchmark():
    spec = importlib.util.spec_from_file_location("learning_pendulum", SCRIPT)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.slow
def test_usdc_learns_pendulum(tmp_path):
    benchmark = load_benchmark()
    threads = th.get_num_threads()
    th.set_num_threads(1)  # as benchmarks/learning_pendulum.py
    runs = []
    try:
        for seed in (0, 1, 2):
            runs.append(benchmark.train_and_evaluate("usdc", seed, 20_000, tmp_path))
            n_pass = benchmark.passes(runs)
            if n_pass >= 2 or len(runs) - n_pass >= 2:  # decided: skip the remaining seed
                break
    finally:
        th.set_num_threads(threads)
    assert benchmark.passes(runs) >= 2, benchmark.markdown_tables(runs)
