"""Wrap any pixel env: write a world spec as data, hand in frames, imagine.

Here the "real" env is a tiny image env of a ball moving right; its spec names the ball, its
colour and a safety band, and FoundationWorldEnv does the rest.

    python examples/wrap_any_env.py
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from fwm_gym import FoundationWorldEnv, load_spec


class BallEnv(gym.Env):
    """A red ball on grey, moving one pixel right per step when the action is 1."""

    metadata = {"render_modes": ["rgb_array"]}
    observation_space = gym.spaces.Box(0, 255, (48, 64, 3), np.uint8)
    action_space = gym.spaces.Discrete(2)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x = 20
        return self._frame(), {}

    def step(self, action):
        self.x += int(action)
        return self._frame(), 0.0, False, False, {}

    def _frame(self):
        f = np.full((48, 64, 3), 90, np.uint8)
        f[20:26, self.x : self.x + 6] = (220, 40, 40)
        return f


SPEC = {
    "name": "ball",
    "frame_size": [48, 64],
    "background": [90, 90, 90],
    "objects": [{"name": "ball", "colors": [[220, 40, 40]], "coords": ["x"]}],
    "safety": {"kind": "coord_range", "params": {"object": "ball", "axis": "x", "low": 0.1, "high": 0.9}},
    "prompt": {"r1": "A red ball moves across a camera image. Each line is one frame: the ball's pixel centroid and the action.\n"},
    "history": 4,
}


def main() -> None:
    env = FoundationWorldEnv(BallEnv(), load_spec(SPEC), predictor="constant-velocity", warmup=lambda frame: 1)
    frame, info = env.reset(seed=0)
    print("reset latent", info["latent"])
    for t in range(5):
        frame, _, _, _, info = env.step(1)
        print(f"step {t}: ball at x={info['latent']['ball'][0]:.1f}, safe={info['safe']}")


if __name__ == "__main__":
    main()
