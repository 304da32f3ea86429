"""The ``fwm-gym`` command line: one-line errors with exit status 2, help with defaults, the
version, predictor keywords and seeds on the subcommands, logging. No model is loaded."""

import json
import logging
from importlib.metadata import version

import pytest

from fwm_gym.cli import COMMANDS, build_parser, main
from fwm_gym.log import LOGGER, cli_logging, level_of
from fwm_gym.testing import CompletionServer
from fwm_gym.world.worlds import world_names


def _usage_error(argv, capsys) -> str:
    """Run ``argv``; assert exit status 2 and a single line on stderr; that line."""
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


@pytest.mark.parametrize(
    "argv",
    [
        ["eval", "--worlds", "cartpole,foo"],
        ["fidelity", "--worlds", "foo"],
        ["collect", "--world", "foo", "--out", "unused"],
    ],
)
def test_an_unknown_world_is_one_line_naming_the_choices(argv, capsys):
    line = _usage_error(argv, capsys)
    assert line.startswith(f"fwm-gym {argv[0]}: error:") and "foo" in line
    assert all(name in line for name in world_names())


@pytest.mark.parametrize(
    "argv, expected",
    [
        (["eval", "--m", "1,x"], "--m: expected an integer, got 'x'"),
        (["eval", "--k", "0"], "--k: expected an integer >= 1, got 0"),
        (["eval", "--sequences", "many"], "--sequences"),
        (["demo", "--steps", "0"], "--steps: expected an integer >= 1, got 0"),
        (["demo", "--predictor", "oracle"], "invalid choice: 'oracle'"),
        (["collect", "--world", "cartpole", "--sequences", "-3", "--out", "unused"], "--sequences"),
        (["collect", "--world", "cartpole", "--noise", "1.5", "--out", "unused"], "--noise: expected a probability in [0, 1], got 1.5"),
        (["train", "--kind", "mlp", "--data", "d", "--m", "x", "--out", "o"], "--m"),
        (["fidelity", "--starts", "0"], "--starts must be >= 1"),
        (["bogus"], "invalid choice: 'bogus'"),
    ],
)
def test_bad_numbers_and_names_are_one_line(argv, expected, capsys):
    assert expected in _usage_error(argv, capsys)


@pytest.mark.parametrize("command", ["demo", "eval", "fidelity"])
@pytest.mark.parametrize("text, expected", [("{bad", "not valid JSON"), ("[1, 2]", "expected a JSON object")])
def test_bad_predictor_kwargs_are_one_line(command, text, expected, capsys):
    line = _usage_error([command, "--predictor-kwargs", text], capsys)
    assert "--predictor-kwargs" in line and expected in line


def test_a_library_value_error_is_one_line(tmp_path, capsys):
    # The kwargs reach make_predictor, which refuses them: the library's ValueError, not argparse's.
    argv = ["demo", "--predictor", "constant-velocity", "--predictor-kwargs", '{"foo": 1}', "--steps", "1", "--out", str(tmp_path)]
    assert _usage_error(argv, capsys) == "fwm-gym demo: error: The constant-velocity predictor takes no arguments, got ['foo']"


def test_a_missing_dataset_is_one_line_and_v_shows_its_traceback(tmp_path, capsys):
    argv = ["train", "--kind", "mlp", "--data", str(tmp_path / "none"), "--m", "2", "--out", str(tmp_path / "m.pt")]
    assert "collect one with: fwm-gym collect" in _usage_error(argv, capsys)
    with pytest.raises(SystemExit) as exc:
        main(["-v", *argv])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and "Traceback (most recent call last)" in err
    assert err.strip().splitlines()[-1].startswith("fwm-gym train: error: No dataset at")


def test_eval_takes_the_seed_and_predictor_kwargs(tmp_path, capsys):
    args = build_parser()[0].parse_args(["eval", "--seed", "7", "--predictor-kwargs", '{"dtype": "float32"}', "--m", "2,4"])
    assert args.seed == 7 and args.predictor_kwargs == {"dtype": "float32"} and args.m == [2, 4]
    base = ["eval", "--predictors", "constant-velocity", "--m", "2", "--k", "2", "--sequences", "1", "--out", str(tmp_path)]
    http = [*base, "--predictors", "http", "--predictor-kwargs", '{"base_url": "ftp://nowhere"}']  # the last --predictors wins
    assert "Expected an http(s) base_url, got 'ftp://nowhere'" in _usage_error(http, capsys)  # they reach the backend
    assert main([*base, "--seed", "3"]) == 0
    assert (tmp_path / "results.csv").exists()


def test_the_seed_is_an_option_of_every_subcommand_that_draws():
    _, parsers = build_parser()
    for name in ("demo", "collect", "train", "eval", "fidelity"):
        assert any("--seed" in a.option_strings for a in parsers[name]._actions), name


def test_eval_default_seed_is_the_test_seed():
    from fwm_gym.experiments.evaluate import TEST_SEED

    assert build_parser()[0].parse_args(["eval"]).seed == TEST_SEED


def test_demo_runs_the_http_backend_from_the_command_line(tmp_path, capsys):
    with CompletionServer() as server:  # a local server that copies the last line: no model
        kwargs = json.dumps({"base_url": server.url, "model": "copy"})
        assert main(["demo", "--predictor", "http", "--predictor-kwargs", kwargs, "--steps", "2", "--out", str(tmp_path)]) == 0
    assert "step  2" in capsys.readouterr().out
    assert json.loads((tmp_path / "rollout.json").read_text())["steps"] == 2


def test_an_unreachable_server_is_one_line(tmp_path, capsys):
    with CompletionServer() as server:
        url = server.url  # a port that was free a moment ago and is closed now
    kwargs = json.dumps({"base_url": url})
    line = _usage_error(["demo", "--predictor", "http", "--predictor-kwargs", kwargs, "--steps", "1", "--out", str(tmp_path)], capsys)
    assert line.startswith("fwm-gym demo: error: ConnectionError:") and url in line


def test_version(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out.strip() == f"fwm-gym {version('fwm-gym')}"


@pytest.mark.parametrize("command", [None, *COMMANDS])
def test_help_shows_defaults_and_no_rest_markup(command, capsys, monkeypatch):
    monkeypatch.setenv("COLUMNS", "1000")  # no wrapping: each option's help on one line
    with pytest.raises(SystemExit) as exc:
        main(["--help"] if command is None else [command, "--help"])
    out = capsys.readouterr().out
    assert exc.value.code == 0
    assert "``" not in out and ":func:" not in out and ":class:" not in out
    if command is None:
        return
    flat = " ".join(out.split())
    options = [a for a in build_parser()[1][command]._actions if a.option_strings and a.help != "==SUPPRESS=="]
    shown = [a for a in options if a.default not in (None, False, "==SUPPRESS==") and not a.required and a.dest not in ("help", "verbose", "quiet")]
    assert shown, command
    for action in shown:  # every real default is in the help, as the parser holds it
        assert f"(default: {action.default})" in flat, (command, action.dest)


def test_verbosity_levels():
    assert [level_of(v, q) for v, q in [(0, 0), (1, 0), (2, 0), (0, 1), (0, 2), (0, 5)]] == [20, 10, 10, 30, 40, 40]
    assert build_parser()[0].parse_args(["-q", "eval"]).quiet == 1
    assert build_parser()[0].parse_args(["eval", "-vv"]).verbose == 2


def test_the_library_is_silent_and_the_cli_handler_is_scoped(capsys):
    logger = logging.getLogger(LOGGER)
    assert any(isinstance(h, logging.NullHandler) for h in logger.handlers)
    before = list(logger.handlers), logger.level
    with cli_logging(logging.INFO):
        logging.getLogger("fwm_gym.predict.llm.predictor").info("prompt cut")
        logging.getLogger("fwm_gym.predict.guard").debug("not shown at INFO")
    assert (list(logger.handlers), logger.level) == before
    logging.getLogger("fwm_gym.predict.guard").warning("not shown: no CLI handler any more")
    err = capsys.readouterr().err
    assert err == "INFO fwm_gym.predict.llm.predictor: prompt cut\n"


def test_the_guard_logs_its_fallbacks_at_debug(caplog):
    import numpy as np

    from fwm_gym.predict.base import Prediction, PredictionRequest
    from fwm_gym.predict.guard import guarded

    req = PredictionRequest(("a",), [[[1.0, 5.0]], [[2.0, 5.0]]], [0, 0], (10, 10), max_step=2.0)
    with caplog.at_level(logging.DEBUG, logger=LOGGER):
        assert guarded(req, Prediction(np.array([[9.0, 5.0]]))).fallback == "constant_velocity"
    assert [r.getMessage() for r in caplog.records] == ["answer replaced by constant velocity: displacement of 7.0 px exceeds the 2.0 px bound"]


def test_collect_records_random_actions_with_noise_one(tmp_path, capsys):
    """``--noise 1``: every action drawn at random (the random-action training data), written
    in the manifest; the same seeds under the controller give other actions."""
    from fwm_gym.experiments.data import load_dataset

    runs = {}
    for noise in ("1", "0"):
        out = tmp_path / f"noise{noise}"
        assert main(["collect", "-q", "--world", "cartpole", "--sequences", "3", "--m", "2", "--k", "8", "--out", str(out), "--noise", noise]) == 0
        assert json.loads((out / "manifest.json").read_text())["config"]["noise"] == float(noise)
        runs[noise] = load_dataset(out, frames=False).actions
    assert runs["1"].shape == runs["0"].shape == (3, 10)
    assert (runs["1"] != runs["0"]).any()


def test_a_history_longer_than_the_env_lasts_is_one_line(tmp_path, capsys):
    argv = ["demo", "--predictor", "constant-velocity", "--beside", "", "--history", "1000000", "--steps", "1", "--out", str(tmp_path)]
    line = _usage_error(argv, capsys)
    assert line.startswith("fwm-gym demo: error: The real env ended within") and "lower history m" in line
