"""Which expert do a world's real frames choose: the prior's four rows, or their one-step evidence?

For each world of ``--worlds``, ``--sequences`` sequences of ``--frames`` frames of the world's
noisy controller are collected (``fwm_gym.experiments.data.collect``, seed ``--seed``: 0 is the
collect default, no benchmark's starts) and segmented. Then, per world:

* ``prior (4 rows)``: how often :class:`~fwm_gym.predict.experts.ExpertsPredictor`'s choice from
  a sequence's first four rows (the template prior) names each expert;
* ``likeliest (all)``: :func:`~fwm_gym.foundation.adapt.likeliest_expert` over all the
  sequences (the expert ``fwm-gym finetune --predictor pretrained-experts`` adapts), with its
  NLL and the runner-up's;
* ``observe, evidence W``: how often the expert of :meth:`ExpertsPredictor.observe` on a
  sequence's last 32 rows (the prior's log-probability less ``W`` times the experts' NLL) names
  each expert, for each ``W`` of ``--evidence``.

One markdown table goes to stdout and to ``--out``.

    python benchmarks/bench_evidence.py --out docs/lab/pretrained/experts/evidence_collected.md
"""

from __future__ import annotations

import argparse
import collections
import os
import tempfile
from pathlib import Path

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import numpy as np
import torch

from fwm_gym.data.dataset import load_dataset
from fwm_gym.experiments.data import collect
from fwm_gym.experiments.fidelity_report import cpu_line
from fwm_gym.foundation.adapt import RealSequences, likeliest_expert
from fwm_gym.predict.base import PredictionRequest
from fwm_gym.predict.experts import ExpertsPredictor
from fwm_gym.predict.learned import dataset_latents
from fwm_gym.world.worlds import get_world


def _counts(names: list[str]) -> str:
    return ", ".join(f"{n} {c}" for n, c in collections.Counter(names).most_common(2))


def world_row(name: str, sequences: int, frames: int, seed: int, weights: list[float], folder: Path) -> list[str]:
    """The table's cells for one world."""
    spec = get_world(name).world_spec
    collect(name, sequences, m=4, k=frames - 4, out=folder / name, seed=seed, progress=False)
    data = load_dataset(folder / name, frames=False)
    lat = dataset_latents(data, spec)
    keep = np.flatnonzero(np.isfinite(lat).all(axis=(1, 2, 3)))
    p = ExpertsPredictor(spec)
    prior, observed = [], {w: [] for w in weights}
    for i in keep:
        xy, acts = lat[i], [int(a) for a in data.actions[i]]
        four = PredictionRequest(spec.object_names, xy[:4], acts[:4], spec.frame_size, observed=4)
        prior.append(p.names[int(p.choose([four])[0][0])])
        start = max(0, len(xy) - p.context)
        real = PredictionRequest(spec.object_names, xy[start:], acts[start:], spec.frame_size, observed=len(xy) - start)
        logp, nll = p.log_prior([real])[0], p.nll([real])[0]  # observe's two terms, once for every weight
        for w in weights:
            observed[w].append(p.names[int(np.argmax(logp - w * nll))])
    best, nll_all = likeliest_expert(RealSequences.from_arrays(lat[keep], data.actions[keep], spec.frame_size, 4))
    ranked = sorted(nll_all.items(), key=lambda kv: kv[1])
    cells = [name, str(len(keep)), _counts(prior), f"{best.stem} ({ranked[0][1]:.2f}; {ranked[1][0]} {ranked[1][1]:.2f})"]
    return cells + [_counts(observed[w]) for w in weights]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--worlds", default="cartpole,gym_cartpole,lunar_lander,gym_lunar_lander,robot", help="comma-separated worlds")
    parser.add_argument("--sequences", type=int, default=20, help="sequences per world")
    parser.add_argument("--frames", type=int, default=38, help="frames per sequence (at least the experts' context, 32, is best)")
    parser.add_argument("--seed", type=int, default=0, help="collect's seed")
    parser.add_argument("--evidence", default="0,0.03,1", help="comma-separated weights of the NLL beside the prior in observe")
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--out", default=None, help="also write the table here (markdown)")
    args = parser.parse_args()
    if args.frames < 6:
        parser.error("--frames must be >= 6")
    torch.set_num_threads(args.threads)
    weights = [float(w) for w in args.evidence.split(",")]
    head = ["world", "sequences", "prior (4 rows)", "likeliest (all): NLL; runner-up", *(f"observe, evidence {w:g}" for w in weights)]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.worlds.split(","):
            lines.append("| " + " | ".join(world_row(name, args.sequences, args.frames, args.seed, weights, Path(tmp))) + " |")
            print(lines[-1], flush=True)
    text = (
        f"# Which expert a world's real frames choose\n\n{cpu_line()}, torch {torch.__version__}, "
        f"{args.threads} thread(s); `python benchmarks/bench_evidence.py --sequences {args.sequences} --frames {args.frames} "
        f"--seed {args.seed} --evidence {args.evidence}`\n\n" + "\n".join(lines) + "\n"
    )
    if args.out:
        Path(args.out).write_text(text)
    print(text)


if __name__ == "__main__":
    main()
