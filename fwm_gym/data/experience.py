"""The experience bank: real sequences as latents + actions, and their nearest transitions.

A bank holds real sequences of a world, segmented once into the ``(T, n, 2)`` centroid latent
(:class:`~fwm_gym.pipeline.perception.Perception` with the spec's colour segmenter, coverage-weighted
centroids, as the imagined env sees its reset frames), with the actions taken at each frame.
Every step ``t -> t + 1`` of a sequence is a *transition*; :meth:`ExperienceBank.neighbours`
finds the transitions most like a query (the last latent, its last motion and the action about
to be taken), by Euclidean distance on features standardised over the bank:

* the latent: each object's centroid, and each object's offset from the first object (the
  cart pole's angle is the pole's offset from the cart, which absolute positions blur);
* the velocity: each object's motion over the last frame;
* the action: one-hot for discrete actions (weighted, so that neighbours share the action).

Coordinates that never vary in the bank (a cart's ``y``) are left out. Built two ways:

* :meth:`ExperienceBank.from_dataset` reads a ``fwm-gym collect`` folder (its recorded
  ``latents`` where the shards hold them and the spec is the world's own, else its frames,
  segmented) and caches the latents next to its shards, in ``experience_<key>.npz``, keyed by
  the spec and the segmenter's settings; the file also holds the shards' checksums, so a
  changed dataset is read again. Recorded latents keep a hidden object at its previous
  position, where segmenting here leaves it NaN (its transitions out of the bank).
* :meth:`ExperienceBank.from_sequences` takes any list of frame sequences and their actions.

The bank records the seed of each sequence (``-1``: unknown). Seeds inside the benchmarks'
ranges (:data:`RESERVED_SEEDS`: eval's test sequences from 10,000, the fidelity starts from
20,000) are refused, so that nothing a benchmark tests on can be retrieved from the bank
(``allow_overlap=True`` only warns). A collected sequence of seed ``s`` and index ``i`` is
drawn from the stream ``[s, i]``, the same as eval's test sequence ``i`` when ``s`` is 10,000.

Example:
    >>> import numpy as np
    >>> from fwm_gym.world.spec import load_spec
    >>> spec = load_spec("cartpole")
    >>> xy = np.cumsum(np.ones((6, 2, 2)), axis=0) + 50  # two objects moving by (1, 1) a frame
    >>> bank = ExperienceBank(spec.object_names, spec.frame_size, [xy], [np.zeros(6, int)], seeds=[0])
    >>> len(bank), bank.neighbours(xy[:3], [0, 0, 0], k=2).displacement.mean(0).tolist()
    (4, [[1.0, 1.0], [1.0, 1.0]])
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from fwm_gym.world.spec import WorldSpec, load_spec

__all__ = ["ExperienceBank", "Neighbours", "RESERVED_SEEDS", "reserved_overlap", "CACHE_FORMAT"]

log = logging.getLogger(__name__)

CACHE_FORMAT = 1
RESERVED_SEEDS: dict[str, tuple[int, int]] = {"eval": (10_000, 20_000), "fidelity": (20_000, 30_000)}
"""Seed ranges ``[lo, hi)`` the benchmarks test on (eval's ``TEST_SEED`` and the fidelity
benchmark's ``FIDELITY_SEED``, with room for their sequence indices): no bank may hold them."""

ACTION_WEIGHT = 3.0  # standard deviations between two different discrete actions


def reserved_overlap(seeds: Sequence[int] | np.ndarray) -> dict[str, list[int]]:
    """The recorded ``seeds`` that fall in a benchmark's range of :data:`RESERVED_SEEDS`, by
    benchmark (empty: disjoint)."""
    s = np.asarray(seeds, int)
    out = {}
    for name, (lo, hi) in RESERVED_SEEDS.items():
        hit = s[(s >= lo) & (s < hi)]
        if len(hit):
            out[name] = sorted({int(v) for v in hit})
    return out


@dataclass
class Neighbours:
    """The nearest transitions to a query.

    Attributes:
        sequence: ``(k,)`` the sequence of each neighbour.
        t: ``(k,)`` the frame each neighbour's transition starts from (it goes ``t -> t + 1``).
        distance: ``(k,)`` distance in standardised feature space, nearest first.
        displacement: ``(k, n, 2)`` each neighbour's next displacement ``z[t + 1] - z[t]``.
        velocity: ``(k, n, 2)`` each neighbour's last motion ``z[t] - z[t - 1]``.
    """

    sequence: np.ndarray
    t: np.ndarray
    distance: np.ndarray
    displacement: np.ndarray
    velocity: np.ndarray


def _sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _segmenter_key(spec: WorldSpec) -> str:
    """What decides the latents: the spec (objects, colours, frame size) and the colour
    segmenter's settings, as text to hash."""
    from fwm_gym.pipeline.segment import ColorSegmenter
    from fwm_gym.pipeline.segment.color import ColorSegmenterConfig

    config = dataclasses.asdict(ColorSegmenterConfig())
    return json.dumps({"spec": spec.to_dict(), "segmenter": ColorSegmenter.__name__, "config": config, "format": CACHE_FORMAT}, sort_keys=True)


def segment_sequence(spec: WorldSpec, frames: Sequence[np.ndarray]) -> np.ndarray:
    """``(T, n, 2)`` coverage-weighted centroids of one sequence's frames (NaN where an object
    is not found), with the spec's colour segmenter."""
    from fwm_gym.pipeline.perception import Perception
    from fwm_gym.pipeline.segment import ColorSegmenter

    eye = Perception(spec, ColorSegmenter.from_spec(spec))
    frames = [eye.frame(f) for f in frames]
    out = np.full((len(frames), len(spec.object_names), 2), np.nan)
    for t, seg in enumerate(eye.segment(frames)):
        for j, p in enumerate(eye.points(seg)):
            if p is not None:
                out[t, j] = p
    return out


class ExperienceBank:
    """Real sequences of one world as latents and actions, searchable by transition.

    Args:
        names: object names, the order of the latents' second axis.
        frame_size: ``(H, W)`` of the frames the centroids live in.
        latents: one ``(T_i, n, 2)`` array per sequence (NaN: object not found there; its
            transitions are left out).
        actions: one ``(T_i,)`` (or ``(T_i, d)``) array per sequence; ``actions[i][t]`` was
            applied at frame ``t``.
        seeds: each sequence's seed (``None`` or ``-1``: unknown).
        source: where the sequences came from (for messages).
        allow_overlap: only warn (instead of a ``ValueError``) when a seed is a benchmark's.
    """

    def __init__(
        self,
        names: Sequence[str],
        frame_size: tuple[int, int],
        latents: Sequence[np.ndarray],
        actions: Sequence[Any],
        seeds: Sequence[int] | np.ndarray | None = None,
        source: str = "sequences",
        allow_overlap: bool = False,
    ):
        self.names = tuple(names)
        self.frame_size = (int(frame_size[0]), int(frame_size[1]))
        self.latents = [np.asarray(z, float) for z in latents]
        self.actions = [np.asarray(a) for a in actions]
        self.source = source
        if len(self.latents) != len(self.actions) or not self.latents:
            raise ValueError(f"Expected one action sequence per latent sequence (at least one), got {len(self.latents)} and {len(self.actions)}")
        for i, (z, a) in enumerate(zip(self.latents, self.actions)):
            if z.ndim != 3 or z.shape[1:] != (len(self.names), 2) or len(a) != len(z):
                raise ValueError(f"Sequence {i}: expected latents (T, {len(self.names)}, 2) and T actions, got {z.shape} and {len(a)}")
        self.seeds = np.full(len(self.latents), -1, int) if seeds is None else np.asarray(seeds, int)
        if self.seeds.shape != (len(self.latents),):
            raise ValueError(f"Expected one seed per sequence ({len(self.latents)}), got {self.seeds.shape}")
        overlap = reserved_overlap(self.seeds)
        if overlap:
            msg = f"The experience bank {source} holds seeds of the benchmarks' test sequences {overlap}; collect it with seeds below 10000"
            if not allow_overlap:
                raise ValueError(msg + " (or pass allow_overlap=True)")
            warnings.warn(msg, stacklevel=2)
        self.unknown_seeds = int((self.seeds < 0).sum())
        self._index()

    # ------------------------------------------------------------------ construction

    @classmethod
    def from_sequences(
        cls,
        frames_list: Sequence[Sequence[np.ndarray]],
        actions_list: Sequence[Sequence[Any]],
        spec: WorldSpec | str,
        seeds: Sequence[int] | None = None,
        **kwargs: Any,
    ) -> ExperienceBank:
        """A bank of frame sequences (each ``T`` frames, with the ``T`` actions taken at them;
        ``T - 1`` actions: the last frame's is unknown and repeated), segmented now."""
        spec = load_spec(spec)
        latents, actions = [], []
        for i, (frames, acts) in enumerate(zip(frames_list, actions_list, strict=True)):
            acts = list(acts)
            if len(acts) == len(frames) - 1 and acts:
                acts.append(acts[-1])
            if len(acts) != len(frames):
                raise ValueError(f"Sequence {i}: expected {len(frames)} (or {len(frames) - 1}) actions for {len(frames)} frames, got {len(acts)}")
            latents.append(segment_sequence(spec, frames))
            actions.append(np.asarray(acts))
        return cls(spec.object_names, spec.frame_size, latents, actions, seeds, **kwargs)

    @classmethod
    def from_dataset(cls, path: str | Path, spec: WorldSpec | str | None = None, cache: bool = True, **kwargs: Any) -> ExperienceBank:
        """The bank of a ``fwm-gym collect`` folder, segmented once and cached beside its shards.

        Args:
            path: the dataset folder.
            spec: the world spec to segment with (default: the dataset's world's).
            cache: read and write ``experience_<key>.npz`` in the folder (an unwritable folder
                is logged and the latents are kept in memory only).
        """
        from fwm_gym.data.dataset import load_dataset
        from fwm_gym.world.worlds import get_world

        path = Path(path)
        manifest_path = path / "manifest.json"
        if not manifest_path.exists():
            raise ValueError(f"No dataset at {path} (no manifest.json); collect one with: fwm-gym collect --world WORLD --out {path}")
        manifest = json.loads(manifest_path.read_text())
        world = manifest["config"]["world"]
        own = get_world(world).world_spec
        spec = own if spec is None else load_spec(spec)
        if spec.name != own.name:
            raise ValueError(
                f"The dataset {path} holds {world!r} sequences (spec {own.name!r}), not of the spec {spec.name!r}; collect one with --world for it"
            )
        key = _segmenter_key(spec)
        data_sum = _sha("".join(s["sha256"] for s in manifest["shards"]).encode())
        file = path / f"experience_{_sha(key.encode())[:12]}.npz"
        if cache and file.exists():
            with np.load(file, allow_pickle=False) as d:
                if str(d["data_sha256"]) == data_sum and str(d["key"]) == key:
                    lengths = d["lengths"]
                    bounds = np.cumsum([0, *lengths])
                    z, a = d["latents"], d["actions"]
                    log.info("experience bank of %s from %s", path, file)
                    return cls(
                        spec.object_names, spec.frame_size, [z[b:e] for b, e in zip(bounds[:-1], bounds[1:])],
                        [a[b:e] for b, e in zip(bounds[:-1], bounds[1:])], d["seeds"], str(path), **kwargs,
                    )  # fmt: skip
        # The centroids collect recorded (the same coverage-weighted segmentation, of the
        # world's own spec) are used as they are; other shards or specs are segmented here.
        recorded = spec.to_dict() == own.to_dict()
        data = load_dataset(path, frames=not recorded)
        if recorded and data.latents is not None:
            latents = [np.asarray(z, float) for z in data.latents]
        else:
            latents = [segment_sequence(spec, seq) for seq in data.frames]
        bank = cls(spec.object_names, spec.frame_size, latents, list(data.actions), data.seeds, str(path), **kwargs)
        if cache:
            arrays: dict[str, Any] = {
                "latents": np.concatenate(latents),
                "actions": np.concatenate(list(data.actions)),
                "lengths": np.asarray([len(z) for z in latents]),
                "seeds": np.asarray(data.seeds, int),
                "data_sha256": np.asarray(data_sum),
                "key": np.asarray(key),
            }
            tmp = file.with_name(file.name + ".tmp.npz")
            try:
                np.savez_compressed(tmp, **arrays)
                os.replace(tmp, file)
            except OSError as exc:
                log.warning("experience bank of %s not cached (%s)", path, exc)
        return bank

    # ------------------------------------------------------------------ search

    def _action_features(self, actions: np.ndarray) -> np.ndarray:
        a = np.asarray(actions)
        if self._n_actions:
            idx = a.astype(int).reshape(-1)
            out = np.zeros((len(idx), self._n_actions))
            inside = (idx >= 0) & (idx < self._n_actions)
            out[np.arange(len(idx))[inside], idx[inside]] = ACTION_WEIGHT / np.sqrt(2)
            return out
        return a.reshape(len(a), -1).astype(float)

    def _raw(self, z: np.ndarray, v: np.ndarray) -> np.ndarray:
        """``(N, F)`` unscaled latent + velocity features of ``(N, n, 2)`` latents and motions."""
        offsets = z - z[:, :1]
        return np.concatenate([z.reshape(len(z), -1), offsets.reshape(len(z), -1), v.reshape(len(v), -1)], axis=1)

    def _index(self) -> None:
        seq, ts, zs, vs, ds, acts = [], [], [], [], [], []
        for i, (z, a) in enumerate(zip(self.latents, self.actions)):
            for t in range(1, len(z) - 1):
                window = z[t - 1 : t + 2]
                if not np.isfinite(window).all():
                    continue
                seq.append(i)
                ts.append(t)
                zs.append(z[t])
                vs.append(z[t] - z[t - 1])
                ds.append(z[t + 1] - z[t])
                acts.append(a[t])
        if not seq:
            raise ValueError(f"The experience bank {self.source} has no complete transition (sequences of 3+ frames with every object found)")
        self.sequence, self.t = np.asarray(seq), np.asarray(ts)
        self.displacement, self.velocity = np.stack(ds), np.stack(vs)
        all_actions = np.asarray(acts)
        self._n_actions = int(all_actions.max()) + 1 if np.issubdtype(all_actions.dtype, np.integer) and all_actions.ndim == 1 else 0
        raw = self._raw(np.stack(zs), self.velocity)
        self._mean, std = raw.mean(0), raw.std(0)
        self._keep = std > 1e-6  # coordinates that never vary tell transitions apart by nothing
        self._scale = np.where(self._keep, std, 1.0)
        feats = (raw - self._mean)[:, self._keep] / self._scale[self._keep]
        act = self._action_features(all_actions)
        if not self._n_actions and act.shape[1]:
            self._amean, self._astd = act.mean(0), np.where(act.std(0) > 1e-6, act.std(0), 1.0)
            act = (act - self._amean) / self._astd
        self._features = np.concatenate([feats, act], axis=1)

    def __len__(self) -> int:
        """The number of transitions."""
        return len(self.sequence)

    def features(self, history: np.ndarray, action: Any) -> np.ndarray:
        """The standardised feature vector of a query: the last latent of ``history``
        (``(T, n, 2)``, in this bank's object order), its last motion and ``action``."""
        h = np.asarray(history, float)
        if h.ndim != 3 or h.shape[1:] != (len(self.names), 2):
            raise ValueError(f"Expected a history of shape (T, {len(self.names)}, 2), got {h.shape}")
        v = h[-1] - h[-2] if len(h) > 1 else np.zeros_like(h[-1])
        raw = self._raw(h[-1:], v[None])[0]
        feats = (raw - self._mean)[self._keep] / self._scale[self._keep]
        act = self._action_features(np.asarray([action]))
        if not self._n_actions and act.shape[1]:
            act = (act - self._amean) / self._astd
        return np.concatenate([feats, act[0]])

    def neighbours(self, history: np.ndarray, actions: Sequence[Any] | None = None, action: Any = None, k: int = 8) -> Neighbours:
        """The ``k`` transitions nearest to the query, nearest first.

        Args:
            history: ``(T, n, 2)`` latents, oldest first, objects in this bank's order.
            actions: the ``T`` actions of ``history`` (``actions[-1]``: the one about to be
                taken, unless ``action`` is given).
            action: the action about to be taken at ``history[-1]``.
            k: how many (at most the bank's transitions).
        """
        if k < 1:
            raise ValueError(f"Expected k >= 1, got {k}")
        if action is None:
            if actions is None or len(actions) == 0:
                raise ValueError("Expected the action about to be taken: give actions or action")
            action = list(actions)[-1]
        d = np.linalg.norm(self._features - self.features(history, action), axis=1)
        k = min(k, len(d))
        idx = np.argpartition(d, k - 1)[:k] if k < len(d) else np.arange(len(d))
        idx = idx[np.lexsort((idx, d[idx]))]  # nearest first, ties by bank order: deterministic
        return Neighbours(self.sequence[idx], self.t[idx], d[idx], self.displacement[idx], self.velocity[idx])

    def window(self, sequence: int, t: int, lines: int, order: int) -> tuple[np.ndarray, np.ndarray]:
        """The latents and actions of a worked example ending in transition ``(sequence, t)``:
        frames ``t + 2 - lines - order .. t + 1`` (fewer at a sequence's start), so that a mode
        of difference ``order`` writes ``lines`` lines, the last one frame ``t + 1``. A frame
        that lost an object cuts the window: it starts after the last such frame (the
        transition's own frames ``t - 1 .. t + 1`` are complete in every indexed one)."""
        z, a = self.latents[sequence], self.actions[sequence]
        lo = max(0, t + 2 - lines - order)
        lost = np.flatnonzero(~np.isfinite(z[lo : t + 2]).all(axis=(1, 2)))
        if len(lost):
            lo += int(lost[-1]) + 1
        return z[lo : t + 2], a[lo : t + 2]
