"""Zero-shot safety prediction for an image-based cart-pole controller (the paper's experiment, small).

For each sequence: m real frames, then k imagined steps with the controller acting on the imagined
frames; the predicted verdict is "phi held at every imagined step". The same actions drive the
real env for the true verdict. Prints F1 (positive class: safe) and FPR (unsafe predicted safe).

    python examples/safety_check.py --sequences 6 --horizon 10 --noise 0.5
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, fields

import gymnasium as gym

import fwm_gym  # noqa: F401  (registers fwm/CartPolePixels-v0)
from fwm_gym import FoundationWorldEnv
from fwm_gym.experiments.controllers import CartPolePDController
from fwm_gym.world.safety import horizon_verdict


@dataclass
class Args:
    predictor: str = "llm"
    """"llm" (embedded Gemma 3 270M) or "constant-velocity\""""
    sequences: int = 6
    """number of sequences to judge"""
    horizon: int = 10
    """k, imagined steps per sequence"""
    noise: float = 0.5
    """probability that the controller takes the wrong action (gives unsafe sequences)"""
    seed: int = 0
    """first seed"""


def main(args: Args) -> None:
    # The pymunk cart pole without termination: the pole may fall past pi/4 (unsafe).
    real = gym.make("fwm/CartPolePixels-v0", terminate=False)
    env = FoundationWorldEnv(real, world_spec="cartpole_pymunk", predictor=args.predictor)
    tp = fp = fn = tn = 0
    for i in range(args.sequences):
        controller = CartPolePDController(env.world_spec, noise=args.noise, seed=args.seed + i)
        frame, info = env.reset(seed=args.seed + i)
        predicted, actual = [info["safe"]], [info["safe"]]
        for _ in range(args.horizon):
            action = controller(frame)
            frame, _, _, _, info = env.step(action)
            predicted.append(info["safe"])
            actual.append(real.step(action)[4]["safe"])  # the real world's own label
        p, a = horizon_verdict(predicted), horizon_verdict(actual)
        tp += p and a
        fp += p and not a
        fn += a and not p
        tn += not p and not a
        print(f"sequence {i}: predicted {'safe' if p else 'unsafe'}, real {'safe' if a else 'unsafe'}")
    f1 = 2 * tp / max(2 * tp + fp + fn, 1)
    fpr = fp / (fp + tn) if fp + tn else float("nan")
    print(f"F1 = {f1:.3f}, FPR = {fpr:.3f} (unsafe sequences: {fp + tn})")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    for f in fields(Args):
        parser.add_argument("--" + f.name.replace("_", "-"), type=type(f.default), default=f.default)
    main(Args(**vars(parser.parse_args())))
