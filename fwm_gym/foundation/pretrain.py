"""``fwm-gym pretrain``: train the dynamics model from scratch on the universe of object worlds.

One seed fixes everything: the universe's scenes (:func:`fwm_gym.foundation.universe.generate`),
the validation scenes (a universe of the next seed), the initialisation and the batches. Each
batch takes windows of ``context`` steps from random scenes at random offsets, and cuts each at
a random step: the rows before the cut are the noisy observed centroids (flagged real), the rows
from the cut on are the exact ones (flagged imagined), as in an imagined rollout, where the
model reads its own smooth predictions after the reset's segmented frames. The target of every
token is the object's exact next position; the loss is the Gaussian negative log-likelihood of
the predicted displacement. The weights are saved with their config and training record as one
``torch.save`` file, loadable by :func:`~fwm_gym.foundation.checkpoint.load_model`; the package ships the file that
``fwm-gym pretrain`` writes with its defaults (:data:`SHIPPED`).
"""

from __future__ import annotations

import json
import logging
import math
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch

from fwm_gym.foundation.checkpoint import SHIPPED, WeightsError, load_model
from fwm_gym.foundation.config import ModelConfig, PretrainConfig
from fwm_gym.foundation.model import MOTION_SCALE, DynamicsTransformer, object_features

__all__ = ["PretrainConfig", "SHIPPED", "WeightsError", "pretrain", "load_model", "training_batch"]

log = logging.getLogger(__name__)


def _action_codes(universe: Any, idx: np.ndarray, offsets: np.ndarray, length: int, config: ModelConfig) -> np.ndarray:
    """``(B, length, A)`` action encodings of windows (see :func:`fwm_gym.foundation.model.action_features`)."""
    t = offsets[:, None] + np.arange(length)[None]
    disc = universe.discrete[idx[:, None], t]
    cont = universe.continuous[idx[:, None], t]
    is_disc = universe.is_discrete[idx][:, None]
    out = np.zeros((len(idx), length, config.action_features), np.float32)
    b, s = np.nonzero(is_disc & (disc >= 0))
    out[b, s, disc[b, s]] = 1.0
    out[b, s, -1] = 1.0
    dims = min(cont.shape[-1], config.max_action_dims)
    out[..., config.max_actions : config.max_actions + dims] = np.where(is_disc[..., None], 0.0, cont[..., :dims])
    return out


def training_batch(
    universe: Any, idx: np.ndarray, rng: np.random.Generator, config: ModelConfig, imagined_fraction: float
) -> dict[str, torch.Tensor]:
    """Windows of ``config.context`` steps of the scenes ``idx`` as model inputs and targets."""
    length = min(config.context, universe.xy.shape[1])
    offsets = rng.integers(0, universe.xy.shape[1] - length + 1, size=len(idx))
    t = offsets[:, None] + np.arange(length)[None]
    noisy = universe.xy[idx[:, None], t].astype(float)
    clean = universe.clean[idx[:, None], t].astype(float)
    cut = np.where(rng.random(len(idx)) < imagined_fraction, rng.integers(1, length, size=len(idx)), length)
    observed = np.arange(length)[None] < cut[:, None]
    xy = np.where(observed[..., None, None], noisy, clean)
    feats, ref, _ = object_features(xy, observed, universe.frame_size[idx])
    target = clean[:, 1:] - ref[:, :-1]
    slots = np.arange(config.max_objects)[None] < universe.n_objects[idx][:, None]
    mask = np.isfinite(target).all(-1) & slots[:, None]
    return {
        "features": torch.from_numpy(feats),
        "actions": torch.from_numpy(_action_codes(universe, idx, offsets, length, config)),
        "slots": torch.from_numpy(slots),
        "times": torch.ones(len(idx), length, dtype=torch.bool),
        "target": torch.from_numpy(np.nan_to_num(target).astype(np.float32)),
        "mask": torch.from_numpy(mask),
    }


def _losses(model: DynamicsTransformer, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(Gaussian NLL, squared error of the mean, squared error of constant velocity) per coordinate."""
    mean, std = model(batch["features"], batch["actions"], batch["slots"], batch["times"])
    mean, std = mean[:, :-1], std[:, :-1]
    y, m = batch["target"], batch["mask"][..., None].expand_as(batch["target"]).float()
    n = m.sum().clamp(min=1)
    nll = ((0.5 * ((y - mean) / std) ** 2 + torch.log(std)) * m).sum() / n
    mse = (((y - mean) ** 2) * m).sum() / n
    cv = batch["features"][:, :-1, :, 5:7] * MOTION_SCALE  # the last motion, px
    cv_mse = (((y - cv) ** 2) * m).sum() / n
    return nll, mse, cv_mse


def _validation(model: DynamicsTransformer, val: Any, config: PretrainConfig) -> dict[str, float]:
    rng = np.random.default_rng(config.seed + 1)
    totals = np.zeros(3)
    model.eval()
    with torch.inference_mode():
        for start in range(0, len(val), 256):
            idx = np.arange(start, min(start + 256, len(val)))
            batch = training_batch(val, idx, rng, config.model, config.imagined_fraction)
            totals += [float(x) * len(idx) for x in _losses(model, batch)]
    model.train()
    nll, mse, cv = totals / len(val)
    return {"val_nll": nll, "val_mse": mse, "val_cv_mse": cv, "val_mse_ratio": mse / max(cv, 1e-12)}


def _universe(n: int, steps: int, seed: int, jobs: int, cache: Path | None, progress: bool) -> Any:
    from fwm_gym.foundation.universe import UniverseBatch, generate

    path = cache / f"universe-s{seed}-n{n}-t{steps}.npz" if cache else None
    if path is not None and path.is_file():
        return UniverseBatch.load(path)
    t0 = time.perf_counter()
    universe = generate(n, steps=steps, seed=seed, jobs=jobs, progress=progress)
    log.info("universe of %d scenes (seed %d) generated in %.0f s", n, seed, time.perf_counter() - t0)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        universe.save(path)
    return universe


def pretrain(
    out: str | Path,
    config: PretrainConfig | None = None,
    device: str = "cpu",
    threads: int | None = None,
    jobs: int = 1,
    progress: bool = True,
    log_every: int = 250,
) -> Path:
    """Train the model from scratch with ``config``; writes ``out/dynamics.pt`` and
    ``out/pretrain.json`` (the record: config, losses, times) and returns the weights' path."""
    config = config or PretrainConfig()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if threads:
        torch.set_num_threads(threads)
    t0 = time.perf_counter()
    universe = _universe(config.scenes, config.scene_steps, config.seed, jobs, out, progress)
    val = _universe(config.val_scenes, config.scene_steps, config.seed + 1, jobs, out, progress)
    t_data = time.perf_counter() - t0
    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    model = DynamicsTransformer(config.model).to(device)
    opt = torch.optim.AdamW(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    warm = max(1, config.steps // 20)

    def rate(step: int) -> float:
        if step < warm:
            return (step + 1) / warm
        return 0.5 * (1 + math.cos(math.pi * (step - warm) / max(1, config.steps - warm)))

    sched = torch.optim.lr_scheduler.LambdaLR(opt, rate)
    from tqdm.auto import trange

    record: list[dict[str, float]] = []
    running = 0.0
    t1 = time.perf_counter()
    for step in trange(config.steps, desc="pretrain", disable=not progress):
        idx = rng.integers(0, len(universe), size=config.batch)
        batch = {k: v.to(device) for k, v in training_batch(universe, idx, rng, config.model, config.imagined_fraction).items()}
        nll, _, _ = _losses(model, batch)
        opt.zero_grad(set_to_none=True)
        nll.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        sched.step()
        running += float(nll.detach())
        if (step + 1) % log_every == 0 or step + 1 == config.steps:
            entry = {"step": step + 1, "train_nll": running / (log_every if (step + 1) % log_every == 0 else (step + 1) % log_every)}
            running = 0.0
            if (step + 1) % (4 * log_every) == 0 or step + 1 == config.steps:
                entry.update(_validation(model.cpu(), val, config))
                model.to(device)
            entry["seconds"] = time.perf_counter() - t1
            record.append(entry)
            log.info("pretrain %s", json.dumps(entry))
    model = model.cpu().eval()
    path = out / "dynamics.pt"
    meta = {
        "recipe": asdict(config),
        "device": device,
        "data_seconds": t_data,
        "train_seconds": time.perf_counter() - t1,
        "final": record[-1] if record else {},
        "torch": torch.__version__,
    }
    meta = json.loads(json.dumps(meta, default=float))  # plain floats: the file loads with weights_only=True
    torch.save({"format": 1, "config": config.model.to_dict(), "state_dict": model.state_dict(), "meta": meta}, path)
    (out / "pretrain.json").write_text(json.dumps({**meta, "log": record}, indent=1, default=float))
    return path
