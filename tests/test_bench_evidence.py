"""The evidence benchmark (benchmarks/bench_evidence.py) runs end to end on a few cart-pole sequences."""

from __future__ import annotations

import sys

from benchmarks_import import load_benchmark


def test_cart_pole_smoke(tmp_path, monkeypatch, capsys):
    bench = load_benchmark("bench_evidence")
    out = tmp_path / "evidence.md"
    argv = ["bench_evidence.py", "--worlds", "cartpole", "--sequences", "3", "--frames", "12", "--evidence", "0,1", "--out", str(out)]
    monkeypatch.setattr(sys, "argv", argv)
    bench.main()
    row = [line for line in out.read_text().splitlines() if line.startswith("| cartpole |")]
    assert len(row) == 1
    cells = [c.strip() for c in row[0].strip("|").split("|")]
    assert cells[1] == "3" and len(cells) == 6  # world, sequences, prior, likeliest, two weights
    assert cells[3].split(" ")[0] in bench.ExpertsPredictor().names
