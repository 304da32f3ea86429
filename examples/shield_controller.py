"""A safety shield around a noisy image controller on the real (pymunk) cart pole.

The controller balances the pole from pixels but takes a random action with probability
``--noise``. ``SafetyShield`` imagines ``k`` steps ahead for each action (held for all ``k``
steps) from the last real frames, and replaces an action whose predicted P(unsafe within k)
is above ``--threshold`` by the safest one. The same episodes (same seeds, same noise draws) run
without and with the shield; it prints the unsafe episodes (pole past 45 degrees) and the
shield's interventions.

    python examples/shield_controller.py                               # constant velocity, < 1 min
    python examples/shield_controller.py --predictor mlp:mlp_cartpole.pt  # a trained centroid MLP
    python examples/shield_controller.py --predictor llm --episodes 1 --steps 30  # the embedded LLM (slow)

Constant velocity ignores the action: every candidate gets the same risk, so the shield finds
no safer one and never intervenes (``reason="no_safer_candidate"``). An action-conditioned
predictor can: the centroid MLP that ``benchmarks/bench_shield.py`` trains and saves cut the
unsafe episodes of 100 from 73 to 15 at k = 15 there.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, fields

import gymnasium as gym

import fwm_gym  # noqa: F401  (registers fwm/CartPolePixels-v0)
from fwm_gym.experiments.controllers import CartPolePDController
from fwm_gym.gym.shield import SafetyShield
from fwm_gym.predict.learned import load_baseline
from fwm_gym.world.worlds import get_world


@dataclass
class Args:
    predictor: str = "constant-velocity"
    """the shield's predictor: a name ("constant-velocity", "llm", ...) or "mlp:PATH" """
    episodes: int = 5
    """episodes with and without the shield"""
    steps: int = 150
    """step cap per episode"""
    noise: float = 0.5
    """probability that the controller takes a random action"""
    k: int = 15
    """imagined steps per real step (15: the bench's choice for the cart pole)"""
    threshold: float = 0.5
    """largest accepted P(unsafe within k)"""
    seed: int = 0
    """first episode seed"""


def run(args: Args, shielded: bool) -> None:
    world = get_world("cartpole")
    predictor = load_baseline(args.predictor[4:], world="cartpole") if args.predictor.startswith("mlp:") else args.predictor
    unsafe = 0
    for i in range(args.episodes):
        env = gym.make("fwm/CartPolePixels-v0", terminate=False, max_episode_steps=args.steps)
        if shielded:
            env = SafetyShield(env, world="cartpole", predictor=predictor, k=args.k, threshold=args.threshold, fallback="pass")
        controller = CartPolePDController(world.world_spec, noise=args.noise, seed=args.seed + i)
        frame, info = env.reset(seed=args.seed + i)
        steps = 0
        for _ in range(args.steps):
            frame, _, terminated, truncated, info = env.step(controller(frame))
            steps += 1
            if not info["safe"]:  # the real world's own label: |theta| >= 45 degrees
                unsafe += 1
                break
            if terminated or truncated:
                break
        report = info.get("shield")
        extra = f", {report['interventions']} interventions, {report['failures']} failures, last risks {report['risk']}" if report else ""
        print(f"  episode {i}: {f'unsafe at step {steps}' if not info['safe'] else 'safe'}{extra}")
        env.close()
    print(f"{'with' if shielded else 'without'} the shield: {unsafe}/{args.episodes} unsafe episodes")


def main(args: Args) -> None:
    run(args, shielded=False)
    run(args, shielded=True)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    for f in fields(Args):
        parser.add_argument("--" + f.name.replace("_", "-"), type=type(f.default), default=f.default)
    main(Args(**vars(parser.parse_args())))
