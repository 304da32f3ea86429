import numpy as np
import pytest

from fwm_gym.pipeline.latent import centroid, centroids, match_identities, static_labels
from fwm_gym.pipeline.segment import ColorSegmenter, ColorSegmenterConfig, check_frame
from fwm_gym.world.spec import load_spec


def test_centroid_is_the_mean_pixel_coordinate():
    m = np.zeros((10, 10), bool)
    m[2:4, 6:10] = True
    assert centroid(m) == (7.5, 2.5)
    assert centroid(np.zeros((3, 3), bool)) is None


def test_palette_segmentation_of_an_antialiased_cart_pole(scene):
    seg = ColorSegmenter.from_spec(load_spec("cartpole"))
    s = seg.segment_frame(scene(cart_x=60.0))
    assert s.labels == ["cart", "pole"]
    z = centroids(s)
    # cart drawn at x in [215, 265] of the 4x frame: centre 59.625 px after resizing; a boolean
    # mask of the blended edge pixels is off by at most half a pixel
    assert z["cart"][0] == pytest.approx(59.625, abs=0.5)
    assert z["pole"][0] == pytest.approx(59.625, abs=0.5)
    # the 1-px track line shares the cart's colour but is not part of the cart
    assert s.mask("cart")[:, :40].sum() == 0
    # the extent takes the anti-aliased edge along, the mask does not
    assert s.extents[1].sum() > s.masks[1].sum()
    assert not (s.masks[0] & s.masks[1]).any()


def test_segmentation_follows_motion(scene):
    seg = ColorSegmenter.from_spec(load_spec("cartpole"))
    a, b = (centroids(seg.segment_frame(scene(cart_x=x))) for x in (60.0, 70.0))
    assert b["cart"][0] - a["cart"][0] == pytest.approx(10.0, abs=0.3)


def test_blank_frame_gives_empty_masks():
    seg = ColorSegmenter.from_spec(load_spec("cartpole"))
    s = seg.segment_frame(np.full((100, 150, 3), 255, np.uint8))
    assert not s.masks.any()


def test_check_frame_refuses_wrong_frames():
    with pytest.raises(ValueError, match="uint8"):
        check_frame(np.zeros((4, 4, 3), np.float32))
    with pytest.raises(ValueError, match="uint8"):
        check_frame(np.zeros((4, 4), np.uint8))


def test_palette_colour_equal_to_background_is_refused():
    with pytest.raises(ValueError, match="distinct from the background"):
        ColorSegmenter({"a": [(255, 255, 255)]}, background=(255, 255, 255))


def _two_boxes(x1, x2, show_second=True, h=40, w=60):
    f = np.full((h, w, 3), 255, np.uint8)
    f[5:10, x1 : x1 + 5] = (200, 30, 30)
    if show_second:
        f[25:30, x2 : x2 + 5] = (200, 30, 30)
    f[15:20, 50:55] = (20, 20, 200)
    return f


def test_discovery_mode_keeps_identity_and_reports_disappearance():
    seg = ColorSegmenter(config=ColorSegmenterConfig(open_px=0))
    frames = [_two_boxes(5, 40), _two_boxes(8, 37), _two_boxes(11, 34, show_second=False)]
    segs = seg.segment_sequence(frames)
    labels = segs[0].labels
    assert all(s.labels == labels for s in segs)
    assert len(labels) == 3
    tracks = {lab: [centroid(s.mask(lab)) for s in segs] for lab in labels}
    moving = [lab for lab, t in tracks.items() if t[0][0] < 20]
    assert len(moving) == 1 and [p[0] for p in tracks[moving[0]]] == [7.0, 10.0, 13.0]
    vanished = [lab for lab, t in tracks.items() if t[2] is None]
    assert len(vanished) == 1 and tracks[vanished[0]][1][0] == 39.0
    assert static_labels([{k: v for k, v in zip(tracks, p)} for p in zip(*tracks.values())][:2]) == [
        lab for lab in labels if tracks[lab][0][0] == 52.0
    ]


def test_identity_matching_is_invariant_to_component_order():
    def comp(x):
        m = np.zeros((10, 30), bool)
        m[2:4, x : x + 2] = True
        return ("k", m, m)

    f0 = [comp(2), comp(20)]
    f1 = [comp(21), comp(3)]
    f1_permuted = list(reversed(f1))
    a = match_identities([f0, f1])
    b = match_identities([f0, f1_permuted])
    for s, t in zip(a, b):
        assert s.labels == t.labels
        assert all(centroid(s.mask(lab)) == centroid(t.mask(lab)) for lab in s.labels)
    assert abs(centroid(a[1].mask(a[0].labels[0]))[0] - centroid(a[0].mask(a[0].labels[0]))[0]) == 1.0


def test_appearing_object_gets_a_new_label():
    def comp(x):
        m = np.zeros((10, 30), bool)
        m[2:4, x : x + 2] = True
        return ("k", m, m)

    segs = match_identities([[comp(2)], [comp(3), comp(20)]])
    assert len(segs[0].labels) == 2
    assert segs[0].masks[1].sum() == 0 and segs[1].masks[1].sum() == 4


def test_static_filter_needs_two_frames():
    assert static_labels([{"a": (1.0, 1.0)}]) == []
    assert static_labels([{"a": (1.0, 1.0), "b": (0.0, 0.0)}, {"a": (1.0, 1.0), "b": (2.0, 0.0)}]) == ["a"]


def test_same_colour_instances_keep_identity_and_static_pixels_belong_to_no_object():
    from fwm_gym.pipeline.segment import ColorSegmenter

    blue = (30, 60, 200)
    frames = []
    for t in range(6):  # two blue boxes pass each other; a blue wall along the top
        f = np.full((40, 60, 3), 255, np.uint8)
        f[0:3, :] = blue
        f[10:16, 5 + 6 * t : 11 + 6 * t] = blue
        f[24:30, 45 - 6 * t : 51 - 6 * t] = blue
        frames.append(f)
    seg = ColorSegmenter(
        {"a": [blue], "b": [blue]}, (255, 255, 255), instances={"a": (8.0, 13.0), "b": (48.0, 27.0)}, statics=[([blue], (0, 0, 60, 4))]
    )
    out = seg.segment_sequence(frames)
    for t, s in enumerate(out):
        ya, xa = np.argwhere(s.mask("a")).mean(0)
        yb, xb = np.argwhere(s.mask("b")).mean(0)
        assert (ya, xa) == (12.5, 7.5 + 6 * t) and (yb, xb) == (26.5, 47.5 - 6 * t)
        assert not s.masks[:, :4].any()  # the wall is static: no object's


def _two_object_spec():
    spec = load_spec("cartpole").to_dict()
    spec.update(
        name="two",
        frame_size=[40, 60],
        objects=[{"name": "ball", "colors": [[200, 30, 30]]}, {"name": "box", "colors": [[20, 20, 200]]}],
        safety={"kind": "coord_range", "params": {"object": "ball", "axis": "y", "low": 0.0, "high": 0.9}},
        termination=None,
        constraints=[],
        history=3,
    )
    return load_spec(spec)


def _frame(ball_x, box_x=None):
    f = np.full((40, 60, 3), 255, np.uint8)
    f[10:14, ball_x : ball_x + 4] = (200, 30, 30)
    if box_x is not None:
        f[25:29, box_x : box_x + 4] = (20, 20, 200)
    return f


def test_sequence_latents_backfill_before_the_first_sighting_hold_after_and_count():
    from fwm_gym.pipeline.perception import NeverSeenError, sequence_latents

    spec = _two_object_spec()
    # the box hidden in the first two frames (backfilled from frame 2) and in frame 4 (holds frame 3)
    frames = [_frame(5), _frame(8), _frame(11, 30), _frame(14, 33), _frame(17), _frame(20, 39)]
    xy, filled = sequence_latents(frames, spec)
    assert filled == 3 and np.isfinite(xy).all()
    box = xy[:, spec.object_names.index("box")]
    np.testing.assert_allclose(box[:, 0], [31.5, 31.5, 31.5, 34.5, 34.5, 40.5], atol=0.05)
    np.testing.assert_allclose(xy[:, spec.object_names.index("ball"), 0], [6.5, 9.5, 12.5, 15.5, 18.5, 21.5], atol=0.05)
    # an object hidden in the last frame keeps its last seen position too
    xy, filled = sequence_latents(frames[:5], spec)
    assert filled == 3 and box[3].tolist() == xy[4, spec.object_names.index("box")].tolist()
    with pytest.raises(NeverSeenError, match="box"):
        sequence_latents([_frame(5), _frame(8)], spec)


def test_fill_missing_is_the_rule_of_recorded_latents_too():
    from fwm_gym.pipeline.perception import NeverSeenError, fill_missing

    z = np.full((5, 2, 2), np.nan)
    z[:, 0] = np.arange(10).reshape(5, 2)
    z[2, 1], z[4, 1] = (7.0, 8.0), (9.0, 10.0)
    out, filled = fill_missing(z)
    assert filled == 3 and np.isnan(z[0, 1]).all()  # the input is left as it is
    assert out[:, 1].tolist() == [[7.0, 8.0], [7.0, 8.0], [7.0, 8.0], [7.0, 8.0], [9.0, 10.0]]
    assert out[:, 0].tolist() == z[:, 0].tolist()
    z[:, 1] = np.nan
    with pytest.raises(NeverSeenError, match="'box'"):
        fill_missing(z, ["ball", "box"])


def test_a_reset_does_not_segment_the_frame_in_view_checked_again_and_gets_the_same_masks():
    import gymnasium as gym

    import fwm_gym  # noqa: F401  (registers the ids)
    from fwm_gym.gym.vector import find_world

    world = find_world(gym.make("FWM-CartPole-v0", predictor="constant-velocity"))
    seen: list[int] = []

    class Counting(ColorSegmenter):
        def segment_frame(self, frame, priors=None):
            seen.append(id(frame))
            return super().segment_frame(frame, priors)

    counting = Counting.from_spec(world.world_spec)
    assert counting.frame_by_frame and not ColorSegmenter().frame_by_frame  # discovery mode tracks identities
    world.perception.segmenter = counting
    frames, *_ = world.perception.reset_frames(world.env, 4, lambda f: 1, 3, None, 0)
    segs = world.perception.segment(frames)
    assert len(seen) == 4 and seen.count(id(frames[-1])) == 1  # the last frame once, by in_view
    alone = [ColorSegmenter.from_spec(world.world_spec).segment_frame(f) for f in frames]
    for got, want in zip(segs, alone):
        assert np.array_equal(got.masks, want.masks) and np.array_equal(got.weights, want.weights)
    world.perception.segment(frames)  # nothing viewed since: every frame again
    assert len(seen) == 8
