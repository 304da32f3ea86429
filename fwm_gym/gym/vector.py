"""Many imagined worlds stepped together: one predictor call (one batched LLM pass) per step.

Both vector envs hold :class:`~fwm_gym.gym.wrapper.FoundationWorldEnv` worlds directly (DIAMOND's
shape: the adapter holds the model and a small batched state). Each step groups the worlds by
their shared predictor, steps each group's imaginations with the package's one step engine
(:func:`~fwm_gym.pipeline.imagination.step_all`: one predictor call a group), and hands every outcome
to its world (:meth:`~fwm_gym.gym.wrapper.FoundationWorldEnv.take`). Worlds truncate themselves
at their ``max_episode_steps``; per-env wrappers would be skipped by that path, so episode
statistics come from vector wrappers (SB3's ``VecMonitor``, Gymnasium's vector
``RecordEpisodeStatistics``).

* :class:`FoundationWorldVecEnv`: a stable-baselines3 ``VecEnv`` (``DummyVecEnv``'s
  conventions: auto-reset, ``terminal_observation`` and ``TimeLimit.truncated`` in ``info``),
  built by :func:`make_vec_env`;
* :class:`FoundationWorldVectorEnv`: a Gymnasium ``VectorEnv`` (its three auto-reset modes),
  what ``gym.make_vec("FWM-CartPole-v0", num_envs=16)`` returns.

Example:
    >>> from fwm_gym.gym.vector import make_vec_env
    >>> venv = make_vec_env("FWM-CartPole-v0", n_envs=3, seed=0, predictor="constant-velocity")
    >>> venv.reset().shape
    (3, 96, 144, 3)
    >>> obs, rewards, dones, infos = venv.step([0, 1, 0])
    >>> rewards.tolist(), sorted(infos[0]["latent"])
    ([1.0, 1.0, 1.0], ['cart', 'pole'])
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable, Sequence
from copy import deepcopy
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space, concatenate, create_empty_array, iterate
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecEnv, VecMonitor

from fwm_gym.gym.envspec import SURROGATE_ENTRY_POINT, named
from fwm_gym.gym.wrapper import FoundationWorldEnv
from fwm_gym.pipeline.imagination import ImaginedStep, step_all
from fwm_gym.predict import make_predictor
from fwm_gym.world.spec import load_spec

__all__ = ["FoundationWorldVecEnv", "FoundationWorldVectorEnv", "make_vec_env", "vector_entry_point", "find_world", "step_worlds"]


def find_world(env: gym.Env) -> FoundationWorldEnv:
    """The :class:`FoundationWorldEnv` inside ``env``'s wrappers."""
    e = env
    while not isinstance(e, FoundationWorldEnv):
        if not isinstance(e, gym.Wrapper):
            raise ValueError(f"Expected an env with a FoundationWorldEnv among its wrappers, got {env}")
        e = e.env
    return e


def _worlds(envs: Sequence[gym.Env]) -> list[FoundationWorldEnv]:
    for env in envs:
        if not isinstance(env, FoundationWorldEnv):
            raise ValueError(
                f"Expected each env to be a FoundationWorldEnv itself, got {env}: the batched step would skip "
                "its wrappers; wrap the vector env instead (VecMonitor, RecordEpisodeStatistics)"
            )
    return list(envs)  # type: ignore[arg-type]


def step_worlds(worlds: Sequence[FoundationWorldEnv], actions: Sequence[Any], stepping: Sequence[bool]) -> dict[int, ImaginedStep]:
    """The imagined step of each world with ``stepping`` true, by its index: one
    :func:`~fwm_gym.pipeline.imagination.step_all` (one predictor call) per shared predictor."""
    groups: list[tuple[Any, list[int]]] = []
    for i, world in enumerate(worlds):
        if stepping[i]:
            group = next((g for g in groups if g[0] is world.predictor), None)
            if group is None:
                groups.append((world.predictor, [i]))
            else:
                group[1].append(i)
    out: dict[int, ImaginedStep] = {}
    for predictor, idx in groups:
        steps = step_all(predictor, [worlds[i].imagination_for(actions[i]) for i in idx], [actions[i] for i in idx])
        out.update(zip(idx, steps))
    return out


class FoundationWorldVecEnv(DummyVecEnv):
    """A stable-baselines3 ``VecEnv`` of imagined worlds, their predictors asked once per step.

    Args:
        env_fns: functions returning :class:`FoundationWorldEnv` worlds (not wrapped).
    """

    def __init__(self, env_fns: list[Callable[[], gym.Env]]):
        super().__init__(env_fns)
        self.worlds = _worlds(self.envs)

    def step_wait(self):  # DummyVecEnv.step_wait, the predictions asked for all envs at once
        actions = list(self.actions)
        steps = step_worlds(self.worlds, actions, [True] * self.num_envs)
        for i, world in enumerate(self.worlds):
            obs, self.buf_rews[i], terminated, truncated, self.buf_infos[i] = world.take(steps[i])
            self.buf_dones[i] = terminated or truncated
            self.buf_infos[i]["TimeLimit.truncated"] = truncated and not terminated
            if self.buf_dones[i]:
                self.buf_infos[i]["terminal_observation"] = obs
                obs, self.reset_infos[i] = world.reset()
            self._save_obs(i, obs)
        # Each world's info is a new dict every step (nothing in it is the world's state), so
        # the list is handed out as it is: DummyVecEnv's deep copy of it was a fifth of the step.
        return self._obs_from_buf(), np.copy(self.buf_rews), np.copy(self.buf_dones), list(self.buf_infos)


class FoundationWorldVectorEnv(gym.vector.VectorEnv):
    """A Gymnasium ``VectorEnv`` of imagined worlds, their predictors asked once per step (the
    worlds being auto-reset this step are not asked).

    Args:
        env_fns: functions returning :class:`FoundationWorldEnv` worlds (not wrapped).
        autoreset_mode: Gymnasium's ``AutoresetMode`` (default ``NEXT_STEP``).
    """

    def __init__(self, env_fns: Sequence[Callable[[], gym.Env]], autoreset_mode: str | AutoresetMode = AutoresetMode.NEXT_STEP):
        self.worlds = _worlds([fn() for fn in env_fns])
        self.num_envs = len(self.worlds)
        self.autoreset_mode = AutoresetMode(autoreset_mode)
        first = self.worlds[0]
        self.metadata = {**first.metadata, "autoreset_mode": self.autoreset_mode}
        self.render_mode = first.render_mode
        self.single_observation_space, self.single_action_space = first.observation_space, first.action_space
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._obs: Any = create_empty_array(self.single_observation_space, self.num_envs)
        self._ended = np.zeros(self.num_envs, bool)

    def reset(self, *, seed: int | Sequence[int | None] | None = None, options: dict[str, Any] | None = None):
        seeds = [None if seed is None else seed + i for i in range(self.num_envs)] if not isinstance(seed, Sequence) else list(seed)
        if len(seeds) != self.num_envs:
            raise ValueError(f"Expected {self.num_envs} seeds, got {len(seeds)}")
        infos: dict[str, Any] = {}
        frames = []
        for i, (world, s) in enumerate(zip(self.worlds, seeds)):
            frame, info = world.reset(seed=s, options=options)
            frames.append(frame)
            infos = self._add_info(infos, info, i)
        self._ended[:] = False
        return deepcopy(concatenate(self.single_observation_space, frames, self._obs)), infos

    def step(self, actions: Any):
        acts = list(iterate(self.action_space, actions))
        resetting = self._ended if self.autoreset_mode == AutoresetMode.NEXT_STEP else np.zeros(self.num_envs, bool)
        steps = step_worlds(self.worlds, acts, list(~resetting))
        frames, rewards = [], np.zeros(self.num_envs)
        terminations, truncations = np.zeros(self.num_envs, bool), np.zeros(self.num_envs, bool)
        infos: dict[str, Any] = {}
        for i, world in enumerate(self.worlds):
            if resetting[i]:
                frame, info = world.reset()
            else:
                frame, rewards[i], terminations[i], truncations[i], info = world.take(steps[i])
                if self.autoreset_mode == AutoresetMode.SAME_STEP and (terminations[i] or truncations[i]):
                    infos = self._add_info(infos, {"final_obs": frame, "final_info": info}, i)
                    frame, info = world.reset()
            frames.append(frame)
            infos = self._add_info(infos, info, i)
        self._ended = terminations | truncations
        obs = deepcopy(concatenate(self.single_observation_space, frames, self._obs))
        return obs, rewards, terminations, truncations, infos

    def render(self) -> tuple[Any, ...]:
        return tuple(world.render() for world in self.worlds)

    def close_extras(self, **kwargs: Any) -> None:
        for world in self.worlds:
            world.close()


def vector_entry_point(
    num_envs: int,
    real_id: str,
    world_spec: Any,
    max_episode_steps: int | None = None,
    predictor: Any = "llm",
    predictor_kwargs: dict[str, Any] | None = None,
    autoreset_mode: Any = AutoresetMode.NEXT_STEP,
    **kwargs: Any,
) -> FoundationWorldVectorEnv:
    """What ``gym.make_vec(<FWM id>, num_envs)`` calls: ``num_envs`` surrogates of ``real_id``
    sharing one predictor; keyword arguments as for :func:`~fwm_gym.gym.registration.make_surrogate`."""
    from fwm_gym.gym.registration import make_surrogate

    shared = make_predictor(predictor, load_spec(world_spec), **(predictor_kwargs or {})) if isinstance(predictor, str) else predictor

    registered = _registered_id(real_id, world_spec)

    def make() -> gym.Env:
        world = make_surrogate(real_id, world_spec, predictor=shared, max_episode_steps=max_episode_steps, **kwargs)
        if registered is not None:  # what gym.make would set: each world's spec.id is the FWM id
            all_kwargs = {"real_id": real_id, "world_spec": world_spec, "max_episode_steps": max_episode_steps, **kwargs}
            world.unwrapped.spec = dataclasses.replace(registered, kwargs={k: named(v) for k, v in all_kwargs.items()})
        return world

    return FoundationWorldVectorEnv([make] * num_envs, autoreset_mode=autoreset_mode)


def _registered_id(real_id: str, world_spec: Any) -> gym.envs.registration.EnvSpec | None:
    """The registered surrogate (``FWM-*``) of ``real_id`` with ``world_spec``, if there is one."""
    for env_spec in gym.registry.values():
        kw = env_spec.kwargs
        if env_spec.entry_point == SURROGATE_ENTRY_POINT and kw.get("real_id") == real_id and kw.get("world_spec") == world_spec:
            return env_spec
    return None


def _checked_request(env_id: str, n_envs: int, wrapper_class: Any, vec_env_cls: Any) -> gym.envs.registration.EnvSpec:
    """The registered surrogate ``env_id``, after refusing what :func:`make_vec_env` cannot build."""
    if n_envs < 1:
        raise ValueError(f"Expected n_envs >= 1, got {n_envs}")
    registered = gym.spec(env_id)
    if registered.entry_point != SURROGATE_ENTRY_POINT:
        raise ValueError(f"Expected a registered imagined world (FWM-*), got {env_id!r}")
    if wrapper_class is not None and vec_env_cls is None:
        raise ValueError(
            "Expected no wrapper_class with the batched FoundationWorldVecEnv (its batched step would skip a per-env wrapper); "
            "wrap the vector env instead (VecMonitor, VecNormalize, VecFrameStack), or pass vec_env_cls=DummyVecEnv to step envs one by one"
        )
    return registered


def make_vec_env(
    env_id: str,
    n_envs: int = 1,
    seed: int | None = None,
    start_index: int = 0,
    monitor_dir: str | None = None,
    wrapper_class: Callable[..., gym.Env] | None = None,
    env_kwargs: dict[str, Any] | None = None,
    vec_env_cls: type[VecEnv] | None = None,
    vec_env_kwargs: dict[str, Any] | None = None,
    monitor_kwargs: dict[str, Any] | None = None,
    wrapper_kwargs: dict[str, Any] | None = None,
    *,
    predictor: Any = "llm",
    predictor_kwargs: dict[str, Any] | None = None,
    monitor: bool = True,
    **extra_env_kwargs: Any,
) -> VecEnv:
    """``n_envs`` copies of a registered imagined world sharing one predictor, batched; the
    signature of stable-baselines3's ``make_vec_env`` (positional order included).

    Args:
        env_id: a registered ``FWM-*`` id.
        n_envs: the number of worlds.
        seed: env ``i`` is reset with ``seed + start_index + i`` (SB3's convention).
        start_index: the first env's rank.
        monitor_dir: where SB3's monitor writes episode statistics: ``<monitor_dir>/vec.monitor.csv``
            from one ``VecMonitor`` around the batched env (``<rank>.monitor.csv`` per env with
            ``vec_env_cls``).
        wrapper_class, wrapper_kwargs: a per-env wrapper. The batched step would skip it, so it
            needs ``vec_env_cls`` (SB3's ``DummyVecEnv`` or ``SubprocVecEnv``: envs stepped one
            by one); with the batched env it is a ``ValueError``: wrap the vector env instead.
        env_kwargs: keyword arguments of the id's factory (``{"history": 8, "observation":
            "latent"}``); ``extra_env_kwargs`` are merged into them.
        vec_env_cls, vec_env_kwargs: ``None`` (default): :class:`FoundationWorldVecEnv`, one
            predictor call per step. SB3's ``DummyVecEnv`` shares the predictor but steps envs
            one by one; ``SubprocVecEnv`` gives each process its own predictor (a name is needed).
        monitor_kwargs: keyword arguments of SB3's ``VecMonitor`` (or ``Monitor`` per env).
        predictor, predictor_kwargs: as for :class:`FoundationWorldEnv`; one predictor is made
            and shared (for ``"llm"``: one model, one batched KV cache).
        monitor: wrap in SB3's monitor (episode returns for the logger).

    Each world's ``spec.id`` is ``env_id``.
    """
    from fwm_gym.gym.registration import make_surrogate

    registered = _checked_request(env_id, n_envs, wrapper_class, vec_env_cls)
    kwargs = {**registered.kwargs, "max_episode_steps": registered.max_episode_steps, **(env_kwargs or {}), **extra_env_kwargs}
    predictor, predictor_kwargs = _predictor_arguments(kwargs, predictor, predictor_kwargs)
    subprocess = vec_env_cls is SubprocVecEnv
    if subprocess and not isinstance(predictor, str):
        raise ValueError(f"Expected a predictor name with SubprocVecEnv (each process makes its own), got {type(predictor).__name__}")
    world_kwargs: dict[str, Any] = {}
    if subprocess:
        shared, world_kwargs = predictor, {"predictor_kwargs": predictor_kwargs}
    else:
        shared = make_predictor(predictor, load_spec(kwargs["world_spec"]), **(predictor_kwargs or {})) if isinstance(predictor, str) else predictor
    spec = dataclasses.replace(registered, kwargs={k: named(v) for k, v in kwargs.items()})

    def make_world(rank: int) -> Callable[[], gym.Env]:
        def make() -> gym.Env:
            world = make_surrogate(predictor=shared, **world_kwargs, **kwargs)
            world.unwrapped.spec = spec  # what gym.make would set: spec.id is the FWM id
            if vec_env_cls is None:
                return world
            env: gym.Env = world
            if monitor:
                path = None if monitor_dir is None else os.path.join(monitor_dir, str(rank))
                env = Monitor(env, filename=path, **(monitor_kwargs or {}))
            return wrapper_class(env, **(wrapper_kwargs or {})) if wrapper_class is not None else env

        return make

    fns = [make_world(start_index + i) for i in range(n_envs)]
    venv: VecEnv = FoundationWorldVecEnv(fns) if vec_env_cls is None else vec_env_cls(fns, **(vec_env_kwargs or {}))  # type: ignore[arg-type]
    if seed is not None:
        venv.seed(seed + start_index)
    if vec_env_cls is None and monitor:
        return _vec_monitor(venv, monitor_dir, monitor_kwargs)
    return venv


def _predictor_arguments(kwargs: dict[str, Any], predictor: Any, predictor_kwargs: dict[str, Any] | None) -> tuple[Any, dict[str, Any] | None]:
    """``predictor`` / ``predictor_kwargs`` given as env kwargs (``gym.make`` style) mean the same
    as the arguments: taken out of ``kwargs`` (in place), the env kwargs' first."""
    if "predictor" in kwargs:
        predictor = kwargs.pop("predictor")
    if "predictor_kwargs" in kwargs:
        predictor_kwargs = {**(kwargs.pop("predictor_kwargs") or {}), **(predictor_kwargs or {})}
    return predictor, predictor_kwargs


def _vec_monitor(venv: VecEnv, monitor_dir: str | None, monitor_kwargs: dict[str, Any] | None) -> VecMonitor:
    """One SB3 ``VecMonitor`` around the batched env, writing ``<monitor_dir>/vec.monitor.csv``."""
    if monitor_dir is not None:
        os.makedirs(monitor_dir, exist_ok=True)
    path = None if monitor_dir is None else os.path.join(monitor_dir, "vec")
    return VecMonitor(venv, filename=path, **(monitor_kwargs or {}))
