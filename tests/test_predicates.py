import copy
import json
import pickle

import pytest

from fwm_gym.world.predicates import PREDICATES, ObjectName, PredicateSpec, holds, predicate
from fwm_gym.world.spec import WorldSpec, builtin_specs, load_spec


def _cartpole():
    return load_spec("cartpole").to_dict()


@pytest.mark.parametrize(
    "params, message",
    [
        ({"cart": "cart", "pole": "pole"}, r"^safety\.params\.max_abs_angle: missing required parameter of predicate 'pole_angle'$"),
        (
            {"cart": "cart", "pole": "pole", "max_abs_angle": 1.0, "tilt": 2},
            r"^safety\.params\.tilt: unknown parameter of predicate 'pole_angle'",
        ),
        ({"cart": "cart", "pole": "pole", "max_abs_angle": "0.5"}, r"^safety\.params\.max_abs_angle: expected a number, got '0\.5'$"),
        ({"cart": "cart", "pole": "pole", "max_abs_angle": True}, r"^safety\.params\.max_abs_angle: expected a number, got True$"),
        ({"cart": 1, "pole": "pole", "max_abs_angle": 1.0}, r"^safety\.params\.cart: expected a string, got 1$"),
    ],
)
def test_bad_params_name_their_path(params, message):
    data = _cartpole()
    data["safety"] = {"kind": "pole_angle", "params": params}
    with pytest.raises(ValueError, match=message):
        WorldSpec.from_dict(data)


def test_bad_axis_literal_in_nested_predicate():
    data = _cartpole()
    data["termination"]["params"]["predicates"][1]["params"]["axis"] = "z"
    with pytest.raises(ValueError, match=r"^termination\.params\.predicates\[1\]\.params\.axis: expected one of 'x', 'y', got 'z'$"):
        WorldSpec.from_dict(data)


def test_unknown_object_in_nested_all_of():
    data = _cartpole()
    data["termination"]["params"]["predicates"][1]["params"]["object"] = "ghost"
    with pytest.raises(ValueError, match=r"^termination\.params\.predicates\[1\]\.params\.object: unknown objects \['ghost'\]"):
        WorldSpec.from_dict(data)


@pytest.mark.parametrize(
    "edit, message",
    [
        (
            lambda d: d["objects"][1].update(colour=[1, 2, 3]),
            r"^objects\[1\]\.colour: unknown key; expected one of at, colors, coords, heading, name, pivot$",
        ),
        (lambda d: d["prompt"].update(r4="x"), r"^prompt\.r4: unknown key"),
        (lambda d: d["safety"].update(extra=1), r"^safety\.extra: unknown key; expected one of kind, params$"),
        (lambda d: d["objects"][0].pop("colors"), r"^objects\[0\]\.colors: missing required key$"),
        (lambda d: d["safety"].update(kind="upright"), r"^safety\.kind: Unknown predicate kind 'upright'"),
    ],
)
def test_bad_nested_keys_name_their_path(edit, message):
    data = _cartpole()
    edit(data)
    with pytest.raises(ValueError, match=message):
        WorldSpec.from_dict(data)


def test_params_are_read_only_and_frozen():
    spec = load_spec("robot").safety
    with pytest.raises(TypeError):
        spec.params["threshold"] = 1.0  # type: ignore[index]
    assert spec.params["others"] == ("mover", "box_a", "box_b")
    nested = load_spec("cartpole").termination
    assert all(isinstance(p, PredicateSpec) for p in nested.params["predicates"])


@pytest.mark.parametrize("name", builtin_specs())
def test_shipped_specs_round_trip(name):
    spec = load_spec(name)
    again = WorldSpec.from_json(spec.to_json())
    assert again == spec and hash(again) == hash(spec)
    assert json.loads(again.to_json()) == json.loads(spec.to_json())
    assert pickle.loads(pickle.dumps(spec)) == spec
    assert copy.deepcopy(spec) == spec
    for part in (spec.safety, spec.reward):  # the shared KindSpec rebuilds each as its own class
        if part is not None:
            again_part = pickle.loads(pickle.dumps(part))
            assert type(again_part) is type(part) and again_part == part and hash(again_part) == hash(part)


@pytest.fixture
def above_line():
    @predicate("above_line")
    def _above_line(latent, frame_size, *, object: ObjectName, line: float = 0.5) -> bool:
        return latent[object][1] < line * frame_size[0]

    yield "above_line"
    del PREDICATES["above_line"]


def test_registered_predicate_is_usable_in_a_spec(above_line):
    data = _cartpole()
    data["safety"] = {"kind": above_line, "params": {"object": "pole", "line": 1}}
    spec = WorldSpec.from_dict(data)
    assert spec.safety.params["line"] == 1.0
    assert holds(spec.safety, {"cart": (0.0, 80.0), "pole": (0.0, 60.0)}, spec.frame_size)
    assert not holds(spec.safety, {"cart": (0.0, 80.0), "pole": (0.0, 120.0)}, spec.frame_size)
    assert WorldSpec.from_json(spec.to_json()) == spec
    data["safety"]["params"]["object"] = "ghost"
    with pytest.raises(ValueError, match="unknown objects"):
        WorldSpec.from_dict(data)


def test_registration_refuses_bad_signatures():
    with pytest.raises(ValueError, match="already registered"):
        predicate("all_of")(lambda latent, frame_size: True)
    with pytest.raises(TypeError, match="latent, frame_size"):
        predicate("positional")(lambda latent, frame_size, x: True)

    def unsupported(latent, frame_size, *, x: dict) -> bool:
        return True

    with pytest.raises(TypeError, match="supported annotation"):
        predicate("unsupported")(unsupported)
    assert "positional" not in PREDICATES and "unsupported" not in PREDICATES
