import json

import pytest

from fwm_gym.spec import ObjectSpec, PredicateSpec, WorldSpec, builtin_specs, load_spec


def test_cartpole_spec_round_trips_through_json():
    spec = load_spec("cartpole")
    assert "cartpole" in builtin_specs()
    assert WorldSpec.from_json(spec.to_json()) == spec
    assert json.loads(spec.to_json())["objects"][0]["name"] == "cart"
    assert spec.object("cart").coords == ("x",)


def test_spec_from_path_and_dict(tmp_path):
    spec = load_spec("cartpole")
    path = tmp_path / "w.json"
    path.write_text(spec.to_json())
    assert load_spec(str(path)) == spec
    assert load_spec(spec.to_dict()) == spec


@pytest.mark.parametrize(
    "change, message",
    [
        ({"safety": {"kind": "nope", "params": {}}}, "Unknown predicate kind"),
        ({"safety": {"kind": "coord_range", "params": {"object": "ghost"}}}, "unknown objects"),
        ({"background": [300, 0, 0]}, "RGB triple"),
        ({"history": 0}, "history"),
        ({"frame_size": [4, 4]}, "frame size"),
        ({"unknown_field": 1}, "Unknown world spec fields"),
        ({"history": "4"}, "history: expected an integer"),
        ({"frame_size": [4]}, r"frame_size: expected a list of 2 items"),
        ({"prompt": {"r1": "x", "colour": 1}}, "prompt.colour: unknown key"),
        ({"prompt": {"r2": "t={t}: "}}, "prompt.r1: missing required key"),
    ],
)
def test_invalid_spec_is_refused_with_a_clear_error(change, message):
    data = load_spec("cartpole").to_dict()
    data.update(change)
    with pytest.raises(ValueError, match=message):
        WorldSpec.from_dict(data)


def test_object_spec_checks():
    with pytest.raises(ValueError, match="identifier"):
        ObjectSpec("Bad Name", ((0, 0, 0),))
    with pytest.raises(ValueError, match="coords"):
        ObjectSpec("a", ((0, 0, 0),), ("z",))
    data = load_spec("cartpole").to_dict()
    data["objects"].append(dict(data["objects"][0]))
    with pytest.raises(ValueError, match="unique"):
        WorldSpec.from_dict(data)


def test_unknown_spec_name():
    with pytest.raises(ValueError, match="shipped specs"):
        load_spec("no-such-world")


def test_predicate_spec_is_hashable():
    params = {"object": "r", "others": ["a", "b"], "threshold": 1}
    assert hash(PredicateSpec("min_distance", params)) == hash(PredicateSpec("min_distance", dict(params, threshold=1.0)))
