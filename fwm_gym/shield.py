"""``SafetyShield``: zero-shot safety prediction as a runtime monitor on the *real* env.

Before each real step the shield imagines ``k`` steps ahead from the last ``m`` real frames
(segmented with the world's segmenter, as :class:`~fwm_gym.wrapper.FoundationWorldEnv` does),
once for every candidate action and every sample, and replaces a proposed action whose
predicted P(unsafe within k) exceeds ``threshold`` by the safest alternative.

* **Candidates.** Discrete actions: every action of the space. Continuous (``Box``) actions:
  the proposed action, the centre of the box, and for each dimension its low and its high
  bound with the other dimensions at the centre (``2 d + 2`` candidates); or the user's
  ``candidates``. All candidates are imagined every step, in the same batch as the proposed
  action: a batched predictor pays about the same for them, and ``info["shield"]`` can report
  every risk. Only the proposed action's risk decides whether to intervene.
* **The k - 1 steps after the first** repeat the candidate action: a candidate is "hold this
  action for k steps". (An image-based user policy cannot run here: the shield imagines
  latents, not frames.)
* **Samples.** ``samples`` rollouts per candidate, each in a slot of its own (its own random
  stream, seeded per real step from the shield's seed): P(unsafe within k) is the fraction of
  rollouts in which the world's safety predicate fails at some imagined step. A deterministic
  predictor (kinematic, learned, greedy LLM) gives one rollout per candidate (``samples`` is
  then 1), so its risks are 0 or 1.
* **Batching.** Every imagined step is one ``predictor.predict`` call over all
  candidates x samples rows: exactly ``k`` calls per real step. Every answer goes through the
  package's guard (:func:`fwm_gym.predict.guard.guarded`).
* **Decision.** When the proposed action's risk is above ``threshold`` and some other candidate
  has a strictly lower risk, the lowest-risk candidate is taken (ties: the first in candidate
  order); otherwise the proposed action is kept (``reason="no_safer_candidate"``).
* **Fail-safe.** When the prediction fails (the predictor raises, the guard replaces any row's
  answer by its constant-velocity fallback, or an object is not in view in the last frame),
  the shield does not judge: ``info["shield"]["status"]`` is ``"failed"`` with the reason, the
  failure is counted, and the action is the user's choice of ``fallback``: ``"pass"`` (the
  proposed action) or ``"default"`` (``default_action``).

``info["shield"]`` of each step: ``proposed``, ``action`` (the one the real env took),
``intervened``, ``status`` (``"ok"`` or ``"failed"``), ``reason``, ``candidates``, ``risk`` (one
P(unsafe within k) per candidate; ``None`` where the prediction failed), ``risk_proposed``,
``samples``, ``frames`` (real frames the rollouts started from), ``predictor_calls``,
``fallbacks`` (guard fallbacks this step), ``seconds`` (the shield's time this step), and the
episode's running ``interventions`` and ``failures``.

Example:
    >>> import gymnasium as gym, fwm_gym
    >>> env = SafetyShield(gym.make("fwm/CartPolePixels-v0", terminate=False), world="cartpole", predictor="constant-velocity", k=5)
    >>> frame, info = env.reset(seed=0)
    >>> frame, reward, terminated, truncated, info = env.step(1)
    >>> info["shield"]["candidates"], info["shield"]["risk"], info["shield"]["intervened"]
    ([0, 1], [0.0, 0.0], False)
"""

from __future__ import annotations

import time
from collections import deque
from typing import Any

import gymnasium as gym
import numpy as np

from fwm_gym.perception import Perception
from fwm_gym.predict import Predictor, make_predictor
from fwm_gym.predict.base import Prediction, PredictionRequest
from fwm_gym.predict.guard import guarded
from fwm_gym.safety import is_safe
from fwm_gym.segment import Segmentation, Segmenter, make_segmenter
from fwm_gym.worlds import World, get_world

__all__ = ["SafetyShield", "FALLBACKS", "box_candidates"]

FALLBACKS = ("pass", "default")
"""What the shield does when its prediction fails: pass the proposed action through, or hold
``default_action``."""


def box_candidates(space: gym.spaces.Box, proposed: Any) -> list[np.ndarray]:
    """The continuous candidate set: ``proposed``, the box's centre, and per dimension its low
    and high bound with the other dimensions at the centre (``2 d + 2`` actions).

    Example:
        >>> space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        >>> [c.tolist() for c in box_candidates(space, np.array([0.5, 0.5], np.float32))]
        [[0.5, 0.5], [0.0, 0.0], [-1.0, 0.0], [1.0, 0.0], [0.0, -1.0], [0.0, 1.0]]
    """
    low, high = np.asarray(space.low, float).ravel(), np.asarray(space.high, float).ravel()
    if not (np.isfinite(low).all() and np.isfinite(high).all()):
        raise ValueError(f"Expected a bounded Box action space for the default candidates, got {space}; pass candidates=[...]")
    centre = (low + high) / 2
    out = [np.asarray(proposed, space.dtype), centre.reshape(space.shape).astype(space.dtype)]
    for i in range(len(low)):
        for bound in (low[i], high[i]):
            c = centre.copy()
            c[i] = bound
            out.append(c.reshape(space.shape).astype(space.dtype))
    return out


def _plain(action: Any) -> Any:
    """A JSON-friendly copy of an action (numbers and lists)."""
    arr = np.asarray(action)
    return arr.item() if arr.ndim == 0 else arr.tolist()


class SafetyShield(gym.Wrapper):
    """A real env whose actions are checked by imagining ``k`` steps ahead (see the module docstring).

    Args:
        env: the real env (e.g. ``gym.make("fwm/CartPolePixels-v0", terminate=False)``); its
            frames are its image observations or ``env.render()`` (``"rgb_array"``).
        world: the world's name in :mod:`fwm_gym.worlds` (``"cartpole"``, ``"lunar_lander"``,
            ...) or a :class:`~fwm_gym.worlds.World`: its spec gives the objects, the
            segmenter's palette and the safety predicate.
        predictor: a name of :func:`fwm_gym.predict.make_predictor` (``"llm"``, the default,
            ``"constant-velocity"``, ...) or a :class:`~fwm_gym.predict.Predictor`.
        predictor_kwargs: keyword arguments of the factory (a named predictor only).
        k: imagined steps per real step (>= 1).
        threshold: the largest accepted P(unsafe within k), in ``[0, 1]``.
        m: real frames the rollouts start from (default: the spec's ``history``).
        samples: rollouts per candidate for a predictor that is not deterministic or samples
            (LLM with a temperature); a deterministic one uses 1.
        fallback: ``"pass"`` (the proposed action) or ``"default"`` (``default_action``) when
            the prediction fails.
        default_action: the action held with ``fallback="default"`` (required then).
        candidates: the candidate actions (default: all discrete actions; for a ``Box``, see
            :func:`box_candidates`). With a ``Box``, the proposed action is always added first.
        segmenter: ``"color"`` (default), ``"sam"``, or a :class:`~fwm_gym.segment.Segmenter`.
        segmenter_kwargs: keyword arguments of the segmenter factory.
        seed: seeds the rollouts' random streams (``reset(seed=...)`` reseeds them).
    """

    def __init__(
        self,
        env: gym.Env,
        world: str | World = "cartpole",
        predictor: str | Predictor = "llm",
        predictor_kwargs: dict[str, Any] | None = None,
        k: int = 10,
        threshold: float = 0.5,
        m: int | None = None,
        samples: int = 1,
        fallback: str = "pass",
        default_action: Any = None,
        candidates: list[Any] | None = None,
        segmenter: str | Segmenter = "color",
        segmenter_kwargs: dict[str, Any] | None = None,
        seed: int | None = None,
    ):
        super().__init__(env)
        self.world = get_world(world)
        spec = self.world.world_spec
        if not (isinstance(k, (int, np.integer)) and k >= 1):
            raise ValueError(f"Expected k >= 1 imagined steps, got {k!r}")
        if not (isinstance(threshold, (int, float)) and 0.0 <= threshold <= 1.0):
            raise ValueError(f"Expected threshold in [0, 1], got {threshold!r}")
        if fallback not in FALLBACKS:
            raise ValueError(f"Expected fallback in {list(FALLBACKS)}, got {fallback!r}")
        self.m = int(spec.history if m is None else m)
        if self.m < 1:
            raise ValueError(f"Expected m >= 1 real frames, got {m!r}")
        if int(samples) < 1:
            raise ValueError(f"Expected samples >= 1, got {samples!r}")
        if fallback == "default" and (default_action is None or not env.action_space.contains(default_action)):
            raise ValueError(f"fallback='default' needs a default_action in {env.action_space}, got {default_action!r}")
        Perception.check_pixels(env)
        self.k, self.threshold, self.fallback, self.default_action = int(k), float(threshold), fallback, default_action
        self.predictor = make_predictor(predictor, spec, **(predictor_kwargs or {})) if isinstance(predictor, str) else predictor
        stochastic = not getattr(self.predictor, "deterministic", True) or _samples_llm(self.predictor)
        self.samples = int(samples) if stochastic else 1
        seg = make_segmenter(segmenter, spec, **(segmenter_kwargs or {})) if isinstance(segmenter, str) else segmenter
        self.perception = Perception(spec, seg)
        self._fixed = self._check_candidates(candidates)
        space = env.action_space
        n_candidates = len(self._fixed) + 1 if isinstance(space, gym.spaces.Box) else len(self._fixed)  # the proposed one first
        if isinstance(space, gym.spaces.Box) and not self._fixed:
            n_candidates = 2 * int(np.prod(space.shape)) + 2
        self._slots = [self.predictor.open_slot() for _ in range(n_candidates * self.samples)]
        self._rng = np.random.default_rng(seed)
        self._frames: deque[Segmentation] = deque(maxlen=self.m)
        self._actions: deque[Any] = deque(maxlen=self.m - 1) if self.m > 1 else deque(maxlen=0)
        self.interventions = 0
        self.failures = 0

    def _check_candidates(self, candidates: list[Any] | None) -> list[Any]:
        space = self.env.action_space
        if candidates is not None:
            if not candidates:
                raise ValueError("Expected a non-empty list of candidate actions")
            for c in candidates:
                if not space.contains(np.asarray(c, space.dtype) if isinstance(space, gym.spaces.Box) else c):
                    raise ValueError(f"Expected candidate actions in {space}, got {c!r}")
            return list(candidates)
        if isinstance(space, gym.spaces.Discrete):
            return [int(space.start) + i for i in range(int(space.n))]
        if isinstance(space, gym.spaces.Box):
            return []  # built around each proposed action
        raise ValueError(f"Expected a Discrete or Box action space, got {space}; pass candidates=[...]")

    def _candidates(self, proposed: Any) -> list[Any]:
        space = self.env.action_space
        if isinstance(space, gym.spaces.Box):
            if self._fixed:
                return [np.asarray(proposed, space.dtype), *(np.asarray(c, space.dtype) for c in self._fixed)]
            return box_candidates(space, proposed)
        return list(self._fixed)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        if seed is not None:
            self._rng = np.random.default_rng([seed, 1])
        obs, info = self.env.reset(seed=seed, options=options)
        self._frames.clear()
        self._actions.clear()
        self._see(obs)
        self.interventions = self.failures = 0
        return obs, info

    def _see(self, obs: Any) -> None:
        frame = self.perception.real_frame(self.env, obs)
        self._frames.append(self.perception.segment([frame])[0])

    def risks(self, candidates: list[Any]) -> tuple[list[float], int]:
        """P(unsafe within k) of each candidate held for ``k`` steps from the last real frames,
        and the guard's fallbacks; ``k`` batched predictor calls. Raises whatever the
        predictor or the segmentation raises (an object not in view: ``ValueError``)."""
        spec = self.world.world_spec
        xy, _ = self.perception.latents(list(self._frames))
        past = list(self._actions)  # the len(xy) - 1 real actions between the frames
        rows = [(c, j) for c in range(len(candidates)) for j in range(self.samples)]
        slots = self._slots[: len(rows)]
        for slot in slots:
            self.predictor.reset(slot, int(self._rng.integers(2**31)))
        histories = [xy.copy() for _ in rows]
        acts = [[*past, candidates[c]] for c, _ in rows]
        unsafe = np.zeros(len(rows), bool)
        fallbacks = 0
        for _ in range(self.k):
            requests = [PredictionRequest.for_world(spec, h, a, slot=s, observed=len(xy)) for h, a, s in zip(histories, acts, slots)]
            answers: list[Prediction] = self.predictor.predict(requests)
            for i, (req, answer) in enumerate(zip(requests, answers)):
                used = guarded(req, answer)
                fallbacks += used.fallback == "constant_velocity"
                histories[i] = np.concatenate([histories[i], used.xy[None]])
                acts[i].append(candidates[rows[i][0]])
                unsafe[i] |= not is_safe(spec, dict(zip(spec.object_names, map(tuple, used.xy))))
        per = unsafe.reshape(len(candidates), self.samples).mean(axis=1)
        return [float(r) for r in per], fallbacks

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict[str, Any]]:
        if not self.env.action_space.contains(action):
            raise ValueError(f"Expected an action in {self.env.action_space}, got {action!r} ({type(action).__name__})")
        tic = time.perf_counter()
        candidates = self._candidates(action)
        proposed_index = 0 if isinstance(self.env.action_space, gym.spaces.Box) else candidates.index(action)
        report: dict[str, Any] = {
            "proposed": _plain(action),
            "candidates": [_plain(c) for c in candidates],
            "samples": self.samples,
            "frames": len(self._frames),
            "predictor_calls": 0,
            "fallbacks": 0,
        }
        try:
            risk, fallbacks = self.risks(candidates)
            report.update(predictor_calls=self.k, fallbacks=fallbacks)
            problem = f"the guard replaced {fallbacks} predicted step(s) by constant velocity" if fallbacks else None
        except Exception as exc:  # any failure of the prediction is reported, never silent
            risk, problem = [], f"{type(exc).__name__}: {exc}"
        if problem is None:
            chosen, reason = self._decide(candidates, risk, proposed_index, action)
            report.update(status="ok", reason=reason, risk=risk, risk_proposed=risk[proposed_index])
        else:
            self.failures += 1
            chosen = action if self.fallback == "pass" else self.default_action
            report.update(status="failed", reason=problem, risk=None, risk_proposed=None, policy=self.fallback)
        intervened = not _same(chosen, action)
        self.interventions += intervened
        report.update(
            action=_plain(chosen),
            intervened=intervened,
            interventions=self.interventions,
            failures=self.failures,
            seconds=time.perf_counter() - tic,
        )
        obs, reward, terminated, truncated, info = self.env.step(chosen)
        self._actions.append(chosen)
        self._see(obs)
        info = dict(info)
        info["shield"] = report
        return obs, reward, terminated, truncated, info

    def _decide(self, candidates: list[Any], risk: list[float], proposed: int, action: Any) -> tuple[Any, str | None]:
        """The action to take on the predicted risks, and why it differs (``None``: accepted)."""
        if risk[proposed] <= self.threshold:
            return action, None
        best = int(np.argmin(risk))  # the first of equal risks
        if risk[best] < risk[proposed]:
            return candidates[best], "replaced"
        return action, "no_safer_candidate"


def _same(a: Any, b: Any) -> bool:
    return bool(np.array_equal(np.asarray(a), np.asarray(b)))


def _samples_llm(predictor: Any) -> bool:
    """Whether an LLM predictor samples its digits (a temperature above 0): seeded, but each
    rollout then differs, so several are worth drawing."""
    sampling = getattr(predictor, "sampling", None)
    return sampling is not None and float(getattr(sampling, "temperature", 0.0)) > 0.0
