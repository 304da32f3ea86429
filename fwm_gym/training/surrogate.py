"""``DreamVecEnv``: the batched imagined world an agent trains in between real rounds.

An SB3 ``VecEnv`` of ``n_envs`` imagined episodes stepped together on the centroid latent: one
ensemble call per step for all of them (:class:`~fwm_gym.training.ensemble.Ensemble`). Each
episode starts from a real state of the experience (its last ``m`` centroids and the actions
between them, :meth:`~fwm_gym.training.real.Experience.starts`: Dyna's and MBPO's starts, so
that imagination begins where the policy has been and the reset costs no real step; a share
``first_share`` of them starts instead from a real episode's reset state, so that some imagined
episodes are the real task from its start to the ``horizon``), and
every env is a latent-only :class:`~fwm_gym.pipeline.imagination.Imagination` stepped by the
package's step engine (:func:`~fwm_gym.pipeline.imagination.step_all`): one member's answer (a
member drawn per env and step, MBPO's choice) through the package's guard and the world's
constraints (the pole's rigid link), then the spec's termination, reward and safety predicates
on the new latent. The observation is
:func:`~fwm_gym.pipeline.observation.latent_vector`, the same vector as ``observation="latent"`` and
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

from fwm_gym.pipeline.imagination import Imagination, step_all
from fwm_gym.pipeline.observation import latent_space, latent_vector
from fwm_gym.predict.base import BasePredictor, Prediction, PredictionRequest
from fwm_gym.training.ensemble import Ensemble
from fwm_gym.world.spec import WorldSpec

__all__ = ["DreamVecEnv"]

Start = tuple[np.ndarray, np.ndarray]


class DrawnMember(BasePredictor):
    """The ensemble as a predictor of the step engine: every request is answered by one member,
    drawn per request and call from ``rng``; :attr:`spread` holds the last call's disagreement
    per request (the largest standard deviation over members of a predicted coordinate, px)."""

    batched = True

    def __init__(self, ensemble: Ensemble, rng: np.random.Generator):
        super().__init__()
        self.ensemble, self.rng = ensemble, rng
        self.spread = np.zeros(0)

    def predict(self, requests: Sequence[PredictionRequest]) -> list[Prediction]:
        answers = self.ensemble.predict(requests)  # (members, requests, n, 2)
        self.spread = answers.std(0).max(axis=(1, 2)) if len(answers) > 1 else np.zeros(len(requests))
        member = self.rng.integers(len(answers), size=len(requests))
        return [Prediction(answers[member[i], i], None, {}) for i in range(len(requests))]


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
        cost: reward subtracted on each imagined step where the spec's safety predicate fails
            (the penalty method of safe RL: the agent learns to keep the predicate; the
            step's ``info["cost"]`` is 1 there either way).
        unsafe_ends: an imagined unsafe step also ends the imagined episode (terminated), so the
            cost is taken once and nothing after the exit can be earned: the early-terminated
            MDP of safe RL, which gives no reason to end an unsafe stretch by crashing.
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
        cost: float = 0.0,
        unsafe_ends: bool = False,
    ):
        if n_envs < 1 or horizon < 1:
            raise ValueError(f"Expected n_envs >= 1 and horizon >= 1, got {n_envs!r} and {horizon!r}")
        if not 0.0 <= first_share <= 1.0 or (first_share > 0 and not first_starts):
            raise ValueError(f"Expected first_share in [0, 1], and first_starts when it is above 0, got {first_share!r}")
        if penalty < 0 or cost < 0 or not max_disagreement > 0:
            raise ValueError(f"Expected penalty >= 0, cost >= 0 and max_disagreement > 0, got {penalty!r}, {cost!r} and {max_disagreement!r}")
        self.render_mode = None
        super().__init__(n_envs, latent_space(spec), action_space)
        self.world_spec, self.horizon, self.penalty, self.max_disagreement = spec, int(horizon), float(penalty), float(max_disagreement)
        self.cost, self.unsafe_ends = float(cost), bool(unsafe_ends)
        self.rng = np.random.default_rng([seed, 11])
        self.first_share = float(first_share)
        self.set_world(ensemble, starts, first_starts)
        self.ims: list[Imagination] = []
        self.actions = np.zeros(n_envs, int)

    def set_world(self, ensemble: Ensemble, starts: Sequence[Start], first_starts: Sequence[Start] = ()) -> None:
        """Use a refitted ``ensemble`` and new ``starts`` (and ``first_starts``) from the next
        reset of each episode on."""
        if not starts or (self.first_share > 0 and not first_starts):
            raise ValueError("Expected at least one real start state (and one reset state when first_share > 0)")
        self.ensemble, self.starts, self.first_starts = ensemble, list(starts), list(first_starts)
        self.model = DrawnMember(ensemble, self.rng)

    def _start(self, i: int) -> np.ndarray:
        pool = self.first_starts if self.first_share > 0 and self.rng.random() < self.first_share else self.starts
        xy, acts = pool[int(self.rng.integers(len(pool)))]
        im = Imagination(self.world_spec, None, [int(a) for a in acts], None, np.array(xy, float), max_steps=self.horizon)
        if i < len(self.ims):
            self.ims[i] = im
        else:
            self.ims.append(im)
        return latent_vector(self.world_spec, im.track.xy)

    def reset(self) -> np.ndarray:
        self.ims = []
        return np.stack([self._start(i) for i in range(self.num_envs)])

    def step_async(self, actions: np.ndarray) -> None:
        self.actions = np.asarray(actions).reshape(self.num_envs).astype(int)

    def step_wait(self) -> VecEnvStepReturn:
        steps = step_all(self.model, self.ims, [int(u) for u in self.actions])  # one ensemble call for all envs
        spread = self.model.spread
        obs, rewards, dones, infos = [], np.zeros(self.num_envs, np.float32), np.zeros(self.num_envs, bool), []
        for i, st in enumerate(steps):
            rewards[i] = st.reward - self.penalty * spread[i] - (0.0 if st.safe else self.cost)
            exit_ends = self.unsafe_ends and not st.safe and not st.terminated  # the exit ends it: no bootstrap past it
            terminated = st.terminated or exit_ends
            truncated = not exit_ends and (st.truncated or (not st.terminated and spread[i] > self.max_disagreement))
            info: dict[str, Any] = {
                "disagreement": float(spread[i]),
                "cost": 0.0 if st.safe else 1.0,
                "fallback": st.prediction.fallback,
                "TimeLimit.truncated": truncated,
            }
            o = latent_vector(self.world_spec, self.ims[i].track.xy)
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
