"""World specs: everything that makes a pixel environment an imagined world, as plain data.

A :class:`WorldSpec` names the objects to segment (and their colours), the coordinates the
predictor must forecast, the safety predicate of the paper, reward and termination, the prompt
fragments of Algorithm 1 and the defaults (history length ``m``, horizon ``k``, frame size). It
holds only names, numbers and strings, so it round-trips through JSON and can live in a
Gymnasium ``EnvSpec``'s kwargs. :meth:`WorldSpec.from_dict` checks every key and type against
the dataclasses' annotations, then that the values make sense (finite numbers, sizes and
counts in range, the prompt's format fields, object names, nesting depth), and names the JSON
path of the first error (``objects[1].name: ...``): a spec that loads round-trips through JSON.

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
import math
import re
import string
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import fwm_gym.world.predicate_kinds  # noqa: F401  (registers the shipped predicate kinds)
from fwm_gym.world.constraints import RigidLink, check_constraint
from fwm_gym.world.headings import Heading, check_headings
from fwm_gym.world.json_values import FieldError, brief, check_depth
from fwm_gym.world.links import Pivot, check_pivots
from fwm_gym.world.predicates import Axis, PredicateSpec, check_objects, parse_value
from fwm_gym.world.regions import StaticSpec, check_crop, check_point, check_statics
from fwm_gym.world.rest import RestSpec, check_rest
from fwm_gym.world.rewards import RewardSpec, check_reward_objects
from fwm_gym.world.spec_fields import LIMITS, named_colors, rgb

__all__ = [
    "LIMITS",
    "ObjectSpec",
    "PredicateSpec",
    "PromptSpec",
    "RewardSpec",
    "RigidLink",
    "StaticSpec",
    "WorldSpec",
    "builtin_specs",
    "load_spec",
]

_COORDS: tuple[Axis, ...] = ("x", "y")


def _check_format(template: Any, field: str, allowed: str, sample: Any) -> None:
    """``template`` formats with only the field ``{allowed}`` (no attribute, index, nested field
    or width past 99), on one line."""
    if not isinstance(template, str):
        raise FieldError(field, f"expected a string, got {brief(template)}")
    if len(template) > LIMITS["text"]:
        raise FieldError(field, f"expected at most {LIMITS['text']} characters, got {len(template)}")
    if "\n" in template:
        raise FieldError(field, f"expected a single-line fragment (each step is one line), got {brief(template)}")
    try:
        for _, name, spec, _ in string.Formatter().parse(template):
            if name is not None and name != allowed:
                raise FieldError(field, f"expected only the field {{{allowed}}}, got {{{name}}} in {brief(template)}")
            if spec and ("{" in spec or any(len(d) > 2 for d in re.findall(r"\d+", spec))):
                raise FieldError(field, f"expected a plain format spec (a width below 100) for {{{allowed}}}, got {spec!r}")
        template.format(**{allowed: sample})
    except FieldError:
        raise
    except (KeyError, IndexError, ValueError, TypeError, AttributeError) as exc:
        raise FieldError(field, f"expected a format string using only the field {{{allowed}}}, got {brief(template)} ({exc})") from None


def _in_range(value: Any, field: str, low: float, high: float, what: str) -> None:
    if (
        isinstance(value, bool)
        or not isinstance(value, (int, float))
        or not (isinstance(value, int) or math.isfinite(value))
        or not low <= value <= high
    ):
        raise FieldError(field, f"expected {what} in [{low}, {high}], got {brief(value)}")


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
        pivot: where the object is hinged to another (the pole on the cart): its rebuilt pixels
            turn about that pivot as its centroid's angle around it changes
            (:mod:`fwm_gym.world.links`); ``None``: they are only shifted.
        at: where to look for this object among others of the same colours (``(x, y)``, pixels
            of the frame): objects that share their colours are *instances* of one colour, told
            apart by the colour segmenter as connected components, the first frame's nearest
            ``at``, later frames' nearest the previous centroid (:mod:`fwm_gym.pipeline.segment.instances`).
            ``None``: the object has colours of its own.
        heading: this object is a heading point of another, free body (the lander): no
            colours (``[]``), placed where a point fixed on that body has turned to
            (:mod:`fwm_gym.world.headings`), so that the latent carries the body's turn.
    """

    name: str
    colors: tuple[tuple[int, int, int], ...]
    coords: tuple[Axis, ...] = _COORDS
    pivot: Pivot | None = None
    at: tuple[float, float] | None = None
    heading: Heading | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "colors", named_colors(self.name, self.colors, required=self.heading is None))
        coords = tuple(self.coords)
        if not coords or any(c not in _COORDS for c in coords) or len(set(coords)) != len(coords):
            raise FieldError("coords", f"expected coords of object {self.name!r} to be a non-empty subset of {_COORDS}, got {brief(self.coords)}")
        object.__setattr__(self, "coords", tuple(c for c in _COORDS if c in coords))
        object.__setattr__(self, "at", check_point(self.at, "at"))

    @property
    def hinge(self) -> Pivot | None:
        """Where the object turns about another: its ``pivot``, or for a heading point the
        body's centroid."""
        return Pivot(self.heading.of) if self.heading is not None else self.pivot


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
        if isinstance(self.decimals, bool) or not isinstance(self.decimals, int) or not 1 <= self.decimals <= 4:
            raise FieldError("decimals", f"expected 1 <= decimals <= 4, got {brief(self.decimals)}")
        if not isinstance(self.r1, str) or len(self.r1) > LIMITS["text"]:
            raise FieldError("r1", f"expected a string of at most {LIMITS['text']} characters, got {brief(self.r1)}")
        for name in ("r2", "r3"):
            _check_format(getattr(self, name), name, "t", 0)
        _check_format(self.action_format, "action_format", "a", "1")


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
        reward: the reward of an imagined step, a registered kind of :mod:`fwm_gym.world.rewards` on
            the latent (default: 1 every step). A spec written with the older
            ``reward_per_step: v`` reads as ``{"kind": "constant", "params": {"value": v}}``.
        prompt: Algorithm 1's fragments.
        history: ``m``, the number of real frames gathered at reset.
        horizon: ``k``, the safety-prediction horizon used by the evaluation tools.
        max_episode_steps: imagined steps before truncation.
        max_step_fraction: a predicted displacement larger than this fraction of the frame's
            larger side in one step is treated as unusable (the fallback is used and counted).
        constraints: what the world's geometry keeps fixed, applied to every imagined step
            whichever predictor answered (:mod:`fwm_gym.world.constraints`: the pole's rigid link to
            the cart's pivot). A spec derived from a shipped cart pole with other objects must
            drop them (``constraints=[]``): they name the cart and the pole.
        crop: ``[top, left, bottom, right]`` pixels of the rendered frame cut out before it is
            resized to ``frame_size`` (:mod:`fwm_gym.world.regions`); ``None``: the whole frame.
        static: static objects (walls, bricks): segmented so that their pixels belong to no
            moving object, never in the latent (:class:`~fwm_gym.world.regions.StaticSpec`).
        rest: the episode also ends when a body has come to rest, over its last steps
            (:class:`~fwm_gym.world.rest.RestSpec`: the lander's +100); ``None``: never.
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
    crop: tuple[int, int, int, int] | None = None
    static: tuple[StaticSpec, ...] = ()
    rest: RestSpec | None = None

    def __post_init__(self) -> None:
        side = LIMITS["frame_side"]
        try:
            h, w = (int(v) for v in self.frame_size)
        except (TypeError, ValueError, OverflowError):
            raise FieldError("frame_size", f"expected a frame size (height, width), got {brief(self.frame_size)}") from None
        if not (8 <= h <= side and 8 <= w <= side):
            raise FieldError("frame_size", f"expected a frame size of at least 8x8 and at most {side}x{side}, got {brief(self.frame_size)}")
        object.__setattr__(self, "frame_size", (h, w))
        object.__setattr__(self, "background", rgb(self.background, "background", "background"))
        objects = tuple(self.objects)
        if not objects:
            raise FieldError("objects", "expected at least one object in the world spec, got none")
        if len(objects) > LIMITS["objects"]:
            raise FieldError("objects", f"expected at most {LIMITS['objects']} objects, got {len(objects)}")
        names = [o.name for o in objects]
        for i, n in enumerate(names):
            if n in names[:i]:
                raise FieldError(f"objects[{i}].name", f"expected unique object names, got {n!r} twice")
        object.__setattr__(self, "objects", objects)
        check_headings([(o.name, o.heading, bool(o.colors), o.pivot is not None) for o in objects])
        check_pivots([(o.name, o.hinge) for o in objects])
        object.__setattr__(self, "crop", check_crop(self.crop))
        object.__setattr__(self, "static", tuple(self.static))
        check_statics(self.static, names, (h, w))
        _in_range(self.history, "history", 1, LIMITS["history"], "history m, an integer,")
        _in_range(self.horizon, "horizon", 1, LIMITS["horizon"], "horizon k, an integer,")
        _in_range(self.max_episode_steps, "max_episode_steps", 1, LIMITS["max_episode_steps"], "an integer")
        for name in ("history", "horizon", "max_episode_steps"):
            if not isinstance(getattr(self, name), int):
                raise FieldError(name, f"expected an integer, got {brief(getattr(self, name))}")
        if isinstance(self.max_step_fraction, bool) or not isinstance(self.max_step_fraction, (int, float)) or not 0 < self.max_step_fraction <= 1:
            raise FieldError("max_step_fraction", f"expected 0 < max_step_fraction <= 1, got {brief(self.max_step_fraction)}")
        check_objects(self.safety, names, "safety")
        if self.termination is not None:
            check_objects(self.termination, names, "termination")
        check_reward_objects(self.reward, names, "reward")
        if self.rest is not None:
            check_rest(self.rest, names)
        for param, problem in _REWARD_CHECKS.get(self.reward.kind, _no_check)(self.reward.params):
            raise FieldError(f"reward.params.{param}", problem)
        object.__setattr__(self, "constraints", tuple(self.constraints))
        for i, c in enumerate(self.constraints):
            check_constraint(c, {o.name: o.coords for o in objects}, f"constraints[{i}]")
            _in_range(c.pivot_dy, f"constraints[{i}].pivot_dy", -1, 1, "a fraction of the frame height")

    @property
    def object_names(self) -> tuple[str, ...]:
        return tuple(o.name for o in self.objects)

    @property
    def heading_points(self) -> tuple[str, ...]:
        """The objects that are heading points of another (:mod:`fwm_gym.world.headings`)."""
        return tuple(o.name for o in self.objects if o.heading is not None)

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
    def from_dict(cls, data: Mapping[str, Any]) -> WorldSpec:
        """Parse the JSON form, checking every key, type and value (errors name the JSON path;
        ``$`` is the top level)."""
        if not isinstance(data, Mapping):
            raise ValueError(f"$: expected a JSON object (a world spec), got {type(data).__name__} {brief(data)}")
        check_depth(data)
        if "reward_per_step" in data:
            if "reward" in data:
                raise ValueError("reward_per_step: give either reward or the older reward_per_step, not both")
            data = {**data, "reward": {"kind": "constant", "params": {"value": data["reward_per_step"]}}}
            del data["reward_per_step"]
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"{unknown[0]}: Unknown world spec fields {unknown}; expected some of {sorted(known)}")
        data = dict(data)
        reward = RewardSpec.from_dict(data.pop("reward"), "reward") if "reward" in data else None
        spec: WorldSpec = parse_value(data, cls)
        return spec if reward is None else spec.replace(reward=reward)

    @classmethod
    def from_json(cls, text: str | bytes) -> WorldSpec:
        """Parse a spec's JSON text (see :meth:`from_dict`); text that is not JSON is a
        ``ValueError`` too."""
        try:
            data = json.loads(text)
        except RecursionError:
            raise ValueError(f"$: nested deeper than {MAX_JSON_NESTING} levels of lists and objects") from None
        except ValueError as exc:  # json.JSONDecodeError, an integer of too many digits, bad UTF-8
            raise ValueError(f"$: not a JSON document: {exc}") from None
        return cls.from_dict(data)


MAX_JSON_NESTING = 32  # what json.loads could nest is refused by from_dict's check_depth


def _no_check(params: Mapping[str, Any]) -> Iterator[tuple[str, str]]:
    return iter(())


def _check_lander(params: Mapping[str, Any]) -> Iterator[tuple[str, str]]:
    for name in ("half_x", "half_y"):
        if name in params and not params[name] > 0:
            yield name, f"expected a half extent > 0 (a fraction of the frame), got {params[name]!r}"
    if params.get("landing_speed", 0.0) < 0:
        yield "landing_speed", f"expected a speed >= 0, got {params['landing_speed']!r}"


_REWARD_CHECKS = {"lander_shaping": _check_lander}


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
    names = builtin_specs()
    if text.endswith(".json") or (text not in names and Path(text).is_file()):
        return _read_spec_file(Path(text))
    if text not in names:
        raise ValueError(f"Unknown world spec {text!r}; shipped specs: {names} (or pass a .json path)")
    return WorldSpec.from_json(resources.files("fwm_gym").joinpath("specs").joinpath(f"{text}.json").read_text())  # one part a call: Python 3.10


def _read_spec_file(path: Path) -> WorldSpec:
    """A spec file parsed; a missing or unreadable file is one ``ValueError`` line naming it (a
    bad value one naming the JSON path, as :meth:`WorldSpec.from_json` says)."""
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise ValueError(f"World spec file not found: {str(path)!r} (make one with: fwm-gym spec ENV_ID)") from None
    except OSError as exc:
        raise ValueError(f"Cannot read the world spec file {str(path)!r}: {exc.strerror or exc}") from None
    return WorldSpec.from_json(data)
