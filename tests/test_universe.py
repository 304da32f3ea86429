"""The universe of simulated object worlds (fwm_gym.foundation.universe): shapes, ranges, determinism, physics."""

from __future__ import annotations

import numpy as np
import pytest

from fwm_gym.foundation import scenes
from fwm_gym.foundation.universe import (
    MAX_ACTION_DIMS,
    MAX_ACTIONS,
    MAX_OBJECTS,
    TEMPLATES,
    UNIVERSE_SEED,
    UniverseBatch,
    generate,
    generate_scene,
    scene_seed,
)

STEPS = 40


@pytest.fixture(scope="module")
def batch() -> UniverseBatch:
    return generate(400, steps=STEPS, seed=0)


def _assert_equal(a: UniverseBatch, b: UniverseBatch) -> None:
    for name in a.__dataclass_fields__:
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and x.shape == y.shape, name
        np.testing.assert_array_equal(x, y, err_msg=name)  # NaN == NaN here


def test_shapes_and_dtypes(batch):
    n = len(batch)
    assert n == 400
    expected = {
        "xy": ((n, STEPS, MAX_OBJECTS, 2), np.float32),
        "clean": ((n, STEPS, MAX_OBJECTS, 2), np.float32),
        "present": ((n, STEPS, MAX_OBJECTS), np.bool_),
        "n_objects": ((n,), np.int64),
        "discrete": ((n, STEPS), np.int64),
        "continuous": ((n, STEPS, MAX_ACTION_DIMS), np.float32),
        "n_actions": ((n,), np.int64),
        "is_discrete": ((n,), np.bool_),
        "frame_size": ((n, 2), np.int64),
        "template": ((n,), np.int64),
        "seeds": ((n,), np.int64),
    }
    for name, (shape, dtype) in expected.items():
        value = getattr(batch, name)
        assert value.shape == shape and value.dtype == dtype, name
    np.testing.assert_array_equal(batch.seeds, [scene_seed(0, i) for i in range(n)])


def test_ranges_and_padding(batch):
    assert ((batch.n_objects >= 1) & (batch.n_objects <= MAX_OBJECTS)).all()
    assert ((batch.frame_size >= 64) & (batch.frame_size <= 256)).all()
    assert ((batch.template >= 0) & (batch.template < len(TEMPLATES))).all()
    slots = np.broadcast_to((np.arange(MAX_OBJECTS)[None, :] < batch.n_objects[:, None])[:, None], batch.present.shape)  # (N, T, 4) real objects
    assert np.isnan(batch.clean[~slots]).all() and not batch.present[~slots].any()
    assert np.isfinite(batch.clean[slots]).all()
    # observed: NaN exactly where not present; present objects lie in the frame (their exact centroid does)
    assert (np.isnan(batch.xy).any(-1) == ~batch.present).all()
    assert (np.isnan(batch.xy).all(-1) == ~batch.present).all()
    h, w = batch.frame_size[:, 0, None, None], batch.frame_size[:, 1, None, None]
    x, y = batch.clean[..., 0], batch.clean[..., 1]
    assert ((x >= 0) & (x < w) & (y >= 0) & (y < h))[batch.present].all()
    assert batch.present[slots].mean() > 0.8
    noise = np.abs(batch.xy - batch.clean)[batch.present]
    assert noise.max() < 4.0 and noise.mean() < 0.4


def test_actions(batch):
    disc, cont = batch.is_discrete, ~batch.is_discrete
    assert disc.sum() > 100 and cont.sum() > 100
    n = batch.n_actions
    assert ((n[disc] >= 2) & (n[disc] <= MAX_ACTIONS)).all() and ((n[cont] >= 1) & (n[cont] <= MAX_ACTION_DIMS)).all()
    assert set(np.unique(n[disc])) == set(range(2, MAX_ACTIONS + 1)) and set(np.unique(n[cont])) == {1, 2, 3}
    d = batch.discrete
    assert (d[cont] == -1).all() and (d[disc] >= 0).all() and (d[disc] < n[disc, None]).all()
    c = batch.continuous
    assert (c[disc] == 0).all() and (np.abs(c) <= 1).all()
    unused = np.arange(MAX_ACTION_DIMS)[None, None, :] >= n[:, None, None]
    assert (c[np.broadcast_to(unused & cont[:, None, None], c.shape)] == 0).all()
    assert np.abs(c[cont][..., 0]).max() > 0.5


def test_every_template_of_the_default_mix_occurs(batch):
    from fwm_gym.foundation.scenes import PROBABILITIES

    counts = np.bincount(batch.template, minlength=len(TEMPLATES))
    drawn = PROBABILITIES > 0
    assert drawn.sum() >= 6 and (counts[drawn] >= 20).all() and (counts[~drawn] == 0).all(), dict(zip(TEMPLATES, counts))
    for name in ("free_bodies", "cartpole", "pendulum_chain", "thruster", "point_robot", "bouncing_balls"):
        assert name in TEMPLATES and PROBABILITIES[TEMPLATES.index(name)] > 0
    # a template added after the universal model's recipe is drawn only when named
    assert PROBABILITIES[TEMPLATES.index("thruster_heading")] == 0


def test_a_heading_point_is_fixed_on_the_lander_and_turns_with_it():
    from fwm_gym.foundation.scenes import SCENES
    from fwm_gym.foundation.universe import Mix

    turned = 0
    for i in range(12):
        plain = SCENES["thruster"](np.random.default_rng(i), 60)
        marked = SCENES["thruster_heading"](np.random.default_rng(i), 60)
        assert marked.world.shape[1] >= 2 and not marked.static[:2].any() and marked.static[2:].all()
        body, point = marked.world[:, 0], marked.world[:, 1]
        arm = point - body
        np.testing.assert_allclose(np.linalg.norm(arm, axis=-1), np.linalg.norm(arm[0]), rtol=1e-6)  # rigid
        angle = np.unwrap(np.arctan2(arm[:, 1], arm[:, 0]))
        turned += np.ptp(angle) > 0.05
        np.testing.assert_array_equal(plain.world[0, 0], body[0])  # the same lander, placed by the same draws
    assert turned >= 6  # the point turns with the box, as the side engines and landings turn it
    u = generate(40, steps=8, seed=5, mix=Mix(templates=("thruster_heading",)))
    assert {TEMPLATES[t] for t in u.template} == {"thruster_heading"} and (u.n_objects >= 2).all()


def test_motion_magnitudes(batch):
    """Per-frame motions are those of the target worlds: mostly 0.1-2 px, rarely over 6."""
    step = np.linalg.norm(np.diff(batch.clean, axis=1), axis=-1)
    moving = step[np.isfinite(step) & (step > 1e-6)]
    assert 0.2 < np.median(moving) < 1.5
    assert ((moving > 0.1) & (moving < 2.0)).mean() > 0.6 and (moving > 6.0).mean() < 0.03


def test_determinism_and_jobs():
    a = generate(24, steps=12, seed=3)
    _assert_equal(a, generate(24, steps=12, seed=3))
    _assert_equal(a, generate(24, steps=12, seed=3, jobs=2))
    _assert_equal(UniverseBatch.concat([generate_scene(int(s), 12) for s in a.seeds[:5]]), UniverseBatch.concat(_split(a, 5)))
    assert not np.array_equal(a.template, generate(24, steps=12, seed=4).template)


def _split(batch: UniverseBatch, n: int) -> list[UniverseBatch]:
    return [UniverseBatch(**{k: getattr(batch, k)[i : i + 1] for k in batch.__dataclass_fields__}) for i in range(n)]


def test_cartpole_action_drives_the_cart(batch):
    """The cart's x acceleration is explained by the actions of the two steps it spans (pymunk integrates the
    positions before the velocities, so both count), far better than by shuffled actions."""
    rng = np.random.default_rng(0)
    real, shuffled = [], []
    for i in np.flatnonzero(batch.template == TEMPLATES.index("cartpole")):
        c = batch.clean[i, :, : batch.n_objects[i]].astype(float)
        cart = int(np.argmin(c[:, :, 1].std(0)))  # the cart rides a horizontal rail
        acc = c[2:, cart, 0] - 2 * c[1:-1, cart, 0] + c[:-2, cart, 0]  # frame t+1's acceleration: actions t and t+1
        a = batch.discrete[i] if batch.is_discrete[i] else batch.continuous[i]
        if len(np.unique(a[:-1], axis=0)) < 2:
            continue

        def r2(a: np.ndarray, acc: np.ndarray = acc, discrete: bool = bool(batch.is_discrete[i])) -> float:
            f = np.eye(MAX_ACTIONS)[a] if discrete else np.c_[a, np.ones(len(a))]
            x = np.c_[f[:-2], f[1:-1]]
            resid = acc - x @ np.linalg.lstsq(x, acc, rcond=None)[0]
            return 1 - (resid**2).sum() / max(((acc - acc.mean()) ** 2).sum(), 1e-12)

        real.append(r2(a))
        shuffled.append(r2(a[rng.permutation(len(a))]))
    assert len(real) >= 20
    assert np.median(real) > 0.8 and np.median(shuffled) < 0.5


def test_point_robot_static_objects_stay_still(batch):
    for seed in range(30):
        raw = scenes.point_robot(np.random.default_rng(seed), STEPS)
        assert raw.world.shape[1] == len(raw.static)
        assert (raw.world[:, raw.static] == raw.world[:1, raw.static]).all()
    full = np.flatnonzero((batch.template == TEMPLATES.index("point_robot")) & (batch.n_objects == 4))
    assert len(full) >= 10
    for i in full:  # robot, mover and two boxes, or robot and three boxes: at least two slots never move
        still = (batch.clean[i] == batch.clean[i, :1]).all(axis=(0, 2))
        assert still.sum() >= 2


def test_save_load_round_trip(tmp_path, batch):
    part = UniverseBatch.concat(_split(batch, 7))
    part.save(tmp_path / "u.npz")
    _assert_equal(part, UniverseBatch.load(tmp_path / "u.npz"))
    assert len(UniverseBatch.concat([part, part])) == 14


def test_scene_seeds_avoid_the_benchmarks():
    index = np.r_[0, 1, 9, 99_999, 100_000, np.arange(0, 10**6, 997), 999_999]
    for seed in range(3):
        values = np.array([scene_seed(seed, int(i)) for i in index])
        assert (values >= 100_000).all() and values.min() >= UNIVERSE_SEED
    assert scene_seed(2, 999_999) < scene_seed(3, 0)  # no two (seed, index) collide
    with pytest.raises(ValueError):
        scene_seed(-1, 0)
    with pytest.raises(ValueError):
        scene_seed(0, 10**7)


def test_the_mix_sets_policies_and_maps_in_every_worker():
    from fwm_gym.foundation.universe import Mix

    held = generate(40, steps=12, seed=5, jobs=2, mix=Mix(policies=(0.0, 1.0, 0.0, 0.0)))
    discrete = held.discrete[held.is_discrete]
    assert len(discrete) > 5 and (discrete == discrete[:, :1]).all()  # held: one action a scene
    uniform = generate(40, steps=12, seed=5, mix=Mix(policies=(1.0, 0.0, 0.0, 0.0)))
    d = uniform.discrete[uniform.is_discrete]
    assert (d[:, 1:] != d[:, :-1]).mean() > 0.4
    _assert_equal(generate(12, steps=8, seed=5), generate(12, steps=8, seed=5, mix=Mix()))  # the default mix is the old universe
    with pytest.raises(ValueError, match="canonical"):
        Mix(canonical=1.5)
    with pytest.raises(ValueError, match="policy weights"):
        Mix(policies=(0.0, 0.0, 0.0, 1.0))


def test_pretrain_options_name_the_bad_mix(tmp_path):
    from fwm_gym.cli import main

    argv = ["-q", "pretrain", "--out", str(tmp_path), "--scenes", "4", "--steps", "1"]
    with pytest.raises(SystemExit) as bad:
        main([*argv, "--policies", "1,2"])
    assert bad.value.code == 2


def test_branches_step_one_state_under_every_action():
    plain = generate(40, steps=16, seed=5)
    branched = generate(40, steps=16, seed=5, branches=3)
    assert branched.branch_t.shape == (40, 3) and branched.branch_next.shape == (40, 3, MAX_ACTIONS, MAX_OBJECTS, 2)
    for name in ("discrete", "continuous", "n_objects", "template", "frame_size", "present"):
        np.testing.assert_array_equal(getattr(plain, name), getattr(branched, name), err_msg=name)
    # the scene goes on as without branches, but for the solver's warm start
    assert np.nanmax(np.abs(plain.clean - branched.clean)) < 0.5
    checked = spread = 0
    for i in range(40):
        times = branched.branch_t[i]
        assert len(set(times)) == 3 and ((times >= 1) & (times <= 14)).all()
        k = branched.n_objects[i]
        for b, t in enumerate(times):
            nxt = branched.branch_next[i, b]
            if branched.is_discrete[i]:
                alive = branched.branch_discrete[i, b] >= 0
                assert list(branched.branch_discrete[i, b, alive]) == list(range(branched.n_actions[i]))
                # the branch under the action the scene took is the scene's own next frame
                np.testing.assert_allclose(nxt[branched.discrete[i, t], :k], branched.clean[i, t + 1, :k], atol=0.05)
                spread += float(np.nanmax(np.abs(nxt[alive, :k] - nxt[alive, :k].mean(0))) > 1e-3)
                checked += 1
            else:
                alive = np.isfinite(nxt).any((-1, -2))
                assert alive.sum() == 4 and np.abs(branched.branch_continuous[i, b, alive]).max() <= 1.0
            assert np.isfinite(nxt[alive, :k]).all() and np.isnan(nxt[~alive]).all() and np.isnan(nxt[:, k:]).all()
    assert checked > 20 and spread / checked > 0.5  # most actions do something a frame later


def test_a_universe_file_from_before_the_branches_loads_without_them(tmp_path):
    old = generate(5, steps=8, seed=2)
    np.savez_compressed(tmp_path / "old.npz", **{n: getattr(old, n) for n in old.__dataclass_fields__ if not n.startswith("branch_")})
    back = UniverseBatch.load(tmp_path / "old.npz")
    assert back.branch_t.shape == (5, 0) and back.branch_next.shape == (5, 0, MAX_ACTIONS, MAX_OBJECTS, 2)
    _assert_equal(back, old)


def test_the_mix_sets_the_observation_noise():
    from fwm_gym.foundation.universe import Mix

    quiet = generate(60, steps=10, seed=6, mix=Mix(jitter=0.0))
    seen = quiet.present
    assert np.abs(quiet.xy[seen] - quiet.clean[seen]).max() <= 0.25  # only the rounding to 0.5 or 0.125 px is left
    noisy = generate(60, steps=10, seed=6)
    assert np.nanmax(np.abs(noisy.xy - noisy.clean)) > 0.5
    np.testing.assert_array_equal(quiet.clean, noisy.clean)  # the scenes themselves are the same
    with pytest.raises(ValueError, match="jitter"):
        Mix(jitter=-1.0)


def test_the_drift_moves_the_observed_centroids_slowly_and_leaves_the_scenes_as_they_were():
    from fwm_gym.foundation.universe import Mix

    still = generate(60, steps=30, seed=6, mix=Mix(jitter=0.0))
    drifting = generate(60, steps=30, seed=6, mix=Mix(jitter=0.0, drift=0.2))
    np.testing.assert_array_equal(drifting.clean, still.clean)
    np.testing.assert_array_equal(drifting.present, still.present)  # the other draws are untouched
    offset = drifting.xy - drifting.clean
    moved = np.nanmax(np.abs(offset), axis=(1, 2, 3)) > 0.3
    assert 0.25 < moved.mean() < 0.75  # about half the scenes drift
    step = np.diff(offset, axis=1)[moved]
    assert np.nanstd(step) < 0.6 * np.nanstd(offset[moved])  # a walk: the offset moves less in a step than it spans
    with pytest.raises(ValueError, match="drift"):
        Mix(drift=2.0)


def test_the_mix_can_draw_only_some_templates(tmp_path):
    from fwm_gym.foundation.universe import Mix, template_shares

    carts = generate(30, steps=8, seed=5, jobs=2, mix=Mix(templates=("cartpole", "thruster")))
    assert {TEMPLATES[t] for t in carts.template} == {"cartpole", "thruster"}
    shares = template_shares(("cartpole", "thruster"))
    assert shares.sum() == pytest.approx(1.0) and (shares[[TEMPLATES.index("cartpole"), TEMPLATES.index("thruster")]] > 0).all()
    _assert_equal(generate(12, steps=8, seed=5), generate(12, steps=8, seed=5, mix=Mix(templates=())))  # empty: all, as before
    with pytest.raises(ValueError, match="Unknown scene templates"):
        generate(2, steps=8, mix=Mix(templates=("cart_pole",)))
    from fwm_gym.cli import main

    with pytest.raises(SystemExit) as bad:
        main(["-q", "pretrain", "--out", str(tmp_path), "--scenes", "4", "--steps", "1", "--templates", "cartpole,nothing"])
    assert bad.value.code == 2
