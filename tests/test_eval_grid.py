"""The batched closed-loop eval: batch-independent sequences, one predict call per step,
resumable cells, CIs, the upright/falling split and bad input."""

import numpy as np
import pytest

from fwm_gym.experiments import evaluate, rollout
from fwm_gym.experiments.evaluate import Cell, reference_splits, run_cell, run_grid
from fwm_gym.experiments.metrics import safety_f1_fpr
from fwm_gym.experiments.stats import f1_fpr_ci
from fwm_gym.predict import make_predictor
from fwm_gym.world.worlds import get_world


class Counting:
    """A predictor that counts its predict calls and their rows (the real constant velocity inside)."""

    def __init__(self, inner):
        self.inner, self.calls = inner, []
        self.deterministic, self.batched = True, True

    def open_slot(self):
        return self.inner.open_slot()

    def reset(self, slot, seed):
        self.inner.reset(slot, seed)

    def predict(self, requests):
        self.calls.append(len(requests))
        return self.inner.predict(requests)


class Tilting(Counting):
    """Constant velocity with the pole drawn 3 px further left each step: a controller that
    sees it pushes left, so its real world goes elsewhere."""

    def predict(self, requests):
        out = self.inner.predict(requests)
        for p in out:
            p.xy[1, 0] -= 3.0
        return out


def _same(a, b):
    """Rows equal, NaN equal to NaN."""
    return len(a) == len(b) and all(x.keys() == y.keys() and all(x[k] == y[k] or (x[k] != x[k] and y[k] != y[k]) for k in x) for x, y in zip(a, b))


def test_batched_rollouts_are_the_sequences_run_one_by_one():
    spec = get_world("cartpole").world_spec
    counting = Counting(make_predictor("constant-velocity", spec))
    batched = run_cell("cartpole", counting, "cv", 2, 5, 3, scored=(3, 5), batch=2)
    assert counting.calls == [2] * 5 + [1] * 5  # one call per step for all live sequences of a batch
    splits = batched.split
    alone = run_cell("cartpole", make_predictor("constant-velocity", spec), "cv", 2, 5, 3, scored=(3, 5), batch=1, splits=splits)
    for key in ("pred", "real", "mse", "ssim", "pred_angle", "real_angle"):
        assert np.array_equal(getattr(batched, key), getattr(alone, key), equal_nan=True), key
    assert np.array_equal(batched.real_safe, alone.real_safe) and np.array_equal(batched.split, alone.split)
    # Closed loop: each sequence's controller acts on its own imagined frames, so the real
    # worlds differ between predictors.
    tilting = run_cell("cartpole", Tilting(make_predictor("constant-velocity", spec)), "tilting", 2, 5, 3, scored=(3, 5), batch=3, splits=splits)
    assert not np.allclose(tilting.real[:, 4], batched.real[:, 4])


def test_finished_cells_are_not_recomputed(tmp_path, monkeypatch):
    rows, _ = run_grid(["cartpole"], ["constant-velocity"], [2], [2, 3], 3, progress=False, out=tmp_path)
    assert (tmp_path / "cells" / "cartpole__constant-velocity__m2.npz").exists()

    def boom(*args, **kwargs):
        raise AssertionError("recomputed a finished cell")

    monkeypatch.setattr(evaluate, "run_cell", boom)
    again, _ = run_grid(["cartpole"], ["constant-velocity"], [2], [2, 3], 3, progress=False, out=tmp_path)
    assert _same(again, rows)
    assert Cell.load(tmp_path / "cells" / "cartpole__constant-velocity__m2.npz").fingerprint.startswith("kwargs:")
    with pytest.raises(AssertionError, match="recomputed"):  # other settings: a new cell
        run_grid(["cartpole"], ["constant-velocity"], [2], [2, 3], 4, progress=False, out=tmp_path)
    with pytest.raises(AssertionError, match="recomputed"):
        run_grid(["cartpole"], ["constant-velocity"], [2], [2, 3], 3, progress=False, out=tmp_path, fresh=True)


def test_reference_splits_are_kept_beside_the_cells(tmp_path, monkeypatch):
    run_grid(["cartpole"], ["constant-velocity"], [2], [3], 3, progress=False, out=tmp_path)
    (kept,) = (tmp_path / "splits").glob("*.npy")
    assert np.array_equal(np.load(kept), reference_splits("cartpole", 2, 3, range(3)))

    def boom(*args, **kwargs):
        raise AssertionError("splits recomputed")

    monkeypatch.setattr(rollout, "reference_splits", boom)  # what cached_splits calls
    run_grid(["cartpole"], ["frozen"], [2], [3], 3, progress=False, out=tmp_path)  # another predictor, the same m
    with pytest.raises(AssertionError, match="splits recomputed"):
        run_grid(["cartpole"], ["frozen"], [1], [3], 3, progress=False, out=tmp_path)  # another m
    with pytest.raises(AssertionError, match="splits recomputed"):
        run_grid(["cartpole"], ["frozen"], [2], [3], 3, progress=False, out=tmp_path, fresh=True)


@pytest.mark.slow
def test_cells_run_in_parallel_processes_equal_serial_ones(tmp_path):
    args = (["cartpole", "lunar_lander"], ["constant-velocity"], [1, 2], [2, 3], 3)
    serial, _ = run_grid(*args, progress=False, out=tmp_path / "serial")
    parallel, _ = run_grid(*args, progress=False, out=tmp_path / "parallel", jobs=2)
    assert len(list((tmp_path / "parallel" / "cells").glob("*.npz"))) == 4
    assert len(list((tmp_path / "parallel" / "splits").glob("*.npy"))) == 2  # the cart pole's m = 1, 2 (the lander has none)
    untimed = [[{k: v for k, v in r.items() if k != "seconds_per_sequence"} for r in rows] for rows in (serial, parallel)]
    assert _same(*untimed)
    with pytest.raises(ValueError, match="an out folder when jobs > 1"):
        run_grid(*args, progress=False, jobs=2)
    # Refused before any worker starts: a bad predictor, one cell listed twice.
    with pytest.raises(ValueError, match="Unknown predictor 'oracle'"):
        run_grid(["cartpole"], ["constant-velocity", "oracle"], [1, 2], [2], 2, progress=False, out=tmp_path / "bad", jobs=2)
    with pytest.raises(ValueError, match="would both be kept in"):
        run_grid(["cartpole"], ["constant-velocity"], [1, 1], [2], 2, progress=False, out=tmp_path / "bad", jobs=2)
    assert not list((tmp_path / "bad").glob("cells/*.npz"))


def test_cell_round_trip(tmp_path):
    spec = get_world("lunar_lander").world_spec
    cell = run_cell("lunar_lander", make_predictor("constant-velocity", spec), "constant-velocity", 1, 4, 2, scored=(4,))
    cell.save(tmp_path / "c.npz")
    back = Cell.load(tmp_path / "c.npz")
    assert back.meta == cell.meta and np.array_equal(back.pred, cell.pred, equal_nan=True) and back.strip.shape == cell.strip.shape
    row = evaluate.summarise("lunar_lander", back, 4)
    assert row["cd_x_lander_lo"] <= row["cd_x_lander"] <= row["cd_x_lander_hi"] and "angle_mae_deg" not in row
    # The real centroids are the coverage-weighted ones of the imagined latents, not mask means.
    from fwm_gym.pipeline.latent import centroids
    from fwm_gym.pipeline.perception import Perception
    from fwm_gym.pipeline.segment import ColorSegmenter

    eye = Perception(spec, ColorSegmenter.from_spec(spec))
    seg = eye.segment([cell.strip[0][3]])[0]  # sequence 0's real frame at k = 4
    got = eye.points(seg)
    assert np.allclose(cell.real[0, 3, 0], got[0])
    # The heading point: not measured (NaN in the cell) while the lander is on the frame's border;
    # else measured against each eye's own reference view, made upright by the lander's symmetry.
    if got[1] is None:
        assert np.isnan(cell.real[0, 3, 1]).all()
    else:
        assert np.allclose(cell.real[0, 3, 1], got[1], atol=0.05)
    assert not np.allclose(cell.real[0, 3, 0], centroids(seg)["lander"])


def test_cells_rerun_when_the_model_file_or_predictor_kwargs_change(tmp_path):
    from fwm_gym.experiments.evaluate import predictor_fingerprint

    model = tmp_path / "mlp_m2.pt"
    model.write_bytes(b"one")
    first = predictor_fingerprint(f"mlp:{tmp_path}/mlp_m{{m}}.pt", 2)
    model.write_bytes(b"two")
    assert predictor_fingerprint(f"mlp:{tmp_path}/mlp_m{{m}}.pt", 2) != first
    assert predictor_fingerprint("llm", 1, {"a": 1, "b": 2}) == predictor_fingerprint("llm", 1, {"b": 2, "a": 1})
    assert predictor_fingerprint("llm", 1, {"a": 1}) != predictor_fingerprint("llm", 1, {"a": 2})


def test_slots_are_opened_once_per_predictor_and_llm_backends_get_the_llm_batch(monkeypatch):
    spec = get_world("cartpole").world_spec
    opened, batches, lists = [], [], []

    class Slots(Counting):
        def open_slot(self):
            opened.append(1)
            return self.inner.open_slot()

    monkeypatch.setattr(evaluate, "resolve_predictor", lambda name, world, m, **kw: Slots(make_predictor("constant-velocity", spec)))
    inner = evaluate.run_cell

    def recording(*args):
        batches.append(args[7])
        lists.append(args[11])
        return inner(*args)

    monkeypatch.setattr(evaluate, "run_cell", recording)
    run_grid(["cartpole"], ["llamacpp"], [1, 2], [1], 2, progress=False)
    assert batches == [evaluate._LLM_BATCH] * 2 and lists[0] is lists[1] and len(opened) == 2


def test_reference_split_is_the_controller_on_real_frames():
    from fwm_gym.experiments.data import MAX_TRIES, make_controller, make_real_world
    from fwm_gym.pipeline.perception import Perception, gather
    from fwm_gym.pipeline.segment import ColorSegmenter

    splits = reference_splits("cartpole", 2, 30, range(4))
    assert set(splits) <= {"upright", "falling"} and len(splits) == 4
    # Sequence 3 by hand: its start, then its controller on the real frames.
    world = get_world("cartpole")
    rng = np.random.default_rng([evaluate.TEST_SEED, 3])
    real, controller = make_real_world(world, run_on=True), make_controller(world, int(rng.integers(2**31)))
    eye = Perception(world.world_spec, ColorSegmenter.from_spec(world.world_spec))
    got = gather(
        real, 2, controller, seed=int(rng.integers(2**31)), burn_in=int(rng.integers(0, 41)), in_view=eye.in_view, max_wait=300, max_tries=MAX_TRIES
    )
    frame, states = got.frames[-1], []
    for _ in range(30):
        frame, _, _, _, info = real.step(controller(frame))
        states.append(info["state"])
    assert splits[3] == world.split(states)
    assert set(reference_splits("lunar_lander", 1, 2, range(2))) == {""}


def test_f1_fpr_ci_brackets_the_point_estimate():
    rng = np.random.default_rng(0)
    actual = rng.random(200) < 0.6
    predicted = np.where(rng.random(200) < 0.8, actual, ~actual)
    (f1, lo, hi), (fpr, flo, fhi) = f1_fpr_ci(predicted, actual, seed=1)
    assert (f1, fpr) == pytest.approx(safety_f1_fpr(predicted, actual))
    assert lo < f1 < hi and flo < fpr < fhi and hi - lo < 0.2
    (_, _, _), (fpr, flo, fhi) = f1_fpr_ci([True, False], [True, True])
    assert np.isnan(fpr) and np.isnan(flo)  # no unsafe sequence: undefined


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"worlds": ["pong"]}, r"Expected a world name in \['cartpole'"),
        ({"predictors": ["oracle"]}, r"Unknown predictor 'oracle'; known: \['llm'"),
        ({"sequences": 0}, "a grid with no sequences"),
        ({"ms": []}, "at least one world, predictor and m"),
        ({"ks": [0]}, "k >= 1"),
        ({"jobs": 0}, "jobs >= 1"),
    ],
)
def test_bad_grids_are_one_line_value_errors(kwargs, match):
    args = {"worlds": ["cartpole"], "predictors": ["constant-velocity"], "ms": [1], "ks": [1], "sequences": 1, "progress": False, **kwargs}
    with pytest.raises(ValueError, match=match) as exc:
        run_grid(**args)
    assert "\n" not in str(exc.value)


def test_a_model_of_another_m_or_world_is_refused(tmp_path):
    from fwm_gym.experiments.data import collect, load_dataset
    from fwm_gym.predict.learned import save_baseline, train_baseline

    data = load_dataset(collect("cartpole", 2, 2, 3, tmp_path / "d", progress=False))
    save_baseline(train_baseline("mlp", data, get_world("cartpole").world_spec, 2, epochs=1, progress=False), tmp_path / "mlp_m2.pt")
    with pytest.raises(ValueError, match=r"trained for m=2, asked for m=4; train one with --m 4"):
        run_grid(["cartpole"], [f"mlp:{tmp_path}/mlp_m2.pt"], [4], [1], 1, progress=False)
    with pytest.raises(ValueError, match=r"trained for world='cartpole', asked for world='gym_cartpole'"):
        run_grid(["gym_cartpole"], [f"mlp:{tmp_path}/mlp_m{{m}}.pt"], [2], [1], 1, progress=False)
    with pytest.raises(ValueError, match="trained for kind='mlp', asked for kind='lstm'"):
        run_grid(["cartpole"], [f"lstm:{tmp_path}/mlp_m{{m}}.pt"], [2], [1], 1, progress=False)
