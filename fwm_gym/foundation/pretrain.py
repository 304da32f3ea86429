"""``fwm-gym pretrain``: train the dynamics model from scratch on the universe of object worlds.

One seed fixes everything: the universe's scenes (:func:`fwm_gym.foundation.universe.generate`),
the validation scenes (a universe of the next seed), the initialisation and the batches. Two
phases: teacher-forced one-step training (:func:`~fwm_gym.foundation.batches.training_batch`,
the Gaussian negative log-likelihood of every token's next displacement), then open-loop
training (:mod:`fwm_gym.foundation.rollout_loss`: the model's own rollouts from a few noisy
rows, on the scenes' actions, with the teacher-forced loss beside it so that the predicted
spread stays calibrated). Where the universe has counterfactual branches
(``PretrainConfig.branches``), the teacher-forced phase also trains on them
(:func:`~fwm_gym.foundation.batches.branch_losses`): an action's effect on one step is a sliver
of the one-step loss, but the branches give it exactly, from one state. The weights
are saved with their config and training record as one ``torch.save`` file, loadable by
:func:`~fwm_gym.foundation.checkpoint.load_model`; the package ships the file that
``fwm-gym pretrain`` writes with its defaults (:data:`SHIPPED`).
"""

from __future__ import annotations

import json
import logging
import math
import time
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from fwm_gym.foundation.batches import branch_batch, branch_losses, teacher_forced_losses, training_batch
from fwm_gym.foundation.checkpoint import SHIPPED, WeightsError, load_model
from fwm_gym.foundation.config import PretrainConfig
from fwm_gym.foundation.model import DynamicsTransformer
from fwm_gym.foundation.rollout_loss import rollout_batch, rollout_losses

__all__ = ["PretrainConfig", "SHIPPED", "WeightsError", "pretrain", "load_model", "training_batch"]

log = logging.getLogger(__name__)


def _validation(model: DynamicsTransformer, val: Any, config: PretrainConfig) -> dict[str, float]:
    rng = np.random.default_rng(config.seed + 1)
    totals = np.zeros(3)
    model.eval()
    with torch.inference_mode():
        for start in range(0, len(val), 256):
            idx = np.arange(start, min(start + 256, len(val)))
            batch = training_batch(val, idx, rng, config.model, config.imagined_fraction)
            totals += [float(x) * len(idx) for x in teacher_forced_losses(model, batch)]
        branch = _branch_validation(model, val, config, rng)
    model.train()
    nll, mse, cv = totals / len(val)
    return {"val_nll": nll, "val_mse": mse, "val_cv_mse": cv, "val_mse_ratio": mse / max(cv, 1e-12), **branch}


def _branch_validation(model: DynamicsTransformer, val: Any, config: PretrainConfig, rng: np.random.Generator) -> dict[str, float]:
    """The relative error of the predicted action effects on the validation branches (8 rows of
    history), an action-blind model's and their ratio (1: blind), where the universe has them."""
    if not val.branch_t.shape[1]:
        return {}
    totals, n = np.zeros(2), 0
    for start in range(0, len(val), 256):
        idx = np.arange(start, min(start + 256, len(val)))
        batch = branch_batch(val, idx, rng, config.model, config.imagined_fraction, 8)
        if batch is not None:
            groups = int(batch["group"].max()) + 1
            totals += [float(x) * groups for x in branch_losses(model, batch)[1:]]
            n += groups
    effect, blind = totals / max(n, 1)
    return {"val_branch": effect, "val_branch_blind": blind, "val_branch_ratio": effect / max(blind, 1e-12)}


def _universe(n: int, steps: int, seed: int, jobs: int, cache: Path | None, progress: bool, config: PretrainConfig) -> Any:
    from fwm_gym.foundation.universe import Mix, UniverseBatch, generate

    mix = Mix(config.canonical, config.policies, config.jitter, tuple(config.templates), config.drift)
    tag = (
        ""
        if (mix.canonical, mix.policies) == (Mix().canonical, Mix().policies)
        else f"-c{mix.canonical:g}-p{'_'.join(f'{w:g}' for w in mix.policies)}"
    )
    tag += f"-j{mix.jitter:g}" if mix.jitter != Mix().jitter else ""
    tag += f"-d{mix.drift:g}" if mix.drift else ""
    tag += f"-b{config.branches}" if config.branches else ""
    tag += f"-T{'_'.join(mix.templates)}" if mix.templates else ""
    path = cache / f"universe-s{seed}-n{n}-t{steps}{tag}.npz" if cache else None
    if path is not None and path.is_file():
        return UniverseBatch.load(path)
    t0 = time.perf_counter()
    universe = generate(n, steps=steps, seed=seed, jobs=jobs, progress=progress, mix=mix, branches=config.branches)
    log.info("universe of %d scenes (seed %d) generated in %.0f s", n, seed, time.perf_counter() - t0)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        universe.save(path)
    return universe


def _cosine(steps: int) -> Any:
    """Linear warm-up over the first 5% of ``steps``, then cosine decay to 0."""
    warm = max(1, steps // 20)

    def rate(step: int) -> float:
        if step < warm:
            return (step + 1) / warm
        return 0.5 * (1 + math.cos(math.pi * (step - warm) / max(1, steps - warm)))

    return rate


def _rollout_validation(model: DynamicsTransformer, val: Any, config: PretrainConfig) -> dict[str, float]:
    """The open-loop error on the validation scenes (``m`` = 4 observed rows) against constant velocity's."""
    rng = np.random.default_rng(config.seed + 2)
    totals = np.zeros(2)
    model.eval()
    with torch.inference_mode():
        for start in range(0, len(val), 250):
            idx = np.arange(start, min(start + 250, len(val)))
            losses = rollout_losses(model, rollout_batch(val, idx, rng, config.model, 4, config.rollout_horizon))
            totals += [float(losses["model"]) * len(idx), float(losses["constant_velocity"]) * len(idx)]
    model.train()
    err, cv = totals / len(val)
    return {"val_rollout": err, "val_rollout_cv": cv, "val_rollout_ratio": err / max(cv, 1e-12)}


def _phase(
    name: str,
    model: DynamicsTransformer,
    steps: int,
    lr: float,
    loss: Any,
    validate: Any,
    config: PretrainConfig,
    device: str,
    progress: bool,
    log_every: int,
) -> list[dict[str, float]]:
    """``steps`` optimiser steps of ``loss()`` (AdamW, warm-up and cosine); the record of losses,
    with ``validate()`` every ``4 * log_every`` steps and at the end."""
    from tqdm.auto import trange

    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=config.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, _cosine(steps))
    record: list[dict[str, float]] = []
    running = 0.0
    t1 = time.perf_counter()
    for step in trange(steps, desc=name, disable=not progress):
        value = loss()
        opt.zero_grad(set_to_none=True)
        value.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        sched.step()
        running += float(value.detach())
        if (step + 1) % log_every == 0 or step + 1 == steps:
            entry = {"phase": name, "step": step + 1, "train_loss": running / (log_every if (step + 1) % log_every == 0 else (step + 1) % log_every)}
            running = 0.0
            if (step + 1) % (4 * log_every) == 0 or step + 1 == steps:
                entry.update(validate(model.cpu()))
                model.to(device)
            entry["seconds"] = time.perf_counter() - t1
            record.append(entry)
            log.info("pretrain %s", json.dumps(entry))
    return record


_ADDED = {"action_fit": ("fit_in.", "fit_gate."), "action_head": ()}  # what a model can gain, zero at first


def _initial(init: str | Path, config: PretrainConfig) -> DynamicsTransformer:
    """The weights at ``init`` in the recipe's model: the same shape, or the same without some of
    :data:`_ADDED`, which then start at zero (the model computes what it did): the action fit's
    inputs, or the action head's gains (the head's further outputs)."""
    start, _ = load_model(init)
    if start.config == config.model:
        return start
    gained = [flag for flag in _ADDED if getattr(config.model, flag) and not getattr(start.config, flag)]
    if replace(start.config, **{flag: True for flag in gained}) != config.model:
        raise ValueError(f"--init {init}: its model {start.config} is not the recipe's {config.model}")
    model = DynamicsTransformer(config.model)
    state = start.state_dict()
    if "action_head" in gained:  # the gains' rows of the head start at zero, as a fresh head's do
        for name in ("head.weight", "head.bias"):
            grown = torch.zeros_like(model.state_dict()[name])
            grown[: len(state[name])] = state[name]  # the start's rows: mean and spread of x and y
            state[name] = grown
    missing, unexpected = model.load_state_dict(state, strict=False)
    assert not unexpected and all(k.startswith(sum((_ADDED[f] for f in gained), ())) for k in missing), (missing, unexpected)
    return model


def pretrain(
    out: str | Path,
    config: PretrainConfig | None = None,
    device: str = "cpu",
    threads: int | None = None,
    jobs: int = 1,
    progress: bool = True,
    log_every: int = 250,
    init: str | Path | None = None,
) -> Path:
    """Train the model with ``config``; writes ``out/dynamics.pt`` and ``out/pretrain.json``
    (the record: config, losses, times) and returns the weights' path.

    ``init``: weights to start from instead of a fresh initialisation (of the same shape; the
    record names them); both phases then run as configured (``steps = 0``: the open-loop phase
    only).
    """
    config = config or PretrainConfig()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if threads:
        torch.set_num_threads(threads)
    t0 = time.perf_counter()
    universe = _universe(config.scenes, config.scene_steps, config.seed, jobs, out, progress, config)
    val = _universe(config.val_scenes, config.scene_steps, config.seed + 1, jobs, out, progress, config)
    t_data = time.perf_counter() - t0
    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    t1 = time.perf_counter()
    record: list[dict[str, float]] = []
    both = lambda m: {**_validation(m, val, config), **_rollout_validation(m, val, config)}  # noqa: E731

    def one_step() -> torch.Tensor:
        idx = rng.integers(0, len(universe), size=config.batch)
        batch = {k: v.to(device) for k, v in training_batch(universe, idx, rng, config.model, config.imagined_fraction).items()}
        loss = teacher_forced_losses(model, batch)[0]
        if config.branches:
            idx = rng.integers(0, len(universe), size=config.branch_scenes)
            length = int(rng.integers(config.branch_length[0], config.branch_length[1] + 1))
            branches = branch_batch(universe, idx, rng, config.model, config.imagined_fraction, length)
            if branches is not None:
                nll, effect, _ = branch_losses(model, {k: v.to(device) for k, v in branches.items()})
                loss = loss + nll + config.branch_weight * effect
        return loss

    if init is None:
        model = DynamicsTransformer(config.model).to(device)
    else:
        model = _initial(init, config)
    model = model.to(device).train()
    if config.steps:
        record += _phase("teacher", model, config.steps, config.lr, one_step, both, config, device, progress, log_every)
    lo, hi = config.rollout_observed

    def open_loop() -> torch.Tensor:
        idx = rng.integers(0, len(universe), size=config.batch)
        m = int(rng.integers(lo, hi + 1))
        batch = {k: v.to(device) for k, v in rollout_batch(universe, idx, rng, config.model, m, config.rollout_horizon).items()}
        return one_step() + config.rollout_weight * rollout_losses(model, batch)["model"]

    if config.rollout_steps:
        record += _phase("open-loop", model, config.rollout_steps, config.rollout_lr, open_loop, both, config, device, progress, log_every)
    model = model.cpu().eval()
    path = out / "dynamics.pt"
    meta = {
        "recipe": asdict(config),
        "init": None if init is None else str(init),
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
