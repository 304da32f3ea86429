"""The out-of-family benchmark (benchmarks/bench_out_of_family.py) runs end to end on a tiny MountainCar measurement."""

from __future__ import annotations

import csv
import math
from types import ModuleType

from benchmarks_import import load_benchmark

from fwm_gym.foundation.pretrain import SHIPPED


def _bench() -> ModuleType:
    return load_benchmark("bench_out_of_family")


def test_mountain_car_smoke(tmp_path):
    bench = _bench()
    assert SHIPPED.is_file()  # the package ships the weights
    predictors = ["frozen", "constant-velocity", "constant-acceleration", "linear-fit", "pretrained"]
    argv = [
        "--envs",
        "MountainCar-v0",
        "--starts",
        "3",
        "--k",
        "2",
        "--predictors",
        ",".join(predictors),
        "--resamples",
        "200",
        "--out",
        str(tmp_path),
    ]
    assert bench.main(argv) == 0
    with open(tmp_path / "out_of_family.csv") as f:
        rows = list(csv.DictReader(f))
    assert [(r["predictor"], int(r["k"])) for r in rows] == [(p, k) for p in predictors for k in (1, 2)]
    assert all(r["env"] == "MountainCar-v0" and int(r["starts"]) == 3 for r in rows)
    assert all(math.isfinite(float(r["mean_err_px"])) and float(r["mean_err_px"]) >= 0 for r in rows)
    by = {(r["predictor"], int(r["k"])): r for r in rows}
    assert float(by["linear-fit", 2]["ratio_linear_fit"]) == 1.0  # a predictor against itself
    assert by["frozen", 1]["best_trivial"] in ("frozen", "constant-velocity", "constant-acceleration")
    assert (tmp_path / "out_of_family.md").read_text().count("| frozen |") == 1
