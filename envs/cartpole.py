"""Cart pole on pymunk with the parameters of Gymnasium's CartPole-v1, observed as pixels.

Cart mass 1.0, pole mass 0.1 as a uniform rod of length 1.0 hinged at the cart's centre
(Gymnasium's ``length = 0.5`` is the half length), gravity 9.8, push force 10 N, time step
0.02 s (integrated by pymunk in 10 substeps). Termination as Gymnasium: ``|x| > 2.4`` or
``|theta| > 12 deg``; reward 1 per step. The observation is the 96x144 frame; ``info`` holds the
true state ``(x, x_dot, theta, theta_dot)``, the paper's safety label ``|theta| < pi/4`` and
``info["cost"]`` (1.0 where it is unsafe, else 0.0: Safety-Gymnasium's convention).
``terminate=False`` turns termination off, so that falling (unsafe) sequences can be recorded.

Example:
    >>> env = CartPolePixelsEnv()
    >>> frame, info = env.reset(seed=0)
    >>> frame.shape, info["state"].shape, info["safe"]
    ((96, 144, 3), (4,), True)
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pymunk
from gymnasium import spaces

from fwm_envs.canvas import Canvas, check_options

__all__ = ["CartPolePixelsEnv", "CART_COLOR", "POLE_COLOR", "AXLE_COLOR"]

CART_COLOR = (0, 0, 0)
POLE_COLOR = (202, 152, 101)
AXLE_COLOR = (129, 132, 203)
TRACK_COLOR = (120, 200, 120)  # a hue no blend of cart, pole or axle with white explains


class CartPolePixelsEnv(gym.Env):
    """Gymnasium-style cart pole, pymunk dynamics, OpenCV frames (see the module docstring)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 50}

    gravity = 9.8
    masscart = 1.0
    masspole = 0.1
    pole_length = 1.0
    force_mag = 10.0
    tau = 0.02
    substeps = 10
    x_threshold = 2.4
    theta_threshold = 12 * 2 * math.pi / 360
    safe_angle = math.pi / 4

    def __init__(self, render_mode: str | None = "rgb_array", frame_size: tuple[int, int] = (96, 144), terminate: bool = True):
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"Expected render_mode None or 'rgb_array', got {render_mode!r}")
        self.render_mode = "rgb_array"
        # terminate=False lets the pole fall past 12 degrees: the paper's unsafe sequences
        # (|theta| >= pi/4) can only be recorded that way.
        self.terminate = terminate
        h, w = frame_size
        self.observation_space = spaces.Box(0, 255, (h, w, 3), np.uint8)
        self.action_space = spaces.Discrete(2)
        # The frame shows x in [-2.4, 2.4], like Gymnasium's; the track is at 30% height.
        width_units = 2 * self.x_threshold
        self.canvas = Canvas((h, w), (-self.x_threshold, self.x_threshold, -0.3 * h * width_units / w), (255, 255, 255))
        self.space: pymunk.Space | None = None

    def _build(self, state: np.ndarray) -> None:
        x, x_dot, theta, theta_dot = (float(v) for v in state)
        space = pymunk.Space()
        space.gravity = (0.0, -self.gravity)
        cart = pymunk.Body(self.masscart, float("inf"))
        cart.position = (x, 0.0)
        cart.velocity = (x_dot, 0.0)
        half = self.pole_length / 2
        pole = pymunk.Body(self.masspole, pymunk.moment_for_segment(self.masspole, (0, -half), (0, half), 0))
        # Gymnasium's theta grows clockwise (the pole leans right); pymunk's angle grows anticlockwise.
        pole.angle = -theta
        pole.position = (x + half * math.sin(theta), half * math.cos(theta))
        pole.velocity = (x_dot + half * math.cos(theta) * theta_dot, -half * math.sin(theta) * theta_dot)
        pole.angular_velocity = -theta_dot
        track = pymunk.GrooveJoint(space.static_body, cart, (-100.0, 0.0), (100.0, 0.0), (0.0, 0.0))
        hinge = pymunk.PivotJoint(cart, pole, (x, 0.0))
        space.add(cart, pole, track, hinge)
        self.space, self.cart, self.pole = space, cart, pole

    @property
    def state(self) -> np.ndarray:
        theta = -self.pole.angle
        return np.array([self.cart.position.x, self.cart.velocity.x, theta, -self.pole.angular_velocity], np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = check_options(options, {"state"})
        if "state" in options:
            state = np.asarray(options["state"], float)
            if state.shape != (4,) or not np.isfinite(state).all():
                raise ValueError(f"Expected options['state'] = (x, x_dot, theta, theta_dot), got {options['state']!r}")
        else:
            state = self.np_random.uniform(-0.05, 0.05, size=4)
        self._build(state)
        self._steps_beyond = False
        return self._frame(), self._info()

    def step(self, action):
        if not self.action_space.contains(action):
            raise ValueError(f"{action!r} ({type(action).__name__}) invalid: expected an action in {self.action_space}")
        if self.space is None:
            raise gym.error.ResetNeeded("Call reset() before step()")
        force = self.force_mag if int(action) == 1 else -self.force_mag
        dt = self.tau / self.substeps
        for _ in range(self.substeps):
            self.cart.apply_force_at_local_point((force, 0.0), (0.0, 0.0))
            self.space.step(dt)
        x, _, theta, _ = self.state
        terminated = self.terminate and bool(abs(x) > self.x_threshold or abs(theta) > self.theta_threshold)
        return self._frame(), 1.0, terminated, False, self._info()

    def _info(self) -> dict:
        state = self.state
        safe = bool(abs(state[2]) < self.safe_angle)
        return {"state": state, "safe": safe, "cost": 0.0 if safe else 1.0}

    def _frame(self) -> np.ndarray:
        c = self.canvas
        c.clear()
        x = self.cart.position.x
        c.line((-self.x_threshold, 0.0), (self.x_threshold, 0.0), TRACK_COLOR)
        c.polygon([(x - 0.25, -0.15), (x + 0.25, -0.15), (x + 0.25, 0.15), (x - 0.25, 0.15)], CART_COLOR)
        theta = -self.pole.angle
        tip = np.array([x + self.pole_length * math.sin(theta), self.pole_length * math.cos(theta)])
        base = np.array([x, 0.0])
        normal = np.array([math.cos(theta), -math.sin(theta)]) * 0.05
        c.polygon([base - normal, base + normal, tip + normal, tip - normal], POLE_COLOR)
        c.circle((x, 0.0), 0.05, AXLE_COLOR)
        return c.frame.copy()

    def render(self):
        return None if self.space is None else self._frame()
