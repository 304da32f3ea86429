"""``FoundationWorldEnv``: a pixel environment turned into an imagined one.

``reset`` runs the *real* environment for ``m`` frames (or takes frames handed in through
``options``), segments them, and returns the last real frame. ``step`` never touches the real
environment: it sends the centroid history to the predictor, rebuilds the next frame by moving
each object's pixels (Algorithm 2), and judges reward, termination and safety on the predicted
latent with the world spec's predicates.

Example:
    >>> import gymnasium as gym, fwm_gym
    >>> env = gym.make("FWM-CartPole-v0", predictor="constant-velocity")
    >>> frame, info = env.reset(seed=0)
    >>> frame.shape, sorted(info["latent"])
    ((96, 144, 3), ['cart', 'pole'])
    >>> frame, reward, terminated, truncated, info = env.step(1)
    >>> info["safe"], reward
    (True, 1.0)
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from typing import Any

import cv2
import gymnasium as gym
import numpy as np
from gymnasium import spaces

from fwm_gym.latent import LatentTrack, centroid, static_labels
from fwm_gym.predict import Prediction, Predictor, PredictionRequest, constant_velocity, make_predictor
from fwm_gym.render import FrameRebuilder, background_plate
from fwm_gym.safety import evaluate
from fwm_gym.segment import Segmentation, Segmenter, make_segmenter
from fwm_gym.spec import WorldSpec, load_spec

__all__ = ["FoundationWorldEnv", "to_rgb_frame"]

_OPTIONS = {"frames", "actions"}


def to_rgb_frame(frame: Any) -> np.ndarray:
    """An ``(H, W, 3)`` uint8 copy of a rendered frame, or a ``ValueError`` saying what it is.

    Accepted and converted: grayscale ``(H, W)`` or ``(H, W, 1)`` (channel repeated), RGBA
    (alpha dropped), float frames with values in ``[0, 1]`` (scaled by 255) or ``[0, 255]``
    (rounded). Refused: anything else, and frames with NaN or values outside those ranges.
    """
    if frame is None:
        raise ValueError("Expected a rendered frame, got None (does the env render with render_mode='rgb_array'?)")
    arr = np.asarray(frame)
    if arr.ndim == 3 and arr.shape[2] == 1:
        arr = arr[..., 0]
    if arr.ndim == 2:
        arr = np.repeat(arr[..., None], 3, axis=2)
    if arr.ndim != 3 or arr.shape[2] not in (3, 4) or min(arr.shape[:2]) < 1:
        raise ValueError(f"Expected an (H, W), (H, W, 1), (H, W, 3) or (H, W, 4) frame, got shape {arr.shape}")
    arr = arr[..., :3]
    if arr.dtype == np.uint8:
        return np.ascontiguousarray(arr)
    if np.issubdtype(arr.dtype, np.floating):
        if not np.isfinite(arr).all():
            raise ValueError("Expected a frame of finite values, got NaN or infinity")
        lo, hi = float(arr.min()), float(arr.max())
        if lo < 0 or hi > 255:
            raise ValueError(f"Expected float frame values in [0, 1] or [0, 255], got [{lo}, {hi}]")
        scale = 255.0 if hi <= 1.0 else 1.0
        return np.rint(arr * scale).astype(np.uint8)
    if np.issubdtype(arr.dtype, np.integer):
        lo, hi = int(arr.min()), int(arr.max())
        if lo < 0 or hi > 255:
            raise ValueError(f"Expected integer frame values in [0, 255], got [{lo}, {hi}]")
        return arr.astype(np.uint8)
    raise ValueError(f"Expected a numeric frame, got dtype {arr.dtype}")


def _is_image_space(space: gym.Space) -> bool:
    return isinstance(space, spaces.Box) and space.dtype == np.uint8 and len(space.shape) in (2, 3)


class FoundationWorldEnv(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """The imagined world of a pixel environment (see the module docstring).

    Args:
        env: the real environment. Its frames are its observations when those are images,
            else ``env.render()`` (then it must have ``render_mode="rgb_array"``).
        spec: the world spec: a shipped name (``"cartpole"``), a ``.json`` path, a dict or a
            :class:`~fwm_gym.spec.WorldSpec`.
        predictor: ``"llm"`` (the embedded Gemma 3 270M, default), ``"constant-velocity"``, or a
            :class:`~fwm_gym.predict.Predictor` instance (not JSON-safe: it will not be recorded
            in a Gymnasium spec that must serialise).
        predictor_kwargs: keyword arguments of :func:`fwm_gym.predict.make_predictor`.
        segmenter: ``"color"`` (default), ``"sam"``, or a :class:`~fwm_gym.segment.Segmenter`.
        segmenter_kwargs: keyword arguments of :func:`fwm_gym.segment.make_segmenter`.
        history: ``m``, the real frames gathered at reset (default: the spec's).
        warmup: how the ``m - 1`` real actions between those frames are chosen: ``"random"``
            (uniform from the action space, seeded by ``reset``) or a controller
            ``h(frame) -> action``.
        drop_static: leave out of the prompt the objects whose centroid never moved over the
            reset frames (the paper's static filter; they are still drawn and held in place).
        slot: this env's index when many share one predictor (vector envs).
        info_latency: also put the predictor's wall-clock latency into ``info["predictor"]``.
            Off by default: a timing differs between two runs of the same seed, and Gymnasium's
            ``check_env`` (rightly) requires equal ``info`` for equal seeds and actions.
        max_wait_steps: when an object is not visible in the last warm-up frame, the real env
            is run on (warm-up actions, the m-frame window sliding) for at most this many extra
            steps until it is; ``info["reset_waited"]`` counts them.

    The observation is the frame resized to the spec's ``frame_size`` (``cv2.INTER_AREA``).
    ``info`` of ``step`` holds ``latent`` (name -> (x, y) pixels), ``prediction`` (the
    predictor's raw latent and its fallback), ``safe`` (the safety predicate on the latent),
    ``predictor`` (tokens, attempts, answers; latency with ``info_latency``), ``fallbacks`` (counts since reset),
    ``pixels_clipped`` (per object, pixels moved past the border) and ``step``.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 50}

    def __init__(
        self,
        env: gym.Env,
        spec: str | dict | WorldSpec = "cartpole",
        predictor: str | Predictor = "llm",
        predictor_kwargs: dict[str, Any] | None = None,
        segmenter: str | Segmenter = "color",
        segmenter_kwargs: dict[str, Any] | None = None,
        history: int | None = None,
        warmup: str | Callable[[np.ndarray], Any] = "random",
        drop_static: bool = False,
        slot: int = 0,
        info_latency: bool = False,
        max_wait_steps: int = 50,
    ):
        world = load_spec(spec)
        gym.utils.RecordConstructorArgs.__init__(
            self,
            spec=world.to_dict(),
            predictor=predictor,
            predictor_kwargs=predictor_kwargs,
            segmenter=segmenter,
            segmenter_kwargs=segmenter_kwargs,
            history=history,
            warmup=warmup,
            drop_static=drop_static,
            slot=slot,
            info_latency=info_latency,
            max_wait_steps=max_wait_steps,
        )
        gym.Wrapper.__init__(self, env)
        self.world = world
        self.m = int(history if history is not None else world.history)
        if self.m < 1:
            raise ValueError(f"Expected history m >= 1, got {history!r}")
        if not (warmup == "random" or callable(warmup)):
            raise ValueError(f"Expected warmup 'random' or a callable h(frame) -> action, got {warmup!r}")
        if not _is_image_space(env.observation_space) and env.render_mode != "rgb_array":
            raise ValueError(
                "FoundationWorldEnv needs pixel frames: the wrapped env's observations are "
                f"{env.observation_space} and its render_mode is {env.render_mode!r}; "
                "make it with render_mode='rgb_array'"
            )
        self.predictor = make_predictor(predictor, world, **(predictor_kwargs or {})) if isinstance(predictor, str) else predictor
        self.segmenter = make_segmenter(segmenter, world, **(segmenter_kwargs or {})) if isinstance(segmenter, str) else segmenter
        self.warmup = warmup
        self.drop_static = drop_static
        self.slot = slot
        self.info_latency = info_latency
        self.max_wait_steps = max_wait_steps
        h, w = world.frame_size
        self.observation_space = spaces.Box(0, 255, (h, w, 3), np.uint8)
        self._rng = np.random.default_rng()
        self._track: LatentTrack | None = None
        self._frame: np.ndarray | None = None
        self._provided: tuple[int, Any, Prediction] | None = None

    @property
    def render_mode(self) -> str:
        return "rgb_array"

    @property
    def spec(self):
        """The Gymnasium spec, marked ``nondeterministic`` when the predictor cannot be seeded
        (a remote model server): then equal seeds need not give equal rollouts."""
        spec = super().spec
        if spec is not None and not spec.nondeterministic and not getattr(self.predictor, "deterministic", True):
            spec = dataclasses.replace(spec, nondeterministic=True)
            self._cached_spec = spec
        return spec

    # -- frames --------------------------------------------------------------------------
    def real_frame(self, obs: Any) -> np.ndarray:
        """The real env's frame for observation `obs`, converted and resized like observations."""
        raw = obs if _is_image_space(self.env.observation_space) else self.env.render()
        if raw is None or not hasattr(raw, "shape"):
            raise ValueError(f"Expected the wrapped env to give an image frame, got {type(raw).__name__}: {raw!r:.80}")
        return self._resize(to_rgb_frame(raw))

    def _resize(self, frame: np.ndarray) -> np.ndarray:
        h, w = self.world.frame_size
        if frame.shape[:2] == (h, w):
            return frame
        return cv2.resize(frame, (w, h), interpolation=cv2.INTER_AREA)

    def _warmup_action(self, frame: np.ndarray) -> Any:
        if self.warmup == "random":
            return self.env.action_space.sample()
        return self.warmup(frame)

    def _gather(self, seed: int | None) -> tuple[list[np.ndarray], list[Any], Any]:
        """Run the real env for m frames; retried from a fresh reset if it ends early."""
        for attempt in range(10):
            obs, info = self.env.reset(seed=seed if attempt == 0 else None)
            self.env.action_space.seed(int(self._rng.integers(2**31)))
            frames, actions = [self.real_frame(obs)], []
            for _ in range(self.m - 1):
                action = self._warmup_action(frames[-1])
                obs, _, terminated, truncated, info = self.env.step(action)
                actions.append(action)
                frames.append(self.real_frame(obs))
                if terminated or truncated:
                    break
            else:
                return frames, actions, obs
        raise RuntimeError(f"The real env ended within {self.m} warm-up steps in 10 tries; lower history m")

    def _segment(self, frames: list[np.ndarray]) -> list[Segmentation]:
        return self._name_objects(self.segmenter.segment_sequence(frames), frames)

    def _gather_in_view(self, seed: int | None):
        """:meth:`_gather`, then, while an object is out of view in the last frame (the lander
        starts at the top edge), run the real env on a frame at a time, the window sliding."""
        frames, actions, obs = self._gather(seed)
        segs = self._segment(frames)
        waited = 0
        while not all(m.any() for m in segs[-1].masks) and waited < self.max_wait_steps:
            action = self._warmup_action(frames[-1])
            obs, _, terminated, truncated, _ = self.env.step(action)
            frames = frames[1:] + [self.real_frame(obs)]
            actions = (actions[1:] + [action]) if actions else []
            waited += 1
            segs = self._segment(frames)
            if terminated or truncated:
                break
        return frames, actions, obs, segs, waited

    def _frames_from_options(self, options: dict[str, Any]) -> tuple[list[np.ndarray], list[Any]]:
        unknown = set(options) - _OPTIONS
        if unknown:
            raise ValueError(f"Unknown reset options {sorted(unknown)}; expected some of {sorted(_OPTIONS)}")
        raw = options["frames"]
        if isinstance(raw, np.ndarray) and raw.ndim in (3, 4):
            raw = list(raw)
        if not isinstance(raw, (list, tuple)) or not raw:
            raise ValueError(f"Expected options['frames'] to be a non-empty sequence of frames, got {type(raw).__name__}")
        frames = [self._resize(to_rgb_frame(f)) for f in raw]
        actions = list(options.get("actions", []))
        if len(actions) != len(frames) - 1:
            raise ValueError(f"Expected {len(frames) - 1} actions between {len(frames)} frames in options['actions'], got {len(actions)}")
        for a in actions:
            if not self.action_space.contains(a):
                raise ValueError(f"Expected actions in {self.action_space}, got {a!r} in options['actions']")
        return frames, actions

    # -- segmentation --------------------------------------------------------------------
    def _name_objects(self, segs: list[Segmentation], frames: list[np.ndarray]) -> list[Segmentation]:
        """Give the spec's names to masks of a segmenter that labels by itself (SAM)."""
        names = list(self.world.object_names)
        if all(set(names) <= set(s.labels) for s in segs):
            return segs
        first = segs[0]
        colors = []
        for m in first.masks:
            colors.append(frames[0][m].mean(axis=0) if m.any() else np.full(3, np.inf))
        pairs = sorted(
            (min(np.linalg.norm(colors[i] - np.asarray(c, float)) for c in self.world.object(n).colors), i, n)
            for i in range(len(first.labels))
            for n in names
        )
        chosen: dict[str, str] = {}
        for _, i, n in pairs:
            if n not in chosen and first.labels[i] not in chosen.values():
                chosen[n] = first.labels[i]
        missing = [n for n in names if n not in chosen]
        if missing:
            raise ValueError(f"Segmentation found {len(first.labels)} objects, none left for {missing}")
        out = []
        for s in segs:
            idx = [s.labels.index(chosen[n]) for n in names]
            out.append(Segmentation(names, s.masks[idx], s.extents[idx]))
        return out

    def _latents(self, segs: list[Segmentation]) -> tuple[np.ndarray, int]:
        """``(T, n, 2)`` centroids of the spec's objects, and how many were backfilled."""
        names = self.world.object_names
        points = [[centroid(s.mask(n)) for n in names] for s in segs]
        last = points[-1]
        missing = [n for n, p in zip(names, last) if p is None]
        if missing:
            raise ValueError(f"Segmentation found no {missing} in the last reset frame (objects found: {[n for n, p in zip(names, last) if p is not None]})")
        # An object hidden in an earlier reset frame takes its next visible position.
        backfilled = 0
        for t in range(len(points) - 2, -1, -1):
            for i, p in enumerate(points[t]):
                if p is None:
                    points[t][i] = points[t + 1][i]
                    backfilled += 1
        return np.asarray(points, float), backfilled

    # -- gymnasium API -------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        real_state = None
        if options and "frames" in options:
            frames, actions = self._frames_from_options(options)
            segs, waited = self._segment(frames), 0
        else:
            if options:
                raise ValueError(f"Unknown reset options {sorted(options)}; expected some of {sorted(_OPTIONS)}")
            frames, actions, obs, segs, waited = self._gather_in_view(seed)
            real_state = None if _is_image_space(self.env.observation_space) else np.asarray(obs)
        xy, backfilled = self._latents(segs)
        names = self.world.object_names
        held = set(static_labels([dict(zip(names, z)) for z in xy])) if self.drop_static else set()
        self._predicted = [n for n in names if n not in held]
        self._track = LatentTrack(names, xy, list(actions) + [None])
        self._z_ref = xy[-1].copy()
        extents = segs[-1].extents
        self._rebuilder = FrameRebuilder(frames[-1], extents, background_plate(frames, [s.extents for s in segs], self.world.background))
        self._fallbacks: dict[str, int] = {}
        self._steps = 0
        self._provided = None
        self.predictor.reset(self.slot, int(self._rng.integers(2**31)))
        self._frame = frames[-1]
        latent = self._track.latest()
        info = {
            "latent": latent,
            "safe": evaluate(self.world.safety, latent, self.world.frame_size),
            "real_frames": len(frames),
            "objects": list(names),
            "held_objects": sorted(held),
            "reset_backfilled": backfilled,
            "reset_waited": waited,
        }
        if real_state is not None:
            info["real_state"] = real_state
        return self._frame.copy(), info

    def prediction_request(self, action: Any) -> PredictionRequest:
        """What :meth:`step` with ``action`` will ask the predictor (nothing changes yet).

        A vector env asks the shared predictor for many envs at once with these, then hands
        each env its answer with :meth:`provide_prediction`.
        """
        self._check_action(action)
        track = self._track
        keep = [track.names.index(n) for n in self._predicted]
        actions = list(track.actions[:-1]) + [action]
        return PredictionRequest(tuple(self._predicted), track.xy[:, keep], actions, self.world.frame_size, slot=self.slot)

    def _check_action(self, action: Any) -> None:
        if self._track is None:
            raise gym.error.ResetNeeded("Call reset() before step()")
        if not self.action_space.contains(action):
            raise ValueError(f"Expected an action in {self.action_space}, got {action!r} ({type(action).__name__})")

    def provide_prediction(self, action: Any, prediction: Prediction) -> None:
        """Let the next :meth:`step`, if it is taken with ``action``, use ``prediction`` (the
        predictor's answer to ``prediction_request(action)``) instead of asking for it."""
        self._provided = (self._steps, action, prediction)

    def _provided_for(self, action: Any) -> Prediction | None:
        provided, self._provided = self._provided, None
        if provided is None or provided[0] != self._steps or not np.array_equal(provided[1], action):
            return None
        return provided[2]

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        pred = self._provided_for(action)  # a vector env may have asked for this step already
        if pred is None:
            pred = self.predictor.predict([self.prediction_request(action)])[0]
        else:
            self._check_action(action)
        track = self._track
        track.actions[-1] = action
        names = track.names
        keep = [names.index(n) for n in self._predicted]
        raw = np.asarray(pred.xy, float)
        fallback = pred.fallback
        if raw.shape != (len(keep), 2) or not np.isfinite(raw).all():
            raw = constant_velocity(track.xy[:, keep])
            fallback = "constant_velocity"
        xy = track.xy[-1].copy()
        for j, i in enumerate(keep):
            for c, coord in enumerate(("x", "y")):
                if coord in self.world.objects[i].coords:
                    xy[i, c] = raw[j, c]
        if fallback is not None:
            self._fallbacks[fallback] = self._fallbacks.get(fallback, 0) + 1
        track.append(xy)
        self._steps += 1
        frame, clipped = self._rebuilder.render(np.rint(xy - self._z_ref).astype(int))
        self._frame = frame
        latent = track.latest()
        fs = self.world.frame_size
        terminated = self.world.termination is not None and not evaluate(self.world.termination, latent, fs)
        info = {
            "latent": latent,
            "prediction": {"objects": list(self._predicted), "xy": raw.tolist(), "fallback": fallback},
            "safe": evaluate(self.world.safety, latent, fs),
            "predictor": pred.stats if self.info_latency else {k: v for k, v in pred.stats.items() if k != "latency_s"},
            "fallbacks": dict(self._fallbacks),
            "pixels_clipped": dict(zip(names, clipped.tolist())),
            "step": self._steps,
        }
        return frame.copy(), float(self.world.reward_per_step), bool(terminated), False, info

    def render(self) -> np.ndarray | None:
        """The current imagined frame (the last real one right after reset)."""
        return None if self._frame is None else self._frame.copy()
