"""Reliability (issue 23): non-finite observations and uncertainties, bad inputs with clear errors, the main-process
check of vectorised filters, an immutable Scene, and checkpoints behind the filter."""

from __future__ import annotations

import dataclasses
import pickle
import warnings

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3 import SAC
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

from sb3_usdc import DSAC, USDC
from sb3_usdc.common.checkpoint import ResumableCheckpointCallback, load_checkpoint
from sb3_usdc.common.uncertainty import UncertaintyEstimate, all_finite
from sb3_usdc.safety import HOCBFSafetyFilter, SafetyFilter, SafetyFilterCallback, attach_model
from sb3_usdc.safety.callbacks import check_filter_estimators, filters_without_estimator
from sb3_usdc.safety.synthetic import SyntheticSceneEnv
from sb3_usdc.scene import MAX_MAGNITUDE, Scene

THROTTLE = np.array([1.0, 0.0], dtype=np.float32)
TINY = dict(
    learning_starts=8, batch_size=8, buffer_size=200, n_critics=3, n_quantiles=5, policy_kwargs=dict(net_arch=[16]), seed=0
)


def close_env() -> SyntheticSceneEnv:
    """8 m/s, a stopped car 15 m ahead: full throttle is always filtered."""
    return SyntheticSceneEnv(vehicles=((15.0, 0.0, 0.0, 0.0),), dt=0.1, max_steps=30)


def usdc_filtered_env() -> gym.Env:
    return HOCBFSafetyFilter(close_env(), mode="usdc")


class ConstantEstimator:
    """An estimator whose sigma_JU, percentile and CVaR are given (e.g. NaN, as from diverged critics)."""

    def __init__(self, sigma_ju: float, percentile: float, cvar: float = 0.0):
        self.sigma_ju, self.percentile, self.cvar = sigma_ju, percentile, cvar

    def evaluate(self, observation, actions: np.ndarray) -> UncertaintyEstimate:
        one = np.array([self.sigma_ju])
        return UncertaintyEstimate(np.full((1, 3), self.cvar), one, one, one, np.array([self.percentile]))


# --- 1. non-finite observations and uncertainties ------------------------------------------------------------------


def nan_observation_env(mode: str, **kwargs) -> HOCBFSafetyFilter:
    base = close_env()
    faulty = gym.wrappers.TransformObservation(base, lambda obs: obs * np.nan, base.observation_space)
    return HOCBFSafetyFilter(faulty, mode=mode, **kwargs)


@pytest.mark.parametrize("mode", ["usdc", "direct", "off"])
def test_non_finite_observation_raises_in_every_mode(mode):
    # mode usdc with an estimator that would answer: the observation is refused before the critics see it
    env = nan_observation_env(mode, estimator=ConstantEstimator(1.0, 0.5) if mode == "usdc" else None)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="non-finite observation"):
        env.step(THROTTLE)


def test_non_finite_observation_raises_with_a_real_estimator():
    """The issue's case: a USDC model's estimator gave sigma_JU NaN, p 0.5 and the smallest margin, silently."""
    env = nan_observation_env("usdc")
    attach_model(env, USDC("MlpPolicy", close_env(), **TINY))
    env.reset(seed=0)
    with pytest.raises(ValueError, match="non-finite observation"):
        env.step(THROTTLE)


@pytest.mark.parametrize(
    "sigma_ju, percentile, cvar", [(np.nan, 0.5, 0.0), (1.0, np.nan, 0.0), (np.inf, 1.0, 0.0), (1.0, 0.5, np.nan)]
)
def test_non_finite_uncertainty_of_u_rl_raises(sigma_ju, percentile, cvar):
    env = HOCBFSafetyFilter(close_env(), mode="usdc", estimator=ConstantEstimator(sigma_ju, percentile, cvar))
    env.reset(seed=0)
    with pytest.raises(ValueError, match="uncertainty of u_RL is not finite"):
        env.step(THROTTLE)
    # the same estimator with finite values is accepted: the check is on the values, not on the estimator
    finite = HOCBFSafetyFilter(close_env(), mode="usdc", estimator=ConstantEstimator(1.0, 0.5, 0.0))
    finite.reset(seed=0)
    assert np.isfinite(finite.step(THROTTLE)[4]["safety"]["margin"])


def test_all_finite_on_nested_observations():
    assert all_finite({"a": np.zeros(2), "b": (np.ones(1), np.arange(3))})
    assert not all_finite({"a": np.zeros(2), "b": (np.ones(1), np.array([np.inf]))})
    assert all_finite(np.array([True, False])) and not all_finite(np.array([0.0, np.nan], dtype=np.float32))


# --- 2. the back-ends decide alike where u_RL is a stage's optimum ---------------------------------------------------


def issue_scene() -> Scene:
    """The issue's scene: coasting at 8 m/s towards a stopped car ~33 m ahead (paper rows, margin gain 20 at p = 1):
    the hard stage is infeasible, and u_RL = 0 meets the relaxed stage's rows."""
    return Scene(
        ego_state=np.array([0.0, 0.0, 8.0, 0.0]), wheelbase=3.0, ego_circle_offsets=1.5 + np.array([-5 / 3, 0.0, 5 / 3]),
        ego_radius=1.30, obstacle_centers=np.array([[34.83, 0.0], [36.5, 0.0], [38.17, 0.0]]),
        obstacle_radii=np.full(3, 1.30), obstacle_velocities=np.zeros((3, 2)), dt=0.2,
    )  # fmt: skip


class FixedSceneEnv(gym.Env):
    """Serves one scene to the wrapper (its observation a constant); stepping does not move anything."""

    observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(1,), dtype=np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)

    def __init__(self, scene: Scene):
        self._scene = scene

    def scene(self) -> Scene:
        return self._scene

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros(1, dtype=np.float32), {}

    def step(self, action):
        return np.zeros(1, dtype=np.float32), 0.0, False, False, {}


@pytest.mark.parametrize("backend", ["fast", "cvxpy"])
def test_u_rl_that_meets_a_stage_is_returned_exactly_by_both_back_ends(backend):
    """Clarabel returned u_RL only to ~1e-9..1e-5: intervened True, a vote, a safe u_RL labelled rl-unsafe."""
    result = SafetyFilter(constraints="paper", margin_gain=20.0, backend=backend).solve(issue_scene(), np.zeros(2), 1.0)
    assert (result.stage, result.intervened, result.meets_rows) == ("relaxed", False, True)
    assert result.statuses[-1] == "relaxed:u_RL feasible"  # decided without the back-end
    np.testing.assert_array_equal(result.action, np.zeros(2))


def test_executed_label_agrees_between_back_ends_in_usdc_mode():
    reports = []
    for backend in ("fast", "cvxpy"):
        env = HOCBFSafetyFilter(
            FixedSceneEnv(issue_scene()), mode="usdc", estimator=ConstantEstimator(1.0, 1.0), constraints="paper",
            margin_gain=20.0, backend=backend,
        )  # fmt: skip
        env.reset(seed=0)
        reports.append(env.step(issue_scene().to_normalized(np.zeros(2)).astype(np.float32))[4]["safety"])
    for report in reports:
        assert (report["stage"], report["executed"], report["intervened"]) == ("relaxed", "rl", False)
        assert np.isnan(report["vote_share"])  # no vote: u_RL met the rows
        np.testing.assert_array_equal(report["executed_action"], report["rl_action"])
    np.testing.assert_array_equal(reports[0]["executed_action"], reports[1]["executed_action"])


# --- 4. vectorised filters in mode usdc are checked in the main process ----------------------------------------------


@pytest.mark.parametrize("vec_env_class", [DummyVecEnv, SubprocVecEnv])
def test_learn_without_safety_filter_callback_raises_in_the_main_process(vec_env_class):
    venv = vec_env_class([usdc_filtered_env, usdc_filtered_env])
    try:
        assert filters_without_estimator(venv) == 2
        model = USDC("MlpPolicy", venv, **TINY)
        with pytest.raises(RuntimeError, match=r"2 HOCBFSafetyFilter\(mode='usdc'\).*callback=SafetyFilterCallback\(\)"):
            model.learn(16)
        assert model.num_timesteps == 0  # raised before collecting anything (no EOFError from a worker)
        model.learn(16, callback=[SafetyFilterCallback()])  # found inside a list, as rl-zoo3 passes them
        assert model.num_timesteps == 16 and filters_without_estimator(venv) == 0
    finally:
        venv.close()


def test_filter_in_usdc_mode_with_a_model_without_ensemble_critics_raises():
    model = DSAC("MlpPolicy", DummyVecEnv([usdc_filtered_env]), learning_starts=8, n_quantiles=5, seed=0)
    with pytest.raises(RuntimeError, match="train with USDC, or use mode='direct'"):
        model.learn(16, callback=SafetyFilterCallback())
    # other modes need no estimator
    direct = DSAC("MlpPolicy", HOCBFSafetyFilter(close_env(), mode="direct"), learning_starts=8, n_quantiles=5, seed=0)
    direct.learn(16)
    assert direct.num_timesteps == 16


def test_evaluation_envs_are_checked_and_attached_filters_pass():
    from stable_baselines3.common.callbacks import EvalCallback

    model = USDC("MlpPolicy", HOCBFSafetyFilter(close_env(), mode="direct"), **TINY)
    evaluation = EvalCallback(DummyVecEnv([usdc_filtered_env]), eval_freq=1000)
    with pytest.raises(RuntimeError, match="1 HOCBFSafetyFilter"):
        check_filter_estimators(model, model.env, evaluation)
    check_filter_estimators(model, model.env, [evaluation, SafetyFilterCallback()])
    attach_model(evaluation.eval_env, model)
    check_filter_estimators(model, model.env, evaluation)  # the filter has its own estimator now


# --- 5. bad inputs: a ValueError / TypeError naming the argument and what it accepts ---------------------------------


@pytest.mark.parametrize("save_freq", [0, -5, 2.5, True])
def test_checkpoint_callback_save_freq(save_freq, tmp_path):
    with pytest.raises(ValueError, match=r"save_freq must be an integer >= 1"):
        ResumableCheckpointCallback(save_freq, tmp_path)


@pytest.mark.parametrize(
    "kwargs, error, match",
    [
        (dict(n_boundary=2.5), ValueError, "n_obstacles and n_boundary must be integers >= 0"),
        (dict(constraints="paper", n_obstacles=2.5), ValueError, "n_obstacles and n_boundary must be integers >= 0"),
        (dict(n_boundary=-1), ValueError, "n_obstacles and n_boundary must be integers >= 0"),
        (dict(n_linearizations=1.5), ValueError, "n_linearizations must be an integer >= 1"),
        (dict(n_linearizations=0), ValueError, "n_linearizations must be an integer >= 1"),
        (dict(path_rows={"horizon": 3.0}), TypeError, "path_rows must be a PathRows or None, got dict"),
    ],
)
def test_safety_filter_arguments(kwargs, error, match):
    with pytest.raises(error, match=match):
        SafetyFilter(**kwargs)
    with pytest.raises(error, match=match):  # through the wrapper's filter_kwargs too
        HOCBFSafetyFilter(close_env(), mode="direct", **kwargs)


@pytest.mark.parametrize("shape", [(3,), (1,), (2, 2), ()])
def test_action_of_the_wrong_shape(shape):
    env = HOCBFSafetyFilter(close_env(), mode="direct")
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"action of shape \(2,\)"):
        env.step(np.zeros(shape, dtype=np.float32))
    env.step(np.zeros((1, 2), dtype=np.float32))  # two numbers in another layout are one action


@pytest.mark.parametrize("mode", ["usdc", "direct", "off"])
def test_step_before_reset(mode):
    env = HOCBFSafetyFilter(close_env(), mode=mode, estimator=ConstantEstimator(1.0, 0.5))
    with pytest.raises(RuntimeError, match=r"stepped before reset\(\)"):
        env.step(THROTTLE)


@pytest.mark.parametrize("big", [1e308, 2 * MAX_MAGNITUDE, -2 * MAX_MAGNITUDE])
def test_scene_entries_beyond_max_magnitude(big):
    valid = SyntheticSceneEnv(vehicles=((15.0, 0.0, 0.0, 0.0),)).scene()
    with pytest.raises(ValueError, match=r"Scene.ego_state must be finite, every entry within"):
        dataclasses.replace(valid, ego_state=np.array([big, big, 0.0, 0.0]))
    with pytest.raises(ValueError, match=r"Scene.wheelbase, ego_radius and dt must be finite and positive"):
        dataclasses.replace(valid, wheelbase=abs(big))
    with pytest.raises(ValueError, match=r"path_box_entry must be None or within"):
        dataclasses.replace(valid, path_box_entry=big)
    dataclasses.replace(valid, ego_state=np.array([MAX_MAGNITUDE, -MAX_MAGNITUDE, 0.0, 0.0]))  # the bound itself is valid


@pytest.fixture(scope="module")
def pendulum_usdc() -> USDC:
    return USDC("MlpPolicy", "Pendulum-v1", **TINY)


@pytest.mark.parametrize(
    "n_observations, actions, match",
    [
        (2, np.zeros((3, 1)), r"3 actions need a batch of 3 observations, got \[2\]"),
        (2, np.zeros((2, 2)), r"actions must have shape \(1,\) or \(K, \*\(1,\)\)"),
        (1, np.zeros(3), r"actions must have shape \(1,\) or \(K, \*\(1,\)\)"),
        (2, np.array([[0.0], [np.nan]]), r"actions must be finite"),
        (1, np.array([np.inf]), r"actions must be finite"),
    ],
)
def test_predict_uncertainty_bad_actions(pendulum_usdc, n_observations, actions, match):
    observations = np.zeros((n_observations, 3), dtype=np.float32)
    with pytest.raises(ValueError, match=match):
        pendulum_usdc.predict_uncertainty(observations, actions)


def test_predict_uncertainty_non_finite_observation_and_good_inputs(pendulum_usdc):
    with pytest.raises(ValueError, match="needs a finite observation"):
        pendulum_usdc.predict_uncertainty(np.array([0.0, np.nan, 1.0], dtype=np.float32))
    with pytest.raises(ValueError, match="observations must be finite"):  # the estimator itself checks too
        pendulum_usdc.uncertainty_estimator().evaluate_batch(np.full((1, 3), np.inf, np.float32), np.zeros((1, 1)))
    one = pendulum_usdc.predict_uncertainty(np.zeros(3, dtype=np.float32), np.zeros(1))
    batch = pendulum_usdc.predict_uncertainty(np.zeros((2, 3), dtype=np.float32), np.zeros((2, 1)))
    assert one.sigma_ju.shape == (1,) and batch.sigma_ju.shape == (2,) and np.all(np.isfinite(batch.sigma_ju))


@pytest.mark.parametrize("saver", [SAC, DSAC])
def test_load_replay_buffer_without_bootstrap_masks(saver, tmp_path):
    source = saver("MlpPolicy", "Pendulum-v1", learning_starts=8, buffer_size=200, seed=0)
    source.learn(10)
    source.save_replay_buffer(tmp_path / "buffer.pkl")
    model = USDC("MlpPolicy", "Pendulum-v1", **TINY)
    own = model.replay_buffer
    with pytest.raises(ValueError, match=r"needs a replay buffer with bootstrap masks .* got a ReplayBuffer"):
        model.load_replay_buffer(tmp_path / "buffer.pkl")
    assert model.replay_buffer is own  # kept: the model still trains
    model.learn(16)
    # a model that does not bootstrap takes it
    dsac = DSAC("MlpPolicy", "Pendulum-v1", learning_starts=8, buffer_size=200, seed=0)
    dsac.load_replay_buffer(tmp_path / "buffer.pkl")
    assert dsac.replay_buffer.size() == 10


@pytest.mark.parametrize("prior_scale", [np.inf, -1.0, np.nan])
def test_prior_scale(prior_scale):
    with pytest.raises(ValueError, match=r"prior_scale must be in \[0.0, inf\)"):
        USDC("MlpPolicy", "Pendulum-v1", prior_scale=prior_scale)


# --- 6. the Scene record is immutable --------------------------------------------------------------------------------


def test_scene_arrays_are_read_only_copies():
    centers = np.array([[15.0, 0.0], [16.5, 0.0]])
    scene = Scene(
        ego_state=np.array([0.0, 0.0, 8.0, 0.0]), wheelbase=2.5, ego_circle_offsets=np.array([-0.3, 1.25, 2.8]),
        ego_radius=1.1, obstacle_centers=centers, obstacle_radii=np.full(2, 1.1), obstacle_velocities=np.zeros((2, 2)),
        prediction_times=np.array([0.0, 0.5]), obstacle_predictions=np.stack([centers, centers]),
    )  # fmt: skip
    arrays = {f.name: getattr(scene, f.name) for f in dataclasses.fields(scene)}
    arrays = {name: value for name, value in arrays.items() if isinstance(value, np.ndarray)}
    assert len(arrays) == 12  # every array field, including the defaults
    for name, value in arrays.items():
        assert not value.flags.writeable, name
        with pytest.raises(ValueError, match="read-only"):
            value[...] = np.nan
    centers[0, 0] = np.nan  # the caller's array is not the scene's
    assert np.isfinite(scene.obstacle_centers).all()
    with pytest.raises(dataclasses.FrozenInstanceError):
        scene.dt = 0.5  # type: ignore[misc]
    result = SafetyFilter().solve(scene, np.array([3.0, 0.0]))
    assert result.stage in ("hard", "relaxed", "soft", "emergency") and np.isfinite(result.action).all()


def test_scene_freezes_every_array_field_whatever_its_name():
    """A field added later (an int array, say) is made read-only without being listed anywhere."""

    @dataclasses.dataclass(frozen=True)
    class ExtendedScene(Scene):
        owners: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, dtype=np.int64))

    owners = np.array([0, 1, 1])
    scene = ExtendedScene(**{**SyntheticSceneEnv().scene().__dict__, "owners": owners})
    assert not scene.owners.flags.writeable and scene.owners.dtype == np.int64
    owners[0] = 7
    assert scene.owners[0] == 0


# --- 7. filter-wrapped environments pickle, and a checkpoint resumes exactly behind the filter -----------------------


@pytest.mark.parametrize("backend", ["fast", "cvxpy"])
def test_checkpoint_behind_the_filter_resumes_exactly(backend, tmp_path):
    def make() -> USDC:
        env = HOCBFSafetyFilter(SyntheticSceneEnv(vehicles=((15.0, 0.0, 0.0, 0.0),), dt=0.1, max_steps=20), backend=backend)
        return USDC("MlpPolicy", env, **TINY)

    total = 60
    uninterrupted = make()
    with warnings.catch_warnings(record=True) as caught:  # nothing about an environment that cannot be pickled
        warnings.simplefilter("always")
        uninterrupted.learn(total, callback=[SafetyFilterCallback(), ResumableCheckpointCallback(30, tmp_path)])
    assert not [w for w in caught if "cannot be pickled" in str(w.message)]
    resumed = load_checkpoint(USDC, tmp_path / "checkpoint_30_steps")  # the stored, pickled env behind the filter
    assert resumed.get_env().env_is_wrapped(HOCBFSafetyFilter) == [True]
    resumed.learn(total - resumed.num_timesteps, reset_num_timesteps=False, callback=SafetyFilterCallback())
    for name, value in uninterrupted.policy.state_dict().items():
        assert np.array_equal(value.numpy(), resumed.policy.state_dict()[name].numpy()), name
    first, second = uninterrupted.replay_buffer, resumed.replay_buffer
    for field in ("observations", "actions", "masks"):
        np.testing.assert_array_equal(getattr(first, field)[:total], getattr(second, field)[:total], err_msg=field)
    np.testing.assert_array_equal(uninterrupted.uncertainty_tracker.ju.filled, resumed.uncertainty_tracker.ju.filled)


def test_pickled_filter_drops_its_estimator_and_learn_asks_for_it_again(tmp_path):
    model = USDC("MlpPolicy", usdc_filtered_env(), **TINY)
    model.learn(16, callback=SafetyFilterCallback())
    live = model.get_env().envs[0].env
    assert not filters_without_estimator(model.get_env()) and live.estimator.policy is model.policy
    clone = pickle.loads(pickle.dumps(live))
    assert clone.estimator is None and clone.needs_estimator() and live.estimator is not None
    model.save(tmp_path / "model.zip")
    loaded = USDC.load(tmp_path / "model.zip", env=clone)
    with pytest.raises(RuntimeError, match="callback=SafetyFilterCallback"):  # not the frozen copy of the old critics
        loaded.learn(16, reset_num_timesteps=False)
