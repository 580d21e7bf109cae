"""Headless rendering of the intersection: highway-env's viewer on SDL's ``offscreen`` video driver."""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager


@contextmanager
def offscreen_video_driver() -> Iterator[None]:
    """
    Within the block, pygame's display opens on SDL's ``offscreen`` video driver, whatever ``SDL_VIDEODRIVER`` says.

    The first ``render()`` of a highway-env environment makes its viewer, which initialises pygame's display even
    with ``render_mode="rgb_array"``, where it only draws on in-memory surfaces. That fails when ``SDL_VIDEODRIVER``
    names no usable driver (``x11`` without a display; ``""``, which pygame-ce reads as ``windows``), and under
    ``SDL_VIDEODRIVER=dummy`` the viewer disables its drawing: every frame is one blank colour. SDL's ``offscreen``
    driver needs no display, and highway-env draws under it. The variable is restored on leaving the block.
    """
    previous = os.environ.get("SDL_VIDEODRIVER")
    os.environ["SDL_VIDEODRIVER"] = "offscreen"
    try:
        yield
    finally:
        if previous is None:
            del os.environ["SDL_VIDEODRIVER"]
        else:
            os.environ["SDL_VIDEODRIVER"] = previous
