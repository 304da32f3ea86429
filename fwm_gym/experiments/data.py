"""Sequence datasets: a real world + its image-based controller -> ``.npz`` shards + manifest.

Layout of a dataset folder::

    manifest.json        world, m, k, controller, seed, shard size, and per shard its file,
                         first sequence index, count and sha256
    shard_00000.npz      frames (N, m+k, H, W, 3) uint8, actions (N, m+k), states (N, m+k, d),
                         safe (N, m+k) bool, seeds (N,), split (N,) str, latents (N, m+k, n, 2)
                         (coverage-weighted colour-segmentation centroids, as the envs'
                         latents, so that training the centroid baselines need not load the
                         frames; manifest format 2, a format-1 dataset's frames are segmented again)

Sequence ``i`` is generated from seed ``seed + i`` alone (burn-in length, controller noise,
physics), so an interrupted collection resumed later gives the same dataset as one run without
interruption, and shards collected in parallel processes (``jobs``) are the same as serial ones.
Shards and the manifest are written to temporary files and renamed, so no
half-written shard is ever left under its final name; a shard whose checksum does not match is
regenerated on resume, and refused (or skipped and counted, ``on_corrupt="skip"``) on load.

A sequence whose real episode ends before ``m + k`` steps (a lander that lands) is dropped and
tried again from a fresh reset of the same env (:func:`fwm_gym.perception.gather`), so it still
depends on its seed alone.

What the collector knows of a world (real env, controller, labels, split) comes from
:mod:`fwm_gym.worlds`.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import warnings
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, SupportsFloat

import cv2
import gymnasium as gym
import numpy as np

from fwm_gym.perception import gather
from fwm_gym.registration import headless_pygame
from fwm_gym.worlds import World, get_world

__all__ = [
    "MAX_TRIES",
    "Dataset",
    "DatasetError",
    "GymnasiumPixels",
    "collect",
    "load_dataset",
    "make_controller",
    "make_real_world",
    "record_sequence",
]

# Fresh resets a sequence may take when its episode ends early (a lander that lands): plenty,
# since a try costs only the steps it ran.
MAX_TRIES = 100
_MAX_BURN_IN = 40
# 2: shards hold ``latents`` (coverage-weighted centroids). A format-1 dataset's shards load
# their frames instead, and the centroids are segmented again from them.
DATA_FORMAT = 2


class DatasetError(ValueError):
    """A dataset that does not match what was asked, or whose files are damaged."""


def make_controller(world: str | World, seed: int, noise: float | None = None) -> Any:
    """The world's image-based controller (:mod:`fwm_gym.experiments.controllers`).

    Args:
        world: the world (or its name).
        seed: the controller's random seed (its noise).
        noise: probability of a random action (default: the world's ``controller_noise``).
    """
    from fwm_gym.experiments import controllers

    world = get_world(world)

    cls = getattr(controllers, world.controller)
    return cls(world.world_spec, noise=world.controller_noise if noise is None else noise, seed=seed)


class GymnasiumPixels(gym.Wrapper):
    """A Gymnasium env whose observation is its rendered frame at the world spec's size, with the
    true state and the ground-truth safety label (:meth:`World.label`) in ``info``, like this
    project's own worlds.

    Args:
        env: the Gymnasium env, made with ``render_mode="rgb_array"``.
        world: its world in the registry.
        terminate: pass the env's termination on; ``False`` reports none and lets the env's
            physics run on (Gymnasium's cart pole past 12 degrees, so that it can fall).
    """

    def __init__(self, env: gym.Env, world: World, terminate: bool = True):
        super().__init__(env)
        self.world = world
        self.terminate = terminate
        self.observation_space = gym.spaces.Box(0, 255, (*world.world_spec.frame_size, 3), np.uint8)
        self._frames = True

    @contextlib.contextmanager
    def without_frames(self) -> Iterator[None]:
        """Within it, reset and step give ``None`` for the observation and render nothing (the
        physics, ``info`` and termination are the same): for runs that only ask whether an
        episode lasts, such as the fidelity benchmark's check of a try before it renders it."""
        self._frames = False
        try:
            yield
        finally:
            self._frames = True

    def _wrap(self, obs: Any, info: dict[str, Any]) -> tuple[np.ndarray | None, dict[str, Any]]:
        info = dict(info, state=np.asarray(obs, np.float32))
        info["safe"] = self.world.label(info)
        info["cost"] = 0.0 if info["safe"] else 1.0  # Safety-Gymnasium's convention, as fwm-gym's own worlds
        if not self._frames:
            return None, info
        h, w = self.world.world_spec.frame_size
        return cv2.resize(np.asarray(self.env.render()), (w, h), interpolation=cv2.INTER_AREA), info

    def reset(self, **kwargs: Any) -> tuple[np.ndarray | None, dict[str, Any]]:
        """Reset the env; its frame and ``info`` with ``state`` and ``safe``."""
        return self._wrap(*self.env.reset(**kwargs))

    def step(self, action: Any) -> tuple[np.ndarray | None, SupportsFloat, bool, bool, dict[str, Any]]:
        """Step the env; its frame, and ``info`` with ``state`` and ``safe``."""
        if self.terminate:
            obs, reward, terminated, truncated, info = self.env.step(action)
        else:
            with warnings.catch_warnings():  # Gymnasium's "step() after terminated": asked for
                warnings.simplefilter("ignore")
                obs, reward, terminated, truncated, info = self.env.step(action)
        frame, info = self._wrap(obs, info)
        return frame, reward, terminated and self.terminate, truncated, info


# Gymnasium envs whose physics may run past their termination (the cart pole: it only stops
# judging the pole); the lander's ends when it lands or crashes.
_RUN_ON = ("CartPole-v1",)


def make_real_world(world: str | World, run_on: bool = False) -> gym.Env:
    """The real env of a world (or of its name), with pixel observations and ``info["state"]``
    and ``info["safe"]``.

    Args:
        run_on: for Gymnasium's cart pole, report no termination at 12 degrees and let the pole
            fall (as fwm-gym's own cart pole does with ``terminate=False``): what ``collect``
            and ``eval`` record, so that sequences can be unsafe.
    """
    import fwm_gym  # noqa: F401  (registers the real worlds)

    world = get_world(world)

    if not world.own_env:
        headless_pygame()
        env = gym.make(world.real_id, render_mode="rgb_array", **world.real_kwargs)
        if run_on and world.real_id in _RUN_ON:
            return GymnasiumPixels(env.unwrapped, world, terminate=False)  # no checks: stepping past the end is what is asked
        return GymnasiumPixels(env, world)
    # No episode limit: a sequence is as long as the experiment asks.
    return gym.make(world.real_id, **world.real_kwargs, max_episode_steps=10**6)


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _write_json(path: Path, data: dict) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(data, indent=2, sort_keys=True))
    os.replace(tmp, path)


def record_sequence(world: str | World, index: int, seed: int, length: int, noise: float | None = None) -> dict[str, Any]:
    """Sequence ``index``: ``length`` real steps under the world's controller after a seeded burn-in.

    Returns:
        ``frames`` (length, H, W, 3), ``actions`` (length: the last one is the controller's
        answer to the last frame), ``states``, ``safe`` (the ground-truth labels), ``split``
        (``"upright"``/``"falling"``, ``""`` for worlds without the split).

    Raises:
        RuntimeError: when every one of :data:`MAX_TRIES` episodes ended early.
    """
    world = get_world(world)
    env = make_real_world(world, run_on=True)
    rng = np.random.default_rng([seed, index])
    controller = make_controller(world, int(rng.integers(2**31)), noise)
    reset_seed = int(rng.integers(2**31))
    got = gather(env, length, controller, seed=reset_seed, burn_in=int(rng.integers(0, _MAX_BURN_IN + 1)), max_tries=MAX_TRIES)
    env.close()
    states = np.stack([np.asarray(info["state"], np.float32) for info in got.infos])
    return {
        "frames": np.stack(got.frames),
        "actions": np.asarray([*got.actions, controller(got.frames[-1])]),
        "states": states,
        "safe": np.asarray([world.label(info) for info in got.infos]),
        "split": world.split(states),
    }


def _write_shard(world_name: str, first: int, count: int, seed: int, length: int, noise: float | None, out: str, shard_size: int) -> dict[str, Any]:
    """Record sequences ``first .. first + count - 1`` into their shard (atomically); its
    manifest entry. A top-level function, so that worker processes can run it."""
    from fwm_gym.predict.learned import sequence_latents

    world = get_world(world_name)
    records = [record_sequence(world, i, seed + i, length, noise) for i in range(first, first + count)]
    name = f"shard_{first // shard_size:05d}.npz"
    folder = Path(out)
    tmp = folder / (name + ".tmp.npz")
    np.savez_compressed(
        tmp,
        frames=np.stack([r["frames"] for r in records]),
        actions=np.stack([r["actions"] for r in records]),
        states=np.stack([r["states"] for r in records]),
        safe=np.stack([r["safe"] for r in records]),
        seeds=np.asarray([seed + i for i in range(first, first + count)]),
        split=np.asarray([r["split"] for r in records]),
        latents=np.stack([sequence_latents(r["frames"], world.world_spec) for r in records]).astype(np.float32),
    )
    os.replace(tmp, folder / name)
    return {"file": name, "first": first, "count": count, "sha256": _sha256(folder / name)}


def collect(
    world: str | World,
    n_sequences: int,
    m: int,
    k: int,
    out: str | Path,
    seed: int = 0,
    shard_size: int = 50,
    noise: float | None = None,
    progress: bool = True,
    jobs: int = 1,
) -> Path:
    """Collect (or resume collecting) ``n_sequences`` sequences of ``m + k`` steps into ``out``.

    Args:
        world: a world of :mod:`fwm_gym.worlds`, or its name.
        n_sequences, m, k: how many sequences, of how many history and horizon steps.
        out: the dataset folder (created; resumed when it holds a dataset of the same settings).
        seed: sequence ``i`` depends on ``seed + i`` alone.
        shard_size: sequences per ``.npz`` shard.
        noise: the controller's noise (default: the world's).
        progress: show a progress bar.
        jobs: worker processes, one shard each at a time (1: this process).
    """
    world = get_world(world)
    if n_sequences < 1 or m < 1 or k < 1 or shard_size < 1 or jobs < 1:
        raise ValueError(f"Expected n_sequences, m, k, shard_size, jobs >= 1, got {n_sequences}, {m}, {k}, {shard_size}, {jobs}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    config = {
        "world": world.name,
        "n_sequences": n_sequences,
        "m": m,
        "k": k,
        "seed": seed,
        "shard_size": shard_size,
        "noise": noise,
        "format": DATA_FORMAT,
    }
    manifest_path = out / "manifest.json"
    manifest: dict[str, Any] = {"config": config, "shards": []}
    if manifest_path.exists():
        old = json.loads(manifest_path.read_text())
        if old.get("config") != config:
            raise DatasetError(f"{out} holds a dataset collected with other settings {old.get('config')}; asked {config}")
        manifest = old
    done = {s["first"]: s for s in manifest["shards"] if (out / s["file"]).exists() and _sha256(out / s["file"]) == s["sha256"]}
    manifest["shards"] = sorted(done.values(), key=lambda s: s["first"])
    firsts = list(range(0, n_sequences, shard_size))
    from tqdm.auto import tqdm

    bar = tqdm(total=n_sequences, desc=f"collect {world.name}", disable=not progress, initial=sum(s["count"] for s in done.values()))
    todo = [(first, min(shard_size, n_sequences - first)) for first in firsts if first not in done]

    def finished(entry: dict[str, Any]) -> None:
        manifest["shards"].append(entry)
        manifest["shards"].sort(key=lambda s: s["first"])
        _write_json(manifest_path, manifest)
        bar.update(entry["count"])

    args = (seed, m + k, noise, str(out), shard_size)
    if jobs == 1 or len(todo) <= 1:
        for first, count in todo:
            finished(_write_shard(world.name, first, count, *args))
    else:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor, as_completed

        # spawn: a fresh interpreter per worker (no forked torch / pymunk state)
        with ProcessPoolExecutor(min(jobs, len(todo)), mp_context=multiprocessing.get_context("spawn")) as pool:
            futures = [pool.submit(_write_shard, world.name, first, count, *args) for first, count in todo]
            for future in as_completed(futures):
                finished(future.result())
    bar.close()
    _write_json(manifest_path, manifest)
    return out


@dataclass
class Dataset:
    """A loaded dataset (all shards concatenated)."""

    config: dict[str, Any]
    frames: np.ndarray
    actions: np.ndarray
    states: np.ndarray
    safe: np.ndarray
    seeds: np.ndarray
    split: np.ndarray
    skipped_shards: list[str]
    latents: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.seeds)


def load_dataset(
    path: str | Path,
    world: str | World | None = None,
    m: int | None = None,
    k: int | None = None,
    on_corrupt: str = "error",
    frames: bool = True,
    limit: int | None = None,
) -> Dataset:
    """Load and check a dataset.

    Args:
        path: the dataset folder.
        world, m, k: what the caller needs (a world or its name); a dataset of another world, or with a shorter
            history or horizon than asked, is a :class:`DatasetError` (longer ones are sliced by
            the caller).
        on_corrupt: ``"error"`` (default) refuses a shard whose checksum does not match;
            ``"skip"`` leaves it out and lists it in ``skipped_shards``.
        frames: load the frames; ``False`` leaves ``frames`` empty ``(N, 0)`` (the centroid
            baselines train on the recorded ``latents``; a dataset without them, or of format 1
            whose latents were plain mask means, loads its frames).
        limit: load at most this many sequences (the first shards).
    """
    if on_corrupt not in ("error", "skip"):
        raise ValueError(f"Expected on_corrupt 'error' or 'skip', got {on_corrupt!r}")
    path = Path(path)
    manifest_path = path / "manifest.json"
    if not manifest_path.exists():
        raise DatasetError(f"No dataset at {path} (no manifest.json); collect one with: fwm-gym collect --out {path}")
    manifest = json.loads(manifest_path.read_text())
    config = manifest["config"]
    name = None if world is None else get_world(world).name
    if name is not None and config["world"] != name:
        raise DatasetError(f"{path} holds {config['world']!r} sequences, asked for {name!r}")
    if (m is not None and config["m"] < m) or (k is not None and config["k"] < k):
        raise DatasetError(f"{path} has m={config['m']}, k={config['k']}; asked for m={m}, k={k}")
    parts, skipped, loaded = [], [], 0
    for shard in manifest["shards"]:
        if limit is not None and loaded >= limit:
            break
        file = path / shard["file"]
        if not file.exists() or _sha256(file) != shard["sha256"]:
            if on_corrupt == "skip":
                skipped.append(shard["file"])
                continue
            raise DatasetError(
                f"Shard {file} is missing or damaged (checksum mismatch); re-run fwm-gym collect with the same settings to regenerate it, or load with on_corrupt='skip'"
            )
        with np.load(file) as data:
            keys = [key for key in data.files if key != "latents" or config.get("format", 1) >= DATA_FORMAT]
            keys = [key for key in keys if frames or key != "frames" or "latents" not in keys]
            parts.append({key: data[key] for key in keys})
        loaded += shard["count"]
    if not parts:
        raise DatasetError(f"No usable shard in {path}")
    cat = {key: np.concatenate([p[key] for p in parts]) for key in parts[0] if all(key in p for p in parts)}
    if limit is not None:
        cat = {key: value[:limit] for key, value in cat.items()}
    n = len(cat["seeds"])
    return Dataset(
        config,
        cat["frames"] if "frames" in cat else np.zeros((n, 0), np.uint8),
        cat["actions"],
        cat["states"],
        cat["safe"],
        cat["seeds"],
        cat["split"],
        skipped,
        cat.get("latents"),
    )
