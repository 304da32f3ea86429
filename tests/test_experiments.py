"""collect -> train -> eval end to end on a tiny grid; dataset integrity; bad input."""

import json

import numpy as np
import pytest

from fwm_gym.cli import main
from fwm_gym.experiments.data import DatasetError, collect, load_dataset


def test_resumed_collect_equals_an_uninterrupted_one(tmp_path):
    full = collect("robot", 6, 2, 3, tmp_path / "full", shard_size=2, progress=False)
    part = tmp_path / "part"
    collect("robot", 6, 2, 3, part, shard_size=2, progress=False)
    # simulate an interruption: lose the last shard and its manifest entry, damage another
    manifest = json.loads((part / "manifest.json").read_text())
    (part / manifest["shards"][-1]["file"]).unlink()
    manifest["shards"] = manifest["shards"][:-1]
    (part / "manifest.json").write_text(json.dumps(manifest))
    (part / manifest["shards"][0]["file"]).write_bytes(b"truncated")
    collect("robot", 6, 2, 3, part, shard_size=2, progress=False)
    a, b = load_dataset(full), load_dataset(part)
    assert np.array_equal(a.frames, b.frames) and np.array_equal(a.actions, b.actions) and np.array_equal(a.seeds, b.seeds)
    assert not list(part.glob("*.tmp*"))


@pytest.mark.slow
def test_parallel_collect_equals_a_serial_one(tmp_path):
    serial = load_dataset(collect("cartpole", 4, 2, 3, tmp_path / "s", shard_size=1, progress=False))
    parallel = load_dataset(collect("cartpole", 4, 2, 3, tmp_path / "p", shard_size=1, progress=False, jobs=2))
    assert np.array_equal(serial.frames, parallel.frames) and np.array_equal(serial.latents, parallel.latents)
    assert serial.latents.shape == (4, 5, 2, 2) and np.isfinite(serial.latents).all()


def test_dataset_checks(tmp_path):
    path = collect("robot", 4, 2, 3, tmp_path / "d", shard_size=2, progress=False)
    with pytest.raises(DatasetError, match="holds 'robot' sequences"):
        load_dataset(path, world="cartpole")
    with pytest.raises(DatasetError, match="asked for m=4"):
        load_dataset(path, m=4, k=1)
    with pytest.raises(DatasetError, match="other settings"):
        collect("robot", 4, 3, 3, path, shard_size=2, progress=False)
    light = load_dataset(path, frames=False, limit=3)
    assert len(light) == 3 and light.frames.shape == (3, 0) and light.latents is not None and light.latents.shape[:2] == (3, 5)
    # The recorded latents are the envs' (Perception's coverage-weighted centroids).
    from fwm_gym.pipeline.perception import Perception
    from fwm_gym.pipeline.segment import ColorSegmenter
    from fwm_gym.world.worlds import get_world

    spec = get_world("robot").world_spec
    eye = Perception(spec, ColorSegmenter.from_spec(spec))
    full = load_dataset(path)
    assert np.allclose(full.latents[0], eye.latents(eye.segment(list(full.frames[0])))[0], atol=1e-4)
    # A format-1 dataset (mask-mean latents): its frames load, its latents are not used.
    manifest = json.loads((path / "manifest.json").read_text())
    manifest["config"]["format"] = 1
    (path / "manifest.json").write_text(json.dumps(manifest))
    old = load_dataset(path, frames=False)
    assert old.latents is None and old.frames.shape[:2] == (4, 5)
    manifest["config"]["format"] = 2
    (path / "manifest.json").write_text(json.dumps(manifest))
    shard = json.loads((path / "manifest.json").read_text())["shards"][1]["file"]
    data = (path / shard).read_bytes()
    (path / shard).write_bytes(data[: len(data) // 2])  # a truncated shard
    with pytest.raises(DatasetError, match="damaged"):
        load_dataset(path)
    skipped = load_dataset(path, on_corrupt="skip")
    assert skipped.skipped_shards == [shard] and len(skipped) == 2
    with pytest.raises(DatasetError, match="No dataset"):
        load_dataset(tmp_path / "nothing")


def test_collect_train_eval_end_to_end(tmp_path, capsys):
    from fwm_gym.experiments.world_model import VAEReconstructionError, save_world_model, train_world_model

    data = tmp_path / "cp"
    assert main(["collect", "--world", "cartpole", "--sequences", "6", "--m", "2", "--k", "4", "--out", str(data), "--shard-size", "3"]) == 0
    ds = load_dataset(data, "cartpole", 2, 4)
    assert ds.frames.shape == (6, 6, 96, 144, 3) and set(ds.split) <= {"upright", "falling"}
    model = tmp_path / "mlp_m{m}.pt"
    assert main(["train", "--kind", "mlp", "--data", str(data), "--m", "2", "--epochs", "2", "--out", str(tmp_path / "mlp_m2.pt")]) == 0
    # One epoch on 6 sequences loses the objects: refused, not saved, with how long to train.
    with pytest.raises(SystemExit) as exc:
        main(["train", "--kind", "vae", "--data", str(data), "--m", "1", "--epochs", "1", "--out", str(tmp_path / "vae.pt")])
    assert exc.value.code == 2 and "more epochs" in capsys.readouterr().err and not (tmp_path / "vae.pt").exists()
    with pytest.raises(VAEReconstructionError, match=r"likely needs about \d+ more epochs \(--epochs \d+\)"):
        train_world_model(ds, (96, 144), epochs=1, progress=False)
    # The eval path of a frame model (the check switched off: this is plumbing, not quality).
    save_world_model(train_world_model(ds, (96, 144), epochs=1, progress=False, require_found=0.0), tmp_path / "vae.pt")
    out = tmp_path / "results"
    predictors = f"constant-velocity,mlp:{model},vae:{tmp_path / 'vae.pt'}"
    assert main(["eval", "--worlds", "cartpole", "--predictors", predictors, "--m", "2", "--k", "2,4", "--sequences", "2", "--out", str(out)]) == 0
    table = (out / "results.md").read_text()
    assert "| constant-velocity | 2 | all | 4 | 2 |" in table and "mlp:" in table and "vae:" in table
    assert (out / "results.csv").exists() and (out / "cartpole_metrics.png").exists()
    rows = list(__import__("csv").DictReader((out / "results.csv").open()))
    vae = [r for r in rows if r["predictor"].startswith("vae") and r["split"] == "all"]
    cv = [r for r in rows if r["predictor"] == "constant-velocity" and r["split"] == "all"]
    assert vae and all(r["auroc"] != "" and 0 <= float(r["brier"]) <= 1 for r in vae)  # the CNN gives a probability
    assert all(r.get("auroc", "") == "" for r in cv)  # a hard verdict gives none
    assert all(float(r["f1_lo"]) <= float(r["f1"]) <= float(r["f1_hi"]) for r in cv)


@pytest.mark.slow
def test_the_vae_reconstructs_the_objects(tmp_path):
    """The VAE baseline learns the cart and the pole from a few hundred frames: held-out
    reconstructions show both, near where the frames have them. (Trained with squared error
    through the decoder's sigmoid, as before, it drew a blank frame: 0% found.)"""
    from fwm_gym.experiments.world_model import train_world_model

    ds = load_dataset(collect("cartpole", 24, 2, 14, tmp_path / "cp", progress=False), frames=True)
    model = train_world_model(ds, (96, 144), epochs=3, batch_size=16, progress=False)
    objects = model.report["objects"]
    assert set(objects) == {"cart", "pole"}
    assert all(c["found"] >= 0.9 and c["centroid_error_px"] < 5.0 for c in objects.values()), objects


def test_eval_of_an_untrained_baseline_says_how_to_train_it(tmp_path):
    from fwm_gym.experiments.evaluate import run_grid

    with pytest.raises(ValueError, match="fwm-gym train --kind lstm --data DATA --m 1"):
        run_grid(["cartpole"], ["lstm"], [1], [1], 1, progress=False)
    # Missing for one m: named with that m, before any rollout runs.
    with pytest.raises(FileNotFoundError, match="fwm-gym train --kind mlp --data DATA --m 2 --out"):
        run_grid(["cartpole"], [f"mlp:{tmp_path}/none_m{{m}}.pt"], [2], [1], 1, progress=False)
    with pytest.raises(SystemExit) as exc:
        main(["eval", "--predictors", f"mlp:{tmp_path}/none.pt", "--m", "1", "--k", "1", "--sequences", "1", "--out", str(tmp_path)])
    assert exc.value.code == 2


@pytest.mark.parametrize("world", ["gym_cartpole", "gym_lunar_lander", "robot"])
def test_eval_on_gymnasium_worlds_and_the_robot(world):
    if world == "gym_lunar_lander":
        pytest.importorskip("Box2D")
    from fwm_gym.experiments.evaluate import run_grid

    rows, _ = run_grid([world], ["constant-velocity"], [2], [3], 2, progress=False)
    assert {r["k"] for r in rows} == {3} and all(r["n"] >= 1 for r in rows)
    assert all(np.isfinite(r["ssim"]) for r in rows)
    if "lander" in world:  # the paper's per-axis CD
        assert all(np.isfinite(r["cd_x_lander"]) and np.isfinite(r["cd_y_lander"]) for r in rows)


def test_gymnasium_cart_pole_can_fall_in_the_experiments():
    from fwm_gym.experiments.data import make_real_world

    env = make_real_world("gym_cartpole", run_on=True)
    _, info = env.reset(seed=0)
    assert info["cost"] == 0.0 and info["safe"]
    safe = []
    for _ in range(80):
        _, _, terminated, _, info = env.step(0)
        assert not terminated
        assert info["cost"] == (0.0 if info["safe"] else 1.0)  # Safety-Gymnasium's convention
        safe.append(info["safe"])
    assert not all(safe)  # past pi/4: unsafe, which CartPole-v1's 12-degree end never shows
    env.reset(seed=0)
    ended = [env.step(0)[2] for _ in range(3)]
    assert not any(ended)
    plain = make_real_world("gym_cartpole")
    plain.reset(seed=0)
    assert any(plain.step(0)[2] for _ in range(80))  # elsewhere (fidelity) it still ends


def test_default_horizons_follow_the_paper():
    from fwm_gym.world.worlds import get_world

    assert get_world("cartpole").horizons == (10, 20, 30) and get_world("gym_cartpole").horizons == (10, 20, 30)
    assert get_world("lunar_lander").horizons == (10, 20, 30, 40, 50, 60) == get_world("gym_lunar_lander").horizons


def test_eval_of_an_unknown_world_is_a_usage_error(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["eval", "--worlds", "cartpole,foo", "--sequences", "1"])
    assert exc.value.code == 2 and "--worlds" in capsys.readouterr().err
