"""The pretrained foundation dynamics model as a predictor (``"pretrained"``).

:class:`PretrainedPredictor` wraps :class:`~fwm_gym.foundation.model.DynamicsTransformer`
(weights from ``fwm-gym pretrain``; the package ships one set): every request of a call is one
row of one forward pass, the model reads the last ``context`` steps of each history with their
actions, and the answer is the mean of the predicted next displacement (``sample=True``: a
draw from the predicted Gaussian, from the slot's seeded stream, so that rollouts give a
probability of being unsafe). The answer goes through the same guard and constraints as every
other predictor's. A world with more objects than the model was trained for, or an action it
cannot encode (a discrete index above its range, more continuous dimensions), is a
``ValueError``, before any prediction.

Example:
    >>> from fwm_gym.world.spec import load_spec
    >>> p = PretrainedPredictor(load_spec("cartpole_pymunk"))
    >>> req = PredictionRequest(("cart", "pole"), [[[70.0, 80.0], [70.0, 60.0]]] * 4, [0, 1, 0, 1], (96, 144), observed=4)
    >>> p.predict([req])[0].xy.shape
    (2, 2)
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from fwm_gym.foundation.action_fit import action_fit
from fwm_gym.foundation.model import EVIDENCE_Z_CAP, LOOKBACK, action_features, encode, object_features, window_start
from fwm_gym.predict.base import BasePredictor, Prediction, PredictionRequest
from fwm_gym.world.spec import WorldSpec

__all__ = ["PretrainedPredictor"]


@dataclass
class _SlotCache:
    """What a slot's last request was (to tell whether the next one extends it) and the time
    attention's keys and values of its window's rows ``(layers, 2, K, heads, context, dh)``."""

    length: int
    start: int
    lead: int
    observed: int
    frame_size: tuple[int, int]
    tail: np.ndarray
    actions: list[Any]
    keys: torch.Tensor


def _same(a: Any, b: Any) -> bool:
    return a is b or (a is not None and b is not None and np.array_equal(np.asarray(a), np.asarray(b)))


class PretrainedPredictor(BasePredictor):
    """See the module docstring.

    Args:
        spec: the world (checked against what the model can encode); ``None``: unchecked.
        weights: a ``fwm-gym pretrain`` (or ``fwm-gym finetune --predictor pretrained``) file;
            default: the shipped weights.
        sample: draw each answer from the predicted distribution instead of taking its mean.
        threads: torch threads (default: torch's).
        cache: keep each slot's keys and values, so that a step whose history is the last
            one's with one row more computes that row alone (the answers are the same as
            without, up to float rounding).
    """

    batched = True

    def __init__(
        self, spec: WorldSpec | None = None, weights: str | Path | None = None, sample: bool = False, threads: int | None = None, cache: bool = True
    ):
        super().__init__()
        from fwm_gym.foundation.checkpoint import load_model

        self.model, self.meta = load_model(weights)
        self.config = self.model.config
        self.weights = str(weights) if weights is not None else "shipped"
        self.sample = bool(sample)
        self.threads = threads
        self.cache = bool(cache)
        self._rngs: dict[int, np.random.Generator] = {}
        self._cache: dict[int, _SlotCache] = {}
        if spec is not None and len(spec.objects) > self.config.max_objects:
            raise ValueError(f"The pretrained model was trained for at most {self.config.max_objects} objects; {spec.name!r} has {len(spec.objects)}")

    @property
    def sampled(self) -> bool:
        """Whether answers are draws (rollouts of one start then differ by their seeds)."""
        return self.sample

    def reset(self, slot: int, seed: int | None) -> None:
        """Reseed ``slot``'s stream of draws; a new episode starts without cached rows."""
        self._rngs[slot] = np.random.default_rng(seed)
        self._cache.pop(slot, None)

    def _rng(self, slot: int) -> np.random.Generator:
        if slot not in self._rngs:
            self._rngs[slot] = np.random.default_rng()
        return self._rngs[slot]

    def predict(self, requests: Sequence[PredictionRequest]) -> list[Prediction]:
        if not requests:
            return []
        if self.threads:
            torch.set_num_threads(self.threads)
        steps: list[Any] = [None] * len(requests)  # (mean, std, reference position) per request
        grown = [i for i, r in enumerate(requests) if self.cache and self._extends(r)]
        fresh = sorted(set(range(len(requests))) - set(grown))
        with torch.inference_mode():
            if fresh:
                self._prefill([requests[i] for i in fresh], fresh, steps)
            if grown:
                self._grow([requests[i] for i in grown], grown, steps)
        out = []
        grown_set = set(grown)
        for i, (r, (mean, std, ref)) in enumerate(zip(requests, steps)):
            n = len(r.names)
            step = mean[:n]
            if self.sample:
                step = step + std[:n] * self._rng(r.slot).standard_normal(step.shape)
            stats = {"tokens_generated": 0, "std_px": std[:n].round(4).tolist(), "cached": i in grown_set}
            out.append(Prediction(ref[:n] + step, None, stats))
        return out

    def history_nll(self, requests: Sequence[PredictionRequest]) -> np.ndarray:
        """Each request's negative log-likelihood under the model of the real (segmented) rows
        of its window, teacher-forced: the sum over the observed steps after the first and the
        objects seen in them of the Gaussian NLL of the displacement the model predicted from
        the rows before, each error counted as at most
        :data:`~fwm_gym.foundation.model.EVIDENCE_Z_CAP` standard deviations (a request with no
        such step: 0). What
        :class:`~fwm_gym.predict.experts.ExpertsPredictor` tells its experts apart by."""
        if not requests:
            return np.zeros(0)
        if self.threads:
            torch.set_num_threads(self.threads)
        enc = self._encode(requests)
        with torch.inference_mode():
            mean, std = self.model(enc.features, enc.actions, enc.slots, enc.times)
        mean_np, std_np = mean[:, :-1].double().numpy(), std[:, :-1].double().numpy()
        target = enc.ref[:, 1:] - enc.ref[:, :-1]
        feats = enc.features.numpy()
        valid = (feats[:, 1:, :, 0] > 0) & (feats[:, 1:, :, 1] > 0) & enc.times[:, :-1, None].numpy() & np.isfinite(target).all(-1)
        z = np.clip(np.where(valid[..., None], (np.nan_to_num(target) - mean_np) / std_np, 0.0), -EVIDENCE_Z_CAP, EVIDENCE_Z_CAP)
        nll = 0.5 * z**2 + np.where(valid[..., None], np.log(std_np) + 0.5 * np.log(2 * np.pi), 0.0)
        return nll.sum(axis=(1, 2, 3))

    def _extends(self, r: PredictionRequest) -> bool:
        """Whether ``r``'s history is its slot's cached one with one row more (same window)."""
        c = self._cache.get(r.slot)
        t = len(r.history)
        if c is None or c.length + 1 != t or c.start != window_start(t, self.config.context):
            return False
        if c.observed != r.observed or c.frame_size != (int(r.frame_size[0]), int(r.frame_size[1])) or c.tail.shape[1:] != r.history.shape[1:]:
            return False
        acts = list(r.actions[c.start : t - 1])
        return np.array_equal(r.history[c.lead : t - 1], c.tail) and len(acts) == len(c.actions) and all(_same(a, b) for a, b in zip(acts, c.actions))

    def _encode(self, requests: Sequence[PredictionRequest]) -> Any:
        return encode(
            [r.history for r in requests],
            [list(r.actions) for r in requests],
            [r.frame_size for r in requests],
            [r.observed for r in requests],
            self.config,
        )

    def _prefill(self, requests: Sequence[PredictionRequest], index: Sequence[int], steps: list[Any]) -> None:
        """Whole windows through the model; their keys and values kept per slot."""
        enc = self._encode(requests)
        kv: list[tuple[torch.Tensor, torch.Tensor]] = []
        mean, std = self.model(enc.features, enc.actions, enc.slots, enc.times, kv=kv if self.cache else None)
        mean, std = mean[:, -1].double().numpy(), std[:, -1].double().numpy()
        width = enc.features.shape[1]
        for b, (i, r) in enumerate(zip(index, requests)):
            steps[i] = (mean[b], std[b], enc.ref[b, -1])
            if self.cache:
                rows = int(enc.times[b].sum())
                keys = torch.zeros(len(kv), 2, *kv[0][0].shape[1:3], self.config.context, kv[0][0].shape[-1])
                for layer, (k, v) in enumerate(kv):
                    keys[layer, 0, :, :, :rows] = k[b, :, :, width - rows :]
                    keys[layer, 1, :, :, :rows] = v[b, :, :, width - rows :]
                self._remember(r, keys)

    def _grow(self, requests: Sequence[PredictionRequest], index: Sequence[int], steps: list[Any]) -> None:
        """One new row per request, attending to its slot's cached keys and values."""
        config = self.config
        caches = [self._cache[r.slot] for r in requests]
        feats, codes, refs, slots = [], [], [], []
        for r in requests:
            t, n = len(r.history), r.history.shape[1]
            lead = max(0, t - 1 - LOOKBACK)
            f, ref, _ = object_features(r.history[lead:], np.arange(lead, t) < r.observed, r.frame_size)
            row = np.zeros((config.max_objects, f.shape[-1]), np.float32)
            row[:n] = f[-1]
            feats.append(row)
            codes.append(action_features([r.actions[-1]], config)[0])
            refs.append(ref[-1])
            slots.append(np.arange(config.max_objects) < n)
        past_len = torch.tensor([c.length - c.start for c in caches])
        longest = int(past_len.max())
        stacked = torch.stack([c.keys[..., :longest, :] for c in caches])  # (B, layers, 2, K, heads, L, dh)
        past = [(stacked[:, layer, 0], stacked[:, layer, 1]) for layer in range(stacked.shape[1])]
        fit = None
        if config.action_fit:  # the fit reads the whole window (cheap beside the transformer)
            enc = self._encode(requests)
            fit = action_fit(enc.features, enc.actions, enc.times)[:, -1]
        mean_t, std_t, new = self.model.step(
            torch.from_numpy(np.stack(feats)),
            torch.from_numpy(np.stack(codes)),
            torch.from_numpy(np.stack(slots)),
            past_len,
            past,
            past_len,
            fit,
        )
        mean, std = mean_t.double().numpy(), std_t.double().numpy()
        for b, (i, r, c) in enumerate(zip(index, requests, caches)):
            steps[i] = (mean[b], std[b], refs[b])
            for layer, (k, v) in enumerate(new):
                c.keys[layer, 0, :, :, int(past_len[b])] = k[b, :, :, 0]
                c.keys[layer, 1, :, :, int(past_len[b])] = v[b, :, :, 0]
            self._remember(r, c.keys)

    def _remember(self, r: PredictionRequest, keys: torch.Tensor) -> None:
        t = len(r.history)
        start = window_start(t, self.config.context)
        lead = max(0, start - LOOKBACK)
        size = (int(r.frame_size[0]), int(r.frame_size[1]))
        self._cache[r.slot] = _SlotCache(t, start, lead, r.observed, size, r.history[lead:].copy(), list(r.actions[start:]), keys)
