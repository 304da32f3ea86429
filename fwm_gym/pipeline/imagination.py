"""Imagination: the latent track of one episode, the guarded predictor, the frame rebuilder.

An :class:`Imagination` starts from the real reset frames (their segmentations and centroids)
and then advances one imagined step at a time: it writes the request for the predictor
(:meth:`Imagination.request`), takes the answer through the guard and the world's constraints
(:mod:`fwm_gym.world.constraints`: the pole's rigid link to the cart), appends it to the track,
rebuilds the frame (Algorithm 2; a hinged body turns about its pivot, :mod:`fwm_gym.world.links`)
and judges reward (:mod:`fwm_gym.world.rewards`), termination and safety on the new latent with the
world spec's predicates, and coming to rest on the track's last steps (:mod:`fwm_gym.world.rest`).
Nothing here knows Gymnasium.

:func:`step_all` is the one batched step engine: the imagined envs (one world or a vector of
them), the eval and fidelity rollouts, the safety shield and the dream loop's imagined world all
step through it. It builds each
imagination's request once, asks the shared predictor once for all of them, and advances each
imagination with its answer and that same request. A latent-only imagination (no frames, as
the shield's rollouts) skips the frame rebuild; a lazy one (``lazy_frames=True``, the imagined
env with a latent observation) rebuilds a step's frame only when it is asked for
(:meth:`ImaginedStep.rebuilt`), the rebuilder made on the first ask.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from fwm_gym.pipeline.latent import LatentTrack, static_labels
from fwm_gym.pipeline.render import FrameRebuilder, background_plate
from fwm_gym.pipeline.segment import Segmentation
from fwm_gym.predict.base import Prediction, PredictionRequest, Predictor
from fwm_gym.predict.guard import guarded
from fwm_gym.world.constraints import apply_all, measure_all
from fwm_gym.world.links import link_transforms, resolve_pivots
from fwm_gym.world.rest import at_rest
from fwm_gym.world.rewards import Transition, reward_of
from fwm_gym.world.safety import is_safe, is_terminal
from fwm_gym.world.spec import WorldSpec

__all__ = ["Imagination", "ImaginedStep", "step_all"]


@dataclass
class ImaginedStep:
    """The outcome of one imagined step (``truncated``: the episode's step budget is spent;
    ``reward``: the spec's reward on the step's latents; ``constrained``: how far the world's
    constraints moved each constrained object off the predictor's answer, px: ``latent`` is
    the constrained latent, ``prediction`` the guarded answer before the constraints;
    ``frame``: the rebuilt frame, ``None`` for a latent-only imagination and, until
    :meth:`rebuilt` is called, for a lazy one; ``clipped``: per object the pixels that fell
    outside the rebuilt frame, empty while no frame is rebuilt)."""

    frame: np.ndarray | None
    latent: dict[str, tuple[float, float]]
    prediction: Prediction
    objects: list[str]
    safe: bool
    terminated: bool
    truncated: bool
    clipped: dict[str, int]
    fallbacks: dict[str, int]
    step: int
    reward: float = 0.0
    constrained: dict[str, float] | None = None
    draw: Callable[[], tuple[np.ndarray, dict[str, int]]] | None = field(default=None, repr=False)

    def rebuilt(self) -> np.ndarray:
        """The rebuilt frame, rebuilt now if the imagination is lazy (a latent-only imagination
        rebuilds none: ``ValueError``)."""
        if self.frame is None and self.draw is not None:
            self.frame, self.clipped = self.draw()
            self.draw = None
        if self.frame is None:
            raise ValueError("This step is of a latent-only imagination (frames=None): it has no frame")
        return self.frame

    def info(self, latency: bool = False) -> dict[str, Any]:
        """The Gymnasium ``info`` of the step (the predictor's latency only when asked: timings
        differ between runs of one seed)."""
        names = list(self.latent)
        xy = self.prediction.xy[[names.index(n) for n in self.objects]]
        stats = {k: v for k, v in self.prediction.stats.items() if latency or k != "latency_s"}
        return {
            "latent": self.latent,
            "prediction": {"objects": self.objects, "xy": xy.tolist(), "fallback": self.prediction.fallback},
            "safe": self.safe,
            "cost": 0.0 if self.safe else 1.0,
            "predictor": stats,
            "fallbacks": dict(self.fallbacks),
            "pixels_clipped": self.clipped,
            "constrained_px": dict(self.constrained or {}),
            "step": self.step,
        }


class Imagination:
    """One imagined episode.

    Args:
        world_spec: the world (predicted coordinates, plausibility bound, predicates).
        frames: the real reset frames, oldest first; ``None`` for a latent-only imagination
            (no frame is rebuilt: its steps' ``frame`` is ``None``).
        actions: the ``len(xy) - 1`` real actions between them.
        segs: their segmentations, labelled with the spec's object names (``None`` with
            ``frames=None``).
        xy: ``(T, n, 2)`` centroids of those frames.
        drop_static: hold (and leave out of the request) the objects whose centroid never
            moved over the reset frames (the paper's static filter).
        slot: the predictor's episode stream.
        max_steps: imagined steps before truncation (default: the spec's ``max_episode_steps``).
        lazy_frames: rebuild a step's frame only when :meth:`ImaginedStep.rebuilt` asks for it
            (with ``frames``; the answers, rewards and predicates are the same).
    """

    def __init__(
        self,
        world_spec: WorldSpec,
        frames: Sequence[np.ndarray] | None,
        actions: Sequence[Any],
        segs: Sequence[Segmentation] | None,
        xy: np.ndarray,
        drop_static: bool = False,
        slot: int = 0,
        max_steps: int | None = None,
        lazy_frames: bool = False,
    ):
        self.world_spec = world_spec
        names = world_spec.object_names
        self.held = set(static_labels([dict(zip(names, z)) for z in xy])) if drop_static else set()
        self.track = LatentTrack(names, np.asarray(xy, float), [*actions, None])
        self.reference = self.track.xy[-1].copy()
        self.observed = len(self.track.xy)
        # The constrained lengths (the pole's) as the reset frames show them; a held body stays held.
        self.constraints = [c for c in world_spec.constraints if c.body not in self.held]
        self.lengths = measure_all(self.constraints, names, self.track.xy, world_spec.frame_size)
        self._rebuilder: FrameRebuilder | None = None
        # What the rebuilder is made of: the last reset frame, its objects' extents, the empty scene.
        self._reset_frame: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        if frames is not None:
            if segs is None or len(segs) != len(frames):
                raise ValueError(f"Expected one segmentation per reset frame, got {0 if segs is None else len(segs)} for {len(frames)} frames")
            plate = background_plate(frames, [s.extents for s in segs], world_spec.background)
            self._reset_frame = (frames[-1], segs[-1].extents, plate)
        self.lazy_frames = lazy_frames
        self.pivots = resolve_pivots([(o.name, o.hinge) for o in world_spec.objects], world_spec.frame_size, world_spec.heading_points)
        self.slot = slot
        self.max_steps = max_steps or world_spec.max_episode_steps
        self.steps = 0
        self.fallbacks: dict[str, int] = {}

    @property
    def rebuilder(self) -> FrameRebuilder | None:
        """The frame rebuilder of the reset frames (made on first use; ``None`` latent-only)."""
        if self._rebuilder is None and self._reset_frame is not None:
            self._rebuilder = FrameRebuilder(*self._reset_frame)
        return self._rebuilder

    def _draw(self, xy: np.ndarray) -> tuple[np.ndarray, dict[str, int]]:
        """The frame rebuilt with the objects at ``xy``, and each object's pixels clipped."""
        rebuilder = self.rebuilder
        assert rebuilder is not None  # only imaginations with frames draw
        turns = link_transforms(self.pivots, self.reference, xy) if self.pivots else None
        frame, clipped = rebuilder.render(np.rint(xy - self.reference).astype(int), turns)
        return frame, dict(zip(self.track.names, clipped.tolist()))

    @property
    def predicted_objects(self) -> list[str]:
        """Objects with at least one predicted coordinate (in the request's prompt)."""
        return [o.name for o in self.world_spec.objects if o.name not in self.held]

    def latest(self) -> dict[str, tuple[float, float]]:
        return self.track.latest()

    def is_safe(self) -> bool:
        return is_safe(self.world_spec, self.track.latest())

    def summary(self) -> dict[str, Any]:
        """What the reset ``info`` says of the episode's start."""
        safe = self.is_safe()
        return {
            "latent": self.latest(),
            "safe": safe,
            "cost": 0.0 if safe else 1.0,
            "real_frames": len(self.track.xy),
            "objects": list(self.track.names),
            "held_objects": sorted(self.held),
        }

    def request(self, action: Any) -> PredictionRequest:
        """What the predictor is asked for the step taken with ``action``."""
        return PredictionRequest.for_world(
            self.world_spec, self.track.xy, [*self.track.actions[:-1], action], self.held, slot=self.slot, observed=self.observed
        )

    def advance(self, action: Any, prediction: Prediction, request: PredictionRequest | None = None) -> ImaginedStep:
        """Take the step with ``action``, the predictor having answered ``prediction`` to
        ``request``, this imagination's :meth:`request` of that action (built here when not
        given)."""
        used = guarded(self.request(action) if request is None else request, prediction)
        if used.fallback is not None:
            self.fallbacks[used.fallback] = self.fallbacks.get(used.fallback, 0) + 1
        self.track.actions[-1] = action
        xy, constrained = apply_all(self.constraints, self.lengths, self.track.names, used.xy, self.world_spec.frame_size, self.track.xy[-1])
        self.track.append(xy)
        self.steps += 1
        frame, clipped, draw = None, dict.fromkeys(self.track.names, 0), None
        if self._reset_frame is not None:
            if self.lazy_frames:
                placed = xy.copy()  # drawn later: the positions of this step
                clipped, draw = {}, (lambda: self._draw(placed))
            else:
                frame, clipped = self._draw(xy)
        latent = self.track.latest()
        terminated = is_terminal(self.world_spec, latent)
        rest = self.world_spec.rest
        rested = (
            not terminated
            and rest is not None
            and at_rest(rest, self.track.names, self.track.xy, self.track.actions[:-1], latent, self.world_spec.frame_size)
        )
        terminated = terminated or rested
        recent = [dict(zip(self.track.names, map(tuple, z.tolist()))) for z in self.track.xy[-3:]]
        reward = reward_of(self.world_spec.reward, Transition(recent, action, terminated, self.world_spec.frame_size, rested))
        return ImaginedStep(
            frame,
            latent,
            used,
            self.predicted_objects,
            is_safe(self.world_spec, latent),
            terminated,
            self.steps >= self.max_steps and not terminated,
            clipped,
            self.fallbacks,
            self.steps,
            reward,
            constrained,
            draw,
        )


def step_all(predictor: Predictor, imaginations: Sequence[Imagination], actions: Sequence[Any]) -> list[ImaginedStep]:
    """One imagined step of every imagination, all asking the shared ``predictor``: each request
    is built once, the predictor is called once for all of them (one batched pass), and each
    answer is guarded once, with the request it answers."""
    if len(imaginations) != len(actions):
        raise ValueError(f"Expected one action per imagination, got {len(actions)} for {len(imaginations)}")
    if not imaginations:
        return []
    requests = [im.request(a) for im, a in zip(imaginations, actions)]
    answers = predictor.predict(requests)
    if len(answers) != len(requests):
        raise RuntimeError(f"The predictor answered {len(answers)} of {len(requests)} requests")
    return [im.advance(a, p, r) for im, a, p, r in zip(imaginations, actions, answers, requests)]
