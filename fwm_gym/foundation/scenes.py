"""The scene templates of :mod:`fwm_gym.foundation.universe`: procedurally drawn pymunk object worlds.

Each template draws its physics, its action space (and the random map of the actions onto its controls) and a
policy from a numpy Generator, runs pymunk and returns the objects' centroids in world units (y up) with the
actions taken. ``actions[t]`` takes frame ``t`` to frame ``t + 1``; the last one is drawn but unused. The camera,
the observation noise and the padding are :mod:`fwm_gym.foundation.universe`'s.

Example:
    >>> raw = SCENES["cartpole"](np.random.default_rng(0), 10)
    >>> raw.world.shape[0], raw.world.shape[2], len(raw.actions)
    (10, 2, 10)
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pymunk

from fwm_gym.foundation.scene_kit import (
    DIRS,
    INF,
    MAX_ACTION_DIMS,
    MAX_ACTIONS,
    Controls,
    Marker,
    Raw,
    add_walls,
    frame_dt,
    new_space,
    place,
    run_scene,
)

__all__ = ["MAX_ACTIONS", "MAX_ACTION_DIMS", "PROBABILITIES", "SCENES", "SHARES", "TEMPLATES", "Controls", "Raw"]

# Raw, Controls and the limits: the building blocks, in scene_kit; imported from here before the split.


def cartpole(rng: np.random.Generator, steps: int) -> Raw:
    """A cart on a rail with one or two hinged poles (upright, or hanging down); actions push the cart.

    Gymnasium's CartPole one time in 2.5: cart 1 kg, pole 0.1 kg of half-length 0.5 m, force 10 N, 0.02 s.
    """
    g = 9.8 if rng.random() < 0.5 else float(rng.uniform(5.0, 15.0))
    gym = rng.random() < 0.4
    mc = 1.0 if gym else float(rng.uniform(0.3, 3.0))
    n_poles = 1 if rng.random() < 0.75 else 2
    hanging = rng.random() < 0.2
    halves = [0.5 if gym and i == 0 else float(rng.uniform(0.2, 1.2)) for i in range(n_poles)]
    masses = [0.1 if gym and i == 0 else float(rng.uniform(0.03, 0.6)) for i in range(n_poles)]
    total = mc + sum(masses)
    force = 10.0 if gym else float(rng.uniform(3.0, 20.0)) * total / 1.1
    frame = (0.02, int(rng.integers(2, 5))) if gym else frame_dt(rng, 0.02, 0.01, 0.05)
    space = new_space(rng, (0.0, -g), 0.3, 0.6)
    cart = pymunk.Body(mc, INF)
    cart.position = (float(rng.uniform(-0.05, 0.05)) * (1 if gym else 10), 0.0)
    cart.velocity = (float(rng.uniform(-0.05, 0.05)), 0.0)
    space.add(cart, pymunk.GrooveJoint(space.static_body, cart, (-1e4, 0.0), (1e4, 0.0), (0.0, 0.0)))
    lift = 0.06 if gym else float(rng.uniform(0.0, 0.3))
    spread = 0.05 if rng.random() < 0.7 else 0.3
    poles = []
    for li, mi in zip(halves, masses):
        th = (math.pi if hanging else 0.0) + float(rng.uniform(-spread, spread))
        pole = pymunk.Body(mi, mi * (2 * li) ** 2 / 12)
        pole.position = (cart.position.x + li * math.sin(th), lift + li * math.cos(th))
        pole.angle = -th
        pole.angular_velocity = float(rng.uniform(-0.05, 0.05))
        space.add(pole, pymunk.PivotJoint(cart, pole, (0.0, lift), (0.0, -li)))
        if rng.random() < 0.3:  # friction in the hinge
            motor = pymunk.SimpleMotor(cart, pole, 0.0)
            motor.max_force = float(rng.uniform(0.0, 0.05)) * mi * g * li
            space.add(motor)
        poles.append(pole)
    ctl = Controls(rng, steps, np.array([[-force], [force], [0.0], [-force / 2], [force / 2]]), [0, 1], feedback=not hanging)
    kx, kv, kt, kw = (float(k) for k in rng.uniform([0.2, 0.5, 15.0, 2.0], [1.5, 2.0, 40.0, 6.0]) * total)
    p0 = poles[0]

    def want() -> tuple[float, ...]:  # a noisy linear balance law: push the cart under the pole
        return (kx * cart.position.x + kv * cart.velocity.x - kt * p0.angle - kw * p0.angular_velocity,)

    def apply(u: list[float]) -> None:
        cart.force = (u[0], 0.0)

    world = run_scene(space, [cart, *poles], steps, frame, ctl, want, apply)
    rail = 2.4 * float(rng.uniform(0.6, 1.5))
    reach = 2 * max(halves) + lift
    extent = (-rail, -reach - 0.3, rail, 0.3) if hanging else (-rail, -0.4, rail, reach + 0.3)
    return Raw(world, ctl.actions, ctl.is_discrete, ctl.n, extent, np.zeros(1 + n_poles, bool))


def pendulum_chain(rng: np.random.Generator, steps: int) -> Raw:
    """1-3 rods hanging from a fixed pivot, damped, with a torque on the first joint (or no effect)."""
    n = int(rng.choice([1, 2, 3], p=[0.45, 0.35, 0.2]))
    g = 9.8 if rng.random() < 0.5 else float(rng.uniform(3.0, 15.0))
    lengths = [1.0 if n == 1 and rng.random() < 0.3 else float(rng.uniform(0.3, 1.2)) for _ in range(n)]
    masses = [float(rng.uniform(0.2, 2.0)) for _ in range(n)]
    space = new_space(rng, (0.0, -g), 0.5, 0.5)
    start = rng.random()
    links, top, prev = [], (0.0, 0.0), space.static_body
    for i, (li, mi) in enumerate(zip(lengths, masses)):
        if start < 0.4:
            th = float(rng.uniform(-math.pi, math.pi))
        elif start < 0.8:
            th = float(rng.uniform(-0.6, 0.6))
        else:
            th = math.pi + float(rng.uniform(-0.3, 0.3))
        body = pymunk.Body(mi, mi * li * li / 12)
        body.angle = th
        body.position = (top[0] + li / 2 * math.sin(th), top[1] - li / 2 * math.cos(th))
        body.angular_velocity = float(rng.uniform(-1.0, 1.0))
        anchor = (0.0, 0.0) if i == 0 else (0.0, -lengths[i - 1] / 2)
        space.add(body, pymunk.PivotJoint(prev, body, anchor, (0.0, li / 2)))
        if rng.random() < 0.4:
            motor = pymunk.SimpleMotor(prev, body, 0.0)
            motor.max_force = float(rng.uniform(0.0, 0.05)) * mi * g * li
            space.add(motor)
        top = (top[0] + li * math.sin(th), top[1] - li * math.cos(th))
        links.append(body)
        prev = body
    torque = float(rng.uniform(0.2, 1.5)) * sum(masses) * g * lengths[0] / 2 if rng.random() < 0.8 else 0.0
    ctl = Controls(rng, steps, np.array([[-torque], [torque], [0.0], [-torque / 2], [torque / 2]]), [0, 1, 2], feedback=torque > 0)
    target = float(rng.choice([0.0, math.pi, float(rng.uniform(-math.pi, math.pi))]))
    kp, kd, pump = float(rng.uniform(1.0, 4.0)) * torque, float(rng.uniform(0.2, 1.0)) * torque, rng.random() < 0.3
    b0 = links[0]

    def want() -> tuple[float, ...]:  # PD to a target angle, or pumping energy in
        if pump:
            return (torque * math.copysign(1.0, b0.angular_velocity),)
        err = (target - b0.angle + math.pi) % (2 * math.pi) - math.pi
        return (kp * err - kd * b0.angular_velocity,)

    def apply(u: list[float]) -> None:
        b0.torque = u[0]

    world = run_scene(space, links, steps, frame_dt(rng, 0.05), ctl, want, apply)
    r = sum(lengths) * float(rng.uniform(1.05, 1.3))
    return Raw(world, ctl.actions, ctl.is_discrete, ctl.n, (-r, -r, r, r), np.zeros(n, bool))


def thruster(rng: np.random.Generator, steps: int) -> Raw:
    """A lander: a rotating box under gravity with a main engine (along its up axis) and side engines (push + torque).

    Gymnasium's LunarLander one time in 2.5: a 20 x 13.3 world, gravity -10, 50 frames/s.
    """
    return _lander(rng, steps, heading=False)


def thruster_heading(rng: np.random.Generator, steps: int) -> Raw:
    """:func:`thruster` seen with a heading point: a second object fixed on the box, off its centroid,
    turning with it (as a world spec's ``heading`` gives a free body, :mod:`fwm_gym.world.headings`).

    The point is above the box in its upright pose 0.1 of the world's height away (the spec's
    default offset) half the time, elsewhere at 0.5-2.5 box sizes in a random direction.
    """
    return _lander(rng, steps, heading=True)


def _lander(rng: np.random.Generator, steps: int, heading: bool) -> Raw:
    gym = rng.random() < 0.4
    width = 20.0 if gym else 20.0 * float(rng.uniform(0.5, 1.5))
    height = width * (2 / 3 if gym else float(rng.uniform(0.5, 1.0)))
    g = 10.0 if gym or rng.random() < 0.3 else (0.0 if rng.random() < 0.2 else float(rng.uniform(1.0, 14.0)))
    w = 1.13 if gym else float(rng.uniform(0.6, 1.8))
    h = w * (0.8 if gym else float(rng.uniform(0.5, 1.2)))
    mass = 4.8 if gym else float(rng.uniform(1.0, 8.0))
    main = mass * (18.0 if gym else max(g, 3.0) * float(rng.uniform(1.3, 2.5)))
    side = main * (0.14 if gym else float(rng.uniform(0.05, 0.3)))
    lever = h * float(rng.uniform(0.2, 0.6)) * (1 if rng.random() < 0.5 else -1)
    space = new_space(rng, (0.0, -g), 0.3, 0.8)
    ground = height * (0.25 if gym else float(rng.uniform(0.05, 0.35)))
    add_walls(space, -width, ground, 2 * width, ground, float(rng.uniform(0.0, 0.3)), float(rng.uniform(0.3, 1.0)), "b")
    body = pymunk.Body(mass, pymunk.moment_for_box(mass, (w, h)))
    body.position = (width * float(rng.uniform(0.3, 0.7)) if not gym else width / 2, height * float(rng.uniform(0.6, 0.95)))
    vx, vy = rng.uniform(-4.0, 4.0, 2) * width / 20
    body.velocity = (float(vx), float(vy))
    body.angle = float(rng.uniform(-0.3, 0.3)) if rng.random() < 0.5 else 0.0
    body.angular_velocity = float(rng.uniform(-0.5, 0.5))
    shape = pymunk.Poly.create_box(body, (w, h))
    shape.friction, shape.elasticity = 0.8, 0.1
    space.add(body, shape)
    prims = np.array([[0, 0], [0, -1], [1, 0], [0, 1], [1, -1], [1, 1], [0.5, 0]], float)
    ctl = Controls(rng, steps, prims, [0, 1, 2, 3], feedback=g > 0)
    frame = (0.02, int(rng.integers(2, 5))) if gym else frame_dt(rng, 0.02, 0.01, 0.05)
    pad = width * (0.5 if gym else float(rng.uniform(0.2, 0.8)))
    hw, hh, fps = width / 2, height / 2, 1.0 / frame[0]

    def want() -> tuple[float, ...]:  # Gymnasium's heuristic lander, in its normalised state
        x, y = (body.position.x - pad) / hw, (body.position.y - ground - h / 2) / hh
        vx, vy = body.velocity.x * hw / fps, body.velocity.y * hh / fps
        angle_todo = (min(max(x * 0.5 + vx, -0.4), 0.4) - body.angle) * 0.5 - body.angular_velocity * 20 / fps
        hover_todo = (0.55 * abs(x) - y) * 0.5 - vy * 0.5
        fire = 1.0 if hover_todo > abs(angle_todo) and hover_todo > 0.05 else 0.0
        turn = 0.0 if abs(angle_todo) < 0.05 or fire else -math.copysign(1.0, angle_todo * lever)
        return (fire, turn)

    def apply(u: list[float]) -> None:
        body.apply_force_at_local_point((side * u[1], main * max(u[0], 0.0)), (0.0, lever if u[1] else 0.0))

    objects: list[pymunk.Body | Marker] = [body]
    if heading:  # drawn only here, so that thruster scenes are as they were before this template
        turn = 0.0 if rng.random() < 0.5 else float(rng.uniform(-math.pi, math.pi))
        away = 0.1 * height if turn == 0.0 else float(rng.uniform(0.5, 2.5)) * max(w, h)
        objects.append(Marker(body, (-away * math.sin(turn), away * math.cos(turn))))
    world = run_scene(space, objects, steps, frame, ctl, want, apply)
    statics = [(pad, ground + 0.05 * height)] + ([(pad + width * 0.3, ground - 0.1 * height)] if rng.random() < 0.3 else [])
    statics = statics[: int(rng.integers(0, len(statics) + 1))]
    world = np.concatenate([world, np.broadcast_to(np.array(statics, float).reshape(1, -1, 2), (steps, len(statics), 2))], 1)
    return Raw(world, ctl.actions, ctl.is_discrete, ctl.n, (0.0, 0.0, width, height), np.array([False] * len(objects) + [True] * len(statics)))


def point_robot(rng: np.random.Generator, steps: int) -> Raw:
    """A velocity- or force-controlled disk robot in a walled room with static boxes and a constant-speed mover.

    fwm-gym's robot world one time in 2.5: a 10 x 10 room, robot speed 1.5 at 0.05 s, mover 1.2, two boxes.
    """
    gym = rng.random() < 0.4
    size = 10.0 if gym else float(rng.uniform(4.0, 16.0))
    has_mover = gym or rng.random() < 0.75
    n_boxes = 2 if gym else min(int(rng.choice(4, p=[0.15, 0.25, 0.5, 0.1])), 3 - int(has_mover))
    space = new_space(rng, (0.0, 0.0), 0.0)
    add_walls(space, 0.0, 0.0, size, size, 1.0, 0.0)
    taken: list[tuple[float, float, float]] = []
    boxes = []
    for _ in range(n_boxes):
        bw, bh = (float(v) for v in rng.uniform(0.08, 0.2, 2) * size)
        (cx, cy) = place(rng, [max(bw, bh) / 2 * 1.2], (0.0, 0.0, size, size), taken)[0]
        poly = pymunk.Poly(
            space.static_body, [(cx - bw / 2, cy - bh / 2), (cx + bw / 2, cy - bh / 2), (cx + bw / 2, cy + bh / 2), (cx - bw / 2, cy + bh / 2)]
        )
        poly.elasticity = 1.0
        space.add(poly)
        boxes.append((cx, cy))
    radius = 0.03 * size if gym else float(rng.uniform(0.02, 0.05)) * size
    robot = pymunk.Body(1.0, INF)
    robot.position = place(rng, [radius * 1.5], (0.0, 0.0, size, size), taken)[0]
    rshape = pymunk.Circle(robot, radius)
    space.add(robot, rshape)
    bodies = [robot]
    mover_speed = (0.12 if gym else float(rng.uniform(0.05, 0.2))) * size
    if has_mover:
        mover = pymunk.Body(1.0, INF)
        mr = 0.05 * size if gym else float(rng.uniform(0.03, 0.07)) * size
        mover.position = place(rng, [mr * 1.2], (0.0, 0.0, size, size), taken)[0]
        a = float(rng.uniform(0, 2 * math.pi))
        mover.velocity = (mover_speed * math.cos(a), mover_speed * math.sin(a))
        mshape = pymunk.Circle(mover, mr)
        mshape.elasticity, mshape.friction = 1.0, 0.0
        space.add(mover, mshape)
        bodies.append(mover)
    speed = (0.15 if gym else float(rng.uniform(0.06, 0.25))) * size
    velocity_control = gym or rng.random() < 0.6
    drag = float(rng.uniform(0.5, 4.0))
    diag = 1.0 if rng.random() < 0.5 else math.sqrt(0.5)
    ctl = Controls(rng, steps, DIRS * np.array([1.0] * 5 + [diag] * 4)[:, None], [0, 1, 2, 3, 4], feedback=True)
    goals = [tuple(float(v) for v in p) for p in rng.uniform(0.1 * size, 0.9 * size, (8, 2))]
    goal = [0]

    def want() -> tuple[float, ...]:  # go to a goal, then to the next
        dx, dy = goals[goal[0]][0] - robot.position.x, goals[goal[0]][1] - robot.position.y
        dist = math.hypot(dx, dy)
        if dist < 3 * radius and goal[0] < len(goals) - 1:
            goal[0] += 1
        return (dx / max(dist, 1e-9), dy / max(dist, 1e-9))

    def apply(u: list[float]) -> None:
        if velocity_control:
            robot.velocity = (u[0] * speed, u[1] * speed)
        else:
            v = robot.velocity
            robot.force = (drag * (u[0] * speed - v.x), drag * (u[1] * speed - v.y))
        if has_mover:
            v = mover.velocity
            if v.length > 0:
                mover.velocity = v * (mover_speed / v.length)

    world = run_scene(space, bodies, steps, (0.05, int(rng.integers(2, 6))) if gym else frame_dt(rng, 0.05, 0.02, 0.06), ctl, want, apply)
    if boxes:
        world = np.concatenate([world, np.broadcast_to(np.array(boxes, float)[None], (steps, n_boxes, 2))], 1)
    return Raw(world, ctl.actions, ctl.is_discrete, ctl.n, (0.0, 0.0, size, size), np.array([False] * len(bodies) + [True] * n_boxes))


def _bodies(
    rng: np.random.Generator, space: pymunk.Space, n: int, box: tuple[float, float, float, float], scale: float, p_circle: float, e: float, f: float
) -> list[pymunk.Body]:
    radii = [float(rng.uniform(0.03, 0.1)) * scale for _ in range(n)]
    out = []
    for r, p in zip(radii, place(rng, [r * 1.5 for r in radii], box, [])):
        mass = float(rng.uniform(0.5, 3.0)) * (r / (0.06 * scale)) ** 2
        if rng.random() < p_circle:
            body = pymunk.Body(mass, pymunk.moment_for_circle(mass, 0.0, r))
            shape: pymunk.Shape = pymunk.Circle(body, r)
        else:
            wh = (2 * r, 2 * r * float(rng.uniform(0.5, 1.0)))
            body = pymunk.Body(mass, pymunk.moment_for_box(mass, wh))
            shape = pymunk.Poly.create_box(body, wh)
            body.angle = float(rng.uniform(-math.pi, math.pi))
        body.position = p
        shape.elasticity, shape.friction = e, f
        space.add(body, shape)
        out.append(body)
    return out


def free_bodies(rng: np.random.Generator, steps: int) -> Raw:
    """1-4 circles and boxes under gravity of random direction (often none), with walls, a floor or nothing; actions may push one."""
    n = int(rng.integers(1, 5))
    lx = float(rng.uniform(4.0, 20.0))
    ly = lx * float(rng.uniform(0.5, 1.5))
    g = 0.0 if rng.random() < 0.4 else float(rng.uniform(1.0, 15.0)) * lx / 10
    a = -math.pi / 2 if rng.random() < 0.6 else float(rng.uniform(-math.pi, math.pi))
    space = new_space(rng, (g * math.cos(a), g * math.sin(a)), 0.5, 0.3)
    e, f = float(rng.uniform(0.0, 1.0)), float(rng.uniform(0.0, 1.0))
    walls = str(rng.choice(["bltr", "b", ""], p=[0.5, 0.2, 0.3]))
    add_walls(space, 0.0, 0.0, lx, ly, e, f, walls)
    bodies = _bodies(rng, space, n, (0.0, 0.0, lx, ly), lx, 0.6, e, f)
    for body in bodies:
        vx, vy = rng.normal(0.0, 0.15 * lx, 2)
        body.velocity = (float(vx), float(vy))
        body.angular_velocity = float(rng.normal(0.0, 1.0))
    push = rng.random() < 0.6
    target = bodies[int(rng.integers(n))]
    accel = float(rng.uniform(0.5, 3.0)) * max(g, 0.1 * lx) * push
    ctl = Controls(rng, steps, DIRS * accel, [0, 1, 2, 3, 4], feedback=False)

    def apply(u: list[float]) -> None:
        target.force = (u[0] * target.mass, u[1] * target.mass)

    world = run_scene(space, bodies, steps, frame_dt(rng, 0.03), ctl, None, apply)
    return Raw(world, ctl.actions, ctl.is_discrete, ctl.n, (0.0, 0.0, lx, ly) if walls == "bltr" else None, np.zeros(n, bool))


def bouncing_balls(rng: np.random.Generator, steps: int) -> Raw:
    """1-4 balls bouncing off the walls of a box and each other (weak gravity at most); the actions do nothing."""
    n = int(rng.choice([1, 2, 3, 4], p=[0.1, 0.3, 0.3, 0.3]))
    lx = float(rng.uniform(4.0, 20.0))
    ly = lx * float(rng.uniform(0.5, 1.5))
    g = 0.0 if rng.random() < 0.7 else float(rng.uniform(0.5, 5.0)) * lx / 10
    space = new_space(rng, (0.0, -g), 0.2, 0.8)
    e = 1.0 if rng.random() < 0.5 else float(rng.uniform(0.7, 1.0))
    add_walls(space, 0.0, 0.0, lx, ly, e, 0.0)
    bodies = _bodies(rng, space, n, (0.0, 0.0, lx, ly), lx, 1.0, e, 0.0)
    for body in bodies:
        s, a = float(rng.uniform(0.1, 0.4)) * lx, float(rng.uniform(0, 2 * math.pi))
        body.velocity = (s * math.cos(a), s * math.sin(a))
    ctl = Controls(rng, steps, np.zeros((1, 1)), [0], feedback=False)
    world = run_scene(space, bodies, steps, frame_dt(rng, 0.03), ctl, None, lambda u: None)
    return Raw(world, ctl.actions, ctl.is_discrete, ctl.n, (0.0, 0.0, lx, ly), np.zeros(n, bool))


SCENES: dict[str, Callable[[np.random.Generator, int], Raw]] = {
    "free_bodies": free_bodies,
    "cartpole": cartpole,
    "pendulum_chain": pendulum_chain,
    "thruster": thruster,
    "point_robot": point_robot,
    "bouncing_balls": bouncing_balls,
    "thruster_heading": thruster_heading,
}
TEMPLATES: tuple[str, ...] = tuple(SCENES)
# Each template's share where a universe names the templates it draws (``Mix.templates``), and in the
# default mix, the universal model's. A template added after that model's recipe has no share in the
# default mix, so the default universe's scenes (and the shipped universal weights) stay as they were.
SHARES = np.array([0.17, 0.2, 0.14, 0.17, 0.2, 0.12, 0.17])
PROBABILITIES = np.where([t in ("thruster_heading",) for t in TEMPLATES], 0.0, SHARES)
