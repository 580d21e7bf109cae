"""The sigma_EU screen's data (benchmarks/screen_data.py) and its scoring (benchmarks/sigma_screen.py), on tiny data."""

from pathlib import Path

import numpy as np
import pytest

from benchmarks import screen_data
from benchmarks.ood_suite import CONTROL_SEED, ID_SEED, SHIFTS, make_env
from benchmarks.screen_data import SCREEN_SHIFTS, TRAIN_SEED, learner_episodes, transition_arrays, twin_share
from benchmarks.sigma_screen import SETTINGS, critic_inputs, episode_interval, fit_and_score, standardisation
from sb3_usdc.envs import TASKS, register_envs
from sb3_usdc.envs.layout import ObservationLayout


def test_transition_arrays_returns_to_go_and_indices():
    # (obs, next_obs, action, reward, done, info): an episode of 3 steps, then one of 2
    rewards, dones = [1.0, 2.0, 3.0, 4.0, 5.0], [False, False, True, False, True]
    transitions = [(np.full(2, k), None, np.zeros(2), r, d, {}) for k, (r, d) in enumerate(zip(rewards, dones, strict=True))]
    part = transition_arrays(transitions, first_episode=4)
    g = screen_data.GAMMA
    np.testing.assert_allclose(part["returns"], [1 + g * (2 + g * 3), 2 + g * 3, 3, 4 + g * 5, 5], rtol=1e-6)
    np.testing.assert_array_equal(part["episode"], [4, 4, 4, 5, 5])
    np.testing.assert_array_equal(part["step"], [0, 1, 2, 0, 1])
    np.testing.assert_array_equal(part["obs"][:, 0], np.arange(5))


class Brake:
    """A stand-in learner: full brake, straight wheels (episodes end by the time limit)."""

    def predict(self, observation, deterministic=True):
        return np.array([-1.0, 0.0], dtype=np.float32), None


def test_learner_episodes_follow_the_ood_suites_seeds_and_tasks():
    register_envs()
    part = learner_episodes(Brake(), {}, 0.0, 1, ID_SEED)
    assert sorted(set(part["episode"])) == [0, 1, 2]
    for k, task in enumerate(TASKS):  # episode k is task k's episode 0, started from the suite's seed
        first = part["obs"][(part["episode"] == k) & (part["step"] == 0)][0]
        np.testing.assert_array_equal(first, make_env(task, {}, 0.0).reset(seed=ID_SEED)[0])
    again = learner_episodes(Brake(), {}, 0.0, 1, ID_SEED)
    assert twin_share(part, again) == 1.0  # deterministic: the same seeds give the same observations
    noisy = learner_episodes(Brake(), {}, 0.1, 1, ID_SEED)
    assert twin_share(part, noisy) == 0.0


def test_screen_data_collects_every_part_once_and_caches(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    calls = []

    def fake(model, config, noise, episodes, seed):
        calls.append((config, noise, episodes, seed))
        n = 4 * episodes
        return {
            "obs": np.full((n, 3), len(calls), dtype=np.float32),
            "actions": np.zeros((n, 2), dtype=np.float32),
            "returns": np.ones(n, dtype=np.float32),
            "episode": np.repeat(np.arange(episodes), 4).astype(np.int32),
            "step": np.tile(np.arange(4), episodes).astype(np.int32),
        }

    monkeypatch.setattr(screen_data, "learner_episodes", fake)
    monkeypatch.setattr("sb3_usdc.evaluate.load_model", lambda path, algo: None)
    path = tmp_path / "learner.npz"
    data = screen_data.screen_data(path, "learner", 5, 2, 3)
    assert set(data) == {"train", "test", "id-control", *SCREEN_SHIFTS}
    assert calls[:3] == [({}, 0.0, 5, TRAIN_SEED), ({}, 0.0, 2, ID_SEED), ({}, 0.0, 2, CONTROL_SEED)]
    assert calls[3:] == [(*SHIFTS[name][-1][1:], 3, ID_SEED) for name in SCREEN_SHIFTS]  # the largest sizes
    cached = screen_data.screen_data(path, "learner", 1, 1, 1)  # read back, nothing collected
    assert len(calls) == 3 + len(SCREEN_SHIFTS)
    for name, part in data.items():
        for key, value in part.items():
            np.testing.assert_array_equal(cached[name][key], value)
    with pytest.raises(ValueError, match="states"):
        screen_data.screen_data(tmp_path / "other.npz", "teacher", 1, 1, 1)


@pytest.fixture(scope="module")
def tiny_data() -> dict:
    """Every part of the screen from two short episodes of real observations (random actions and returns)."""
    register_envs()
    rng = np.random.default_rng(0)
    data = {}
    for k, name in enumerate(("train", "test", "id-control", *SCREEN_SHIFTS)):
        env, obs = make_env("left", {}, 0.0), []
        for episode in range(2):
            o, _ = env.reset(seed=100 * k + episode)
            for _ in range(6):
                obs.append(o)
                o, *_ = env.step(rng.uniform(-1, 1, 2))
        n = len(obs)
        data[name] = {
            "obs": np.array(obs, dtype=np.float32) + (0.1 * k if name == "obs-noise" else 0.0),
            "actions": rng.uniform(-1, 1, (n, 2)).astype(np.float32),
            "returns": rng.normal(0, 10, n).astype(np.float32),
            "episode": np.repeat(np.arange(2), 6),
            "step": np.tile(np.arange(6), 2),
        }
    return data


@pytest.mark.parametrize(
    "setting",
    ["default", "prior-normalised", "attention-normalised", "mlp-normalised", "mlp-normalised-episode-bootstrap-0.5"],
)
def test_fit_and_score_scores_every_shift_the_control_and_the_episodes(tiny_data, setting):
    result = fit_and_score(SETTINGS[setting], tiny_data, steps=3, seed=0)
    for name in ("id-control", *SCREEN_SHIFTS):
        for key in ("eu_cvar", "eu_mean", "au", "eu_cvar_episode"):
            assert 0.0 <= result[name][key] <= 1.0
    assert 0.0 <= result["test-vs-train"]["eu_cvar"] <= 1.0
    assert result["mean_eu_cvar"] == pytest.approx(np.mean([result[s]["eu_cvar"] for s in SCREEN_SHIFTS]))
    low, high = result["id-control"]["eu_cvar_interval"]
    assert 0.0 <= low <= high <= 1.0


def test_episode_interval_resamples_whole_episodes():
    part = {"episode": np.repeat(np.arange(4), 5)}
    assert episode_interval(part, np.zeros(20), part, np.ones(20)) == [1.0, 1.0]  # every resample fully separated
    # one episode of the shift far above ID, the others equal: the interval spans the resamples with and without it
    low, high = episode_interval(part, np.zeros(20), part, np.repeat([0.0, 0.0, 0.0, 1.0], 5))
    assert low < 0.6 < high


def test_fit_and_score_rejects_settings_it_cannot_build(tiny_data):
    with pytest.raises(ValueError, match="normalise must be"):
        fit_and_score({"normalise": "batch"}, tiny_data, steps=1, seed=0)
    with pytest.raises(ValueError, match="prior networks"):
        fit_and_score({"normalise": "prior", "prior_scale": 0.0}, tiny_data, steps=1, seed=0)


def test_attention_standardisation_keeps_presence_flags_and_absent_slots(tiny_data):
    obs = tiny_data["train"]["obs"]
    stats = standardisation(obs, "attention")
    out = critic_inputs(obs, "attention", stats)
    layout = ObservationLayout.from_size(obs.shape[1])
    vehicles, raw = layout.split(out)["vehicles"], layout.split(obs)["vehicles"]
    np.testing.assert_array_equal(vehicles[..., 0], raw[..., 0])  # the presence flags reach the attention as they are
    assert np.all(vehicles[raw[..., 0] <= 0.5] == 0.0)  # absent slots stay all zeros
    np.testing.assert_array_equal(layout.split(out)["task"], layout.split(obs)["task"])
    assert critic_inputs(obs, None, stats) is obs
