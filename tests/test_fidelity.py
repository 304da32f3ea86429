"""The open-loop fidelity benchmark: its statistics, a tiny run, the command line."""

from __future__ import annotations

import csv
import math
import os

import numpy as np
import pytest

from fwm_gym.cli import main
from fwm_gym.experiments.fidelity import TRIVIAL, run_fidelity
from fwm_gym.experiments.fidelity_report import write_report
from fwm_gym.experiments.stats import auroc, bootstrap_ci, brier, paired_ratio_ci
from fwm_gym.pipeline.perception import Perception
from fwm_gym.pipeline.segment import ColorSegmenter
from fwm_gym.world.worlds import get_world


def test_bootstrap_ci_contains_the_mean_and_shrinks_with_n():
    rng = np.random.default_rng(0)
    widths = []
    for n in (20, 200, 2000):
        x = rng.normal(3.0, 1.0, n)
        mean, lo, hi = bootstrap_ci(x, seed=1)
        assert lo <= mean <= hi and mean == pytest.approx(x.mean())
        widths.append(hi - lo)
    assert widths[0] > widths[1] > widths[2]
    assert bootstrap_ci(x, seed=1) == bootstrap_ci(x, seed=1)  # seeded
    assert all(math.isnan(v) for v in bootstrap_ci([]))


def test_paired_ratio():
    rng = np.random.default_rng(0)
    b = rng.uniform(1, 2, 100)
    assert paired_ratio_ci(b, b) == (1.0, 1.0, 1.0)
    ratio, lo, hi = paired_ratio_ci(2 * b + rng.normal(0, 0.01, 100), b)
    assert lo <= ratio <= hi and ratio == pytest.approx(2.0, abs=0.01) and hi - lo < 0.02  # paired: tight


def test_auroc_and_brier():
    labels = [True, True, False, False]
    assert auroc([0.9, 0.8, 0.2, 0.1], labels) == 1.0
    assert auroc([0.1, 0.2, 0.8, 0.9], labels) == 0.0
    assert auroc([0.5, 0.5, 0.5, 0.5], labels) == 0.5
    assert auroc([1.0, 0.5, 0.5, 0.0], labels) == 0.875  # one tie among four pairs
    assert math.isnan(auroc([0.3, 0.4], [True, True]))
    assert brier([1.0, 0.0, 0.5], [True, False, True]) == pytest.approx(0.25 / 3)
    assert brier([0.0, 1.0], [True, False]) == 1.0


@pytest.fixture(scope="module")
def tiny():
    return run_fidelity(["cartpole"], ["random"], ["frozen"], n_starts=2, m=3, k=3, resamples=200, keep_frames=True)


def test_tiny_run_frozen_error_is_the_first_real_move(tiny):
    spec = get_world("cartpole").world_spec
    eye = Perception(spec, ColorSegmenter.from_spec(spec))  # the metric's centroids: Perception's own
    starts = tiny.starts[("cartpole", "random")].starts
    assert len(starts) == 2 and starts[0].real_frames is not None
    dists = []
    for st in starts:  # independently: the last reset frame's and the next real frame's centroids
        before, after = (eye.latents(eye.segment([frame]))[0][0] for frame in (st.frames[-1], st.real_frames[0]))
        dists.append(np.linalg.norm(after - before, axis=-1).mean())
    row = next(r for r in tiny.rows if r["predictor"] == "frozen" and r["k"] == 1)
    assert row["l2"] == pytest.approx(np.mean(dists), abs=1e-6)
    assert row["starts"] == 2 and row["skipped"] == 0


def test_tiny_run_rows_and_ratio(tiny, tmp_path):
    assert {r["predictor"] for r in tiny.rows} == set(TRIVIAL)  # the trivial ones are added
    assert sorted({r["k"] for r in tiny.rows}) == [1, 3]
    for r in tiny.rows:
        best = next(b for b in tiny.rows if b["k"] == r["k"] and b["predictor"] == r["best_trivial"])
        assert (best["ratio"], best["ratio_lo"], best["ratio_hi"]) == (1.0, 1.0, 1.0)
        assert r["ratio"] >= 1.0 - 1e-12 and "l2_true" in r  # no trivial one beats the best; a true latent
        assert r["f1"] == 1.0 or math.isnan(r["f1"]) or r["unsafe"] >= 0
    paths = write_report(tiny, tmp_path)
    assert {p.name for p in paths} >= {"fidelity.csv", "fidelity_curves.csv", "fidelity.md"}
    with (tmp_path / "fidelity.csv").open() as f:
        assert len(list(csv.DictReader(f))) == len(tiny.rows)
    with (tmp_path / "fidelity_curves.csv").open() as f:
        curves = list(csv.DictReader(f))
    assert len(curves) == len(TRIVIAL) * 3  # every step 1..k of every predictor
    frozen_k1 = next(r for r in tiny.rows if r["predictor"] == "frozen" and r["k"] == 1)["l2"]
    assert float(next(c["l2"] for c in curves if c["predictor"] == "frozen" and c["k"] == "1")) == pytest.approx(frozen_k1)
    md = (tmp_path / "fidelity.md").read_text()
    assert "## cartpole / random (2 starts, 0 skipped)" in md and "CPU:" in md and "| frozen | 1 | 2 |" in md


def test_the_same_starts_for_every_predictor():
    a = run_fidelity(["cartpole"], ["random"], ["frozen"], n_starts=2, m=3, k=3, resamples=10)
    b = run_fidelity(["cartpole"], ["random"], ["constant-velocity"], n_starts=2, m=3, k=3, resamples=10)
    for sa, sb in zip(a.starts[("cartpole", "random")].starts, b.starts[("cartpole", "random")].starts):
        assert np.array_equal(sa.frames, sb.frames) and np.array_equal(sa.actions, sb.actions)
        assert np.array_equal(sa.states, sb.states) and np.array_equal(sa.real_xy, sb.real_xy, equal_nan=True)
    assert {(r["predictor"], r["k"]): r["l2"] for r in a.rows} == {(r["predictor"], r["k"]): r["l2"] for r in b.rows}


def test_cache_round_trip(tmp_path):
    a = run_fidelity(["cartpole"], ["controller"], ["frozen"], n_starts=2, m=2, k=2, resamples=10, cache=tmp_path)
    assert list(tmp_path.glob("*.npz"))
    b = run_fidelity(["cartpole"], ["controller"], ["frozen"], n_starts=2, m=2, k=2, resamples=10, cache=tmp_path)
    assert [r["l2"] for r in a.rows] == [r["l2"] for r in b.rows]


def test_jobs_give_the_serial_run(tmp_path, monkeypatch):
    import fwm_gym.experiments.fidelity as fidelity

    monkeypatch.setattr(fidelity, "_RECORD_PIECE", 2)  # the starts in two pieces per cell, as the rollouts (batch 2)
    kwargs = dict(n_starts=3, m=3, k=3, batch=2, resamples=20)
    worlds, policies, predictors = ["cartpole"], ["random", "controller"], ["frozen", "linear-fit"]
    serial = run_fidelity(worlds, policies, predictors, **kwargs)
    parallel = run_fidelity(worlds, policies, predictors, cache=tmp_path, jobs=2, **kwargs)
    assert len(list(tmp_path.glob("*.npz"))) == 2  # each cell's starts, recorded by a worker

    def same(a, b):  # NaN (an AUROC with one class) equals NaN
        return a == b or (isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b))

    assert len(parallel.rows) == len(serial.rows)
    for a, b in zip(parallel.rows, serial.rows):
        assert a.keys() == b.keys()
        assert all(same(a[key], b[key]) for key in a if not key.startswith("s_per_step")), (a, b)
    assert parallel.settings["jobs"] == 2 and set(parallel.starts) == set(serial.starts)
    with pytest.raises(ValueError, match="jobs"):
        run_fidelity(worlds, policies, predictors, jobs=0, **kwargs)


@pytest.mark.parametrize("batch, samples", [(32, 1), (32, 8), (32, 5), (4, 8), (3, 3)])
def test_a_rollout_piece_is_whole_serial_batches(batch, samples):
    from fwm_gym.experiments.fidelity import _piece

    per = _piece(True, batch, samples)
    assert 1 <= per <= batch and (per * samples) % batch == 0  # whole batches of rows
    assert _piece(False, batch, samples) == batch  # one row per start


def test_the_llm_kwargs_and_samples_go_to_every_llm_backend_as_in_eval():
    from fwm_gym.experiments.fidelity import _Plan, is_stochastic

    plan = _Plan([], ["llm", "llm-velocity", "http", "llamacpp", "constant-velocity"], 1, 4, 2, 8, 2, 0, None, {"samples": 2}, False)
    assert [bool(plan.kwargs(n)) for n in plan.names] == [True, True, True, True, False]
    assert [is_stochastic(n, None) for n in plan.names] == [True, True, True, True, False]


@pytest.mark.parametrize(
    "argv",
    [
        ["--worlds", "pong"],
        ["--predictors", "frozen,bogus"],
        ["--predictors", "mlp"],
        ["--policies", "greedy"],
        ["--starts", "0"],
        ["--threshold", "1.5"],
        ["--jobs", "0"],
    ],
)
def test_cli_bad_input_exits_2(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["fidelity", *argv])
    assert exc.value.code == 2
    assert len(capsys.readouterr().err.strip().splitlines()[-1]) > 0


def test_cli_tiny_run(tmp_path, capsys):
    argv = ["fidelity", "--worlds", "cartpole", "--policies", "random", "--predictors", "frozen", "--starts", "2", "--k", "2", "--out", str(tmp_path)]
    assert main(argv) == 0
    got = capsys.readouterr()
    assert got.out.startswith("CPU: ") and "wall time" in got.out and (tmp_path / "fidelity.md").exists()
    assert "starts cartpole/random" in got.err  # the progress bars
    before = os.environ.get("HF_HUB_DISABLE_PROGRESS_BARS")
    assert main(["-q", *argv]) == 0
    assert "starts cartpole/random" not in capsys.readouterr().err  # -q: none
    assert os.environ.get("HF_HUB_DISABLE_PROGRESS_BARS") == before  # hub bars: off during the command only


@pytest.mark.slow
def test_quick_like_run_with_the_llm(tmp_path):
    fid = run_fidelity(["gym_cartpole"], ["controller"], [*TRIVIAL, "llm"], n_starts=4, m=4, k=3, batch=8, samples=2, resamples=100)
    rows = [r for r in fid.rows if r["predictor"] == "llm"]
    assert [r["k"] for r in rows] == [1, 3] and all(r["samples"] == 2 and r["starts"] == 4 for r in rows)
    assert all(math.isfinite(r["l2"]) and math.isfinite(r["ratio"]) for r in rows)
    assert write_report(fid, tmp_path)


def test_the_held_policy_holds_one_action():
    from fwm_gym.experiments.fidelity_starts import record_starts

    starts = record_starts("cartpole", "held", 3, m=3, k=4, seed=5)
    assert len(starts.starts) == 3
    for start in starts.starts:
        assert len({*np.asarray(start.reset_actions).tolist(), *np.asarray(start.actions).tolist()}) == 1


def test_a_try_run_without_frames_finds_the_start_a_rendered_search_finds(monkeypatch):
    """A random CartPole-v1 start takes many tries; those that end are first run without
    rendering. Rendering every try instead finds the same start, frame for frame."""
    from fwm_gym.experiments import fidelity_starts
    from fwm_gym.experiments.data import make_real_world

    env = make_real_world("gym_cartpole")
    with env.without_frames():
        obs, info = env.reset(seed=3)
        blind = [env.step(0) for _ in range(3)]
    assert obs is None and all(step[0] is None for step in blind)
    frame, _ = env.reset(seed=3)
    seen = [env.step(0) for _ in range(3)]
    assert frame.shape == (*get_world("gym_cartpole").world_spec.frame_size, 3)
    assert [s[4]["state"].tolist() for s in blind] == [s[4]["state"].tolist() for s in seen]  # the same physics

    fast = [fidelity_starts.record_start("gym_cartpole", "random", i, 3, 25, seed=7, env=env) for i in range(3)]
    dry = []
    monkeypatch.setattr(fidelity_starts, "_ends_within", lambda *args: dry.append(1) or False)
    monkeypatch.setattr(fidelity_starts, "_START_TRIES", fidelity_starts._DRY_TRIES)  # every try rendered, the same budget
    slow = [fidelity_starts.record_start("gym_cartpole", "random", i, 3, 25, seed=7, env=env) for i in range(3)]
    env.close()
    assert len(dry) > 6  # many tries: the search was not trivial
    for a, b in zip(fast, slow):
        assert a is not None and b is not None
        assert np.array_equal(a.frames, b.frames) and np.array_equal(a.actions, b.actions)
        assert np.array_equal(a.states, b.states) and np.array_equal(a.real_xy, b.real_xy, equal_nan=True)


def test_a_start_reads_its_heading_point_from_its_own_frames_alone():
    # The pymunk lander's nose is measured against a reference view of the lander's body, taken
    # from the first frame that shows it whole. A start's reset rows must not depend on the
    # starts rolled out before it in the same call: a serial run and --jobs pieces differed.
    from dataclasses import replace

    from fwm_gym.experiments.fidelity_starts import record_starts
    from fwm_gym.experiments.open_loop import open_loop
    from fwm_gym.predict import make_predictor

    starts = record_starts("lunar_lander", "random", 5, 4, 2)
    assert 4 in [st.index for st in starts.starts]  # the start whose nose moved with start 0's view
    spec = get_world("lunar_lander").world_spec
    together = open_loop(starts, make_predictor("frozen", spec), batch=8).xy
    alone = np.concatenate([open_loop(replace(starts, starts=[st]), make_predictor("frozen", spec)).xy for st in starts.starts])
    np.testing.assert_array_equal(together, alone)
