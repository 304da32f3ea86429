"""What a new user hit (issue 28, item 4): each mistake refused early, with a message that helps."""

from __future__ import annotations

import subprocess
import sys

import gymnasium as gym
import pytest

import fwm_gym  # noqa: F401  (registers the FWM-* ids)
from fwm_gym.demo import check_temperature, demo
from fwm_gym.gym.registration import surrogate_ids, unknown_surrogate
from fwm_gym.predict import LLM_PREDICTORS, PREDICTORS, make_predictor
from fwm_gym.world.spec import load_spec


def _cli(*argv: str) -> subprocess.CompletedProcess:
    """The command line in a fresh interpreter: its exit status, stderr, and on stdout whether
    torch and transformers were imported by the time it exited."""
    code = (
        "import sys\nfrom fwm_gym.cli import main\n"
        f"try:\n    main({list(argv)!r})\nexcept SystemExit as e:\n    print(e.code, 'torch' in sys.modules, 'transformers' in sys.modules)\n"
    )
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)


@pytest.mark.parametrize("value", ["-1", "nan", "inf"])
def test_demo_refuses_a_bad_temperature_before_torch_is_imported(value):
    r = _cli("demo", "--temperature", value)
    assert r.stdout.split() == ["2", "False", "False"], r.stdout + r.stderr
    assert r.stderr.strip().splitlines() == [f"fwm-gym demo: error: temperature: expected a number >= 0 (0: greedy), got {float(value)}"]


def test_demo_refuses_a_temperature_for_a_predictor_that_does_not_sample_an_llm():
    r = _cli("demo", "--predictor", "pretrained", "--temperature", "0.5", "--beside", "")
    assert r.stdout.split() == ["2", "False", "False"], r.stdout + r.stderr
    (line,) = r.stderr.strip().splitlines()
    assert line.startswith("fwm-gym demo: error: temperature applies to the LLM predictors (llm, ") and "'pretrained' has none" in line


def test_temperature_check_of_the_library():
    for name in LLM_PREDICTORS:
        check_temperature(name, 0.0)
        check_temperature(name, 1.5)
    for name in set(PREDICTORS) - set(LLM_PREDICTORS):
        check_temperature(name, None)
        with pytest.raises(ValueError, match="applies to the LLM predictors"):
            check_temperature(name, 0.7)
    with pytest.raises(ValueError, match=">= 0"):
        demo(1, None, "llm", 0, None, -0.1)  # type: ignore[arg-type]  # refused before anything is read or written
    assert set(LLM_PREDICTORS) <= set(PREDICTORS) and {"llamacpp", "http", "llm-velocity"} <= set(LLM_PREDICTORS)


def test_unknown_predictor_message_fits_a_command_line():
    with pytest.raises(ValueError) as err:
        make_predictor("oracle", load_spec("cartpole"))
    text = str(err.value)
    assert text.startswith("Unknown predictor 'oracle'; known: ['llm'")
    assert "Predictor instance" not in text and "'knn:DATA'" in text


def test_unknown_predictor_on_the_command_line_is_one_line_without_python_advice(tmp_path):
    r = _cli("eval", "--predictors", "oracle", "--out", str(tmp_path / "out"))
    assert r.stdout.split()[0] == "2", r.stdout + r.stderr
    (line,) = r.stderr.strip().splitlines()
    assert line.startswith("fwm-gym eval: error: Unknown predictor 'oracle'; known: ") and "Predictor instance" not in line


@pytest.mark.parametrize(
    ("typo", "meant"),
    [
        ("FWM-CartPol-v0", "FWM-CartPole-v0"),
        ("fwm-cartpole-v0", "FWM-CartPole-v0"),
        ("FWMLunarLander-v0", "FWM-LunarLander-v0"),
        ("FWM-Robots-v0", "FWM-Robot-v0"),
    ],
)
def test_a_mistyped_fwm_id_is_answered_with_the_fwm_ids(typo, meant):
    with pytest.raises(gym.error.NameNotFound) as err:
        gym.make(typo)
    text = str(err.value)
    assert f"Did you mean `{meant}`?" in text
    assert text.endswith("fwm-gym's imagined worlds: " + ", ".join(surrogate_ids()))


def test_an_fwm_id_of_no_world_lists_the_fwm_ids_and_never_a_plain_env():
    with pytest.raises(gym.error.NameNotFound) as err:
        gym.make("FWM-MountainCar-v0")
    assert str(err.value) == unknown_surrogate("FWM-MountainCar")
    assert "Did you mean" not in str(err.value) and "FWM-CartPole-v0" in str(err.value)


def test_other_ids_keep_gymnasiums_own_checks():
    with pytest.raises(gym.error.NameNotFound, match="Did you mean: `CartPole`"):
        gym.make("CartPol-v1")
    with pytest.raises(gym.error.VersionNotFound):
        gym.make("FWM-CartPole-v9")
    assert {"FWM-CartPole-v0", "FWM-LunarLander-v0"} <= set(surrogate_ids())
