"""Reading a collected sequence dataset: ``manifest.json`` + checksummed ``.npz`` shards.

A core module (no import of :mod:`fwm_gym.experiments`), so that what trains on recorded
sequences (:mod:`fwm_gym.data.experience`, :mod:`fwm_gym.training.finetune`) can read them without climbing
a layer. The writer, :func:`fwm_gym.experiments.data.collect`, sits with the experiments and
uses the names below for the format it writes.

Layout of a dataset folder::

    manifest.json        {"config": {world, n_sequences, m, k, seed, shard_size, noise, format},
                          "shards": [{file, first, count, sha256}, ...]}
    shard_00000.npz      frames (N, m+k, H, W, 3) uint8, actions (N, m+k), states (N, m+k, d),
                         safe (N, m+k) bool, seeds (N,), split (N,) str, latents (N, m+k, n, 2)
                         (format 2: coverage-weighted colour-segmentation centroids)

A format-1 dataset's ``latents`` (plain mask means) are not loaded; its frames are, so that the
caller segments them again.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from fwm_gym.world.worlds import World, get_world

__all__ = ["DATA_FORMAT", "Dataset", "DatasetError", "load_dataset", "sha256_file", "write_json"]

# 2: shards hold ``latents`` (coverage-weighted centroids). A format-1 dataset's shards load
# their frames instead, and the centroids are segmented again from them.
DATA_FORMAT = 2


class DatasetError(ValueError):
    """A dataset that does not match what was asked, or whose files are damaged."""


def sha256_file(path: Path) -> str:
    """The hex SHA-256 of a file's bytes, read in 1 MiB blocks (a shard's checksum)."""
    h = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def write_json(path: Path, data: dict) -> None:
    """Write ``data`` as JSON to a temporary file and rename it over ``path`` (atomic)."""
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(data, indent=2, sort_keys=True))
    os.replace(tmp, path)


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


def _read_manifest(path: Path, world: str | World | None, m: int | None, k: int | None) -> dict[str, Any]:
    """The manifest of the dataset at ``path``, checked against the world, m and k asked."""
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
    return manifest


def _read_shard(file: Path, config: dict[str, Any], frames: bool) -> dict[str, np.ndarray]:
    """The arrays of one shard: without a format-1 shard's ``latents``, and without the frames
    when they are not asked for and the shard's latents stand in for them."""
    with np.load(file) as data:
        keys = [key for key in data.files if key != "latents" or config.get("format", 1) >= DATA_FORMAT]
        keys = [key for key in keys if frames or key != "frames" or "latents" not in keys]
        return {key: data[key] for key in keys}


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
    manifest = _read_manifest(path, world, m, k)
    config = manifest["config"]
    parts, skipped, loaded = [], [], 0
    for shard in manifest["shards"]:
        if limit is not None and loaded >= limit:
            break
        file = path / shard["file"]
        if not file.exists() or sha256_file(file) != shard["sha256"]:
            if on_corrupt == "skip":
                skipped.append(shard["file"])
                continue
            raise DatasetError(
                f"Shard {file} is missing or damaged (checksum mismatch); re-run fwm-gym collect with the same settings to regenerate it, or load with on_corrupt='skip'"
            )
        parts.append(_read_shard(file, config, frames))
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
