"""Hinged bodies turn in the rebuilt frame (fwm_gym/world/links.py, fwm_gym/pipeline/render.py): on real cart-pole
frames the turned pole matches the real one better than the shifted one, objects without a
pivot are rebuilt as before, and bad links are refused with the JSON path."""

from __future__ import annotations

import math
from types import ModuleType

import cv2
import numpy as np
import pytest
from benchmarks_import import load_benchmark

from fwm_gym.pipeline.perception import Perception
from fwm_gym.pipeline.render import FrameRebuilder, background_plate
from fwm_gym.pipeline.segment import ColorSegmenter
from fwm_gym.world.links import Pivot, link_transforms, resolve_pivots
from fwm_gym.world.predicates import FieldError
from fwm_gym.world.spec import WorldSpec, load_spec
from fwm_gym.world.worlds import get_world


@pytest.fixture(scope="module")
def bench() -> ModuleType:
    return load_benchmark("bench_rotation")


def _turned(windows, degrees: float):
    return [w for w in windows if abs((w.angles[1] - w.angles[0] + math.pi) % (2 * math.pi) - math.pi) > math.radians(degrees)]


@pytest.mark.parametrize("world_name", ["cartpole", "gym_cartpole"])
def test_turned_pole_matches_the_real_frame_better_than_the_shifted_one(bench, world_name):
    spec = get_world(world_name).world_spec
    windows = _turned(list(bench.record_windows(world_name, 6, 500, 10, 20)), 10.0)
    assert len(windows) >= 2, "these seeds should give poles that turn more than 10 degrees in 10 steps"
    for w in windows:
        real = w.frames[-1]
        shift = bench.pole_iou(spec, real, bench.rebuild_oracle(bench.without_pivots(spec), w))
        turn = bench.pole_iou(spec, real, bench.rebuild_oracle(spec, w))
        assert turn > 0.7 and turn > shift + 0.1, (turn, shift)


def _axis_angle(mask: np.ndarray) -> float:
    """The direction of a mask's long axis, radians in (-pi/2, pi/2] (image axes)."""
    m = cv2.moments(mask.astype(np.uint8), binaryImage=True)
    return 0.5 * math.atan2(2 * m["mu11"], m["mu20"] - m["mu02"])


def _line_diff(a: float, b: float) -> float:
    return abs((a - b + math.pi / 2) % math.pi - math.pi / 2)


@pytest.mark.parametrize("world_name", ["cartpole", "gym_cartpole"])
def test_imagined_pole_points_from_the_pivot_to_its_predicted_centroid(bench, world_name):
    """Through Imagination (guard, rigid link, rebuild) with constant velocity: the imagined
    pole's mask lies along the latent's pivot -> centroid line (the shifted one keeps its reset
    direction), and its centroid is the latent's."""
    spec = get_world(world_name).world_spec
    eye = Perception(spec, ColorSegmenter.from_spec(spec))
    pivot = spec.object("pole").pivot
    assert pivot is not None
    dy = pivot.offset[1] * spec.frame_size[0]
    m, checked = spec.history, 0

    def angle(z: np.ndarray) -> float:
        return math.atan2(z[1, 1] - z[0, 1] - dy, z[1, 0] - z[0, 0])

    for w in bench.record_windows(world_name, 8, 500, 10, 20):
        xy, _ = eye.latents(eye.segment(w.frames[:m]))
        frame, latent = bench.rebuild_predicted(spec, w, "constant-velocity")
        if _line_diff(angle(latent), angle(xy[-1])) < math.radians(8):
            continue  # the prediction hardly turned: nothing to tell the rebuilds apart
        checked += 1
        for rebuilt, follows in ((frame, True), (bench.rebuild_predicted(bench.without_pivots(spec), w, "constant-velocity")[0], False)):
            mask = eye.segment([rebuilt])[0].mask("pole")
            off = _line_diff(_axis_angle(mask), angle(latent))
            assert off < math.radians(2) if follows else off > math.radians(6), math.degrees(off)
        ys, xs = np.nonzero(eye.segment([frame])[0].mask("pole"))
        assert math.dist((xs.mean(), ys.mean()), latent[1]) < 1.0
    assert checked >= 2, "these seeds should give predictions that turn the pole by 8 degrees or more"


def _scene():
    f = np.full((20, 30, 3), 255, np.uint8)
    f[8:12, 5:9] = (0, 0, 0)
    f[2:4, 20:22] = (200, 0, 0)
    ext = np.zeros((2, 20, 30), bool)
    ext[0, 8:12, 5:9] = True
    ext[1, 2:4, 20:22] = True
    return f, ext


def test_objects_without_a_pivot_are_rebuilt_as_before():
    f, ext = _scene()
    r = FrameRebuilder(f, ext, background_plate([f], [ext], (255, 255, 255)))
    offsets = np.array([[3, -2], [-25, 1]])
    before, clipped = r.render(offsets)
    same, clipped_same = r.render(offsets, [None, None])
    assert np.array_equal(before, same) and clipped.tolist() == clipped_same.tolist() == [0, 4]
    # A whole-pixel translation given as an affine map lands every pixel where the shift does.
    maps = [np.array([[1.0, 0.0, 3.0], [0.0, 1.0, -2.0]]), np.array([[1.0, 0.0, -25.0], [0.0, 1.0, 1.0]])]
    for interpolation in ("nearest", "linear"):
        warped = FrameRebuilder(f, ext, background_plate([f], [ext], (255, 255, 255)), interpolation)
        moved, clipped_moved = warped.render(offsets, maps)
        assert np.array_equal(before, moved) and clipped_moved.tolist() == [0, 4], interpolation
    with pytest.raises(ValueError, match="interpolation"):
        FrameRebuilder(f, ext, background_plate([f], [ext], (255, 255, 255)), "cubic")
    # A spec without pivots asks for no transform at all.
    assert resolve_pivots([(o.name, o.pivot) for o in load_spec("robot").objects], (96, 96)) == []


def test_a_spec_without_pivots_imagines_the_frames_it_did(bench):
    """The no-link path end to end: the same real window, the spec with and without the pole's
    pivot, agree on every object but the pole."""
    spec = get_world("cartpole").world_spec
    (w,) = list(bench.record_windows("cartpole", 1, 7, 10, 0))
    flat = bench.without_pivots(spec)
    frame, latent = bench.rebuild_predicted(flat, w, "constant-velocity")
    eye = Perception(flat, ColorSegmenter.from_spec(flat))
    segs = eye.segment(w.frames[: spec.history])
    xy, _ = eye.latents(segs)
    plate = background_plate(w.frames[: spec.history], [s.extents for s in segs], spec.background)
    expected, _ = FrameRebuilder(w.frames[spec.history - 1], segs[-1].extents, plate).render(np.rint(latent - xy[-1]).astype(int))
    assert np.array_equal(frame, expected)


def test_a_quarter_turn_about_the_pivot_keeps_the_pivot_and_carries_a_chain():
    pivots = resolve_pivots([("c", Pivot("b")), ("a", None), ("b", Pivot("a", (0.0, 0.0)))], (100, 100))
    assert [(p.child, p.parent) for p in pivots] == [(2, 1), (0, 2)]  # parents first
    ref = np.array([[50.0, 20.0], [50.0, 50.0], [50.0, 35.0]])  # a: base, b: link up, c: on b's centroid line
    new = np.array([[50.0 + 30.0, 50.0], [50.0, 50.0], [65.0, 50.0]])  # b falls right by 90 degrees, c with it
    t = link_transforms(pivots, ref, new)
    assert t[1] is None
    maps = {i: m for i, m in enumerate(t) if m is not None}
    for i in (0, 2):
        assert np.allclose(maps[i][:, :2], [[0.0, -1.0], [1.0, 0.0]])
        assert np.allclose(maps[i] @ [*ref[i], 1.0], new[i])
    assert np.allclose(maps[2] @ [50.0, 50.0, 1.0], [50.0, 50.0])  # b's pivot stays put


def _with(spec: WorldSpec, **pivots) -> dict:
    data = spec.to_dict()
    for o in data["objects"]:
        o["pivot"] = pivots.get(o["name"])
    return data


@pytest.mark.parametrize(
    "pivots, path, words",
    [
        ({"pole": {"parent": "wheel"}}, r"objects\[1\]\.pivot\.parent", "unknown object 'wheel'"),
        ({"pole": {"parent": "pole"}}, r"objects\[1\]\.pivot\.parent", "itself"),
        ({"cart": {"parent": "pole"}, "pole": {"parent": "cart"}}, r"objects\[0\]\.pivot\.parent", "cycle, got cart -> pole -> cart"),
    ],
)
def test_bad_links_raise_field_errors_naming_the_path(pivots, path, words):
    with pytest.raises(FieldError, match=path) as err:
        WorldSpec.from_dict(_with(load_spec("cartpole"), **pivots))
    assert words in str(err.value)


@pytest.mark.parametrize(
    "pivot, path",
    [
        ({"parent": "cart", "offset": [0.0, 2.0]}, r"objects\[1\]\.pivot\.offset\[1\]: expected a fraction"),
        ({"parent": "cart", "offset": [0.0]}, r"objects\[1\]\.pivot\.offset: expected a list of 2"),
        ({"parent": 3}, r"objects\[1\]\.pivot\.parent: expected"),
        ({"parent": "cart", "axis": 1}, r"objects\[1\]\.pivot\.axis: unknown key"),
    ],
)
def test_bad_pivot_values_name_the_path(pivot, path):
    with pytest.raises(ValueError, match=path):
        WorldSpec.from_dict(_with(load_spec("cartpole"), pole=pivot))


def test_the_cart_pole_specs_hinge_the_pole_on_the_cart_and_round_trip():
    for name in ("cartpole", "cartpole_pymunk"):
        spec = load_spec(name)
        pivot = spec.object("pole").pivot
        assert pivot is not None and pivot.parent == "cart"
        assert WorldSpec.from_json(spec.to_json()) == spec
