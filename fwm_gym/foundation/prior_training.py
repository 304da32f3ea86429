"""Training the experts' :class:`~fwm_gym.foundation.template_prior.TemplatePrior` on universe
scenes of the templates it tells apart (``fwm-gym pretrain --experts`` runs it last).

Example:
    >>> import tempfile, pathlib
    >>> out = pathlib.Path(tempfile.mkdtemp()) / "prior.pt"
    >>> record = train_prior(out, ("cartpole", "thruster"), scenes=60, epochs=1, seed=5)
    >>> sorted(record) == ["accuracy", "later", "rows", "scenes", "seconds", "seed", "templates", "val_scenes", "zoom"]
    True
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from fwm_gym.foundation.scene_kit import Mix
from fwm_gym.foundation.scenes import TEMPLATES
from fwm_gym.foundation.template_prior import TemplatePrior, layout_features
from fwm_gym.foundation.universe import UniverseBatch, generate

__all__ = ["train_prior", "universe_features"]


def universe_features(u: UniverseBatch, rows: int, zoom: tuple[float, float] = (1.0, 1.0), seed: int = 0, later: int = 0) -> np.ndarray:
    """:func:`layout_features` of ``rows`` noisy rows of every scene: its first ones, or with
    ``later`` those from a row drawn in ``[0, later]`` among the windows in which every object
    is seen (the first rows where there is none), as an imagined world is reset or a shield
    judges at any moment of a real episode, a pole already falling; with ``zoom`` each
    scene is first seen through a camera zoomed by a factor drawn log-uniformly from that range
    (about the frame's centre, shifted at random within what the zoom frees), so that the prior
    does not learn the universe's framing of a template."""
    rng = np.random.default_rng(seed)
    hists = []
    for i in range(len(u)):
        start = _later_start(u.present[i, :, : int(u.n_objects[i])], rows, later, rng) if later else 0
        xy = u.xy[i, start : start + rows, : int(u.n_objects[i])].astype(float)
        if zoom != (1.0, 1.0):
            wh = u.frame_size[i, ::-1].astype(float)
            s = float(np.exp(rng.uniform(np.log(zoom[0]), np.log(zoom[1]))))
            shift = rng.uniform(-0.5, 0.5, 2) * max(0.0, 1.0 - s) * wh
            xy = wh / 2 + s * (xy - wh / 2) + shift
        hists.append(xy)
    sizes = [(int(u.frame_size[i, 0]), int(u.frame_size[i, 1])) for i in range(len(u))]
    dims = [0 if u.is_discrete[i] else int(u.n_actions[i]) for i in range(len(u))]
    return layout_features(hists, dims, sizes, rows)


def _later_start(present: np.ndarray, rows: int, later: int, rng: np.random.Generator) -> int:
    """A window's first row in ``[0, later]`` whose ``rows`` rows see every object (``present``:
    ``(T, n)``), drawn uniformly; 0 where none does."""
    seen = np.asarray(present, bool).all(axis=1).reshape(-1)
    ok = [t for t in range(min(later, len(seen) - rows) + 1) if seen[t : t + rows].all()]
    return int(rng.choice(ok)) if ok else 0


def train_prior(
    out: str | Path,
    templates: Sequence[str],
    scenes: int = 20_000,
    rows: int = 1,
    epochs: int = 30,
    seed: int = 0,
    mix: Mix | None = None,
    jobs: int = 1,
    zoom: tuple[float, float] = (1.0, 1.0),
    later: int = 0,
) -> dict[str, Any]:
    """Train a prior over ``templates`` on ``scenes`` scenes of universe ``seed`` drawn from them
    (``mix``: the rest of the universe's recipe), check it on scenes of universe ``seed + 1``,
    save it to ``out``; returns its record (held-out accuracy included). ``zoom`` and ``later``
    are :func:`universe_features`'s."""
    t0 = time.perf_counter()
    mix = replace(mix or Mix(), templates=tuple(templates))
    index = {TEMPLATES.index(t): c for c, t in enumerate(templates)}
    steps = rows + 1 + later
    train, val = (generate(n, steps=steps, seed=s, jobs=jobs, mix=mix) for n, s in ((scenes, seed), (max(200, scenes // 10), seed + 1)))
    x, y = torch.from_numpy(universe_features(train, rows, zoom, seed, later)), torch.tensor([index[int(t)] for t in train.template])
    vx, vy = torch.from_numpy(universe_features(val, rows, zoom, seed + 1, later)), torch.tensor([index[int(t)] for t in val.template])
    torch.manual_seed(seed)
    prior = TemplatePrior(templates, rows)
    opt = torch.optim.AdamW(prior.parameters(), lr=2e-3, weight_decay=1e-3)
    gen = torch.Generator().manual_seed(seed)
    for _ in range(epochs):
        for batch in torch.randperm(len(x), generator=gen).split(256):
            loss = torch.nn.functional.cross_entropy(prior(x[batch]), y[batch])
            opt.zero_grad()
            loss.backward()
            opt.step()
    prior.eval()
    with torch.inference_mode():
        accuracy = float((prior(vx).argmax(-1) == vy).float().mean())
    record = {
        "templates": list(templates),
        "rows": rows,
        "scenes": scenes,
        "val_scenes": len(val),
        "seed": seed,
        "zoom": list(zoom),
        "later": later,
        "accuracy": accuracy,
    }
    record["seconds"] = time.perf_counter() - t0
    prior.save(out, record)
    return record
