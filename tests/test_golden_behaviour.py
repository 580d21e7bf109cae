"""
End-to-end behaviour hashes: the same seeds must give the same observations, rewards, infos, filter outputs and
training losses after a refactoring (issue 21, "behaviour bit-identical").

Each case runs a short episode (or a short ``learn()``) and hashes every number it produces, rounded to 8 decimals so
that a last-bit difference of another CPU's vector kernels does not count in an episode. Every case runs on one torch
thread (a reduction split over two threads differs in the last bits, and the filter's decisions can amplify that).
A training run amplifies the last bits of the kernels too: its digests are kept per torch CPU kernel capability
(``torch.backends.cpu.get_cpu_capability()``, e.g. ``AVX2`` and ``AVX512`` on x86; ``ATEN_CPU_CAPABILITY=avx2``
selects the AVX2 kernels on an AVX512 machine), and a machine with another capability skips them.
A deliberate behaviour change regenerates the tables: ``python -m tests.test_golden_behaviour`` prints them (run it
once more with ``ATEN_CPU_CAPABILITY=avx2`` on an AVX512 machine for the AVX2 training digests).
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest

TIMINGS = {"solve_time", "filter_time"}  # wall-clock fields of info["safety"], not behaviour
STEPS = 60  # control steps per episode case (10 Hz)
MODEL = Path(__file__).resolve().parents[1] / "sb3_usdc" / "data" / "usdc_intersection.zip"

# (driver, task, filter mode) -> digest; regenerate with `python tests/test_golden_behaviour.py`
EPISODE_DIGESTS = {
    ("expert", "left", "off"): "96e8f20949f0aeed",
    ("expert", "straight", "off"): "7d37b6d8ef0cbe14",
    ("expert", "right", "off"): "d4fcabc695a624f4",
    ("model", "left", "off"): "c273484bac7c4a7e",
    ("model", "straight", "off"): "dbaa9dfc55313854",
    ("model", "right", "off"): "74275cd984c06192",
    ("model", "left", "usdc"): "0e0a594c03ea2f23",
    ("model", "straight", "usdc"): "ee455434e67e2d0c",
    ("model", "right", "usdc"): "9c7b1e86b83f6599",
    ("model", "left", "direct"): "3806ebc49701d445",
    ("model", "straight", "direct"): "8db852c0038ec3c3",
    ("model", "right", "direct"): "89dcb8beb4e51c7d",
}
# torch CPU kernel capability -> case -> digest
TRAINING_DIGESTS = {
    "AVX2": {"usdc-attention-filter": "a36904a1a4e99d07", "dsac-mlp": "28e93efb2fe9777f"},
    "AVX512": {"usdc-attention-filter": "b3835ff197c4860d", "dsac-mlp": "28e93efb2fe9777f"},
}
TRAINING_CASES = ("usdc-attention-filter", "dsac-mlp")


class _Digest:
    """sha256 of a stream of numbers (printed with 8 decimals), strings and keys."""

    def __init__(self) -> None:
        self._hash = hashlib.sha256()

    def add(self, value) -> None:
        if isinstance(value, dict):
            for key in sorted(set(value) - TIMINGS):
                self._hash.update(f"<{key}>".encode())
                self.add(value[key])
        elif isinstance(value, (list, tuple)):
            for item in value:
                self.add(item)
        elif isinstance(value, str) or value is None:
            self._hash.update(f"'{value}'".encode())
        else:
            array = np.asarray(value, dtype=np.float64).ravel()
            text = np.array2string(array, precision=8, floatmode="maxprec", separator=",", threshold=10**9)
            self._hash.update(text.encode())

    def hexdigest(self) -> str:
        return self._hash.hexdigest()[:16]


def _model():
    from sb3_usdc.usdc import USDC

    return USDC.load(MODEL, device="cpu")


def _capability() -> str:
    import torch as th

    return th.backends.cpu.get_cpu_capability()


@pytest.fixture(autouse=True)
def one_thread():
    """Every case on one torch thread (module docstring), the caller's setting restored afterwards."""
    import torch as th

    threads = th.get_num_threads()
    th.set_num_threads(1)
    yield
    th.set_num_threads(threads)


def episode_digest(driver: str, task: str, mode: str, model=None) -> str:
    """Digest of ``STEPS`` steps of one test episode (seed 20,000 + task index) of ``driver`` behind ``mode``."""
    from sb3_usdc.envs.drivers import DRIVERS
    from sb3_usdc.evaluate import make_test_env

    env = make_test_env(task, mode, model)
    policy = DRIVERS["expert"](env) if driver == "expert" else model
    digest = _Digest()
    obs, info = env.reset(seed=20_000 + ("left", "straight", "right").index(task))
    digest.add([obs, info])
    for _ in range(STEPS):
        action, _ = policy.predict(obs, deterministic=True)
        obs, reward, terminated, truncated, info = env.step(action)
        digest.add([action, obs, reward, terminated, truncated, info])
        if terminated or truncated:
            break
    env.close()
    return digest.hexdigest()


def training_digest(case: str) -> str:
    """Digest of the logged losses and the final parameters of a short seeded ``learn()``."""
    import gymnasium as gym
    from stable_baselines3.common.logger import Logger

    from sb3_usdc import DSAC, ENV_ID, USDC
    from sb3_usdc.safety import HOCBFSafetyFilter, SafetyFilterCallback

    digest = _Digest()

    class _Recorder(Logger):
        def dump(self, step: int = 0) -> None:
            digest.add({key: value for key, value in self.name_to_value.items() if not key.startswith("time/")})
            super().dump(step)

    kwargs = dict(learning_starts=64, batch_size=32, buffer_size=1_000, seed=3, device="cpu")
    if case == "usdc-attention-filter":
        env = HOCBFSafetyFilter(gym.make(ENV_ID, config={"task": "left"}), mode="usdc")
        model = USDC("AttentionPolicy", env, n_critics=3, n_quantiles=8, **kwargs)
        callback = SafetyFilterCallback()
    else:
        env = gym.make(ENV_ID, config={"task": "straight"})
        model = DSAC("MlpPolicy", env, policy_kwargs=dict(net_arch=[32, 32]), n_quantiles=8, **kwargs)
        callback = None
    model.set_logger(_Recorder(folder=None, output_formats=[]))
    model.learn(160, callback=callback, log_interval=1)
    digest.add([param.detach().numpy() for param in model.policy.parameters()])
    env.close()
    return digest.hexdigest()


@pytest.fixture(scope="module")
def model():
    return _model()


@pytest.mark.parametrize(("driver", "task", "mode"), sorted(EPISODE_DIGESTS))
def test_episode_digest(driver, task, mode, model):
    assert episode_digest(driver, task, mode, model) == EPISODE_DIGESTS[(driver, task, mode)]


@pytest.mark.parametrize("case", TRAINING_CASES)
def test_training_digest(case):
    capability = _capability()
    if capability not in TRAINING_DIGESTS:
        pytest.skip(f"no training digest for torch CPU capability {capability} (regenerate: module docstring)")
    assert training_digest(case) == TRAINING_DIGESTS[capability][case]


if __name__ == "__main__":
    import torch as th

    th.set_num_threads(1)
    loaded = _model()
    print("EPISODE_DIGESTS = {")
    for key in EPISODE_DIGESTS:
        print(f"    {key!r}: {episode_digest(*key, model=loaded)!r},")
    print("}")
    print(f"TRAINING_DIGESTS[{_capability()!r}] = { {case: training_digest(case) for case in TRAINING_CASES}!r}")
