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
from fwm_gym.predict.key_pool import KeyPool
from fwm_gym.world.spec import WorldSpec

__all__ = ["PretrainedPredictor"]


@dataclass
class _SlotCache:
    """What a slot's last request was (to tell whether the next one extends it); the time
    attention's keys and values of its window's rows are the slot's row of the :class:`KeyPool`."""

    length: int
    start: int
    lead: int
    observed: int
    frame_size: tuple[int, int]
    tail: np.ndarray
    actions: list[Any]

    @property
    def rows(self) -> int:
        """The window's rows cached (its keys and values in the pool)."""
        return self.length - self.start


def _same(a: Any, b: Any) -> bool:
    return a is b or (a is not None and b is not None and np.array_equal(np.asarray(a), np.asarray(b)))


def _same_actions(a: list[Any], b: list[Any]) -> bool:
    """Whether two lists of actions are equal, element by element (:func:`_same`)."""
    if len(a) != len(b):
        return False
    try:
        return bool(a == b)  # scalars (discrete indices): the list's own comparison
    except ValueError:  # arrays of several values have no single truth value
        return all(_same(x, y) for x, y in zip(a, b))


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
        heads = self.config.heads
        self._keys = KeyPool(self.config.layers, self.config.max_objects, heads, self.config.context, self.config.d_model // heads)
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
            if not self.cache or len({r.slot for r in requests}) < len(requests):
                # Without the cache, or with two requests of one slot (one row of keys each
                # slot): whole windows, and the slots start again without cached rows.
                self._whole(requests, steps)
                grown = []
                for r in requests:
                    self._cache.pop(r.slot, None)
            else:  # a new window's rows but its last are cached first; then every last row in one step
                cached = dict(zip(fresh, self._prefill([requests[i] for i in fresh]))) if fresh else {}
                past = [cached[i] if i in cached else self._cache[r.slot].rows for i, r in enumerate(requests)]
                self._grow(requests, past, steps)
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
        return np.array_equal(r.history[c.lead : t - 1], c.tail) and _same_actions(list(r.actions[c.start : t - 1]), c.actions)

    def _encode(self, requests: Sequence[PredictionRequest]) -> Any:
        return encode(
            [r.history for r in requests],
            [list(r.actions) for r in requests],
            [r.frame_size for r in requests],
            [r.observed for r in requests],
            self.config,
        )

    def _whole(self, requests: Sequence[PredictionRequest], steps: list[Any]) -> None:
        """Whole windows through the model (nothing cached)."""
        enc = self._encode(requests)
        mean, std = self.model(enc.features, enc.actions, enc.slots, enc.times)
        mean, std = mean[:, -1].double().numpy(), std[:, -1].double().numpy()
        for b in range(len(requests)):
            steps[b] = (mean[b], std[b], enc.ref[b, -1])

    def _prefill(self, requests: Sequence[PredictionRequest]) -> list[int]:
        """The keys and values of each request's window but its last row, through the model in
        one pass into the slots' rows of the pool; the rows each caches."""
        enc = self._encode(requests)
        kv: list[tuple[torch.Tensor, torch.Tensor]] = []
        if enc.features.shape[1] > 1:  # windows are padded at the front: the last column is every last row
            self.model(enc.features[:, :-1], enc.actions[:, :-1], enc.slots, enc.times[:, :-1], kv=kv)
        rows = [int(enc.times[b, :-1].sum()) for b in range(len(requests))]
        for b, r in enumerate(requests):
            self._keys.write(r.slot, kv, b, rows[b])
        return rows

    def _grow(self, requests: Sequence[PredictionRequest], cached: Sequence[int], steps: list[Any]) -> None:
        """Each request's last row, attending to the ``cached`` rows of its window before it (its
        slot's keys and values in the pool): one step for the batch."""
        config = self.config
        feats, refs, slots = self._last_rows(requests)
        past_len = torch.tensor(cached)
        rows = self._keys.locate([r.slot for r in requests])
        past = self._keys.batch(rows, int(past_len.max()) + 1)
        fit = None
        if config.action_fit:  # the fit reads the whole window (cheap beside the transformer)
            enc = self._encode(requests)
            fit = action_fit(enc.features, enc.actions, enc.times)[:, -1]
        codes = action_features([r.actions[-1] for r in requests], config)
        mean_t, std_t, new = self.model.step(torch.from_numpy(feats), torch.from_numpy(codes), torch.from_numpy(slots), past_len, past, past_len, fit)
        self._keys.store(rows, past_len, new)
        mean, std = mean_t.double().numpy(), std_t.double().numpy()
        for b, r in enumerate(requests):
            steps[b] = (mean[b], std[b], refs[b])
            self._remember(r)

    def _last_rows(self, requests: Sequence[PredictionRequest]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The last row's object features ``(B, K, F)``, reference positions ``(B, K, 2)`` and
        object slots ``(B, K)`` of each request, read from its last ``LOOKBACK + 1`` rows (fewer
        padded at the front with unseen rows, which change nothing): one
        :func:`~fwm_gym.foundation.model.object_features` call for the batch."""
        width, k = LOOKBACK + 1, self.config.max_objects
        xy = np.full((len(requests), width, k, 2), np.nan)
        observed = np.zeros((len(requests), width), bool)
        sizes = np.zeros((len(requests), 2))
        slots = np.zeros((len(requests), k), bool)
        for b, r in enumerate(requests):
            t, n = len(r.history), r.history.shape[1]
            lead = max(0, t - width)
            xy[b, width - (t - lead) :, :n] = r.history[lead:]
            observed[b, width - (t - lead) :] = np.arange(lead, t) < r.observed
            sizes[b] = r.frame_size
            slots[b, :n] = True
        feats, ref, _ = object_features(xy, observed, sizes)
        last = feats[:, -1]
        last[~slots] = 0.0  # an empty slot reads nothing
        return np.ascontiguousarray(last), ref[:, -1], slots

    def _remember(self, r: PredictionRequest) -> None:
        t = len(r.history)
        start = window_start(t, self.config.context)
        lead = max(0, start - LOOKBACK)
        size = (int(r.frame_size[0]), int(r.frame_size[1]))
        self._cache[r.slot] = _SlotCache(t, start, lead, r.observed, size, r.history[lead:].copy(), list(r.actions[start:]))
