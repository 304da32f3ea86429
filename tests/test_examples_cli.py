import json
import runpy
import sys
from pathlib import Path

import cv2
import pytest

from fwm_gym.cli import main

ROOT = Path(__file__).resolve().parents[1]


def test_demo_writes_real_vs_imagined_picture(tmp_path, capsys):
    assert main(["demo", "--predictor", "constant-velocity", "--steps", "3", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "step  1" in out and "safe=" in out
    # The real row, then one row per predictor (the pretrained model imagines beside it).
    assert "constant-velocity predicted" in out and "pretrained predicted" in out and " error " in out
    picture = cv2.imread(str(tmp_path / "real_vs_imagined.png"))
    assert picture is not None and picture.shape[0] == 300 and picture.shape[1] % 150 == 0
    record = json.loads((tmp_path / "rollout.json").read_text())
    assert record["rows"] == ["real", "constant-velocity", "pretrained"]
    assert all(v is not None and v >= 0 for v in record["mean_error_px"].values())


def test_demo_without_a_second_predictor(tmp_path, capsys):
    assert main(["demo", "--predictor", "constant-velocity", "--beside", "", "--steps", "2", "--out", str(tmp_path)]) == 0
    assert cv2.imread(str(tmp_path / "real_vs_imagined.png")).shape[0] == 200


@pytest.mark.slow
def test_demo_with_the_embedded_llm(tmp_path, capsys):
    assert main(["demo", "--steps", "2", "--out", str(tmp_path)]) == 0
    assert "predicted cart=" in capsys.readouterr().out


def test_wrap_any_env_example(capsys):
    runpy.run_path(str(ROOT / "examples" / "wrap_any_env.py"), run_name="__main__")
    assert "step 4: ball at x=30.5, safe=True" in capsys.readouterr().out


def test_safety_check_example(capsys, monkeypatch):
    monkeypatch.setattr(sys, "argv", ["safety_check.py", "--predictor", "constant-velocity", "--sequences", "2", "--horizon", "5"])
    runpy.run_path(str(ROOT / "examples" / "safety_check.py"), run_name="__main__")
    assert "F1 =" in capsys.readouterr().out


@pytest.mark.slow
def test_train_ppo_example_runs_end_to_end(capsys, monkeypatch, tmp_path):
    monkeypatch.setattr(
        sys, "argv", ["train_ppo_in_surrogate.py", "--total-timesteps", "64", "--n-steps", "64", "--eval-episodes", "1", "--log-dir", str(tmp_path)]
    )
    runpy.run_path(str(ROOT / "examples" / "train_ppo_in_surrogate.py"), run_name="__main__")
    assert "real cart pole return over 1 episodes" in capsys.readouterr().out


def test_train_ppo_example_with_batched_envs(capsys, monkeypatch, tmp_path):
    argv = [
        "train_ppo_in_surrogate.py",
        "--n-envs",
        "2",
        "--total-timesteps",
        "32",
        "--n-steps",
        "16",
        "--eval-episodes",
        "1",
        "--log-dir",
        str(tmp_path),
    ]
    monkeypatch.setattr(sys, "argv", argv)
    runpy.run_path(str(ROOT / "examples" / "train_ppo_in_surrogate.py"), run_name="__main__")
    assert "real cart pole return over 1 episodes" in capsys.readouterr().out
