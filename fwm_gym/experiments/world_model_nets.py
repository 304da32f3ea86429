"""The three networks of the VAE + MDN-LSTM world model (:mod:`fwm_gym.experiments.world_model`).

:class:`VAE` encodes a 64x64 frame into a latent and decodes it, :class:`MDNLSTM` predicts the
next latent from the latent and the action as a mixture of Gaussians, and :class:`SafetyCNN`
judges a frame's safety.
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

__all__ = ["MDNLSTM", "SIZE", "VAE", "SafetyCNN"]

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

    def decode_logits(self, z: torch.Tensor) -> torch.Tensor:
        """The decoder's pre-sigmoid output (B, 3, 64, 64) of codes ``z`` (what training's loss reads)."""
        return self.dec[:-1](self.fc(z)[:, :, None, None])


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
