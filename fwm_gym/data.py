"""Sequence datasets: a real world + its image-based controller -> ``.npz`` shards + manifest.

Layout of a dataset folder::

    manifest.json        world, m, k, controller, seed, shard size, and per shard its file,
                         first sequence index, count and sha256
    shard_00000.npz      frames (N, m+k, H, W, 3) uint8, actions (N, m+k), states (N, m+k, d),
                         safe (N, m+k) bool, seeds (N,), split (N,) str

Sequence ``i`` is generated from seed ``seed + i`` alone (burn-in length, controller noise,
physics), so an interrupted collection resumed later gives the same dataset as one run without
interruption. Shards and the manifest are written to temporary files and renamed, so no
half-written shard is ever left under its final name; a shard whose checksum does not match is
regenerated on resume, and refused (or skipped and counted, ``on_corrupt="skip"``) on load.

A sequence whose real episode ends before ``m + k`` steps (a lander that lands) is discarded;
sequence ``i`` then tries seed ``seed + i + attempt * 1_000_003``.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

__all__ = ["WORLDS", "DatasetError", "Dataset", "GymnasiumPixels", "collect", "load_dataset", "make_controller", "make_real_world"]

# The experiment worlds: real env, spec, controller and its noise. `kind` says how results are
# read: "cartpole" worlds get the pole-angle error and the upright/falling split, "lander" worlds
# a CD in world units (the frame spans x in [0, 20]).
WORLDS: dict[str, dict[str, Any]] = {
    "cartpole": {"real_id": "fwm/CartPolePixels-v0", "spec": "cartpole_pymunk", "real_kwargs": {"terminate": False}, "controller": "CartPolePDController", "noise": 0.5, "kind": "cartpole"},
    "lunar_lander": {"real_id": "fwm/LunarLanderPixels-v0", "spec": "lunar_lander", "real_kwargs": {}, "controller": "LanderHeuristicController", "noise": 0.3, "kind": "lander"},
    "robot": {"real_id": "fwm/RobotObstacles-v0", "spec": "robot", "real_kwargs": {}, "controller": "RobotAvoidController", "noise": 0.3, "kind": "robot"},
    # Gymnasium's own envs, observed through their rgb_array frames (pygame; Box2D for the lander).
    # CartPole-v1 ends its episodes at 12 degrees, so its sequences never reach the unsafe pi/4.
    "gym_cartpole": {"real_id": "CartPole-v1", "spec": "cartpole", "real_kwargs": {}, "controller": "CartPolePDController", "noise": 0.3, "kind": "cartpole", "gymnasium": True},
    "gym_lunar_lander": {"real_id": "LunarLander-v3", "spec": "gym_lunar_lander", "real_kwargs": {}, "controller": "LanderHeuristicController", "noise": 0.3, "kind": "lander", "gymnasium": True},
}
_MAX_BURN_IN = 40


class DatasetError(ValueError):
    """A dataset that does not match what was asked, or whose files are damaged."""


def make_controller(world: str, seed: int, noise: float | None = None):
    from fwm_gym import controllers

    cfg = _world(world)
    cls = getattr(controllers, cfg["controller"])
    return cls(cfg["spec"], noise=cfg["noise"] if noise is None else noise, seed=seed)


class GymnasiumPixels(gym.Wrapper):
    """A Gymnasium env whose observation is its rendered frame at the spec's size, with the true
    state and the paper's safety label in ``info`` (like this project's own worlds)."""

    def __init__(self, env: gym.Env, spec, kind: str):
        super().__init__(env)
        import cv2

        self._resize = lambda f: cv2.resize(f, (spec.frame_size[1], spec.frame_size[0]), interpolation=cv2.INTER_AREA)
        self.kind = kind
        self.observation_space = gym.spaces.Box(0, 255, (*spec.frame_size, 3), np.uint8)

    def _safe(self, state) -> bool:
        if self.kind == "cartpole":
            return bool(abs(state[2]) < np.pi / 4)
        x = state[0] * 10.0 + 10.0  # Gymnasium's normalised x back to world units in [0, 20]
        return bool(8.0 < x < 12.0)

    def _wrap(self, obs, info):
        info = dict(info, state=np.asarray(obs, np.float32), safe=self._safe(obs))
        return self._resize(self.env.render()), info

    def reset(self, **kwargs):
        return self._wrap(*self.env.reset(**kwargs))

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        frame, info = self._wrap(obs, info)
        return frame, reward, terminated, truncated, info


def make_real_world(world: str) -> gym.Env:
    """The real env of an experiment world, with pixel observations and ``info["state"/"safe"]``."""
    import fwm_gym  # noqa: F401  (registers the real worlds)
    from fwm_gym.spec import load_spec

    cfg = _world(world)
    if cfg.get("gymnasium"):
        env = gym.make(cfg["real_id"], render_mode="rgb_array", **cfg["real_kwargs"])
        return GymnasiumPixels(env, load_spec(cfg["spec"]), cfg["kind"])
    return gym.make(cfg["real_id"], **cfg["real_kwargs"], max_episode_steps=10**6)


def _world(world: str) -> dict[str, Any]:
    if world not in WORLDS:
        raise ValueError(f"Unknown world {world!r}; known: {sorted(WORLDS)}")
    return WORLDS[world]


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


def record_sequence(world: str, index: int, seed: int, length: int, noise: float | None = None) -> dict[str, Any] | None:
    """One sequence of ``length`` real steps under the world's controller (``None``: ended early)."""
    env = make_real_world(world)
    rng = np.random.default_rng([seed, index])
    controller = make_controller(world, int(rng.integers(2**31)), noise)
    frame, info = env.reset(seed=int(rng.integers(2**31)))
    for _ in range(int(rng.integers(0, _MAX_BURN_IN + 1))):
        frame, _, terminated, truncated, info = env.step(controller(frame))
        if terminated or truncated:
            return None
    frames, actions, states, safe = [], [], [], []
    for _ in range(length):
        frames.append(frame)
        states.append(np.asarray(info["state"], np.float32))
        safe.append(bool(info["safe"]))
        action = controller(frame)
        actions.append(action)
        frame, _, terminated, truncated, info = env.step(action)
        if (terminated or truncated) and len(frames) < length:
            return None
    states_arr = np.stack(states)
    split = ""
    if _world(world)["kind"] == "cartpole":
        split = "upright" if np.all(np.abs(states_arr[:, 2]) < np.radians(12)) else "falling"
    return {"frames": np.stack(frames), "actions": np.asarray(actions), "states": states_arr, "safe": np.asarray(safe), "split": split}


def collect(world: str, n_sequences: int, m: int, k: int, out: str | Path, seed: int = 0, shard_size: int = 50, noise: float | None = None, progress: bool = True) -> Path:
    """Collect (or resume collecting) ``n_sequences`` sequences of ``m + k`` steps into ``out``."""
    _world(world)
    if n_sequences < 1 or m < 1 or k < 1 or shard_size < 1:
        raise ValueError(f"Expected n_sequences, m, k, shard_size >= 1, got {n_sequences}, {m}, {k}, {shard_size}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    config = {"world": world, "n_sequences": n_sequences, "m": m, "k": k, "seed": seed, "shard_size": shard_size, "noise": noise, "format": 1}
    manifest_path = out / "manifest.json"
    manifest = {"config": config, "shards": []}
    if manifest_path.exists():
        old = json.loads(manifest_path.read_text())
        if old.get("config") != config:
            raise DatasetError(f"{out} holds a dataset collected with other settings {old.get('config')}; asked {config}")
        manifest = old
    done = {s["first"]: s for s in manifest["shards"] if (out / s["file"]).exists() and _sha256(out / s["file"]) == s["sha256"]}
    manifest["shards"] = sorted(done.values(), key=lambda s: s["first"])
    firsts = list(range(0, n_sequences, shard_size))
    from tqdm.auto import tqdm

    bar = tqdm(total=n_sequences, desc=f"collect {world}", disable=not progress, initial=sum(s["count"] for s in done.values()))
    for first in firsts:
        if first in done:
            continue
        count = min(shard_size, n_sequences - first)
        records, seeds = [], []
        for i in range(first, first + count):
            for attempt in range(100):
                s = seed + i + attempt * 1_000_003
                rec = record_sequence(world, i, s, m + k, noise)
                if rec is not None:
                    break
            else:
                raise RuntimeError(f"Sequence {i} of {world} ended early in 100 tries; lower m + k")
            records.append(rec)
            seeds.append(s)
            bar.update(1)
        name = f"shard_{first // shard_size:05d}.npz"
        tmp = out / (name + ".tmp.npz")
        np.savez_compressed(
            tmp,
            frames=np.stack([r["frames"] for r in records]),
            actions=np.stack([r["actions"] for r in records]),
            states=np.stack([r["states"] for r in records]),
            safe=np.stack([r["safe"] for r in records]),
            seeds=np.asarray(seeds),
            split=np.asarray([r["split"] for r in records]),
        )
        os.replace(tmp, out / name)
        manifest["shards"].append({"file": name, "first": first, "count": count, "sha256": _sha256(out / name)})
        manifest["shards"].sort(key=lambda s: s["first"])
        _write_json(manifest_path, manifest)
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

    def __len__(self) -> int:
        return len(self.frames)


def load_dataset(path: str | Path, world: str | None = None, m: int | None = None, k: int | None = None, on_corrupt: str = "error") -> Dataset:
    """Load and check a dataset.

    Args:
        world, m, k: what the caller needs; a dataset of another world, or with a shorter
            history or horizon than asked, is a :class:`DatasetError` (longer ones are sliced by
            the caller).
        on_corrupt: ``"error"`` (default) refuses a shard whose checksum does not match;
            ``"skip"`` leaves it out and lists it in ``skipped_shards``.
    """
    if on_corrupt not in ("error", "skip"):
        raise ValueError(f"Expected on_corrupt 'error' or 'skip', got {on_corrupt!r}")
    path = Path(path)
    manifest_path = path / "manifest.json"
    if not manifest_path.exists():
        raise DatasetError(f"No dataset at {path} (no manifest.json); collect one with: fwm-gym collect --out {path}")
    manifest = json.loads(manifest_path.read_text())
    config = manifest["config"]
    if world is not None and config["world"] != world:
        raise DatasetError(f"{path} holds {config['world']!r} sequences, asked for {world!r}")
    if (m is not None and config["m"] < m) or (k is not None and config["k"] < k):
        raise DatasetError(f"{path} has m={config['m']}, k={config['k']}; asked for m={m}, k={k}")
    parts, skipped = [], []
    for shard in manifest["shards"]:
        file = path / shard["file"]
        if not file.exists() or _sha256(file) != shard["sha256"]:
            if on_corrupt == "skip":
                skipped.append(shard["file"])
                continue
            raise DatasetError(f"Shard {file} is missing or damaged (checksum mismatch); re-run fwm-gym collect with the same settings to regenerate it, or load with on_corrupt='skip'")
        with np.load(file) as data:
            parts.append({key: data[key] for key in data.files})
    if not parts:
        raise DatasetError(f"No usable shard in {path}")
    cat = {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}
    return Dataset(config, cat["frames"], cat["actions"], cat["states"], cat["safe"], cat["seeds"], cat["split"], skipped)
