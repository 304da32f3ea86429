"""Supervised baselines on the centroid latent: the paper's "SAM & MLP" and "SAM & LSTM".

Both read the last ``m`` latents and actions and predict the next latent's displacement. Each
step's input is every object's position relative to its newest one in pixels (the motion), its
position in the frame (where it is: the pole's lean over the cart, the lander's height above
the ground; ``[-0.5, 0.5]`` across the frame) and the one-hot action; the output is the
displacement in pixels (:data:`FEATURES` = 2). Models saved before version 2 read and predict
motion as fractions of the frame size, without the position, and load as version 1: a model
that cannot see the lean cannot learn what gravity does to the pole. On held-out pymunk
cart-pole steps (an MLP, 60 real sequences of 40 steps, 60 epochs) the mean one-step x error
was 0.107 px for version 1, 0.013 px for version 2, 0.042 px for constant velocity. They are trained from a collected dataset
(:func:`train_baseline`), saved and loaded by path, and plug into ``FoundationWorldEnv`` through
the :class:`~fwm_gym.predict.base.Predictor` protocol.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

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
    "dataset_sequence_latents",
    "ModelFileError",
    "rollout_loss",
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


FEATURES = 2  # the input layout of _features (1: motion and action; 2: also the position in the frame)


def _width(n_obj: int, n_act: int, features: int) -> int:
    """Input features per step."""
    if features not in (1, 2):
        raise ValueError(f"Expected features 1 or 2, got {features!r}")
    return (2 if features == 1 else 4) * n_obj + n_act


class CentroidMLP(nn.Module):
    def __init__(self, m: int, n_obj: int, n_act: int, hidden: int = 128, features: int = FEATURES):
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(m * _width(n_obj, n_act, features), hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, 2 * n_obj)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # x: (B, m, F)
        return self.net(x.flatten(1))


class CentroidLSTM(nn.Module):
    def __init__(self, m: int, n_obj: int, n_act: int, hidden: int = 64, features: int = FEATURES):
        super().__init__()
        self.lstm = nn.LSTM(_width(n_obj, n_act, features), hidden, batch_first=True)
        self.head = nn.Linear(hidden, 2 * n_obj)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out, _ = self.lstm(x)
        return self.head(out[:, -1])


_KINDS = {"mlp": CentroidMLP, "lstm": CentroidLSTM}


def _features(xy: np.ndarray, actions, frame_size, n_actions: int, features: int = FEATURES) -> np.ndarray:
    """(T, n, 2) pixel centroids + T actions -> (T, F) features (see the module docstring)."""
    h, w = frame_size
    norm = xy / np.array([w, h])
    if features == 1:  # motion as fractions of the frame
        parts = [(norm - norm[-1:]).reshape(len(xy), -1)]
    else:  # motion in pixels (order 1), and where each object is (centred on the frame)
        parts = [(xy - xy[-1:]).reshape(len(xy), -1), (norm - 0.5).reshape(len(xy), -1)]
    return np.concatenate([*parts, _action_features(actions, n_actions)], axis=1).astype(np.float32)


def _features_torch(xy: torch.Tensor, onehot: torch.Tensor, frame_size) -> torch.Tensor:
    """:func:`_features`'s layout 2 in torch, batched: ``(B, m, n, 2)`` pixel centroids and
    ``(B, m, A)`` one-hot actions -> ``(B, m, F)``, so that a rollout's own predictions feed
    back into the next step's input with their gradients."""
    h, w = frame_size
    b, m = xy.shape[:2]
    motion = (xy - xy[:, -1:]).reshape(b, m, -1)
    where = (xy / xy.new_tensor([float(w), float(h)]) - 0.5).reshape(b, m, -1)
    return torch.cat([motion, where, onehot], dim=2)


def _target_scale(frame_size, features: int) -> np.ndarray:
    """Pixels per unit of the models' output: the frame size (version 1) or 1 (pixels)."""
    h, w = frame_size
    return np.array([w, h], float) if features == 1 else np.ones(2)


class LearnedPredictor(BasePredictor):
    """A trained MLP / LSTM as a predictor (uses the last ``m`` history steps); batched: one
    forward pass for all the requests of a call.

    Attributes:
        world: the world whose data trained it (``None`` for models saved before it was kept).
    """

    batched = True

    def __init__(
        self,
        kind: str,
        model: nn.Module,
        m: int,
        names: Sequence[str],
        frame_size: tuple[int, int],
        n_actions: int,
        world: str | None = None,
        features: int = FEATURES,
    ):
        super().__init__()
        if features not in (1, 2):
            raise ValueError(f"Expected features 1 or 2, got {features!r}")
        self.kind, self.model, self.m, self.features = kind, model.eval(), m, features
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
            feats.append(_features(hist[-self.m :], acts[-self.m :], self.frame_size, self.n_actions, self.features))
            lasts.append((idx, hist[-1]))
        deltas = self.model(torch.from_numpy(np.stack(feats))).numpy()  # one pass for every request
        scale = _target_scale(self.frame_size, self.features)
        out = []
        for r, (idx, last), delta in zip(requests, lasts, deltas):
            xy = r.history[-1].copy()
            xy[idx] = last + delta.reshape(-1, 2) * scale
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


def _sequences(data: Any) -> tuple[Any, bool]:
    """A dataset's sequences to read centroids from: its recorded latents (``True``) where it
    has them for every sequence, else its frames (``False``)."""
    recorded, frames = getattr(data, "latents", None), getattr(data, "frames", None)
    if recorded is not None and (frames is None or len(recorded) == len(frames)):
        return recorded, True
    return frames, False


def dataset_sequence_latents(data: Any, spec) -> tuple[list[np.ndarray | None], int]:
    """The ``(T, n, 2)`` centroids of each sequence of a dataset as the predictor sees them
    (:func:`fwm_gym.pipeline.perception.sequence_latents`: colour segmentation, coverage-weighted
    centroids), ``None`` where an object is never seen; and how many entries were filled.

    A missing object is filled by the one rule of :func:`fwm_gym.pipeline.perception.fill_missing`
    (before it is first seen it takes its first seen position, after that it keeps its last
    seen one). A dataset that recorded its ``latents`` (``fwm-gym collect``, same segmentation
    and rule) is not segmented again: the rule runs again on them, which counts only what the
    recording left missing (an older dataset's entries before an object was first seen)."""
    from fwm_gym.pipeline.perception import NeverSeenError, fill_missing, sequence_latents

    items, recorded = _sequences(data)
    out: list[np.ndarray | None] = []
    filled = 0
    for item in items:
        try:
            xy, n = fill_missing(item, spec.object_names) if recorded else sequence_latents(item, spec)
        except NeverSeenError:
            out.append(None)
            continue
        out.append(xy)
        filled += n
    return out, filled


def dataset_latents(dataset, spec) -> np.ndarray:
    """Centroids ``(N, T, n, 2)`` of every sequence of a dataset (:func:`dataset_sequence_latents`).
    A sequence with an object never seen is all NaN: it has no latent, and its readers leave
    it out."""
    latents, _ = dataset_sequence_latents(dataset, spec)
    items, _ = _sequences(dataset)
    return np.stack([np.full((len(item), len(spec.object_names), 2), np.nan) if xy is None else xy for xy, item in zip(latents, items)])


def train_baseline(
    kind: str,
    dataset,
    spec,
    m: int,
    epochs: int = 30,
    lr: float = 1e-3,
    seed: int = 0,
    log_dir: str | None = None,
    progress: bool = True,
    features: int = FEATURES,
    rollout: int = 0,
    rollout_epochs: int = 30,
) -> LearnedPredictor:
    """Train an ``"mlp"`` or ``"lstm"`` on all windows of ``m`` steps of ``dataset`` (``features``:
    the input layout, see the module docstring; 1 only to compare with old models).

    ``rollout`` > 0 adds an open-loop phase after the one-step epochs: ``rollout_epochs`` more
    epochs in which the model is rolled out ``rollout`` steps from each window on the recorded
    actions, its own predictions fed back, and the loss is the mean squared pixel error of every
    predicted centroid along the way. A model trained on one step and rolled out for many (a
    shield's look-ahead, an agent's imagined episode) compounds its errors; this trains on them.
    The phase starts a new Adam at a tenth of ``lr``: at ``lr`` itself the rollout loss of a
    converged one-step model first rose tenfold (pymunk cart pole, 10-step rollouts).
    """
    if features not in (1, 2):
        raise ValueError(f"Expected features 1 or 2, got {features!r}")
    if kind not in _KINDS:
        raise ValueError(f"Expected kind 'mlp' or 'lstm', got {kind!r}")
    if rollout < 0 or rollout_epochs < 1:
        raise ValueError(f"Expected rollout >= 0 and rollout_epochs >= 1, got {rollout}, {rollout_epochs}")
    if rollout and features != 2:
        raise ValueError("The open-loop phase (rollout > 0) needs the pixel features (features=2)")
    torch.manual_seed(seed)
    xy = dataset_latents(dataset, spec)
    if not np.issubdtype(dataset.actions.dtype, np.integer):
        raise ValueError(f"Expected discrete (integer) actions in the dataset, got {dataset.actions.dtype}")
    n_actions = int(dataset.actions.max()) + 1
    xs, ys = [], []
    scale = _target_scale(spec.frame_size, features)
    for seq_xy, seq_a in zip(xy, dataset.actions):
        if not np.isfinite(seq_xy).all():
            continue
        for t in range(m, len(seq_xy)):
            xs.append(_features(seq_xy[t - m : t], seq_a[t - m : t], spec.frame_size, n_actions, features))
            ys.append(((seq_xy[t] - seq_xy[t - 1]) / scale).reshape(-1))
    if not xs:
        raise ValueError("The dataset gave no training windows")
    x = torch.from_numpy(np.stack(xs))
    y = torch.from_numpy(np.stack(ys).astype(np.float32))
    model = _KINDS[kind](m, len(spec.object_names), n_actions, features=features)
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
    if rollout:
        opt = torch.optim.Adam(model.parameters(), lr=lr / 10)
        _open_loop_phase(model, opt, xy, dataset.actions, spec.frame_size, m, n_actions, rollout, rollout_epochs, writer, kind, progress)
    if writer:
        writer.close()
    return LearnedPredictor(
        kind, model.eval(), m, spec.object_names, spec.frame_size, n_actions, world=dataset.config.get("world"), features=features
    )


def rollout_loss(model: nn.Module, track: torch.Tensor, onehot: torch.Tensor, m: int, frame_size) -> torch.Tensor:
    """Mean squared pixel error of a centroid model rolled out on recorded windows: ``track``
    ``(B, m + H, n, 2)`` centroids, ``onehot`` ``(B, m + H - 1, A)`` the actions (step ``t``'s
    moves ``t`` to ``t + 1``); the model starts from the first ``m`` steps and its predictions
    are fed back, with their gradients, for ``H`` steps."""
    b, steps, n_obj = track.shape[:3]
    hist, loss = track[:, :m], track.new_zeros(())
    for h in range(steps - m):
        nxt = hist[:, -1] + model(_features_torch(hist, onehot[:, h : h + m], frame_size)).view(b, n_obj, 2)
        loss = loss + ((nxt - track[:, m + h]) ** 2).mean()
        hist = torch.cat([hist[:, 1:], nxt[:, None]], dim=1)
    return loss / (steps - m)


def _open_loop_phase(
    model: nn.Module,
    opt: torch.optim.Optimizer,
    xy: np.ndarray,
    actions: np.ndarray,
    frame_size,
    m: int,
    n_actions: int,
    horizon: int,
    epochs: int,
    writer,
    kind: str,
    progress: bool,
) -> None:
    """:func:`train_baseline`'s open-loop phase: every window of ``m + horizon`` steps of the
    sequences whose centroids are all seen, the model rolled out ``horizon`` steps from its
    first ``m`` on the recorded actions (step ``t``'s action moves ``t`` to ``t + 1``)."""
    from tqdm.auto import trange

    hist_windows, action_windows = [], []
    for seq_xy, seq_a in zip(xy, actions):
        if not np.isfinite(seq_xy).all():
            continue
        for t in range(m, len(seq_xy) - horizon + 1):
            hist_windows.append(seq_xy[t - m : t + horizon])
            action_windows.append(seq_a[t - m : t + horizon - 1])
    if not hist_windows:
        raise ValueError(f"No sequence is longer than m + rollout = {m + horizon} steps: shorten the rollout")
    track = torch.from_numpy(np.stack(hist_windows).astype(np.float32))  # (N, m + H, n, 2)
    onehot = torch.nn.functional.one_hot(torch.from_numpy(np.stack(action_windows).astype(np.int64)), n_actions).float()
    model.train()
    for epoch in trange(epochs, desc=f"train {kind}, {horizon}-step rollouts", disable=not progress):
        perm = torch.randperm(len(track))
        total = 0.0
        for i in range(0, len(track), 256):
            b = perm[i : i + 256]
            loss = rollout_loss(model, track[b], onehot[b], m, frame_size)
            opt.zero_grad()
            loss.backward()
            nn.utils.clip_grad_norm_(model.parameters(), 1.0)
            opt.step()
            total += loss.item() * len(b)
        if writer:
            writer.add_scalar(f"{kind}/rollout_mse_px", total / len(track), epoch)


def save_baseline(predictor: LearnedPredictor, path: str | Path) -> None:
    config = {
        "kind": predictor.kind,
        "m": predictor.m,
        "names": list(predictor.names),
        "frame_size": list(predictor.frame_size),
        "n_actions": predictor.n_actions,
        "world": predictor.world,
        "features": predictor.features,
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
    features = int(c.get("features", 1))  # saved before the position features: version 1
    model = _KINDS[c["kind"]](c["m"], len(c["names"]), c["n_actions"], features=features)
    model.load_state_dict(blob["state_dict"])
    return LearnedPredictor(c["kind"], model, c["m"], c["names"], tuple(c["frame_size"]), c["n_actions"], world=c.get("world"), features=features)
