"""The real world as an agent trained in imagination sees it, and the experience it leaves.

The imagined worlds observe the latent vector of the predicted centroids
(:func:`fwm_gym.pipeline.observation.latent_vector`); :func:`real_env` gives the real world the same
observation, so that one policy acts in both:

* ``observe="segmented"``: the colour segmentation of each real frame (the package's pipeline;
  about 60 ms a frame on a shared AVX2 CPU, and Gymnasium's envs need pygame to render);
* ``observe="true"``: the exact centroids of the real state (:meth:`fwm_gym.world.worlds.World.true_latent`),
  which segmentation measures to ~0.04 px on the pymunk cart pole, at no segmentation cost.

Every real step of :func:`run_episode` leaves the centroids it saw and the action taken in an
:class:`Episode`; :class:`Experience` holds them, cut into the training windows of the
centroid models (:class:`TrackData`, what :func:`fwm_gym.predict.learned.train_baseline` reads)
and into the start histories of imagined episodes (:meth:`Experience.starts`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np

from fwm_gym.gym.registration import headless_pygame
from fwm_gym.pipeline.observation import LatentObservation
from fwm_gym.world.worlds import get_world

__all__ = ["OBSERVE", "Episode", "Experience", "TrackData", "real_env", "run_episode"]

OBSERVE = ("true", "segmented")
"""How the real world's centroids are measured (see the module docstring)."""


class StateInInfo(gym.Wrapper):
    """Puts a state-observation env's observation (Gymnasium's CartPole-v1 and LunarLander-v3
    state vectors) into ``info["state"]``, where the true latent reads it."""

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(**kwargs)
        return obs, {**info, "state": np.asarray(obs, float)}

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, reward, terminated, truncated, {**info, "state": np.asarray(obs, float)}


def real_env(world: str, observe: str = "true") -> LatentObservation:
    """The real env of ``world`` (its registered episode limit and termination) observed as the
    latent vector of its centroids (see the module docstring).

    Raises:
        ValueError: an unknown world or ``observe``, or ``"true"`` for a world without a true
            latent (the robot).
    """
    if observe not in OBSERVE:
        raise ValueError(f"Expected observe one of {list(OBSERVE)}, got {observe!r}")
    w = get_world(world)
    if observe == "true" and w.state_to_latent is None:
        raise ValueError(f"World {w.name!r} has no true latent; use observe='segmented'")
    headless_pygame()
    env: gym.Env = gym.make(w.real_id, render_mode="rgb_array")
    if observe == "segmented":
        return LatentObservation(env, w.spec_name)
    if not w.own_env:
        env = StateInInfo(env)
    return LatentObservation(env, w.spec_name, true_latent=lambda info: w.true_latent(info["state"]))


@dataclass
class Episode:
    """One real episode: ``xy`` ``(T + 1, n, 2)`` the centroids after reset and after each step,
    ``actions`` the ``T`` actions (``actions[t]`` taken at ``xy[t]``), the real return, and
    whether it ended by termination (its last state then starts no imagined episode) or was cut
    short by ``max_steps``."""

    xy: np.ndarray
    actions: np.ndarray
    ret: float
    terminated: bool
    cut: bool = False  # ended by ``max_steps`` (a budget's end), not by the env

    def __len__(self) -> int:
        return len(self.actions)


def run_episode(
    env: LatentObservation,
    policy: Callable[[np.ndarray], int],
    seed: int,
    explore: float = 0.0,
    rng: np.random.Generator | None = None,
    max_steps: int | None = None,
) -> Episode:
    """One real episode of ``policy`` (observation -> action) from ``reset(seed=seed)``; with
    probability ``explore`` a step takes a uniformly random action instead (drawn from ``rng``).
    ``max_steps`` cuts it short (a budget's end: not terminated)."""
    if not 0.0 <= explore <= 1.0:
        raise ValueError(f"Expected explore in [0, 1], got {explore!r}")
    rng = rng if rng is not None else np.random.default_rng(seed)
    names = env.world_spec.object_names
    n_actions = int(env.action_space.n)  # type: ignore[attr-defined]
    obs, info = env.reset(seed=seed)
    xy, ret = [[info["latent"][n] for n in names]], 0.0
    actions: list[int] = []
    terminated = truncated = False
    while not (terminated or truncated) and (max_steps is None or len(actions) < max_steps):
        action = int(rng.integers(n_actions)) if explore and rng.random() < explore else int(policy(obs))
        obs, reward, terminated, truncated, info = env.step(action)
        xy.append([info["latent"][n] for n in names])
        actions.append(action)
        ret += float(reward)
    cut = not (terminated or truncated)
    return Episode(np.asarray(xy, float), np.asarray(actions, np.int64), ret, bool(terminated), cut)


@dataclass
class TrackData:
    """Fixed-length windows of centroids and actions, as
    :func:`~fwm_gym.predict.learned.train_baseline` reads a dataset (``latents`` ``(N, T, n, 2)``,
    ``actions`` ``(N, T)``)."""

    latents: np.ndarray
    actions: np.ndarray
    config: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.latents)


@dataclass
class Experience:
    """The real episodes seen so far (``world``: their world's name)."""

    world: str
    episodes: list[Episode] = field(default_factory=list)

    @property
    def transitions(self) -> int:
        """Real transitions (steps) in all episodes."""
        return sum(len(e) for e in self.episodes)

    def windows(self, m: int, episodes: list[Episode] | None = None, ahead: int = 1) -> TrackData:
        """Every window of ``m + ahead`` steps of the episodes (default: all of them); with
        ``ahead`` = 1 each gives one training pair (``m`` steps in, the next centroids out), with
        more the steps a rollout from the first ``m`` should reach. An episode is first padded at
        its start with ``m - 1`` copies of its first step, as the learned predictor pads a short
        history, so that imagined episodes' first steps are trained for too."""
        if ahead < 1:
            raise ValueError(f"Expected ahead >= 1, got {ahead!r}")
        lat, act = [], []
        for e in self.episodes if episodes is None else episodes:
            xy = np.concatenate([np.repeat(e.xy[:1], m - 1, 0), e.xy])
            a = np.concatenate([np.repeat(e.actions[:1], m - 1), e.actions, [0]])
            for t in range(m, len(xy) - ahead + 1):
                lat.append(xy[t - m : t + ahead])
                act.append(a[t - m : t + ahead])
        if not lat:
            raise ValueError(f"Expected an episode of at least {ahead} real transitions in the experience")
        return TrackData(np.asarray(lat, float), np.asarray(act, np.int64), {"world": self.world})

    def starts(self, m: int, first: bool = False) -> list[tuple[np.ndarray, np.ndarray]]:
        """Every real state an imagined episode can start from: its last ``<= m`` centroids and
        the actions between them (a terminated episode's last state is left out); with
        ``first``, only each episode's reset state (the real task's starts)."""
        out = []
        for e in self.episodes:
            last = len(e.xy) - (1 if e.terminated else 0)
            for t in range(min(last, 1) if first else last):
                lo = max(0, t - m + 1)
                out.append((e.xy[lo : t + 1], e.actions[lo:t]))
        return out
