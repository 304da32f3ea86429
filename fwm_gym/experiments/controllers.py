"""Image-based controllers ``h(y) = u``: perception by segmentation, then a control law.

Each controller segments the frame with the world's colour segmenter, reads the centroids (and
finite-difference velocities from the previous frame), and applies a classic law. ``noise`` is
the probability of replacing the action by a random one: 0 gives mostly safe episodes, larger
values unsafe ones (the paper's safety-prediction datasets need both). Call ``reset()`` at the
start of each episode (the velocity estimates use the previous frame).

Example:
    >>> import gymnasium as gym, fwm_gym
    >>> env = gym.make("fwm/CartPolePixels-v0")
    >>> frame, _ = env.reset(seed=1)
    >>> CartPolePDController()(frame) in (0, 1)
    True
"""

from __future__ import annotations

import math
from typing import Any, ClassVar

import cv2
import numpy as np

from fwm_gym.pipeline.latent import centroids
from fwm_gym.pipeline.segment import ColorSegmenter, Segmentation
from fwm_gym.world.predicates import pole_angle
from fwm_gym.world.spec import WorldSpec, load_spec

__all__ = ["CartPolePDController", "LanderHeuristicController", "PoleLeanController", "RobotAvoidController", "SB3Controller"]


class _SegmentingController:
    """Segments each frame with the world's colour segmenter; ``noise`` randomises actions."""

    def __init__(self, world_spec: str | WorldSpec, noise: float, seed: int | None, n_actions: int):
        if not 0 <= noise <= 1:
            raise ValueError(f"Expected 0 <= noise <= 1, got {noise!r}")
        self.world_spec = load_spec(world_spec)
        self.segmenter = ColorSegmenter.from_spec(self.world_spec)
        self.noise = noise
        self.rng = np.random.default_rng(seed)
        self.n_actions = n_actions
        self.previous: dict[str, Any] | None = None

    def reset(self) -> None:
        """Forget the previous frame (call at the start of each episode)."""
        self.previous = None

    def _see(self, frame: np.ndarray) -> tuple[Segmentation, dict[str, tuple[float, float] | None]]:
        seg = self.segmenter.segment_frame(frame)
        return seg, centroids(seg)

    def _noisy(self, action: int) -> int:
        if self.noise and self.rng.random() < self.noise:
            return int(self.rng.integers(self.n_actions))
        return int(action)


class _CartPoleController(_SegmentingController):
    """Reads the pole's angle and the cart's position off the frame."""

    def __init__(self, world_spec: str | WorldSpec, noise: float, seed: int | None):
        super().__init__(world_spec, noise, seed, 2)
        self.pivot_dy = self.world_spec.safety.params.get("pivot_dy", 0.0)

    def _angle_and_cart(self, frame: np.ndarray) -> tuple[float, tuple[float, float]] | None:
        _, z = self._see(frame)
        cart, pole = z["cart"], z["pole"]
        if cart is None or pole is None:
            return None
        return pole_angle({"cart": cart, "pole": pole}, "cart", "pole", self.world_spec.frame_size, self.pivot_dy), cart


class PoleLeanController(_CartPoleController):
    """Cart pole, bang-bang: push towards the side the pole leans to."""

    def __init__(self, world_spec: str | WorldSpec = "cartpole", noise: float = 0.0, seed: int | None = None):
        super().__init__(world_spec, noise, seed)

    def __call__(self, frame: np.ndarray) -> int:
        seen = self._angle_and_cart(frame)
        if seen is None:
            return int(self.rng.integers(2))
        return self._noisy(int(seen[0] > 0))


class CartPolePDController(_CartPoleController):
    """Cart pole, state feedback on the segmented state: push right when
    ``k_theta * theta + k_omega * omega + k_x * x + k_v * v > 0`` (angle in rad, angular rate in
    rad per step, cart position and speed in frame widths and frame widths per step)."""

    def __init__(
        self,
        world_spec: str | WorldSpec = "cartpole_pymunk",
        noise: float = 0.0,
        seed: int | None = None,
        gains: tuple[float, float, float, float] = (1.0, 8.0, 0.05, 4.0),
    ):
        super().__init__(world_spec, noise, seed)
        self.gains = gains

    def __call__(self, frame: np.ndarray) -> int:
        seen = self._angle_and_cart(frame)
        if seen is None:
            return int(self.rng.integers(2))
        theta, cart = seen
        x = cart[0] / self.world_spec.frame_size[1] - 0.5
        prev = self.previous or {"theta": theta, "x": x}
        self.previous = {"theta": theta, "x": x}
        k_theta, k_omega, k_x, k_v = self.gains
        u = k_theta * theta + k_omega * (theta - prev["theta"]) + k_x * x + k_v * (x - prev["x"])
        return self._noisy(int(u > 0))


class LanderHeuristicController(_SegmentingController):
    """Gymnasium's lunar-lander heuristic on a state estimated from the frame.

    Position from the lander's centroid, attitude from the principal axis of its mask, rates by
    finite differences; the legs' ground contact cannot be seen reliably and is taken as none.
    """

    def __init__(
        self, world_spec: str | WorldSpec = "lunar_lander", noise: float = 0.0, seed: int | None = None, world_width: float = 20.0, fps: float = 50.0
    ):
        super().__init__(world_spec, noise, seed, 4)
        self.world_width = world_width
        self.fps = fps

    def _state(self, mask: np.ndarray, z: tuple[float, float]) -> np.ndarray:
        h, w = self.world_spec.frame_size
        scale = w / self.world_width  # pixels per world unit
        x = z[0] / scale
        y = (h - z[1]) / scale
        m = cv2.moments(mask.astype(np.uint8), binaryImage=True)
        angle = -0.5 * math.atan2(2 * m["mu11"], m["mu20"] - m["mu02"]) if m["m00"] else 0.0
        prev = self.previous or {"x": x, "y": y, "angle": angle}
        self.previous = {"x": x, "y": y, "angle": angle}
        world_h = h / scale
        helipad_y, leg_down = world_h / 4, 18 / 30
        return np.array(
            [
                (x - self.world_width / 2) / (self.world_width / 2),
                (y - (helipad_y + leg_down)) / (world_h / 2),
                (x - prev["x"]) * (self.world_width / 2),
                (y - prev["y"]) * (world_h / 2),
                angle,
                20.0 * (angle - prev["angle"]),
                0.0,
                0.0,
            ]
        )

    def __call__(self, frame: np.ndarray) -> int:
        seg, z = self._see(frame)
        if z["lander"] is None:
            return self._noisy(0)
        s = self._state(seg.mask("lander"), z["lander"])
        angle_targ = np.clip(s[0] * 0.5 + s[2] * 1.0, -0.4, 0.4)
        hover_targ = 0.55 * abs(s[0])
        angle_todo = (angle_targ - s[4]) * 0.5 - s[5] * 1.0
        hover_todo = (hover_targ - s[1]) * 0.5 - s[3] * 0.5
        action = 0
        if hover_todo > abs(angle_todo) and hover_todo > 0.05:
            action = 2
        elif angle_todo < -0.05:
            action = 3
        elif angle_todo > 0.05:
            action = 1
        return self._noisy(action)


class RobotAvoidController(_SegmentingController):
    """Robot among obstacles: head for a goal, step away from any obstacle closer than ``margin``
    (a fraction of the frame side). Actions: 0 stay, 1 up, 2 down, 3 left, 4 right."""

    _MOVES: ClassVar[dict[int, tuple[int, int]]] = {1: (0, -1), 2: (0, 1), 3: (-1, 0), 4: (1, 0)}  # in image coordinates (y down)

    def __init__(
        self,
        world_spec: str | WorldSpec = "robot",
        noise: float = 0.0,
        seed: int | None = None,
        goal: tuple[float, float] = (0.5, 0.5),
        margin: float = 0.18,
    ):
        super().__init__(world_spec, noise, seed, 5)
        self.goal = goal
        self.margin = margin

    def __call__(self, frame: np.ndarray) -> int:
        _, z = self._see(frame)
        if z["robot"] is None:
            return self._noisy(0)
        h, w = self.world_spec.frame_size
        rx, ry = z["robot"]
        others = [p for n, p in z.items() if n != "robot" and p is not None]
        near = min(others, key=lambda p: math.hypot(p[0] - rx, p[1] - ry), default=None)
        if near is not None and math.hypot(near[0] - rx, near[1] - ry) < self.margin * max(h, w):
            target = (2 * rx - near[0], 2 * ry - near[1])  # directly away from it
        else:
            target = (self.goal[0] * w, self.goal[1] * h)
        dx, dy = target[0] - rx, target[1] - ry
        if max(abs(dx), abs(dy)) < 1.0:
            return self._noisy(0)
        best = max(self._MOVES, key=lambda a: self._MOVES[a][0] * dx + self._MOVES[a][1] * dy)
        return self._noisy(best)


class SB3Controller:
    """A trained Stable-Baselines3 policy as an image-based controller ``h(y) = u``."""

    def __init__(self, model: Any, deterministic: bool = True):
        self.model = model
        self.deterministic = deterministic

    def reset(self) -> None:
        """Stateless policies need nothing; kept for the controller interface."""

    def __call__(self, frame: np.ndarray) -> Any:
        action, _ = self.model.predict(frame, deterministic=self.deterministic)
        return action.item() if getattr(action, "ndim", 1) == 0 else action
