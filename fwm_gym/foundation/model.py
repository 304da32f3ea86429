"""The pretrained dynamics model: a small causal transformer over objects and time.

Each token is one object at one time step. Its features (:func:`encode`) are where the object
is in the frame, how it moved since the step before (in pixels), whether it was seen, whether
its row is a segmented real frame or an imagined one, and the frame's size; the action of that
step is embedded and added to every object's token of the step. A block attends over time
(causal, within each object: its own past) and then over the objects of the same step (who
is near whom, the cart under the pole), then applies an MLP. The head gives, for every token,
a Gaussian over the object's next displacement: the mean is the object's last motion plus a
learned correction (so an untrained head is constant velocity), the standard deviation is
learned; with ``ModelConfig(action_head=True)`` the head also gives each object a gain per
action feature, and the action taken moves the mean by the gains times its encoding; with
``action_fit=True`` every token also reads an in-context least-squares fit of its object's
change of motion on the actions (:mod:`fwm_gym.foundation.action_fit`), and the head adds the
fit's prediction, gated. Nothing tells the model which world it is in: the dynamics and each
action's effect must be read from the history in its context.

Example:
    >>> import numpy as np
    >>> model = DynamicsTransformer(ModelConfig(d_model=32, heads=2, layers=1))
    >>> xy = np.tile(np.array([[10.0, 20.0]]), (5, 1, 1)) + np.arange(5)[:, None, None]  # (T, 1, 2)
    >>> batch = encode([xy], [[0, 1, 0, 1, 0]], [(64, 64)], [5], model.config)
    >>> mean, std = model(batch.features, batch.actions, batch.slots, batch.times)
    >>> tuple(mean.shape), bool((std > 0).all())
    ((1, 5, 4, 2), True)
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from fwm_gym.foundation.action_fit import action_fit
from fwm_gym.foundation.config import ModelConfig

__all__ = ["ModelConfig", "Encoded", "DynamicsTransformer", "action_features", "encode", "OBJECT_FEATURES", "MOTION_SCALE", "EVIDENCE_Z_CAP"]

OBJECT_FEATURES = 9  # present, observed, has motion, x, y, dx, dy, width, height
MOTION_SCALE = 4.0  # pixels per unit of the motion features (typical motions are 0.1-6 px a step)
EVIDENCE_Z_CAP = 4.0
"""Where a model's NLL of real steps is evidence for it (the experts' choice from a real episode,
:func:`~fwm_gym.foundation.adapt.likeliest_expert`), a step's error counts as at most this many
of the model's standard deviations. 0.4-1.0% of the real segmented steps of the shipped worlds
are off by more than 6 (an object lost and found again, a lander at the frame's edge), and
unclipped those few decide: on 20 collected sequences of each lander the likeliest expert was
the point robot's. Clipped at 4, the cart poles, the landers and the robot each went to their
own kind of expert (the pymunk lander to the thruster without its heading point;
``docs/lab/pretrained.md``, stop 47)."""
_SIZE_SCALE = 256.0  # pixels per unit of the frame-size features


@dataclass
class Encoded:
    """A batch of histories as the model reads them (``B`` rows, ``T`` steps, ``K`` object slots).

    Attributes:
        features: ``(B, T, K, OBJECT_FEATURES)`` float32.
        actions: ``(B, T, A)`` float32 action encodings.
        slots: ``(B, K)`` bool, which slots hold an object.
        times: ``(B, T)`` bool, which steps hold history (histories shorter than ``T`` are
            padded at the front).
        ref: ``(B, T, K, 2)`` float64, each object's last seen position (what a predicted
            displacement is added to; NaN before the object is first seen).
        motion: ``(B, T, K, 2)`` float32, the last motion in pixels (0 where unknown).
    """

    features: torch.Tensor
    actions: torch.Tensor
    slots: torch.Tensor
    times: torch.Tensor
    ref: np.ndarray
    motion: np.ndarray


def action_features(actions: Sequence[Any], config: ModelConfig) -> np.ndarray:
    """``(T, A)`` encodings of ``T`` actions: an integer is a discrete index (one-hot), an array
    a continuous action (values clipped to ``[-1, 1]``), ``None`` no action at all.

    Raises:
        ValueError: an index outside ``0 .. max_actions - 1``, or more continuous dimensions
            than ``max_action_dims``.
    """
    out = np.zeros((len(actions), config.action_features), np.float32)
    for t, a in enumerate(actions):
        if a is None:
            continue
        arr = np.asarray(a)
        if arr.ndim == 0 and np.issubdtype(arr.dtype, np.integer):
            i = int(arr)
            if not 0 <= i < config.max_actions:
                raise ValueError(f"The pretrained model encodes discrete actions 0..{config.max_actions - 1}, got {i}")
            out[t, i] = 1.0
            out[t, -1] = 1.0
            continue
        flat = arr.astype(float).reshape(-1)
        if len(flat) > config.max_action_dims:
            raise ValueError(f"The pretrained model encodes continuous actions of at most {config.max_action_dims} dimensions, got {len(flat)}")
        if not np.isfinite(flat).all():
            raise ValueError(f"Expected finite action values, got {a!r}")
        out[t, config.max_actions : config.max_actions + len(flat)] = np.clip(flat, -1.0, 1.0)
    return out


def _fill_forward(xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(..., T, K, 2)`` with NaN rows -> (last seen position at each step, seen in this step)."""
    seen = np.isfinite(xy).all(-1)
    ref = np.array(xy, float)
    for t in range(1, ref.shape[-3]):
        ref[..., t, :, :] = np.where(seen[..., t, :, None], ref[..., t, :, :], ref[..., t - 1, :, :])
    return ref, seen


def object_features(xy: np.ndarray, observed: np.ndarray, frame_size: tuple[int, int] | np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Histories' ``(..., T, K, F)`` features, their ``(..., T, K, 2)`` reference positions and motions.

    ``xy`` is ``(..., T, K, 2)`` pixels (NaN: not seen), ``observed`` ``(..., T)`` bool (a real
    frame), ``frame_size`` ``(H, W)`` or an ``(..., 2)`` array of them.
    """
    size = np.asarray(frame_size, float)
    wh = size[..., ::-1][..., None, None, :]  # (..., 1, 1, 2) as (W, H)
    ref, seen = _fill_forward(xy)
    motion = np.zeros_like(ref)
    motion[..., 1:, :, :] = ref[..., 1:, :, :] - ref[..., :-1, :, :]
    has_motion = np.zeros(seen.shape, bool)
    has_motion[..., 1:, :] = seen[..., 1:, :] & np.isfinite(ref[..., :-1, :, :]).all(-1)
    motion[~has_motion] = 0.0
    feats = np.zeros((*seen.shape, OBJECT_FEATURES), np.float32)
    known = np.isfinite(ref).all(-1)
    feats[..., 0] = seen
    feats[..., 1] = np.asarray(observed, bool)[..., None]
    feats[..., 2] = has_motion
    feats[..., 3:5] = np.where(known[..., None], ref / wh - 0.5, 0.0)
    feats[..., 5:7] = np.clip(motion / MOTION_SCALE, -10.0, 10.0)
    feats[..., 7:9] = np.broadcast_to(wh / _SIZE_SCALE, ref.shape)
    return feats, ref, motion


LOOKBACK = 8
"""Rows before a window that its features read (the motion into its first row; where a lost
object was last seen)."""


def window_start(length: int, context: int) -> int:
    """The first row of the window the model reads of a history of ``length`` rows: the whole
    history up to ``context`` rows, then windows of ``context / 2`` to ``context`` rows whose
    start moves on by ``context / 2`` at a time. The start depends on the length alone, so that
    a slot's window grows one row a step (what :class:`StepCache` extends) between moves.

    Example:
        >>> [window_start(n, 32) for n in (1, 32, 33, 48, 49, 65)]
        [0, 0, 16, 16, 32, 48]
    """
    if length <= context:
        return 0
    half = max(1, context // 2)
    return ((length - context - 1) // half + 1) * half


def encode(
    histories: Sequence[np.ndarray],
    actions: Sequence[Sequence[Any]],
    frame_sizes: Sequence[tuple[int, int]],
    observed: Sequence[int],
    config: ModelConfig,
) -> Encoded:
    """A batch of histories (each ``(T_i, n_i, 2)`` pixels, ``n_i <= max_objects``) with their
    actions (``T_i`` each; ``actions[t]`` moves step ``t`` to ``t + 1``), frame sizes ``(H, W)``
    and counts of leading real (segmented) rows, cut to their window (:func:`window_start`) and
    padded at the front to one length.

    Raises:
        ValueError: more objects than ``max_objects``, or an action it cannot encode.
    """
    rows = []
    for hist, acts, size, obs in zip(histories, actions, frame_sizes, observed):
        hist = np.asarray(hist, float)
        if hist.shape[1] > config.max_objects:
            raise ValueError(f"The pretrained model was trained for at most {config.max_objects} objects, got {hist.shape[1]}")
        start = window_start(len(hist), config.context)
        lead = max(0, start - LOOKBACK)  # rows before the window: the first window row's motion, a lost object's last position
        flags = np.arange(lead, len(hist)) < obs
        feats, ref, motion = object_features(hist[lead:], flags, size)
        keep = slice(start - lead, None)
        rows.append((feats[keep], action_features(list(acts)[start:], config), ref[keep], motion[keep], hist.shape[1]))
    T = max(len(r[0]) for r in rows)
    B, K = len(rows), config.max_objects
    features = np.zeros((B, T, K, OBJECT_FEATURES), np.float32)
    codes = np.zeros((B, T, config.action_features), np.float32)
    ref = np.full((B, T, K, 2), np.nan)
    motion = np.zeros((B, T, K, 2), np.float32)
    slots = np.zeros((B, K), bool)
    times = np.zeros((B, T), bool)
    for b, (f, a, r, mo, n) in enumerate(rows):
        t = len(f)
        features[b, T - t :, :n] = f
        codes[b, T - t :] = a
        ref[b, T - t :, :n] = r
        motion[b, T - t :, :n] = mo
        slots[b, :n] = True
        times[b, T - t :] = True
    return Encoded(torch.from_numpy(features), torch.from_numpy(codes), torch.from_numpy(slots), torch.from_numpy(times), ref, motion)


class _Attention(nn.Module):
    def __init__(self, d: int, heads: int):
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(d, 3 * d)
        self.out = nn.Linear(d, d)

    def project(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(N, L, D)`` -> queries, keys, values ``(N, heads, L, D / heads)``."""
        n, length, d = x.shape
        q, k, v = self.qkv(x).view(n, length, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
        return q, k, v

    def attend(self, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        n, _, length, dh = q.shape
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        return self.out(y.transpose(1, 2).reshape(n, length, self.heads * dh))

    def forward(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:  # x (N, L, D), mask (N, 1, L, L) bool
        return self.attend(*self.project(x), mask)


class _Block(nn.Module):
    def __init__(self, d: int, heads: int):
        super().__init__()
        self.ln_time, self.time = nn.LayerNorm(d), _Attention(d, heads)
        self.ln_obj, self.obj = nn.LayerNorm(d), _Attention(d, heads)
        self.ln_mlp = nn.LayerNorm(d)
        self.mlp = nn.Sequential(nn.Linear(d, 4 * d), nn.GELU(), nn.Linear(4 * d, d))

    def forward(self, x: torch.Tensor, time_mask: torch.Tensor, obj_mask: torch.Tensor, kv: list | None = None) -> torch.Tensor:
        b, t, k, d = x.shape
        q, key, value = self.time.project(self.ln_time(x).transpose(1, 2).reshape(b * k, t, d))
        if kv is not None:  # the time attention's keys and values, for a StepCache
            kv.append((key.view(b, k, *key.shape[1:]), value.view(b, k, *value.shape[1:])))
        x = x + self.time.attend(q, key, value, time_mask).view(b, k, t, d).transpose(1, 2)
        h = self.ln_obj(x).reshape(b * t, k, d)
        x = x + self.obj(h, obj_mask).view(b, t, k, d)
        return x + self.mlp(self.ln_mlp(x))

    def step(
        self, x: torch.Tensor, past_k: torch.Tensor, past_v: torch.Tensor, past_len: torch.Tensor, obj_mask: torch.Tensor
    ) -> tuple[torch.Tensor, ...]:
        """One new row ``x`` ``(B, K, D)`` attending to its object's past: the cached keys and
        values ``(B, K, heads, L, dh)`` of each window's first ``past_len`` positions
        (``past_len < L``). The row's own key and value are written at ``past_len`` (in place)."""
        b, k, d = x.shape
        q, key, value = self.time.project(self.ln_time(x).reshape(b * k, 1, d))
        key, value = key.view(b, k, *key.shape[1:]), value.view(b, k, *value.shape[1:])
        rows = torch.arange(b, device=x.device)
        past_k[rows, :, :, past_len] = key[:, :, :, 0]
        past_v[rows, :, :, past_len] = value[:, :, :, 0]
        length = past_k.shape[3]
        mask = torch.arange(length, device=x.device)[None] <= past_len[:, None]  # (B, L)
        mask = mask[:, None, None, None, :].expand(b, k, 1, 1, length).reshape(b * k, 1, 1, length)
        x = x + self.time.attend(q, past_k.flatten(0, 1), past_v.flatten(0, 1), mask).view(b, k, d)
        x = x + self.obj(self.ln_obj(x), obj_mask)
        x = x + self.mlp(self.ln_mlp(x))
        return x, key, value


class DynamicsTransformer(nn.Module):
    """See the module docstring; :meth:`forward` maps an :class:`Encoded` batch's tensors to the
    mean and standard deviation of every token's next displacement, px."""

    def __init__(self, config: ModelConfig | None = None):
        super().__init__()
        self.config = config = config or ModelConfig()
        if config.d_model % config.heads:
            raise ValueError(f"Expected heads to divide d_model, got {config.heads} and {config.d_model}")
        d = config.d_model
        self.obj_in = nn.Linear(OBJECT_FEATURES, d)
        self.act_in = nn.Linear(config.action_features, d)
        if config.action_fit:
            self.fit_in = nn.Linear(3, d)
            self.fit_gate = nn.Linear(d, 2)
            for layer in (self.fit_in, self.fit_gate):  # zero: a model it is added to starts as the one without
                nn.init.zeros_(layer.weight)
                nn.init.zeros_(layer.bias)
        self.time_pos = nn.Embedding(config.context, d)
        self.slot_pos = nn.Embedding(config.max_objects, d)
        self.blocks = nn.ModuleList(_Block(d, config.heads) for _ in range(config.layers))
        self.norm = nn.LayerNorm(d)
        self.head = nn.Linear(d, 4 + (2 * config.action_features if config.action_head else 0))
        nn.init.zeros_(self.head.weight)
        nn.init.zeros_(self.head.bias)

    def forward(
        self, features: torch.Tensor, actions: torch.Tensor, slots: torch.Tensor, times: torch.Tensor, kv: list | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and standard deviation ``(B, T, K, 2)`` of every token's next displacement;
        ``kv`` (a list) receives each block's time-attention keys and values ``(B, K, heads, T, dh)``."""
        b, t, k, _ = features.shape
        first = (~times).sum(1, keepdim=True)  # front padding: positions count from the first real step
        pos = (torch.arange(t, device=times.device)[None] - first).clamp(min=0)
        x = self.obj_in(features) + self.act_in(actions)[:, :, None] + self.time_pos(pos)[:, :, None] + self.slot_pos.weight[None, None, :k]
        fit = action_fit(features, actions, times) if self.config.action_fit else None
        if fit is not None:
            x = x + self.fit_in(fit)
        causal = torch.ones(t, t, dtype=torch.bool, device=features.device).tril()
        # Time attention: the own past of each object, real steps only (each step sees itself,
        # so that a padded step has a key); object attention: the slots that hold an object.
        time_mask = (causal[None] & times[:, None, :]) | torch.eye(t, dtype=torch.bool, device=features.device)[None]
        time_mask = time_mask[:, None].expand(b, k, t, t).reshape(b * k, 1, t, t)
        obj_mask = slots[:, None, None, :].expand(b, t, 1, k).reshape(b * t, 1, 1, k)
        for block in self.blocks:
            x = block(x, time_mask, obj_mask, kv)
        return self._head(x, features, actions[:, :, None], fit)

    def _head(
        self, x: torch.Tensor, features: torch.Tensor, actions: torch.Tensor, fit: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``actions``: the step's action encoding, broadcastable to ``x``'s object tokens;
        ``fit``: :func:`action_fit` of the tokens (where the model reads it)."""
        x = self.norm(x)
        out = self.head(x)
        motion = features[..., 5:7] * MOTION_SCALE
        mean = motion + out[..., :2]
        if self.config.action_head:
            gains = out[..., 4:].unflatten(-1, (2, self.config.action_features))
            mean = mean + (gains * actions[..., None, :]).sum(-1)
        if fit is not None:  # the in-context fit's predicted change of motion, gated per coordinate
            mean = mean + self.fit_gate(x) * fit[..., :2] * MOTION_SCALE
        std = F.softplus(out[..., 2:4] + math.log(math.e - 1)) * 0.5 + self.config.min_std
        return mean, std

    def step(
        self,
        features: torch.Tensor,
        actions: torch.Tensor,
        slots: torch.Tensor,
        pos: torch.Tensor,
        past: list,
        past_len: torch.Tensor,
        fit: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, list]:
        """The next row of each of ``B`` windows whose earlier rows' keys and values are cached.

        Args:
            features: ``(B, K, F)`` the new row's object features; ``actions`` ``(B, A)``.
            slots: ``(B, K)`` which slots hold an object.
            pos: ``(B,)`` the new row's position in its window.
            past: per block, the cached ``(keys, values)``, each ``(B, K, heads, L, dh)`` with
                ``L > past_len`` (a row's ``past_len`` first are its own; the new row's are
                written at ``past_len``, in place: :class:`~fwm_gym.predict.key_pool.KeyPool`).
            past_len: ``(B,)`` cached rows of each window.
            fit: ``(B, K, 3)`` :func:`action_fit` of the new row over its whole window (needed
                where the model reads it, ``config.action_fit``).

        Returns:
            The mean and standard deviation ``(B, K, 2)`` of the next displacement, and per
            block the new row's ``(keys, values)`` ``(B, K, heads, 1, dh)``.
        """
        k = features.shape[1]
        x = self.obj_in(features) + self.act_in(actions)[:, None] + self.time_pos(pos)[:, None] + self.slot_pos.weight[None, :k]
        if self.config.action_fit:
            if fit is None:
                raise ValueError("This model reads the in-context action fit: pass fit")
            x = x + self.fit_in(fit)
        obj_mask = slots[:, None, None, :]
        new = []
        for block, (pk, pv) in zip(self.blocks, past):
            assert isinstance(block, _Block)
            x, key, value = block.step(x, pk, pv, past_len, obj_mask)
            new.append((key, value))
        mean, std = self._head(x, features, actions[:, None], fit)
        return mean, std, new
