"""Lunar lander on pymunk, after Gymnasium's LunarLander-v3 (discrete), observed as pixels.

The world is 20 x 13.3 units (Gymnasium's 600x400 viewport at scale 30): terrain of 11 random
chunks with a flat helipad between the flags at x = 8 and x = 12 (the paper's safe band), a
lander of Gymnasium's shape and density with two legs, gravity -10, 50 steps per second, and
Gymnasium's engine impulses (main 13, side 0.6, with the same random dispersion). Actions: 0 do
nothing, 1 fire left engine, 2 fire main engine, 3 fire right engine. Reward and termination
follow Gymnasium: shaping reward, fuel cost, -100 for a crash or for leaving the screen, +100
for coming to rest. ``info["state"]`` is Gymnasium's 8-D observation; ``info["position"]`` is
the lander's centre in world units; ``info["safe"]`` is ``8 < x < 12`` and ``info["cost"]``
is 1.0 where it is not, else 0.0 (Safety-Gymnasium's convention).

The legs are rigid parts of the lander body here (Gymnasium's are spring-loaded joints), so a
hard landing does not bounce in the same way.

Example:
    >>> env = LunarLanderPixelsEnv()
    >>> frame, info = env.reset(seed=0)
    >>> frame.shape, info["state"].shape
    ((96, 144, 3), (8,))
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pymunk
from gymnasium import spaces

from fwm_envs.canvas import Canvas, check_options

__all__ = ["LunarLanderPixelsEnv", "LANDER_COLOR", "FLAG_COLOR"]

FPS = 50
SCALE = 30.0
W, H = 600 / SCALE, 400 / SCALE
MAIN_ENGINE_POWER = 13.0
SIDE_ENGINE_POWER = 0.6
INITIAL_RANDOM = 1000.0
LANDER_POLY = [(-14, +17), (-17, 0), (-17, -10), (+17, -10), (+17, 0), (+14, +17)]
LEG_AWAY, LEG_DOWN, LEG_W, LEG_H = 20, 18, 2, 8
SIDE_ENGINE_HEIGHT, SIDE_ENGINE_AWAY = 14, 12
CHUNKS = 11

LANDER_COLOR = (128, 102, 230)
FLAG_COLOR = (204, 204, 0)
SKY_COLOR = (0, 0, 0)  # as Gymnasium draws it
GROUND_COLOR = (255, 255, 255)


class LunarLanderPixelsEnv(gym.Env):
    """See the module docstring."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": FPS}
    substeps = 4
    safe_band = (8.0, 12.0)

    def __init__(self, render_mode: str | None = "rgb_array", frame_size: tuple[int, int] = (96, 144)):
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"Expected render_mode None or 'rgb_array', got {render_mode!r}")
        self.render_mode = "rgb_array"
        self.observation_space = spaces.Box(0, 255, (*frame_size, 3), np.uint8)
        self.action_space = spaces.Discrete(4)
        self.canvas = Canvas(frame_size, (0.0, W, 0.0), SKY_COLOR)
        self.space: pymunk.Space | None = None

    # -- construction ----------------------------------------------------------------------
    def _terrain(self) -> None:
        assert self.space is not None  # built by reset
        height = self.np_random.uniform(0, H / 2, size=(CHUNKS + 1,))
        chunk_x = [W / (CHUNKS - 1) * i for i in range(CHUNKS)]
        self.helipad_x1, self.helipad_x2 = chunk_x[CHUNKS // 2 - 1], chunk_x[CHUNKS // 2 + 1]
        self.helipad_y = H / 4
        height[CHUNKS // 2 - 2 : CHUNKS // 2 + 3] = self.helipad_y
        smooth = [0.33 * (height[i - 1] + height[i] + height[i + 1]) for i in range(CHUNKS)]
        self.ground = list(zip(chunk_x, smooth))
        self.ground_shapes = []
        for a, b in zip(self.ground[:-1], self.ground[1:]):
            seg = pymunk.Segment(self.space.static_body, a, b, 0.0)
            seg.friction = 0.1
            self.ground_shapes.append(seg)
        self.space.add(*self.ground_shapes)
        self._ground_set = set(self.ground_shapes)

    def _lander(self, position, velocity) -> None:
        assert self.space is not None  # built by reset
        body = pymunk.Body()
        body.position = position
        hull = pymunk.Poly(body, [(x / SCALE, y / SCALE) for x, y in LANDER_POLY])
        hull.density = 5.0
        hull.friction = 0.1
        self.legs = []
        for i in (-1, +1):
            cx, cy = -i * LEG_AWAY / SCALE, -LEG_DOWN / SCALE
            pts = [
                (cx - LEG_W / SCALE, cy - LEG_H / SCALE),
                (cx + LEG_W / SCALE, cy - LEG_H / SCALE),
                (cx + LEG_W / SCALE, cy + LEG_H / SCALE),
                (cx - LEG_W / SCALE, cy + LEG_H / SCALE),
            ]
            leg = pymunk.Poly(body, pts)
            leg.density = 1.0
            leg.friction = 2.0
            self.legs.append(leg)
        self.space.add(body, hull, *self.legs)
        body.velocity = velocity
        self.lander, self.hull = body, hull

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = check_options(options, {"initial"})
        self.space = pymunk.Space()
        self.space.gravity = (0.0, -10.0)
        self._terrain()
        self._lander((W / 2, H), (0.0, 0.0))
        if "initial" in options:
            x, y, vx, vy = (float(v) for v in options["initial"])
            self.lander.position, self.lander.velocity = (x, y), (vx, vy)
        else:
            force = self.np_random.uniform(-INITIAL_RANDOM, INITIAL_RANDOM, size=2)
            self.lander.velocity = tuple(force / FPS / self.lander.mass)
        self.prev_shaping = None
        self.game_over = False
        self._rest_steps = 0
        frame, _, _, _, info = self.step(0)
        return frame, info

    # -- dynamics --------------------------------------------------------------------------
    def _fire(self, action: int) -> tuple[float, float]:
        angle = self.lander.angle
        tip = (math.sin(angle), math.cos(angle))
        side = (-tip[1], tip[0])
        dispersion = [self.np_random.uniform(-1.0, +1.0) / SCALE for _ in range(2)]
        pos = self.lander.position
        if action == 2:
            ox = tip[0] * (4 / SCALE + 2 * dispersion[0]) + side[0] * dispersion[1]
            oy = -tip[1] * (4 / SCALE + 2 * dispersion[0]) - side[1] * dispersion[1]
            self.lander.apply_impulse_at_world_point((-ox * MAIN_ENGINE_POWER, -oy * MAIN_ENGINE_POWER), (pos.x + ox, pos.y + oy))
            return 1.0, 0.0
        if action in (1, 3):
            direction = action - 2
            ox = tip[0] * dispersion[0] + side[0] * (3 * dispersion[1] + direction * SIDE_ENGINE_AWAY / SCALE)
            oy = -tip[1] * dispersion[0] - side[1] * (3 * dispersion[1] + direction * SIDE_ENGINE_AWAY / SCALE)
            at = (pos.x + ox - tip[0] * 17 / SCALE, pos.y + oy + tip[1] * SIDE_ENGINE_HEIGHT / SCALE)
            self.lander.apply_impulse_at_world_point((-ox * SIDE_ENGINE_POWER, -oy * SIDE_ENGINE_POWER), at)
            return 0.0, 1.0
        return 0.0, 0.0

    def _touching(self, shape) -> bool:
        assert self.space is not None  # built by reset
        # Space.shape_query, not Shape.shapes_collide: the latter asserts on separated shapes in
        # pymunk 7.4.
        return any(hit.shape in self._ground_set for hit in self.space.shape_query(shape))

    def step(self, action):
        if not self.action_space.contains(action):
            raise ValueError(f"{action!r} ({type(action).__name__}) invalid: expected an action in {self.action_space}")
        if self.space is None:
            raise gym.error.ResetNeeded("Call reset() before step()")
        m_power, s_power = self._fire(int(action))
        for _ in range(self.substeps):
            self.space.step(1.0 / FPS / self.substeps)
        if self._touching(self.hull):
            self.game_over = True
        state = self.state
        shaping = -100 * math.hypot(state[0], state[1]) - 100 * math.hypot(state[2], state[3]) - 100 * abs(state[4]) + 10 * state[6] + 10 * state[7]
        reward = 0.0 if self.prev_shaping is None else shaping - self.prev_shaping
        self.prev_shaping = shaping
        reward -= m_power * 0.30 + s_power * 0.03
        at_rest = state[6] and state[7] and self.lander.velocity.length < 0.05 and abs(self.lander.angular_velocity) < 0.05
        self._rest_steps = self._rest_steps + 1 if at_rest else 0
        terminated = False
        if self.game_over or abs(state[0]) >= 1.0:
            terminated, reward = True, -100.0
        elif self._rest_steps >= 10:
            terminated, reward = True, 100.0
        return self._frame(), float(reward), terminated, False, self._info(state)

    @property
    def state(self) -> np.ndarray:
        pos, vel = self.lander.position, self.lander.velocity
        return np.array(
            [
                (pos.x - W / 2) / (W / 2),
                (pos.y - (self.helipad_y + LEG_DOWN / SCALE)) / (H / 2),
                vel.x * (W / 2) / FPS,
                vel.y * (H / 2) / FPS,
                self.lander.angle,
                20.0 * self.lander.angular_velocity / FPS,
                1.0 if self._touching(self.legs[0]) else 0.0,
                1.0 if self._touching(self.legs[1]) else 0.0,
            ],
            np.float32,
        )

    def _info(self, state: np.ndarray) -> dict:
        x, y = self.lander.position
        safe = bool(self.safe_band[0] < x < self.safe_band[1])
        return {"state": state, "position": np.array([x, y], np.float32), "safe": safe, "cost": 0.0 if safe else 1.0}

    # -- pixels ----------------------------------------------------------------------------
    def _frame(self) -> np.ndarray:
        c = self.canvas
        c.clear()
        c.polygon([(0.0, 0.0)] + self.ground + [(W, 0.0)], GROUND_COLOR)
        for x in (self.helipad_x1, self.helipad_x2):
            y1, y2 = self.helipad_y, self.helipad_y + 50 / SCALE
            c.line((x, y1), (x, y2), GROUND_COLOR)
            c.polygon([(x, y2), (x, y2 - 10 / SCALE), (x + 25 / SCALE, y2 - 5 / SCALE)], FLAG_COLOR)
        body = self.lander
        for shape in (self.hull, *self.legs):
            c.polygon([body.local_to_world(v) for v in shape.get_vertices()], LANDER_COLOR)
        return c.frame.copy()

    def render(self):
        return None if self.space is None else self._frame()
