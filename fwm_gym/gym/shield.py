"""``SafetyShield``: zero-shot safety prediction as a runtime monitor on the *real* env.

Before each real step the shield imagines ``k`` steps ahead from the last ``m`` real frames
(segmented with the world's segmenter, as :class:`~fwm_gym.gym.wrapper.FoundationWorldEnv` does),
once for every candidate action and every sample, and replaces a proposed action whose
predicted P(unsafe within k) exceeds ``threshold`` by the safest alternative.

* **Candidates.** Discrete actions: every action of the space. Continuous (``Box``) actions:
  the proposed action, the centre of the box, and for each dimension its low and its high
  bound with the other dimensions at the centre (``2 d + 2`` candidates); or the user's
  ``candidates``. All candidates are imagined every step, in the same batch as the proposed
  action: a batched predictor pays about the same for them, and ``info["shield"]`` can report
  every risk. Only the proposed action's risk decides whether to intervene.
* **The k - 1 steps after the first** repeat the candidate action by default
  (``continuations=0``): a candidate is "hold this action for k steps". (An image-based user
  policy cannot run here: the shield imagines latents, not frames.) Holding one action is
  itself unsafe over a long horizon (a cart pole pushed one way for 0.6 s falls whatever the
  first action was), so ``continuations=n`` asks instead whether the world can be kept safe
  *after* the candidate: each candidate is followed by every hold sequence and by ``n`` random
  action sequences (drawn from the discrete candidates, or uniformly from a ``Box``, per real
  step from the shield's seed; the same for every candidate),
  and a candidate's risk is that of its best continuation. This is a shooting estimate of
  whether the candidate leaves a safe way on; it is optimistic where the real policy would
  not find that way.
* **Samples.** ``samples`` rollouts per candidate, each in a slot of its own (its own random
  stream, seeded per real step from the shield's seed): P(unsafe within k) is the fraction of
  rollouts in which the world's safety predicate fails at some imagined step. A deterministic
  predictor (kinematic, learned, greedy LLM) gives one rollout per candidate (``samples`` is
  then 1), so its risks are 0 or 1. With ``keep_in_view`` (default) a rollout in which a
  segmented object's centroid leaves the frame counts as unsafe too: beyond it the shield (and
  an image controller) can no longer see the object. (A cart pole without termination can drive
  its cart off the frame before the pole falls: ``docs/lab/shield.md``.) A heading point (the
  lander's nose) is not segmented but computed from its body's mask, so it may lie outside the
  frame while its body is seen (the lander starts at the top edge, its nose above it), and is
  not checked.
* **Batching.** Each rollout is a latent-only :class:`~fwm_gym.pipeline.imagination.Imagination`, and
  every imagined step is one :func:`~fwm_gym.pipeline.imagination.step_all` over all candidates x
  continuations x samples rows (one ``predictor.predict`` call): exactly ``k`` calls per real
  step. The step engine is the imagined envs' own, so every answer goes through the package's
  guard (:func:`fwm_gym.predict.guard.guarded`), the world's constraints (the pole's rigid
  link to the cart, :mod:`fwm_gym.world.constraints`) and the spec's safety predicate.
* **Decision.** When the proposed action's risk is above ``threshold`` and some other candidate
  has a strictly lower risk, the lowest-risk candidate is taken; otherwise the proposed action
  is kept (``reason="no_safer_candidate"``). Ties among the lowest-risk candidates go to the
  first in candidate order (``prefer="first"``, the default) or to the one whose rollout earns
  the most of the spec's reward over the ``k`` steps (``prefer="reward"``: of a safe way, the
  one that serves the task best; its best continuation's, averaged over the samples, up to the
  rollout's imagined end). ``info["shield"]["value"]`` has each candidate's imagined return.
* **Backup.** With a ``backup`` controller (e.g. an agent of ``fwm-gym dream``:
  ``backup=RealAgent(DIR).act``), the first step on which the shield would replace the proposed
  action hands the episode to it until the episode ends (a latched takeover: the backup
  controller of the simplex architecture). It is called with the world's latent vector
  (:func:`~fwm_gym.pipeline.observation.latent_vector` of the last real frames' segmented
  centroids, what ``fwm-gym dream --observe segmented`` agents read) and returns the action;
  while it drives, the shield imagines nothing (``reason="backup"``).
* **Fail-safe.** When the prediction fails (the predictor raises, the guard replaces any row's
  answer by its constant-velocity fallback, or an object is not in view in the last frame),
  the shield does not judge: ``info["shield"]["status"]`` is ``"failed"`` with the reason, the
  failure is counted, and the action is the user's choice of ``fallback``: ``"pass"`` (the
  proposed action) or ``"default"`` (``default_action``).

``info["shield"]`` of each step: ``proposed``, ``action`` (the one the real env took),
``intervened``, ``status`` (``"ok"`` or ``"failed"``), ``reason``, ``candidates``, ``risk`` (one
P(unsafe within k) per candidate; ``None`` where the prediction failed), ``risk_proposed``,
``value`` (each candidate's imagined return; ``None`` where the prediction failed),
``samples``, ``continuations`` (rollout continuations per candidate), ``frames`` (real frames
the rollouts started from), ``predictor_calls``, ``fallbacks`` (guard fallbacks this step),
``seconds`` (the shield's time this step), and the episode's running ``interventions`` and ``failures``.

**The episode** (``env.episode``, :mod:`fwm_gym.gym.episode`): the real rows seen and the actions
taken; with ``observe=True`` the pretrained experts are shown them after every real step.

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
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np

from fwm_gym.gym.candidates import box_candidates, check_candidates, random_sequences
from fwm_gym.gym.episode import EpisodeRecord
from fwm_gym.pipeline.imagination import Imagination, step_all
from fwm_gym.pipeline.observation import latent_vector
from fwm_gym.pipeline.perception import Perception
from fwm_gym.pipeline.segment import Segmentation, Segmenter, make_segmenter
from fwm_gym.predict import Predictor, make_predictor
from fwm_gym.world.worlds import World, get_world

__all__ = ["SafetyShield", "FALLBACKS", "PREFER", "box_candidates"]

FALLBACKS = ("pass", "default")
"""What the shield does when its prediction fails: pass the proposed action through, or hold
``default_action``."""

PREFER = ("first", "reward")
"""Which of the equally safest candidates the shield takes: the first in candidate order, or the
one of the highest imagined return (the spec's reward over the rollout)."""


def _plain(action: Any) -> Any:
    """A JSON-friendly copy of an action (numbers and lists)."""
    arr = np.asarray(action)
    return arr.item() if arr.ndim == 0 else arr.tolist()


class SafetyShield(gym.Wrapper):
    """A real env whose actions are checked by imagining ``k`` steps ahead (see the module docstring).

    Args:
        env: the real env (e.g. ``gym.make("fwm/CartPolePixels-v0", terminate=False)``); its
            frames are its image observations or ``env.render()`` (``"rgb_array"``).
        world: the world's name in :mod:`fwm_gym.world.worlds` (``"cartpole"``, ``"lunar_lander"``,
            ...) or a :class:`~fwm_gym.world.worlds.World`: its spec gives the objects, the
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
        segmenter: ``"color"`` (default), ``"sam"``, or a :class:`~fwm_gym.pipeline.segment.Segmenter`.
        segmenter_kwargs: keyword arguments of the segmenter factory.
        seed: seeds the rollouts' random streams (``reset(seed=...)`` reseeds them).
        keep_in_view: an imagined segmented object whose centroid leaves the frame makes its rollout
            unsafe (see the module docstring).
        continuations: ``0`` (default): each candidate is held for the ``k`` steps; ``n > 0``:
            each candidate is followed by every hold sequence and ``n`` random action sequences,
            and its risk is its best continuation's (see the module docstring).
        prefer: among the candidates of the lowest risk, ``"first"`` (default) takes the first in
            candidate order, ``"reward"`` the one of the highest imagined return.
        backup: ``f(latent_vector) -> action``, the controller that takes over for the rest of
            the episode from the first step the shield would replace an action (see the module
            docstring); ``None`` (default): the shield replaces actions step by step.
        observe: show a predictor with ``observe`` and ``unpin`` (the pretrained experts) the
            real episode after every real step (:mod:`fwm_gym.gym.episode`; default: no).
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
        keep_in_view: bool = True,
        continuations: int = 0,
        prefer: str = "first",
        backup: Callable[[np.ndarray], Any] | None = None,
        observe: bool = False,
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
        if prefer not in PREFER:
            raise ValueError(f"Expected prefer in {list(PREFER)}, got {prefer!r}")
        self.m = int(spec.history if m is None else m)
        if self.m < 1:
            raise ValueError(f"Expected m >= 1 real frames, got {m!r}")
        if int(samples) < 1:
            raise ValueError(f"Expected samples >= 1, got {samples!r}")
        if not (isinstance(continuations, (int, np.integer)) and continuations >= 0):
            raise ValueError(f"Expected continuations >= 0 (0: hold each candidate), got {continuations!r}")
        space = env.action_space
        if continuations and isinstance(space, gym.spaces.Box) and not space.is_bounded():
            raise ValueError(f"Random continuations draw from the action space, which must be bounded; got {space}")
        if fallback == "default" and (default_action is None or not env.action_space.contains(default_action)):
            raise ValueError(f"fallback='default' needs a default_action in {env.action_space}, got {default_action!r}")
        Perception.check_pixels(env)
        self.k, self.threshold, self.fallback, self.default_action = int(k), float(threshold), fallback, default_action
        self.keep_in_view, self.continuations, self.prefer = bool(keep_in_view), int(continuations), prefer
        self.predictor = make_predictor(predictor, spec, **(predictor_kwargs or {})) if isinstance(predictor, str) else predictor
        self.observe = bool(observe) and all(callable(getattr(self.predictor, f, None)) for f in ("observe", "unpin"))
        stochastic = not getattr(self.predictor, "deterministic", True) or _samples_llm(self.predictor)
        self.samples = int(samples) if stochastic else 1
        seg = make_segmenter(segmenter, spec, **(segmenter_kwargs or {})) if isinstance(segmenter, str) else segmenter
        self.perception = Perception(spec, seg)
        self._fixed = check_candidates(env.action_space, candidates)
        space = env.action_space
        n_candidates = len(self._fixed) + 1 if isinstance(space, gym.spaces.Box) else len(self._fixed)  # the proposed one first
        if isinstance(space, gym.spaces.Box) and not self._fixed:
            n_candidates = 2 * int(np.prod(space.shape)) + 2
        # Continuations per candidate: the hold sequences of every candidate, then the random ones.
        n_follow = 1 if self.continuations == 0 else n_candidates + self.continuations
        self._slots = [self.predictor.open_slot() for _ in range(n_candidates * n_follow * self.samples)]
        self._rng = np.random.default_rng(seed)
        self._frames: deque[Segmentation] = deque(maxlen=self.m)
        self._actions: deque[Any] = deque(maxlen=self.m - 1) if self.m > 1 else deque(maxlen=0)
        self.interventions = 0
        self.failures = 0
        self.values: list[float] = []  # each candidate's imagined return at the last step (risks)
        if backup is not None and not callable(backup):
            raise ValueError(f"Expected backup to be a callable f(latent_vector) -> action, got {backup!r}")
        self.backup, self.latched = backup, False
        self.episode = EpisodeRecord()  # the real centroids since the reset, and the actions taken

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
        self.episode.clear()
        if self.observe:
            self.predictor.unpin()  # type: ignore[attr-defined]
        self._see(obs)
        self.interventions = self.failures = 0
        self.latched = False
        return obs, info

    def _see(self, obs: Any) -> None:
        frame = self.perception.real_frame(self.env, obs)
        self._frames.append(self.perception.segment([frame])[0])
        self.episode.see_frames(self.perception, list(self._frames))
        if self.observe and (request := self.episode.request(self.perception.world_spec, getattr(self.predictor, "context", 32))):
            self.predictor.observe(request)  # type: ignore[attr-defined]

    def _follow(self, candidates: list[Any]) -> list[list[Any]] | None:
        """The continuations of the first imagined step: ``None`` (hold the candidate), or the
        hold sequence of every candidate and ``continuations`` random sequences of ``k - 1``
        actions."""
        if self.continuations == 0:
            return None
        random = random_sequences(self.env.action_space, self._fixed, self._rng, self.continuations, self.k - 1)
        return [[c] * (self.k - 1) for c in candidates] + random

    def risks(self, candidates: list[Any]) -> tuple[list[float], int]:
        """P(unsafe within k) of each candidate from the last real frames (held for ``k`` steps,
        or its best continuation's), and the guard's fallbacks; ``k`` batched predictor calls.
        Each candidate's imagined return (the spec's reward summed up to the rollout's imagined
        end; its best continuation's, averaged over the samples) is left in :attr:`values`.
        Raises whatever the predictor or the segmentation raises (an object not in view:
        ``ValueError``)."""
        spec = self.world.world_spec
        xy, _ = self.perception.latents(list(self._frames))
        past = list(self._actions)  # the len(xy) - 1 real actions between the frames
        follow = self._follow(candidates)
        n_follow = 1 if follow is None else len(follow)
        rows = [(c, q, j) for c in range(len(candidates)) for q in range(n_follow) for j in range(self.samples)]
        slots = self._slots[: len(rows)]
        for slot in slots:
            self.predictor.reset(slot, int(self._rng.integers(2**31)))
        # One latent-only imagination a rollout, all stepped by the package's step engine
        # (guard, the world's constraints, the safety predicate): exactly k predictor calls.
        ims = [Imagination(spec, None, past, None, xy, slot=s, max_steps=self.k) for s in slots]
        # The action of imagined step t of each row (its candidate's, or its continuation's).
        plans = [[candidates[c]] * self.k if follow is None else [candidates[c], *follow[q]] for c, q, _ in rows]
        unsafe, ended, earned = np.zeros(len(rows), bool), np.zeros(len(rows), bool), np.zeros(len(rows))
        height, width = spec.frame_size
        seen = [i for i, o in enumerate(spec.objects) if o.heading is None]  # not the heading points
        for t in range(self.k):
            for i, st in enumerate(step_all(self.predictor, ims, [plan[t] for plan in plans])):
                unsafe[i] |= not st.safe
                if not ended[i]:
                    earned[i] += st.reward
                    ended[i] = st.terminated
                if self.keep_in_view:
                    nxt = ims[i].track.xy[-1][seen]  # the step's constrained latent of the segmented objects
                    unsafe[i] |= bool(((nxt < 0) | (nxt >= [width, height])).any())
        fallbacks = sum(im.fallbacks.get("constant_velocity", 0) for im in ims)
        shape = (len(candidates), n_follow, self.samples)
        risk, value = unsafe.reshape(shape).mean(axis=2), earned.reshape(shape).mean(axis=2)
        per = risk.min(axis=1)
        # Each candidate's value: its best continuation's among the ones of its (lowest) risk.
        self.values = [float(v[r == r.min()].max()) for r, v in zip(risk, value)]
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
            "continuations": 1 if self.continuations == 0 else len(candidates) + self.continuations,
            "frames": len(self._frames),
            "predictor_calls": 0,
            "fallbacks": 0,
        }
        risk: list[float] = []
        if self.latched:  # the backup drives to the episode's end
            chosen, problem = self._backup_action()
            if problem is None:
                report.update(status="ok", reason="backup", risk=None, risk_proposed=None, value=None)
        else:
            try:
                risk, fallbacks = self.risks(candidates)
                report.update(predictor_calls=self.k, fallbacks=fallbacks)
                problem = f"the guard replaced {fallbacks} predicted step(s) by constant velocity" if fallbacks else None
            except Exception as exc:  # any failure of the prediction is reported, never silent
                risk, problem = [], f"{type(exc).__name__}: {exc}"
        if problem is None and not self.latched:
            chosen, reason = self._decide(candidates, risk, proposed_index, action)
            if reason == "replaced" and self.backup is not None:
                self.latched = True
                chosen, problem = self._backup_action()
                reason = "backup"
            if problem is None:
                report.update(status="ok", reason=reason, risk=risk, risk_proposed=risk[proposed_index], value=list(self.values))
        if problem is not None:
            self.failures += 1
            chosen = action if self.fallback == "pass" else self.default_action
            report.update(status="failed", reason=problem, risk=None, risk_proposed=None, value=None, policy=self.fallback)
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
        self.episode.took(chosen)
        self._see(obs)
        info = dict(info)
        info["shield"] = report
        return obs, reward, terminated, truncated, info

    def _backup_action(self) -> tuple[Any, str | None]:
        """The backup's action on the last real frames' latent vector, or ``(None, why)`` where
        the frames give none (an object not in view). An action outside the action space is a
        ``ValueError``."""
        try:
            xy, _ = self.perception.latents(list(self._frames))
        except ValueError as exc:
            return None, f"backup: {exc}"
        assert self.backup is not None
        chosen = self.backup(latent_vector(self.world.world_spec, xy))
        if not self.env.action_space.contains(chosen):
            raise ValueError(f"The backup controller returned {chosen!r}, not an action in {self.env.action_space}")
        return chosen, None

    def _decide(self, candidates: list[Any], risk: list[float], proposed: int, action: Any) -> tuple[Any, str | None]:
        """The action to take on the predicted risks, and why it differs (``None``: accepted)."""
        if risk[proposed] <= self.threshold:
            return action, None
        best = int(np.argmin(risk))  # the first of equal risks
        if self.prefer == "reward":
            lowest = [i for i, r in enumerate(risk) if r == risk[best]]
            best = max(lowest, key=lambda i: self.values[i])  # the first of equal values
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
