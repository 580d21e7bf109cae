"""Headless GIFs: ``record_episode`` (``python -m sb3_usdc``'s GIFs) draws the episode whatever ``SDL_VIDEODRIVER`` is."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image, ImageSequence

ROOT = Path(__file__).resolve().parents[1]
# unset: SDL probes x11 / wayland and falls back to offscreen; "": pygame reads it as "windows" (pygame.error);
# "dummy": highway-env's viewer disables its drawing (one blank frame); "x11": no display here (pygame.error)
DRIVERS = [None, "", "dummy", "x11"]
RECORD = """
import sys
from pathlib import Path

import numpy as np

from sb3_usdc.evaluate import make_test_env, record_episode


class Ahead:
    def predict(self, obs, deterministic=True):
        return np.array([0.5, 0.0], dtype=np.float32), None


env = make_test_env("right", "off", None, env_config={"duration": 2}, render_mode="rgb_array")
outcome, executed = record_episode(Ahead(), env, seed=0, path=Path(sys.argv[1]), every=2, size=200)
env.close()
print(outcome, len(executed))
"""


class Ahead:
    """Half throttle, no steering (SB3's ``predict``): the ego drives on, so that every frame differs."""

    def predict(self, obs: np.ndarray, deterministic: bool = True) -> tuple[np.ndarray, None]:
        return np.array([0.5, 0.0], dtype=np.float32), None


def headless_env(driver: str | None) -> dict[str, str]:
    """This process's environment without a display, ``SDL_VIDEODRIVER`` set to ``driver`` (None: unset)."""
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY", "SDL_VIDEODRIVER")}
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])])
    if driver is not None:
        env["SDL_VIDEODRIVER"] = driver
    return env


def gif_frames(path: Path) -> list[np.ndarray]:
    """The frames of an animated GIF as RGB arrays."""
    with Image.open(path) as gif:
        return [np.asarray(frame.convert("RGB")) for frame in ImageSequence.Iterator(gif)]


def assert_shows_an_episode(path: Path, n_frames: int) -> None:
    """The GIF has ``n_frames`` frames, all different, each drawn (many colours: road, markings, vehicles)."""
    frames = gif_frames(path)
    assert len(frames) == n_frames
    assert len({frame.tobytes() for frame in frames}) == n_frames  # the ego moves: no two frames alike
    for frame in frames:
        assert len(np.unique(frame.reshape(-1, 3), axis=0)) > 50


@pytest.mark.parametrize("driver", DRIVERS, ids=["unset", "empty", "dummy", "x11"])
def test_record_episode_draws_headless_under_any_video_driver(tmp_path, driver):
    gif = tmp_path / "episode.gif"
    result = subprocess.run(
        [sys.executable, "-c", RECORD, str(gif)],
        cwd=tmp_path,
        env=headless_env(driver),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.split() == ["frozen", "20"]  # 2 s at 10 Hz, not yet through the junction
    assert_shows_an_episode(gif, 11)  # the reset frame and every second step
    assert "XDG_RUNTIME_DIR" not in result.stderr  # SDL probes no display server


def test_record_episode_restores_sdl_videodriver(tmp_path, monkeypatch):
    from sb3_usdc.evaluate import make_test_env, record_episode

    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    env = make_test_env("right", "off", None, env_config={"duration": 0.5}, render_mode="rgb_array")
    record_episode(Ahead(), env, seed=0, path=tmp_path / "e.gif", size=64)
    env.close()
    assert os.environ["SDL_VIDEODRIVER"] == "dummy"
    assert_shows_an_episode(tmp_path / "e.gif", 6)


def test_record_episode_refuses_blank_frames(tmp_path, monkeypatch):
    from sb3_usdc.evaluate import RenderingError, make_test_env, record_episode

    env = make_test_env("right", "off", None, env_config={"duration": 0.5}, render_mode="rgb_array")
    monkeypatch.setattr(env.unwrapped, "render", lambda: np.zeros((600, 600, 3), dtype=np.uint8))  # draws nothing
    with pytest.raises(RenderingError, match="blank frame"):
        record_episode(Ahead(), env, seed=0, path=tmp_path / "e.gif")
    env.close()
    assert not (tmp_path / "e.gif").exists()


def test_record_episode_turns_pygame_errors_into_rendering_errors(tmp_path, monkeypatch):
    import pygame

    from sb3_usdc.evaluate import RenderingError, make_test_env, record_episode

    def no_video(*args, **kwargs):
        raise pygame.error("no video device")

    monkeypatch.setattr(pygame.display, "init", no_video)
    env = make_test_env("right", "off", None, env_config={"duration": 0.5}, render_mode="rgb_array")
    with pytest.raises(RenderingError, match="no video device"):
        record_episode(Ahead(), env, seed=0, path=tmp_path / "e.gif")
    env.close()


def test_main_job_skips_the_gifs_with_one_line_when_rendering_fails(tmp_path, capsys, monkeypatch):
    import gymnasium as gym

    import sb3_usdc.__main__ as main_job
    from sb3_usdc import USDC
    from sb3_usdc.evaluate import RenderingError

    def cannot_render(*args, **kwargs):
        raise RenderingError("pygame cannot draw the environment headless: no video device")

    monkeypatch.setattr(main_job, "record_episode", cannot_render)
    model = USDC("MlpPolicy", gym.make("sb3_usdc/Intersection-v0"), policy_kwargs=dict(net_arch=[8]), n_quantiles=4)
    model.save(tmp_path / "tiny.zip")
    main_job.main(["--model", str(tmp_path / "tiny.zip"), "--episodes", "1", "--out", str(tmp_path / "out")])
    printed = capsys.readouterr()
    assert [line for line in printed.err.splitlines() if "GIF" in line] == [
        "GIFs skipped: pygame cannot draw the environment headless: no video device"
    ]
    assert "| MEAN | ours: USDC (tiny.zip) |" in printed.out and (tmp_path / "out" / "table.csv").is_file()
    assert not list((tmp_path / "out").glob("*.gif"))
