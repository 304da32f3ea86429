"""An ensemble of centroid MLPs (:mod:`fwm_gym.predict.learned`) fitted on real experience.

Each member is the package's :class:`~fwm_gym.predict.learned.CentroidMLP` with its input
layout (version 2: every object's motion relative to the newest step in px, its position in the
frame, the one-hot action, over the last ``m`` steps) and target (the next step's motion, px),
trained on a bootstrap resample of the windows (member 0 on all of them) with a seed of its
own; :attr:`Ensemble.members` are :class:`~fwm_gym.predict.learned.LearnedPredictor` objects
(usable as the package's ``mlp`` predictor, savable by ``save_baseline``). After the first fit
(``gradient_steps`` minibatch steps) each refit continues the members where they were for
``refit_steps`` steps on all the experience so far: on a shared CPU that costs a fraction of
training afresh each round. Every step of the imagined world asks all members in one pass over
features computed once (:func:`window_features`). With ``rollout`` = H > 0, each fit then trains
every member for ``rollout_steps`` more steps on its own H-step rollouts of longer windows of
the experience (:func:`~fwm_gym.predict.learned.rollout_loss`; a separate Adam at 1e-4), since
the imagined episodes it serves feed its predictions back for hundreds of steps.

The members' spread on a step, their *disagreement*, is large where the experience has no
data like it: the imagined world can penalise it or end the episode there
(:class:`~fwm_gym.training.surrogate.DreamVecEnv`), so that the agent does not learn to exploit
the model where it is blind (MOPO's and MBPO's reasoning). One member is the plain MLP.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from fwm_gym.predict.base import PredictionRequest
from fwm_gym.predict.learned import CentroidMLP, LearnedPredictor, rollout_loss
from fwm_gym.training.real import TrackData
from fwm_gym.world.spec import WorldSpec

__all__ = ["Ensemble", "window_features"]


def window_features(xy: np.ndarray, actions: np.ndarray, frame_size: tuple[int, int], n_actions: int) -> np.ndarray:
    """``(B, m, F)`` inputs of the centroid MLP (version 2) for ``B`` windows of ``m`` steps:
    ``xy`` ``(B, m, n, 2)`` px, ``actions`` ``(B, m)``; the batched form of
    ``fwm_gym.predict.learned``'s per-window features."""
    b, m = xy.shape[:2]
    h, w = frame_size
    motion = (xy - xy[:, -1:]).reshape(b, m, -1)
    where = (xy / np.array([w, h]) - 0.5).reshape(b, m, -1)
    onehot = np.eye(n_actions, dtype=np.float32)[np.asarray(actions, int)]
    return np.concatenate([motion, where, onehot], axis=2).astype(np.float32)


def _padded(request: PredictionRequest, m: int) -> tuple[np.ndarray, list[int]]:
    """The request's last ``m`` steps, a short history padded by repeating its oldest step (as
    :class:`~fwm_gym.predict.learned.LearnedPredictor` pads)."""
    hist, acts = request.history, [0 if a is None else int(a) for a in request.actions]
    if len(hist) < m:
        pad = m - len(hist)
        hist, acts = np.concatenate([np.repeat(hist[:1], pad, 0), hist]), [acts[0]] * pad + acts
    return hist[-m:], acts[-m:]


class Ensemble:
    """``members`` centroid MLPs over the last ``m`` steps of ``spec``'s world with ``n_actions``
    discrete actions."""

    def __init__(
        self,
        spec: WorldSpec,
        m: int,
        n_actions: int,
        members: int = 3,
        gradient_steps: int = 600,
        refit_steps: int = 200,
        rollout: int = 0,
        rollout_steps: int = 200,
    ):
        if members < 1 or m < 1 or n_actions < 1:
            raise ValueError(f"Expected members, m and n_actions >= 1, got {members!r}, {m!r}, {n_actions!r}")
        if gradient_steps < 1 or refit_steps < 0:
            raise ValueError(f"Expected gradient_steps >= 1 and refit_steps >= 0, got {gradient_steps!r}, {refit_steps!r}")
        if rollout < 0 or rollout_steps < 0:
            raise ValueError(f"Expected rollout >= 0 and rollout_steps >= 0, got {rollout!r}, {rollout_steps!r}")
        self.spec, self.m, self.n_actions, self.size = spec, int(m), int(n_actions), int(members)
        self.gradient_steps, self.refit_steps = int(gradient_steps), int(refit_steps)
        self.rollout, self.rollout_steps = int(rollout), int(rollout_steps)
        self.members: list[LearnedPredictor] = []
        self._optimizers: list[torch.optim.Optimizer] = []
        self._rollout_optimizers: list[torch.optim.Optimizer] = []

    def _pairs(self, data: TrackData) -> tuple[torch.Tensor, torch.Tensor]:
        x = window_features(data.latents[:, :-1], data.actions[:, :-1], self.spec.frame_size, self.n_actions)
        y = (data.latents[:, -1] - data.latents[:, -2]).reshape(len(data), -1).astype(np.float32)
        return torch.from_numpy(x), torch.from_numpy(y)

    def fit(self, data: TrackData, seed: int, batch: int = 128, long: TrackData | None = None) -> None:
        """Train the members on ``data`` (afresh the first time, then on from where they were);
        with ``rollout`` > 0, then on their rollouts of ``long``'s windows of ``m + rollout``
        steps (none there: the phase is skipped this time)."""
        if len(data) == 0:
            raise ValueError("Expected at least one training window")
        if data.latents.shape[1] != self.m + 1:
            raise ValueError(f"Expected windows of m + 1 = {self.m + 1} steps, got {data.latents.shape[1]}")
        if self.rollout and long is not None and len(long) and long.latents.shape[1] != self.m + self.rollout:
            raise ValueError(f"Expected long windows of m + rollout = {self.m + self.rollout} steps, got {long.latents.shape[1]}")
        x, y = self._pairs(data)
        rng = np.random.default_rng([seed, 7])
        first = not self.members
        steps = self.gradient_steps if first else self.refit_steps
        n_obj = len(self.spec.object_names)
        for i in range(self.size):
            if first:
                torch.manual_seed(seed * 100 + i)
                fresh = CentroidMLP(self.m, n_obj, self.n_actions)
                self.members.append(LearnedPredictor("mlp", fresh, self.m, self.spec.object_names, self.spec.frame_size, self.n_actions))
                self._optimizers.append(torch.optim.Adam(fresh.parameters(), lr=1e-3))
            net, opt = self.members[i].model, self._optimizers[i]
            idx = torch.from_numpy(np.arange(len(x)) if i == 0 else rng.integers(len(x), size=len(x)))
            xi, yi = x[idx], y[idx]
            gen = torch.Generator().manual_seed(seed * 100 + i)
            net.train()
            for _ in range(steps):
                b = torch.randint(len(xi), (min(batch, len(xi)),), generator=gen)
                loss = ((net(xi[b]) - yi[b]) ** 2).mean()
                opt.zero_grad()
                loss.backward()
                opt.step()
            if self.rollout and long is not None and len(long):
                self._fit_rollouts(i, long, rng, gen, batch)
            net.eval()

    def _fit_rollouts(self, i: int, long: TrackData, rng: np.random.Generator, gen: torch.Generator, batch: int) -> None:
        """Member ``i``'s rollout phase of :meth:`fit` (a bootstrap resample of ``long`` for all
        members but the first, as for the one-step pairs)."""
        net = self.members[i].model
        if len(self._rollout_optimizers) <= i:
            self._rollout_optimizers.append(torch.optim.Adam(net.parameters(), lr=1e-4))
        opt = self._rollout_optimizers[i]
        idx = np.arange(len(long)) if i == 0 else rng.integers(len(long), size=len(long))
        track = torch.from_numpy(long.latents[idx].astype(np.float32))
        onehot = torch.nn.functional.one_hot(torch.from_numpy(long.actions[idx, :-1].astype(np.int64)), self.n_actions).float()
        for _ in range(self.rollout_steps):
            b = torch.randint(len(track), (min(batch, len(track)),), generator=gen)
            loss = rollout_loss(net, track[b], onehot[b], self.m, self.spec.frame_size)
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(net.parameters(), 1.0)
            opt.step()

    @torch.inference_mode()
    def predict(self, requests: Sequence[PredictionRequest]) -> np.ndarray:
        """``(members, len(requests), n, 2)``: every member's next centroids for every request
        (the requests' objects in the spec's order)."""
        if not self.members:
            raise ValueError("The ensemble is not fitted yet: call fit(data, seed) first")
        windows = [_padded(r, self.m) for r in requests]
        xy = np.stack([w[0] for w in windows])
        x = torch.from_numpy(window_features(xy, np.asarray([w[1] for w in windows]), self.spec.frame_size, self.n_actions))
        deltas = np.stack([member.model(x).numpy() for member in self.members])
        return xy[None, :, -1] + deltas.reshape(len(self.members), len(requests), -1, 2)

    def one_step_error(self, data: TrackData) -> float:
        """Mean distance (px) between the members' mean prediction and the real next centroids
        over the windows of ``data`` (experience not trained on: how well the model knows the
        states the policy visits)."""
        names, size = self.spec.object_names, self.spec.frame_size
        requests = [PredictionRequest(names, w[:-1], list(a[:-1]), size) for w, a in zip(data.latents, data.actions)]
        mean = self.predict(requests).mean(0)
        return float(np.linalg.norm(mean - data.latents[:, -1], axis=-1).mean())
