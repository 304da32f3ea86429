from __future__ import annotations

import os

import numpy as np
import pytest

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("XDG_RUNTIME_DIR", "/tmp")


def draw_scene(h: int = 100, w: int = 150, cart_x: float = 75.0, pole_dx: float = 0.0, scale: int = 4) -> np.ndarray:
    """A cart-pole-like frame drawn anti-aliased at `scale`x and resized down (INTER_AREA)."""
    import cv2

    big = np.full((h * scale, w * scale, 3), 255, np.uint8)
    cx = int(round(cart_x * scale))
    cv2.line(big, (0, 300), (w * scale, 300), (0, 0, 0), 1)
    cv2.rectangle(big, (cx - 25, 285), (cx + 25, 315), (0, 0, 0), -1)
    top = (int(round(cx + pole_dx * scale)), 160)
    cv2.line(big, (cx, 292), top, (202, 152, 101), 10, lineType=cv2.LINE_AA)
    return cv2.resize(big, (w, h), interpolation=cv2.INTER_AREA)


@pytest.fixture(autouse=True, scope="session")
def _sb3_logs(tmp_path_factory):
    """stable-baselines3 makes a log folder per ``learn`` (``/tmp/SB3-<date>`` unless
    ``SB3_LOGDIR`` is set): the tests' go under pytest's own temporary folder."""
    os.environ.setdefault("SB3_LOGDIR", str(tmp_path_factory.mktemp("sb3")))


@pytest.fixture
def scene():
    return draw_scene
