"""The real starts of the fidelity benchmark (:mod:`fwm_gym.experiments.fidelity`).

For each world and policy (``random``: uniform seeded actions; ``controller``: the world's
image controller with its registry noise; ``held``: one seeded action held throughout), start ``i`` is generated from
``(seed, world, policy, i)`` alone: a seeded burn-in of 0..40 real steps,
:func:`~fwm_gym.pipeline.perception.gather` of the ``m`` reset frames (every object in view), then ``k``
more real steps under the same policy, recording actions, states, labels and the segmented
centroids of the real frames. A start whose episode ends within those steps is tried again
from a fresh episode, try ``t >= 1`` with reset and policy seeds from ``(seed, world, policy, i, t)``;
one that fails every try is skipped (and counted). On a Gymnasium env, a try of a policy that
looks at no frame (``random``, ``held``) is first run without rendering and rendered only when
it lasts: the same start, found without drawing the frames of the tries that end.
Starts can be cached as ``.npz`` (keyed by world, policy, m, k and seed).
"""

from __future__ import annotations

import contextlib
import logging
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from fwm_gym.experiments.data import GymnasiumPixels, make_controller, make_real_world
from fwm_gym.pipeline.perception import Perception, gather
from fwm_gym.pipeline.segment import ColorSegmenter, Segmentation
from fwm_gym.world.worlds import World, get_world

__all__ = [
    "FIDELITY_SEED",
    "start_rng",
    "POLICIES",
    "Start",
    "Starts",
    "cached_starts",
    "record_range",
    "record_start",
    "record_starts",
    "save_starts",
]

log = logging.getLogger(__name__)

FIDELITY_SEED = 20_000  # apart from eval's TEST_SEED (10_000) and collect's seeds (0, ...)
POLICIES = ("random", "controller", "held")
_MAX_BURN_IN = 40
# Steps a start may wait for every object to come into view (Gymnasium's lander starts above
# the frame), as in eval.
_MAX_WAIT = 300
# Tries a start may take when its episode ends within the burn-in, the wait for objects, the m
# reset frames or the k recorded steps (a random CartPole-v1 falls past 12 degrees within ~20
# steps); each costs only the steps it ran. A try that is first run without rendering
# (``blind``) and ends counts only towards the larger budget of such runs.
_START_TRIES = 50
_DRY_TRIES = 2000
# 2: try t >= 1 of start i has its own seeds, from (seed, world, policy, i, t); in 1 later tries
# continued the first try's env stream (which a try run without rendering cannot replay). A
# start found on its first try is the same in both.
_CACHE_FORMAT = 2


def start_rng(seed: int, world: str, policy: str, index: int, *extra: int) -> np.random.Generator:
    """The random stream of start ``index`` of ``world`` under ``policy`` (``extra``: a
    sub-stream, such as a rollout's predictor seed)."""
    # crc32, not hash(): the same names give the same stream in every process.
    return np.random.default_rng([seed, zlib.crc32(world.encode()), POLICIES.index(policy), index, *extra])


@dataclass
class Start:
    """One recorded start: ``m`` real reset frames and the ``k`` real steps after them.

    Attributes:
        index: the start's number ``i``.
        frames: ``(m, H, W, 3)`` reset frames.
        reset_actions: the ``m - 1`` actions between them.
        actions: ``(k,)`` actions of steps 1..k (step 1's is taken on the last reset frame).
        states: ``(k, d)`` real ``info["state"]`` after each step.
        labels: ``(k,)`` ground-truth safety of each step (:meth:`World.label`).
        real_xy: ``(k, n, 2)`` segmented centroids of each real frame (NaN where an object was
            not found).
        true_xy: ``(k, n, 2)`` exact centroids of the states, or ``None`` (no true latent).
        real_frames: ``(k, H, W, 3)`` the real frames, when kept.
    """

    index: int
    frames: np.ndarray
    reset_actions: np.ndarray
    actions: np.ndarray
    states: np.ndarray
    labels: np.ndarray
    real_xy: np.ndarray
    true_xy: np.ndarray | None
    real_frames: np.ndarray | None = None


@dataclass
class Starts:
    """The starts of one world and policy: ``attempted`` of them, ``skipped`` lost (every try's
    episode ended early, or an object stayed out of view)."""

    world: str
    policy: str
    m: int
    k: int
    seed: int
    starts: list[Start]
    attempted: int

    @property
    def skipped(self) -> int:
        return self.attempted - len(self.starts)


def _policy(world: World, policy: str, env: gym.Env, seed: int) -> Callable[[Any], Any]:
    if policy == "controller":
        return make_controller(world, seed)
    if policy not in POLICIES:
        raise ValueError(f"Expected a policy among {list(POLICIES)}, got {policy!r}")
    space = env.action_space
    if policy == "held":  # the "one action held": a pushed cart, a burning engine
        space.seed(seed)
        action = space.sample()
        return lambda frame: action
    if isinstance(space, gym.spaces.Discrete):
        rng, n, first = np.random.default_rng(seed), int(space.n), int(space.start)
        return lambda frame: first + int(rng.integers(n))
    space.seed(seed)
    return lambda frame: space.sample()


def _centroids(eye: Perception, segs: Sequence[Segmentation], n: int) -> np.ndarray:
    """``(T, n, 2)`` centroids of each frame by itself (Perception's own centroids: no
    backfilling from other frames), NaN for a frame where an object is missing."""
    out = np.full((len(segs), n, 2), np.nan)
    for t, seg in enumerate(segs):
        with contextlib.suppress(ValueError):  # an object not found: that frame stays NaN
            out[t] = eye.latents([seg])[0][0]
    return out


def _ends_within(env: GymnasiumPixels, act: Callable[[Any], Any], seed: int, steps: int) -> bool:
    """Whether an episode reset with ``seed`` ends within ``steps`` steps of ``act`` (a policy
    that looks at no frame), run without rendering."""
    with env.without_frames():
        env.reset(seed=seed)
        for _ in range(steps):
            _, _, terminated, truncated, _ = env.step(act(None))
            if terminated or truncated:
                return True
    return False


def record_start(
    world: str | World,
    policy: str,
    index: int,
    m: int,
    k: int,
    seed: int = FIDELITY_SEED,
    env: gym.Env | None = None,
    keep_frames: bool = False,
) -> Start | None:
    """Start ``index`` of ``world`` under ``policy``; ``None`` when every try failed.

    Args:
        env: the world's real env to reuse (each try resets it with its own seed).
        keep_frames: keep the ``k`` real frames too.
    """
    world = get_world(world)
    spec = world.world_spec
    eye = Perception(spec, ColorSegmenter.from_spec(spec))
    own = env is None
    env = make_real_world(world) if env is None else env
    first = start_rng(seed, world.name, policy, index)
    reset_seed, burn_in, policy_seed = int(first.integers(2**31)), int(first.integers(0, _MAX_BURN_IN + 1)), int(first.integers(2**31))
    # A policy that looks at no frame, on a Gymnasium env: a try is first run without rendering,
    # and rendered only when its episode lasts (a random CartPole-v1 takes ~40 tries).
    blind = env if policy != "controller" and isinstance(env, GymnasiumPixels) else None
    try:
        rendered = 0
        for attempt in range(_START_TRIES if blind is None else _DRY_TRIES):
            if attempt:  # try 0 is the start's own stream (as in cache format 1), try t its sub-stream t
                rng = start_rng(seed, world.name, policy, index, attempt)
                reset_seed, policy_seed = int(rng.integers(2**31)), int(rng.integers(2**31))
            if blind is not None and _ends_within(blind, _policy(world, policy, env, policy_seed), reset_seed, burn_in + m - 1 + k):
                continue
            if rendered == _START_TRIES:
                break
            rendered += 1
            act = _policy(world, policy, env, policy_seed)
            try:
                got = gather(env, m, act, seed=reset_seed, burn_in=burn_in, in_view=eye.in_view, max_wait=_MAX_WAIT, max_tries=1, frame_of=eye.frame)
            except RuntimeError:  # the episode ended within the burn-in or the wait for objects
                continue
            if not eye.in_view(got.frames[-1]):
                continue
            frame, frames, actions, infos, ended = got.frames[-1], [], [], [], False
            for _ in range(k):
                action = act(frame)
                obs, _, terminated, truncated, info = env.step(action)
                frame = eye.frame(obs)
                frames.append(frame)
                actions.append(action)
                infos.append(info)
                if terminated or truncated:
                    ended = True
                    break
            if ended:
                continue
            names = spec.object_names
            states = np.stack([np.asarray(i["state"], np.float64) for i in infos])
            true_xy = None
            if world.state_to_latent is not None:
                true_xy = np.array([[world.true_latent(s)[n] for n in names] for s in states], float)
            return Start(
                index,
                np.stack(got.frames),
                np.asarray(got.actions),
                np.asarray(actions),
                states,
                np.array([world.label(i) for i in infos], bool),
                _centroids(eye, eye.segment(frames), len(names)),
                true_xy,
                np.stack(frames) if keep_frames else None,
            )
        return None
    finally:
        if own:
            env.close()


def _cache_path(cache: Path, world: str, policy: str, m: int, k: int, seed: int) -> Path:
    return cache / f"fidelity_{world}_{policy}_m{m}_k{k}_seed{seed}_v{_CACHE_FORMAT}.npz"


def _load_cache(path: Path, n: int) -> list[Start] | None:
    if not path.exists():
        return None
    with np.load(path) as d:
        if int(d["attempted"]) < n:
            return None
        if len(d["index"]) == 0:
            return []
        true = d["true_xy"] if "true_xy" in d.files else None
        a = {key: d[key] for key in ("frames", "reset_actions", "actions", "states", "labels", "real_xy")}
        return [
            Start(
                int(i),
                a["frames"][j],
                a["reset_actions"][j],
                a["actions"][j],
                a["states"][j],
                a["labels"][j],
                a["real_xy"][j],
                None if true is None else true[j],
            )
            for j, i in enumerate(d["index"])
            if i < n
        ]


def _save_cache(path: Path, starts: list[Start], attempted: int) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays: dict[str, Any] = {"attempted": np.asarray(attempted), "index": np.asarray([s.index for s in starts], int)}
    if starts:
        for key in ("frames", "reset_actions", "actions", "states", "labels", "real_xy"):
            arrays[key] = np.stack([getattr(s, key) for s in starts])
        if starts[0].true_xy is not None:
            arrays["true_xy"] = np.stack([s.true_xy for s in starts if s.true_xy is not None])
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez_compressed(tmp, **arrays)
    tmp.replace(path)


def record_starts(
    world: str | World,
    policy: str,
    n: int,
    m: int,
    k: int,
    seed: int = FIDELITY_SEED,
    cache: str | Path | None = None,
    keep_frames: bool = False,
    progress: bool = False,
) -> Starts:
    """Starts ``0..n-1`` of ``world`` under ``policy`` (:func:`record_start`), skipping those
    that failed; read from / written to ``cache`` (a folder of ``.npz``) when given."""
    world = get_world(world)
    if n < 1 or m < 1 or k < 1:
        raise ValueError(f"Expected starts, m, k >= 1, got {n}, {m}, {k}")
    if cache is not None and not keep_frames and (cached := cached_starts(world, policy, n, m, k, seed, cache)) is not None:
        return cached
    got = record_range(world, policy, 0, n, m, k, seed, keep_frames, progress)
    if cache is not None:
        save_starts(cache, Starts(world.name, policy, m, k, seed, got, n))
    return Starts(world.name, policy, m, k, seed, got, n)


def record_range(
    world: str | World, policy: str, lo: int, hi: int, m: int, k: int, seed: int = FIDELITY_SEED, keep_frames: bool = False, progress: bool = False
) -> list[Start]:
    """Starts ``lo..hi-1`` (:func:`record_start` on one env), without those that failed."""
    from tqdm.auto import tqdm

    world = get_world(world)
    env = make_real_world(world)
    got = []
    try:
        for i in tqdm(range(lo, hi), desc=f"starts {world.name}/{policy}", disable=not progress):
            start = record_start(world, policy, i, m, k, seed, env, keep_frames)
            if start is None:
                log.warning("%s/%s: start %d skipped (episode ended early or objects out of view in every try)", world.name, policy, i)
            else:
                got.append(start)
    finally:
        env.close()
    return got


def cached_starts(world: str | World, policy: str, n: int, m: int, k: int, seed: int, cache: str | Path) -> Starts | None:
    """Starts ``0..n-1`` from ``cache`` (kept by :func:`save_starts` for at least ``n``), or ``None``."""
    name = get_world(world).name
    path = _cache_path(Path(cache), name, policy, m, k, seed)
    got = _load_cache(path, n)
    if got is None:
        return None
    log.info("%s/%s: %d starts from %s", name, policy, len(got), path)
    return Starts(name, policy, m, k, seed, got, n)


def save_starts(cache: str | Path, starts: Starts) -> Path:
    """Keep ``starts`` in ``cache`` (``.npz``, keyed by world, policy, m, k and seed)."""
    path = _cache_path(Path(cache), starts.world, starts.policy, starts.m, starts.k, starts.seed)
    _save_cache(path, starts.starts, starts.attempted)
    return path
