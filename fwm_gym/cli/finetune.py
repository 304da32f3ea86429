"""``fwm-gym finetune``: a LoRA adapter of the embedded LLM, or the pretrained dynamics model adapted, on collected sequences."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np

from fwm_gym.cli.args import progress
from fwm_gym.predict.llm.modes import DEFAULT_MODE, MODES
from fwm_gym.world.worlds import get_world


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The LLM adapter's arguments of the ``finetune`` subcommand."""
    parser.add_argument("--data", type=Path, required=True, help="a fwm-gym collect folder")
    parser.add_argument("--out", type=Path, required=True, help="the adapter folder")
    parser.add_argument("--epochs", type=int, default=3, help="passes over the training sequences (the first whole, later ones from random starts)")
    parser.add_argument("--rank", type=int, default=8, help="LoRA rank (alpha = 2 x rank)")
    parser.add_argument("--lr", type=float, default=3e-4, help="AdamW learning rate")
    parser.add_argument("--m", type=int, default=None, help="reset frames of a window (default: the world spec's history)")
    parser.add_argument("--mode", default=DEFAULT_MODE, choices=sorted(MODES), help="the prompt mode the adapter serves")
    parser.add_argument("--seed", type=int, default=0, help="split, window starts and LoRA initialisation")
    parser.add_argument("--val-frac", type=float, default=0.1, help="share of sequences held out for validation")
    parser.add_argument("--patience", type=int, default=2, help="evaluations without improvement before stopping (0: never)")
    parser.add_argument("--batch", type=int, default=4, help="windows per optimiser step")
    parser.add_argument("--eval-every", type=int, default=0, help="optimiser steps between evaluations (0: each epoch's end)")
    parser.add_argument("--max-frames", type=int, default=None, help="frames per window at most (default: the rest of the sequence)")
    parser.add_argument("--max-sequences", type=int, default=None, help="use only the first N sequences")
    parser.add_argument("--device", default="auto", help="auto (CUDA when available), cpu, cuda, cuda:1, ...")
    parser.add_argument("--dtype", default="auto", choices=["auto", "bfloat16", "float32"], help="of the frozen base weights")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's; 1 on a busy shared CPU)")


def add(sub: Any) -> argparse.ArgumentParser:
    f = sub.add_parser(
        "finetune", help="a LoRA adapter of the embedded LLM (extra: finetune), or the pretrained dynamics model adapted, on collected sequences"
    )
    add_arguments(f)
    f.add_argument(
        "--predictor",
        default="llm",
        choices=["llm", "pretrained", "pretrained-experts"],
        help="what is fine-tuned: the embedded LLM (a LoRA adapter folder), the pretrained dynamics model, or the pretrained expert "
        "under which the data are likeliest (--out: a .pt file)",
    )
    f.add_argument(
        "--weights",
        type=Path,
        default=None,
        help="pretrained: the weights to start from (default: the shipped ones); pretrained-experts: a folder of experts (default: the shipped ones)",
    )
    f.add_argument("--steps", type=int, default=None, help="pretrained: optimiser steps (default: 300)")
    return f


def run(parser: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    if args.predictor in ("pretrained", "pretrained-experts"):
        return _pretrained(parser, args)
    return _llm(args)


def _llm(args: argparse.Namespace) -> int:
    """``fwm-gym finetune`` (``--predictor llm``): a LoRA adapter of the embedded LLM."""
    from fwm_gym.training.finetune import finetune

    result = finetune(
        args.data,
        args.out,
        epochs=args.epochs,
        rank=args.rank,
        lr=args.lr,
        m=args.m,
        mode=args.mode,
        seed=args.seed,
        val_frac=args.val_frac,
        patience=args.patience,
        batch=args.batch,
        eval_every=args.eval_every,
        max_frames=args.max_frames,
        max_sequences=args.max_sequences,
        device=args.device,
        dtype=args.dtype,
        threads=args.threads,
        progress=progress(args),
    )
    t = result.manifest["training"]
    base, best = t["base_val_loss"], t["best_val_loss"]
    val = f"validation loss {base:.4f} -> {best:.4f}" if base is not None and best is not None else "no validation split"
    print(
        f"saved adapter to {result.out}: {t['steps']} steps, {t['train_windows']} windows, {val}; "
        f"{t['train_s']:.0f} s training ({t['s_per_window']:.2f} s/window, {t['tokens_per_s']:.0f} tokens/s), {t['eval_s']:.0f} s validation"
    )
    print(f'use it with predictor_kwargs={{"adapter": "{result.out}", "mode": "{args.mode}"}}')
    return 0


def _pretrained(parser: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    """``fwm-gym finetune --predictor pretrained``: the dynamics model adapted to a collected dataset
    (``--batch``, ``--lr`` left at the LLM's defaults take the adaptation's); ``pretrained-experts``:
    the expert under which the dataset is likeliest, adapted."""
    from fwm_gym.data.dataset import load_dataset
    from fwm_gym.foundation.adapt import AdaptConfig, RealSequences, adapt, likeliest_expert
    from fwm_gym.foundation.model import ModelConfig
    from fwm_gym.predict.learned import dataset_latents

    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    data = load_dataset(args.data, frames=False, limit=args.max_sequences)
    world = get_world(data.config["world"])
    spec = world.world_spec
    latents = dataset_latents(data, spec)
    keep = np.isfinite(latents).all(axis=(1, 2, 3))  # a sequence that never saw an object has no reference
    default = AdaptConfig()
    batch = default.batch if args.batch == parser.get_default("batch") else args.batch
    lr = default.lr if args.lr == parser.get_default("lr") else args.lr
    config = AdaptConfig(steps=args.steps or default.steps, batch=batch, lr=lr, val_frac=args.val_frac, seed=args.seed)
    out = args.out if args.out.suffix == ".pt" else args.out / "dynamics.pt"
    seqs = RealSequences.from_arrays(latents[keep], data.actions[keep], spec.frame_size, ModelConfig().max_objects)
    weights = args.weights
    if args.predictor == "pretrained-experts":
        weights, nll = likeliest_expert(seqs, args.weights)
        ranked = ", ".join(f"{n} {v:.3f}" for n, v in sorted(nll.items(), key=lambda kv: kv[1]))
        print(f"the likeliest expert on {len(seqs)} sequences: {weights.stem} (one-step NLL: {ranked})")
    record = adapt(seqs, out, weights=weights, config=config, world=world.name, progress=progress(args))
    base, best = record["base_val_nll"], record["best_val_nll"]
    val = f"validation NLL {base:.3f} -> {best:.3f}" if base is not None and best is not None else "no validation split"
    print(
        f"wrote {out}: {config.steps} steps on {record['sequences']['train']} sequences in {record['train_seconds']:.0f} s; {val} (use it as pretrained:{out})"
    )
    return 0
