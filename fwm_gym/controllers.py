"""Image-based controllers ``h(y) = u``: perception by segmentation, then a control law.

Example:
    >>> import gymnasium as gym, fwm_gym
    >>> env = gym.make("FWM-CartPole-v0", predictor="constant-velocity")
    >>> frame, _ = env.reset(seed=1)
    >>> PoleLeanController("cartpole")(frame) in (0, 1)
    True
"""

from __future__ import annotations

import numpy as np

from fwm_gym.latent import centroids
from fwm_gym.safety import pole_angle
from fwm_gym.segment import ColorSegmenter
from fwm_gym.spec import WorldSpec, load_spec

__all__ = ["PoleLeanController"]


class PoleLeanController:
    """Cart pole: push towards the side the pole leans to (angle from the segmented centroids).

    Args:
        spec: the cart-pole world spec (objects ``cart`` and ``pole``).
        noise: probability of taking the other action instead: 0 balances for a while, larger
            values give falling episodes (the paper's safe and unsafe sequences).
        seed: seed of the noise.
    """

    def __init__(self, spec: str | WorldSpec = "cartpole", noise: float = 0.0, seed: int | None = None):
        self.spec = load_spec(spec)
        self.segmenter = ColorSegmenter.from_spec(self.spec)
        self.noise = noise
        self.rng = np.random.default_rng(seed)
        params = self.spec.safety.params
        self.pivot_dy = params.get("pivot_dy", 0.0)

    def __call__(self, frame: np.ndarray) -> int:
        z = centroids(self.segmenter.segment_frame(frame))
        if z["cart"] is None or z["pole"] is None:
            action = int(self.rng.integers(2))
        else:
            angle = pole_angle(z, "cart", "pole", self.spec.frame_size, self.pivot_dy)
            action = int(angle > 0)
        if self.noise and self.rng.random() < self.noise:
            action = 1 - action
        return action
