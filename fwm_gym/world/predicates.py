"""Predicates on the interpretable latent (object centroids), as a registry of typed functions.

The paper's point is that a centroid latent has a physical meaning, so safety is a formula on
it rather than a learned classifier. A world spec names a predicate by its registered kind and
JSON parameters (:class:`PredicateSpec`); :func:`holds` evaluates it on a latent.

A latent is a mapping ``object name -> (x, y)`` in pixels of a frame of ``frame_size``
``(height, width)``. Parameters are given in frame-relative units so that a spec does not
depend on the frame size it is rendered at.

Adding a predicate is writing one function decorated with :func:`predicate`. Its keyword-only
parameters are the JSON parameters: their annotations (``float``, ``int``, ``str``, ``bool``,
``Literal[...]``, :data:`ObjectName`, :class:`PredicateSpec` or a ``Sequence`` of these) and
defaults are checked when a spec loads, and the objects they name against the world's objects:

    >>> @predicate("left_half")
    ... def _left_half(latent: Latent, frame_size: tuple[int, int], *, object: ObjectName) -> bool:
    ...     return latent[object][0] < frame_size[1] / 2
    >>> holds(PredicateSpec("left_half", {"object": "ball"}), {"ball": (10.0, 5.0)}, (100, 100))
    True
    >>> PredicateSpec("left_half", {"object": 3})
    Traceback (most recent call last):
    ...
    ValueError: params.object: expected a string, got 3
    >>> del PREDICATES["left_half"]  # leave the shared registry as it was

The shipped kinds, ``pole_angle``, ``coord_range``, ``min_distance``, ``all_of``, ``any_of`` and
``not``, are registered by :mod:`fwm_gym.world.predicate_kinds` (which :mod:`fwm_gym.world.spec` imports, so
they are there whenever any module of the package is):

    >>> upright = PredicateSpec("pole_angle", {"cart": "c", "pole": "p", "max_abs_angle": 0.785})
    >>> holds(upright, {"c": (50.0, 80.0), "p": (52.0, 60.0)}, (100, 100))
    True
    >>> holds(PredicateSpec("not", {"predicate": upright}), {"c": (50.0, 80.0), "p": (52.0, 60.0)}, (100, 100))
    False
"""

from __future__ import annotations

import dataclasses
import inspect
import math
import types
from collections.abc import Callable, Collection, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal, NewType, TypeVar, Union, get_args, get_origin, get_type_hints

from fwm_gym.world.json_values import MAX_DEPTH, FieldError, brief, check_depth
from fwm_gym.world.json_values import at as _at

__all__ = [
    "PREDICATES",
    "MAX_DEPTH",
    "MAX_PREDICATE_DEPTH",
    "Axis",
    "FieldError",
    "Latent",
    "ObjectName",
    "KindSpec",
    "Predicate",
    "PredicateSpec",
    "brief",
    "check_depth",
    "check_objects",
    "check_params",
    "holds",
    "parse_value",
    "pole_angle",
    "predicate",
]

Latent = Mapping[str, Sequence[float]]
ObjectName = NewType("ObjectName", str)
"""Annotation of a parameter that names an object of the world (checked by :func:`check_objects`)."""
Axis = Literal["x", "y"]

_F = TypeVar("_F", bound=Callable[..., bool])
# bool is a subclass of int: it is refused where a number is expected (``True`` is no angle).
_SCALARS: dict[Any, str] = {float: "a number", int: "an integer", str: "a string", bool: "a boolean"}
MAX_PREDICATE_DEPTH = 8
"""The deepest nesting of predicates (``not`` of ``all_of`` of ...: 4)."""

Check = Callable[[Mapping[str, Any]], Iterable[tuple[str, str]]]


@dataclass(frozen=True)
class Predicate:
    """A registered predicate.

    Attributes:
        name: the kind under which specs name it.
        fn: ``fn(latent, frame_size, **params) -> bool``.
        hints: each keyword parameter's annotation, in signature order.
        required: the parameters without a default.
        check: ``check(params) -> [(param, problem), ...]``: what the types do not say (an
            angle in range, a non-empty list); ``None``: nothing.
    """

    name: str
    fn: Callable[..., bool]
    hints: Mapping[str, Any]
    required: tuple[str, ...]
    check: Check | None = None


PREDICATES: dict[str, Predicate] = {}


_K = TypeVar("_K", bound="KindSpec")


@dataclass(frozen=True)
class KindSpec:
    """A registered ``kind`` with its ``params``, validated on construction (read-only; lists
    stored as tuples, nested predicates as :class:`PredicateSpec`; parameters left out take the
    function's defaults): what :class:`PredicateSpec` and :class:`~fwm_gym.world.rewards.RewardSpec`
    share. A subclass gives :meth:`_parse`, its registry's check of ``params``, and is no
    dataclass of its own, so the hash below stays (a dataclass would hash the mapping)."""

    kind: str
    params: Mapping[str, Any] = field(default_factory=dict)

    @staticmethod
    def _parse(kind: Any, params: Any, path: str) -> Mapping[str, Any]:
        raise NotImplementedError

    def __post_init__(self) -> None:
        object.__setattr__(self, "params", self._parse(self.kind, self.params, ""))

    def __hash__(self) -> int:
        # Keys are unique, so sorting never compares values; frozen values are all hashable.
        return hash((self.kind, tuple(sorted(self.params.items()))))

    def __reduce__(self) -> tuple[type[KindSpec], tuple[str, dict[str, Any]]]:
        return (type(self), (self.kind, dict(self.params)))  # a mapping proxy cannot be pickled

    def to_dict(self) -> dict[str, Any]:
        """The JSON form ``{"kind": ..., "params": {...}}``."""
        return {"kind": self.kind, "params": {name: _plain(value) for name, value in self.params.items()}}

    @classmethod
    def from_dict(cls: type[_K], data: Any, path: str = "") -> _K:
        """Parse the JSON form; errors name the JSON path below ``path``."""
        if not isinstance(data, Mapping):
            raise ValueError(f"{path or 'value'}: expected an object with 'kind' and 'params', got {brief(data)}")
        unknown = sorted(set(data) - {"kind", "params"})
        if unknown:
            raise ValueError(f"{_at(path, str(unknown[0]))}: unknown key; expected one of kind, params")
        if "kind" not in data:
            raise ValueError(f"{_at(path, 'kind')}: missing required key")
        # The kind decides the parameters' types, so it is parsed before them (and only once).
        spec = cls.__new__(cls)
        object.__setattr__(spec, "kind", data["kind"])
        object.__setattr__(spec, "params", cls._parse(data["kind"], data.get("params", {}), path))
        return spec


class PredicateSpec(KindSpec):
    """A registered predicate's kind (see :data:`PREDICATES`) with its parameters."""

    @staticmethod
    def _parse(kind: Any, params: Any, path: str) -> Mapping[str, Any]:
        return _parse_params(kind, params, path)


def _plain(value: Any) -> Any:
    if isinstance(value, KindSpec):
        return value.to_dict()
    if isinstance(value, tuple):
        return [_plain(v) for v in value]
    return value


def _supported(hint: Any) -> bool:
    if hint in _SCALARS or hint is ObjectName or hint is PredicateSpec or get_origin(hint) is Literal:
        return True
    return get_origin(hint) is Sequence and _supported(get_args(hint)[0])


def predicate(name: str, check: Check | None = None) -> Callable[[_F], _F]:
    """Register ``fn(latent, frame_size, *, <params>) -> bool`` as predicate kind ``name``
    (``check``: :attr:`Predicate.check`, run on the parameters given, when a spec loads).

    Raises:
        ValueError: if ``name`` is taken.
        TypeError: if the signature is not two positional parameters then annotated keyword-only
            ones of a supported type.
    """

    def register(fn: _F) -> _F:
        if name in PREDICATES:
            raise ValueError(f"Expected a new predicate name, got {name!r} (already registered)")
        params = list(inspect.signature(fn).parameters.values())
        positional = (inspect.Parameter.POSITIONAL_ONLY, inspect.Parameter.POSITIONAL_OR_KEYWORD)
        if len(params) < 2 or any(p.kind not in positional for p in params[:2]) or any(p.kind is not p.KEYWORD_ONLY for p in params[2:]):
            raise TypeError(f"Expected predicate {name!r} to take (latent, frame_size, *, <params>), got {inspect.signature(fn)}")
        all_hints = get_type_hints(fn)
        hints = {p.name: all_hints.get(p.name) for p in params[2:]}
        for param, hint in hints.items():
            if not _supported(hint):
                raise TypeError(f"Expected a supported annotation for parameter {param!r} of predicate {name!r}, got {hint!r}")
        required = tuple(p.name for p in params[2:] if p.default is p.empty)
        PREDICATES[name] = Predicate(name, fn, types.MappingProxyType(hints), required, check)
        return fn

    return register


def _entry(kind: Any, where: str) -> Predicate:
    entry = PREDICATES.get(kind) if isinstance(kind, str) else None
    if entry is None:
        raise ValueError(f"{where}: Unknown predicate kind {kind!r}; known: {sorted(PREDICATES)}")
    return entry


def _parse_params(kind: Any, params: Any, path: str) -> Mapping[str, Any]:
    entry = _entry(kind, _at(path, "kind"))
    where = _at(path, "params")
    if isinstance(params, Mapping):
        check_depth(params, where)  # before parsing: a chain of 200 nots is refused, not a RecursionError
    checked = check_params(params, entry.hints, entry.required, f"predicate {kind!r}", where)
    for name, problem in entry.check(checked) if entry.check else ():
        raise ValueError(f"{where}.{name}: {problem}")
    if _depth(checked) >= MAX_PREDICATE_DEPTH:
        raise ValueError(f"{where}: predicates nested deeper than {MAX_PREDICATE_DEPTH} levels")
    return checked


def _depth(params: Mapping[str, Any]) -> int:
    """How deep the predicates among ``params`` nest (0: none)."""
    nested = [v for v in params.values() if isinstance(v, PredicateSpec)]
    nested += [x for v in params.values() if isinstance(v, tuple) for x in v if isinstance(x, PredicateSpec)]
    return 1 + max(_depth(p.params) for p in nested) if nested else 0


def check_params(params: Any, hints: Mapping[str, Any], required: Sequence[str], what: str, where: str) -> Mapping[str, Any]:
    """The parameters of a registered kind (a predicate, a reward: ``what`` names it in errors),
    checked against its ``hints`` and frozen; errors name the JSON path ``where``."""
    if not isinstance(params, Mapping):
        raise ValueError(f"{where}: expected an object of parameters, got {brief(params)}")
    for name in params:
        if name not in hints:
            raise ValueError(f"{where}.{name}: unknown parameter of {what}; expected one of {', '.join(hints)}")
    for name in required:
        if name not in params:
            raise ValueError(f"{where}.{name}: missing required parameter of {what}")
    return types.MappingProxyType({name: parse_value(value, hints[name], f"{where}.{name}") for name, value in params.items()})


def parse_value(value: Any, hint: Any, path: str = "") -> Any:
    """Check a JSON value against a type annotation and return it frozen.

    Besides the predicate parameter types, this parses what world specs are made of: dataclasses
    (from objects with exactly their fields), ``X | None`` and ``tuple[X, ...]`` or ``tuple[X, Y]``.
    Lists become tuples, integers become floats where a float is expected.

    Numbers must be finite (a NaN threshold would make every comparison false).

    Raises:
        ValueError: naming the JSON ``path`` of the first value that does not fit.
    """
    where = path or "value"
    origin, args = get_origin(hint), get_args(hint)
    if isinstance(hint, type) and dataclasses.is_dataclass(hint):
        return value if isinstance(value, hint) else _parse_dataclass(value, hint, path)
    if origin is Union or origin is types.UnionType:
        if value is None and type(None) in args:
            return None
        (inner,) = (a for a in args if a is not type(None))
        return parse_value(value, inner, path)
    if origin is Literal:
        if not any(type(value) is type(a) and value == a for a in args):
            raise ValueError(f"{where}: expected one of {', '.join(map(repr, args))}, got {brief(value)}")
        return value
    if origin is tuple or origin is Sequence:
        if not isinstance(value, (list, tuple)):
            raise ValueError(f"{where}: expected a list, got {brief(value)}")
        if origin is tuple and args[-1] is not Ellipsis:
            if len(value) != len(args):
                raise ValueError(f"{where}: expected a list of {len(args)} items, got {brief(value)}")
            return tuple(parse_value(v, a, f"{path}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
        return tuple(parse_value(v, args[0], f"{path}[{i}]") for i, v in enumerate(value))
    scalar = str if hint is ObjectName else hint
    if scalar in _SCALARS:
        expected = (int, float) if scalar is float else scalar
        if not isinstance(value, expected) or (isinstance(value, bool) and scalar is not bool):
            raise ValueError(f"{where}: expected {_SCALARS[scalar]}, got {brief(value)}")
        if scalar is not float:
            return value
        try:
            number = float(value)
        except OverflowError:
            number = math.inf
        if not math.isfinite(number):
            raise ValueError(f"{where}: expected a finite number, got {brief(value)}")
        return number
    raise TypeError(f"{where}: unsupported annotation {hint!r}")


def _parse_dataclass(value: Any, cls: type[Any], path: str) -> Any:
    if issubclass(cls, KindSpec):
        return cls.from_dict(value, path)
    if not isinstance(value, Mapping):
        raise ValueError(f"{path or 'value'}: expected an object, got {brief(value)}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(value) - set(fields))
    if unknown:
        raise ValueError(f"{_at(path, str(unknown[0]))}: unknown key; expected one of {', '.join(sorted(fields))}")
    for name, f in fields.items():
        if name not in value and f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise ValueError(f"{_at(path, name)}: missing required key")
    hints = get_type_hints(cls)
    kwargs = {name: parse_value(v, hints[name], _at(path, name)) for name, v in value.items()}
    try:
        return cls(**kwargs)
    except FieldError as exc:
        if not path:
            raise
        raise ValueError(f"{_at(path, exc.field)}: {exc.message}") from None
    except ValueError as exc:
        if not path:
            raise
        raise ValueError(f"{path}: {exc}") from None


def _objects(value: Any, hint: Any, where: str) -> Iterator[tuple[str, str]]:
    """``(path, object name)`` for every object that a parameter value names."""
    if hint is ObjectName:
        yield where, value
    elif hint is PredicateSpec:
        hints = _entry(value.kind, _at(where, "kind")).hints
        for name, v in value.params.items():
            yield from _objects(v, hints[name], f"{_at(where, 'params')}.{name}")
    elif get_origin(hint) is Sequence:
        for i, v in enumerate(value):
            yield from _objects(v, get_args(hint)[0], f"{where}[{i}]")


def check_objects(pred: PredicateSpec, object_names: Collection[str], path: str = "") -> None:
    """Raise ``ValueError`` (naming the JSON path) if ``pred`` or a nested predicate names an unknown object."""
    unknown = [(where, name) for where, name in _objects(pred, PredicateSpec, path) if name not in object_names]
    if unknown:
        raise ValueError(f"{unknown[0][0]}: unknown objects {[name for _, name in unknown]}; objects: {list(object_names)}")


def holds(pred: PredicateSpec, latent: Latent, frame_size: tuple[int, int]) -> bool:
    """Whether ``pred`` holds on a latent (``name -> (x, y)`` pixels) of a frame of ``frame_size``."""
    return bool(_entry(pred.kind, "kind").fn(latent, frame_size, **pred.params))


def pole_angle(latent: Latent, cart: str, pole: str, frame_size: tuple[int, int], pivot_dy: float = 0.0) -> float:
    """Angle of the pole from the vertical, in radians, positive when it leans right.

    The pivot is the cart's centroid moved up by ``pivot_dy`` (a fraction of the frame height);
    the angle is that of the line from the pivot to the pole's centroid (the paper computes the
    angle "by the centroids of the cart and pole").
    """
    cx, cy = latent[cart]
    px, py = latent[pole]
    pivot_y = cy - pivot_dy * frame_size[0]
    return math.atan2(px - cx, pivot_y - py)
