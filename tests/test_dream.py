"""The dream loop: a tiny run on the real pymunk cart pole end to end, its pieces, and bad input."""

from __future__ import annotations

import csv
import dataclasses
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

import fwm_gym  # noqa: F401  (registers the real worlds)
from fwm_gym.cli import main
from fwm_gym.predict.base import PredictionRequest
from fwm_gym.predict.learned import _features, rollout_loss
from fwm_gym.training import dream as dream_module
from fwm_gym.training.agent import RealAgent, algorithm, make_agent
from fwm_gym.training.dream import RECIPES, DreamConfig, anneal_agent, dream, evaluate, recipe_settings
from fwm_gym.training.ensemble import Ensemble, window_features
from fwm_gym.training.real import Experience, real_env, run_episode
from fwm_gym.training.surrogate import DreamVecEnv
from fwm_gym.world.predicates import PredicateSpec
from fwm_gym.world.spec import WorldSpec
from fwm_gym.world.worlds import get_world

TINY = {
    "first_steps": 100,
    "round_steps": 50,
    "imagined_steps": 256,
    "members": 2,
    "gradient_steps": 60,
    "refit_steps": 20,
    "n_envs": 4,
    "eval_episodes": 1,
    "agent_kwargs": {"batch_size": 64, "n_epochs": 4},
}


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[dict]]:
    torch.set_num_threads(1)
    out = tmp_path_factory.mktemp("dream")
    result = dream("cartpole", 150, 0, out, **TINY)
    return out, result.rows


@pytest.fixture(scope="module")
def random_experience() -> Experience:
    env = real_env("cartpole")
    rng = np.random.default_rng(0)
    return Experience("cartpole", [run_episode(env, lambda o: int(rng.integers(2)), 100 + i) for i in range(6)])


def test_tiny_loop_writes_curve_plot_logs_and_agent(trained: tuple[Path, list[dict]]) -> None:
    out, rows = trained
    assert [r["real_transitions"] for r in rows] == [100, 150]  # the first round, then one round of 50: the budget exactly
    with open(out / "curve.csv") as f:
        table = list(csv.DictReader(f))
    assert len(table) == 2 and float(table[-1]["real_transitions"]) == 150
    assert all(1.0 <= float(r["real_return_mean"]) <= 500.0 for r in table)  # real cart-pole returns: 1 per step
    assert np.isnan(float(table[0]["model_error_px"])) and 0.0 < float(table[1]["model_error_px"]) < 5.0
    assert (out / "curve.png").stat().st_size > 1000
    assert list((out / "tb" / "real").glob("events.out.tfevents.*")) and (out / "tb" / "progress.csv").is_file()
    assert {"agent.zip", "agent.json", "config.json"} <= {p.name for p in out.iterdir()}


def test_evaluate_reloads_the_agent_and_scores_it_on_the_real_world(trained: tuple[Path, list[dict]], capsys: pytest.CaptureFixture[str]) -> None:
    out, _ = trained
    mean, std, returns = evaluate(out, 2, 7)
    assert len(returns) == 2 and mean == pytest.approx(np.mean(returns)) and all(1 <= r <= 500 for r in returns)
    assert main(["dream", "--evaluate", str(out), "--episodes", "2", "--seed", "7"]) == 0
    line = capsys.readouterr().out.strip().splitlines()[-1]
    assert re.fullmatch(r"real return: [\d.]+ ± [\d.]+ over 2 episodes", line), line
    assert line == f"real return: {mean:.1f} ± {std:.1f} over 2 episodes"  # the same seeds give the same episodes
    agent = RealAgent(out)
    assert agent.world == "cartpole" and agent.mean is not None and agent.mean.shape == (8,)


def test_ensemble_features_match_the_package_mlp(random_experience: Experience) -> None:
    spec = get_world("cartpole").world_spec
    data = random_experience.windows(4)
    ours = window_features(data.latents[:5, :-1], data.actions[:5, :-1], spec.frame_size, 2)
    theirs = np.stack([_features(x, a, spec.frame_size, 2) for x, a in zip(data.latents[:5, :-1], data.actions[:5, :-1])])
    np.testing.assert_allclose(ours, theirs, rtol=1e-6)
    ens = Ensemble(spec, 4, 2, members=2, gradient_steps=30)
    ens.fit(data, 0)
    requests = [PredictionRequest.for_world(spec, xy, [*acts, 1]) for xy, acts in random_experience.starts(4)[:20]]
    batched = ens.predict(requests)
    one_by_one = np.stack([np.stack([p.xy for p in member.predict(requests)]) for member in ens.members])
    np.testing.assert_allclose(batched, one_by_one, atol=1e-9)


def test_experience_pads_windows_and_leaves_out_terminal_starts(random_experience: Experience) -> None:
    first = random_experience.episodes[0]
    data = random_experience.windows(4, [first])
    assert len(data) == len(first)  # one window per real transition
    np.testing.assert_array_equal(data.latents[0, :4], np.repeat(first.xy[:1], 4, 0))
    np.testing.assert_array_equal(data.latents[0, 4], first.xy[1])
    assert first.terminated and len(random_experience.starts(4)) == sum(len(e.xy) - e.terminated for e in random_experience.episodes)


def test_long_windows_hold_the_steps_a_rollout_should_reach(random_experience: Experience) -> None:
    first = random_experience.episodes[0]
    data = random_experience.windows(4, [first], ahead=6)
    assert len(data) == len(first) - 5 and data.latents.shape[1] == 10
    np.testing.assert_array_equal(data.latents[0, :4], np.repeat(first.xy[:1], 4, 0))
    np.testing.assert_array_equal(data.latents[0, 4:], first.xy[1:7])  # real steps only after the padded history
    np.testing.assert_array_equal(data.actions[0, 3:9], first.actions[:6])
    with pytest.raises(ValueError, match="at least 1000 real transitions"):
        random_experience.windows(4, [first], ahead=1000)


def test_the_ensembles_rollout_phase_lowers_its_rollout_error(random_experience: Experience) -> None:
    spec = get_world("cartpole").world_spec
    data, long = random_experience.windows(4), random_experience.windows(4, ahead=8)
    track = torch.from_numpy(long.latents.astype(np.float32))
    onehot = torch.nn.functional.one_hot(torch.from_numpy(long.actions[:, :-1]), 2).float()
    errors = []
    for rollout in (0, 8):
        ens = Ensemble(spec, 4, 2, members=2, gradient_steps=300, rollout=rollout, rollout_steps=100)
        ens.fit(data, 0, long=long)
        with torch.no_grad():
            errors.append([float(rollout_loss(member.model, track, onehot, 4, spec.frame_size)) for member in ens.members])
    assert all(after < 0.9 * before for before, after in zip(*errors)), errors
    with pytest.raises(ValueError, match="m \\+ rollout = 12 steps"):
        Ensemble(spec, 4, 2, rollout=8).fit(data, 0, long=random_experience.windows(4, ahead=3))


def test_imagined_world_starts_from_real_states_and_truncates(random_experience: Experience) -> None:
    spec = get_world("cartpole").world_spec
    ens = Ensemble(spec, 4, 2, members=2, gradient_steps=30)
    ens.fit(random_experience.windows(4), 0)
    env = real_env("cartpole")
    venv = DreamVecEnv(spec, ens, random_experience.starts(4), env.action_space, n_envs=3, horizon=5, penalty=10.0)  # type: ignore[arg-type]
    obs = venv.reset()
    assert obs.shape == (3, 8)
    ended = np.zeros(3, bool)
    for _ in range(5):
        obs, rewards, dones, infos = venv.step(np.array([0, 1, 0]))
        assert all(r <= 1.0 - 10.0 * i["disagreement"] + 1e-5 for r, i in zip(rewards, infos))  # the penalty
        assert all("terminal_observation" in i for i, d in zip(infos, dones) if d)
        ended |= dones
    assert ended.all()  # terminated by the spec's predicates, or truncated at the horizon of 5
    tight = DreamVecEnv(spec, ens, random_experience.starts(4), env.action_space, n_envs=2, max_disagreement=1e-9)  # type: ignore[arg-type]
    tight.reset()
    _, _, dones, infos = tight.step(np.array([1, 1]))
    assert dones.all() and all(i["TimeLimit.truncated"] for i in infos if i["disagreement"] > 1e-9)


def _safe_and_never_safe(random_experience: Experience) -> tuple[WorldSpec, WorldSpec, Ensemble, Any]:
    """The cart pole's spec; the same under a predicate no imagined step keeps (no cart is left
    of the frame's left edge); a small MLP fitted on the random experience; the action space."""
    spec = get_world("cartpole").world_spec
    never = dataclasses.replace(spec, safety=PredicateSpec("coord_range", {"object": "cart", "axis": "x", "high": 0.0}))
    ens = Ensemble(spec, 4, 2, members=1, gradient_steps=10)
    ens.fit(random_experience.windows(4), 0)
    return spec, never, ens, real_env("cartpole").action_space


def test_the_cost_is_subtracted_on_each_imagined_unsafe_step(random_experience: Experience) -> None:
    spec, never, ens, space = _safe_and_never_safe(random_experience)
    got = {}
    for world, cost in ((spec, 5.0), (never, 0.0), (never, 5.0)):
        venv = DreamVecEnv(world, ens, random_experience.starts(4), space, n_envs=2, seed=3, cost=cost)  # type: ignore[arg-type]
        venv.reset()
        _, rewards, _, infos = venv.step(np.array([0, 1]))
        got[world is never, cost] = rewards, [i["cost"] for i in infos]
    assert got[False, 5.0][1] == [0.0, 0.0] and np.allclose(got[False, 5.0][0], got[True, 0.0][0])  # safe: no cost taken
    assert got[True, 5.0][1] == [1.0, 1.0] and np.allclose(got[True, 5.0][0], got[True, 0.0][0] - 5.0)
    with pytest.raises(ValueError, match="cost >= 0"):
        DreamVecEnv(spec, ens, random_experience.starts(4), space, cost=-1.0)  # type: ignore[arg-type]


def test_an_unsafe_step_ends_the_imagined_episode_when_asked(random_experience: Experience) -> None:
    spec, never, ens, space = _safe_and_never_safe(random_experience)
    got = {}
    for world, ends in ((spec, True), (never, False), (never, True)):
        venv = DreamVecEnv(world, ens, random_experience.starts(4), space, n_envs=2, seed=3, cost=5.0, unsafe_ends=ends)  # type: ignore[arg-type]
        venv.reset()
        before = [im.track.xy.copy() for im in venv.ims]
        _, rewards, dones, infos = venv.step(np.array([0, 1]))
        got[world is never, ends] = rewards, dones, infos, before, venv
    assert not got[False, True][1].any()  # safe steps end nothing
    assert not got[True, False][1].any()  # unsafe, but not asked: the episode goes on
    rewards, dones, infos, before, venv = got[True, True]
    assert dones.all() and np.allclose(rewards, got[True, False][0])  # the cost is taken once, on the step that ends
    for i, info in enumerate(infos):
        assert info["cost"] == 1.0 and not info["TimeLimit.truncated"]  # terminated, not truncated: no bootstrap past the exit
        assert info["terminal_observation"].shape == venv.observation_space.shape and len(venv.ims[i].track.xy) <= len(before[i])  # a new start


def test_reset_starts_begin_imagined_episodes_where_real_episodes_began(random_experience: Experience) -> None:
    spec = get_world("cartpole").world_spec
    ens = Ensemble(spec, 4, 2, members=1, gradient_steps=10)
    ens.fit(random_experience.windows(4), 0)
    firsts = random_experience.starts(4, first=True)
    assert len(firsts) == len(random_experience.episodes) and all(len(xy) == 1 and len(a) == 0 for xy, a in firsts)
    env = real_env("cartpole")
    venv = DreamVecEnv(spec, ens, random_experience.starts(4), env.action_space, n_envs=4, first_starts=firsts, first_share=1.0)  # type: ignore[arg-type]
    venv.reset()
    resets = {e.xy[0].tobytes() for e in random_experience.episodes}
    assert all(len(im.track.xy) == 1 and im.track.xy[0].tobytes() in resets for im in venv.ims)
    with pytest.raises(ValueError, match="first_share"):
        DreamVecEnv(spec, ens, random_experience.starts(4), env.action_space, first_share=0.5)  # type: ignore[arg-type]


def test_annealing_falls_linearly_over_the_whole_run_not_per_learn_call(random_experience: Experience) -> None:
    spec = get_world("cartpole").world_spec
    ens = Ensemble(spec, 4, 2, members=1, gradient_steps=10)
    ens.fit(random_experience.windows(4), 0)
    venv = DreamVecEnv(spec, ens, random_experience.starts(4), real_env("cartpole").action_space, n_envs=2)  # type: ignore[arg-type]
    model = make_agent("PPO", venv, 0, n_steps=16, batch_size=32, n_epochs=1)
    scheds = anneal_agent(model, 4 * 32)  # four rounds of 32 imagined steps planned
    for rnd in range(2):
        for sched in scheds:
            sched.before, sched.call = model.num_timesteps, 32
        model.learn(32, reset_num_timesteps=False)
        done = model.num_timesteps / 128
        lr, clip = (sched(model._current_progress_remaining) for sched in scheds)
        assert lr == pytest.approx(1e-3 * (1 - done)) and clip == pytest.approx(0.2 * (1 - done)), rnd
    assert model.num_timesteps == 64 and lr == pytest.approx(5e-4)  # half the run: half the rate, not 0 at each call's end
    assert DreamConfig(first_steps=500, round_steps=500).rounds(5000) == 10 and DreamConfig(first_steps=500).rounds(400) == 1


def test_an_agent_saved_with_another_latent_is_a_clear_error(trained: tuple[Path, list[dict]], tmp_path: Path) -> None:
    import shutil

    import gymnasium as gym
    from stable_baselines3.common.vec_env import DummyVecEnv

    out, _ = trained
    # An agent of the cart pole observing the latent as it was before the pole's angle joined it.
    before = gym.wrappers.TransformObservation(real_env("cartpole"), lambda o: o[:6], gym.spaces.Box(-np.inf, np.inf, (6,), np.float32))
    make_agent("PPO", DummyVecEnv([lambda: before]), 0).save(tmp_path / "agent.zip")
    shutil.copy(out / "agent.json", tmp_path / "agent.json")
    with pytest.raises(ValueError, match=r"shape \(6,\).*shape \(8,\).*train it again"):
        RealAgent(tmp_path)


def test_keep_best_keeps_the_agent_whose_own_budgeted_real_episodes_scored_best(tmp_path: Path) -> None:
    torch.set_num_threads(1)
    rows = dream("cartpole", 200, 1, tmp_path, keep="best", **{**TINY, "members": 1}).rows
    assert len(rows) == 3 and np.isnan(rows[-1]["collected_return"])  # the last agent took no real step
    scores = [r["collected_return"] for r in rows[:-1]]
    assert all(s > 0 for s in scores)
    best = max(range(2), key=lambda i: (scores[i], i))
    assert (tmp_path / "agent.zip").read_bytes() == (tmp_path / "rounds" / str(best) / "agent.zip").read_bytes()
    with open(tmp_path / "curve.csv") as f:
        assert [float(r["collected_return"]) for r in csv.DictReader(f)][:2] == pytest.approx(scores)
    with pytest.raises(ValueError, match="keep"):
        dream("cartpole", 100, 0, tmp_path, keep="first")


def test_a_recipe_gives_the_settings_the_flags_leave_out(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    assert recipe_settings("default") == {} and set(RECIPES["lander"]) <= set(DreamConfig.__dataclass_fields__)
    got = recipe_settings("lander", horizon=100, agent_kwargs={"gamma": 0.99})
    assert got["horizon"] == 100 and got["anneal"] is True and got["n_envs"] == 16
    assert got["agent_kwargs"]["gamma"] == 0.99 and got["agent_kwargs"]["n_steps"] == 1024  # merged, the explicit one winning
    assert RECIPES["lander"]["agent_kwargs"]["gamma"] == 0.999  # the recipe itself untouched
    with pytest.raises(ValueError, match="recipe in"):
        recipe_settings("moon")
    calls: list[tuple[str, dict]] = []

    def record(world: str, real_steps: int, seed: int, out: str, algo: str, recipe: str, **settings: object) -> object:
        calls.append((recipe, settings))
        raise SystemExit(0)

    monkeypatch.setattr(dream_module, "dream", record)
    base = ["dream", "--world", "lunar_lander", "--real-steps", "10", "--out", str(tmp_path)]
    for argv in (base + ["--recipe", "lander", "--no-anneal", "--lr", "1e-4"], base):
        with pytest.raises(SystemExit):
            main(argv)
    (recipe, given), (_, plain) = calls
    merged = recipe_settings(recipe, **given)
    assert recipe == "lander" and merged["anneal"] is False and merged["horizon"] == 500 and merged["agent_kwargs"]["learning_rate"] == 1e-4
    assert not {"anneal", "horizon", "imagined_steps", "n_envs"} & set(plain) and plain["agent_kwargs"] == {}  # DreamConfig's defaults


def test_bad_arguments_are_clear_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(ValueError, match="world name"):
        dream("pong", 100, 0, tmp_path)
    with pytest.raises(ValueError, match="real_steps >= 1"):
        dream("cartpole", 0, 0, tmp_path)
    with pytest.raises(ValueError, match="SB3 algorithm in"):
        dream("cartpole", 100, 0, tmp_path, algo="PPOX")
    with pytest.raises(ValueError, match="discrete actions"):
        dream("cartpole", 100, 0, tmp_path, algo="SAC")
    with pytest.raises(ValueError, match="Unknown dream settings"):
        dream("cartpole", 100, 0, tmp_path, imagined=5)
    with pytest.raises(ValueError, match="explore"):
        dream("cartpole", 100, 0, tmp_path, explore=2.0)
    with pytest.raises(ValueError, match="rollout >= 0"):
        dream("cartpole", 100, 0, tmp_path, rollout=-1)
    with pytest.raises(ValueError, match="first_share"):
        dream("cartpole", 100, 0, tmp_path, first_share=1.5)
    with pytest.raises(ValueError, match="cost >= 0"):
        dream("cartpole", 100, 0, tmp_path, cost=-1.0)
    with pytest.raises(ValueError, match="No saved agent"):
        evaluate(tmp_path, 3, 0)
    assert algorithm("DQN").__name__ == "DQN"
    for argv in (
        ["dream", "--world", "cartpole"],
        ["dream", "--evaluate", str(tmp_path / "none")],
        ["dream", "--world", "pong", "--real-steps", "10", "--out", str(tmp_path)],
    ):
        with pytest.raises(SystemExit) as exc:
            main(argv)
        assert exc.value.code == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and "Traceback" not in err, err
