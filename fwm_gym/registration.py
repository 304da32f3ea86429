"""Factories behind the registered ``FWM-*`` ids (Gymnasium entry points point here).

Real worlds (``fwm/...``) are fwm-gym's own pymunk environments in ``fwm_envs``; surrogates
(``FWM-...``) wrap a real world in :class:`~fwm_gym.wrapper.FoundationWorldEnv` with its spec.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym

from fwm_gym.wrapper import FoundationWorldEnv

__all__ = ["make_surrogate", "SURROGATES", "REAL_WORLDS"]

# id -> (entry point, max_episode_steps)
REAL_WORLDS = {
    "fwm/CartPolePixels-v0": ("fwm_envs.cartpole:CartPolePixelsEnv", 500),
    "fwm/LunarLanderPixels-v0": ("fwm_envs.lunar_lander:LunarLanderPixelsEnv", 1000),
    "fwm/RobotObstacles-v0": ("fwm_envs.robot:RobotObstaclesEnv", 400),
}

# id -> kwargs of make_surrogate. Gymnasium's own CartPole-v1 renders 600x400, resized to
# 150x100: a quarter of each side keeps the pole about 3 px wide and 31 px long, well above the
# 36x36 minimum of SB3's CnnPolicy, while segmentation, rebuild and CNN training stay cheap.
SURROGATES = {
    "FWM-CartPole-v0": {"real_id": "fwm/CartPolePixels-v0", "spec": "cartpole_pymunk"},
    # The lander starts at the top edge and random warm-up fires the main engine: it may take a
    # while to come into view.
    "FWM-LunarLander-v0": {"real_id": "fwm/LunarLanderPixels-v0", "spec": "lunar_lander", "max_wait_steps": 300},
    "FWM-Robot-v0": {"real_id": "fwm/RobotObstacles-v0", "spec": "robot", "drop_static": True},
    "FWM-GymCartPole-v0": {"real_id": "CartPole-v1", "spec": "cartpole"},
    "FWM-GymLunarLander-v0": {"real_id": "LunarLander-v3", "spec": "gym_lunar_lander", "max_wait_steps": 300},
}


def make_surrogate(real_id: str, spec: Any, render_mode: str | None = "rgb_array", real_kwargs: dict[str, Any] | None = None, **kwargs: Any) -> FoundationWorldEnv:
    """The imagined world of ``gym.make(real_id, render_mode="rgb_array", **real_kwargs)``.

    Keyword arguments go to :class:`FoundationWorldEnv`.
    """
    if render_mode not in (None, "rgb_array"):
        raise ValueError(f"Imagined worlds render only as 'rgb_array', got render_mode={render_mode!r}")
    real = gym.make(real_id, render_mode="rgb_array", **(real_kwargs or {}))
    return FoundationWorldEnv(real, spec, **kwargs)


make_surrogate.metadata = FoundationWorldEnv.metadata  # read by gym.make's render-mode check
