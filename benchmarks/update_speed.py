"""Milliseconds per gradient step: SAC vs sb3-contrib TQC vs USDC (and DSAC), side by side in one run.

Same net_arch [256, 256], batch 256, Pendulum-v1, replay buffer pre-filled with random transitions. Every
algorithm is timed in interleaved rounds (median over rounds) so that load on the machine hits all alike.
Also reports the share of the USDC update spent in the prior networks, in the quantile loss and in the actor
step, and the fused quantile-Huber loss against the unfused (autograd) form.

    python benchmarks/update_speed.py [--rounds 5] [--steps 20] [--threads 2]
"""

from __future__ import annotations

import argparse
import statistics
import time

import gymnasium as gym
import numpy as np
import torch as th
from sb3_contrib import TQC
from sb3_contrib.common.utils import quantile_huber_loss
from stable_baselines3 import SAC

from sb3_usdc import DSAC, USDC
from sb3_usdc.common.quantiles import masked_quantile_huber_loss

BATCH = 256
NET = dict(net_arch=[256, 256])


def make(name: str):
    env = gym.make("Pendulum-v1")
    common = dict(batch_size=BATCH, learning_starts=0, buffer_size=20_000, seed=0, device="cpu")
    if name == "SAC":
        return SAC("MlpPolicy", env, policy_kwargs=NET, **common)
    if name == "TQC (5x25)":
        return TQC("MlpPolicy", env, policy_kwargs=dict(n_critics=5, n_quantiles=25, **NET), **common)
    if name == "DSAC (2x32)":
        return DSAC("MlpPolicy", env, n_critics=2, n_quantiles=32, policy_kwargs=NET, **common)
    if name == "USDC (5x32, priors)":
        return USDC("MlpPolicy", env, n_critics=5, n_quantiles=32, prior_scale=1.0, policy_kwargs=NET, **common)
    if name == "USDC (5x32, no priors)":
        return USDC("MlpPolicy", env, n_critics=5, n_quantiles=32, prior_scale=0.0, policy_kwargs=NET, **common)
    raise KeyError(name)


def fill(model, n: int = 5000) -> None:
    """Random transitions, so that every algorithm trains on the same kind of data."""
    from stable_baselines3.common.logger import configure

    model.set_logger(configure(None, [""]))
    env = model.env
    obs = env.reset()
    for _ in range(n):
        action = np.array([env.action_space.sample()])
        new_obs, reward, done, infos = env.step(action)
        model.replay_buffer.add(obs, new_obs, model.policy.scale_action(action), reward, done, infos)
        obs = new_obs


def time_train(model, steps: int) -> float:
    start = time.perf_counter()
    model.train(gradient_steps=steps, batch_size=BATCH)
    return (time.perf_counter() - start) / steps * 1e3


def time_loss(fused: bool, steps: int) -> float:
    current = th.randn(BATCH, 5, 32, requires_grad=True)
    target = th.randn(BATCH, 1, 32)
    start = time.perf_counter()
    for _ in range(steps):
        loss = masked_quantile_huber_loss(current, target) if fused else quantile_huber_loss(current, target)
        loss.backward()
    return (time.perf_counter() - start) / steps * 1e3


def time_actor_step(model, steps: int) -> float:
    start = time.perf_counter()
    for _ in range(steps):
        data = model.replay_buffer.sample(BATCH)
        actions_pi, log_prob = model.actor.action_log_prob(data.observations)
        loss = (0.1 * log_prob - model._actor_value(model.critic(data.observations, actions_pi))).mean()
        model.actor.optimizer.zero_grad()
        loss.backward()
        model.actor.optimizer.step()
    return (time.perf_counter() - start) / steps * 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--steps", type=int, default=20, help="gradient steps per round")
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    th.set_num_threads(args.threads)

    names = ["SAC", "TQC (5x25)", "DSAC (2x32)", "USDC (5x32, priors)", "USDC (5x32, no priors)"]
    models = {name: make(name) for name in names}
    for model in models.values():
        fill(model)
        model.train(gradient_steps=3, batch_size=BATCH)  # warm-up
    times: dict[str, list[float]] = {name: [] for name in names}
    extra: dict[str, list[float]] = {"loss fused": [], "loss unfused": [], "USDC actor step": []}
    for _ in range(args.rounds):
        for name, model in models.items():
            times[name].append(time_train(model, args.steps))
        extra["loss fused"].append(time_loss(True, args.steps))
        extra["loss unfused"].append(time_loss(False, args.steps))
        extra["USDC actor step"].append(time_actor_step(models["USDC (5x32, priors)"], args.steps))

    med = {name: statistics.median(v) for name, v in {**times, **extra}.items()}
    sac = med["SAC"]
    print(f"torch {th.__version__}, {args.threads} threads, batch {BATCH}, net [256, 256], median of {args.rounds} rounds")
    print("\n| algorithm | ms / gradient step | x SAC |\n|---|---|---|")
    for name in names:
        print(f"| {name} | {med[name]:.1f} | {med[name] / sac:.2f} |")
    usdc = med["USDC (5x32, priors)"]
    print("\n| part of the USDC update | ms | share |\n|---|---|---|")
    prior = usdc - med["USDC (5x32, no priors)"]
    print(f"| prior networks (with - without) | {prior:.1f} | {prior / usdc:.0%} |")
    print(f"| quantile loss fwd+bwd (fused) | {med['loss fused']:.1f} | {med['loss fused'] / usdc:.0%} |")
    print(f"| actor step | {med['USDC actor step']:.1f} | {med['USDC actor step'] / usdc:.0%} |")
    print(
        f"\nquantile-Huber loss (B=256, N=5, N_q=32) fwd+bwd: fused {med['loss fused']:.2f} ms, "
        f"unfused (sb3-contrib) {med['loss unfused']:.2f} ms, {med['loss unfused'] / med['loss fused']:.2f}x"
    )


if __name__ == "__main__":
    main()
