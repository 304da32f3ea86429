"""``fwm-gym train``: a centroid MLP or LSTM baseline, or the VAE world model, from a collected dataset."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from fwm_gym.cli.args import int_at_least, progress
from fwm_gym.world.worlds import get_world


def add(sub: Any) -> argparse.ArgumentParser:
    t = sub.add_parser("train", help="train a centroid MLP or LSTM baseline (or the VAE world model) from a collected dataset")
    t.add_argument("--kind", required=True, choices=["mlp", "lstm", "vae"], help="vae: the VAE + MDN-LSTM world model and its CNN safety evaluator")
    t.add_argument("--data", type=Path, required=True, help="dataset folder written by fwm-gym collect")
    t.add_argument("--m", type=int_at_least(1), required=True, help="history length the model is trained for")
    t.add_argument("--epochs", type=int_at_least(1), default=30, help="training epochs")
    t.add_argument("--seed", type=int, default=0, help="seed of the weights' initialisation and the batches")
    t.add_argument(
        "--rollout",
        type=int_at_least(0),
        default=0,
        help="mlp, lstm: after the one-step epochs, train on the model's own rollouts of this many steps (0: off)",
    )
    t.add_argument("--rollout-epochs", type=int_at_least(1), default=30, help="mlp, lstm: epochs of the --rollout phase")
    t.add_argument("--out", type=Path, required=True, help="file for the trained weights")
    t.add_argument("--log-dir", default=None, help="TensorBoard folder")
    t.add_argument("--max-sequences", type=int_at_least(1), default=500, help="vae: sequences whose frames are loaded")
    return t


def run(parser: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    from fwm_gym.experiments.data import load_dataset
    from fwm_gym.predict.learned import save_baseline, train_baseline

    # The centroid baselines train on the recorded latents (no frames loaded); the VAE on the
    # frames of the first --max-sequences sequences.
    data = load_dataset(args.data, m=args.m, k=1, frames=args.kind == "vae", limit=args.max_sequences if args.kind == "vae" else None)
    spec = get_world(data.config["world"]).world_spec
    args.out.parent.mkdir(parents=True, exist_ok=True)
    if args.kind == "vae":
        from fwm_gym.experiments.world_model import save_world_model, train_world_model

        # Refuses (VAEReconstructionError, a ValueError) to return a model that loses an object.
        model = train_world_model(
            data, spec.frame_size, epochs=args.epochs, seed=args.seed, log_dir=args.log_dir, world_spec=spec, progress=progress(args)
        )
        for name, check in model.report["objects"].items():
            print(
                f"held-out reconstruction: {name} found in {check['found']:.0%} of {model.report['held_out_frames']} frames, centroid error {check['centroid_error_px']:.2f} px"
            )
        save_world_model(model, args.out)
    else:
        baseline = train_baseline(
            args.kind,
            data,
            spec,
            args.m,
            epochs=args.epochs,
            seed=args.seed,
            log_dir=args.log_dir,
            progress=progress(args),
            rollout=args.rollout,
            rollout_epochs=args.rollout_epochs,
        )
        save_baseline(baseline, args.out)
    print(f"saved {args.kind} (m={args.m}) to {args.out}")
    return 0
