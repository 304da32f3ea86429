import json

import pytest

from fwm_gym.world.spec import ObjectSpec, PredicateSpec, WorldSpec, builtin_specs, load_spec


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


def _nested_not(n):
    p = {"kind": "pole_angle", "params": {"cart": "cart", "pole": "pole", "max_abs_angle": 0.5}}
    for _ in range(n):
        p = {"kind": "not", "params": {"predicate": p}}
    return p


def _deep_list(n):
    v = [0, 0, 0]
    for _ in range(n):
        v = [v]
    return v


@pytest.mark.parametrize(
    "path, value, message",
    [
        (("safety", "params", "max_abs_angle"), float("nan"), r"^safety\.params\.max_abs_angle: expected a finite number"),
        (("safety", "params", "max_abs_angle"), -0.5, r"^safety\.params\.max_abs_angle: expected an angle in \(0, pi\]"),
        (("safety", "params", "pivot_dy"), float("nan"), r"^safety\.params\.pivot_dy: expected a finite number"),
        (
            ("termination", "params", "predicates", 0, "params", "max_abs_angle"),
            float("inf"),
            r"^termination\.params\.predicates\[0\]\.params\.max_abs_angle: ",
        ),
        (
            ("termination", "params", "predicates", 1, "params", "high"),
            -1.0,
            r"^termination\.params\.predicates\[1\]\.params\.high: expected low < high",
        ),
        (("reward", "params", "value"), float("nan"), r"^reward\.params\.value: expected a finite number"),
        (("max_episode_steps",), 0, r"^max_episode_steps: expected an integer in \[1, "),
        (("max_episode_steps",), -5, r"^max_episode_steps: "),
        (("history",), 10**6, r"^history: expected history m"),
        (("frame_size",), [10**9, 10**9], r"^frame_size: expected a frame size of at least 8x8 and at most 4096x4096"),
        (("max_step_fraction",), float("nan"), r"^max_step_fraction: expected a finite number"),
        (("prompt", "action_format"), "{b}", r"^prompt\.action_format: expected only the field \{a\}"),
        (("prompt", "r2"), "t={t:>999999999}: ", r"^prompt\.r2: expected a plain format spec"),
        (("prompt", "r3"), "t={", r"^prompt\.r3: expected a format string"),
        (("prompt", "r3"), "t={t[0]}", r"^prompt\.r3: expected only the field \{t\}"),
        (("prompt", "action_format"), "a=\n{a}", r"^prompt\.action_format: expected a single-line fragment"),
        (("objects", 1, "name"), "Pole", r"^objects\[1\]\.name: expected a lower-case identifier \[a-z_\]\[a-z0-9_\]\*"),
        (("objects", 1, "name"), "pôle", r"^objects\[1\]\.name: "),
        (("objects", 1, "name"), "cart", r"^objects\[1\]\.name: expected unique object names"),
        (("objects", 0, "colors", 1), [0, 0, 256], r"^objects\[0\]\.colors\[1\]: expected colour of object 'cart' to be an RGB triple in \[0, 255\]"),
        (("objects", 0, "colors"), _deep_list(5000), r"^objects\[0\]\.colors(\[0\])+: nested deeper than 32 levels"),
        (("safety",), _nested_not(200), r"^safety(\.params\.predicate)+(\.params)?: nested deeper"),
        (("safety",), _nested_not(9), r"^safety(\.params\.predicate)*\.params: predicates nested deeper than 8 levels"),
        (("constraints", 0, "pivot_dy"), 3.0, r"^constraints\[0\]\.pivot_dy: expected a fraction of the frame height in \[-1, 1\]"),
    ],
)
def test_specs_are_checked_for_sense_and_errors_name_the_path(path, value, message):
    data = load_spec("cartpole_pymunk").to_dict()
    node = data
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value
    with pytest.raises(ValueError, match=message):
        WorldSpec.from_dict(data)


def test_a_spec_whose_top_level_is_not_an_object_is_a_valueerror(tmp_path):
    for text in ("[]", "null", "3", '"cartpole"'):
        (tmp_path / "w.json").write_text(text)
        with pytest.raises(ValueError, match=r"^\$: expected a JSON object"):
            load_spec(str(tmp_path / "w.json"))
    with pytest.raises(ValueError, match=r"^\$: expected a JSON object"):
        WorldSpec.from_dict([1, 2])  # type: ignore[arg-type]


def test_a_lander_reward_needs_extents_above_zero():
    data = load_spec("gym_lunar_lander").to_dict()
    data["reward"]["params"]["half_x"] = 0.0
    with pytest.raises(ValueError, match=r"^reward\.params\.half_x: expected a half extent > 0"):
        WorldSpec.from_dict(data)


def test_every_shipped_spec_loads_and_round_trips():
    for name in builtin_specs():
        spec = load_spec(name)
        assert WorldSpec.from_json(spec.to_json()) == spec


@pytest.mark.parametrize(
    "change, message",
    [
        ({"crop": [50, 0, 10, 600]}, "crop: expected top < bottom"),
        ({"crop": [0, 0, 400]}, "crop: expected a list of 4 items"),
        ({"static": [{"name": "wall", "colors": [[1, 2, 3]], "box": [0, 0, 151, 5]}]}, "static[0].box: expected a box inside the 100x150 frame"),
        ({"static": [{"name": "cart", "colors": [[1, 2, 3]], "box": [0, 0, 15, 5]}]}, "static[0].name: expected a name used by no object"),
        ({"static": [{"name": "wall", "colors": [[1, 2, 3]], "box": [0, 0, 1.5, 5]}]}, "static[0].box[2]: expected an integer"),
        ({"static": [{"name": "wall", "colors": [[1, 2, 300]], "box": [0, 0, 5, 5]}]}, "static[0].colors[0]: expected"),
    ],
)
def test_crop_and_static_objects_are_checked_with_json_paths(change, message):
    data = {**load_spec("cartpole").to_dict(), **change}
    with pytest.raises(ValueError) as info:
        WorldSpec.from_dict(data)
    assert str(info.value).startswith(message), str(info.value)


def test_instance_points_crop_and_static_round_trip():
    data = load_spec("cartpole").to_dict()
    data["objects"][1]["at"] = [10, 20.5]
    data.update(crop=[0, 0, 400, 600], static=[{"name": "wall", "colors": [[1, 2, 3]], "box": [0, 0, 150, 5]}])
    spec = WorldSpec.from_dict(data)
    assert spec.object("pole").at == (10.0, 20.5) and spec.crop == (0, 0, 400, 600) and spec.static[0].box == (0, 0, 150, 5)
    assert WorldSpec.from_json(spec.to_json()) == spec
    with pytest.raises(ValueError, match=r"objects\[1\]\.at: expected a list of 2 items"):
        WorldSpec.from_dict({**data, "objects": [data["objects"][0], {**data["objects"][1], "at": [1]}]})


def test_a_missing_or_broken_spec_file_is_one_clear_line(tmp_path):
    with pytest.raises(ValueError, match="^World spec file not found: .*missing.json' \\(make one with: fwm-gym spec ENV_ID\\)$"):
        load_spec(str(tmp_path / "missing.json"))
    bad = tmp_path / "bad.json"
    bad.write_text('{"name": 3}')
    with pytest.raises(ValueError, match="^frame_size: missing required key"):
        load_spec(bad)
