"""
Why a learner without expert data settles on waiting (issue 18, item 1): the cheap instruments of one short run.

Pure-DSAC (``hyperparams/pure_dsac.yml``: DSAC, MlpPolicy [256, 256], 2 x 32 quantiles, gamma 0.99, lr 3e-4, batch
256, 5,000 random steps, one update per step) trains from scratch on the default intersection (5 Hz, random tasks),
no expert data in any form. Every ``--every`` steps it records, on a fixed set of probe states (the rule-based
expert's own states, every 5th step of ``--probe-episodes`` episodes before it reaches the box exit; the expert only
picks the states, nothing of it reaches the learner):

* the entropy coefficient ``alpha``;
* the actor's Gaussian (before the tanh) at the probe states: mean and standard deviation of each action component,
  and the share of its mean actions that brake (``a_lon < 0``);
* the critics' value (mean over both critics' quantiles) of **go** (the expert's action in that state) against
  **wait** (full braking, steering straight) and against the actor's own mean action: the share of probe states
  where go is worth more than wait, and the mean gap.

The monitor (``arrived``, ``crashed``, ``offroad`` per episode) gives the outcome shares per block of episodes, and
how many of the collisions left the road. ``--ent-coef``, ``--target-entropy``, ``--learning-starts`` and
``--env-config`` change one thing for a lever's probe. Usage (one core, ~12 min for 25,000 steps)::

    OMP_NUM_THREADS=1 python -m benchmarks.scratch_diagnosis --steps 25000 --every 2500 --out docs/results/scratch/diagnosis
    OMP_NUM_THREADS=1 python -m benchmarks.scratch_diagnosis --env-config '{"steering_range": [-0.45, 0.45]}' --out ...
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pandas as pd
import torch as th
import yaml
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.monitor import Monitor

from sb3_usdc.baselines import HYPERPARAMS
from sb3_usdc.dsac import DSAC
from sb3_usdc.envs import ENV_ID, register_envs
from sb3_usdc.envs.drivers import RuleBasedExpert

WAIT = np.array([-1.0, 0.0], dtype=np.float32)
"""The "wait" action (normalised): full braking, steering straight."""


def probe_states(episodes: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """The rule-based expert's observations and (normalised) actions, every 5th step before its rear leaves the box."""
    env = gym.make(ENV_ID)
    observations, actions = [], []
    for episode in range(episodes):
        obs, _ = env.reset(seed=seed + episode)
        expert = RuleBasedExpert(env)
        done, k = False, 0
        while not done:
            action, _ = expert.predict(obs, deterministic=True)
            base = env.unwrapped
            path = base.junction.paths[base.vehicle.route_key]
            inside = path.project(base.vehicle.position[None])[0][0] < path.box_exit
            if k % 5 == 0 and inside:
                observations.append(obs)
                actions.append(np.asarray(action, dtype=np.float32))
            obs, _, terminated, truncated, _ = env.step(action)
            done, k = terminated or truncated, k + 1
    env.close()
    return np.asarray(observations, dtype=np.float32), np.asarray(actions, dtype=np.float32)


class ProbeCallback(BaseCallback):
    """Every ``every`` steps, the instruments of the module docstring on the probe states."""

    def __init__(self, observations: np.ndarray, go: np.ndarray, every: int) -> None:
        super().__init__()
        self.observations, self.go, self.every = observations, go, every
        self.records: list[dict[str, Any]] = []

    def _value(self, actions: np.ndarray) -> np.ndarray:
        obs = th.as_tensor(self.observations)
        with th.no_grad():
            return self.model.critic(obs, th.as_tensor(actions)).mean(dim=(1, 2)).numpy()

    def _on_step(self) -> bool:
        if self.num_timesteps % self.every:
            return True
        with th.no_grad():
            mean, log_std, _ = self.model.actor.get_action_dist_params(th.as_tensor(self.observations))
        mean, std = mean.numpy(), log_std.exp().numpy()
        own = np.tanh(mean)
        go, wait, policy = self._value(self.go), self._value(np.repeat(WAIT[None], len(self.go), 0)), self._value(own)
        alpha = float(self.model.log_ent_coef.exp().item()) if self.model.log_ent_coef is not None else float("nan")
        record = {
            "steps": self.num_timesteps,
            "episodes": int(self.model._episode_num),
            "alpha": alpha,
            "mean_action": mean.mean(axis=0).round(3).tolist(),
            "std_action": std.mean(axis=0).round(3).tolist(),
            "policy_brakes": float((own[:, 0] < 0).mean()),
            "q_go": float(go.mean()),
            "q_wait": float(wait.mean()),
            "q_policy": float(policy.mean()),
            "go_beats_wait": float((go > wait).mean()),
            "policy_beats_wait": float((policy > wait).mean()),
        }
        self.records.append(record)
        print(json.dumps(record), flush=True)
        return True


def outcome_blocks(monitor: Path, block: int) -> list[dict[str, Any]]:
    """Outcome shares per ``block`` episodes of an SB3 monitor file with ``arrived`` / ``crashed`` / ``offroad``."""
    frame = pd.read_csv(monitor, skiprows=1)
    rows = []
    for start in range(0, len(frame), block):
        part = frame.iloc[start : start + block]
        crashed = part["crashed"].astype(bool)
        rows.append(
            {
                "episodes": f"{start}-{start + len(part) - 1}",
                "success": round(float(part["arrived"].astype(bool).mean()), 3),
                "frozen": round(float((~crashed & ~part["arrived"].astype(bool)).mean()), 3),
                "collision": round(float(crashed.mean()), 3),
                "off_road_share_of_collisions": round(float(part["offroad"].astype(bool)[crashed].mean()), 3)
                if crashed.any()
                else None,
                "mean_length": round(float(part["l"].mean()), 1),
                "mean_return": round(float(part["r"].mean()), 1),
            }
        )
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=25_000)
    parser.add_argument("--every", type=int, default=2_500)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--probe-episodes", type=int, default=20)
    parser.add_argument("--block", type=int, default=50, help="episodes per block of the outcome table")
    parser.add_argument("--out", type=Path, required=True, help="folder for monitor.csv and diagnosis.json")
    parser.add_argument("--ent-coef", default="auto", help="DSAC ent_coef (a lever: e.g. auto_0.1, the initial alpha)")
    parser.add_argument("--target-entropy", default="auto", help="DSAC target_entropy (a lever: auto is -2)")
    parser.add_argument("--learning-starts", type=int, default=None, help="random steps (a lever; the YAML's 5,000)")
    parser.add_argument("--env-config", type=json.loads, default={}, help="environment config (JSON), e.g. a lever")
    args = parser.parse_args()
    th.set_num_threads(1)
    register_envs()
    args.out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    observations, go = probe_states(args.probe_episodes, 70_000)
    print(f"{len(observations)} probe states in {time.perf_counter() - start:.0f} s", flush=True)
    conf = yaml.safe_load((HYPERPARAMS / "pure_dsac.yml").read_text())[ENV_ID]
    keys = ("arrived", "crashed", "offroad")
    env = Monitor(gym.make(ENV_ID, config=args.env_config), str(args.out / "monitor.csv"), info_keywords=keys)
    # the YAML's hyperparameters as rl-zoo3 reads them (policy_kwargs a Python expression), then the probe's flags
    hyperparameters = {k: v for k, v in conf.items() if k not in ("policy", "n_timesteps", "monitor_kwargs")}
    hyperparameters["policy_kwargs"] = eval(hyperparameters["policy_kwargs"], {"dict": dict})
    hyperparameters["ent_coef"] = args.ent_coef
    hyperparameters["target_entropy"] = args.target_entropy if args.target_entropy == "auto" else float(args.target_entropy)
    if args.learning_starts is not None:
        hyperparameters["learning_starts"] = args.learning_starts
    model = DSAC(conf["policy"], env, seed=args.seed, **hyperparameters)
    probe = ProbeCallback(observations, go, args.every)
    model.learn(args.steps, callback=probe)
    env.close()
    result = {
        "args": {k: str(v) for k, v in vars(args).items()},
        "probe_states": len(observations),
        "records": probe.records,
        "outcomes": outcome_blocks(args.out / "monitor.csv", args.block),
        "seconds": round(time.perf_counter() - start, 1),
    }
    (args.out / "diagnosis.json").write_text(json.dumps(result, indent=1))
    for row in result["outcomes"]:
        print(json.dumps(row))


if __name__ == "__main__":
    main()
