"""Render one test episode of a trained USDC model behind the safety filter: a GIF with the ego's three circles drawn
(green: the RL action was executed, orange: the filtered one), and the uncertainty timeline as PNG (the paper's case
study: RL / CBF / executed actions and sigma_EU, sigma_AU, sigma_JU).

    python examples/render_episode.py runs/usdc_intersection.zip --task left --seed 0 --out runs/episode
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from sb3_usdc import USDC
from sb3_usdc.evaluate import make_test_env
from sb3_usdc.plots import plot_uncertainty_timeline


def draw_ego_circles(frame: np.ndarray, env, executed: str) -> Image.Image:
    """The frame with the ego envelope of the scene (``Scene.ego_circle_centers``) drawn on it."""
    image = Image.fromarray(frame)
    surface = env.unwrapped.viewer.sim_surface
    scene = env.unwrapped.scene()
    draw = ImageDraw.Draw(image)
    radius = surface.pix(scene.ego_radius)
    colour = (40, 200, 40) if executed == "rl" else (255, 140, 0)
    for x, y in scene.ego_circle_centers():
        px, py = surface.pos2pix(x, y)
        draw.ellipse((px - radius, py - radius, px + radius, py + radius), outline=colour, width=2)
    return image


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("model", type=Path)
    parser.add_argument("--task", default="left", choices=["left", "straight", "right"])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--mode", default="usdc", choices=["usdc", "direct"])
    parser.add_argument("--out", type=Path, default=Path("runs/episode"))
    args = parser.parse_args()

    model = USDC.load(args.model, device="cpu", buffer_size=1)
    env = make_test_env(args.task, args.mode, model, render_mode="rgb_array")
    obs, _ = env.reset(seed=args.seed)
    frames, records, done = [], [], False
    while not done:
        action, _ = model.predict(obs, deterministic=True)
        previous_obs = obs
        obs, _, terminated, truncated, info = env.step(action)
        done = terminated or truncated
        report = info["safety"]
        estimate = model.predict_uncertainty(previous_obs[None], np.asarray(report["executed_action"])[None])
        records.append(
            {
                "rl_action": list(map(float, report["rl_action"])),
                "cbf_action": list(map(float, report["cbf_action"])),
                "executed_action": list(map(float, report["executed_action"])),
                "executed": report["executed"],
                "sigma_eu": float(estimate.sigma_eu[0]),
                "sigma_au": float(estimate.sigma_au[0]),
                "sigma_ju": float(estimate.sigma_ju[0]),
            }
        )
        frames.append(draw_ego_circles(env.render(), env, report["executed"]))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    dt = env.unwrapped.dt
    frames[0].save(args.out.with_suffix(".gif"), save_all=True, append_images=frames[1:], duration=int(1000 * dt), loop=0)
    args.out.with_suffix(".json").write_text(json.dumps(records))
    plot_uncertainty_timeline(records, args.out.with_name(args.out.name + "_timeline.png"), dt)
    outcome = "arrived" if info.get("arrived") else "crashed" if info.get("crashed") else "frozen"
    print(f"{len(frames)} steps, {outcome}; wrote {args.out.with_suffix('.gif')} and the timeline PNG")


if __name__ == "__main__":
    main()
