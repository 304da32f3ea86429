"""The segmented latent is precise enough for velocities (benchmarks/bench_latent.py measures it).

On the pymunk cart pole and Gymnasium's CartPole-v1, seeded, 200 frames each, under random
actions and under the world's controller:

* the cart's velocity from a least-squares fit over the reset window ``m`` errs by at most 0.2
  of its mean per-frame motion;
* ``k = 10`` steps open loop, the linear fit on segmented latents is within 10% of the same fit
  on exact ones; on the pymunk cart pole, constant velocity (and the linear fit) on segmented
  latents is within 10% of constant velocity on exact ones. Gymnasium's renderer draws the cart
  at whole screen pixels, which bounds what a difference of two frames can tell there.
"""

from __future__ import annotations

from types import ModuleType

import numpy as np
import pytest
from benchmarks_import import load_benchmark

from fwm_gym.pipeline.latent import centroid, fit_line, fit_velocity, weighted_centroid
from fwm_gym.pipeline.segment import ColorSegmenter, ColorSegmenterConfig
from fwm_gym.predict import make_predictor
from fwm_gym.predict.base import PredictionRequest
from fwm_gym.predict.kinematic import KINDS
from fwm_gym.world.spec import load_spec


def _bench() -> ModuleType:
    return load_benchmark("bench_latent")


bench = _bench()


@pytest.fixture(
    scope="module", params=[("cartpole", "random"), ("cartpole", "controller"), ("gym_cartpole", "random"), ("gym_cartpole", "controller")]
)
def measured(request: pytest.FixtureRequest) -> tuple[str, str, dict]:
    world, policy = request.param
    episodes = bench.collect(world, policy, 200, seed=0)
    return world, policy, bench.measure(world, episodes, bench.segmented(world, episodes), k=10)


def test_fitted_cart_velocity_errs_by_at_most_a_fifth_of_the_motion(measured):
    world, policy, r = measured
    cart = r["names"].index("cart")
    assert r["seen"] == 1.0
    assert r["vfit_std"][cart, 0] <= 0.2 * r["motion"][cart, 0], (world, policy, r["vfit_std"], r["motion"])


def test_kinematic_prediction_on_segmented_latents_is_near_exact(measured):
    world, policy, r = measured
    k = r["kstep"]
    assert k["linear-fit"]["seg"] <= 1.1 * k["linear-fit"]["exact"], (world, policy, k)
    if world == "cartpole":
        # Gymnasium's renderer draws the cart at whole screen pixels (a quarter pixel of the
        # spec's frame): a difference of two frames cannot get this close there. fwm's own
        # renderer draws at 1/16 px.
        assert k["constant-velocity"]["seg"] <= 1.1 * k["constant-velocity"]["exact"], (world, policy, k)
        assert k["linear-fit"]["seg"] <= 1.1 * k["constant-velocity"]["exact"], (world, policy, k)


def test_soft_centroid_follows_subpixel_motion():
    from fwm_envs.cartpole import CartPolePixelsEnv

    spec = load_spec("cartpole_pymunk")
    env = CartPolePixelsEnv()
    soft, core = ColorSegmenter.from_spec(spec), ColorSegmenter.from_spec(spec, ColorSegmenterConfig(soft=False))
    xs = np.linspace(0.0, 0.1, 11)  # the cart in steps of 0.3 px
    soft_x, core_x = [], []
    for x in xs:
        frame, _ = env.reset(options={"state": [x, 0.0, 0.0, 0.0]})
        s, c = soft.segment_frame(frame), core.segment_frame(frame)
        assert s.weights is not None and c.weights is None
        soft_x.append(weighted_centroid(s.weights[0])[0])
        core_x.append(centroid(c.masks[0])[0])
    step = np.diff(xs) * 144 / 4.8
    soft_err, core_err = np.abs(np.diff(soft_x) - step).max(), np.abs(np.diff(core_x) - step).max()
    assert soft_err < 0.1 and soft_err < core_err / 2, (soft_err, core_err)


def test_weighted_centroid_and_line_fit():
    w = np.zeros((4, 6))
    w[1, 2], w[1, 3] = 1.0, 0.5
    assert weighted_centroid(w) == pytest.approx((2 + 1 / 3, 1.0))
    assert weighted_centroid(np.zeros((2, 2))) is None
    h = np.array([[[0.0, 1.0]], [[1.0, 1.0]], [[2.0, 1.0]], [[3.0, 1.0]]]) + np.array([0.1, -0.1, -0.1, 0.1])[:, None, None]
    z, v = fit_line(h)
    np.testing.assert_allclose(v, [[1.0, 0.0]])
    np.testing.assert_allclose(z, [[3.0, 1.0]])
    np.testing.assert_allclose(fit_velocity(h, 2), [[1.2, 0.2]])
    assert fit_velocity(h[:1]).tolist() == [[0.0, 0.0]]
    with pytest.raises(ValueError):
        fit_line(h, 0)


def test_fit_kinds_are_registered_predictors():
    spec = load_spec("cartpole")
    line = np.arange(4, dtype=float)[:, None, None] * np.array([[[2.0, 0.0], [1.0, 1.0]]])
    req = PredictionRequest(("cart", "pole"), line, [0, 1, 1, 0], spec.frame_size)
    for kind in ("linear-fit", "quadratic-fit"):
        assert kind in KINDS
        np.testing.assert_allclose(make_predictor(kind, spec).predict([req])[0].xy, line[-1] + line[1], atol=1e-9)
    parabola = (np.arange(5, dtype=float) ** 2)[:, None, None] * np.ones((1, 1, 2))
    np.testing.assert_allclose(KINDS["quadratic-fit"](parabola), [[25.0, 25.0]])
    assert KINDS["linear-fit"](parabola[:1]).tolist() == [[0.0, 0.0]]
