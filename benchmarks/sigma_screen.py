"""
What makes sigma_EU flag the unfamiliar (issue 19, item 2), screened without RL: USDC's critic ensemble is fitted,
supervised, to the discounted Monte-Carlo returns of the rule-based expert's episodes in the default environment (the
pairwise quantile-Huber loss of E18 against the scaled return, with each setting's bootstrap masks), then scored on
held-back episodes: the per-step AUROC of sigma_EU (and sigma_AU) of held-back in-distribution transitions against
transitions of the same expert in shifted traffic (``benchmarks/ood_suite.py``'s largest sizes).

One change from USDC's defaults per setting (AttentionPolicy, 5 members, prior scale 1 with [64, 64] priors,
bootstrap 0.8): prior scale 0 / 3 / 10, [256, 256] priors, bootstrap 0.5 / 1.0, 3 / 10 members, and the MLP
[256, 256] with raw or standardised inputs (standardising the attention network's input would break its presence
masks). sigma_EU is scored both as the paper's (std over members of each member's CVaR_0.25, E20) and as the std of
the members' means.

Usage::

    OMP_NUM_THREADS=1 python -m benchmarks.sigma_screen --out benchmarks/results/sigma_screen.json
    OMP_NUM_THREADS=1 python -m benchmarks.sigma_screen default prior-0 --steps 1000 --out /tmp/screen.json

A setting takes 1-2 min on one core (3,000 steps) after the expert's episodes are collected (~3 min, cached in
``--data``).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th

from benchmarks.ood_suite import SHIFTS, ObservationNoise, auroc
from sb3_usdc.common.demonstrations import collect_demonstrations
from sb3_usdc.common.quantiles import masked_quantile_huber_loss, member_cvar
from sb3_usdc.common.uncertainty import aleatoric_uncertainty, epistemic_uncertainty
from sb3_usdc.envs import ENV_ID, register_envs
from sb3_usdc.envs.drivers import RuleBasedExpert
from sb3_usdc.usdc import USDC

GAMMA = 0.99
RETURN_SCALE = 50.0
CVAR_BETA = 0.25
#: the shifts the screen scores against (the largest size of each in the OOD suite)
SCREEN_SHIFTS = ("faster", "slower", "denser", "no-yield", "obs-noise", "dynamic-ego", "vehicle-size")
DEFAULT = dict(policy="AttentionPolicy", n_critics=5, prior_scale=1.0, bootstrap_prob=0.8, policy_kwargs={}, normalise=False)
SETTINGS: dict[str, dict[str, Any]] = {
    "default": {},
    "prior-0": dict(prior_scale=0.0),
    "prior-3": dict(prior_scale=3.0),
    "prior-10": dict(prior_scale=10.0),
    "prior-256": dict(policy_kwargs=dict(prior_net_arch=[256, 256])),
    "bootstrap-0.5": dict(bootstrap_prob=0.5),
    "bootstrap-1.0": dict(bootstrap_prob=1.0),
    "members-3": dict(n_critics=3),
    "members-10": dict(n_critics=10),
    "mlp": dict(policy="MlpPolicy", policy_kwargs=dict(net_arch=[256, 256])),
    "mlp-normalised": dict(policy="MlpPolicy", policy_kwargs=dict(net_arch=[256, 256]), normalise=True),
}


def expert_episodes(config: dict[str, Any], noise: float, n_episodes: int, seed: int) -> dict[str, np.ndarray]:
    """The expert's transitions (5 Hz, random tasks): observations, actions and discounted returns-to-go."""
    env = gym.make(ENV_ID, config=config)
    driver = RuleBasedExpert(env.unwrapped)
    if noise > 0.0:
        env = ObservationNoise(env, noise)  # the expert drives on the true state; the critic sees the noisy one
    transitions, _ = collect_demonstrations(env, driver, n_episodes, seed=seed)
    env.close()
    returns, to_go = np.zeros(len(transitions), dtype=np.float32), 0.0
    for i in range(len(transitions) - 1, -1, -1):
        reward, done = transitions[i][3], transitions[i][4]
        to_go = reward if done else reward + GAMMA * to_go
        returns[i] = to_go
    return {
        "obs": np.array([t[0] for t in transitions], dtype=np.float32),
        "actions": np.array([t[2] for t in transitions], dtype=np.float32),
        "returns": returns,
    }


def screen_data(path: Path, n_train: int, n_test: int, n_shifted: int) -> dict[str, dict[str, np.ndarray]]:
    """ID train / test episodes and the shifted ones, collected once and cached in ``path`` (an .npz)."""
    if path.exists():
        flat = np.load(path)
        return {name: {key: flat[f"{name}/{key}"] for key in ("obs", "actions", "returns")} for name in
                {k.split("/")[0] for k in flat.files}}  # fmt: skip
    data = {"train": expert_episodes({}, 0.0, n_train, 3_000_000), "test": expert_episodes({}, 0.0, n_test, 3_100_000)}
    for shift in SCREEN_SHIFTS:
        _, config, noise = SHIFTS[shift][-1]
        data[shift] = expert_episodes(config, noise, n_shifted, 3_100_000)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, **{f"{name}/{key}": value for name, part in data.items() for key, value in part.items()})
    return data


def fit_and_score(setting: dict[str, Any], data: dict[str, dict[str, np.ndarray]], steps: int, seed: int) -> dict:
    """Fit one setting's critic ensemble to the ID returns; AUROC of its sigmas on every shift against ID test."""
    th.manual_seed(seed)
    kwargs = {**DEFAULT, **setting}
    model = USDC(
        kwargs["policy"], gym.make(ENV_ID), n_critics=kwargs["n_critics"], prior_scale=kwargs["prior_scale"],
        bootstrap_prob=kwargs["bootstrap_prob"], policy_kwargs=kwargs["policy_kwargs"] or None, seed=seed, device="cpu",
    )  # fmt: skip
    critic = model.critic
    train = data["train"]
    mean, std = train["obs"].mean(axis=0), np.maximum(train["obs"].std(axis=0), 0.05)  # features nearly constant in training

    def inputs(part: dict[str, np.ndarray]) -> tuple[th.Tensor, th.Tensor]:
        obs = (part["obs"] - mean) / std if kwargs["normalise"] else part["obs"]
        return th.as_tensor(obs, dtype=th.float32), th.as_tensor(model.policy.scale_action(part["actions"]))

    obs, actions = inputs(train)
    targets = th.as_tensor(train["returns"] / RETURN_SCALE).view(-1, 1, 1)
    rng = np.random.default_rng(seed)
    masks = th.as_tensor(rng.uniform(size=(len(obs), kwargs["n_critics"])) < kwargs["bootstrap_prob"], dtype=th.float32)
    optimizer = th.optim.Adam([p for p in critic.parameters() if p.requires_grad], lr=3e-4)
    start = time.perf_counter()
    for _ in range(steps):
        index = th.as_tensor(rng.integers(len(obs), size=256))
        loss = masked_quantile_huber_loss(critic(obs[index], actions[index]), targets[index], masks[index])
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    seconds = time.perf_counter() - start

    def sigmas(part: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        part_obs, part_actions = inputs(part)
        with th.no_grad():
            quantiles = th.cat(
                [critic(part_obs[k : k + 1024], part_actions[k : k + 1024]) for k in range(0, len(part_obs), 1024)]
            )
        return {
            "eu_cvar": epistemic_uncertainty(member_cvar(quantiles, CVAR_BETA)).numpy(),
            "eu_mean": epistemic_uncertainty(quantiles.mean(dim=-1)).numpy(),
            "au": aleatoric_uncertainty(quantiles).numpy(),
        }

    reference = sigmas(data["test"])
    with th.no_grad():
        test_obs, test_actions = inputs(data["test"])
        value = critic(test_obs, test_actions).mean(dim=(1, 2)).numpy()
    result = {"seconds": seconds, "test_return_mse": float(np.mean((value - data["test"]["returns"] / RETURN_SCALE) ** 2))}
    for shift in SCREEN_SHIFTS:
        shifted = sigmas(data[shift])
        result[shift] = {name: auroc(reference[name], shifted[name]) for name in reference}
    for name in reference:
        result[f"mean_{name}"] = float(np.mean([result[shift][name] for shift in SCREEN_SHIFTS]))
    return result


def table(results: dict[str, dict]) -> str:
    """Markdown table: mean AUROC over the shifts of each sigma, and sigma_EU (CVaR) per shift."""
    head = "| setting | test return MSE | sigma_EU (CVaR) | sigma_EU (mean) | sigma_AU | " + " | ".join(SCREEN_SHIFTS) + " |"
    lines = [head, "|" + "---|" * (5 + len(SCREEN_SHIFTS))]
    for name, row in results.items():
        shifts = " | ".join(f"{row[shift]['eu_cvar']:.2f}" for shift in SCREEN_SHIFTS)
        lines.append(
            f"| {name} | {row['test_return_mse']:.3f} | {row['mean_eu_cvar']:.2f} | {row['mean_eu_mean']:.2f} | "
            f"{row['mean_au']:.2f} | {shifts} |"
        )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("settings", nargs="*", help=f"some of {list(SETTINGS)}; default: all")
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--train-episodes", type=int, default=150)
    parser.add_argument("--test-episodes", type=int, default=30)
    parser.add_argument("--shifted-episodes", type=int, default=30)
    parser.add_argument("--data", type=Path, default=Path("benchmarks/results/sigma_screen_data.npz"))
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    unknown = set(args.settings) - set(SETTINGS)
    if unknown:
        parser.error(f"unknown settings {sorted(unknown)}, expected some of {list(SETTINGS)}")
    th.set_num_threads(1)
    register_envs()
    data = screen_data(args.data, args.train_episodes, args.test_episodes, args.shifted_episodes)
    print({name: len(part["obs"]) for name, part in data.items()}, flush=True)
    results: dict[str, dict] = json.loads(args.out.read_text()) if args.out.exists() else {}
    for name in args.settings or list(SETTINGS):
        results[name] = fit_and_score(SETTINGS[name], data, args.steps, seed=0)
        print(name, {k: round(v, 3) for k, v in results[name].items() if k.startswith("mean_")}, flush=True)
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(results, indent=1))
    print(table(results))


if __name__ == "__main__":
    main()
