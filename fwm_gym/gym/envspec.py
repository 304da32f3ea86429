"""Gymnasium specs of imagined envs: JSON-safe, never a copy of a model.

Gymnasium deep-copies env specs (every wrapper's ``spec`` does), and an env made with
``predictor=<a shared LLM predictor>`` carries that object in its spec's kwargs: a copy would
duplicate the model. Here a live object is written by its type's name instead, so a spec is
data (it serialises with ``to_json``) and re-making an env from it asks for a named predictor.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from gymnasium.envs.registration import EnvSpec, WrapperSpec

from fwm_gym.world.spec import WorldSpec

__all__ = ["named", "imagined_spec", "SURROGATE_ENTRY_POINT"]

SURROGATE_ENTRY_POINT = "fwm_gym.gym.registration:make_surrogate"


def named(value: Any) -> Any:
    """``value`` as a spec holds it: data as is, a world spec as its dict, a live object by name."""
    if isinstance(value, WorldSpec):
        return value.to_dict()
    return value if value is None or isinstance(value, (str, int, float, bool, dict, list, tuple)) else f"<{type(value).__name__}>"


def imagined_spec(env: Any) -> EnvSpec | None:
    """The spec of a ``FoundationWorldEnv``: the FWM id's own when ``gym.make`` made it (it sets
    the spec on the real env), else the real env's with this wrapper added; kwargs made
    :func:`named`, ``nondeterministic`` when the predictor cannot be seeded (a remote server)."""
    made = env.unwrapped.spec
    by_hand = made is None or made.entry_point != SURROGATE_ENTRY_POINT
    inner = env.env.spec if by_hand else made
    if inner is None:
        return None
    cls = type(env)
    me = (WrapperSpec(cls.__name__, f"{cls.__module__}:{cls.__name__}", env._saved_kwargs),) if by_hand else ()
    return dataclasses.replace(
        inner,
        kwargs={k: named(v) for k, v in inner.kwargs.items()},
        additional_wrappers=inner.additional_wrappers + me,
        nondeterministic=inner.nondeterministic or not env.predictor.deterministic,
    )
