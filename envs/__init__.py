"""fwm-gym's own "real" worlds: pymunk physics rendered with OpenCV, exact state in ``info``.

Installed as the package ``fwm_envs`` (the folder is ``envs/``). ``import fwm_gym`` registers
them as ``fwm/CartPolePixels-v0``, ``fwm/LunarLanderPixels-v0`` and ``fwm/RobotObstacles-v0``
by entry-point strings, so importing ``fwm_gym`` does not import pymunk.
"""

from __future__ import annotations

__all__ = ["CartPolePixelsEnv", "LunarLanderPixelsEnv", "RobotObstaclesEnv"]


def __getattr__(name: str):
    if name == "CartPolePixelsEnv":
        from fwm_envs.cartpole import CartPolePixelsEnv

        return CartPolePixelsEnv
    if name == "LunarLanderPixelsEnv":
        from fwm_envs.lunar_lander import LunarLanderPixelsEnv

        return LunarLanderPixelsEnv
    if name == "RobotObstaclesEnv":
        from fwm_envs.robot import RobotObstaclesEnv

        return RobotObstaclesEnv
    raise AttributeError(name)
