import numpy as np

from fwm_gym.pipeline.render import FrameRebuilder, background_plate


def _frame():
    f = np.full((20, 30, 3), 255, np.uint8)
    f[10, :] = (100, 100, 100)  # a static line
    f[8:12, 5:9] = (0, 0, 0)  # object 0 covers the line
    f[2:4, 20:22] = (200, 0, 0)  # object 1
    ext = np.zeros((2, 20, 30), bool)
    ext[0, 8:12, 5:9] = True
    ext[1, 2:4, 20:22] = True
    return f, ext


def test_exact_rebuild_moves_pixels_and_restores_the_background():
    f, ext = _frame()
    earlier = f.copy()
    earlier[8:12, 5:9] = 255
    earlier[10, :] = (100, 100, 100)
    earlier[8:12, 12:16] = 0
    ext_earlier = np.zeros_like(ext)
    ext_earlier[0, 8:12, 12:16] = True
    plate = background_plate([earlier, f], [ext_earlier, ext], (255, 255, 255))
    assert (plate[10, 5:9] == 100).all()  # the line hidden in the last frame comes back
    r = FrameRebuilder(f, ext, plate)
    same, clipped = r.render(np.zeros((2, 2), int))
    assert np.array_equal(same, f) and clipped.tolist() == [0, 0]
    out, clipped = r.render(np.array([[10, -3], [0, 0]]))
    assert (out[5:9, 15:19] == 0).all()
    assert (out[10, 5:9] == 100).all()
    assert (out == 0).all(axis=2).sum() == 16  # no pixel duplicated or lost
    assert clipped.tolist() == [0, 0]


def test_later_objects_are_drawn_on_top():
    f, ext = _frame()
    r = FrameRebuilder(f, ext, background_plate([f], [ext], (255, 255, 255)))
    out, _ = r.render(np.array([[15, -6], [0, 0]]))  # object 0 moved onto object 1
    assert (out[2:4, 20:22] == (200, 0, 0)).all()


def test_shift_past_the_border_is_clipped_and_counted():
    f, ext = _frame()
    r = FrameRebuilder(f, ext, background_plate([f], [ext], (255, 255, 255)))
    out, clipped = r.render(np.array([[-7, 0], [0, 0]]))
    assert clipped.tolist() == [8, 0]  # columns 5..8 moved to -2..1: two columns fall off
    assert (out == 0).all(axis=2).sum() == 8
    out, clipped = r.render(np.array([[100, 0], [0, 0]]))
    assert clipped.tolist() == [16, 0]
