"""``fwm-gym dream``: train an agent for the real task in imagination (:func:`fwm_gym.training.dream.dream`),
or score a saved one on the real world (``--evaluate DIR``)."""

from __future__ import annotations

import argparse
from typing import Any

from fwm_gym.cli.args import int_at_least, probability


def add(sub: Any) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "dream",
        help="train an SB3 agent mostly in an imagined world refitted on its real experience, or score a saved one",
        description="Alternate: act in the real world with the current agent, refit the centroid-MLP world model on all "
        "the real transitions, train the agent in the batched imagined world, score it on the real world; until "
        "--real-steps real transitions are spent. Writes curve.csv, curve.png, TensorBoard logs (tb/) and the agent "
        "(agent.zip, agent.json) to --out. With --evaluate DIR: score the agent saved in DIR on --episodes real episodes.",
    )
    p.add_argument("--world", default=None, help="cartpole, gym_cartpole, lunar_lander, gym_lunar_lander (fwm_gym.world.worlds)")
    p.add_argument("--real-steps", type=int_at_least(1), default=None, help="real transitions to learn from (the budget)")
    p.add_argument("--seed", type=int, default=0, help="training seed; with --evaluate, the first real episode's seed")
    p.add_argument("--out", default=None, help="output folder of the training run")
    p.add_argument("--algo", default="PPO", help="a stable-baselines3 algorithm for discrete actions (PPO, A2C, DQN)")
    p.add_argument("--observe", choices=("true", "segmented"), default="true", help="how the real centroids are measured")
    p.add_argument("--first-steps", type=int_at_least(1), default=500, help="random real steps before the first fit")
    p.add_argument("--round-steps", type=int_at_least(1), default=500, help="real steps per round after the first")
    p.add_argument(
        "--recipe",
        choices=("default", "lander"),
        default="default",
        help="named settings the flags below override (fwm_gym.training.dream.RECIPES): default (the cart poles'), "
        "lander (rl-zoo's LunarLander PPO, 16 envs, 16,384 imagined steps a round, horizon 500, annealed)",
    )
    p.add_argument(
        "--imagined-steps",
        type=int_at_least(1),
        default=None,
        help="imagined training steps per round (default: the recipe's: 24,576; the lander's 16,384)",
    )
    p.add_argument("--n-envs", type=int_at_least(1), default=None, help="imagined envs the agent trains in (default: 8)")
    p.add_argument("--members", type=int_at_least(1), default=1, help="world models in the ensemble (1: a single MLP)")
    p.add_argument("--penalty", type=float, default=0.0, help="reward subtracted per px of the ensemble's disagreement")
    p.add_argument("--cost", type=float, default=0.0, help="reward subtracted per imagined step where the spec's safety predicate fails")
    p.add_argument("--unsafe-ends", action="store_true", help="an imagined unsafe step ends the imagined episode (its cost taken once)")
    p.add_argument(
        "--rollout",
        type=int_at_least(0),
        default=None,
        help="each refit also trains the world model on its own rollouts of this many steps (0: off; default: the recipe's, 10)",
    )
    p.add_argument(
        "--gamma",
        type=probability,
        default=None,
        help="the agent's discount (default: the recipe's, else the algorithm's; PPO: 0.995, fwm_gym.training.dream.DREAM_PPO)",
    )
    p.add_argument(
        "--lr",
        type=float,
        default=None,
        help="the agent's learning rate (default: the recipe's, else the algorithm's; PPO: 3e-4, fwm_gym.training.dream.DREAM_PPO)",
    )
    p.add_argument(
        "--anneal",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="the learning rate (and PPO's clip range) fall linearly to 0 over the run's imagined steps (default: the recipe's)",
    )
    p.add_argument("--horizon", type=int_at_least(1), default=None, help="imagined steps before an imagined episode is cut (default: 200)")
    p.add_argument("--first-share", type=probability, default=0.0, help="share of imagined episodes started from a real reset state")
    p.add_argument("--freeze-norm", action="store_true", help="the observation normalisation stops learning after the first round")
    p.add_argument(
        "--keep",
        choices=("last", "best"),
        default=None,
        help="the agent saved: the last round's, or the one whose own real episodes of the budget scored best (default: the recipe's: best, the lander's last)",
    )
    p.add_argument("--explore", type=probability, default=0.1, help="probability of a random real action")
    p.add_argument("--eval-episodes", type=int_at_least(0), default=5, help="real episodes scoring each round (not trained on)")
    p.add_argument("--threads", type=int_at_least(1), default=1, help="torch threads")
    p.add_argument("--evaluate", metavar="DIR", default=None, help="score the agent saved in DIR instead of training")
    p.add_argument("--episodes", type=int_at_least(1), default=20, help="with --evaluate: real episodes")
    return p


def run(parser: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    import torch

    from fwm_gym.training.dream import dream, evaluate

    torch.set_num_threads(args.threads)
    if args.evaluate is not None:
        mean, std, _ = evaluate(args.evaluate, args.episodes, args.seed)
        print(f"real return: {mean:.1f} ± {std:.1f} over {args.episodes} episodes")
        return 0
    missing = [flag for flag, value in (("--world", args.world), ("--real-steps", args.real_steps), ("--out", args.out)) if value is None]
    if missing:
        parser.error(f"training needs {', '.join(missing)} (or --evaluate DIR to score a saved agent)")
    given = {
        "observe": args.observe,
        "first_steps": args.first_steps,
        "round_steps": args.round_steps,
        "imagined_steps": args.imagined_steps,
        "n_envs": args.n_envs,
        "members": args.members,
        "penalty": args.penalty,
        "cost": args.cost,
        "unsafe_ends": args.unsafe_ends,
        "rollout": args.rollout,
        "explore": args.explore,
        "eval_episodes": args.eval_episodes,
        "anneal": args.anneal,
        "horizon": args.horizon,
        "first_share": args.first_share,
        "freeze_norm": args.freeze_norm,
        "keep": args.keep,
        "agent_kwargs": {k: v for k, v in (("gamma", args.gamma), ("learning_rate", args.lr)) if v is not None},
    }
    settings = {k: v for k, v in given.items() if v is not None}  # left out: the recipe's (or DreamConfig's)
    result = dream(args.world, args.real_steps, args.seed, args.out, algo=args.algo, recipe=args.recipe, **settings)
    last = result.rows[-1]
    print(
        f"{last['real_transitions']} real transitions in {len(result.rows)} rounds: real return {last['real_return_mean']:.1f} ± "
        f"{last['real_return_std']:.1f} over {last['eval_episodes']} episodes; wrote {result.out}/curve.csv, curve.png, agent.zip"
    )
    return 0
