"""The one batched step engine (``imagination.step_all``): one predictor call for many
imaginations, each request built once and guarded with the answer it got; latent-only
imaginations give the same latents as frame-rebuilding ones."""

from __future__ import annotations

import numpy as np
import pytest

from fwm_gym.pipeline.imagination import Imagination, step_all
from fwm_gym.pipeline.segment import Segmentation
from fwm_gym.predict import make_predictor
from fwm_gym.world.spec import load_spec

SPEC = load_spec("cartpole_pymunk")
XY = np.array([[[70.0, 67.0], [70.0, 52.0]], [[71.0, 67.0], [71.5, 52.0]], [[72.0, 67.0], [73.0, 52.1]]])


class Counting:
    """Constant velocity, recording each call's requests."""

    def __init__(self) -> None:
        self.inner = make_predictor("constant-velocity", SPEC)
        self.calls: list[list[object]] = []

    def predict(self, requests):
        self.calls.append(list(requests))
        return self.inner.predict(requests)


def _framed() -> Imagination:
    frames = [np.full((*SPEC.frame_size, 3), 255, np.uint8)] * len(XY)
    empty = np.zeros((2, *SPEC.frame_size), bool)
    return Imagination(SPEC, frames, [0, 1], [Segmentation(["cart", "pole"], empty, empty) for _ in frames], XY)


def test_one_call_for_all_imaginations_and_each_request_built_once(monkeypatch):
    ims = [Imagination(SPEC, None, [0, 1], None, XY, slot=i) for i in range(3)]
    built = []
    original = Imagination.request
    monkeypatch.setattr(Imagination, "request", lambda self, a: built.append(a) or original(self, a))
    predictor = Counting()
    for t in range(4):
        steps = step_all(predictor, ims, [0, 1, t % 2])
        assert len(predictor.calls) == t + 1 and len(predictor.calls[-1]) == 3
        assert len(built) == 3 * (t + 1)  # one request an imagination a step, guarded with it too
    assert [s.step for s in steps] == [4, 4, 4] and all(s.frame is None for s in steps)
    assert [im.track.actions[-2] for im in ims] == [0, 1, 1]
    with pytest.raises(ValueError, match="latent-only"):
        steps[0].rebuilt()


def test_latent_only_matches_the_frame_rebuilding_imagination():
    framed, bare = _framed(), Imagination(SPEC, None, [0, 1], None, XY)
    predictor = Counting()
    for a in (1, 1, 0, 1, 0):
        s1, s2 = step_all(predictor, [framed, bare], [a, a])
        assert s1.latent == s2.latent and (s1.safe, s1.reward, s1.terminated) == (s2.safe, s2.reward, s2.terminated)
        assert s1.rebuilt().shape == (*SPEC.frame_size, 3) and s2.frame is None


def test_a_predictor_that_drops_answers_is_refused():
    class Short(Counting):
        def predict(self, requests):
            return super().predict(requests)[:-1]

    with pytest.raises(RuntimeError, match="answered 1 of 2"):
        step_all(Short(), [Imagination(SPEC, None, [0, 1], None, XY) for _ in range(2)], [0, 0])
    with pytest.raises(ValueError, match="one action per imagination"):
        step_all(Counting(), [Imagination(SPEC, None, [0, 1], None, XY)], [0, 1])
    with pytest.raises(ValueError, match="one segmentation per reset frame"):
        Imagination(SPEC, [np.zeros((*SPEC.frame_size, 3), np.uint8)] * 3, [0, 1], None, XY)
