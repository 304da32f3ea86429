"""The pretrained foundation dynamics model: encoding, the shipped weights as a predictor, the
pretrain command, and the universe's seeds kept apart from every benchmark's."""

import json
import warnings
from dataclasses import replace

import gymnasium as gym
import numpy as np
import pytest
import torch

import fwm_gym  # noqa: F401  (registers the ids)
from fwm_gym.foundation.model import DynamicsTransformer, ModelConfig, encode
from fwm_gym.foundation.pretrain import SHIPPED, WeightsError, load_model, training_batch
from fwm_gym.foundation.universe import generate, scene_seed
from fwm_gym.predict import PredictionRequest, make_predictor
from fwm_gym.spec import load_spec


def _request(history, actions, frame=(96, 144), slot=0, observed=None):
    names = tuple(f"o{i}" for i in range(np.asarray(history).shape[1]))
    return PredictionRequest(names, history, actions, frame, slot=slot, observed=len(history) if observed is None else observed)


def test_an_untrained_model_is_constant_velocity():
    model = DynamicsTransformer(ModelConfig(d_model=32, heads=2, layers=1))
    xy = np.array([[[10.0, 20.0]], [[11.0, 19.5]], [[12.5, 19.0]]])
    batch = encode([xy], [[0, 1, 0]], [(64, 64)], [3], model.config)
    mean, _ = model(batch.features, batch.actions, batch.slots, batch.times)
    assert mean[0, -1, 0].tolist() == pytest.approx([1.5, -0.5])


def test_encoding_refuses_what_the_model_cannot_read():
    config = ModelConfig()
    with pytest.raises(ValueError, match="at most 4 objects"):
        encode([np.zeros((3, 5, 2))], [[0, 0, 0]], [(64, 64)], [3], config)
    with pytest.raises(ValueError, match="discrete actions 0..7"):
        encode([np.zeros((2, 1, 2))], [[0, 9]], [(64, 64)], [2], config)
    with pytest.raises(ValueError, match="at most 3 dimensions"):
        encode([np.zeros((1, 1, 2))], [[np.zeros(4)]], [(64, 64)], [1], config)


def test_a_world_with_too_many_objects_is_refused_before_any_step():
    spec = load_spec("robot")
    too_many = spec.from_dict({**spec.to_dict(), "objects": [*spec.to_dict()["objects"], {**spec.to_dict()["objects"][0], "name": "extra"}]})
    with pytest.raises(ValueError, match="at most 4 objects"):
        make_predictor("pretrained", too_many)


def test_batched_rows_of_different_lengths_equal_one_by_one():
    p = make_predictor("pretrained", load_spec("cartpole_pymunk"))
    rng = np.random.default_rng(0)
    reqs = []
    for t in (2, 5, 40):
        hist = np.cumsum(rng.normal(0, 1, (t, 2, 2)), 0) + [[60.0, 50.0], [60.0, 30.0]]
        reqs.append(_request(hist, list(rng.integers(0, 2, t)), observed=min(t, 4)))
    together = [x.xy for x in p.predict(reqs)]
    alone = [p.predict([r])[0].xy for r in reqs]
    for a, b in zip(together, alone):
        np.testing.assert_allclose(a, b, atol=1e-4)


def test_the_shipped_weights_beat_constant_velocity_on_held_out_universe_scenes():
    # Scenes of a universe seed that no training run here uses (the shipped weights: seed 0,
    # validation seed 1): the one-step error of the model's mean against constant velocity's.
    model, meta = load_model()
    assert meta["recipe"]["seed"] not in (7, 8)
    universe = generate(120, steps=24, seed=7)
    batch = training_batch(universe, np.arange(len(universe)), np.random.default_rng(0), model.config, imagined_fraction=0.0)
    with torch.inference_mode():
        mean, _ = model(batch["features"], batch["actions"], batch["slots"], batch["times"])
    y, m = batch["target"], batch["mask"][..., None].expand_as(batch["target"])
    cv = batch["features"][:, :-1, :, 5:7] * 4.0
    ours = ((mean[:, :-1] - y) ** 2)[m].mean()
    theirs = ((cv - y) ** 2)[m].mean()
    assert ours < 0.8 * theirs


def test_sampled_answers_follow_the_slot_seed():
    p = make_predictor("pretrained-sampled", load_spec("lunar_lander"))
    slot = p.open_slot()
    hist = np.array([[[70.0, 20.0]], [[70.2, 20.5]], [[70.5, 21.1]], [[70.9, 21.8]]])
    req = _request(hist, [0, 2, 2, 0], slot=slot)

    def draws(seed):
        p.reset(slot, seed)
        return [p.predict([req])[0].xy for _ in range(3)]

    a, b, c = draws(1), draws(1), draws(2)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c) and not np.allclose(a[0], a[1])


def test_pretrained_surrogate_is_a_gymnasium_env():
    from stable_baselines3.common.env_checker import check_env

    env = gym.make("FWM-CartPole-v0", predictor="pretrained")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env)
    assert [str(w.message) for w in caught] == []
    frame, info = env.reset(seed=0)
    for _ in range(5):
        frame, reward, terminated, truncated, info = env.step(1)
        assert info["prediction"]["fallback"] is None
    assert frame.shape == env.observation_space.shape
    env.close()


def test_pretrained_vector_env_steps_all_envs_in_one_call():
    from fwm_gym.vector import find_world, make_vec_env

    venv = make_vec_env("FWM-CartPole-v0", n_envs=3, seed=0, predictor="pretrained")
    predictor = find_world(venv.venv.envs[0]).predictor
    calls = []
    predict = predictor.predict
    predictor.predict = lambda requests: calls.append(len(requests)) or predict(requests)
    venv.reset()
    obs, _, _, infos = venv.step(np.array([0, 1, 0]))
    assert obs.shape[0] == 3 and calls == [3] and all(i["prediction"]["fallback"] is None for i in infos)
    venv.close()


def test_universe_seeds_never_meet_a_benchmark_seed():
    from fwm_gym.experiments.evaluate import TEST_SEED
    from fwm_gym.experiments.fidelity_starts import FIDELITY_SEED

    benchmark = range(0, 100_000)  # collect 0.., eval 10000.., fidelity 20000.., tuning 777, fresh 30000..
    assert {TEST_SEED, FIDELITY_SEED, 777, 30_000} <= set(benchmark)
    used = [scene_seed(s, i) for s in (0, 1) for i in (0, 1, 39_999, 40_000, 10**6 - 1)]
    assert not [u for u in used if u in benchmark]


def test_pretrain_command_writes_weights_that_predict(tmp_path, capsys):
    from fwm_gym.cli import main

    argv = ["-q", "pretrain", "--out", str(tmp_path), "--scenes", "40", "--steps", "3", "--batch", "4", "--d-model", "32", "--layers", "1"]
    assert main([*argv, "--rollout-steps", "2", "--action-head"]) == 0
    assert "one-step MSE" in capsys.readouterr().out
    record = json.loads((tmp_path / "pretrain.json").read_text())
    assert record["recipe"]["scenes"] == 40 and [(e["phase"], e["step"]) for e in record["log"]] == [("teacher", 3), ("open-loop", 2)]
    assert 0 < record["final"]["val_rollout_ratio"] < 10
    assert load_model(tmp_path / "dynamics.pt")[0].config.action_head
    p = make_predictor(f"pretrained:{tmp_path / 'dynamics.pt'}", load_spec("cartpole_pymunk"))
    hist = np.array([[[70.0, 80.0], [70.0, 60.0]]] * 4)
    assert np.isfinite(p.predict([_request(hist, [0, 1, 0, 1])])[0].xy).all()


def test_the_open_loop_phase_starts_from_given_weights_of_the_same_shape(tmp_path):
    from fwm_gym.foundation.config import ModelConfig, PretrainConfig
    from fwm_gym.foundation.pretrain import pretrain

    small = PretrainConfig(scenes=40, val_scenes=20, steps=2, batch=4, rollout_steps=0, model=ModelConfig(d_model=32, heads=2, layers=1))
    first = pretrain(tmp_path / "a", small, progress=False)
    second = pretrain(tmp_path / "b", replace(small, rollout_steps=2), progress=False, init=first)
    record = json.loads((tmp_path / "b" / "pretrain.json").read_text())
    assert record["init"] == str(first) and [e["phase"] for e in record["log"]] == ["open-loop"]
    assert not torch.equal(load_model(first)[0].head.weight, load_model(second)[0].head.weight)
    with pytest.raises(ValueError, match="not the recipe"):
        pretrain(tmp_path / "c", replace(small, model=ModelConfig(d_model=64)), progress=False, init=first)


def test_rollout_losses_feed_the_model_its_own_predictions():
    """An untrained model (constant velocity) matches the reference; a model adding a constant
    c to every displacement drifts by c (h + 1)(h + 2) / 2 after h + 1 steps, which only
    happens when each step reads the motion of the step before it predicted."""
    from fwm_gym.foundation.config import ModelConfig
    from fwm_gym.foundation.model import DynamicsTransformer
    from fwm_gym.foundation.rollout_loss import rollout_batch, rollout_losses
    from fwm_gym.foundation.universe import generate

    universe = generate(8, steps=20, seed=3)
    model = DynamicsTransformer(ModelConfig(d_model=32, heads=2, layers=1))
    batch = rollout_batch(universe, np.arange(8), np.random.default_rng(0), model.config, 4, 6)
    with torch.no_grad():
        base = rollout_losses(model, batch)
        model.head.bias[0] = 0.25
        pushed = rollout_losses(model, batch)
    assert float(base["model"]) == pytest.approx(float(base["constant_velocity"]), rel=1e-4)
    drift = (pushed["positions"] - base["positions"])[..., 0].transpose(1, 2)[batch["valid"]]  # (objects, horizon)
    np.testing.assert_allclose(drift.numpy(), np.broadcast_to(0.25 * np.cumsum(np.arange(1, 7)), drift.shape), atol=1e-3)
    with pytest.raises(ValueError, match="exceeds the context"):
        rollout_batch(universe, np.arange(8), np.random.default_rng(0), model.config, 10, 15)


def test_missing_weights_are_one_clear_error(tmp_path):
    with pytest.raises(WeightsError, match="fwm-gym pretrain"):
        make_predictor(f"pretrained:{tmp_path / 'none.pt'}", load_spec("cartpole_pymunk"))
    assert SHIPPED.is_file()


def _random_action_head_weights(path):
    """A small model with the action head and a random (non-zero) head, saved as a pretrain file."""
    torch.manual_seed(0)
    model = DynamicsTransformer(ModelConfig(d_model=32, heads=2, layers=2, action_head=True))
    torch.nn.init.normal_(model.head.weight, std=0.05)
    torch.save({"format": 1, "config": model.config.to_dict(), "state_dict": model.state_dict(), "meta": {}}, path)
    return path


def test_the_action_head_moves_the_mean_by_the_action_taken(tmp_path):
    weights = _random_action_head_weights(tmp_path / "ah.pt")
    p = make_predictor(f"pretrained:{weights}", load_spec("cartpole_pymunk"))
    hist = np.array([[[70.0 + t, 80.0], [70.0, 60.0]] for t in range(4)])
    left, right = (p.predict([_request(hist, [0, 1, 0, a])])[0].xy for a in (0, 1))
    assert np.abs(left - right).max() > 1e-3  # only the last action differs
    old = load_model(None)[0]
    assert not old.config.action_head and old.head.out_features == 4  # weights from before the head still load


@pytest.mark.parametrize("weights", ["shipped", "action_head"])
def test_cached_steps_give_the_answers_of_whole_windows(weights, tmp_path):
    # Rollouts that grow one row a step, past two moves of the window (rows 33 and 49): the
    # cached path (one new row per step) against whole windows every step.
    spec = load_spec("cartpole_pymunk")
    name = "pretrained" if weights == "shipped" else f"pretrained:{_random_action_head_weights(tmp_path / 'ah.pt')}"
    cached, whole = (make_predictor(name, spec, cache=c) for c in (True, False))
    rng = np.random.default_rng(3)
    starts = [np.cumsum(rng.normal(0, 1, (t, 2, 2)), 0) + [[60.0, 50.0], [60.0, 30.0]] for t in (1, 4, 20)]
    for p in (cached, whole):
        for slot in range(3):
            p.open_slot()
            p.reset(slot, 0)
    hist = [h.copy() for h in starts]
    acts = [list(rng.integers(0, 2, len(h))) for h in hist]
    grown = 0
    for _ in range(40):
        reqs = [_request(h, a, slot=s, observed=4) for s, (h, a) in enumerate(zip(hist, acts))]
        got, want = cached.predict(reqs), whole.predict(reqs)
        grown += sum(g.stats["cached"] for g in got)
        assert not any(w.stats["cached"] for w in want)
        for g, w in zip(got, want):
            np.testing.assert_allclose(g.xy, w.xy, atol=1e-3)
        hist = [np.concatenate([h, g.xy[None]]) for h, g in zip(hist, got)]
        acts = [[*a, int(rng.integers(2))] for a in acts]
    assert grown >= 3 * 40 - 3 - 2 * 3  # all but the first step and the windows' moves


def test_finetune_adapts_the_pretrained_model_on_collected_sequences(tmp_path, capsys):
    from fwm_gym.cli import main
    from fwm_gym.experiments.data import collect

    data = tmp_path / "data"
    collect("cartpole", 6, m=4, k=6, out=data, seed=0, progress=False)
    out = tmp_path / "adapted.pt"
    argv = ["-q", "finetune", "--predictor", "pretrained", "--data", str(data), "--out", str(out), "--steps", "4", "--val-frac", "0.3"]
    assert main(argv) == 0
    assert "validation NLL" in capsys.readouterr().out
    model, record = load_model(out)
    assert record["world"] == "cartpole" and record["sequences"] == {"train": 4, "val": 2}
    assert record["best_val_nll"] <= record["base_val_nll"]
    p = make_predictor(f"pretrained:{out}", load_spec("cartpole_pymunk"))
    hist = np.array([[[70.0, 80.0], [70.0, 60.0]]] * 4)
    assert np.isfinite(p.predict([_request(hist, [0, 1, 0, 1])])[0].xy).all()
