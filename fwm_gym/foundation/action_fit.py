"""The in-context action fit: what the window so far says the action about to be taken will do.

A model that must read each action's effect from its history has to find, for the action about
to be taken, the past steps that took it and the motions that followed; the pretrained
transformer did not learn to do that from the universe in the steps it was trained for
(``docs/lab/pretrained.md``). :func:`action_fit` computes the least-squares answer directly, as
a feature the model can weigh (``ModelConfig(action_fit=True)``). Torch only, differentiable
and causal, so that training, whole windows and the cached one-row step all compute it alike.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

__all__ = ["FIT_RIDGE", "action_fit"]

FIT_RIDGE = 0.3
"""The ridge of :func:`action_fit` (in squared action-code units: a handful of steps outweigh it)."""


def action_fit(features: torch.Tensor, actions: torch.Tensor, times: torch.Tensor) -> torch.Tensor:
    """``(B, T, K, 3)``: per object and row ``t``, the change of its motion that the window's
    earlier steps predict for the step about to be taken, and how many steps the fit saw.

    A least-squares line (ridge :data:`FIT_RIDGE`) of each step's change of motion on the action
    taken, the action before it and a constant, over the pairs of the window that end by row
    ``t``, evaluated at row ``t``'s actions. It holds both kinds of control the universe has: a
    pushed body's motion changes by the push (the action's gain), a velocity-controlled one's by
    the difference of the two actions' gains. Channels: the predicted change (motion units, as
    the features), and ``log(1 + steps)``. Causal: row ``t`` reads rows ``<= t`` only.
    """
    dtype = features.dtype
    features, actions = features.double(), actions.double()  # the solves in double: the cached and whole-window paths agree
    b, t, k, _ = features.shape
    prev = F.pad(actions[:, :-1], (0, 0, 1, 0))
    phi = torch.cat([actions, prev, torch.ones_like(actions[..., :1])], -1)  # (B, T, P)
    p = phi.shape[-1]
    motion, has = features[..., 5:7], features[..., 2] > 0
    real = times[:, :, None].expand(b, t, k)
    # pair s (s = 1 .. T - 2): the action at row s moved the object from row s to s + 1; its
    # change of motion is motion[s + 1] - motion[s]
    change = motion[:, 2:] - motion[:, 1:-1]  # (B, T - 2, K, 2)
    # (row s - 1 real too: the window's first row has no previous action, padded or not)
    w = (has[:, 2:] & has[:, 1:-1] & real[:, 2:] & real[:, 1:-1] & real[:, :-2]).double()
    x = phi[:, 1:-1]  # (B, T - 2, P)
    outer = torch.einsum("bsp,bsq,bsk->bskpq", x, x, w).cumsum(1)
    cross = torch.einsum("bsp,bskc,bsk->bskpc", x, change, w).cumsum(1)
    count = w.cumsum(1)
    # row t's fit has the pairs s <= t - 1 (row s + 1 <= t): the cumulative sums shifted by two rows
    outer = F.pad(outer, (0, 0, 0, 0, 0, 0, 2, 0))[:, :t]
    cross = F.pad(cross, (0, 0, 0, 0, 0, 0, 2, 0))[:, :t]
    count = F.pad(count, (0, 0, 2, 0))[:, :t]
    eye = torch.eye(p, dtype=features.dtype, device=features.device) * FIT_RIDGE
    coef = torch.linalg.solve(outer + eye, cross)  # (B, T, K, P, 2)
    predicted = torch.einsum("btp,btkpc->btkc", phi, coef)
    return torch.cat([predicted, torch.log1p(count)[..., None]], -1).to(dtype)
