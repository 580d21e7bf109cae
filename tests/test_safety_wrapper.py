"""HOCBFSafetyFilter: configuration, modes, the critic vote (E31), pickling, and the callback under VecEnvs."""

import pickle
import warnings

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

from sb3_usdc.common.uncertainty import UncertaintyEstimate
from sb3_usdc.safety import HOCBFSafetyFilter, SafetyFilterCallback, attach_model, critic_vote, find_safety_filter
from sb3_usdc.safety.filter import uncertainty_margin
from sb3_usdc.safety.synthetic import SyntheticSceneEnv
from sb3_usdc.safety.wrapper import EXECUTED
from sb3_usdc.usdc import USDC

FULL_THROTTLE = np.array([1.0, 0.0], dtype=np.float32)
REPORT_KEYS = {
    "mode", "stage", "executed", "executed_action", "rl_action", "cbf_action", "intervened", "max_violation",
    "ttcbf_residual", "linearizations", "min_h", "n_rows", "solve_time", "filter_time", "margin", "sigma_ju", "p",
    "vote_share",
}  # fmt: skip


def close_env() -> SyntheticSceneEnv:
    """8 m/s, a stopped car 15 m ahead: full throttle is always filtered."""
    return SyntheticSceneEnv(vehicles=((15.0, 0.0, 0.0, 0.0),), dt=0.1, max_steps=30)


def hard_env() -> SyntheticSceneEnv:
    """8 m/s, a stopped car 20 m ahead: full throttle is filtered by the hard QP (no infeasibility)."""
    return SyntheticSceneEnv(vehicles=((20.0, 0.0, 0.0, 0.0),), dt=0.1, max_steps=30)


def open_env() -> SyntheticSceneEnv:
    """Nothing within reach: the filter never intervenes."""
    return SyntheticSceneEnv(vehicles=((200.0, 50.0, 0.0, 0.0),), dt=0.1, max_steps=30)


class FakeEstimator:
    """Hand-made critic outputs: one CVaR vector for u_RL, another for any other action."""

    def __init__(self, u_rl: np.ndarray, cvar_rl, cvar_cbf, sigma_ju: float = 0.0, percentile: float = 0.5):
        self.u_rl = u_rl
        self.cvar_rl, self.cvar_cbf = np.asarray(cvar_rl, float), np.asarray(cvar_cbf, float)
        self.sigma_ju, self.percentile = sigma_ju, percentile
        self.calls: list[np.ndarray] = []

    def evaluate(self, observation, actions: np.ndarray) -> UncertaintyEstimate:
        self.calls.append(np.array(actions))
        cvar = self.cvar_rl if np.allclose(actions[0], self.u_rl) else self.cvar_cbf
        one = np.array([self.sigma_ju])
        return UncertaintyEstimate(cvar[None], one, one, one, np.array([self.percentile]))


def test_critic_vote_on_hand_made_outputs():
    rl, cbf = np.array([1.0, 2.0, 3.0, 4.0]), np.array([2.0, 2.0, 2.0, 2.0])
    assert critic_vote(rl, cbf, 0.5) == (0.75, True)  # ties count for u_RL (>=)
    assert critic_vote(rl, cbf, 0.75) == (0.75, False)  # strictly above p
    assert critic_vote(cbf - 1.0, cbf, 0.0) == (0.0, False)
    assert critic_vote(cbf + 1.0, cbf, 0.99) == (1.0, True)


def test_margin_forms():
    base = uncertainty_margin(50.0, 0.1, 0.0)
    assert base == pytest.approx(50.0 * 0.1**3)
    assert uncertainty_margin(50.0, 0.1, 2.0, "multiplicative", 0.5) == pytest.approx(base * 2.0)
    assert uncertainty_margin(50.0, 0.1, 2.0, "additive", 0.5) == pytest.approx(base + 1.0)
    assert uncertainty_margin(50.0, 0.1, -3.0) == base
    sigmas = np.linspace(0.0, 10.0, 11)
    assert np.all(np.diff([uncertainty_margin(50.0, 0.1, s) for s in sigmas]) > 0)


@pytest.mark.parametrize(
    "make_env, kwargs, match",
    [
        (close_env, dict(mode="safe"), "mode"),
        (close_env, dict(mode="direct", backend="gurobi"), "back-end"),
        (close_env, dict(mode="direct", gamma=-1.0), "gamma"),
        (close_env, dict(mode="direct", n_boundary=-2), "n_obstacles and n_boundary"),
        (close_env, dict(mode="direct", decay=2.0), "decay"),
        (close_env, dict(mode="direct", margin_gain=-1.0), "margin_gain"),
    ],
)
def test_bad_configuration_raises_at_construction(make_env, kwargs, match):
    with pytest.raises(ValueError, match=match):
        HOCBFSafetyFilter(make_env(), **kwargs)


def test_bad_environments_raise_at_construction():
    class Plain(gym.Env):
        observation_space = gym.spaces.Box(-1, 1, (1,))

        def __init__(self, action_space):
            self.action_space = action_space

    with pytest.raises(ValueError, match="Box action space"):
        HOCBFSafetyFilter(Plain(gym.spaces.Discrete(3)))
    with pytest.raises(ValueError, match="Box action space"):
        HOCBFSafetyFilter(Plain(gym.spaces.Box(-1, 1, (3,))))
    with pytest.raises(ValueError, match="scene"):
        HOCBFSafetyFilter(Plain(gym.spaces.Box(-1, 1, (2,))))
    env = close_env()
    env.action_space = gym.spaces.Box(-2, 2, (2,))
    with pytest.raises(ValueError, match="normalised"):
        HOCBFSafetyFilter(env)


def test_mode_off_passes_the_action_through():
    env = HOCBFSafetyFilter(close_env(), mode="off")
    env.reset()
    _, _, _, _, info = env.step(FULL_THROTTLE)
    report = info["safety"]
    assert set(report) == REPORT_KEYS
    assert report["stage"] == "off" and report["executed"] == "rl"
    np.testing.assert_array_equal(report["executed_action"], FULL_THROTTLE)


def test_mode_direct_always_filters_with_the_plain_margin():
    env = HOCBFSafetyFilter(close_env(), mode="direct")
    env.reset()
    _, _, _, _, info = env.step(FULL_THROTTLE)
    report = info["safety"]
    assert set(report) == REPORT_KEYS
    assert report["intervened"] and report["stage"] in ("hard", "soft")
    assert report["executed"] == {"hard": "cbf", "soft": "cbf-unsafe"}[report["stage"]]
    assert report["executed_action"][0] < 1.0 and report["executed_action"].dtype == np.float32
    np.testing.assert_array_equal(report["executed_action"], report["cbf_action"])
    assert report["margin"] == pytest.approx(50.0 * 0.1**3) and np.isnan(report["vote_share"])
    assert report["solve_time"] > 0 and report["filter_time"] >= report["solve_time"]
    # no intervention needed: u_RL itself, bit for bit
    env = HOCBFSafetyFilter(open_env(), mode="direct")
    env.reset()
    _, _, _, _, info = env.step(FULL_THROTTLE)
    assert info["safety"]["stage"] == "none" and info["safety"]["executed"] == "rl"
    np.testing.assert_array_equal(info["safety"]["executed_action"], FULL_THROTTLE)


@pytest.mark.parametrize("constraints", ["paper", "path"])
@pytest.mark.parametrize(
    "cvar_rl, percentile, executed", [([3, 3, 1], 0.5, "rl-unsafe"), ([3, 1, 1], 0.5, "cbf"), ([3, 3, 3], 1.0, "cbf")]
)
def test_mode_usdc_votes_between_rl_and_cbf(cvar_rl, percentile, executed, constraints):
    # the vote (E31) and the margin (E29-E30) work unchanged on the path rows (a stopped car 16 m ahead: hard QP)
    estimator = FakeEstimator(FULL_THROTTLE, cvar_rl, [2, 2, 2], sigma_ju=4.0, percentile=percentile)
    scene_env = hard_env() if constraints == "paper" else SyntheticSceneEnv(vehicles=((16.0, 0.0, 0.0, 0.0),), dt=0.1)
    env = HOCBFSafetyFilter(scene_env, mode="usdc", estimator=estimator, constraints=constraints)
    env.reset()
    _, _, _, _, info = env.step(FULL_THROTTLE)
    report = info["safety"]
    assert report["executed"] == executed and report["intervened"] and report["stage"] == "hard"
    assert report["vote_share"] == pytest.approx(np.mean(np.array(cvar_rl) >= 2))
    assert report["p"] == percentile and report["sigma_ju"] == 4.0
    assert report["margin"] == pytest.approx(uncertainty_margin(50.0, 0.1, percentile))  # W of p (the default)
    # the vote's u_RL broke the hard rows (that is why the filter intervened): "rl-unsafe"
    expected = FULL_THROTTLE if executed == "rl-unsafe" else report["cbf_action"]
    np.testing.assert_array_equal(report["executed_action"], expected)
    assert len(estimator.calls) == 2
    np.testing.assert_allclose(estimator.calls[1][0], report["cbf_action"])


@pytest.mark.parametrize(
    "signal, sigma_ju, percentile, expected", [("percentile", 25.0, 0.3, 0.3), ("sigma_ju", 25.0, 0.3, 25.0)]
)
def test_margin_grows_with_the_percentile_or_with_sigma_ju(signal, sigma_ju, percentile, expected):
    estimator = FakeEstimator(FULL_THROTTLE, [3, 3, 3], [2, 2, 2], sigma_ju=sigma_ju, percentile=percentile)
    env = HOCBFSafetyFilter(hard_env(), mode="usdc", estimator=estimator, margin_signal=signal, constraints="paper")
    env.reset()
    report = env.step(FULL_THROTTLE)[4]["safety"]
    assert report["margin"] == pytest.approx(uncertainty_margin(50.0, 0.1, expected))
    assert report["sigma_ju"] == sigma_ju and report["p"] == percentile
    direct = HOCBFSafetyFilter(hard_env(), mode="direct", margin_signal=signal, constraints="paper")
    direct.reset()
    assert direct.step(FULL_THROTTLE)[4]["safety"]["margin"] == pytest.approx(uncertainty_margin(50.0, 0.1, 0.0))
    with pytest.raises(ValueError, match="margin_signal"):
        HOCBFSafetyFilter(hard_env(), margin_signal="variance")


def test_mode_usdc_without_intervention_skips_the_vote():
    estimator = FakeEstimator(FULL_THROTTLE, [0, 0], [5, 5])
    env = HOCBFSafetyFilter(open_env(), mode="usdc", estimator=estimator)
    env.reset()
    _, _, _, _, info = env.step(FULL_THROTTLE)
    assert info["safety"]["executed"] == "rl" and np.isnan(info["safety"]["vote_share"])
    assert len(estimator.calls) == 1


def test_mode_usdc_without_the_vote_executes_u_cbf_with_the_uncertainty_margin():
    # every critic prefers u_RL (the vote would execute it), but vote=False keeps the filtered action
    estimator = FakeEstimator(FULL_THROTTLE, [3, 3, 3], [2, 2, 2], sigma_ju=4.0, percentile=0.3)
    env = HOCBFSafetyFilter(hard_env(), mode="usdc", estimator=estimator, vote=False, constraints="paper")
    env.reset()
    report = env.step(FULL_THROTTLE)[4]["safety"]
    assert report["executed"] == "cbf" and report["intervened"] and np.isnan(report["vote_share"])
    np.testing.assert_array_equal(report["executed_action"], report["cbf_action"])
    assert report["margin"] == pytest.approx(uncertainty_margin(50.0, 0.1, 0.3))  # the margin still grows with p
    assert len(estimator.calls) == 1
    with pytest.raises(ValueError, match="vote"):
        HOCBFSafetyFilter(hard_env(), mode="usdc", vote="no")


def test_mode_usdc_without_estimator_raises():
    env = HOCBFSafetyFilter(close_env(), mode="usdc")
    env.reset()
    with pytest.raises(RuntimeError, match="attach_model"):
        env.step(FULL_THROTTLE)


def test_wrapper_pickles_before_and_after_use_without_a_cvxpy_problem():
    env = HOCBFSafetyFilter(close_env(), mode="direct", backend="cvxpy")
    pickle.loads(pickle.dumps(env))
    env.reset()
    env.step(FULL_THROTTLE)
    assert env.safety_filter.backend._problems is not None
    clone = pickle.loads(pickle.dumps(env))
    assert clone.safety_filter.backend._problems is None
    clone.reset()
    _, _, _, _, info = clone.step(FULL_THROTTLE)
    assert info["safety"]["intervened"]


def test_find_safety_filter_through_other_wrappers():
    inner = HOCBFSafetyFilter(close_env(), mode="direct")
    outer = gym.wrappers.TimeLimit(gym.wrappers.RecordEpisodeStatistics(inner), 10)
    assert find_safety_filter(outer) is inner
    assert find_safety_filter(close_env()) is None


def make_filtered_env() -> gym.Env:
    return gym.wrappers.RecordEpisodeStatistics(HOCBFSafetyFilter(close_env(), mode="usdc"))


def small_usdc(env) -> USDC:
    return USDC(
        "MlpPolicy", env, learning_starts=8, batch_size=8, buffer_size=200, n_critics=3, n_quantiles=5,
        policy_kwargs=dict(net_arch=[16, 16]), seed=0,
    )  # fmt: skip


def test_callback_shares_the_live_estimator_with_dummy_vec_env():
    venv = DummyVecEnv([make_filtered_env, make_filtered_env])
    model = small_usdc(venv)
    callback = SafetyFilterCallback(update_freq=5)
    model.learn(total_timesteps=24, callback=callback)
    assert callback.n_filters == 2 and callback.n_refreshes == 0
    for env in venv.envs:
        estimator = find_safety_filter(env).estimator
        assert estimator.policy is model.policy and estimator.tracker is model.uncertainty_tracker
    # after learn(): the wrappers report the executed (filtered or voted) action for the replay buffer
    venv.reset()
    _, _, _, infos = venv.step(np.stack([FULL_THROTTLE, FULL_THROTTLE]))
    assert all(np.isfinite(info["safety"]["sigma_ju"]) and info["safety"]["executed"] in EXECUTED for info in infos)


def test_callback_sends_copies_to_subproc_vec_env_and_attach_model():
    venv = SubprocVecEnv([make_filtered_env, make_filtered_env])
    try:
        model = small_usdc(venv)
        callback = SafetyFilterCallback(update_freq=5)
        model.learn(total_timesteps=24, callback=callback)  # raises in the workers if they had no estimator
        assert callback.n_filters == 2 and callback.n_refreshes >= 2
        estimators = venv.get_attr("estimator")
        assert all(e is not None and e.policy is not model.policy for e in estimators)
        venv.env_method("set_safety_estimator", None)
        assert attach_model(venv, model) == 2
        venv.reset()
        _, _, _, infos = venv.step(np.stack([FULL_THROTTLE, FULL_THROTTLE]))
        assert all(np.isfinite(info["safety"]["sigma_ju"]) for info in infos)
    finally:
        venv.close()


def test_attach_model_on_a_single_env_and_errors():
    env = make_filtered_env()
    model = small_usdc(DummyVecEnv([make_filtered_env]))
    assert attach_model(env, model) == 1
    env.reset()
    _, _, _, _, info = env.step(FULL_THROTTLE)
    assert np.isfinite(info["safety"]["sigma_ju"])
    with pytest.raises(ValueError, match="not wrapped"):
        attach_model(close_env(), model)
    with pytest.raises(ValueError, match="no environment"):
        attach_model(DummyVecEnv([close_env]), model)
    with pytest.raises(ValueError, match="update_freq"):
        SafetyFilterCallback(update_freq=-1)


def test_filter_on_the_intersection_environment():
    from sb3_usdc.envs import ENV_ID, register_envs

    register_envs()
    env = HOCBFSafetyFilter(gym.make(ENV_ID), mode="direct")
    env.reset(seed=0)
    env.action_space.seed(0)
    stages = set()
    for _ in range(30):
        _, _, terminated, truncated, info = env.step(env.action_space.sample())
        report = info["safety"]
        stages.add(report["stage"])
        assert np.all(np.abs(report["executed_action"]) <= 1.0) and report["n_rows"] > 0
        assert report["stage"] != "emergency"
        if terminated or truncated:
            env.reset()
    assert stages & {"hard", "soft"}  # the filter had work to do


def tiny_usdc(env) -> USDC:
    return USDC(
        "MlpPolicy", env, n_critics=2, n_quantiles=4, learning_starts=5, batch_size=8, buffer_size=100,
        policy_kwargs=dict(net_arch=[8]),
    )  # fmt: skip


def test_callback_attaches_the_evaluation_envs_of_eval_callbacks():
    """rl-zoo3's train passes an EvalCallback beside SafetyFilterCallback: its filters get the estimator explicitly."""
    from stable_baselines3.common.callbacks import EvalCallback

    from sb3_usdc.safety.wrapper import _PROCESS_DEFAULT

    eval_env = DummyVecEnv([lambda: Monitor(HOCBFSafetyFilter(SyntheticSceneEnv(max_steps=5), mode="usdc"))])
    model = tiny_usdc(HOCBFSafetyFilter(SyntheticSceneEnv(), mode="usdc"))
    callback = SafetyFilterCallback()
    evaluation = EvalCallback(eval_env, eval_freq=6, n_eval_episodes=1)  # raises in the eval env without an estimator
    model.learn(12, callback=[callback, evaluation])
    assert callback.n_filters == 1 and callback.n_evaluation_filters == 1 and evaluation.n_calls == 12
    assert find_safety_filter(eval_env.envs[0]).estimator.policy is model.policy
    assert _PROCESS_DEFAULT["estimator"] is None  # not set without process_default=True


def test_process_default_is_opt_in_and_warns_once():
    from sb3_usdc.safety.wrapper import _PROCESS_DEFAULT

    class CheckEvalFilter(SafetyFilterCallback):
        def _on_step(self) -> bool:
            # an env the callback never saw, in no EvalCallback: it uses the process default, with one warning
            eval_env = HOCBFSafetyFilter(SyntheticSceneEnv(), mode="usdc")
            eval_env.reset(seed=0)
            with warnings.catch_warnings(record=True) as record:
                warnings.simplefilter("always")
                eval_env.step(np.zeros(2, dtype=np.float32))
                eval_env.step(np.zeros(2, dtype=np.float32))
            self.warnings = [str(w.message) for w in record]
            return super()._on_step()

    model = tiny_usdc(HOCBFSafetyFilter(SyntheticSceneEnv(), mode="usdc"))
    callback = CheckEvalFilter(process_default=True)
    model.learn(2, callback=callback)
    assert len(callback.warnings) == 1 and "process default" in callback.warnings[0]
    assert _PROCESS_DEFAULT["estimator"] is None
    # without the opt-in, such a filter has no estimator
    callback = CheckEvalFilter()
    with pytest.raises(RuntimeError, match="attach_model"):
        model.learn(2, callback=callback)


def test_direct_mode_drives_straight_through_the_empty_intersection():
    """
    Regression (the env developer's report): at 14 m/s in the box, the kerb arc ahead makes the TTCBF infeasible;
    the soft stage used to answer with full lock (``cbf_action ~ [0.26, -1]``) and turn the ego into the west arm.
    It now only brakes, steers at most within the lateral-acceleration limit (the steering that breaks the road rows
    least where none meets them), and the ego crosses the box on its lane.
    """
    from sb3_usdc.envs import ENV_ID, register_envs

    register_envs()
    config = {"task": "straight", "initial_vehicle_count": 0, "spawn_probability": 0}
    env = HOCBFSafetyFilter(gym.make(ENV_ID, config=config), mode="direct")
    env.reset(seed=2)
    stages = set()
    for _ in range(32):  # from 40 m before the box to 20 m beyond it
        _, _, terminated, _, info = env.step(np.array([0.6, 0.0], dtype=np.float32))
        report = info["safety"]
        stages.add(report["stage"])
        assert not terminated
        if report["stage"] in ("soft", "emergency"):
            assert report["cbf_action"][0] <= 0.6 + 1e-6  # only brakes
        assert abs(report["cbf_action"][1]) < 0.25  # never more than the lateral-acceleration limit allows
    assert "soft" in stages  # the infeasible step of the report is still there, and handled by braking
    x, y, _, heading = env.unwrapped.scene().ego_state
    assert y < -20.0 and 0.0 < x < 8.0 and abs(heading + np.pi / 2) < 0.2  # beyond the box, on the outgoing lanes


def test_critic_calls_run_on_one_torch_thread_and_restore_the_setting():
    import torch as th

    class ThreadRecorder(FakeEstimator):
        def evaluate(self, observation, actions):
            self.threads = [*getattr(self, "threads", []), th.get_num_threads()]
            return super().evaluate(observation, actions)

    previous = th.get_num_threads()
    th.set_num_threads(2)
    try:
        estimator = ThreadRecorder(FULL_THROTTLE, [0.0, 0.0], [1.0, 1.0])
        env = HOCBFSafetyFilter(hard_env(), mode="usdc", estimator=estimator, constraints="paper")
        env.reset(seed=0)
        env.step(FULL_THROTTLE)
        assert estimator.threads == [1, 1]  # u_RL, then u_CBF for the vote
        assert th.get_num_threads() == 2
    finally:
        th.set_num_threads(previous)


def test_vote_never_lets_u_rl_through_an_infeasible_qp():
    # critics that always prefer u_RL, p = 0: the vote would pick u_RL whenever it is held
    estimator = FakeEstimator(FULL_THROTTLE, [9, 9, 9], [0, 0, 0], percentile=0.0)
    env = HOCBFSafetyFilter(
        SyntheticSceneEnv(vehicles=((9.0, 0.0, 0.0, 0.0),), dt=0.1, max_steps=30), mode="usdc", estimator=estimator
    )
    env.reset()
    seen = set()
    for _ in range(10):
        _, _, terminated, truncated, info = env.step(FULL_THROTTLE)
        report = info["safety"]
        seen.add(report["stage"])
        if report["stage"] in ("soft", "emergency"):
            assert report["executed"] == "cbf-unsafe" and np.isnan(report["vote_share"])
        elif report["stage"] in ("hard", "relaxed"):
            assert report["executed"] == "rl-unsafe" and report["vote_share"] == 1.0
        if terminated or truncated:
            break
    assert seen & {"soft", "emergency"}, seen
