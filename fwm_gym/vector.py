"""Many imagined worlds stepped together: one predictor call (one batched LLM pass) per step.

Two vector envs, one idea: before stepping its envs, each collects every env's
:meth:`~fwm_gym.wrapper.FoundationWorldEnv.prediction_request`, asks their shared predictor for
all of them at once, and hands each env its answer; then every env steps through its own
wrappers (time limit, ``Monitor``) as usual. Envs that do not share a predictor are asked per
predictor; an env whose action is changed by a wrapper on the way asks for itself (correct,
only not batched).

* :class:`FoundationWorldVecEnv`: a stable-baselines3 ``VecEnv`` (``DummyVecEnv``'s
  conventions: auto-reset, ``terminal_observation`` and ``TimeLimit.truncated`` in ``info``),
  built by :func:`make_vec_env`;
* :class:`FoundationWorldVectorEnv`: a Gymnasium ``SyncVectorEnv`` (its auto-reset modes),
  what ``gym.make_vec("FWM-CartPole-v0", num_envs=16)`` returns (the ids' vector entry point).

Example:
    >>> from fwm_gym.vector import make_vec_env
    >>> venv = make_vec_env("FWM-CartPole-v0", n_envs=3, seed=0, predictor="constant-velocity")
    >>> venv.reset().shape
    (3, 96, 144, 3)
    >>> obs, rewards, dones, infos = venv.step([0, 1, 0])
    >>> rewards.tolist(), sorted(infos[0]["latent"])
    ([1.0, 1.0, 1.0], ['cart', 'pole'])
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gymnasium as gym
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv

from fwm_gym.predict import make_predictor
from fwm_gym.spec import load_spec
from fwm_gym.wrapper import FoundationWorldEnv

__all__ = ["FoundationWorldVecEnv", "FoundationWorldVectorEnv", "make_vec_env", "vector_entry_point", "find_world"]


def find_world(env: gym.Env) -> FoundationWorldEnv:
    """The :class:`FoundationWorldEnv` inside ``env``'s wrappers."""
    e = env
    while True:
        if isinstance(e, FoundationWorldEnv):
            return e
        if not hasattr(e, "env"):
            raise ValueError(f"Expected an env with a FoundationWorldEnv among its wrappers, got {env}")
        e = e.env


class _Batcher:
    """The worlds of a vector env, grouped by shared predictor."""

    def __init__(self, envs: list[gym.Env]):
        self.worlds = [find_world(e) for e in envs]
        self.groups: dict[int, list[int]] = {}
        for i, world in enumerate(self.worlds):
            self.groups.setdefault(id(world.predictor), []).append(i)
        for idx in self.groups.values():
            slots = [self.worlds[i].slot for i in idx]
            if len(set(slots)) != len(slots):
                raise ValueError(f"Envs sharing a predictor need distinct slots, got slots {slots}")

    def ask(self, actions: list[Any], stepping: list[bool]) -> None:
        """One predictor call per group for the envs about to step with ``actions``."""
        for idx in self.groups.values():
            idx = [i for i in idx if stepping[i]]
            if not idx:
                continue
            requests = [self.worlds[i].prediction_request(actions[i]) for i in idx]
            predictions = self.worlds[idx[0]].predictor.predict(requests)
            for i, prediction in zip(idx, predictions):
                self.worlds[i].provide_prediction(actions[i], prediction)


class FoundationWorldVecEnv(DummyVecEnv):
    """A stable-baselines3 ``DummyVecEnv`` of imagined worlds whose predictor is asked once per
    step for all.

    Args:
        env_fns: functions returning the envs (each a :class:`FoundationWorldEnv`, possibly
            wrapped). Envs sharing a predictor must have distinct ``slot`` numbers.
    """

    def __init__(self, env_fns: list[Callable[[], gym.Env]]):
        super().__init__(env_fns)
        self._batcher = _Batcher(self.envs)
        self.worlds = self._batcher.worlds

    def step_wait(self):
        self._batcher.ask(list(self.actions), [True] * self.num_envs)
        return super().step_wait()


class FoundationWorldVectorEnv(gym.vector.SyncVectorEnv):
    """A Gymnasium ``SyncVectorEnv`` of imagined worlds whose predictor is asked once per step
    for all (the envs being auto-reset this step are not asked).

    Args:
        env_fns: as for :class:`FoundationWorldVecEnv`.
        **kwargs: of ``SyncVectorEnv`` (``autoreset_mode``, ...).
    """

    def __init__(self, env_fns: list[Callable[[], gym.Env]], **kwargs: Any):
        super().__init__(env_fns, **kwargs)
        self._batcher = _Batcher(self.envs)
        self.worlds = self._batcher.worlds

    def step(self, actions):
        from gymnasium.vector import AutoresetMode
        from gymnasium.vector.utils import iterate

        resetting = self._autoreset_envs if self.autoreset_mode == AutoresetMode.NEXT_STEP else [False] * self.num_envs
        self._batcher.ask(list(iterate(self.action_space, actions)), [not r for r in resetting])
        return super().step(actions)


def vector_entry_point(
    num_envs: int,
    real_id: str,
    spec: Any,
    max_episode_steps: int | None = None,
    predictor: str = "llm",
    predictor_kwargs: dict[str, Any] | None = None,
    autoreset_mode: Any = None,
    **kwargs: Any,
) -> FoundationWorldVectorEnv:
    """What ``gym.make_vec(<FWM id>, num_envs)`` calls: ``num_envs`` surrogates of ``real_id``
    sharing one predictor, each under a ``TimeLimit``; keyword arguments as for
    :func:`~fwm_gym.registration.make_surrogate`."""
    from gymnasium.wrappers import TimeLimit

    from fwm_gym.registration import make_surrogate

    shared = make_predictor(predictor, load_spec(spec), **(predictor_kwargs or {})) if isinstance(predictor, str) else predictor

    def factory(i: int) -> Callable[[], gym.Env]:
        def make() -> gym.Env:
            env = make_surrogate(real_id, spec, predictor=shared, slot=i, **kwargs)
            return TimeLimit(env, max_episode_steps) if max_episode_steps else env

        return make

    vector_kwargs = {} if autoreset_mode is None else {"autoreset_mode": autoreset_mode}
    return FoundationWorldVectorEnv([factory(i) for i in range(num_envs)], **vector_kwargs)


def make_vec_env(
    env_id: str,
    n_envs: int,
    seed: int | None = None,
    predictor: str = "llm",
    predictor_kwargs: dict[str, Any] | None = None,
    monitor: bool = True,
    **env_kwargs: Any,
) -> FoundationWorldVecEnv:
    """``n_envs`` copies of a registered imagined world sharing one predictor, batched.

    Args:
        env_id: a registered ``FWM-*`` id.
        seed: env ``i`` is reset with ``seed + i`` (SB3's convention).
        predictor, predictor_kwargs: as for :class:`FoundationWorldEnv`; one predictor is made
            and shared (for ``"llm"``: one model, one batched KV cache).
        monitor: wrap each env in SB3's ``Monitor`` (episode returns for the logger).
        env_kwargs: further keyword arguments of ``gym.make`` (``history=8``, ...).
    """
    if n_envs < 1:
        raise ValueError(f"Expected n_envs >= 1, got {n_envs}")
    spec_name = gym.spec(env_id).kwargs.get("spec")
    if spec_name is None:
        raise ValueError(f"Expected a registered imagined world (FWM-*), got {env_id!r}")
    shared = make_predictor(predictor, load_spec(spec_name), **(predictor_kwargs or {}))

    def factory(i: int) -> Callable[[], gym.Env]:
        def make() -> gym.Env:
            env = gym.make(env_id, predictor=shared, slot=i, **env_kwargs)
            return Monitor(env) if monitor else env

        return make

    venv = FoundationWorldVecEnv([factory(i) for i in range(n_envs)])
    if seed is not None:
        venv.seed(seed)
    return venv
