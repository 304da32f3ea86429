"""Supervised baselines on the centroid latent: the paper's "SAM & MLP" and "SAM & LSTM".

Both read the last ``m`` latents and actions and predict the next latent's displacement
(coordinates divided by the frame size). They are trained from a collected dataset
(:func:`train_baseline`), saved and loaded by path, and plug into ``FoundationWorldEnv`` through
the :class:`~fwm_gym.predict.base.Predictor` protocol.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from torch import nn

from fwm_gym.predict.base import BasePredictor, Prediction, PredictionRequest

__all__ = [
    "CentroidMLP",
    "CentroidLSTM",
    "LearnedPredictor",
    "train_baseline",
    "save_baseline",
    "tensorboard_writer",
    "load_baseline",
    "dataset_latents",
    "sequence_latents",
    "ModelFileError",
]


class ModelFileError(FileNotFoundError, ValueError):
    """A trained model's file is missing: a ``FileNotFoundError`` and a ``ValueError`` (so that
    the command line reports it in one line, exit code 2)."""


def _action_features(actions, n_actions: int) -> np.ndarray:
    """One-hot discrete actions (every world here has a discrete action space)."""
    a = np.asarray([0 if x is None else x for x in actions]).astype(int)
    out = np.zeros((len(a), n_actions), np.float32)
    out[np.arange(len(a)), a] = 1.0
    return out


class CentroidMLP(nn.Module):
    def __init__(self, m: int, n_obj: int, n_act: int, hidden: int = 128):
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(m * (2 * n_obj + n_act), hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, 2 * n_obj)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # x: (B, m, F)
        return self.net(x.flatten(1))


class CentroidLSTM(nn.Module):
    def __init__(self, m: int, n_obj: int, n_act: int, hidden: int = 64):
        super().__init__()
        self.lstm = nn.LSTM(2 * n_obj + n_act, hidden, batch_first=True)
        self.head = nn.Linear(hidden, 2 * n_obj)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out, _ = self.lstm(x)
        return self.head(out[:, -1])


_KINDS = {"mlp": CentroidMLP, "lstm": CentroidLSTM}


def _features(xy: np.ndarray, actions, frame_size, n_actions: int) -> np.ndarray:
    """(T, n, 2) pixel centroids + T actions -> (T, F) features: position and velocity free."""
    h, w = frame_size
    norm = xy / np.array([w, h])
    rel = norm - norm[-1:]  # positions relative to the newest: the model learns motion, not place
    return np.concatenate([rel.reshape(len(xy), -1), _action_features(actions, n_actions)], axis=1).astype(np.float32)


class LearnedPredictor(BasePredictor):
    """A trained MLP / LSTM as a predictor (uses the last ``m`` history steps); batched: one
    forward pass for all the requests of a call.

    Attributes:
        world: the world whose data trained it (``None`` for models saved before it was kept).
    """

    batched = True

    def __init__(
        self, kind: str, model: nn.Module, m: int, names: Sequence[str], frame_size: tuple[int, int], n_actions: int, world: str | None = None
    ):
        super().__init__()
        self.kind, self.model, self.m = kind, model.eval(), m
        self.names, self.frame_size, self.n_actions = tuple(names), (int(frame_size[0]), int(frame_size[1])), n_actions
        self.world = world

    @torch.inference_mode()
    def predict(self, requests: Sequence[PredictionRequest]) -> list[Prediction]:
        if not requests:
            return []
        feats, lasts = [], []
        for r in requests:
            idx = [r.names.index(n) for n in self.names]
            hist, acts = r.history[:, idx], list(r.actions)
            if len(hist) < self.m:  # pad by repeating the oldest step (no motion seen before it)
                pad = self.m - len(hist)
                hist = np.concatenate([np.repeat(hist[:1], pad, 0), hist])
                acts = [acts[0]] * pad + acts
            feats.append(_features(hist[-self.m :], acts[-self.m :], self.frame_size, self.n_actions))
            lasts.append((idx, hist[-1]))
        deltas = self.model(torch.from_numpy(np.stack(feats))).numpy()  # one pass for every request
        h, w = self.frame_size
        out = []
        for r, (idx, last), delta in zip(requests, lasts, deltas):
            xy = r.history[-1].copy()
            xy[idx] = last + delta.reshape(-1, 2) * np.array([w, h])
            out.append(Prediction(xy, None, {"tokens_generated": 0}))
        return out


def tensorboard_writer(log_dir: str | None):
    """A TensorBoard ``SummaryWriter`` for ``log_dir`` (``None``: no logging)."""
    if not log_dir:
        return None
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError as exc:
        raise ImportError('TensorBoard logging needs tensorboard: pip install "fwm-gym[eval]"') from exc
    return SummaryWriter(log_dir)


def dataset_latents(dataset, spec) -> np.ndarray:
    """Centroids ``(N, T, n, 2)`` of every frame of a dataset (colour segmentation; a missing
    object keeps its previous position): the ones recorded by ``collect`` where the dataset has
    them, else segmented here."""
    latents = getattr(dataset, "latents", None)
    if latents is not None and len(latents) == len(dataset):
        return np.asarray(latents, float)
    return np.stack([sequence_latents(seq, spec) for seq in dataset.frames])


def sequence_latents(frames, spec) -> np.ndarray:
    """``(T, n, 2)`` colour-segmentation centroids of one sequence's frames, coverage-weighted
    as the envs' latents (:meth:`fwm_gym.perception.Perception.points`); a missing object keeps
    its previous position (NaN before it is first seen)."""
    from fwm_gym.perception import Perception
    from fwm_gym.segment import ColorSegmenter

    eye = Perception(spec, ColorSegmenter.from_spec(spec))
    names = spec.object_names
    out = np.zeros((len(frames), len(names), 2))
    last = None
    for t, seg in enumerate(eye.segment(list(frames))):
        for j, p in enumerate(eye.points(seg)):
            out[t, j] = p if p is not None else (last[j] if last is not None else (np.nan, np.nan))
        last = out[t]
    return out


def train_baseline(
    kind: str, dataset, spec, m: int, epochs: int = 30, lr: float = 1e-3, seed: int = 0, log_dir: str | None = None, progress: bool = True
) -> LearnedPredictor:
    """Train an ``"mlp"`` or ``"lstm"`` on all windows of ``m`` steps of ``dataset``."""
    if kind not in _KINDS:
        raise ValueError(f"Expected kind 'mlp' or 'lstm', got {kind!r}")
    torch.manual_seed(seed)
    xy = dataset_latents(dataset, spec)
    if not np.issubdtype(dataset.actions.dtype, np.integer):
        raise ValueError(f"Expected discrete (integer) actions in the dataset, got {dataset.actions.dtype}")
    n_actions = int(dataset.actions.max()) + 1
    xs, ys = [], []
    h, w = spec.frame_size
    for seq_xy, seq_a in zip(xy, dataset.actions):
        if not np.isfinite(seq_xy).all():
            continue
        for t in range(m, len(seq_xy)):
            xs.append(_features(seq_xy[t - m : t], seq_a[t - m : t], spec.frame_size, n_actions))
            ys.append(((seq_xy[t] - seq_xy[t - 1]) / np.array([w, h])).reshape(-1))
    if not xs:
        raise ValueError("The dataset gave no training windows")
    x = torch.from_numpy(np.stack(xs))
    y = torch.from_numpy(np.stack(ys).astype(np.float32))
    model = _KINDS[kind](m, len(spec.object_names), n_actions)
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    writer = tensorboard_writer(log_dir)
    from tqdm.auto import trange

    for epoch in trange(epochs, desc=f"train {kind}", disable=not progress):
        perm = torch.randperm(len(x))
        total = 0.0
        for i in range(0, len(x), 256):
            b = perm[i : i + 256]
            loss = ((model(x[b]) - y[b]) ** 2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += loss.item() * len(b)
        if writer:
            writer.add_scalar(f"{kind}/mse", total / len(x), epoch)
    if writer:
        writer.close()
    return LearnedPredictor(kind, model, m, spec.object_names, spec.frame_size, n_actions, world=dataset.config.get("world"))


def save_baseline(predictor: LearnedPredictor, path: str | Path) -> None:
    config = {
        "kind": predictor.kind,
        "m": predictor.m,
        "names": list(predictor.names),
        "frame_size": list(predictor.frame_size),
        "n_actions": predictor.n_actions,
        "world": predictor.world,
    }
    torch.save({"config": config, "state_dict": predictor.model.state_dict()}, path)


def load_baseline(path: str | Path, world: str | None = None, m: int | None = None, kind: str | None = None) -> LearnedPredictor:
    """A baseline saved by :func:`save_baseline`, checked against what the caller needs.

    Raises:
        ModelFileError: no file at ``path`` (saying how to train one, for ``kind`` and ``m``).
        ValueError: a model of another world, history length ``m`` or kind.
    """
    path = Path(path)
    if not path.is_file():
        how = f"fwm-gym train --kind {kind or 'mlp'} --data DATA --m {m if m is not None else 'M'} --out {path}"
        raise ModelFileError(f"No trained baseline at {path}; train one with: {how}")
    blob = torch.load(path, weights_only=True)
    c = blob["config"]
    for what, want, got in (("world", world, c.get("world")), ("m", m, c["m"]), ("kind", kind, c["kind"])):
        if want is not None and got is not None and want != got:
            hint = f"collect {want!r} data and train on it" if what == "world" else f"train one with --{what} {want}"
            raise ValueError(f"{path} is a {c['kind']} baseline trained for {what}={got!r}, asked for {what}={want!r}; {hint}")
    model = _KINDS[c["kind"]](c["m"], len(c["names"]), c["n_actions"])
    model.load_state_dict(blob["state_dict"])
    return LearnedPredictor(c["kind"], model, c["m"], c["names"], tuple(c["frame_size"]), c["n_actions"], world=c.get("world"))
