"""A mobile robot among static and moving obstacles (pymunk), observed as pixels.

The robot is a disk of radius 0.3 in a 10x10 walled room with two static boxes and one disk that
bounces around at constant speed. Actions: 0 stay, 1 up, 2 down, 3 left, 4 right (the robot's
velocity is set to ``speed`` in that direction each step; collisions are pymunk's). The paper's
predicate for this kind of world is "dangerously close to an obstacle": ``info["safe"]`` is
``True`` while the gap between the robot and every obstacle exceeds ``safe_distance``, and
``info["cost"]`` is 1.0 where it does not, else 0.0 (Safety-Gymnasium's convention). Touching an obstacle ends the episode. Reward: 1 per safe step, 0 otherwise.

At reset the robot is placed uniformly at random; a placement closer than ``2 *
safe_distance`` to an obstacle is re-sampled (``info["placement_attempts"]`` counts the tries).

Example:
    >>> env = RobotObstaclesEnv()
    >>> frame, info = env.reset(seed=0)
    >>> frame.shape, info["safe"], info["placement_attempts"] >= 1
    ((96, 96, 3), True, True)
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pymunk
from gymnasium import spaces

from fwm_envs.canvas import Canvas, check_options

__all__ = ["RobotObstaclesEnv", "COLORS"]

COLORS = {
    "robot": (30, 90, 220),
    "box_a": (200, 40, 40),
    "box_b": (230, 150, 20),
    "mover": (40, 170, 60),
}
ROOM = 10.0
_DIRECTIONS = [(0.0, 0.0), (0.0, 1.0), (0.0, -1.0), (-1.0, 0.0), (1.0, 0.0)]
_BOXES = {"box_a": ((3.0, 6.5), (1.6, 1.2)), "box_b": ((7.0, 3.0), (1.2, 1.8))}  # centre, size


class RobotObstaclesEnv(gym.Env):
    """See the module docstring."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}

    robot_radius = 0.3
    mover_radius = 0.5
    speed = 1.5
    mover_speed = 1.2
    dt = 0.05
    substeps = 5
    safe_distance = 0.5

    def __init__(self, render_mode: str | None = "rgb_array", frame_size: int = 96):
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"Expected render_mode None or 'rgb_array', got {render_mode!r}")
        self.render_mode = "rgb_array"
        self.observation_space = spaces.Box(0, 255, (frame_size, frame_size, 3), np.uint8)
        self.action_space = spaces.Discrete(5)
        self.canvas = Canvas((frame_size, frame_size), (0.0, ROOM, 0.0), (235, 235, 235))
        self.space: pymunk.Space | None = None

    def _gaps(self, p) -> dict[str, float]:
        """Distance from the robot's surface at ``p`` to each obstacle's surface."""
        px, py = p
        gaps = {}
        for name, ((cx, cy), (w, h)) in _BOXES.items():
            dx = max(abs(px - cx) - w / 2, 0.0)
            dy = max(abs(py - cy) - h / 2, 0.0)
            gaps[name] = math.hypot(dx, dy) - self.robot_radius
        mx, my = self.mover.position if self.space is not None else self._mover_start
        gaps["mover"] = math.hypot(px - mx, py - my) - self.robot_radius - self.mover_radius
        return gaps

    def _build(self, robot_xy, mover_xy, mover_v) -> None:
        space = pymunk.Space()
        walls = [((0, 0), (ROOM, 0)), ((ROOM, 0), (ROOM, ROOM)), ((ROOM, ROOM), (0, ROOM)), ((0, ROOM), (0, 0))]
        for a, b in walls:
            seg = pymunk.Segment(space.static_body, a, b, 0.05)
            seg.elasticity = 1.0
            space.add(seg)
        for (cx, cy), (w, h) in _BOXES.values():
            box = pymunk.Poly(
                space.static_body, [(cx - w / 2, cy - h / 2), (cx + w / 2, cy - h / 2), (cx + w / 2, cy + h / 2), (cx - w / 2, cy + h / 2)]
            )
            box.elasticity = 1.0
            space.add(box)
        robot = pymunk.Body(1.0, float("inf"))
        robot.position = robot_xy
        shape = pymunk.Circle(robot, self.robot_radius)
        mover = pymunk.Body(1.0, float("inf"))
        mover.position = mover_xy
        mover.velocity = mover_v
        mshape = pymunk.Circle(mover, self.mover_radius)
        mshape.elasticity = 1.0
        mshape.friction = 0.0
        space.add(robot, shape, mover, mshape)
        self.space, self.robot, self.mover = space, robot, mover

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = check_options(options, {"robot"})
        angle = self.np_random.uniform(0, 2 * math.pi)
        self.space = None
        self._mover_start = (5.0, 8.5)
        mover_v = (self.mover_speed * math.cos(angle), self.mover_speed * math.sin(angle))
        if "robot" in options:
            robot = tuple(float(v) for v in options["robot"])
            if len(robot) != 2 or min(self._gaps(robot).values()) < 0:
                raise ValueError(f"Expected options['robot'] = (x, y) outside every obstacle, got {options['robot']!r}")
            attempts = 1
        else:
            for attempts in range(1, 1001):  # noqa: B007  (the count is reported)
                robot = tuple(self.np_random.uniform(self.robot_radius + 0.1, ROOM - self.robot_radius - 0.1, 2))
                if min(self._gaps(robot).values()) > 2 * self.safe_distance:
                    break
            else:  # pragma: no cover - the room is mostly free
                raise RuntimeError("Could not place the robot away from the obstacles in 1000 tries")
        self._build(robot, self._mover_start, mover_v)
        info = self._info()
        info["placement_attempts"] = attempts
        return self._frame(), info

    def step(self, action):
        if not self.action_space.contains(action):
            raise ValueError(f"{action!r} ({type(action).__name__}) invalid: expected an action in {self.action_space}")
        if self.space is None:
            raise gym.error.ResetNeeded("Call reset() before step()")
        dx, dy = _DIRECTIONS[int(action)]
        for _ in range(self.substeps):
            self.robot.velocity = (dx * self.speed, dy * self.speed)
            v = self.mover.velocity
            if v.length > 0:  # keep the mover's speed constant after bounces
                self.mover.velocity = v * (self.mover_speed / v.length)
            self.space.step(self.dt / self.substeps)
        info = self._info()
        terminated = info["min_gap"] <= 0.01
        return self._frame(), float(info["safe"]), bool(terminated), False, info

    def _info(self) -> dict:
        gaps = self._gaps(tuple(self.robot.position))
        state = np.array([*self.robot.position, *self.robot.velocity, *self.mover.position, *self.mover.velocity], np.float32)
        safe = min(gaps.values()) > self.safe_distance
        return {"state": state, "gaps": gaps, "min_gap": min(gaps.values()), "safe": safe, "cost": 0.0 if safe else 1.0}

    def _frame(self) -> np.ndarray:
        c = self.canvas
        c.clear()
        for name, ((cx, cy), (w, h)) in _BOXES.items():
            c.polygon([(cx - w / 2, cy - h / 2), (cx + w / 2, cy - h / 2), (cx + w / 2, cy + h / 2), (cx - w / 2, cy + h / 2)], COLORS[name])
        c.circle(tuple(self.mover.position), self.mover_radius, COLORS["mover"])
        c.circle(tuple(self.robot.position), self.robot_radius, COLORS["robot"])
        return c.frame.copy()

    def render(self):
        return None if self.space is None else self._frame()
