"""Sequence datasets: a real world + its image-based controller -> ``.npz`` shards + manifest.

Layout of a dataset folder::

    manifest.json        world, m, k, controller, seed, shard size, and per shard its file,
                         first sequence index, count and sha256
    shard_00000.npz      frames (N, m+k, H, W, 3) uint8, actions (N, m+k), states (N, m+k, d),
                         safe (N, m+k) bool, seeds (N,), split (N,) str, latents (N, m+k, n, 2)
                         (coverage-weighted colour-segmentation centroids, as the envs'
                         latents, so that training the centroid baselines need not load the
                         frames; manifest format 2, a format-1 dataset's frames are segmented again;
                         a missing object filled by :func:`fwm_gym.pipeline.perception.fill_missing`, a
                         sequence with an object never seen all NaN)

Sequence ``i`` is generated from seed ``seed + i`` alone (burn-in length, controller noise,
physics), so an interrupted collection resumed later gives the same dataset as one run without
interruption, and shards collected in parallel processes (``jobs``) or as Ray tasks
(``executor="ray"``) are the same as serial ones. Shards and the manifest are written to temporary files and renamed, so no
half-written shard is ever left under its final name; a shard whose checksum does not match is
regenerated on resume, and refused (or skipped and counted, ``on_corrupt="skip"``) on load.

A sequence whose real episode ends before ``m + k`` steps (a lander that lands) is dropped and
tried again from a fresh reset of the same env (:func:`fwm_gym.pipeline.perception.gather`), so it still
depends on its seed alone.

What the collector knows of a world (real env, controller, labels, split) comes from
:mod:`fwm_gym.world.worlds`. The reader (:func:`load_dataset`, :class:`Dataset`) is the core's
:mod:`fwm_gym.data.dataset`, re-exported here.
"""

from __future__ import annotations

import contextlib
import json
import os
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, SupportsFloat

import cv2
import gymnasium as gym
import numpy as np

from fwm_gym.data.dataset import DATA_FORMAT, Dataset, DatasetError, load_dataset, sha256_file, write_json
from fwm_gym.gym.registration import headless_pygame
from fwm_gym.pipeline.perception import NeverSeenError, gather, sequence_latents
from fwm_gym.world.worlds import World, get_world

__all__ = [
    "DATA_FORMAT",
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


def _record_shard(world_name: str, first: int, count: int, seed: int, length: int, noise: float | None) -> dict[str, np.ndarray]:
    """The arrays of the shard of sequences ``first .. first + count - 1``. A top-level
    function, so that worker processes and Ray tasks can run it."""
    world = get_world(world_name)
    records = [record_sequence(world, i, seed + i, length, noise) for i in range(first, first + count)]
    return {
        "frames": np.stack([r["frames"] for r in records]),
        "actions": np.stack([r["actions"] for r in records]),
        "states": np.stack([r["states"] for r in records]),
        "safe": np.stack([r["safe"] for r in records]),
        "seeds": np.asarray([seed + i for i in range(first, first + count)]),
        "split": np.asarray([r["split"] for r in records]),
        "latents": np.stack([_recorded_latents(r["frames"], world.world_spec) for r in records]).astype(np.float32),
    }


def _recorded_latents(frames: np.ndarray, spec: Any) -> np.ndarray:
    """The latents a shard records for one sequence (:func:`fwm_gym.pipeline.perception.sequence_latents`,
    missing objects filled); all NaN where an object is never seen (its readers leave it out)."""
    try:
        return sequence_latents(frames, spec)[0]
    except NeverSeenError:
        return np.full((len(frames), len(spec.object_names), 2), np.nan)


def _save_shard(arrays: dict[str, Any], first: int, out: str, shard_size: int) -> dict[str, Any]:
    """Write a shard's arrays under its name in ``out`` (a temporary file renamed); its
    manifest entry."""
    name = f"shard_{first // shard_size:05d}.npz"
    folder = Path(out)
    tmp = folder / (name + ".tmp.npz")
    np.savez_compressed(tmp, **arrays)
    os.replace(tmp, folder / name)
    return {"file": name, "first": first, "count": len(arrays["seeds"]), "sha256": sha256_file(folder / name)}


def _write_shard(world_name: str, first: int, count: int, seed: int, length: int, noise: float | None, out: str, shard_size: int) -> dict[str, Any]:
    """Record sequences ``first .. first + count - 1`` into their shard; its manifest entry (a
    worker process that sees ``out`` writes its shard itself)."""
    return _save_shard(_record_shard(world_name, first, count, seed, length, noise), first, out, shard_size)


def _open_manifest(out: Path, config: dict[str, Any]) -> tuple[dict[str, Any], dict[int, dict[str, Any]]]:
    """The manifest of ``out`` (new, or the one there when its settings are ``config``) and its
    intact shards by first sequence."""
    manifest_path = out / "manifest.json"
    manifest: dict[str, Any] = {"config": config, "shards": []}
    if manifest_path.exists():
        old = json.loads(manifest_path.read_text())
        if old.get("config") != config:
            raise DatasetError(f"{out} holds a dataset collected with other settings {old.get('config')}; asked {config}")
        manifest = old
    done = {s["first"]: s for s in manifest["shards"] if (out / s["file"]).exists() and sha256_file(out / s["file"]) == s["sha256"]}
    manifest["shards"] = sorted(done.values(), key=lambda s: s["first"])
    return manifest, done


def _run_shards(
    world: str,
    todo: list[tuple[int, int]],
    args: tuple[Any, ...],
    jobs: int,
    executor: str,
    address: str | None,
    finished: Callable[[dict[str, Any]], None],
) -> None:
    """Record the ``todo`` shards (first, count) here, in ``jobs`` processes or as Ray tasks;
    ``finished`` gets each manifest entry as its shard is written."""
    seed, length, noise, out, shard_size = args
    if not todo:
        return
    if executor == "local" and (jobs == 1 or len(todo) == 1):
        for first, count in todo:
            finished(_write_shard(world, first, count, *args))
        return
    from concurrent.futures import as_completed

    from fwm_gym.experiments.executor import cpu_cores, open_executor

    workers = min(jobs, len(todo))
    with open_executor(executor, workers, address, threads=max(1, cpu_cores() // workers)) as pool:
        if pool.shared_files:  # the workers write their shards
            for future in as_completed([pool.submit(_write_shard, world, first, count, *args) for first, count in todo]):
                finished(future.result())
        else:  # the shards' arrays come back, written here
            futures = {pool.submit(_record_shard, world, first, count, seed, length, noise): first for first, count in todo}
            for future in as_completed(futures):
                finished(_save_shard(future.result(), futures[future], out, shard_size))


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
    executor: str = "local",
    address: str | None = None,
) -> Path:
    """Collect (or resume collecting) ``n_sequences`` sequences of ``m + k`` steps into ``out``.

    Args:
        world: a world of :mod:`fwm_gym.world.worlds`, or its name.
        n_sequences, m, k: how many sequences, of how many history and horizon steps.
        out: the dataset folder (created; resumed when it holds a dataset of the same settings).
        seed: sequence ``i`` depends on ``seed + i`` alone.
        shard_size: sequences per ``.npz`` shard.
        noise: the controller's noise (default: the world's).
        progress: show a progress bar.
        jobs: worker processes, one shard each at a time (1: this process).
        executor: ``"local"`` (``jobs`` processes) or ``"ray"`` (one Ray task per shard on the
            cluster at ``address``, :mod:`fwm_gym.experiments.executor`; the shards are written
            here). Every executor gives the same dataset.
    """
    world = get_world(world)
    if n_sequences < 1 or m < 1 or k < 1 or shard_size < 1 or jobs < 1:
        raise ValueError(f"Expected n_sequences, m, k, shard_size, jobs >= 1, got {n_sequences}, {m}, {k}, {shard_size}, {jobs}")
    if executor not in ("local", "ray"):
        raise ValueError(f"Expected executor 'local' or 'ray', got {executor!r}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    config = {"world": world.name, "n_sequences": n_sequences, "m": m, "k": k, "seed": seed, "shard_size": shard_size, "noise": noise}
    config["format"] = DATA_FORMAT
    manifest, done = _open_manifest(out, config)
    manifest_path = out / "manifest.json"
    from tqdm.auto import tqdm

    bar = tqdm(total=n_sequences, desc=f"collect {world.name}", disable=not progress, initial=sum(s["count"] for s in done.values()))
    todo = [(first, min(shard_size, n_sequences - first)) for first in range(0, n_sequences, shard_size) if first not in done]

    def finished(entry: dict[str, Any]) -> None:
        manifest["shards"].append(entry)
        manifest["shards"].sort(key=lambda s: s["first"])
        write_json(manifest_path, manifest)
        bar.update(entry["count"])

    _run_shards(world.name, todo, (seed, m + k, noise, str(out), shard_size), jobs, executor, address, finished)
    bar.close()
    write_json(manifest_path, manifest)
    return out
