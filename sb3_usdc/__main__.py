"""The main job on its embedded defaults: ``python -m sb3_usdc``.

Evaluates the shipped USDC model (``sb3_usdc/data/usdc_intersection.zip``: the paper's AttentionPolicy, 5 critics,
trained without the filter for 80k steps / 1,800 episodes with 200 episodes of expert demonstrations mixed into every
batch, ours, not the paper's; ``docs/results/levers/README.md``) on the unsignalized intersection's three tasks (policy at
10 Hz, the HOCBF safety filter in ``usdc`` mode), prints the paper's Table I rows for it beside the paper's own USDC
row, writes every episode (CSV / JSON) and one GIF per task under ``--out``. Under a minute on one CPU core.

``--train`` trains a USDC model from scratch instead (a short run, ``--steps`` at 5 Hz) with the from-scratch recipe of
``hyperparams/usdc.yml`` but a smaller network: behind the filter in ``usdc`` mode without the critic vote, wired to
the model by :class:`~sb3_usdc.safety.SafetyFilterCallback`, with :class:`~sb3_usdc.safety.InterventionCost` and the
policy's own action stored; saves it and evaluates that one behind the same filter: a smoke run, not a trained agent
(``docs/results/`` has real budgets; ``docs/results/scratch/README.md``, "Lever (g)", the recipe's).
"""

from __future__ import annotations

import argparse
import sys
import time
from importlib import resources
from pathlib import Path

import gymnasium as gym
import torch as th
from stable_baselines3.common.monitor import Monitor

from sb3_usdc import USDC
from sb3_usdc.envs import ENV_ID, TASKS, register_envs
from sb3_usdc.evaluate import RenderingError, evaluate_model, make_test_env, record_episode
from sb3_usdc.metrics import PAPER_TABLE_I, aggregate_seeds, format_table, table_rows, write_results
from sb3_usdc.safety import HOCBFSafetyFilter, InterventionCost, SafetyFilterCallback

SHIPPED_MODEL = "usdc_intersection.zip"
"""The shipped model's file name in the package's ``data`` folder."""
TRAINING_FILTER = {"vote": False}
"""``--train``'s filter arguments besides ``mode="usdc"`` (the recipe of ``hyperparams/usdc.yml``), at test too."""


def shipped_model_path() -> Path:
    """Path of the USDC model shipped with the package."""
    path = Path(str(resources.files("sb3_usdc") / "data" / SHIPPED_MODEL))
    if not path.is_file():
        raise FileNotFoundError(f"the shipped model {path} is missing: reinstall sb3-usdc, or pass --model / --train")
    return path


def train(steps: int, seed: int, out: Path) -> Path:
    """A short USDC training behind the filter with the intervention cost (5 Hz, random tasks); returns the saved zip."""
    env = Monitor(gym.make(ENV_ID, config={"task": "random", "policy_frequency": 5}))
    env = InterventionCost(HOCBFSafetyFilter(env, mode="usdc", **TRAINING_FILTER), weight=0.5)
    model = USDC(
        "MlpPolicy",
        env,
        learning_starts=min(1000, steps // 2),
        batch_size=128,
        buffer_size=100_000,
        policy_kwargs=dict(net_arch=[128, 128]),
        store_executed_action=False,
        seed=seed,
    )
    start = time.perf_counter()
    model.learn(total_timesteps=steps, callback=SafetyFilterCallback(), progress_bar=True)
    path = out / "usdc_intersection.zip"
    out.mkdir(parents=True, exist_ok=True)
    model.save(path)
    print(f"trained {steps} steps in {(time.perf_counter() - start) / 60:.1f} min, saved {path}")
    return path


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", type=Path, default=None, help="a USDC zip to evaluate (default: the shipped model)")
    parser.add_argument("--train", action="store_true", help="train a model from scratch first and evaluate that one")
    parser.add_argument("--steps", type=int, default=5000, help="training environment steps with --train (5 Hz)")
    parser.add_argument("--episodes", type=int, default=10, help="test episodes per task (10 Hz)")
    parser.add_argument("--filter-mode", default="usdc", choices=["usdc", "direct", "off"], help="safety filter at test")
    parser.add_argument("--seed", type=int, default=0, help="training seed (--train)")
    parser.add_argument("--out", type=Path, default=Path("runs/main_job"), help="folder of the results and GIFs")
    parser.add_argument("--no-gif", action="store_true", help="do not render the GIFs")
    parser.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch threads (default 1: small networks gain little from more, and extra threads spin against other "
        "processes on a loaded machine; use more only on idle cores)",
    )
    args = parser.parse_args(argv)
    if args.train and args.model is not None:
        parser.error("--train and --model exclude each other")
    th.set_num_threads(args.threads)
    register_envs()

    path = train(args.steps, args.seed, args.out) if args.train else (args.model or shipped_model_path())
    model = USDC.load(path, device="cpu", buffer_size=1)
    filter_config = TRAINING_FILTER if args.train else None
    filter_text = f"{args.filter_mode} {filter_config}" if filter_config else args.filter_mode
    print(f"evaluating {path}: {args.episodes} episodes per task, 10 Hz, filter {filter_text}")
    start = time.perf_counter()
    results = evaluate_model(model, args.episodes, seed=10_000, filter_mode=args.filter_mode, filter_config=filter_config)
    name = f"ours: USDC ({'trained here, ' + str(args.steps) + ' steps' if args.train else path.name})"
    table = aggregate_seeds([table_rows(results)])
    write_results(args.out / "table", {str(path): results}, {"name": name, "n_seeds": 1, "table": table})
    print(format_table({name: table, "paper: USDC": PAPER_TABLE_I["USDC"]}, {name: 1, "paper: USDC": 1}))
    print(f"{len(results)} episodes in {(time.perf_counter() - start) / 60:.1f} min; every episode in {args.out}/table.csv")
    if not args.no_gif:
        for task in TASKS:
            env = make_test_env(task, args.filter_mode, model, render_mode="rgb_array", filter_config=filter_config)
            gif = args.out / f"episode_{task}.gif"
            try:
                outcome, executed = record_episode(model, env, seed=10_000, path=gif, every=2)
            except RenderingError as error:
                print(f"GIFs skipped: {error}", file=sys.stderr)
                break
            finally:
                env.close()
            share = sum(label.startswith("cbf") for label in executed) / max(len(executed), 1)
            print(f"{gif}: {task}, {outcome}, {len(executed)} steps, filter's action executed in {share:.0%} of them")


if __name__ == "__main__":
    main()
