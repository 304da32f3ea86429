# ruff: noqa  (a probe script kept as the record of docs/lab/dream.md's lander numbers; run from the repository root)
"""How well perception's heading point follows the pymunk lander's angle, on real frames of
random flights: the turn read off the latent against the simulator's, on every frame where the
lander is seen whole (measured), and on every frame of LatentObservation (where an unmeasured
frame keeps the last turn).

python docs/lab/dream/probes/heading_accuracy.py EPISODES FIRST_SEED
"""

import math
import sys

import gymnasium as gym
import numpy as np

import fwm_gym  # noqa: F401
from fwm_gym.pipeline.observation import LatentObservation
from fwm_gym.pipeline.perception import Perception
from fwm_gym.pipeline.segment import ColorSegmenter
from fwm_gym.world.spec import load_spec
from fwm_gym.world.worlds import get_world

episodes, first = int(sys.argv[1]), int(sys.argv[2])
spec, w = load_spec("lunar_lander"), get_world("lunar_lander")


def turn(body, nose):
    return math.atan2(-(nose[0] - body[0]), -(nose[1] - body[1]))


rng = np.random.default_rng(first)
measured, observed, frames, unmeasured, true = [], [], 0, 0, []
for ep in range(episodes):
    env = LatentObservation(gym.make(w.real_id, render_mode="rgb_array"), "lunar_lander")
    eye = Perception(spec, ColorSegmenter.from_spec(spec))
    env.reset(seed=first + ep)
    for t in range(400):
        _, _, te, tr, info = env.step(int(rng.integers(4)))
        if te or tr:
            break
        angle = float(info["state"][4])
        frames += 1
        true.append(angle)
        observed.append(np.angle(np.exp(1j * (turn(info["latent"]["lander"], info["latent"]["lander_nose"]) - angle))))
        p = eye.points(eye.segment([eye.frame(env.env.render())])[0])
        if p[1] is None:
            unmeasured += 1
        else:
            measured.append(np.angle(np.exp(1j * (turn(p[0], p[1]) - angle))))
m, o = np.abs(measured), np.abs(observed)
print(f"{episodes} episodes from seed {first}, {frames} frames, true angle spread {np.std(true):.3f} rad (|max| {np.max(np.abs(true)):.2f})")
print(
    f"measured frames {len(m)} ({unmeasured} not measured: on the border or partly out of view): RMSE {np.sqrt(np.mean(m**2)):.3f} rad, median {np.median(m):.3f}, p95 {np.quantile(m, 0.95):.3f}, max {m.max():.3f}"
)
print(f"LatentObservation, every frame: RMSE {np.sqrt(np.mean(o**2)):.3f} rad, median {np.median(o):.3f}, p95 {np.quantile(o, 0.95):.3f}")
