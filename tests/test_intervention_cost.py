"""InterventionCost: the cost of the filter's corrections, by hand, on the reward, and its guard against stored u_CBF."""

import numpy as np
import pytest
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_usdc.safety import HOCBFSafetyFilter, InterventionCost, SafetyFilterCallback, intervention_cost
from sb3_usdc.safety.synthetic import SyntheticSceneEnv
from sb3_usdc.usdc import USDC

FULL_THROTTLE = np.array([1.0, 0.0], dtype=np.float32)


def close_env() -> SyntheticSceneEnv:
    """8 m/s, a stopped car 15 m ahead: full throttle is always filtered."""
    return SyntheticSceneEnv(vehicles=((15.0, 0.0, 0.0, 0.0),), dt=0.1, max_steps=30)


def test_intervention_cost_by_hand():
    assert intervention_cost(np.array([1.0, 0.0]), np.array([-1.0, 0.5]), 0.5) == pytest.approx(0.5 * (4.0 + 0.25))
    assert intervention_cost(np.array([0.3, -0.2]), np.array([0.3, -0.2]), 2.0) == 0.0
    assert intervention_cost(np.array([1.0, 1.0]), np.array([-1.0, -1.0]), 1.0) == pytest.approx(8.0)  # the largest


def twin_envs(weight: float, seed: int) -> tuple[HOCBFSafetyFilter, InterventionCost]:
    """The same filtered scene twice, reset alike: without and with the cost."""
    plain, charged = (
        HOCBFSafetyFilter(close_env(), mode="direct"),
        InterventionCost(HOCBFSafetyFilter(close_env(), mode="direct"), weight),
    )
    plain.reset(seed=seed)
    charged.reset(seed=seed)
    return plain, charged


def test_reward_is_the_filtered_envs_less_the_cost():
    plain, charged = twin_envs(0.5, seed=3)
    costs = []
    for _ in range(10):
        _, reward, *_ = plain.step(FULL_THROTTLE)
        _, charged_reward, *_, charged_info = charged.step(FULL_THROTTLE)
        safety = charged_info["safety"]
        expected = 0.5 * float(np.sum((safety["executed_action"] - safety["rl_action"]) ** 2))
        assert charged_info["intervention_cost"] == pytest.approx(expected)
        assert charged_reward == pytest.approx(reward - expected)
        costs.append(expected)
    assert min(costs) > 0.1  # the stopped car ahead: full throttle is corrected at every step


def test_zero_weight_leaves_the_reward():
    plain, charged = twin_envs(0.0, seed=0)
    _, reward, *_ = plain.step(FULL_THROTTLE)
    _, charged_reward, *_, info = charged.step(FULL_THROTTLE)
    assert charged_reward == reward and info["intervention_cost"] == 0.0


@pytest.mark.parametrize("weight", [-0.1, float("nan"), float("inf")])
def test_bad_weight_is_refused(weight):
    with pytest.raises(ValueError, match="weight"):
        InterventionCost(HOCBFSafetyFilter(close_env(), mode="direct"), weight)


def test_needs_a_filter_inside():
    with pytest.raises(ValueError, match="HOCBFSafetyFilter"):
        InterventionCost(close_env())


def charged_vec_env() -> DummyVecEnv:
    return DummyVecEnv([lambda: InterventionCost(HOCBFSafetyFilter(close_env(), mode="usdc"), 0.5)])


def small_usdc(env, store_executed_action: bool) -> USDC:
    return USDC(
        "MlpPolicy", env, learning_starts=8, batch_size=8, buffer_size=200, n_critics=3, n_quantiles=5,
        policy_kwargs=dict(net_arch=[16, 16]), seed=0, store_executed_action=store_executed_action,
    )  # fmt: skip


def test_learn_refuses_the_cost_with_the_executed_action_stored():
    model = small_usdc(charged_vec_env(), store_executed_action=True)
    with pytest.raises(ValueError, match="store_executed_action=False"):
        model.learn(16, callback=SafetyFilterCallback())


class InfoRecorder(BaseCallback):
    def __init__(self):
        super().__init__()
        self.safety: list[dict] = []

    def _on_step(self) -> bool:
        self.safety.append(self.locals["infos"][0]["safety"])
        return True


def test_learn_stores_the_policy_action_not_the_executed_one():
    model, recorder = small_usdc(charged_vec_env(), store_executed_action=False), InfoRecorder()
    model.learn(16, callback=[SafetyFilterCallback(), recorder])
    stored = model.replay_buffer.actions[: model.replay_buffer.pos, 0]
    rl = np.array([step["rl_action"] for step in recorder.safety])
    executed = np.array([step["executed_action"] for step in recorder.safety])
    np.testing.assert_allclose(stored, rl, atol=1e-6)
    assert np.abs(stored - executed).max() > 0.1  # the filter did correct some of them


def test_a_test_env_with_the_vote_warns_for_a_model_that_stored_its_own_action():
    import warnings

    import gymnasium as gym

    from sb3_usdc.evaluate import make_test_env

    def model(store_executed_action):
        env = gym.make("sb3_usdc/Intersection-v0")
        return USDC("MlpPolicy", env, n_critics=2, n_quantiles=4, policy_kwargs=dict(net_arch=[8]), buffer_size=10,
                    store_executed_action=store_executed_action)  # fmt: skip

    requests = model(False)
    with pytest.warns(UserWarning, match="vote"):
        make_test_env("right", "usdc", requests).close()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        make_test_env("right", "usdc", requests, filter_config={"vote": False}).close()
        make_test_env("right", "direct", requests).close()
        make_test_env("right", "usdc", model(True)).close()  # executed actions stored: the paper's vote
