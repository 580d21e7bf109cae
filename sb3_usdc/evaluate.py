"""``python -m sb3_usdc.evaluate``: the paper's Table I for our own trained models.

Loads one zip per training seed, runs ``--episodes`` test episodes per task (default 200, policy at 10 Hz as in the
paper) with the chosen safety-filter mode and prints SR / FR / CR / AER / AEV per task and their MEAN, aggregated
over seeds; writes every episode as CSV and the table as JSON. Episode ``i`` of every task is reset with seed
``--seed + i``: the same zip, mode and seed give the same table. ``--table a.json b.json`` prints one table from
several earlier evaluations (e.g. all five methods).

Examples::

    python -m sb3_usdc.evaluate runs/usdc_s0.zip runs/usdc_s1.zip --algo usdc --filter-mode usdc --name USDC
    python -m sb3_usdc.evaluate runs/usdc_s0.zip --algo usdc --filter-mode direct --name Dir-CBF
    python -m sb3_usdc.evaluate --table docs/results/*.json
    python -m sb3_usdc.evaluate --policy expert --out runs/expert   # the rule-based expert row (not in the paper)

``--policy expert`` (``sb3_usdc.envs.drivers.RuleBasedExpert``) and ``--policy never-yield`` (a lane follower at 8 m/s
that never yields, ``sb3_usdc.envs.drivers.LaneFollower``) evaluate scripted drivers instead of zips, with the filter in
``off`` or ``direct`` mode.
"""

from __future__ import annotations

import argparse
import json
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from tqdm.auto import tqdm

from sb3_usdc.envs import ENV_ID, TASKS, register_envs
from sb3_usdc.envs.drivers import DRIVERS
from sb3_usdc.metrics import EpisodeResult, aggregate_seeds, episode_outcome, format_table, table_rows, write_results
from sb3_usdc.safety.wrapper import MODES
from sb3_usdc.zoo import ALGORITHMS

SCRIPTED_POLICIES = {
    "expert": ("Rule-based expert (not in the paper)", DRIVERS["expert"]),
    "never-yield": ("Never-yield lane follower (not in the paper)", DRIVERS["never-yield"]),
}


def make_test_env(
    task: str,
    filter_mode: str,
    model: Any,
    env_config: dict | None = None,
    render_mode: str | None = None,
    filter_config: dict | None = None,
) -> gym.Env:
    """
    The intersection at the test policy frequency (10 Hz) for one task, behind the safety filter if asked
    (``filter_config``: keyword arguments of :class:`~sb3_usdc.safety.HOCBFSafetyFilter`, e.g. ``{"vote": False}``).
    """
    register_envs()
    env = gym.make(ENV_ID, config={"policy_frequency": 10, **(env_config or {}), "task": task}, render_mode=render_mode)
    if filter_mode == "off":
        return env
    from sb3_usdc.safety import HOCBFSafetyFilter, attach_model

    env = HOCBFSafetyFilter(env, mode=filter_mode, **(filter_config or {}))
    if filter_mode == "usdc":
        attach_model(env, model)
        if env.vote and getattr(model, "store_executed_action", True) is False:
            warnings.warn(
                "this model stored its own action u_RL in training, so its critics value requests, and the vote (E31) "
                'then lets u_RL through unfiltered (docs/results/scratch/README.md, "Lever (g)"); test it behind the '
                "filter it was trained behind, e.g. --filter-config '{\"vote\": false}'",
                UserWarning,
                stacklevel=2,
            )
    return env


def run_episode(model: Any, env: gym.Env, seed: int, task: str) -> EpisodeResult:
    """One deterministic test episode."""
    obs, info = env.reset(seed=seed)
    total, speeds, done, length, interventions = 0.0, [], False, 0, 0
    while not done:
        action, _ = model.predict(obs, deterministic=True)
        obs, reward, terminated, truncated, info = env.step(action)
        total += float(reward)
        speeds.append(float(info["speed"]))
        length += 1
        interventions += bool(info.get("safety", {}).get("intervened", False))
        done = terminated or truncated
    return EpisodeResult(task, episode_outcome(info), total, float(np.mean(speeds)), length, seed, interventions)


def evaluate_model(
    model: Any,
    episodes: int,
    seed: int,
    filter_mode: str,
    tasks: tuple[str, ...] = TASKS,
    env_config: dict | None = None,
    progress: bool = True,
    make_policy: Callable[[gym.Env], Any] | None = None,
    filter_config: dict | None = None,
) -> list[EpisodeResult]:
    """
    ``episodes`` test episodes of every task (episode ``i`` reset with ``seed + i``).

    :param make_policy: builds the acting policy from each task's environment (a scripted driver bound to it);
        None acts with ``model``
    :param filter_config: keyword arguments of the safety filter (:func:`make_test_env`)
    """
    results = []
    bar = tqdm(total=episodes * len(tasks), disable=not progress, desc="episodes")
    for task in tasks:
        env = make_test_env(task, filter_mode, model, env_config, filter_config=filter_config)
        policy = make_policy(env) if make_policy is not None else model
        for i in range(episodes):
            results.append(run_episode(policy, env, seed + i, task))
            bar.update()
        env.close()
    bar.close()
    return results


class RenderingError(RuntimeError):
    """highway-env could not draw the environment headless (pygame failed, or the frames came out blank)."""


def record_episode(policy: Any, env: gym.Env, seed: int, path: Path, every: int = 1, size: int = 300) -> tuple[str, list[str]]:
    """
    Run one deterministic episode in ``env`` (made with ``render_mode="rgb_array"``) and write it as an animated GIF.

    Draws headless whatever ``SDL_VIDEODRIVER`` says (the environment's viewer opens on SDL's ``offscreen`` driver:
    :func:`~sb3_usdc.envs.rendering.offscreen_video_driver`).

    :param policy: anything with SB3's ``predict``
    :param env: the test environment (behind the safety filter or not)
    :param seed: its reset seed
    :param path: the GIF's path (folders are created)
    :param every: keep every ``every``-th frame (the GIF plays at the policy rate divided by ``every``)
    :param size: width and height of the frames (pixels)
    :return: the episode's outcome and, per step, which action was executed (``info["safety"]["executed"]`` behind
        the filter: ``rl``, ``cbf``, ...; ``rl`` without it)
    :raises RenderingError: when pygame cannot draw, or a frame is one blank colour (no GIF is written)
    """
    import pygame
    from PIL import Image

    obs, info = env.reset(seed=seed)
    try:
        frames = [env.render()]  # the first render() makes highway-env's viewer
    except pygame.error as error:
        raise RenderingError(f"pygame cannot draw the environment headless: {error}") from error
    executed, done = [], False
    while not done:
        action, _ = policy.predict(obs, deterministic=True)
        obs, _, terminated, truncated, info = env.step(action)
        done = terminated or truncated
        executed.append(info["safety"]["executed"] if "safety" in info else "rl")
        if len(executed) % every == 0 or done:
            frames.append(env.render())
    if any((frame == frame[0, 0]).all() for frame in frames):
        raise RenderingError(
            "the environment rendered a blank frame (one colour): a viewer that draws nothing, e.g. highway-env's "
            "under SDL_VIDEODRIVER=dummy (the intersection makes its viewer on SDL's offscreen driver)"
        )
    images = [Image.fromarray(frame).resize((size, size)) for frame in frames]
    path.parent.mkdir(parents=True, exist_ok=True)
    fps = env.unwrapped.config["policy_frequency"] / every
    images[0].save(path, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
    return episode_outcome(info), executed


def load_model(path: str, algo: str) -> Any:
    """Load a zip with the named algorithm, with a one-transition replay buffer (nothing to train)."""
    if algo not in ALGORITHMS:
        raise ValueError(f"--algo must be one of {sorted(ALGORITHMS)}, got {algo!r}")
    return ALGORITHMS[algo].load(path, device="cpu", buffer_size=1)


def evaluation_record(
    name: str,
    runs: dict[str, list[EpisodeResult]],
    policy: str,
    filter_mode: str,
    episodes: int,
    seed: int,
    tasks: tuple[str, ...] = TASKS,
) -> dict[str, Any]:
    """
    The JSON record of an evaluation, one seed per run: what ``--table`` reads.

    :param name: the method's name in the table
    :param runs: ``{zip (or scripted policy): its test episodes}``, one entry per training seed
    :param policy: the algorithm (``usdc``, ``dsac``) or the scripted driver's name
    :param filter_mode: the safety filter's mode at test
    :param episodes: test episodes per task
    :param seed: reset seed of the first episode of every task
    :param tasks: the tasks evaluated
    :return: the settings, ``table`` (:func:`~sb3_usdc.metrics.aggregate_seeds`) and ``per_seed`` (one
        :func:`~sb3_usdc.metrics.table_rows` per run)
    """
    per_seed = [table_rows(results) for results in runs.values()]
    return {
        "name": name,
        "n_seeds": len(runs),
        "models": list(runs),
        "algo": policy,
        "filter_mode": filter_mode,
        "episodes_per_task": episodes,
        "seed": seed,
        "tasks": list(tasks),
        "table": aggregate_seeds(per_seed),
        "per_seed": per_seed,
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("models", nargs="*", help="one zip per training seed")
    parser.add_argument(
        "--policy", default="model", choices=["model", *SCRIPTED_POLICIES], help="evaluate the zips, or a scripted driver"
    )
    parser.add_argument("--algo", default="usdc", choices=sorted(ALGORITHMS))
    parser.add_argument("--filter-mode", default="off", choices=MODES)
    parser.add_argument("--name", default=None, help="method name in the table (default: algo and mode)")
    parser.add_argument("--episodes", type=int, default=200, help="test episodes per task")
    parser.add_argument("--tasks", nargs="+", default=list(TASKS), choices=TASKS)
    parser.add_argument("--seed", type=int, default=10_000, help="reset seed of the first episode of every task")
    parser.add_argument("--env-config", type=json.loads, default=None, help="JSON dict of extra env config")
    parser.add_argument(
        "--filter-config", type=json.loads, default=None, help='JSON dict of HOCBFSafetyFilter arguments, e.g. {"vote": false}'
    )
    parser.add_argument("--out", type=Path, default=None, help="output stem for .csv/.json (default: next to the model)")
    parser.add_argument("--table", nargs="+", type=Path, default=None, help="print one table from earlier JSON results")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)

    if args.table:
        merged: dict[str, Any] = {}
        seeds: dict[str, int] = {}
        for path in args.table:
            data = json.loads(path.read_text())
            merged[data["name"]] = data["table"]
            seeds[data["name"]] = data["n_seeds"]
        print(format_table(merged, seeds))
        return
    if args.episodes < 1:
        parser.error("--episodes must be >= 1")

    def run(model: Any, make_policy: Callable[[gym.Env], Any] | None = None) -> list[EpisodeResult]:
        """The test episodes the arguments ask for, acted by ``model`` (or by ``make_policy``'s driver)."""
        return evaluate_model(
            model,
            args.episodes,
            args.seed,
            args.filter_mode,
            tuple(args.tasks),
            args.env_config,
            not args.no_progress,
            make_policy=make_policy,
            filter_config=args.filter_config,
        )

    if args.policy != "model":
        if args.models or args.filter_mode == "usdc":
            parser.error(f"--policy {args.policy} takes no zips and filter mode off or direct")
        label, driver = SCRIPTED_POLICIES[args.policy]
        name = args.name or (label if args.filter_mode == "off" else f"{label}, filter {args.filter_mode}")
        episodes = {args.policy: run(None, make_policy=driver)}
        out = args.out or Path(f"{args.policy}_eval_{args.filter_mode}")
    elif not args.models:
        parser.error("give model zips to evaluate, or --table JSON files, or --policy expert")
    else:
        name = args.name or f"{args.algo} (filter {args.filter_mode})"
        episodes = {path: run(load_model(path, args.algo)) for path in args.models}
        out = args.out or Path(args.models[0]).with_suffix("").with_name(
            f"{Path(args.models[0]).stem}_eval_{args.filter_mode}"
        )
    policy = args.algo if args.policy == "model" else args.policy
    record = evaluation_record(name, episodes, policy, args.filter_mode, args.episodes, args.seed, tuple(args.tasks))
    if args.filter_config:
        record["filter_config"] = args.filter_config
    csv_path, json_path = write_results(out, episodes, record)
    print(format_table({name: record["table"]}, {name: record["n_seeds"]}))
    print(f"\nepisodes: {csv_path}\ntable: {json_path}")


if __name__ == "__main__":
    main()
