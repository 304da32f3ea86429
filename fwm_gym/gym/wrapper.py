"""``FoundationWorldEnv``: a pixel environment turned into an imagined one (a Gymnasium adapter).

``reset`` gathers ``m`` real frames (:mod:`fwm_gym.pipeline.perception`) or takes them from ``options``;
``step`` never touches the real env: it asks the predictor and advances the imagined episode
(:mod:`fwm_gym.pipeline.imagination`: guard, Algorithm 2, predicates on the predicted latent).

Example:
    >>> import gymnasium as gym, fwm_gym
    >>> env = gym.make("FWM-CartPole-v0", predictor="constant-velocity")
    >>> frame, info = env.reset(seed=0)
    >>> frame.shape, sorted(info["latent"])
    ((96, 144, 3), ['cart', 'pole'])
    >>> frame, reward, terminated, truncated, info = env.step(1)
    >>> info["safe"], info["cost"], reward
    (True, 0.0, 1.0)
    >>> env = gym.make("FWM-CartPole-v0", predictor="constant-velocity", observation="latent")
    >>> env.reset(seed=0)[0].shape  # cart x, pole x, pole y, their velocities, the pole's angle and its rate
    (8,)
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.envs.registration import EnvSpec

from fwm_gym.gym.envspec import imagined_spec, named
from fwm_gym.pipeline.imagination import Imagination, ImaginedStep, step_all
from fwm_gym.pipeline.observation import check_observation, latent_space, latent_vector
from fwm_gym.pipeline.perception import Perception
from fwm_gym.pipeline.segment import Segmenter, make_segmenter
from fwm_gym.predict import Prediction, PredictionRequest, Predictor, make_predictor
from fwm_gym.world.spec import WorldSpec, load_spec

__all__ = ["FoundationWorldEnv"]


class FoundationWorldEnv(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """The imagined world of a pixel environment (see the module docstring).

    Args:
        env: the real env; its frames are its image observations or ``env.render()`` (``"rgb_array"``).
        world_spec: a shipped name (``"cartpole"``), a ``.json`` path, a dict or a :class:`WorldSpec`.
        predictor: a name of :func:`fwm_gym.predict.make_predictor` (``"llm"``, the default, is the
            embedded Gemma 3 270M) or a :class:`~fwm_gym.predict.Predictor` (shared by envs).
        predictor_kwargs, segmenter_kwargs: keyword arguments of the factories.
        segmenter: ``"color"`` (default), ``"sam"``, or a :class:`~fwm_gym.pipeline.segment.Segmenter`.
        history: ``m``, the real frames gathered at reset (default: the spec's).
        warmup: the ``m - 1`` real actions at reset: ``"random"`` (seeded by ``reset``) or ``h(frame)``.
        drop_static: hold the objects that never moved over the reset frames (paper's filter).
        info_latency: also put the predictor's latency in ``info`` (off: check_env wants equal infos per seed).
        max_wait_steps: at most this many extra real steps at reset until every object is in view.
        max_episode_steps: imagined steps before truncation (default: the spec's).
        observation: ``"frame"`` (default: the imagined frame, HWC uint8) or ``"latent"`` (a
            ``Box`` vector of the predicted centroids and their velocities, normalised to the
            frame: :mod:`fwm_gym.pipeline.observation`).
        render_mode: ``"rgb_array"`` (default: ``render()`` is the imagined frame) or ``None``
            (``render()`` returns ``None``; the observation is unchanged).

    ``info`` of ``step``: latent, prediction, safe, cost (1.0 where the safety predicate fails,
    else 0.0: Safety-Gymnasium's convention), predictor (its figures), fallbacks,
    pixels_clipped (per object; empty with a latent observation, whose frame is rebuilt only
    when ``render()`` asks), step. The reward is the spec's (:mod:`fwm_gym.world.rewards`) on the new latent.

    ``env.unwrapped`` is the *real* simulator (Gymnasium's convention for wrappers); the
    imagined state is this wrapper's: ``fwm_gym.gym.vector.find_world(env).imagination.latest()``.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 50}

    def __init__(
        self,
        env: gym.Env,
        world_spec: str | dict | WorldSpec = "cartpole",
        predictor: str | Predictor = "llm",
        predictor_kwargs: dict[str, Any] | None = None,
        segmenter: str | Segmenter = "color",
        segmenter_kwargs: dict[str, Any] | None = None,
        history: int | None = None,
        warmup: str | Callable[[np.ndarray], Any] = "random",
        drop_static: bool = False,
        info_latency: bool = False,
        max_wait_steps: int = 50,
        max_episode_steps: int | None = None,
        observation: str = "frame",
        render_mode: str | None = "rgb_array",
    ):
        # The arguments, JSON-safe (the comprehension's first iterable is evaluated here: these locals).
        gym.utils.RecordConstructorArgs.__init__(self, **{k: named(v) for k, v in locals().items() if k not in ("self", "env", "__class__")})
        spec = load_spec(world_spec)
        gym.Wrapper.__init__(self, env)
        self.world_spec = spec
        self.m = int(history if history is not None else spec.history)
        if self.m < 1:
            raise ValueError(f"Expected history m >= 1, got {history!r}")
        if not (warmup == "random" or callable(warmup)):
            raise ValueError(f"Expected warmup 'random' or a callable h(frame) -> action, got {warmup!r}")
        Perception.check_pixels(env)
        self.predictor = make_predictor(predictor, spec, **(predictor_kwargs or {})) if isinstance(predictor, str) else predictor
        self.segmenter = make_segmenter(segmenter, spec, **(segmenter_kwargs or {})) if isinstance(segmenter, str) else segmenter
        self.perception = Perception(spec, self.segmenter)
        self.slot = self.predictor.open_slot()
        self.warmup, self.drop_static, self.info_latency, self.max_wait_steps = warmup, drop_static, info_latency, max_wait_steps
        self.max_episode_steps = int(max_episode_steps or spec.max_episode_steps)
        self.observation = check_observation(observation)
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"Expected render_mode None or 'rgb_array' (imagined worlds render only frames), got {render_mode!r}")
        self._render_mode = render_mode
        # The real env's frame rate (a video of the imagined world plays at the real speed).
        self.metadata = {**type(self).metadata, "render_fps": env.metadata.get("render_fps", type(self).metadata["render_fps"])}
        self.observation_space = latent_space(spec) if self.observation == "latent" else gym.spaces.Box(0, 255, (*spec.frame_size, 3), np.uint8)
        self._rng = np.random.default_rng()
        # Random warm-up actions come from a copy of the action space seeded by reset: the
        # user's env.action_space (and its seed) is never touched.
        self._warmup_space = copy.deepcopy(env.action_space)
        self.imagination: Imagination | None = None
        self._frame: np.ndarray | None = None
        self._step: ImaginedStep | None = None  # a latent observation's step, its frame not yet rebuilt

    render_mode = property(lambda self: self._render_mode)

    @property
    def spec(self) -> EnvSpec | None:  # type: ignore[override]
        """The Gymnasium spec, JSON-safe (:func:`fwm_gym.gym.envspec.imagined_spec`)."""
        return imagined_spec(self)

    def real_frame(self, obs: Any) -> np.ndarray:
        """The real env's frame for observation ``obs``, converted and resized like observations."""
        return self.perception.real_frame(self.env, obs)

    def _warmup_action(self, frame: np.ndarray) -> Any:
        return self._warmup_space.sample() if self.warmup == "random" else self.warmup(frame)  # type: ignore[operator]

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        if not options:
            self._warmup_space.seed(int(self._rng.integers(2**31)))
        frames, actions, info = self.perception.reset_frames(self.env, self.m, self._warmup_action, seed, options, self.max_wait_steps)
        segs = self.perception.segment(frames)
        xy, backfilled = self.perception.latents(segs, frames)
        lazy = self.observation == "latent"  # a frame is rebuilt only when render() asks for it
        self.imagination = Imagination(self.world_spec, frames, actions, segs, xy, self.drop_static, self.slot, self.max_episode_steps, lazy)
        self.predictor.reset(self.slot, int(self._rng.integers(2**31)))
        self._frame, self._step = frames[-1], None
        info.update(self.imagination.summary(), reset_backfilled=backfilled)
        return self._observe(self._frame), info

    def _observe(self, frame: np.ndarray | None) -> np.ndarray:
        assert self.imagination is not None  # reset made it
        if self.observation == "latent":
            return latent_vector(self.world_spec, self.imagination.track.xy)
        assert frame is not None  # a frame observation's step rebuilds its frame
        return frame.copy()

    def prediction_request(self, action: Any) -> PredictionRequest:
        """What :meth:`step` with ``action`` asks the predictor (nothing changes yet)."""
        return self.imagination_for(action).request(action)

    def imagination_for(self, action: Any) -> Imagination:
        """The episode's imagination, about to step with ``action`` (checked against the action
        space); a vector env steps many of them with :func:`~fwm_gym.pipeline.imagination.step_all` and
        hands each outcome to :meth:`take`."""
        if self.imagination is None:
            raise gym.error.ResetNeeded("Call reset() before step()")
        if not self.action_space.contains(action):
            raise ValueError(f"Expected an action in {self.action_space}, got {action!r} ({type(action).__name__})")
        return self.imagination

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        return self.take(step_all(self.predictor, [self.imagination_for(action)], [action])[0])

    def step_with_prediction(self, action: Any, prediction: Prediction) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """:meth:`step` with the predictor's answer to ``prediction_request(action)`` given."""
        return self.take(self.imagination_for(action).advance(action, prediction))

    def take(self, out: ImaginedStep) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Gymnasium's step tuple of this world's imagined step ``out`` (with a latent observation
        the frame is rebuilt only if :meth:`render` asks for it)."""
        self._frame, self._step = (None, out) if self.observation == "latent" else (out.rebuilt(), None)
        return self._observe(self._frame), out.reward, out.terminated, out.truncated, out.info(self.info_latency)

    def render(self) -> np.ndarray | None:
        """The current imagined frame (the last real one right after reset); ``None`` with
        ``render_mode=None``."""
        if self._render_mode is None:
            return None
        if self._frame is None and self._step is not None:
            self._frame = self._step.rebuilt()
        return None if self._frame is None else self._frame.copy()
