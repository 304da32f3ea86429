"""A shield that adapts the pretrained model on its own episodes (``benchmarks/bench_shield.py
--adapt-after``): which weights it adapts, on what, and when.

The row starts zero-shot; after each episode count of its schedule the model is adapted
(:func:`fwm_gym.foundation.adapt.adapt`, from the zero-shot weights each time) on every real
episode the shield has run so far (:meth:`fwm_gym.gym.episode.EpisodeRecord.recorded`, cut by
:meth:`~fwm_gym.foundation.adapt.RealSequences.from_episodes`). Of the experts, the one adapted
is the one under which those episodes are likeliest
(:func:`~fwm_gym.foundation.adapt.likeliest_expert`). On the cart pole this did not make the
shield safer (the pretrained model's lab page, stop 47).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from fwm_gym.foundation.adapt import AdaptConfig, RealSequences, adapt, likeliest_expert
from fwm_gym.foundation.model import ModelConfig
from fwm_gym.gym.shield import SafetyShield
from fwm_gym.predict import Predictor, make_predictor
from fwm_gym.predict.experts import ExpertsPredictor
from fwm_gym.predict.pretrained import PretrainedPredictor
from fwm_gym.world.worlds import World

__all__ = ["Learning"]


class Learning:
    """The shield's own adaptation (``--adapt-after``): which weights it adapts, on what, when.

    Args:
        world: the world.
        predictor: the row's zero-shot ``pretrained`` or ``pretrained-experts`` predictor.
        after: the episode counts after which the model is adapted.
        steps: optimiser steps of each adaptation.
        length: frames per window cut from the episodes.
        folder: where the adapted weights are written.
    """

    def __init__(self, world: World, predictor: Predictor, after: list[int], steps: int, length: int, folder: Path):
        if not isinstance(predictor, (PretrainedPredictor, ExpertsPredictor)):
            raise ValueError(f"--adapt-after adapts a pretrained model, not {type(predictor).__name__}")
        self.world, self.zero_shot, self.after, self.steps, self.length, self.folder = world, predictor, set(after), steps, length, folder
        self.episodes: list[tuple[np.ndarray, list[Any]]] = []
        self.votes: dict[str, int] = {}
        self.log: list[dict[str, Any]] = []

    def stepped(self, shield: SafetyShield) -> None:
        """After a real step: for the experts, count the expert the step's rollouts chose."""
        if isinstance(shield.predictor, ExpertsPredictor) and shield.predictor.chosen:
            names = list(shield.predictor.chosen.values())
            name = max(names, key=names.count)
            self.votes[name] = self.votes.get(name, 0) + 1

    def seen(self, shield: SafetyShield) -> None:
        """Keep the episode the shield has just run."""
        self.episodes.append(shield.episode.recorded())

    def base(self, seqs: RealSequences) -> tuple[str, Path | None, dict[str, float]]:
        """The weights adapted: the zero-shot model's, or of the experts the one under which the
        episodes seen so far are likeliest (their windows' teacher-forced NLL, also returned)."""
        p = self.zero_shot
        if isinstance(p, ExpertsPredictor):
            best, nll = likeliest_expert(seqs, p.files)
            return best.stem, best, {n: round(v, 3) for n, v in nll.items()}
        assert isinstance(p, PretrainedPredictor)
        return Path(p.weights).stem, None if p.weights == "shipped" else Path(p.weights), {}

    def maybe_adapt(self, done: int) -> Predictor | None:
        """After ``done`` episodes: the adapted predictor where the schedule says so, else ``None``."""
        if done not in self.after:
            return None
        spec = self.world.world_spec
        seqs = RealSequences.from_episodes(self.episodes, self.length, spec.frame_size, ModelConfig().max_objects)
        name, weights, nll = self.base(seqs)
        out = self.folder / f"adapted_{self.world.name}_{name}_after{done}.pt"
        record = adapt(seqs, out, weights=weights, config=AdaptConfig(steps=self.steps), world=self.world.name, progress=False)
        self.log.append({"after": done, "base": name, "votes": dict(self.votes), "nll": nll, "windows": len(seqs), "seconds": round(record["train_seconds"], 1),
                         "val_nll": [record["base_val_nll"], record["best_val_nll"]]})  # fmt: skip
        print(f"  adapted {name} after {done} episodes on {len(seqs)} windows in {record['train_seconds']:.0f} s", flush=True)
        return make_predictor(f"pretrained:{out}", spec)
