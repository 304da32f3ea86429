"""``fwm-gym pretrain``: the foundation dynamics model trained from scratch on the universe of simulated worlds."""

from __future__ import annotations

import argparse
import json
import shutil
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

from fwm_gym.cli.args import progress
from fwm_gym.foundation.config import ModelConfig, PretrainConfig

PRIOR_LATER = 20
"""The shipped prior's ``later`` (:func:`~fwm_gym.foundation.prior_training.train_prior`): chosen on the tuning starts (stop 50)."""


def add(sub: Any) -> argparse.ArgumentParser:
    p = sub.add_parser("pretrain", help="train the foundation dynamics model from scratch on the universe of simulated object worlds")
    add_arguments(p)
    return p


def add_arguments(p: argparse.ArgumentParser) -> None:
    """``fwm-gym pretrain``'s options."""
    d = PretrainConfig()
    p.add_argument("--out", type=Path, required=True, help="folder for dynamics.pt, pretrain.json and the generated universe")
    p.add_argument("--seed", type=int, default=d.seed, help="the one seed (universe, initialisation, batches)")
    p.add_argument("--scenes", type=int, default=d.scenes, help="training scenes of the universe")
    p.add_argument("--steps", type=int, default=d.steps, help="optimiser steps of the teacher-forced phase (0: none, with --init)")
    p.add_argument("--batch", type=int, default=d.batch, help="windows per step")
    p.add_argument("--lr", type=float, default=d.lr, help="peak learning rate")
    p.add_argument("--canonical", type=float, default=d.canonical, help="share of discrete scenes whose indices keep their template's order")
    p.add_argument(
        "--policies",
        default=",".join(f"{w:g}" for w in d.policies),
        help="weights of the universe's uniform, held, sticky and feedback policies, comma-separated",
    )
    p.add_argument("--jitter", type=float, default=d.jitter, help="the universe's largest observation noise, px")
    p.add_argument("--drift", type=float, default=d.drift, help="the universe's largest drift of an observed centroid, px a step (0: none)")
    p.add_argument("--templates", default="", help="only these scene templates, comma-separated (default: all)")
    p.add_argument(
        "--experts",
        action="store_true",
        help="one model per template (of --templates, default all), each on that template's scenes alone, into OUT/TEMPLATE/; "
        "OUT/experts/TEMPLATE.pt are their weights, and OUT/experts/prior.pt a classifier of the template from a history "
        "over every expert there: the folder pretrained-experts:OUT/experts reads",
    )
    p.add_argument("--prior-scenes", type=int, default=100_000, help="universe scenes the experts' template prior trains on")
    p.add_argument(
        "--prior-later",
        type=int,
        default=PRIOR_LATER,
        help="the prior reads each scene's 4 rows from a step drawn in [0, N], as a real episode is met at any moment (0: its first rows)",
    )
    p.add_argument("--rollout-steps", type=int, default=d.rollout_steps, help="optimiser steps of the open-loop phase (0: none)")
    p.add_argument("--rollout-lr", type=float, default=d.rollout_lr, help="the open-loop phase's peak learning rate")
    p.add_argument("--init", type=Path, default=None, help="start from these weights (of the same shape) instead of a fresh initialisation")
    p.add_argument("--branches", type=int, default=d.branches, help="steps of each scene also stepped under every other action, trained on (0: none)")
    p.add_argument("--branch-weight", type=float, default=d.branch_weight, help="the weight of the branches' relative effect error")
    p.add_argument("--d-model", type=int, default=d.model.d_model, help="token width")
    p.add_argument("--layers", type=int, default=d.model.layers, help="transformer blocks")
    p.add_argument("--action-head", action="store_true", default=d.model.action_head, help="the head gives each object a gain per action feature")
    p.add_argument(
        "--action-fit", action="store_true", default=d.model.action_fit, help="every row also reads an in-context fit of the actions' effects"
    )
    p.add_argument("--device", default="cpu", help="torch device (cuda where a GPU is lent)")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    p.add_argument("--jobs", type=int, default=1, help="processes generating the universe")


def run(parser: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    """``fwm-gym pretrain`` on parsed arguments."""
    for name in ("scenes", "batch", "d_model", "layers", "jobs"):
        if getattr(args, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')}: expected an integer >= 1, got {getattr(args, name)}")
    for name in ("steps", "rollout_steps", "branches", "prior_later"):
        if getattr(args, name) < 0:
            raise ValueError(f"--{name.replace('_', '-')}: expected an integer >= 0, got {getattr(args, name)}")
    if args.steps == 0 and (args.init is None or args.rollout_steps == 0):
        raise ValueError("--steps 0 trains nothing unless --init gives weights and --rollout-steps is above 0")
    model = ModelConfig(d_model=args.d_model, layers=args.layers, action_head=args.action_head, action_fit=args.action_fit)
    try:
        policies = tuple(float(w) for w in args.policies.split(","))
    except ValueError:
        raise ValueError(f"--policies: expected 4 comma-separated numbers, got {args.policies!r}") from None
    if len(policies) != 4:
        raise ValueError(f"--policies: expected 4 comma-separated numbers, got {args.policies!r}")
    from fwm_gym.foundation.scene_kit import Mix
    from fwm_gym.foundation.universe import template_shares

    templates = tuple(t.strip() for t in args.templates.split(",") if t.strip())
    template_shares(templates)  # checks the names, and the ranges below, before the universe is drawn
    Mix(args.canonical, policies, args.jitter, templates, args.drift)
    config = PretrainConfig(
        scenes=args.scenes,
        canonical=args.canonical,
        policies=policies,
        jitter=args.jitter,
        drift=args.drift,
        templates=templates,
        steps=args.steps,
        batch=args.batch,
        lr=args.lr,
        rollout_steps=args.rollout_steps,
        rollout_lr=args.rollout_lr,
        branches=args.branches,
        branch_weight=args.branch_weight,
        seed=args.seed,
        model=model,
    )
    if not args.experts:
        _train(args, config, Path(args.out))
        return 0
    from fwm_gym.foundation.prior_training import train_prior
    from fwm_gym.foundation.scenes import TEMPLATES
    from fwm_gym.predict.experts import PRIOR

    folder = Path(args.out) / "experts"
    folder.mkdir(parents=True, exist_ok=True)
    for template in templates or TEMPLATES:  # the same recipe and seed for each, on its template alone
        path = _train(args, replace(config, templates=(template,)), Path(args.out) / template)
        shutil.copyfile(path, folder / f"{template}.pt")
    # the prior over every expert in the folder (those of earlier runs into it too), on universe seeds seed + 2 and seed + 3
    names = sorted(f.stem for f in folder.glob("*.pt") if f.name != PRIOR)
    mix = Mix(args.canonical, policies, args.jitter, drift=args.drift)
    record = train_prior(
        folder / PRIOR, names, args.prior_scenes, rows=4, seed=args.seed + 2, mix=mix, jobs=args.jobs, zoom=(0.5, 1.0), later=args.prior_later
    )
    print(f"the template prior over {', '.join(names)}: held-out accuracy {record['accuracy']:.3f}; pretrained-experts:{folder}")
    return 0


def _train(args: argparse.Namespace, config: PretrainConfig, out: Path) -> Path:
    """One ``pretrain`` run into ``out``, its validation figures printed."""
    from fwm_gym.foundation.pretrain import pretrain

    t0 = time.perf_counter()
    path = pretrain(out, config, device=args.device, threads=args.threads, jobs=args.jobs, progress=progress(args), init=args.init)
    final = json.loads((out / "pretrain.json").read_text())["final"]
    ratio, rollout = final.get("val_mse_ratio", float("nan")), final.get("val_rollout_ratio", float("nan"))
    print(
        f"wrote {path} in {time.perf_counter() - t0:.0f} s; validation / constant velocity's: one-step MSE {ratio:.3f}, open-loop error {rollout:.3f}"
    )
    return Path(path)
