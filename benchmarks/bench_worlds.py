"""Real worlds: step + render steps/s at their native frame, against Gymnasium's CartPole-v1
rendering rgb_array frames (600x400, pygame), measured in the same run.

    python benchmarks/bench_worlds.py [--steps 3000]
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import gymnasium as gym

import fwm_gym  # noqa: F401


def steps_per_second(env: gym.Env, steps: int, render: bool) -> float:
    env.reset(seed=0)
    env.action_space.seed(0)
    t = time.perf_counter()
    for _ in range(steps):
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if render:
            env.render()
        if terminated or truncated:
            env.reset()
    return steps / (time.perf_counter() - t)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--steps", type=int, default=3000)
    args = parser.parse_args()
    baseline = steps_per_second(gym.make("CartPole-v1", render_mode="rgb_array"), args.steps, render=True)
    print(f"baseline Gymnasium CartPole-v1 + rgb_array render: {baseline:8.0f} steps/s")
    for env_id in ("fwm/CartPolePixels-v0", "fwm/LunarLanderPixels-v0", "fwm/RobotObstacles-v0"):
        env = gym.make(env_id)
        # The observation is the frame: one step renders once.
        rate = steps_per_second(env, args.steps, render=False)
        h, w, _ = env.observation_space.shape
        print(f"{env_id:<26} {w}x{h}: {rate:8.0f} steps/s = {rate / baseline:5.1f}x the baseline")


if __name__ == "__main__":
    main()
