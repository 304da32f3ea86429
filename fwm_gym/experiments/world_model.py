"""The paper's standard world model: VAE + MDN-LSTM (Ha & Schmidhuber), with a CNN safety evaluator.

Frames are resized to 64x64; the VAE encodes them into a 32-D latent, an LSTM with a mixture
density head predicts the next latent from the latent and the action, the decoder draws the
imagined frame, and a CNN trained on *real* frames judges its safety (the paper's point: the CNN
meets decoded frames, a shifted distribution). This baseline predicts frames, not centroids, so
it does not go through ``FoundationWorldEnv`` and is no :class:`~fwm_gym.predict.Predictor`:
:class:`FrameWorldModel` steps on its own, and the evaluation segments its decoded frames to
score centroids.
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np
import torch
from torch.nn import functional as F

from fwm_gym.experiments.world_model_nets import MDNLSTM, SIZE, VAE, SafetyCNN, _to64

if TYPE_CHECKING:
    from fwm_gym.experiments.data import Dataset

__all__ = [
    "MDNLSTM",
    "VAE",
    "FrameWorldModel",
    "SafetyCNN",
    "VAEReconstructionError",
    "load_world_model",
    "object_pixels",
    "reconstruction_check",
    "save_world_model",
    "train_world_model",
]

log = logging.getLogger(__name__)


class FrameWorldModel:
    """Imagines frames for a batch of sequences: ``reset(frames, actions, seeds)`` then
    ``step(actions) -> (frames, p_safe)``, one row per sequence, all rows in one pass.

    Each row has its own random stream (seeded by its ``reset`` seed), so a sequence imagines
    the same frames whatever batch it runs in.

    Attributes:
        report: what training measured (:func:`train_world_model`; empty for a loaded model
            saved before it was kept).
    """

    batched = True

    def __init__(
        self,
        vae: VAE,
        rnn: MDNLSTM,
        cnn: SafetyCNN,
        frame_size: tuple[int, int],
        temperature: float = 1.0,
        world: str | None = None,
        report: dict[str, Any] | None = None,
    ):
        self.vae, self.rnn, self.cnn = vae.eval(), rnn.eval(), cnn.eval()
        self.frame_size = (int(frame_size[0]), int(frame_size[1]))
        self.temperature = temperature
        self.world = world
        self.report = dict(report or {})
        self.generators: list[torch.Generator] = []

    def _native(self, x: torch.Tensor) -> list[np.ndarray]:
        imgs = (x.permute(0, 2, 3, 1).numpy() * 255).round().clip(0, 255).astype(np.uint8)
        h, w = self.frame_size
        return [cv2.resize(img, (w, h), interpolation=cv2.INTER_LINEAR) for img in imgs]

    @torch.inference_mode()
    def reset(self, frames: Sequence[Sequence[np.ndarray]], actions: Sequence[Sequence[Any]], seeds: Sequence[int]) -> None:
        """Start one row per sequence from its real ``frames`` (the same number in every row)
        and the actions between them."""
        if not len(frames) or len({len(f) for f in frames}) != 1 or len(actions) != len(frames) or len(seeds) != len(frames):
            raise ValueError(f"Expected one seed and one action list per row and frames of one length, got {len(frames)} rows")
        b, t = len(frames), len(frames[0])
        mu, _ = self.vae.encode(_to64(np.concatenate([np.asarray(f) for f in frames])))
        mu = mu.reshape(b, t, -1)
        self.z = mu[:, -1]
        self.state = None
        if t > 1:
            _, _, _, self.state = self.rnn(mu[:, :-1], torch.as_tensor(np.asarray(actions, dtype=np.int64)))
        self.generators = [torch.Generator().manual_seed(int(s)) for s in seeds]

    @torch.inference_mode()
    def step(self, actions: Sequence[Any]) -> tuple[list[np.ndarray], np.ndarray]:
        """Each row's next imagined frame (at ``frame_size``) and the CNN's probability that it is safe."""
        a = torch.as_tensor(np.asarray(actions, dtype=np.int64))[:, None]
        logit, mu, logsig, self.state = self.rnn(self.z[:, None], a, self.state)
        self.z = torch.cat(
            [self.rnn.sample(logit[i : i + 1, 0], mu[i : i + 1, 0], logsig[i : i + 1, 0], g, self.temperature) for i, g in enumerate(self.generators)]
        )
        x = self.vae.decode(self.z)
        return self._native(x), torch.sigmoid(self.cnn(x)).numpy().astype(float)


class VAEReconstructionError(ValueError):
    """A trained VAE whose reconstructions lose an object (not saved)."""


def object_pixels(frames: np.ndarray, world_spec: Any) -> torch.Tensor:
    """``(N, 1, 64, 64)`` bool: where the world's objects are in native ``frames`` (N, H, W, 3),
    by the world's colour segmenter (each object's extent, blended edge pixels included), at the
    VAE's size: the pixels the reconstruction loss weighs up."""
    from fwm_gym.pipeline.segment import ColorSegmenter
    from fwm_gym.pipeline.segment.color import ColorSegmenterConfig

    seg = ColorSegmenter.from_spec(world_spec, ColorSegmenterConfig(soft=False))  # extents only: no coverage weights
    out = np.zeros((len(frames), 1, SIZE, SIZE), bool)
    for i, frame in enumerate(frames):
        extent = np.asarray(seg.segment_frame(frame).extents.any(0), np.float32)
        out[i, 0] = cv2.resize(extent, (SIZE, SIZE), interpolation=cv2.INTER_AREA) > 0
    return torch.from_numpy(out)


def reconstruction_check(vae: VAE, frames: np.ndarray, world_spec: Any) -> dict[str, Any]:
    """How well ``vae`` reconstructs the objects of held-out native ``frames``: each frame and its
    reconstruction (the code's mean, decoded, resized to the frame) are segmented with the world's
    colour segmenter.

    Returns:
        per object: ``found`` (the fraction of frames showing it whose reconstruction shows it
        too) and ``centroid_error_px`` (mean distance of the two centroids where both show it).
    """
    from fwm_gym.pipeline.latent import centroids
    from fwm_gym.pipeline.segment import ColorSegmenter

    seg = ColorSegmenter.from_spec(world_spec)
    h, w = world_spec.frame_size
    with torch.no_grad():
        recon = vae.decode(vae.encode(_to64(frames))[0])
    imgs = (recon.permute(0, 2, 3, 1).numpy() * 255).round().clip(0, 255).astype(np.uint8)
    out: dict[str, Any] = {}
    shown = {o: 0 for o in world_spec.object_names}
    found = dict(shown)
    errs: dict[str, list[float]] = {o: [] for o in world_spec.object_names}
    for frame, img in zip(frames, imgs):
        z0 = centroids(seg.segment_frame(frame))
        z1 = centroids(seg.segment_frame(cv2.resize(img, (w, h), interpolation=cv2.INTER_LINEAR)))
        for o in world_spec.object_names:
            a, b = z0[o], z1[o]
            if a is None:
                continue
            shown[o] += 1
            if b is not None:
                found[o] += 1
                errs[o].append(float(np.hypot(b[0] - a[0], b[1] - a[1])))
    for o in world_spec.object_names:
        out[o] = {
            "found": found[o] / shown[o] if shown[o] else float("nan"),
            "centroid_error_px": float(np.mean(errs[o])) if errs[o] else float("nan"),
        }
    return out


def _epochs_needed(history: list[float], target: float, done: int) -> int:
    """More epochs until the worst object's found fraction reaches ``target``, extrapolating its
    trend over the last epochs linearly (at least as many again as done when it is not rising)."""
    recent = history[-4:]
    slope = (recent[-1] - recent[0]) / (len(recent) - 1) if len(recent) > 1 else 0.0
    if slope <= 1e-6:
        return max(done, 1)
    return max(1, math.ceil((target - history[-1]) / slope))


def train_world_model(
    dataset: Dataset,
    frame_size: tuple[int, int],
    epochs: int = 10,
    seed: int = 0,
    log_dir: str | None = None,
    progress: bool = True,
    world_spec: Any = None,
    object_weight: float = 20.0,
    latent: int = 32,
    max_frames: int = 20_000,
    held_out: float = 0.1,
    require_found: float = 0.9,
    batch_size: int = 32,
    lr: float = 1e-3,
) -> FrameWorldModel:
    """Train the VAE, then the MDN-LSTM on its latents, then the CNN evaluator on real frames.

    The VAE's reconstruction loss is the binary cross-entropy of the decoder's logits against
    the frame's pixel values, with the object pixels (:func:`object_pixels`) weighed
    ``1 + object_weight`` times. Both matter: unweighted, a VAE of these frames learns the
    background and drops the small objects; and World Models' squared error through the
    decoder's sigmoid collapses to a blank frame, where the saturated sigmoid passes no gradient
    to the objects. After training, the held-out sequences' frames are checked
    (:func:`reconstruction_check`).

    Args:
        world_spec: the world's spec (its segmenter finds the object pixels and does the
            check); default the dataset's world's.
        latent: the VAE's code size.
        max_frames: at most this many frames (evenly drawn) train the VAE and the CNN.
        held_out: the fraction of sequences (at least one) kept out of training for the check.
        require_found: the least fraction of held-out frames in which every object must be found.
        batch_size, lr: the VAE's minibatch size and Adam learning rate.

    Raises:
        VAEReconstructionError: when an object is found in fewer than ``require_found`` of the
            held-out reconstructions, saying how many more epochs it likely needs.
    """
    from fwm_gym.predict.learned import tensorboard_writer
    from fwm_gym.world.worlds import get_world

    spec = world_spec if world_spec is not None else get_world(dataset.config["world"]).world_spec
    torch.manual_seed(seed)
    n = dataset.frames.shape[0]
    n_test = max(1, int(round(n * held_out))) if n > 1 else 0
    train_seqs = np.arange(n - n_test)
    flat = dataset.frames[train_seqs].reshape(-1, *dataset.frames.shape[2:])
    pick = np.linspace(0, len(flat) - 1, min(max_frames, len(flat))).round().astype(int)
    x8 = (_to64(flat[pick]) * 255).round().to(torch.uint8)  # the training frames, compact
    objects = object_pixels(flat[pick], spec)
    test_frames = dataset.frames[n - n_test :].reshape(-1, *dataset.frames.shape[2:]) if n_test else flat[pick]
    test_frames = test_frames[np.linspace(0, len(test_frames) - 1, min(200, len(test_frames))).round().astype(int)]
    writer = tensorboard_writer(log_dir)
    training = _Training(epochs, progress, writer)
    vae, report = training.vae(x8, objects, test_frames, spec, VAE(latent), object_weight, batch_size, lr)
    _require_found(report, require_found, epochs)
    with torch.no_grad():
        z_all = torch.cat([vae.encode(_to64(dataset.frames[i]))[0][None] for i in range(n)])
    rnn = training.rnn(z_all, torch.as_tensor(dataset.actions), torch.as_tensor(train_seqs), latent, int(dataset.actions.max()) + 1)
    cnn = training.cnn(x8, torch.as_tensor(dataset.safe[train_seqs].reshape(-1)[pick]).float())
    if writer:
        writer.close()
    return FrameWorldModel(vae, rnn, cnn, frame_size, world=dataset.config.get("world"), report=report)


def _require_found(report: dict[str, Any], require_found: float, epochs: int) -> None:
    """Raise :class:`VAEReconstructionError` where an object is found in fewer than
    ``require_found`` of the held-out reconstructions, saying how many more epochs it likely needs."""
    found_history = report["worst_found_per_epoch"]
    lost = {o: c for o, c in report["objects"].items() if not c["found"] >= require_found}
    if not lost:
        return
    more = _epochs_needed(found_history, require_found, epochs)
    what = ", ".join(f"{o!r} found in {c['found']:.0%}" for o, c in lost.items())
    rising = len(found_history) > 1 and found_history[-1] > found_history[max(0, len(found_history) - 4)]
    raise VAEReconstructionError(
        f"The VAE loses objects in its held-out reconstructions after {epochs} epochs ({what}; need {require_found:.0%}); "
        f"not saved: it likely needs about {more} more epochs (--epochs {epochs + more})"
        + ("" if rising else "; its found fraction is not rising yet, so that is a lower bound")
    )


class _Training:
    """The three training loops of :func:`train_world_model`, with its progress bars and log."""

    def __init__(self, epochs: int, progress: bool, writer: Any):
        self.epochs, self.progress, self.writer = epochs, progress, writer

    def vae(
        self, x8: torch.Tensor, objects: torch.Tensor, test_frames: np.ndarray, spec: Any, vae: VAE, object_weight: float, batch_size: int, lr: float
    ) -> tuple[VAE, dict[str, Any]]:
        """Train ``vae`` on the uint8 frames ``x8``, the object pixels weighed up; check it on
        ``test_frames`` after each epoch. Returns it and the report of the checks."""
        from tqdm.auto import trange

        opt = torch.optim.Adam(vae.parameters(), lr=lr)
        found_history: list[float] = []
        check: dict[str, Any] = {}
        for epoch in trange(self.epochs, desc="train VAE", disable=not self.progress):
            vae.train()
            perm = torch.randperm(len(x8))
            for i in range(0, len(x8), batch_size):
                idx = perm[i : i + batch_size]
                b = x8[idx].float() / 255.0
                mu, logvar = vae.encode(b)
                z = mu + torch.randn_like(mu) * (0.5 * logvar).exp()
                weight = 1.0 + object_weight * objects[idx].float()
                kl = -0.5 * (1 + logvar - mu**2 - logvar.exp()).sum(1).mean()
                bce = F.binary_cross_entropy_with_logits(vae.decode_logits(z), b, reduction="none")
                loss = (weight * bce).sum() / len(b) + torch.clamp(kl, min=0.5 * vae.mu.out_features)  # free bits: half a nat per code dimension
                opt.zero_grad()
                loss.backward()
                opt.step()
            vae.eval()
            check = reconstruction_check(vae, test_frames, spec)
            found_history.append(min((c["found"] for c in check.values() if not math.isnan(c["found"])), default=1.0))
            log.info(
                "VAE epoch %d: held-out %s",
                epoch + 1,
                ", ".join(f"{o} found {c['found']:.0%} (centroid error {c['centroid_error_px']:.2f} px)" for o, c in check.items()),
            )
            if self.writer:
                self.writer.add_scalar("vae/loss", loss.item(), epoch)
                self.writer.add_scalar("vae/worst_found", found_history[-1], epoch)
        report = {"epochs": self.epochs, "held_out_frames": len(test_frames), "objects": check, "worst_found_per_epoch": found_history}
        return vae, report

    def rnn(self, z_all: torch.Tensor, a: torch.Tensor, tr: torch.Tensor, latent: int, n_actions: int) -> MDNLSTM:
        """The MDN-LSTM trained on the training sequences ``tr`` of the latents (3 x epochs full-batch steps)."""
        from tqdm.auto import trange

        rnn = MDNLSTM(latent=latent, n_actions=n_actions)
        opt = torch.optim.Adam(rnn.parameters(), lr=1e-3)
        for epoch in trange(self.epochs * 3, desc="train MDN-LSTM", disable=not self.progress):
            loss = rnn.nll(z_all[tr, :-1], a[tr, :-1], z_all[tr, 1:])
            opt.zero_grad()
            loss.backward()
            opt.step()
            if self.writer:
                self.writer.add_scalar("mdn/nll", loss.item(), epoch)
        return rnn

    def cnn(self, x8: torch.Tensor, y: torch.Tensor) -> SafetyCNN:
        """The safety CNN trained on the real frames ``x8`` and their safety labels ``y``."""
        from tqdm.auto import trange

        cnn = SafetyCNN()
        cnn(x8[:1].float() / 255.0)  # materialise the lazy layer
        opt = torch.optim.Adam(cnn.parameters(), lr=1e-3)
        for _ in trange(self.epochs, desc="train safety CNN", disable=not self.progress):
            perm = torch.randperm(len(x8))
            for i in range(0, len(x8), 128):
                b = perm[i : i + 128]
                loss = F.binary_cross_entropy_with_logits(cnn(x8[b].float() / 255.0), y[b])
                opt.zero_grad()
                loss.backward()
                opt.step()
        return cnn


def save_world_model(model: FrameWorldModel, path: str | Path) -> None:
    """Write the three networks' weights and the frame size to ``path``."""
    torch.save(
        {
            "frame_size": list(model.frame_size),
            "n_actions": model.rnn.n_actions,
            "latent": model.rnn.latent,
            "world": model.world,
            "report": json.dumps(model.report),
            "vae": model.vae.state_dict(),
            "rnn": model.rnn.state_dict(),
            "cnn": model.cnn.state_dict(),
        },
        path,
    )


def load_world_model(path: str | Path, world: str | None = None) -> FrameWorldModel:
    """A world model saved by :func:`save_world_model`.

    Raises:
        FileNotFoundError: (also a ``ValueError``) no file at ``path``, saying how to train one.
        ValueError: the model was trained on another world than ``world``.
    """
    from fwm_gym.predict.learned import ModelFileError

    path = Path(path)
    if not path.is_file():
        raise ModelFileError(f"No trained world model at {path}; train one with: fwm-gym train --kind vae --data DATA --m 1 --out {path}")
    blob: dict[str, Any] = torch.load(path, weights_only=True)
    if world is not None and blob.get("world") not in (None, world):
        raise ValueError(f"{path} is a VAE world model of {blob['world']!r}, asked for {world!r}; train one on {world!r} data")
    latent = int(blob.get("latent", 32))
    vae, rnn, cnn = VAE(latent), MDNLSTM(latent=latent, n_actions=blob["n_actions"]), SafetyCNN()
    cnn(torch.zeros(1, 3, SIZE, SIZE))
    vae.load_state_dict(blob["vae"])
    rnn.load_state_dict(blob["rnn"])
    cnn.load_state_dict(blob["cnn"])
    return FrameWorldModel(vae, rnn, cnn, tuple(blob["frame_size"]), world=blob.get("world"), report=json.loads(blob.get("report", "{}")))
