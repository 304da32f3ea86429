"""Property-based tests (hypothesis) of the codec, parser, rebuild and identity matching."""

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from fwm_gym.pipeline.latent import centroid, match_identities
from fwm_gym.pipeline.render import FrameRebuilder, background_plate
from fwm_gym.predict.llm.prompt import NumberGrammar, ParseError, PromptFormat, format_number, parse_line, parse_list
from fwm_gym.world.spec import load_spec

FMT = PromptFormat.from_spec(load_spec("cartpole"))
finite = st.floats(min_value=-9999.0, max_value=9999.0, allow_nan=False, allow_infinity=False)


@given(st.text())
def test_parser_turns_any_text_into_numbers_or_a_parse_error(text):
    try:
        values = parse_line(text, FMT.fields)
    except ParseError:
        return
    assert len(values) == len(FMT.fields) and all(math.isfinite(v) for v in values)


@given(st.text(alphabet="0123456789.-, []abcnx=\n"), st.integers(0, 5))
def test_list_parser_never_raises_anything_else(text, count):
    try:
        values = parse_list(text, count)
    except ParseError:
        return
    assert len(values) == count


@given(finite, finite, finite, st.integers(0, 1))
def test_format_then_parse_round_trips_to_the_codec_precision(cart, pole_x, pole_y, action):
    line = FMT.format_line(0, {"cart": (cart, 0.0), "pole": (pole_x, pole_y)}, action)
    values = FMT.parse(line.split(": ", 1)[1])
    for v, original in zip(values, (cart, pole_x, pole_y)):
        assert abs(v - original) <= 0.05 + 1e-9
        assert format_number(v, 1) == format_number(original, 1)


@given(st.lists(st.sampled_from("0123456789.-"), max_size=12))
def test_grammar_walk_gives_a_number(chars):
    g = NumberGrammar(decimals=2, max_int_digits=3)
    text = ""
    for ch in chars:
        allowed = sorted(g.allowed(text))
        if not allowed:
            break
        text += ch if ch in allowed else allowed[0]
    while g.allowed(text):
        text += sorted(g.allowed(text))[0]
    assert g.is_complete(text)
    float(text)
    import re

    assert re.fullmatch(g.pattern, text)


def _boxes(draw, h, w, n):
    ext = np.zeros((n, h, w), bool)
    frame = np.full((h, w, 3), 255, np.uint8)
    for i in range(n):
        y, x = draw(st.integers(0, h - 3)), draw(st.integers(0, w - 3))
        bh, bw = draw(st.integers(1, 3)), draw(st.integers(1, 3))
        region = np.zeros((h, w), bool)
        region[y : y + bh, x : x + bw] = True
        region &= ~ext.any(axis=0)  # objects do not overlap in the real frame
        ext[i] = region
        frame[region] = (i * 40, 10, 200 - i * 40)
    return frame, ext


@settings(max_examples=60, deadline=None)
@given(st.data())
def test_rebuild_never_duplicates_or_loses_pixels_inside_the_frame(data):
    h, w, n = 16, 20, 3
    frame, ext = _boxes(data.draw, h, w, n)
    r = FrameRebuilder(frame, ext, background_plate([frame], [ext], (255, 255, 255)))
    offsets = np.array([[data.draw(st.integers(-25, 25)), data.draw(st.integers(-20, 20))] for _ in range(n)])
    out, clipped = r.render(offsets)
    for i in range(n):
        ys, xs = np.nonzero(ext[i])
        ny, nx = ys + offsets[i, 1], xs + offsets[i, 0]
        inside = (ny >= 0) & (ny < h) & (nx >= 0) & (nx < w)
        assert clipped[i] == (~inside).sum()
    # pixels of the topmost object land where they should, with their colours
    top = n - 1
    ys, xs = np.nonzero(ext[top])
    ny, nx = ys + offsets[top, 1], xs + offsets[top, 0]
    inside = (ny >= 0) & (ny < h) & (nx >= 0) & (nx < w)
    assert (out[ny[inside], nx[inside]] == frame[ys[inside], xs[inside]]).all()
    # with no overlap after the move, every object's colour count is preserved exactly
    moved = np.zeros((h, w), int)
    for i in range(n):
        ys, xs = np.nonzero(ext[i])
        ny, nx = ys + offsets[i, 1], xs + offsets[i, 0]
        inside = (ny >= 0) & (ny < h) & (nx >= 0) & (nx < w)
        np.add.at(moved, (ny[inside], nx[inside]), 1)
    if moved.max() <= 1:
        for i in range(n):
            color = frame[ext[i]][0] if ext[i].any() else None
            if color is not None:
                assert (out == color).all(axis=2).sum() == ext[i].sum() - clipped[i]


@settings(max_examples=40, deadline=None)
@given(st.data())
def test_identity_matching_is_invariant_to_the_order_of_components(data):
    h, w = 12, 40
    xs0 = data.draw(st.lists(st.integers(0, 36), min_size=1, max_size=4, unique=True))
    moves = [data.draw(st.integers(-1, 1)) for _ in xs0]

    def comp(x):
        m = np.zeros((h, w), bool)
        m[3:6, max(x, 0) : max(x, 0) + 3] = True
        return ("k", m, m)

    f0 = [comp(x) for x in xs0]
    f1 = [comp(x + d) for x, d in zip(xs0, moves)]
    perm = data.draw(st.permutations(range(len(f1))))
    a = match_identities([f0, f1])
    b = match_identities([f0, [f1[i] for i in perm]])
    assert a[0].labels == b[0].labels
    for s, t in zip(a, b):
        for lab in s.labels:
            assert centroid(s.mask(lab)) == centroid(t.mask(lab))
