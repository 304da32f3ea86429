"""``DreamVecEnv``: the batched imagined world an agent trains in between real rounds.

An SB3 ``VecEnv`` of ``n_envs`` imagined episodes stepped together on the centroid latent: one
ensemble call per step for all of them (:class:`~fwm_gym.training.ensemble.Ensemble`). Each
episode starts from a real state of the experience (its last ``m`` centroids and the actions
between them, :meth:`~fwm_gym.training.real.Experience.starts`: Dyna's and MBPO's starts, so
that imagination begins where the policy has been and the reset costs no real step; a share
``first_share`` of them starts instead from a real episode's reset state, so that some imagined
episodes are the real task from its start to the ``horizon``), and
every step does what :class:`~fwm_gym.imagination.Imagination` does on a centroid track: one
member's answer (a member drawn per env and step, MBPO's choice) through the package's guard
and the world's constraints (the pole's rigid link), then the spec's termination, reward and
safety predicates on the new latent. The observation is
:func:`~fwm_gym.observation.latent_vector`, the same vector as ``observation="latent"`` and
:func:`~fwm_gym.training.real.real_env`. No frame is rendered: the agent never reads one.

The members' disagreement on a step (the largest standard deviation over members of a predicted
coordinate, px) is in ``info["disagreement"]``; ``penalty`` subtracts ``penalty * disagreement``
from the reward (MOPO), and a step whose disagreement exceeds ``max_disagreement`` truncates the
episode (the agent bootstraps there, as at the ``horizon``).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvStepReturn

from fwm_gym.constraints import apply_all, measure_all
from fwm_gym.observation import latent_space, latent_vector
from fwm_gym.predict.base import Prediction, PredictionRequest
from fwm_gym.predict.guard import guarded
from fwm_gym.rewards import Transition, reward_of
from fwm_gym.safety import is_safe, is_terminal
from fwm_gym.spec import WorldSpec
from fwm_gym.training.ensemble import Ensemble

__all__ = ["DreamVecEnv"]

Start = tuple[np.ndarray, np.ndarray]


class DreamVecEnv(VecEnv):
    """Imagined episodes of ``spec``'s world under ``ensemble``, started from ``starts``.

    Args:
        spec: the world spec (predicates, reward, constraints, frame size).
        ensemble: the fitted world model.
        starts: real start histories ``(xy (L, n, 2), actions (L - 1,))``.
        action_space: the real env's (discrete) action space.
        n_envs: imagined episodes stepped together.
        horizon: imagined steps before an episode is truncated.
        penalty: reward subtracted per px of disagreement.
        max_disagreement: px of disagreement that truncate an episode (``inf``: never).
        seed: seeds the start and member draws.
        first_starts: real reset states (the same form as ``starts``).
        first_share: probability that an episode starts from ``first_starts``.
    """

    def __init__(
        self,
        spec: WorldSpec,
        ensemble: Ensemble,
        starts: Sequence[Start],
        action_space: gym.spaces.Discrete,
        n_envs: int = 8,
        horizon: int = 200,
        penalty: float = 0.0,
        max_disagreement: float = float("inf"),
        seed: int = 0,
        first_starts: Sequence[Start] = (),
        first_share: float = 0.0,
    ):
        if n_envs < 1 or horizon < 1:
            raise ValueError(f"Expected n_envs >= 1 and horizon >= 1, got {n_envs!r} and {horizon!r}")
        if not 0.0 <= first_share <= 1.0 or (first_share > 0 and not first_starts):
            raise ValueError(f"Expected first_share in [0, 1], and first_starts when it is above 0, got {first_share!r}")
        if penalty < 0 or not max_disagreement > 0:
            raise ValueError(f"Expected penalty >= 0 and max_disagreement > 0, got {penalty!r} and {max_disagreement!r}")
        self.render_mode = None
        super().__init__(n_envs, latent_space(spec), action_space)
        self.world_spec, self.horizon, self.penalty, self.max_disagreement = spec, int(horizon), float(penalty), float(max_disagreement)
        self.names = spec.object_names
        self.keep = max(ensemble.m, 3)  # rows the predictor (m) and the reward (3) read
        self.rng = np.random.default_rng([seed, 11])
        self.first_share = float(first_share)
        self.set_world(ensemble, starts, first_starts)
        self.hist: list[np.ndarray] = [np.zeros((1, len(self.names), 2))] * n_envs
        self.acts: list[list[int]] = [[] for _ in range(n_envs)]
        self.lengths: list[list[float]] = [[] for _ in range(n_envs)]
        self.t = np.zeros(n_envs, int)
        self.actions = np.zeros(n_envs, int)

    def set_world(self, ensemble: Ensemble, starts: Sequence[Start], first_starts: Sequence[Start] = ()) -> None:
        """Use a refitted ``ensemble`` and new ``starts`` (and ``first_starts``) from the next
        reset of each episode on."""
        if not starts or (self.first_share > 0 and not first_starts):
            raise ValueError("Expected at least one real start state (and one reset state when first_share > 0)")
        self.ensemble, self.starts, self.first_starts = ensemble, list(starts), list(first_starts)

    def _start(self, i: int) -> np.ndarray:
        pool = self.first_starts if self.first_share > 0 and self.rng.random() < self.first_share else self.starts
        xy, acts = pool[int(self.rng.integers(len(pool)))]
        self.hist[i], self.acts[i], self.t[i] = np.array(xy, float), [int(a) for a in acts], 0
        spec = self.world_spec
        self.lengths[i] = measure_all(spec.constraints, self.names, self.hist[i], spec.frame_size)
        return latent_vector(spec, self.hist[i])

    def reset(self) -> np.ndarray:
        return np.stack([self._start(i) for i in range(self.num_envs)])

    def step_async(self, actions: np.ndarray) -> None:
        self.actions = np.asarray(actions).reshape(self.num_envs).astype(int)

    def step_wait(self) -> VecEnvStepReturn:
        spec = self.world_spec
        requests = [PredictionRequest.for_world(spec, h, [*a, int(u)]) for h, a, u in zip(self.hist, self.acts, self.actions)]
        answers = self.ensemble.predict(requests)  # (members, n_envs, n, 2)
        spread = answers.std(0).max(axis=(1, 2)) if len(answers) > 1 else np.zeros(self.num_envs)
        member = self.rng.integers(len(answers), size=self.num_envs)
        obs, rewards, dones, infos = [], np.zeros(self.num_envs, np.float32), np.zeros(self.num_envs, bool), []
        for i, req in enumerate(requests):
            used = guarded(req, Prediction(answers[member[i], i], None, {}))
            nxt, _ = apply_all(spec.constraints, self.lengths[i], self.names, used.xy, spec.frame_size, self.hist[i][-1])
            action = int(self.actions[i])
            self.hist[i] = np.concatenate([self.hist[i], nxt[None]])[-self.keep :]
            self.acts[i] = [*self.acts[i], action][-(self.keep - 1) :]
            self.t[i] += 1
            latent = dict(zip(self.names, map(tuple, nxt.tolist())))
            terminated = is_terminal(spec, latent)
            recent = [dict(zip(self.names, map(tuple, z.tolist()))) for z in self.hist[i][-3:]]
            rewards[i] = reward_of(spec.reward, Transition(recent, action, terminated, spec.frame_size)) - self.penalty * spread[i]
            truncated = not terminated and (self.t[i] >= self.horizon or spread[i] > self.max_disagreement)
            info: dict[str, Any] = {
                "disagreement": float(spread[i]),
                "cost": 0.0 if is_safe(spec, latent) else 1.0,
                "fallback": used.fallback,
                "TimeLimit.truncated": truncated,
            }
            o = latent_vector(spec, self.hist[i])
            dones[i] = terminated or truncated
            if dones[i]:
                info["terminal_observation"] = o
                o = self._start(i)
            obs.append(o)
            infos.append(info)
        return np.stack(obs), rewards, dones, infos

    def close(self) -> None:
        pass

    def get_attr(self, attr_name: str, indices: Any = None) -> list[Any]:
        return [getattr(self, attr_name)] * len(list(self._get_indices(indices)))

    def set_attr(self, attr_name: str, value: Any, indices: Any = None) -> None:
        setattr(self, attr_name, value)

    def env_method(self, method_name: str, *method_args: Any, indices: Any = None, **method_kwargs: Any) -> list[Any]:
        return [getattr(self, method_name)(*method_args, **method_kwargs) for _ in self._get_indices(indices)]

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper], indices: Any = None) -> list[bool]:
        return [False] * len(list(self._get_indices(indices)))
