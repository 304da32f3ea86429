"""Which expert ``pretrained-experts`` chooses: on held-out universe scenes (against the template
each scene was drawn from) and on the real worlds' fidelity starts (from their reset frames).

The error of the choices is the fidelity benchmark's business (``fwm-gym fidelity
--predictors pretrained-experts,...``); this says whether the history tells the experts apart.

    python benchmarks/bench_experts.py --scenes 300 --history 4 --worlds cartpole,gym_cartpole,lunar_lander,gym_lunar_lander,robot \
        --starts 20 --seed 20000 [--experts FOLDER]
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import json

from fwm_gym.experiments.fidelity_starts import record_starts
from fwm_gym.experiments.open_loop import open_loop
from fwm_gym.foundation.scenes import TEMPLATES
from fwm_gym.foundation.universe import Mix, generate, scene_requests
from fwm_gym.predict.base import Prediction, PredictionRequest
from fwm_gym.predict.experts import ExpertsPredictor


class _Recording(ExpertsPredictor):
    """The experts predictor, noting the expert of every choice it makes."""

    picks: list[str]

    def predict(self, requests: list[PredictionRequest]) -> list[Prediction]:  # type: ignore[override]
        out = super().predict(requests)
        self.picks.extend(p.stats["expert"] for p in out if "choice" in p.stats)
        return out


def universe_table(p: ExpertsPredictor, n: int, seed: int, history: int) -> dict[str, dict[str, int]]:
    """Template -> chosen expert -> count, over ``n`` scenes of universe ``seed`` (noisy rows) drawn
    from the experts' templates at their shares."""
    u = generate(n, steps=history + 1, seed=seed, mix=Mix(templates=tuple(p.names)))
    table: dict[str, collections.Counter[str]] = collections.defaultdict(collections.Counter)
    reqs = scene_requests(u, history)
    picks, _ = p.choose(reqs)
    for i, e in enumerate(picks):
        table[TEMPLATES[int(u.template[i])]][p.names[int(e)]] += 1
    return {t: dict(c) for t, c in sorted(table.items())}


def world_table(p: _Recording, worlds: list[str], policies: list[str], n: int, seed: int, m: int) -> dict[str, dict[str, int]]:
    out = {}
    for world in worlds:
        for policy in policies:
            starts = record_starts(world, policy, n, m, 30, seed, cache="runs/fidelity_cache")
            p.picks = []
            open_loop(dataclasses.replace(starts, k=1), p)
            out[f"{world}/{policy}"] = dict(collections.Counter(p.picks))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--experts", default=None, help="a folder of expert weights (default: the shipped experts)")
    ap.add_argument("--scenes", type=int, default=300)
    ap.add_argument("--universe-seed", type=int, default=8, help="held out: pretraining uses 0-4")
    ap.add_argument("--history", type=int, default=4)
    ap.add_argument("--worlds", default="cartpole,gym_cartpole,lunar_lander,gym_lunar_lander,robot")
    ap.add_argument("--policies", default="random,controller")
    ap.add_argument("--starts", type=int, default=20)
    ap.add_argument("--seed", type=int, default=20000)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    p = _Recording(weights=args.experts, threads=1)
    p.picks = []
    result: dict[str, object] = {"experts": p.names}
    if args.scenes:
        result["universe"] = universe_table(p, args.scenes, args.universe_seed, args.history)
        print("universe (template: chosen expert counts)")
        for t, c in result["universe"].items():  # type: ignore[union-attr]
            right = c.get(t, 0)
            print(f"  {t:16s} {right}/{sum(c.values())} right  {c}")
    if args.starts:
        result["worlds"] = world_table(p, [w for w in args.worlds.split(",") if w], args.policies.split(","), args.starts, args.seed, args.history)
        print("worlds (chosen expert counts over the starts)")
        for cell, c in result["worlds"].items():  # type: ignore[union-attr]
            print(f"  {cell:28s} {c}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=1)


if __name__ == "__main__":
    main()
