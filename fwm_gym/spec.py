"""World specs: everything that makes a pixel environment an imagined world, as plain data.

A :class:`WorldSpec` names the objects to segment (and their colours), the coordinates the
predictor must forecast, the safety predicate of the paper, reward and termination, the prompt
fragments of Algorithm 1 and the defaults (history length ``m``, horizon ``k``, frame size). It
holds only names, numbers and strings, so it round-trips through JSON and can live in a
Gymnasium ``EnvSpec``'s kwargs. :meth:`WorldSpec.from_dict` checks every key and type against
the dataclasses' annotations and names the JSON path of the first error.

Example:
    >>> spec = load_spec("cartpole")
    >>> spec.object_names
    ('cart', 'pole')
    >>> WorldSpec.from_json(spec.to_json()) == spec
    True
    >>> WorldSpec.from_dict({**spec.to_dict(), "history": "4"})
    Traceback (most recent call last):
    ...
    ValueError: history: expected an integer, got '4'
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

from fwm_gym.constraints import RigidLink, check_constraint
from fwm_gym.predicates import Axis, PredicateSpec, check_objects, parse_value
from fwm_gym.rewards import RewardSpec, check_reward_objects

__all__ = [
    "ObjectSpec",
    "PredicateSpec",
    "PromptSpec",
    "RewardSpec",
    "RigidLink",
    "WorldSpec",
    "builtin_specs",
    "load_spec",
]

_COORDS: tuple[Axis, ...] = ("x", "y")


def _rgb(value: Any, what: str) -> tuple[int, int, int]:
    try:
        rgb = tuple(int(v) for v in value)
    except TypeError as exc:
        raise ValueError(f"Expected {what} to be an RGB triple, got {value!r}") from exc
    if len(rgb) != 3 or not all(0 <= v <= 255 for v in rgb):
        raise ValueError(f"Expected {what} to be an RGB triple in [0, 255], got {value!r}")
    return rgb


@dataclass(frozen=True)
class ObjectSpec:
    """One object of the world.

    Attributes:
        name: the object's name in prompts, ``info`` and predicates (``[a-z_][a-z0-9_]*``).
        colors: reference RGB colours of the object's pixels in the rendered frame. The colour
            segmenter assigns a pixel to the object whose colour explains it best (anti-aliased
            edges are blends of an object colour and the background).
        coords: the coordinates the predictor forecasts. A coordinate left out (the cart's
            height, say) is held at its last value: it is written into the prompt history by
            the template, never generated.
    """

    name: str
    colors: tuple[tuple[int, int, int], ...]
    coords: tuple[Axis, ...] = _COORDS

    def __post_init__(self) -> None:
        if not self.name.isidentifier() or self.name != self.name.lower():
            raise ValueError(f"Expected a lower-case identifier as object name, got {self.name!r}")
        colors = tuple(_rgb(c, f"colour of object {self.name!r}") for c in self.colors)
        if not colors:
            raise ValueError(f"Expected at least one colour for object {self.name!r}, got none")
        object.__setattr__(self, "colors", colors)
        coords = tuple(self.coords)
        if not coords or any(c not in _COORDS for c in coords) or len(set(coords)) != len(coords):
            raise ValueError(f"Expected coords of object {self.name!r} to be a non-empty subset of {_COORDS}, got {self.coords!r}")
        object.__setattr__(self, "coords", tuple(c for c in _COORDS if c in coords))


@dataclass(frozen=True)
class PromptSpec:
    """The prompt fragments of Algorithm 1, completion style.

    The prompt is ``r1`` followed by one line per history step, ``r2`` formatted with the step
    index ``t`` and followed by the objects' centroids and the action, and ends with ``r3``
    formatted with the next index: the open line that the model completes. Embedded base models
    (no chat template) continue such a table far more reliably than they answer a question.

    Attributes:
        r1: instructions at the top of the prompt.
        r2: the start of each history line, e.g. ``"t={t}: "``.
        r3: the start of the line to predict, e.g. ``"t={t}: "``.
        decimals: digits after the decimal point of every centroid (at least 1: the number
            grammar ends a number after its last decimal, so no end token is needed).
        action_format: how an action is written, formatted with ``a``.
    """

    r1: str
    r2: str = "t={t}: "
    r3: str = "t={t}: "
    decimals: int = 1
    action_format: str = "action={a}"

    def __post_init__(self) -> None:
        if not 1 <= int(self.decimals) <= 4:
            raise ValueError(f"Expected 1 <= decimals <= 4, got {self.decimals!r}")
        for name in ("r2", "r3"):
            template = getattr(self, name)
            try:
                template.format(t=0)
            except (KeyError, IndexError) as exc:
                raise ValueError(f"Expected {name} to use only the field {{t}}, got {template!r}") from exc
        if "\n" in self.r2 or "\n" in self.r3:
            raise ValueError("Expected r2 and r3 to be single-line fragments (each step is one line)")


@dataclass(frozen=True)
class WorldSpec:
    """Everything that makes a pixel environment an imagined world.

    Attributes:
        name: short name of the world.
        frame_size: ``(height, width)`` of the observation; real frames are resized to it.
        background: RGB colour of the empty scene (fills pixels that no frame ever showed).
        objects: the objects, in drawing order (later objects are drawn on top).
        safety: the safety predicate phi of the paper, evaluated on the latent.
        termination: the episode ends when this predicate is *false* (``None``: never).
        reward: the reward of an imagined step, a registered kind of :mod:`fwm_gym.rewards` on
            the latent (default: 1 every step). A spec written with the older
            ``reward_per_step: v`` reads as ``{"kind": "constant", "params": {"value": v}}``.
        prompt: Algorithm 1's fragments.
        history: ``m``, the number of real frames gathered at reset.
        horizon: ``k``, the safety-prediction horizon used by the evaluation tools.
        max_episode_steps: imagined steps before truncation.
        max_step_fraction: a predicted displacement larger than this fraction of the frame's
            larger side in one step is treated as unusable (the fallback is used and counted).
        constraints: what the world's geometry keeps fixed, applied to every imagined step
            whichever predictor answered (:mod:`fwm_gym.constraints`: the pole's rigid link to
            the cart's pivot). A spec derived from a shipped cart pole with other objects must
            drop them (``constraints=[]``): they name the cart and the pole.
    """

    name: str
    frame_size: tuple[int, int]
    background: tuple[int, int, int]
    objects: tuple[ObjectSpec, ...]
    safety: PredicateSpec
    prompt: PromptSpec
    termination: PredicateSpec | None = None
    reward: RewardSpec = RewardSpec("constant", {"value": 1.0})
    history: int = 4
    horizon: int = 10
    max_episode_steps: int = 200
    max_step_fraction: float = 0.25
    constraints: tuple[RigidLink, ...] = ()

    def __post_init__(self) -> None:
        h, w = (int(v) for v in self.frame_size)
        if h < 8 or w < 8:
            raise ValueError(f"Expected a frame size of at least 8x8, got {self.frame_size!r}")
        object.__setattr__(self, "frame_size", (h, w))
        object.__setattr__(self, "background", _rgb(self.background, "background"))
        objects = tuple(self.objects)
        if not objects:
            raise ValueError("Expected at least one object in the world spec, got none")
        names = [o.name for o in objects]
        if len(set(names)) != len(names):
            raise ValueError(f"Expected unique object names, got {names!r}")
        object.__setattr__(self, "objects", objects)
        if int(self.history) < 1:
            raise ValueError(f"Expected history m >= 1, got {self.history!r}")
        if int(self.horizon) < 1:
            raise ValueError(f"Expected horizon k >= 1, got {self.horizon!r}")
        if not 0 < float(self.max_step_fraction) <= 1:
            raise ValueError(f"Expected 0 < max_step_fraction <= 1, got {self.max_step_fraction!r}")
        check_objects(self.safety, names, "safety")
        if self.termination is not None:
            check_objects(self.termination, names, "termination")
        check_reward_objects(self.reward, names, "reward")
        object.__setattr__(self, "constraints", tuple(self.constraints))
        for i, c in enumerate(self.constraints):
            check_constraint(c, {o.name: o.coords for o in objects}, f"constraints[{i}]")

    @property
    def object_names(self) -> tuple[str, ...]:
        return tuple(o.name for o in self.objects)

    def object(self, name: str) -> ObjectSpec:
        for o in self.objects:
            if o.name == name:
                return o
        raise KeyError(f"No object {name!r} in world {self.name!r}; objects: {self.object_names}")

    def replace(self, **changes: Any) -> WorldSpec:
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """The JSON form: nested specs become dicts and tuples lists."""
        plain: dict[str, Any] = _plain(self)
        return plain

    def to_json(self, indent: int | None = None) -> str:
        return json.dumps(self.to_dict(), indent=indent, sort_keys=True)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> WorldSpec:
        """Parse the JSON form, checking every key and type (errors name the JSON path)."""
        if isinstance(data, dict) and "reward_per_step" in data:
            if "reward" in data:
                raise ValueError("reward_per_step: give either reward or the older reward_per_step, not both")
            data = {**data, "reward": {"kind": "constant", "params": {"value": data["reward_per_step"]}}}
            del data["reward_per_step"]
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - known if isinstance(data, dict) else set()
        if unknown:
            raise ValueError(f"Unknown world spec fields {sorted(unknown)}; expected some of {sorted(known)}")
        data = dict(data)
        reward = RewardSpec.from_dict(data.pop("reward"), "reward") if "reward" in data else None
        spec: WorldSpec = parse_value(data, cls)
        return spec if reward is None else spec.replace(reward=reward)

    @classmethod
    def from_json(cls, text: str) -> WorldSpec:
        return cls.from_dict(json.loads(text))


def _plain(value: Any) -> Any:
    # Not dataclasses.asdict: it deep-copies the predicates' read-only params, which fails.
    if isinstance(value, (PredicateSpec, RewardSpec)):
        return value.to_dict()
    if dataclasses.is_dataclass(value):
        return {f.name: _plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, tuple):
        return [_plain(v) for v in value]
    return value


def builtin_specs() -> list[str]:
    """Names of the specs shipped in ``fwm_gym/specs``."""
    folder = resources.files("fwm_gym").joinpath("specs")
    return sorted(p.name[: -len(".json")] for p in folder.iterdir() if p.name.endswith(".json"))


def load_spec(spec: str | Path | dict[str, Any] | WorldSpec) -> WorldSpec:
    """A world spec from a shipped name (``"cartpole"``), a JSON file path, a dict or a spec."""
    if isinstance(spec, WorldSpec):
        return spec
    if isinstance(spec, dict):
        return WorldSpec.from_dict(spec)
    text = str(spec)
    if text.endswith(".json"):
        return WorldSpec.from_json(Path(text).read_text())
    names = builtin_specs()
    if text not in names:
        raise ValueError(f"Unknown world spec {text!r}; shipped specs: {names} (or pass a .json path)")
    return WorldSpec.from_json(resources.files("fwm_gym").joinpath("specs", f"{text}.json").read_text())
