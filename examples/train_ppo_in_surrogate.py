"""Train PPO inside the imagined cart pole, then run it on the real (pymunk) cart pole.

python examples/train_ppo_in_surrogate.py --total-timesteps 2048
python examples/train_ppo_in_surrogate.py --observation latent --n-envs 8 --n-steps 32   # MlpPolicy on the centroids
python examples/train_ppo_in_surrogate.py --predictor llm --total-timesteps 256   # slow: an LLM call per step
python examples/train_ppo_in_surrogate.py --predictor llm --n-envs 16 --n-steps 16 --total-timesteps 1024
    # 16 imagined envs batched into one LLM forward pass per step
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, fields

import gymnasium as gym
import numpy as np
from stable_baselines3 import PPO

import fwm_gym  # noqa: F401  (registers FWM-CartPole-v0)
from fwm_gym.gym.vector import make_vec_env
from fwm_gym.pipeline.observation import LatentObservation


@dataclass
class Args:
    predictor: str = "constant-velocity"
    """surrogate dynamics: "constant-velocity" (fast) or "llm" (the embedded Gemma 3 270M)"""
    total_timesteps: int = 2048
    """imagined environment steps to train for"""
    n_steps: int = 256
    """PPO rollout length (per env)"""
    n_envs: int = 1
    """imagined envs stepped together (one batched predictor call per step)"""
    seed: int = 0
    """seed of the surrogate, the agent and the evaluation"""
    eval_episodes: int = 3
    """episodes on the real cart pole (fwm/CartPolePixels-v0, pixels) after training"""
    log_dir: str = "runs/ppo_surrogate"
    """TensorBoard folder"""
    observation: str = "frame"
    """"frame" (CnnPolicy on the imagined frame) or "latent" (MlpPolicy on the centroids and velocities)"""


def main(args: Args) -> None:
    if args.n_envs > 1:
        surrogate = make_vec_env(
            "FWM-CartPole-v0", n_envs=args.n_envs, seed=args.seed, predictor=args.predictor, env_kwargs={"observation": args.observation}
        )
    else:
        surrogate = gym.make("FWM-CartPole-v0", predictor=args.predictor, observation=args.observation)
    tensorboard = None
    try:
        import tensorboard as _

        tensorboard = args.log_dir
    except ImportError:
        pass
    model = PPO(
        "MlpPolicy" if args.observation == "latent" else "CnnPolicy",
        surrogate,
        n_steps=args.n_steps,
        batch_size=min(64, args.n_steps * args.n_envs),
        seed=args.seed,
        verbose=1,
        tensorboard_log=tensorboard,
    )
    model.learn(args.total_timesteps)
    real = gym.make("fwm/CartPolePixels-v0")  # the world the surrogate imagines
    if args.observation == "latent":  # observed like the surrogate: centroids of its segmented frames
        real = LatentObservation(real, "cartpole_pymunk")
    returns = []
    for episode in range(args.eval_episodes):
        obs, _ = real.reset(seed=args.seed + episode)
        done, total = False, 0.0
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            obs, reward, terminated, truncated, _ = real.step(int(action))
            total += reward
            done = terminated or truncated
        returns.append(total)
    print(f"real cart pole return over {args.eval_episodes} episodes: {np.mean(returns):.1f} ± {np.std(returns):.1f}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    for f in fields(Args):
        parser.add_argument("--" + f.name.replace("_", "-"), type=type(f.default), default=f.default)
    main(Args(**vars(parser.parse_args())))
