"""
How easily each network layout fits the rule-based expert, supervised: the actor's mean action regresses the expert's
action and a DSAC critic (2 x 32 quantiles, mean over quantiles) regresses the discounted Monte-Carlo return of the
expert's episodes (scaled by 1/50), both with Adam (lr 3e-4, batch 256) on 80 % of the transitions; the other 20 %
is the test set. A layout whose critic cannot fit these returns cannot learn their value by bootstrapping either:
this isolates the network from the RL loop (exploration, targets, entropy).

Usage::

    OMP_NUM_THREADS=1 python -m benchmarks.critic_fit                 # every layout
    OMP_NUM_THREADS=1 python -m benchmarks.critic_fit mlp attention   # some of them

One layout takes 20-60 s on one core after the expert's 150 episodes are collected (~30 s).
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np
import torch as th

from sb3_usdc.common.demonstrations import collect_demonstrations
from sb3_usdc.dsac import DSAC
from sb3_usdc.envs import ENV_ID, register_envs
from sb3_usdc.envs.drivers import RuleBasedExpert


def attention(extractor_ln: bool, critic_ln: bool, **sizes) -> tuple[str, dict]:
    """``AttentionPolicy`` with the two layer norms set explicitly (new models have both by default)."""
    kwargs = dict(sizes, critic_layer_norm=critic_ln)
    kwargs["features_extractor_kwargs"] = {**kwargs.get("features_extractor_kwargs", {}), "layer_norm": extractor_ln}
    return "AttentionPolicy", kwargs


WIDE = dict(net_arch=[256, 256], features_extractor_kwargs=dict(embed_dim=64, n_heads=4, features_dim=128))
#: name -> (policy, policy_kwargs); the attention layouts are the compact ones of new models unless "wide"
LAYOUTS: dict[str, tuple[str, dict]] = {
    "mlp": ("MlpPolicy", dict(net_arch=[256, 256])),
    "mlp+critic-ln": ("MlpPolicy", dict(net_arch=[256, 256], critic_layer_norm=True)),
    "attention": attention(False, False),
    "attention-wide": attention(False, False, **WIDE),
    "attention+critic-ln": attention(False, True),
    "attention+extractor-ln": attention(True, False),
    "attention+both-ln": attention(True, True),
}


def expert_data(n_episodes: int, gamma: float = 0.99) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Observations, environment actions and discounted returns-to-go of the expert's episodes."""
    env = gym.make(ENV_ID)
    transitions, _ = collect_demonstrations(env, RuleBasedExpert(env.unwrapped), n_episodes, seed=2_000_000)
    obs = np.array([t[0] for t in transitions], dtype=np.float32)
    actions = np.array([t[2] for t in transitions], dtype=np.float32)
    returns, to_go = np.zeros(len(transitions), dtype=np.float32), 0.0
    for i in range(len(transitions) - 1, -1, -1):
        reward, done = transitions[i][3], transitions[i][4]
        to_go = reward if done else reward + gamma * to_go
        returns[i] = to_go
    return obs, actions, returns


def fit(policy: str, policy_kwargs: dict, obs, actions, returns, steps: int, seed: int = 0) -> list[tuple]:
    """Train actor and critic of a fresh DSAC model; (step, train/test action MSE, train/test return MSE, seconds)."""
    th.manual_seed(seed)
    model = DSAC(policy, gym.make(ENV_ID), policy_kwargs=policy_kwargs, n_critics=2, n_quantiles=32, seed=seed)
    actor, critic = model.actor, model.critic
    obs_t, actions_t = th.as_tensor(obs), th.as_tensor(model.policy.scale_action(actions))
    targets = th.as_tensor(returns / 50.0)
    order = np.random.default_rng(0).permutation(len(obs))
    train, test = order[: int(0.8 * len(obs))], th.as_tensor(order[int(0.8 * len(obs)) :])
    optimizer = th.optim.Adam([*actor.parameters(), *critic.parameters()], lr=3e-4)
    rng, rows, start = np.random.default_rng(seed), [], time.perf_counter()

    def losses(index: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        mean_actions, _, _ = actor.get_action_dist_params(obs_t[index])
        value = critic(obs_t[index], actions_t[index]).mean(dim=(1, 2))
        return ((th.tanh(mean_actions) - actions_t[index]) ** 2).mean(), ((value - targets[index]) ** 2).mean()

    for step in range(1, steps + 1):
        action_loss, value_loss = losses(th.as_tensor(rng.choice(train, 256)))
        optimizer.zero_grad()
        (action_loss + value_loss).backward()
        optimizer.step()
        if step % 1000 == 0:
            with th.no_grad():
                test_action, test_value = losses(test)
            row = (step, action_loss.item(), test_action.item(), value_loss.item(), test_value.item())
            rows.append((*row, time.perf_counter() - start))
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("layouts", nargs="*", help=f"some of {list(LAYOUTS)}; default: all")
    parser.add_argument("--episodes", type=int, default=150, help="expert episodes (80 %% train, 20 %% test)")
    parser.add_argument("--steps", type=int, default=3000)
    args = parser.parse_args()
    th.set_num_threads(1)
    register_envs()
    unknown = set(args.layouts) - set(LAYOUTS)
    if unknown:
        parser.error(f"unknown layouts {sorted(unknown)}, expected some of {list(LAYOUTS)}")
    names = args.layouts or list(LAYOUTS)
    obs, actions, returns = expert_data(args.episodes)
    print(f"{len(obs)} expert transitions; scaled return variance {np.var(returns / 50.0):.3f}\n")
    print("| layout | step | action MSE train / test | return MSE train / test | s |")
    print("|---|---|---|---|---|")
    for name in names:
        for step, a_train, a_test, v_train, v_test, seconds in fit(*LAYOUTS[name], obs, actions, returns, args.steps):
            row = f"| {name} | {step} | {a_train:.4f} / {a_test:.4f} | {v_train:.4f} / {v_test:.4f} | {seconds:.0f} |"
            print(row, flush=True)


if __name__ == "__main__":
    main()
