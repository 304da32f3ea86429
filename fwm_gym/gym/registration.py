"""Gymnasium registration of the worlds of :mod:`fwm_gym.world.worlds`, and the surrogates' factory.

Real worlds (``fwm/...``) are fwm-gym's own pymunk environments in ``fwm_envs``; surrogates
(``FWM-...``) wrap a real world in :class:`~fwm_gym.gym.wrapper.FoundationWorldEnv` with its world
spec. ``import fwm_gym`` calls :func:`register_worlds`.

A mistyped surrogate id (``gym.make("FWM-CartPol-v0")``, ``"fwm-cartpole-v0"``,
``"FWM-MountainCar-v0"``) is refused by Gymnasium with the closest name of its whole registry,
which can be a plain env (``MountainCar``). :func:`register_worlds` therefore also wraps
Gymnasium's name check so that an unknown name with the ``FWM-`` prefix (any case) is refused
with fwm-gym's ids and the closest of them; every other name is checked as before.
"""

from __future__ import annotations

import difflib
import os
from typing import Any

import gymnasium as gym
from gymnasium.envs.registration import register, registry

from fwm_gym.gym.wrapper import FoundationWorldEnv
from fwm_gym.world.spec import WorldSpec
from fwm_gym.world.worlds import all_worlds

__all__ = ["SURROGATE_PREFIX", "headless_pygame", "make_surrogate", "register_worlds", "surrogate_ids", "unknown_surrogate"]

SURROGATE_PREFIX = "FWM-"
"""The prefix of every surrogate (imagined world) id."""


def headless_pygame() -> bool:
    """Point SDL at its dummy video driver where there is no display to open (neither
    ``DISPLAY`` nor ``WAYLAND_DISPLAY`` set) and the user chose no driver: Gymnasium's
    pygame renderers draw ``rgb_array`` frames off screen either way, and SDL otherwise prints
    "XDG_RUNTIME_DIR is invalid" for every env it renders. Returns whether it set it."""
    if os.environ.get("SDL_VIDEODRIVER") or os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"):
        return False
    os.environ["SDL_VIDEODRIVER"] = "dummy"
    return True


def make_surrogate(
    real_id: str,
    world_spec: str | dict[str, Any] | WorldSpec,
    render_mode: str | None = "rgb_array",
    real_kwargs: dict[str, Any] | None = None,
    **kwargs: Any,
) -> FoundationWorldEnv:
    """The imagined world of ``gym.make(real_id, render_mode="rgb_array", **real_kwargs)``.

    Args:
        real_id: the real env's Gymnasium id.
        world_spec: its world spec (a shipped name, a ``.json`` path, a dict or a spec).
        render_mode: ``"rgb_array"`` or ``None`` (then ``render()`` returns ``None``); an imagined
            world renders only frames. The real env always renders ``"rgb_array"``: its frames
            are the reset frames.
        real_kwargs: keyword arguments of the real env.
        **kwargs: keyword arguments of :class:`FoundationWorldEnv`.
    """
    if render_mode not in (None, "rgb_array"):
        raise ValueError(f"Expected render_mode None or 'rgb_array' (imagined worlds render only frames), got {render_mode!r}")
    headless_pygame()
    real = gym.make(real_id, render_mode="rgb_array", **(real_kwargs or {}))
    return FoundationWorldEnv(real, world_spec=world_spec, render_mode=render_mode, **kwargs)


make_surrogate.metadata = FoundationWorldEnv.metadata  # type: ignore[attr-defined]  # read by gym.make's render-mode check


def register_worlds() -> list[str]:
    """Register every world's real env (own worlds only) and surrogate; ids already in
    Gymnasium's registry are left as they are (a second ``import`` or a reload).

    Returns:
        The ids registered by this call.
    """
    entries: list[tuple[str, dict[str, Any]]] = []
    for world in all_worlds():
        if world.entry_point is not None:
            entries.append((world.real_id, {"entry_point": world.entry_point, "max_episode_steps": world.max_episode_steps}))
        surrogate = {
            "entry_point": "fwm_gym.gym.registration:make_surrogate",
            "vector_entry_point": "fwm_gym.gym.vector:vector_entry_point",  # gym.make_vec: one batched predictor
            "kwargs": {"real_id": world.real_id, "world_spec": world.spec_name, **world.surrogate_kwargs},
            "max_episode_steps": world.world_spec.max_episode_steps,
        }
        entries.append((world.surrogate_id, surrogate))
    added = []
    for env_id, options in entries:
        if env_id not in registry:
            register(id=env_id, **options)
            added.append(env_id)
    _suggest_surrogates()
    return added


def surrogate_ids() -> list[str]:
    """The registered ``FWM-*`` ids, sorted."""
    return sorted(env_id for env_id in registry if env_id.startswith(SURROGATE_PREFIX))


def unknown_surrogate(name: str) -> str:
    """The message for ``name`` (an id's name, without its version), which looks like a
    surrogate's but is not registered: fwm-gym's ids and the closest of them."""
    ids = surrogate_ids()

    def core(text: str) -> str:  # the part after the prefix, case folded: "FWM-CartPole" -> "cartpole"
        return text.lower().removeprefix(SURROGATE_PREFIX.lower().rstrip("-")).lstrip("-_/ ")

    by_core = {core(i.rpartition("-v")[0]): i for i in ids}
    close = difflib.get_close_matches(core(name), list(by_core), n=1)
    hint = f" Did you mean `{by_core[close[0]]}`?" if close else ""
    return f"Environment `{name}` doesn't exist.{hint} fwm-gym's imagined worlds: {', '.join(ids)}"


def _suggest_surrogates() -> None:
    """Wrap Gymnasium's ``_check_name_exists`` (called by ``gym.make`` and ``gym.spec`` for an
    id it cannot find) so that a ``FWM-``-like name gets :func:`unknown_surrogate`'s message.
    Done once; left alone where a Gymnasium release has no such function."""
    from gymnasium.envs import registration as gym_registration

    original = getattr(gym_registration, "_check_name_exists", None)
    if original is None or getattr(original, "fwm_gym", False):
        return

    def check(ns: str | None, name: str) -> None:
        try:
            original(ns, name)
        except gym.error.NameNotFound:
            if ns is None and name.upper().startswith(SURROGATE_PREFIX.rstrip("-")):
                raise gym.error.NameNotFound(unknown_surrogate(name)) from None
            raise

    check.fwm_gym = True  # type: ignore[attr-defined]
    gym_registration._check_name_exists = check
