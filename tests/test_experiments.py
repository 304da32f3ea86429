"""collect -> train -> eval end to end on a tiny grid; dataset integrity."""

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


def test_dataset_checks(tmp_path):
    path = collect("robot", 4, 2, 3, tmp_path / "d", shard_size=2, progress=False)
    with pytest.raises(DatasetError, match="holds 'robot' sequences"):
        load_dataset(path, world="cartpole")
    with pytest.raises(DatasetError, match="asked for m=4"):
        load_dataset(path, m=4, k=1)
    with pytest.raises(DatasetError, match="other settings"):
        collect("robot", 4, 3, 3, path, shard_size=2, progress=False)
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
    data = tmp_path / "cp"
    assert main(["collect", "--world", "cartpole", "--sequences", "6", "--m", "2", "--k", "4", "--out", str(data), "--shard-size", "3"]) == 0
    ds = load_dataset(data, "cartpole", 2, 4)
    assert ds.frames.shape == (6, 6, 96, 144, 3) and set(ds.split) <= {"upright", "falling"}
    model = tmp_path / "mlp_m{m}.pt"
    assert main(["train", "--kind", "mlp", "--data", str(data), "--m", "2", "--epochs", "2", "--out", str(tmp_path / "mlp_m2.pt")]) == 0
    assert main(["train", "--kind", "vae", "--data", str(data), "--m", "1", "--epochs", "1", "--out", str(tmp_path / "vae.pt")]) == 0
    out = tmp_path / "results"
    predictors = f"constant-velocity,mlp:{model},vae:{tmp_path / 'vae.pt'}"
    assert main(["eval", "--worlds", "cartpole", "--predictors", predictors, "--m", "2", "--k", "2,4", "--sequences", "2", "--out", str(out)]) == 0
    table = (out / "results.md").read_text()
    assert "| constant-velocity | 2 | 4 | all |" in table and "mlp:" in table and "vae:" in table
    assert (out / "results.csv").exists() and (out / "cartpole_metrics.png").exists()


def test_eval_of_an_untrained_baseline_says_how_to_train_it(tmp_path):
    with pytest.raises(ValueError, match="fwm-gym train --kind lstm"):
        main(["eval", "--predictors", "lstm", "--m", "1", "--k", "1", "--sequences", "1", "--out", str(tmp_path)])
    with pytest.raises(FileNotFoundError, match="fwm-gym train"):
        main(["eval", "--predictors", f"mlp:{tmp_path}/none.pt", "--m", "1", "--k", "1", "--sequences", "1", "--out", str(tmp_path)])


@pytest.mark.parametrize("world", ["gym_cartpole", "gym_lunar_lander", "robot"])
def test_eval_on_gymnasium_worlds_and_the_robot(world):
    if world == "gym_lunar_lander":
        pytest.importorskip("Box2D")
    from fwm_gym.experiments.evaluate import run_grid

    rows, _ = run_grid([world], ["constant-velocity"], [2], [3], 2, progress=False)
    assert {r["k"] for r in rows} == {3} and all(r["n"] >= 1 for r in rows)
    assert all(np.isfinite(r["ssim"]) for r in rows)


def test_default_horizons_follow_the_paper():
    from fwm_gym.worlds import get_world

    assert get_world("cartpole").horizons == (10, 20, 30) and get_world("gym_cartpole").horizons == (10, 20, 30)
    assert get_world("lunar_lander").horizons == (10, 20, 30, 40, 50, 60) == get_world("gym_lunar_lander").horizons


def test_eval_of_an_unknown_world_is_a_usage_error(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["eval", "--worlds", "cartpole,foo", "--sequences", "1"])
    assert exc.value.code == 2 and "--worlds" in capsys.readouterr().err
