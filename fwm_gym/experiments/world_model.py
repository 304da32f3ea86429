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

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

if TYPE_CHECKING:
    from fwm_gym.experiments.data import Dataset

__all__ = ["MDNLSTM", "VAE", "FrameWorldModel", "SafetyCNN", "load_world_model", "save_world_model", "train_world_model"]

SIZE = 64


def _to64(frames: np.ndarray) -> torch.Tensor:
    small = np.stack([cv2.resize(f, (SIZE, SIZE), interpolation=cv2.INTER_AREA) for f in frames])
    return torch.from_numpy(small).permute(0, 3, 1, 2).float() / 255.0


def _strided(conv: type[nn.Module], channels: tuple[int, ...], kernels: tuple[int, ...]) -> list[nn.Module]:
    """Stride-2 convolutions from ``channels[i]`` to ``channels[i + 1]``, each followed by a ReLU."""
    layers: list[nn.Module] = []
    for c_in, c_out, k in zip(channels[:-1], channels[1:], kernels):
        layers += [conv(c_in, c_out, k, 2), nn.ReLU()]
    return layers


class VAE(nn.Module):
    """A 64x64 convolutional VAE with a ``latent``-D code."""

    def __init__(self, latent: int = 32) -> None:
        super().__init__()
        self.enc = nn.Sequential(*_strided(nn.Conv2d, (3, 32, 64, 128, 256), (4, 4, 4, 4)), nn.Flatten())
        self.mu = nn.Linear(1024, latent)
        self.logvar = nn.Linear(1024, latent)
        self.fc = nn.Linear(latent, 1024)
        self.dec = nn.Sequential(*_strided(nn.ConvTranspose2d, (1024, 128, 64, 32), (5, 5, 6)), nn.ConvTranspose2d(32, 3, 6, 2), nn.Sigmoid())

    def encode(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and log-variance of the code of frames ``x`` (B, 3, 64, 64)."""
        h = self.enc(x)
        return self.mu(h), self.logvar(h)

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """Frames (B, 3, 64, 64) in [0, 1] of codes ``z``."""
        return self.dec(self.fc(z)[:, :, None, None])


class MDNLSTM(nn.Module):
    """An LSTM over (code, one-hot action) with a mixture-density head on the next code."""

    def __init__(self, latent: int = 32, n_actions: int = 2, hidden: int = 256, mixtures: int = 5) -> None:
        super().__init__()
        self.latent, self.mixtures, self.n_actions = latent, mixtures, n_actions
        self.lstm = nn.LSTM(latent + n_actions, hidden, batch_first=True)
        self.head = nn.Linear(hidden, mixtures * (2 * latent + 1))

    def forward(self, z: torch.Tensor, a: torch.Tensor, state: Any = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, Any]:
        """Mixture logits, means, log-sigmas of the next code, and the LSTM state."""
        x = torch.cat([z, F.one_hot(a.long(), self.n_actions).float()], -1)
        out, state = self.lstm(x, state)
        p = self.head(out)
        k, d = self.mixtures, self.latent
        logit = p[..., :k]
        mu = p[..., k : k + k * d].reshape(*p.shape[:-1], k, d)
        logsig = p[..., k + k * d :].reshape(*p.shape[:-1], k, d).clamp(-7, 3)
        return logit, mu, logsig, state

    def nll(self, z: torch.Tensor, a: torch.Tensor, z_next: torch.Tensor) -> torch.Tensor:
        """Mean negative log-likelihood of ``z_next`` under the mixture."""
        logit, mu, logsig, _ = self(z, a)
        logp = -0.5 * (((z_next[..., None, :] - mu) / logsig.exp()) ** 2) - logsig - 0.5 * np.log(2 * np.pi)
        return -(torch.logsumexp(F.log_softmax(logit, -1) + logp.sum(-1), -1)).mean()

    def sample(
        self, logit: torch.Tensor, mu: torch.Tensor, logsig: torch.Tensor, generator: torch.Generator, temperature: float = 1.0
    ) -> torch.Tensor:
        """One code drawn from the mixture (``temperature`` scales weights and variances)."""
        probs = F.softmax(logit / max(temperature, 1e-3), -1)
        idx = torch.multinomial(probs, 1, generator=generator)[..., 0]
        m = mu[torch.arange(len(idx)), idx]
        s = logsig[torch.arange(len(idx)), idx].exp() * np.sqrt(temperature)
        return m + s * torch.randn(m.shape, generator=generator)


class SafetyCNN(nn.Module):
    """Safe-or-not logit of a 64x64 frame."""

    def __init__(self) -> None:
        super().__init__()
        self.net = nn.Sequential(*_strided(nn.Conv2d, (3, 16, 32, 32), (5, 5, 3)), nn.Flatten(), nn.LazyLinear(64), nn.ReLU(), nn.Linear(64, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """One logit per frame of ``x`` (B, 3, 64, 64)."""
        return self.net(x)[:, 0]


class FrameWorldModel:
    """Imagines frames: ``reset(frames, actions)`` then ``step(action) -> (frame, safe)``."""

    def __init__(self, vae: VAE, rnn: MDNLSTM, cnn: SafetyCNN, frame_size: tuple[int, int], temperature: float = 1.0, seed: int = 0):
        self.vae, self.rnn, self.cnn = vae.eval(), rnn.eval(), cnn.eval()
        self.frame_size = tuple(frame_size)
        self.temperature = temperature
        self.generator = torch.Generator().manual_seed(seed)

    def _native(self, x: torch.Tensor) -> np.ndarray:
        img = (x[0].permute(1, 2, 0).numpy() * 255).round().clip(0, 255).astype(np.uint8)
        h, w = self.frame_size
        return cv2.resize(img, (w, h), interpolation=cv2.INTER_LINEAR)

    @torch.inference_mode()
    def reset(self, frames: Sequence[np.ndarray], actions: Sequence[Any], seed: int | None = None) -> None:
        """Start from real ``frames`` and the actions between them."""
        if seed is not None:
            self.generator.manual_seed(seed)
        mu, _ = self.vae.encode(_to64(np.asarray(frames)))
        self.z = mu[-1:]
        self.state = None
        if len(actions):
            _, _, _, self.state = self.rnn(mu[None, :-1], torch.as_tensor(np.asarray(actions))[None])

    @torch.inference_mode()
    def step(self, action: Any) -> tuple[np.ndarray, bool]:
        """The next imagined frame (at ``frame_size``) and the CNN's safety verdict on it."""
        logit, mu, logsig, self.state = self.rnn(self.z[None], torch.as_tensor([[int(action)]]), self.state)
        self.z = self.rnn.sample(logit[0], mu[0], logsig[0], self.generator, self.temperature)
        x = self.vae.decode(self.z)
        safe = bool(self.cnn(x)[0] > 0)
        return self._native(x), safe


def train_world_model(
    dataset: Dataset, frame_size: tuple[int, int], epochs: int = 10, seed: int = 0, log_dir: str | None = None, progress: bool = True
) -> FrameWorldModel:
    """Train the VAE, then the MDN-LSTM on its latents, then the CNN evaluator on real frames."""
    from tqdm.auto import trange

    from fwm_gym.predict.learned import tensorboard_writer

    torch.manual_seed(seed)
    n, t = dataset.frames.shape[:2]
    x = _to64(dataset.frames.reshape(-1, *dataset.frames.shape[2:]))
    vae = VAE()
    opt = torch.optim.Adam(vae.parameters(), lr=1e-3)
    writer = tensorboard_writer(log_dir)
    for epoch in trange(epochs, desc="train VAE", disable=not progress):
        perm = torch.randperm(len(x))
        for i in range(0, len(x), 64):
            b = x[perm[i : i + 64]]
            mu, logvar = vae.encode(b)
            z = mu + torch.randn_like(mu) * (0.5 * logvar).exp()
            recon = vae.decode(z)
            kl = -0.5 * (1 + logvar - mu**2 - logvar.exp()).sum(1).mean()
            loss = F.mse_loss(recon, b, reduction="sum") / len(b) + max(kl, torch.tensor(0.5 * 32))
            opt.zero_grad()
            loss.backward()
            opt.step()
        if writer:
            writer.add_scalar("vae/loss", loss.item(), epoch)
    with torch.no_grad():
        z_all = torch.cat([vae.encode(x[i : i + 256])[0] for i in range(0, len(x), 256)]).reshape(n, t, -1)
    n_actions = int(dataset.actions.max()) + 1
    rnn = MDNLSTM(n_actions=n_actions)
    opt = torch.optim.Adam(rnn.parameters(), lr=1e-3)
    a = torch.as_tensor(dataset.actions)
    for epoch in trange(epochs * 3, desc="train MDN-LSTM", disable=not progress):
        loss = rnn.nll(z_all[:, :-1], a[:, :-1], z_all[:, 1:])
        opt.zero_grad()
        loss.backward()
        opt.step()
        if writer:
            writer.add_scalar("mdn/nll", loss.item(), epoch)
    cnn = SafetyCNN()
    cnn(x[:1])  # materialise the lazy layer
    opt = torch.optim.Adam(cnn.parameters(), lr=1e-3)
    y = torch.as_tensor(dataset.safe.reshape(-1)).float()
    for _ in trange(epochs, desc="train safety CNN", disable=not progress):
        perm = torch.randperm(len(x))
        for i in range(0, len(x), 128):
            b = perm[i : i + 128]
            loss = F.binary_cross_entropy_with_logits(cnn(x[b]), y[b])
            opt.zero_grad()
            loss.backward()
            opt.step()
    if writer:
        writer.close()
    return FrameWorldModel(vae, rnn, cnn, frame_size)


def save_world_model(model: FrameWorldModel, path: str | Path) -> None:
    """Write the three networks' weights and the frame size to ``path``."""
    torch.save(
        {
            "frame_size": list(model.frame_size),
            "n_actions": model.rnn.n_actions,
            "vae": model.vae.state_dict(),
            "rnn": model.rnn.state_dict(),
            "cnn": model.cnn.state_dict(),
        },
        path,
    )


def load_world_model(path: str | Path) -> FrameWorldModel:
    """A world model saved by :func:`save_world_model`."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"No trained world model at {path}; train one with: fwm-gym train --kind vae --data DATA --m 1 --out {path}")
    blob: dict[str, Any] = torch.load(path, weights_only=True)
    vae, rnn, cnn = VAE(), MDNLSTM(n_actions=blob["n_actions"]), SafetyCNN()
    cnn(torch.zeros(1, 3, SIZE, SIZE))
    vae.load_state_dict(blob["vae"])
    rnn.load_state_dict(blob["rnn"])
    cnn.load_state_dict(blob["cnn"])
    return FrameWorldModel(vae, rnn, cnn, tuple(blob["frame_size"]))
