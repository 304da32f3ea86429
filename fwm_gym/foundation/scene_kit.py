"""The building blocks of the scene templates (:mod:`fwm_gym.foundation.scenes`): a scene's raw record
(:class:`Raw`), its random action space and policy (:class:`Controls`), and the pymunk helpers every
template uses (walls, placing bodies, stepping the space at a frame rate).
"""

from __future__ import annotations

import contextlib
import contextvars
import math
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field

import numpy as np
import pymunk

from fwm_gym.foundation.config import UNIVERSE_CANONICAL, UNIVERSE_POLICIES

__all__ = [
    "CANONICAL",
    "DIRS",
    "POLICIES",
    "Branches",
    "Mix",
    "INF",
    "MAX_ACTIONS",
    "MAX_ACTION_DIMS",
    "Marker",
    "Controls",
    "Raw",
    "add_walls",
    "branching",
    "current_mix",
    "mixed",
    "frame_dt",
    "new_space",
    "place",
    "run_scene",
]

MAX_ACTIONS = 8
MAX_ACTION_DIMS = 3
CANONICAL = UNIVERSE_CANONICAL
"""The share of discrete scenes whose action indices keep their template's order (the default mix)."""
POLICIES = UNIVERSE_POLICIES
"""The default weights of the policies: uniform, held, sticky, feedback (where a template has one)."""


@dataclass(frozen=True)
class Mix:
    """What the universe's action maps, policies and observation noise are drawn from (part of the pretraining recipe).

    Attributes:
        canonical: the share of discrete scenes whose indices keep their template's order.
        policies: the weights of the uniform, held, sticky and feedback policies (the feedback
            weight counts only in templates that have a feedback law).
        jitter: the largest standard deviation of the observation noise, px (each scene draws
            its own in ``[0, jitter]``, or none at all one time in five).
        templates: the scene templates drawn, by name, at their usual relative shares (empty:
            all of them; the universe checks the names).
        drift: the largest per-step standard deviation of a slowly drifting offset of each
            object's observed centroid, px (0: none). Half the scenes draw one in ``[0, drift]``:
            a mean-reverting walk (coefficient 0.8-0.99 a step), as a segmented centroid moves
            with a body's pose, its legs or a partly hidden pole. The clean centroids, the
            targets, do not move with it.
    """

    canonical: float = CANONICAL
    policies: tuple[float, float, float, float] = POLICIES
    jitter: float = 0.5
    templates: tuple[str, ...] = ()
    drift: float = 0.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.canonical <= 1.0:
            raise ValueError(f"Expected canonical in [0, 1], got {self.canonical}")
        if len(self.policies) != 4 or min(self.policies) < 0 or sum(self.policies[:3]) <= 0:
            raise ValueError(f"Expected 4 policy weights >= 0 (uniform, held, sticky, feedback), not all of the first three 0, got {self.policies}")
        if not 0.0 <= self.jitter <= 5.0:
            raise ValueError(f"Expected jitter in [0, 5] px, got {self.jitter}")
        if not 0.0 <= self.drift <= 1.0:
            raise ValueError(f"Expected drift in [0, 1] px a step, got {self.drift}")


_DEFAULT_MIX = Mix()
_MIX: contextvars.ContextVar[Mix | None] = contextvars.ContextVar("fwm_gym_universe_mix", default=None)


def current_mix() -> Mix:
    """The mix :class:`Controls` draws from: the default, or the one :func:`mixed` set."""
    return _MIX.get() or _DEFAULT_MIX


@contextlib.contextmanager
def mixed(mix: Mix) -> Iterator[None]:
    """Draw the scenes made inside the block from ``mix`` (the universe sets it per scene, so
    that the templates keep their ``(rng, steps)`` signature)."""
    token = _MIX.set(mix)
    try:
        yield
    finally:
        _MIX.reset(token)


@dataclass
class Branches:
    """Where a scene is also stepped under every other action (a counterfactual record).

    At each of ``times`` the state is saved, stepped one frame under each alternative action and
    restored before the scene goes on; ``codes`` and ``world`` receive, per branch time, the
    alternatives (discrete: the indices ``0 .. n - 1``; continuous: ``continuous`` random vectors)
    and the bodies' positions a frame later under each, in world units. The differences between
    them are an action's effect from one state, which no policy can hide.

    Attributes:
        times: the steps to branch at (each ``< steps - 1``).
        rng: draws the continuous alternatives (not the scene's own generator, so that the
            scene is the one it is without branches).
        continuous: the alternatives drawn for a continuous action space.
    """

    times: frozenset[int]
    rng: np.random.Generator
    continuous: int = 4
    codes: list[np.ndarray] = field(default_factory=list)
    world: list[np.ndarray] = field(default_factory=list)
    at: list[int] = field(default_factory=list)


_BRANCHES: contextvars.ContextVar[Branches | None] = contextvars.ContextVar("fwm_gym_universe_branches", default=None)


@contextlib.contextmanager
def branching(record: Branches) -> Iterator[Branches]:
    """Record the counterfactual branches of the scene made inside the block into ``record``."""
    token = _BRANCHES.set(record)
    try:
        yield record
    finally:
        _BRANCHES.reset(token)


INF = float("inf")
DIRS = np.array([(0, 0), (0, 1), (0, -1), (-1, 0), (1, 0), (1, 1), (-1, 1), (1, -1), (-1, -1)], float)  # stay, up, down, left, right, diagonals


@dataclass
class Raw:
    """One simulated scene before the camera.

    Attributes:
        world: (T, K, 2) centroids in world units, y up.
        actions: (T,) int64 action indices, or (T, D) float64 in [-1, 1].
        is_discrete: whether the actions are indices.
        n_actions: the discrete count or the continuous dims.
        extent: (x0, y0, x1, y1), the region an environment would draw; None: the trajectories' bounding box.
        static: (K,) bool, the objects that cannot move.
    """

    world: np.ndarray
    actions: np.ndarray
    is_discrete: bool
    n_actions: int
    extent: tuple[float, float, float, float] | None
    static: np.ndarray


class Controls:
    """A random action space, its random map onto a template's controls ``u`` (d dims), and a random policy.

    Discrete: ``n`` in 2..8 indices, each an effect drawn from ``prims`` (the ``core`` ones first, as the real
    environments have them; the rest may repeat or be no-ops), in the template's order in a share
    ``canonical`` of the scenes (:func:`current_mix`) and in random order in the others. Continuous: 1..3 dims, each driving
    at most one control with a random gain (some drive nothing). Policies: uniform, held, sticky (repeat the
    previous action with probability p in [0.5, 0.95]) and, where the template gives ``feedback``, its controller
    with random exploration.

    Args:
        rng: the scene's generator.
        steps: the sequence length T.
        prims: (P, d) the template's primitive effects, in control units.
        core: indices into ``prims`` that a real environment's action set has.
        feedback: whether the template will call :meth:`act` with a desired control.
        p_discrete: the probability of a discrete action space.
    """

    def __init__(self, rng: np.random.Generator, steps: int, prims: np.ndarray, core: list[int], feedback: bool, p_discrete: float = 0.6):
        self.rng, self.steps = rng, steps
        prims = np.asarray(prims, float)
        d = prims.shape[1]
        self.is_discrete = bool(rng.random() < p_discrete)
        if self.is_discrete:
            n = int(rng.integers(2, MAX_ACTIONS + 1))
            chosen = list(np.asarray(core)[:n]) + list(rng.integers(0, len(prims), max(0, n - len(core))))
            # A share of the scenes (the mix's canonical, half by default) keep the template's own
            # order (the core effects first, in the order the real environments of that kind
            # number them); the others map every index to a random effect, which only the history
            # can tell.
            self.canonical = bool(rng.random() < current_mix().canonical)
            self.effects = prims[np.asarray(chosen)] if self.canonical else prims[rng.permutation(np.asarray(chosen))]
            self.n = n
        else:
            self.n = int(rng.integers(1, MAX_ACTION_DIMS + 1))
            scale = np.abs(prims).max(0)
            self.gain = np.zeros((d, self.n))
            perm = rng.permutation(max(d, self.n))
            for c in range(d):
                if perm[c] < self.n:
                    self.gain[c, perm[c]] = scale[c] * rng.uniform(0.5, 1.5) * (-1.0 if rng.random() < 0.2 else 1.0)
            self.pinv = np.linalg.pinv(self.gain)
        kinds = ["uniform", "held", "sticky"] + (["feedback"] if feedback else [])
        weights = np.array(current_mix().policies[: len(kinds)], float)
        self.kind = kinds[int(rng.choice(len(kinds), p=weights / weights.sum()))]
        self.actions = self._random(self.kind if self.kind != "feedback" else ("uniform" if rng.random() < 0.5 else "sticky"))
        self.feedback = self.kind == "feedback"
        if self.feedback:
            self.explore = rng.random(steps) < rng.uniform(0.0, 0.3)
            self.noise = rng.normal(0.0, rng.uniform(0.0, 0.3), (steps, self.n))
        u = self.effects[self.actions] if self.is_discrete else self.actions @ self.gain.T
        self.u: list[list[float]] = u.tolist()

    def _random(self, kind: str) -> np.ndarray:
        rng, steps = self.rng, self.steps
        fresh: np.ndarray
        if self.is_discrete:
            fresh = rng.integers(0, self.n, steps)
        elif rng.random() < 0.25:
            fresh = rng.choice([-1.0, 1.0], (steps, self.n)) * (rng.random((steps, self.n)) < 0.8)  # bang-bang
        else:
            fresh = rng.uniform(-1.0, 1.0, (steps, self.n))
        if kind == "held":
            return np.repeat(fresh[:1], steps, 0)
        if kind == "sticky":
            change = rng.random(steps) >= rng.uniform(0.5, 0.95)
            change[0] = True
            return fresh[np.maximum.accumulate(np.where(change, np.arange(steps), 0))]
        return fresh

    def alternatives(self, rng: np.random.Generator, count: int) -> tuple[np.ndarray, list[list[float]]]:
        """Every action (discrete: the ``n`` indices) or ``count`` random ones (continuous, in
        ``[-1, 1]``), with the controls they give."""
        if self.is_discrete:
            return np.arange(self.n), self.effects[: self.n].tolist()
        codes = rng.uniform(-1.0, 1.0, (count, self.n))
        return codes, (codes @ self.gain.T).tolist()

    def act(self, t: int, want: tuple[float, ...]) -> list[float]:
        """The feedback policy's action at step ``t`` (recorded) for the desired control ``want``; returns its control.

        Args:
            t: the step.
            want: the controller's desired control (d values).

        Returns:
            The control of the action taken.
        """
        if not self.explore[t]:
            w = np.asarray(want, float)
            if self.is_discrete:
                self.actions[t] = int(np.argmin(((self.effects - w) ** 2).sum(1)))
            else:
                self.actions[t] = np.clip(self.pinv @ w + self.noise[t], -1.0, 1.0)
        a = self.actions[t]
        return (self.effects[a] if self.is_discrete else self.gain @ a).tolist()


def frame_dt(rng: np.random.Generator, typical: float, lo: float = 0.01, hi: float = 0.06) -> tuple[float, int]:
    """A frame's time step (``typical`` a third of the time) and its substeps (2..4)."""
    dt = typical if rng.random() < 0.35 else float(rng.uniform(lo, hi))
    return dt, int(rng.integers(2, 5))


def add_walls(space: pymunk.Space, x0: float, y0: float, x1: float, y1: float, elasticity: float, friction: float, sides: str = "bltr") -> None:
    corners = {"b": ((x0, y0), (x1, y0)), "l": ((x0, y0), (x0, y1)), "t": ((x0, y1), (x1, y1)), "r": ((x1, y0), (x1, y1))}
    for side in sides:
        seg = pymunk.Segment(space.static_body, *corners[side], radius=0.01 * (x1 - x0))
        seg.elasticity, seg.friction = elasticity, friction
        space.add(seg)


def place(
    rng: np.random.Generator, radii: list[float], box: tuple[float, float, float, float], taken: list[tuple[float, float, float]]
) -> list[tuple[float, float]]:
    """Centres for disks of ``radii`` inside ``box`` that overlap neither each other nor ``taken`` (x, y, r) if it can."""
    x0, y0, x1, y1 = box
    out = []
    for r in radii:
        for _ in range(30):
            p = (float(rng.uniform(x0 + r, max(x0 + r, x1 - r))), float(rng.uniform(y0 + r, max(y0 + r, y1 - r))))
            if all(math.hypot(p[0] - x, p[1] - y) > r + q + 1e-3 for x, y, q in taken):
                break
        taken.append((p[0], p[1], r))
        out.append(p)
    return out


class Marker:
    """A point fixed on a body (``offset`` in the body's frame, world units): an object of a scene with no
    body of its own, recorded where :func:`run_scene` records bodies (a heading point, :mod:`fwm_gym.world.headings`).

    Example:
        >>> body = pymunk.Body(1.0, 1.0)
        >>> body.position, body.angle = (2.0, 3.0), math.pi / 2
        >>> [round(v, 6) for v in Marker(body, (0.0, 1.0)).position]  # a quarter turn: up becomes left
        [1.0, 3.0]
    """

    def __init__(self, body: pymunk.Body, offset: tuple[float, float]):
        self.body, self.offset = body, offset

    @property
    def position(self) -> pymunk.Vec2d:
        return self.body.local_to_world(self.offset)


def run_scene(
    space: pymunk.Space,
    bodies: Sequence[pymunk.Body | Marker],
    steps: int,
    frame: tuple[float, int],
    ctl: Controls,
    want: Callable[[], tuple[float, ...]] | None,
    apply: Callable[[list[float]], None],
) -> np.ndarray:
    """Records the bodies' (and markers') positions at each frame and plays the actions: ``apply(u)`` before each substep."""
    dt, substeps = frame
    h = dt / substeps
    record = _BRANCHES.get()
    out = []
    for t in range(steps):
        out.append([tuple(b.position) for b in bodies])
        u = ctl.act(t, want()) if ctl.feedback and want is not None else ctl.u[t]
        if t == steps - 1:
            break
        if record is not None and t in record.times:
            _branch(space, bodies, substeps, h, ctl, apply, record, t)
        for _ in range(substeps):
            apply(u)
            space.step(h)
    return np.array(out, float)


_STATE = ("position", "velocity", "angle", "angular_velocity", "force", "torque")


def _branch(
    space: pymunk.Space,
    bodies: Sequence[pymunk.Body | Marker],
    substeps: int,
    h: float,
    ctl: Controls,
    apply: Callable[[list[float]], None],
    record: Branches,
    t: int,
) -> None:
    """Steps one frame from the current state under every alternative action, restoring the
    bodies' state after each (the solver's warm-start impulses are not restored: they perturb
    the next step by far less than an action's effect)."""
    saved = [(b, [getattr(b, a) for a in _STATE]) for b in space.bodies]
    codes, controls = ctl.alternatives(record.rng, record.continuous)
    after = []
    for u in controls:
        for _ in range(substeps):
            apply(u)
            space.step(h)
        after.append([tuple(b.position) for b in bodies])
        for body, values in saved:
            for name, value in zip(_STATE, values):
                setattr(body, name, value)
    record.at.append(t)
    record.codes.append(np.asarray(codes))
    record.world.append(np.array(after, float))


def new_space(rng: np.random.Generator, gravity: tuple[float, float], p_damped: float = 0.4, lo: float = 0.5) -> pymunk.Space:
    space = pymunk.Space()
    space.gravity = gravity
    space.damping = float(rng.uniform(lo, 1.0)) if rng.random() < p_damped else 1.0
    return space
