"""
What makes sigma_EU flag the unfamiliar (issue 19, item 2), screened without RL: USDC's critic ensemble is fitted,
supervised, to the discounted Monte-Carlo returns of in-distribution episodes (the pairwise quantile-Huber loss of
E18 against the scaled return, with each setting's bootstrap masks), then scored on held-back episodes: the AUROC of
sigma_EU (and sigma_AU) of held-back in-distribution transitions against transitions in shifted traffic
(``benchmarks/ood_suite.py``'s largest sizes), per step and per episode (each episode's mean sigma).

``--states`` picks the data (``benchmarks/screen_data.py``): ``expert``, the rule-based expert's episodes (whose
states move little under a shift), or ``learner``, the shipped model's own episodes in the OOD suite's conditions
(then also scored: ``id-control``, the ID-vs-ID control, and the shipped model's own critic as the row ``shipped``).

One change from USDC's defaults per setting (AttentionPolicy, 5 members, prior scale 1 with [64, 64] priors,
bootstrap 0.8): prior scale 0 / 3 / 10, [256, 256] priors, bootstrap 0.5 / 1.0, 3 / 10 members, the MLP [256, 256]
with raw or standardised inputs, and (settings added for the learner's states) priors that read the standardised
observation, the attention critic on standardised inputs (its presence flags and absent slots kept), and the
standardised MLP with a larger prior or a smaller bootstrap probability. sigma_EU is scored both as the paper's (std
over members of each member's CVaR_0.25, E20) and as the std of the members' means.

Usage::

    OMP_NUM_THREADS=1 python -m benchmarks.sigma_screen --out benchmarks/results/sigma_screen.json
    OMP_NUM_THREADS=1 python -m benchmarks.sigma_screen --states learner --data /tmp/learner.npz \
        --out benchmarks/results/sigma_screen_learner.json
    OMP_NUM_THREADS=1 python -m benchmarks.sigma_screen default prior-0 --steps 1000 --out /tmp/screen.json

A setting takes 1-2 min on one core (3,000 steps) after the episodes are collected (expert ~3 min, learner ~15 min;
cached in ``--data``).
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
from torch import nn

from benchmarks.ood_suite import auroc
from benchmarks.screen_data import SCREEN_SHIFTS, screen_data, twin_share
from sb3_usdc.__main__ import shipped_model_path
from sb3_usdc.common.quantiles import masked_quantile_huber_loss, member_cvar
from sb3_usdc.common.uncertainty import aleatoric_uncertainty, epistemic_uncertainty
from sb3_usdc.envs import ENV_ID, register_envs
from sb3_usdc.envs.layout import VEHICLE_FEATURES, ObservationLayout
from sb3_usdc.usdc import USDC

RETURN_SCALE = 50.0
CVAR_BETA = 0.25
#: ``normalise``: standardise the critic's input ("all"; "attention": all but the presence flags and the task one-hot,
#: absent vehicle slots kept zero), or only the priors' input ("prior"), with the training split's mean and std;
#: ``bootstrap_unit``: one mask per transition (E18) or per training episode; ``steps``: None takes ``--steps``
DEFAULT = dict(
    policy="AttentionPolicy", n_critics=5, prior_scale=1.0, bootstrap_prob=0.8, policy_kwargs={}, normalise=None,
    bootstrap_unit="transition", steps=None,
)  # fmt: skip
MLP = dict(policy="MlpPolicy", policy_kwargs=dict(net_arch=[256, 256]))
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
    "mlp": MLP,
    "mlp-normalised": dict(**MLP, normalise="all"),
    # added with the learner's states
    "prior-normalised": dict(normalise="prior"),
    "prior-normalised-10": dict(normalise="prior", prior_scale=10.0),
    "attention-normalised": dict(normalise="attention"),
    "mlp-prior-normalised": dict(**MLP, normalise="prior"),
    "mlp-normalised-prior-3": dict(**MLP, normalise="all", prior_scale=3.0),
    "mlp-normalised-prior-10": dict(**MLP, normalise="all", prior_scale=10.0),
    "mlp-normalised-bootstrap-0.5": dict(**MLP, normalise="all", bootstrap_prob=0.5),
    "mlp-normalised-bootstrap-0.3": dict(**MLP, normalise="all", bootstrap_prob=0.3),
    "episode-bootstrap-0.5": dict(bootstrap_prob=0.5, bootstrap_unit="episode"),
    "mlp-normalised-episode-bootstrap-0.5": dict(**MLP, normalise="all", bootstrap_prob=0.5, bootstrap_unit="episode"),
    "default-12000-steps": dict(steps=12000),
    "prior-normalised-10-12000-steps": dict(normalise="prior", prior_scale=10.0, steps=12000),
    "mlp-normalised-12000-steps": dict(**MLP, normalise="all", steps=12000),
    "members-20": dict(n_critics=20),
    # two changes: the two best single changes of the learner's states together
    "members-10-prior-normalised": dict(n_critics=10, normalise="prior"),
}
#: episode-bootstrap resamples of the confidence intervals of the sigma_EU (CVaR) AUROCs
RESAMPLES = 200


class Standardise(nn.Module):
    """
    ``(x - mean) / std`` on the last dimension, with fixed statistics (buffers): the first layer of a prior network
    that reads the standardised observation (and the scaled action, mean 0 and std 1).

    :param mean: shape (in_features,)
    :param std: shape (in_features,), positive
    """

    def __init__(self, mean: np.ndarray, std: np.ndarray) -> None:
        super().__init__()
        self.register_buffer("mean", th.as_tensor(mean, dtype=th.float32))
        self.register_buffer("std", th.as_tensor(std, dtype=th.float32))

    def forward(self, x: th.Tensor) -> th.Tensor:
        return (x - self.mean) / self.std


def standardisation(obs: np.ndarray, mode: str) -> tuple[np.ndarray, np.ndarray]:
    """
    Mean and std (floored at 0.05: features nearly constant in training) of the training observations; ``"attention"``
    leaves the presence flags and the task one-hot as they are (mean 0, std 1) and takes a vehicle feature's statistics
    over the present slots of every slot (one per feature: the slots share their encoder).
    """
    mean, std = obs.mean(axis=0), np.maximum(obs.std(axis=0), 0.05)
    if mode == "attention":
        layout = ObservationLayout.from_size(obs.shape[1])
        vehicles = layout.split(obs)["vehicles"]
        present = vehicles[vehicles[..., 0] > 0.5]
        block = layout.slices["vehicles"]
        mean[block] = np.tile(present.mean(axis=0), layout.n_vehicles)
        std[block] = np.tile(np.maximum(present.std(axis=0), 0.05), layout.n_vehicles)
        width = len(VEHICLE_FEATURES)
        keep = [layout.slices["ego"].start, layout.slices["task"]] + [
            block.start + width * k for k in range(layout.n_vehicles)
        ]
        for index in keep:
            mean[index], std[index] = 0.0, 1.0
    return mean, std


def critic_inputs(obs: np.ndarray, mode: str | None, stats: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """The observations as the critic takes them under ``normalise=mode``."""
    if mode not in ("all", "attention"):
        return obs
    out = (obs - stats[0]) / stats[1]
    if mode == "attention":  # absent vehicle slots stay all zeros (the attention masks them out)
        layout = ObservationLayout.from_size(obs.shape[1])
        vehicles = out[:, layout.slices["vehicles"]].reshape(len(obs), layout.n_vehicles, -1)
        vehicles *= obs[:, layout.slices["vehicles"]].reshape(len(obs), layout.n_vehicles, -1)[..., :1] > 0.5
        out[:, layout.slices["vehicles"]] = vehicles.reshape(len(obs), -1)
    return out


def episode_means(part: dict[str, np.ndarray], values: np.ndarray) -> np.ndarray:
    """The mean of ``values`` (one per transition of ``part``) over each episode."""
    return np.bincount(part["episode"], weights=values) / np.bincount(part["episode"])


def episode_interval(
    reference: dict[str, np.ndarray], values: np.ndarray, shifted: dict[str, np.ndarray], shifted_values: np.ndarray
) -> list[float]:
    """
    95 % interval of the per-step AUROC of ``shifted_values`` against ``values`` over :data:`RESAMPLES` resamples of
    whole episodes (with replacement, in both parts): the steps of an episode are not independent.
    """
    rng = np.random.default_rng(0)

    def episode_steps(part: dict[str, np.ndarray]) -> list[np.ndarray]:
        return [np.flatnonzero(part["episode"] == e) for e in np.unique(part["episode"])]

    def resample(steps: list[np.ndarray], x: np.ndarray) -> np.ndarray:
        return x[np.concatenate([steps[k] for k in rng.integers(len(steps), size=len(steps))])]

    reference_steps, shifted_steps = episode_steps(reference), episode_steps(shifted)
    scores = [auroc(resample(reference_steps, values), resample(shifted_steps, shifted_values)) for _ in range(RESAMPLES)]
    return [float(np.percentile(scores, 2.5)), float(np.percentile(scores, 97.5))]


def fit_and_score(setting: dict[str, Any] | None, data: dict[str, dict[str, np.ndarray]], steps: int, seed: int) -> dict:
    """
    Fit one setting's critic ensemble to the ID returns (``None``: the shipped model's critic, not fitted); AUROC of
    its sigmas on every shift (and ``id-control``) against ID test.
    """
    th.manual_seed(seed)
    kwargs = {**DEFAULT, **(setting or {})}
    if kwargs["normalise"] not in (None, "all", "attention", "prior"):
        raise ValueError(f"normalise must be None, 'all', 'attention' or 'prior', got {kwargs['normalise']!r}")
    if kwargs["normalise"] == "prior" and kwargs["prior_scale"] <= 0:
        raise ValueError("normalise='prior' needs prior networks (prior_scale > 0)")
    if setting is None:
        model = USDC.load(shipped_model_path(), device="cpu")
    else:
        model = USDC(
            kwargs["policy"], gym.make(ENV_ID), n_critics=kwargs["n_critics"], prior_scale=kwargs["prior_scale"],
            bootstrap_prob=kwargs["bootstrap_prob"], policy_kwargs=kwargs["policy_kwargs"] or None, seed=seed, device="cpu",
        )  # fmt: skip
    critic = model.critic
    train = data["train"]
    stats = standardisation(train["obs"], kwargs["normalise"] or "all")
    if kwargs["normalise"] == "prior":
        action_dim = train["actions"].shape[1]
        prior_stats = (np.concatenate([stats[0], np.zeros(action_dim)]), np.concatenate([stats[1], np.ones(action_dim)]))
        critic.prior_net = nn.Sequential(Standardise(*prior_stats), *critic.prior_net)

    def inputs(part: dict[str, np.ndarray]) -> tuple[th.Tensor, th.Tensor]:
        obs = critic_inputs(part["obs"], kwargs["normalise"], stats)
        return th.as_tensor(obs, dtype=th.float32), th.as_tensor(model.policy.scale_action(part["actions"]))

    result: dict[str, Any] = {"seconds": 0.0}
    if setting is not None:
        obs, actions = inputs(train)
        targets = th.as_tensor(train["returns"] / RETURN_SCALE).view(-1, 1, 1)
        rng = np.random.default_rng(seed)
        if kwargs["bootstrap_unit"] == "episode":  # one mask per training episode, for all its transitions
            draws = rng.uniform(size=(int(train["episode"].max()) + 1, kwargs["n_critics"]))[train["episode"]]
        else:
            draws = rng.uniform(size=(len(obs), kwargs["n_critics"]))
        masks = th.as_tensor(draws < kwargs["bootstrap_prob"], dtype=th.float32)
        optimizer = th.optim.Adam([p for p in critic.parameters() if p.requires_grad], lr=3e-4)
        start = time.perf_counter()
        for _ in range(kwargs["steps"] or steps):
            index = th.as_tensor(rng.integers(len(obs), size=256))
            loss = masked_quantile_huber_loss(critic(obs[index], actions[index]), targets[index], masks[index])
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
        result["seconds"] = time.perf_counter() - start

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
            "eu_over_au": (
                epistemic_uncertainty(member_cvar(quantiles, CVAR_BETA)) / aleatoric_uncertainty(quantiles)
            ).numpy(),
            "value": quantiles.mean(dim=(1, 2)).numpy(),
        }

    reference = sigmas(data["test"])
    value = reference.pop("value")
    scale = 1.0 if setting is None else RETURN_SCALE  # the shipped critic predicts unscaled returns
    result["test_return_mse"] = float(np.mean((value - data["test"]["returns"] / scale) ** 2))
    has_episodes = "episode" in data["test"]
    scored = [name for name in ("id-control", *SCREEN_SHIFTS, "train") if name in data]
    for name in scored:
        shifted = sigmas(data[name])
        if name == "train":  # held-back ID against the training split: > 0.5 where the fit knows its own data
            result["test-vs-train"] = {key: auroc(shifted[key], reference[key]) for key in reference}
            continue
        result[name] = {key: auroc(reference[key], shifted[key]) for key in reference}
        if has_episodes:
            result[name].update(
                {
                    f"{key}_episode": auroc(
                        episode_means(data["test"], reference[key]), episode_means(data[name], shifted[key])
                    )
                    for key in reference
                }
            )
            result[name]["eu_cvar_interval"] = episode_interval(
                data["test"], reference["eu_cvar"], data[name], shifted["eu_cvar"]
            )
    for key in [key for key in result[SCREEN_SHIFTS[0]] if key != "eu_cvar_interval"]:
        result[f"mean_{key}"] = float(np.mean([result[shift][key] for shift in SCREEN_SHIFTS]))
    return result


def references(data: dict[str, dict[str, np.ndarray]], seed: int = 0, k: int = 5) -> dict[str, dict[str, float]]:
    """
    What the observation itself separates, per step, against ID test (learner states): ``knn``, an unsupervised
    novelty score (the distance of a standardised observation to its ``k``-th nearest training observation), and
    ``classifier``, a supervised ceiling (an MLP [64, 64] told ID from the shift on the even-numbered episodes of
    both, scored on the odd-numbered ones; ID test and a shift share their seeds episode by episode).
    """
    th.manual_seed(seed)
    mean, std = standardisation(data["train"]["obs"], "all")

    def standardised(part: dict[str, np.ndarray]) -> th.Tensor:
        return th.as_tensor((part["obs"] - mean) / std, dtype=th.float32)

    train = standardised(data["train"])

    def knn(part: dict[str, np.ndarray]) -> np.ndarray:
        x = standardised(part)
        return th.cat([th.cdist(x[j : j + 512], train).kthvalue(k, dim=1).values for j in range(0, len(x), 512)]).numpy()

    out: dict[str, dict[str, Any]] = {"knn": {}, "knn_episode": {}, "classifier": {}, "knn_interval": {}}
    test, test_knn = standardised(data["test"]), knn(data["test"])
    for name in ("id-control", *SCREEN_SHIFTS):
        shifted_knn = knn(data[name])
        out["knn"][name] = auroc(test_knn, shifted_knn)
        out["knn_episode"][name] = auroc(episode_means(data["test"], test_knn), episode_means(data[name], shifted_knn))
        out["knn_interval"][name] = episode_interval(data["test"], test_knn, data[name], shifted_knn)
        shifted = standardised(data[name])
        fit_test, fit_shift = data["test"]["episode"] % 2 == 0, data[name]["episode"] % 2 == 0
        x = th.cat([test[fit_test], shifted[fit_shift]])
        y = th.cat([th.zeros(int(fit_test.sum())), th.ones(int(fit_shift.sum()))])
        net = nn.Sequential(nn.Linear(x.shape[1], 64), nn.ReLU(), nn.Linear(64, 64), nn.ReLU(), nn.Linear(64, 1))
        optimizer = th.optim.Adam(net.parameters(), lr=1e-3)
        rng = np.random.default_rng(seed)
        for _ in range(2000):
            index = th.as_tensor(rng.integers(len(x), size=256))
            loss = nn.functional.binary_cross_entropy_with_logits(net(x[index]).squeeze(1), y[index])
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
        with th.no_grad():
            out["classifier"][name] = auroc(
                net(test[~fit_test]).squeeze(1).numpy(), net(shifted[~fit_shift]).squeeze(1).numpy()
            )
    for scores in (out["knn"], out["knn_episode"], out["classifier"]):
        scores["mean"] = float(np.mean([scores[shift] for shift in SCREEN_SHIFTS]))
    return out


def table(results: dict[str, dict]) -> str:
    """Markdown table: mean AUROC over the shifts of each sigma, sigma_EU (CVaR) per shift, and the controls."""
    control = any("id-control" in row for row in results.values())
    head = "| setting | test return MSE | sigma_EU (CVaR) step / episode | sigma_EU (mean) | sigma_AU | "
    head += " | ".join(SCREEN_SHIFTS) + (" | id-control | test vs train |" if control else " |")
    lines = [head, "|" + "---|" * (5 + len(SCREEN_SHIFTS) + 2 * control)]
    for name, row in results.items():
        shifts = " | ".join(f"{row[shift]['eu_cvar']:.2f}" for shift in SCREEN_SHIFTS)
        episode = f" / {row['mean_eu_cvar_episode']:.2f}" if "mean_eu_cvar_episode" in row else ""
        line = (
            f"| {name} | {row['test_return_mse']:.3f} | {row['mean_eu_cvar']:.2f}{episode} | {row['mean_eu_mean']:.2f} | "
            f"{row['mean_au']:.2f} | {shifts} |"
        )
        if control:
            low, high = row["id-control"]["eu_cvar_interval"]
            line += f" {row['id-control']['eu_cvar']:.2f} ({low:.2f}-{high:.2f}) | {row['test-vs-train']['eu_cvar']:.2f} |"
        lines.append(line)
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("settings", nargs="*", help=f"some of {list(SETTINGS)} (and 'shipped' with learner states)")
    parser.add_argument("--states", choices=("expert", "learner"), default="expert", help="whose episodes (see above)")
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--seed", type=int, default=0, help="of the fit; a row of another seed is named SETTING@seedN")
    parser.add_argument("--train-episodes", type=int, default=150, help="expert: in all; learner: per task")
    parser.add_argument("--test-episodes", type=int, default=30, help="expert: in all; learner: per task")
    parser.add_argument("--shifted-episodes", type=int, default=30, help="expert: in all; learner: per task")
    parser.add_argument(
        "--data", type=Path, default=None, help="cache (.npz); default benchmarks/results/sigma_screen_{states}.npz"
    )
    parser.add_argument("--references", action="store_true", help="also score knn novelty and a classifier (learner states)")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    known = [*SETTINGS, "shipped"] if args.states == "learner" else list(SETTINGS)
    unknown = set(args.settings) - set(known)
    if unknown:
        parser.error(f"unknown settings {sorted(unknown)}, expected some of {known}")
    th.set_num_threads(1)
    register_envs()
    path = args.data or Path(f"benchmarks/results/sigma_screen_{args.states}.npz")
    data = screen_data(path, args.states, args.train_episodes, args.test_episodes, args.shifted_episodes)
    print({name: len(part["obs"]) for name, part in data.items()}, flush=True)
    if "episode" in data["test"]:
        print(
            "identical to ID:",
            {s: round(twin_share(data["test"], data[s]), 3) for s in ("id-control", *SCREEN_SHIFTS) if s in data},
        )
    results: dict[str, dict] = json.loads(args.out.read_text()) if args.out.exists() else {}
    if args.references:
        results["references"] = references(data)
        print({name: row for name, row in results["references"].items() if name != "knn_interval"}, flush=True)
        args.out.write_text(json.dumps(results, indent=1))
    for name in args.settings or ([] if args.references else known):
        row = name if args.seed == 0 else f"{name}@seed{args.seed}"
        results[row] = fit_and_score(None if name == "shipped" else SETTINGS[name], data, args.steps, seed=args.seed)
        print(row, {k: round(v, 3) for k, v in results[row].items() if k.startswith("mean_")}, flush=True)
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(results, indent=1))
    print(table({name: row for name, row in results.items() if name != "references"}))


if __name__ == "__main__":
    main()
