"""SB3 agents by name, and the saved agent that acts on the real world.

:func:`make_agent` builds any stable-baselines3 algorithm by its class name (``"PPO"``,
``"A2C"``, ``"DQN"``, ...) with an ``MlpPolicy``; PPO gets rl-zoo's CartPole-v1 settings with
constant learning rate and clip range (the agent learns in several calls, one per round, and
SB3's schedules restart in each; :func:`fwm_gym.training.dream.dream`'s ``anneal`` gives them a schedule
over the whole run). The imagined world's observations are normalised by SB3's
``VecNormalize``; :func:`save_agent` writes the model (``agent.zip``) and what acting on the
real world needs beside it (``agent.json``: the algorithm, the world, how its centroids are
measured, the normalisation's mean and variance), and :class:`RealAgent` loads both and acts on
:func:`~fwm_gym.training.real.real_env`'s observations.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import stable_baselines3
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.vec_env import VecEnv, VecNormalize

from fwm_gym.pipeline.observation import latent_space
from fwm_gym.training.real import real_env
from fwm_gym.world.worlds import get_world

__all__ = ["LANDER_PPO", "PPO_SETTINGS", "RealAgent", "algorithm", "discrete_algorithm", "make_agent", "save_agent"]

AGENT_FILE, META_FILE = "agent.zip", "agent.json"


def algorithm(name: str) -> type[BaseAlgorithm]:
    """The stable-baselines3 algorithm class called ``name`` (``ValueError`` naming the known ones)."""
    known = sorted(
        n
        for n in stable_baselines3.__all__
        if isinstance(getattr(stable_baselines3, n), type) and issubclass(getattr(stable_baselines3, n), BaseAlgorithm)
    )
    cls = getattr(stable_baselines3, name, None) if name in known else None
    if cls is None:
        raise ValueError(f"Expected an SB3 algorithm in {known}, got {name!r}")
    return cls


PPO_SETTINGS: dict[str, Any] = {
    "n_steps": 32,
    "batch_size": 256,
    "gae_lambda": 0.8,
    "gamma": 0.98,
    "n_epochs": 20,
    "ent_coef": 0.0,
    "learning_rate": 1e-3,
    "clip_range": 0.2,
}
"""rl-zoo's PPO hyperparameters for CartPole-v1 (with its linear schedules' starting values held)."""

LANDER_PPO: dict[str, Any] = {
    "n_steps": 1024,
    "batch_size": 64,
    "gae_lambda": 0.98,
    "gamma": 0.999,
    "n_epochs": 4,
    "ent_coef": 0.01,
    "learning_rate": 3e-4,
    "clip_range": 0.2,
}
"""rl-zoo's PPO hyperparameters for LunarLander (16 envs; SB3's default learning rate and clip range)."""


def discrete_algorithm(name: str) -> type[BaseAlgorithm]:
    """:func:`algorithm`, refusing the ones for continuous actions only (every world here has
    discrete actions)."""
    cls = algorithm(name)
    if cls.__name__ in ("SAC", "TD3", "DDPG"):
        raise ValueError(f"Expected an algorithm for discrete actions (PPO, A2C, DQN), got {name!r}: every world here has discrete actions")
    return cls


def make_agent(name: str, venv: VecEnv, seed: int, **kwargs: Any) -> BaseAlgorithm:
    """An SB3 ``name`` agent with an ``MlpPolicy`` on ``venv`` (``kwargs`` override the settings)."""
    cls = discrete_algorithm(name)
    settings = {**(PPO_SETTINGS if name == "PPO" else {}), **kwargs}
    return cls("MlpPolicy", venv, seed=seed, device="cpu", verbose=0, **settings)


def save_agent(model: BaseAlgorithm, norm: VecNormalize | None, out: Path, algo: str, world: str, observe: str) -> None:
    """Write ``agent.zip`` and ``agent.json`` into ``out`` (see the module docstring)."""
    out.mkdir(parents=True, exist_ok=True)
    model.save(out / AGENT_FILE)
    meta: dict[str, Any] = {"format": 1, "algo": algo, "world": world, "observe": observe, "normalize": None}
    if norm is not None:
        rms: Any = norm.obs_rms  # one RunningMeanStd: a Box observation
        meta["normalize"] = {
            "mean": np.asarray(rms.mean).tolist(),
            "var": np.asarray(rms.var).tolist(),
            "clip": norm.clip_obs,
            "epsilon": norm.epsilon,
        }
    (out / META_FILE).write_text(json.dumps(meta, indent=2) + "\n")


class RealAgent:
    """A saved agent (:func:`save_agent`) acting on the real world.

    Raises:
        ValueError: ``path`` holds no saved agent (naming what is missing), a broken one, or
            one whose observation is not its world's latent vector now (an agent saved before
            the latent gained the hinged objects' angles).
    """

    def __init__(self, path: str | Path):
        path = Path(path)
        missing = [f for f in (AGENT_FILE, META_FILE) if not (path / f).is_file()]
        if missing:
            raise ValueError(f"No saved agent in {path} (missing {', '.join(missing)}); train one with: fwm-gym dream --out {path} ...")
        try:
            meta = json.loads((path / META_FILE).read_text())
            self.algo, self.world, self.observe = str(meta["algo"]), str(meta["world"]), str(meta["observe"])
            norm = meta.get("normalize")
        except (json.JSONDecodeError, KeyError, TypeError) as exc:
            raise ValueError(f"{path / META_FILE} is not an agent description ({exc})") from None
        self.model = algorithm(self.algo).load(path / AGENT_FILE, device="cpu")
        saw, now = self.model.observation_space.shape, latent_space(get_world(self.world).world_spec).shape
        if saw != now:
            raise ValueError(
                f"The agent in {path} observes vectors of shape {saw}, but world {self.world!r}'s latent now has shape {now} "
                f"(it was saved by an older fwm-gym); train it again with: fwm-gym dream --world {self.world} --out {path} ..."
            )
        self.mean = self.var = None
        if norm:
            self.mean, self.var = np.asarray(norm["mean"], np.float32), np.asarray(norm["var"], np.float32)
            self.clip, self.epsilon = float(norm["clip"]), float(norm["epsilon"])

    def normalize(self, obs: np.ndarray) -> np.ndarray:
        """``obs`` as the agent saw observations in training (VecNormalize's transform)."""
        if self.mean is None or self.var is None:
            return obs
        return np.clip((obs - self.mean) / np.sqrt(self.var + self.epsilon), -self.clip, self.clip).astype(np.float32)

    def act(self, obs: np.ndarray, deterministic: bool = True) -> int:
        """The action for one real observation."""
        return int(self.model.predict(self.normalize(np.asarray(obs, np.float32))[None], deterministic=deterministic)[0][0])

    def env(self) -> Any:
        """The real env this agent acts on (:func:`~fwm_gym.training.real.real_env`)."""
        return real_env(self.world, self.observe)
