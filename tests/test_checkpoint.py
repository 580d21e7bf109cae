"""Checkpoint and resume (sb3_usdc.common.checkpoint): a resumed run continues exactly as the uninterrupted one."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th

from sb3_usdc import DSAC, USDC
from sb3_usdc.common.checkpoint import ResumableCheckpointCallback, load_checkpoint

SMALL = dict(learning_starts=50, batch_size=16, buffer_size=1000, n_quantiles=8, policy_kwargs=dict(net_arch=[16]))


def run_state(model) -> dict:
    """What a run has made: networks and optimisers, transitions and masks, uncertainty buffers, counters."""
    buffer = model.replay_buffer
    state = dict(
        params={key: value.clone() for key, value in model.policy.state_dict().items()},
        optimizer=model.critic.optimizer.state_dict()["state"][0]["exp_avg"].clone(),
        observations=buffer.observations[: buffer.pos].copy(),
        actions=buffer.actions[: buffer.pos].copy(),
        timesteps=(model.num_timesteps, model._n_updates, model._episode_num),
    )
    if isinstance(model, USDC):
        state.update(masks=buffer.masks[: buffer.pos].copy(), sigma_ju=model.uncertainty_tracker.ju.filled.copy())
    return state


def assert_same(first: dict, second: dict) -> None:
    assert first.keys() == second.keys()
    for key, value in first.items():
        if key == "params":
            for name, tensor in value.items():
                assert th.equal(tensor, second[key][name]), name
        elif isinstance(value, th.Tensor):
            assert th.equal(value, second[key]), key
        else:
            np.testing.assert_array_equal(value, second[key], err_msg=key)


@pytest.mark.parametrize("algo", [USDC, DSAC])
def test_resumed_run_equals_the_uninterrupted_run(algo, tmp_path):
    total = 300
    uninterrupted = algo("MlpPolicy", "Pendulum-v1", seed=0, **SMALL)
    uninterrupted.learn(total, callback=ResumableCheckpointCallback(100, tmp_path))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["checkpoint_100_steps", "checkpoint_200_steps"]
    # writing checkpoints changes nothing: a run without them ends the same
    plain = algo("MlpPolicy", "Pendulum-v1", seed=0, **SMALL)
    plain.learn(total)
    assert_same(run_state(uninterrupted), run_state(plain))

    # in between, the generators move on (another job in the same process, say)
    np.random.random(7), th.rand(3)
    resumed = load_checkpoint(algo, tmp_path / "checkpoint_100_steps")
    assert resumed.num_timesteps == 100
    callback = ResumableCheckpointCallback(100, tmp_path / "resumed")
    resumed.learn(total - resumed.num_timesteps, reset_num_timesteps=False, callback=callback)
    assert_same(run_state(resumed), run_state(uninterrupted))
    assert [p.name for p in (tmp_path / "resumed").iterdir()] == ["checkpoint_200_steps"]  # not its start again
