"""Observations of an imagined world: the frame (default) or the latent as a vector.

``observation="latent"`` makes the observation a ``Box`` vector of the predicted centroids and
their velocities, so that MLP policies train fast:

* **positions**: every predicted coordinate of every object (the spec's ``coords``; a held
  coordinate such as the cart's height is left out), in object order, *normalised* to the frame:
  ``2 * x / width - 1`` and ``2 * y / height - 1`` (the frame spans ``[-1, 1]``; an object past
  the border goes beyond);
* **velocities**: the per-step differences of those normalised positions times
  :data:`VELOCITY_SCALE` (50: frame half-widths per second at 50 steps per second), 0 where the
  episode has a single latent;
* **angles**: for every object hinged to another (its spec's ``pivot``: the cart pole's pole;
  a heading point, :mod:`fwm_gym.world.headings`: the lander's nose), its angle about the
  pivot in radians (0 upright, positive leaning to the right of the image) and that angle's
  per-step change times :data:`VELOCITY_SCALE` (radians per second at 50 steps
  per second; 0 with a single latent). They say nothing the positions do not, but without them
  a policy has to find the lean as a small difference of two large, correlated coordinates
  (the pole's x less the cart's), which normalising each coordinate by its own spread hides;
  ``docs/lab/dream.md`` measures what that costs PPO.

:class:`LatentObservation` gives a real pixel env the same observation (its frames segmented
as at reset), so that a policy trained in imagination runs on the real world.

Example:
    >>> from fwm_gym.world.spec import load_spec
    >>> spec = load_spec("cartpole_pymunk")
    >>> latent_space(spec).shape
    (8,)
    >>> [round(v, 3) for v in latent_vector(spec, np.array([[[72.0, 67.0], [72.0, 50.0]], [[72.72, 67.0], [72.0, 49.0]]])).tolist()]
    [0.01, 0.0, 0.021, 0.5, 0.0, -1.042, -0.04, -1.999]
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import gymnasium as gym
import numpy as np

from fwm_gym.pipeline.perception import Perception, fill_missing
from fwm_gym.pipeline.segment import Segmenter, make_segmenter
from fwm_gym.world.spec import WorldSpec, load_spec

__all__ = ["OBSERVATIONS", "VELOCITY_SCALE", "LatentObservation", "check_observation", "latent_space", "latent_vector"]

OBSERVATIONS = ("frame", "latent")
VELOCITY_SCALE = 50.0


def check_observation(observation: str) -> str:
    """``observation`` if it is a known kind, else a ``ValueError`` naming the kinds."""
    if observation not in OBSERVATIONS:
        raise ValueError(f"Expected observation one of {', '.join(map(repr, OBSERVATIONS))}, got {observation!r}")
    return observation


def _columns(world_spec: WorldSpec) -> tuple[list[int], list[int], np.ndarray]:
    """Object index, axis index and frame extent of every predicted coordinate."""
    h, w = world_spec.frame_size
    objects, axes, extents = [], [], []
    for i, o in enumerate(world_spec.objects):
        for c in o.coords:
            objects.append(i)
            axes.append(0 if c == "x" else 1)
            extents.append(w if c == "x" else h)
    return objects, axes, np.asarray(extents, float)


def _hinges(world_spec: WorldSpec) -> list[tuple[int, int, np.ndarray]]:
    """Object index, its parent's index and the pivot's offset from the parent's centroid (px)
    of every hinged object."""
    h, w = world_spec.frame_size
    names = world_spec.object_names
    return [
        (i, names.index(o.hinge.parent), np.array([o.hinge.offset[0] * w, o.hinge.offset[1] * h]))
        for i, o in enumerate(world_spec.objects)
        if o.hinge is not None
    ]


def latent_space(world_spec: WorldSpec) -> gym.spaces.Box:
    """The ``Box`` of :func:`latent_vector`: positions, velocities, then the hinged objects'
    angles and angular velocities, float32, unbounded."""
    n = 2 * len(_columns(world_spec)[0]) + 2 * len(_hinges(world_spec))
    return gym.spaces.Box(-np.inf, np.inf, (n,), np.float32)


def latent_vector(world_spec: WorldSpec, xy: np.ndarray) -> np.ndarray:
    """The latent observation of a ``(T, n, 2)`` track of pixel centroids (see the module docstring)."""
    objects, axes, extents = _columns(world_spec)
    xy = np.asarray(xy, float)
    pos = 2 * xy[-1, objects, axes] / extents - 1
    vel = 2 * (xy[-1, objects, axes] - xy[-2, objects, axes]) / extents * VELOCITY_SCALE if len(xy) > 1 else np.zeros_like(pos)
    hinged = []
    for i, parent, offset in _hinges(world_spec):
        d = xy[-2:, i] - (xy[-2:, parent] + offset)  # the object's centroid from the pivot
        angle = np.arctan2(d[:, 0], -d[:, 1])
        turn = np.angle(np.exp(1j * (angle[-1] - angle[0])))  # wrapped to (-pi, pi]
        hinged += [angle[-1], turn * VELOCITY_SCALE]
    return np.concatenate([pos, vel, hinged]).astype(np.float32)


class LatentObservation(gym.Wrapper):
    """A real pixel env observed as :func:`latent_vector` of its segmented frames.

    The first observation of an episode has zero velocities (one frame); the frames are the
    observations themselves, or ``env.render()`` (``render_mode="rgb_array"``) for an env with
    state observations. ``info["latent"]`` holds the pixel centroids.

    Args:
        env: the real env.
        world_spec: its world spec (a shipped name, a path, a dict or a :class:`WorldSpec`).
        segmenter: ``"color"`` (default) or a :class:`~fwm_gym.pipeline.segment.Segmenter`.
        true_latent: instead of segmenting, ``f(info) -> latent`` (pixel centroids) from the
            real env's ``info``, e.g. ``lambda info: get_world("cartpole").true_latent(info["state"])``:
            the exact centroids that segmentation measures (to ~0.04 px on the pymunk cart pole)
            at no segmentation cost.
    """

    def __init__(
        self,
        env: gym.Env,
        world_spec: str | dict | WorldSpec,
        segmenter: str | Segmenter = "color",
        true_latent: Callable[[dict[str, Any]], Mapping[str, Sequence[float]]] | None = None,
    ):
        super().__init__(env)
        self.true_latent = true_latent
        self.world_spec = load_spec(world_spec)
        Perception.check_pixels(env)
        seg = make_segmenter(segmenter, self.world_spec) if isinstance(segmenter, str) else segmenter
        self.perception = Perception(self.world_spec, seg)
        self.observation_space = latent_space(self.world_spec)
        self._xy: np.ndarray | None = None

    def _observe(self, obs: Any, info: dict[str, Any], first: bool) -> np.ndarray:
        if self.true_latent is not None:
            latent = self.true_latent(info)
            points: list[Any] = [tuple(latent[n]) for n in self.world_spec.object_names]
        else:
            points = self.perception.points(self.perception.segment([self.perception.real_frame(self.env, obs)])[0])
        prev = self._xy[-1] if self._xy is not None and not first else None
        # An object out of view keeps its last position (none yet: the frame centre), as reset
        # backfills; a heading point unmeasured is left to fill_missing's rule (its body's last
        # turn; none yet: unturned), the one reset's frames follow.
        h, w = self.world_spec.frame_size
        heads = self.world_spec.heading_points
        now = np.array(
            [
                p if p is not None else (np.nan, np.nan) if n in heads else prev[i] if prev is not None else (w / 2, h / 2)
                for i, (n, p) in enumerate(zip(self.world_spec.object_names, points))
            ],
            float,
        )
        self._xy, _ = fill_missing(now[None] if prev is None else np.stack([prev, now]), self.world_spec.object_names, self.perception.headings.links)
        now = self._xy[-1]
        info["latent"] = dict(zip(self.world_spec.object_names, map(tuple, now.tolist())))
        return latent_vector(self.world_spec, self._xy)

    def reset(self, **kwargs: Any) -> tuple[np.ndarray, dict[str, Any]]:
        obs, info = self.env.reset(**kwargs)
        return self._observe(obs, info, first=True), info

    def step(self, action: Any) -> tuple[np.ndarray, Any, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        return self._observe(obs, info, first=False), reward, terminated, truncated, info
