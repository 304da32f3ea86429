"""Training the experts' :class:`~fwm_gym.foundation.template_prior.TemplatePrior` on universe
scenes of the templates it tells apart (``fwm-gym pretrain --experts`` runs it last).

Example:
    >>> import tempfile, pathlib
    >>> out = pathlib.Path(tempfile.mkdtemp()) / "prior.pt"
    >>> record = train_prior(out, ("cartpole", "thruster"), scenes=60, epochs=1, seed=5)
    >>> sorted(record) == ["accuracy", "rows", "scenes", "seconds", "seed", "templates", "val_scenes", "zoom"]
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


def universe_features(u: UniverseBatch, rows: int, zoom: tuple[float, float] = (1.0, 1.0), seed: int = 0) -> np.ndarray:
    """:func:`layout_features` of every scene's first ``rows`` noisy rows; with ``zoom`` each
    scene is first seen through a camera zoomed by a factor drawn log-uniformly from that range
    (about the frame's centre, shifted at random within what the zoom frees), so that the prior
    does not learn the universe's framing of a template."""
    rng = np.random.default_rng(seed)
    hists = []
    for i in range(len(u)):
        xy = u.xy[i, :rows, : int(u.n_objects[i])].astype(float)
        if zoom != (1.0, 1.0):
            wh = u.frame_size[i, ::-1].astype(float)
            s = float(np.exp(rng.uniform(np.log(zoom[0]), np.log(zoom[1]))))
            shift = rng.uniform(-0.5, 0.5, 2) * max(0.0, 1.0 - s) * wh
            xy = wh / 2 + s * (xy - wh / 2) + shift
        hists.append(xy)
    sizes = [(int(u.frame_size[i, 0]), int(u.frame_size[i, 1])) for i in range(len(u))]
    dims = [0 if u.is_discrete[i] else int(u.n_actions[i]) for i in range(len(u))]
    return layout_features(hists, dims, sizes, rows)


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
) -> dict[str, Any]:
    """Train a prior over ``templates`` on ``scenes`` scenes of universe ``seed`` drawn from them
    (``mix``: the rest of the universe's recipe), check it on scenes of universe ``seed + 1``,
    save it to ``out``; returns its record (held-out accuracy included)."""
    t0 = time.perf_counter()
    mix = replace(mix or Mix(), templates=tuple(templates))
    index = {TEMPLATES.index(t): c for c, t in enumerate(templates)}
    train, val = (generate(n, steps=rows + 1, seed=s, jobs=jobs, mix=mix) for n, s in ((scenes, seed), (max(200, scenes // 10), seed + 1)))
    x, y = torch.from_numpy(universe_features(train, rows, zoom, seed)), torch.tensor([index[int(t)] for t in train.template])
    vx, vy = torch.from_numpy(universe_features(val, rows, zoom, seed + 1)), torch.tensor([index[int(t)] for t in val.template])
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
        "accuracy": accuracy,
    }
    record["seconds"] = time.perf_counter() - t0
    prior.save(out, record)
    return record
