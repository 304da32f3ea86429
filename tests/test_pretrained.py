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
from fwm_gym.foundation.model import MOTION_SCALE, DynamicsTransformer, ModelConfig, encode
from fwm_gym.foundation.pretrain import SHIPPED, WeightsError, load_model, training_batch
from fwm_gym.foundation.universe import generate, scene_seed
from fwm_gym.predict import PredictionRequest, make_predictor
from fwm_gym.world.spec import load_spec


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
    from fwm_gym.gym.vector import find_world, make_vec_env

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
    second = pretrain(tmp_path / "b", replace(small, steps=0, rollout_steps=2), progress=False, init=first)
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


def _random_action_head_weights(path, action_fit=False):
    """A small model with the action head and a random (non-zero) head (and action fit), saved
    as a pretrain file."""
    torch.manual_seed(0)
    model = DynamicsTransformer(ModelConfig(d_model=32, heads=2, layers=2, action_head=True, action_fit=action_fit))
    torch.nn.init.normal_(model.head.weight, std=0.05)
    if action_fit:
        for layer in (model.fit_in, model.fit_gate):
            torch.nn.init.normal_(layer.weight, std=0.1)
            torch.nn.init.normal_(layer.bias, std=0.1)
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
    fitted = _random_action_head_weights(tmp_path / "fit.pt", action_fit=True)
    p = make_predictor(f"pretrained:{fitted}", load_spec("cartpole_pymunk"))
    hist = np.array([[[70.0 + t * t / 2, 80.0], [70.0, 60.0]] for t in range(6)])
    earlier = [p.predict([_request(hist, [a, 1, 0, 1, 0, 1])])[0].xy for a in (0, 1)]
    assert np.abs(earlier[0] - earlier[1]).max() > 1e-3  # an earlier action counts too, through the fit


@pytest.mark.parametrize("weights", ["shipped", "action_head", "action_fit"])
def test_cached_steps_give_the_answers_of_whole_windows(weights, tmp_path):
    # Rollouts that grow one row a step, past two moves of the window (rows 33 and 49): the
    # cached path (one new row per step) against whole windows every step.
    spec = load_spec("cartpole_pymunk")
    made = None if weights == "shipped" else _random_action_head_weights(tmp_path / "ah.pt", action_fit=weights == "action_fit")
    name = "pretrained" if made is None else f"pretrained:{made}"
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


def test_slots_stepped_out_of_order_or_in_part_read_their_own_cached_rows():
    # Consecutive slots in order read the pool as a view; any other set of slots is a copy
    # whose new rows are written back. Both must give each slot its own answers.
    spec = load_spec("cartpole_pymunk")
    cached, whole = (make_predictor("pretrained", spec, cache=c) for c in (True, False))
    rng = np.random.default_rng(5)
    hist = [np.cumsum(rng.normal(0, 1, (3 + s, 2, 2)), 0) + [[60.0, 50.0], [60.0, 30.0]] for s in range(5)]
    acts = [list(rng.integers(0, 2, len(h))) for h in hist]
    for p in (cached, whole):
        for slot in range(5):
            p.open_slot()
            p.reset(slot, 0)
    orders = [[0, 1, 2, 3, 4], [4, 2, 0, 3, 1], [1, 3], [0, 1, 2, 3, 4], [3, 0, 4, 1, 2]]
    for order in orders:
        reqs = [_request(hist[s], acts[s], slot=s, observed=3) for s in order]
        got, want = cached.predict(reqs), whole.predict(reqs)
        for g, w in zip(got, want):
            np.testing.assert_allclose(g.xy, w.xy, atol=1e-3)
        for s, g in zip(order, got):
            hist[s] = np.concatenate([hist[s], g.xy[None]])
            acts[s] = [*acts[s], int(rng.integers(2))]
    assert sum(g.stats["cached"] for g in got) == 5  # the last call extended every slot's rows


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


def test_the_branch_loss_is_zero_for_exact_effects_and_near_one_when_blind():
    from fwm_gym.foundation.batches import branch_batch, branch_losses
    from fwm_gym.foundation.config import ModelConfig
    from fwm_gym.foundation.model import DynamicsTransformer
    from fwm_gym.foundation.universe import generate

    universe = generate(30, steps=16, seed=4, branches=2)
    config = ModelConfig(d_model=32, heads=2, layers=1, action_head=True)
    batch = branch_batch(universe, np.arange(30), np.random.default_rng(0), config, 0.7, 6)
    assert batch is not None
    rows = len(batch["group"])
    assert batch["features"].shape[:2] == (rows, 6) and batch["actions"].shape == (rows, 6, config.action_features)
    # one history per scene with a branch late enough, repeated once per alternative, which differ only in the last action
    g = batch["group"].numpy()
    for r in np.flatnonzero(g[1:] == g[:-1]) + 1:
        assert torch.equal(batch["features"][r], batch["features"][r - 1]) and torch.equal(batch["actions"][r, :-1], batch["actions"][r - 1, :-1])
    blind = DynamicsTransformer(config)  # the zero head: every alternative gets the last motion
    with torch.no_grad():
        nll, effect, reference = branch_losses(blind, batch)
    assert torch.isfinite(nll) and 0.2 < float(effect) < 1.0 and float(effect) == pytest.approx(float(reference))

    class Exact(torch.nn.Module):  # the exact effects, to check the loss's zero
        def forward(self, features, actions, slots, times):
            mean = torch.zeros(*features.shape[:3], 2)
            mean[:, -1] = batch["target"]
            return mean, torch.ones_like(mean)

    assert float(branch_losses(Exact(), batch)[1]) < 1e-6 < float(reference)  # type: ignore[arg-type]


def test_pretraining_on_branches_records_their_validation(tmp_path, capsys):
    from fwm_gym.cli import main

    argv = ["-q", "pretrain", "--out", str(tmp_path), "--scenes", "40", "--steps", "3", "--batch", "4", "--d-model", "32", "--layers", "1"]
    assert main([*argv, "--action-head", "--branches", "2"]) == 0
    record = json.loads((tmp_path / "pretrain.json").read_text())
    assert record["recipe"]["branches"] == 2 and 0 < record["final"]["val_branch_ratio"] < 10
    assert any(p.name.endswith("-b2.npz") for p in tmp_path.iterdir())
    with pytest.raises(SystemExit) as nothing:
        main([*argv[:-6], "--steps", "0"])
    assert nothing.value.code == 2 and "trains nothing" in capsys.readouterr().err


def test_a_model_given_the_action_fit_starts_from_one_without_it(tmp_path):
    from fwm_gym.foundation.config import ModelConfig, PretrainConfig
    from fwm_gym.foundation.pretrain import _initial

    without = _random_action_head_weights(tmp_path / "a.pt")
    shape = load_model(without)[0].config
    grown = _initial(without, PretrainConfig(model=replace(shape, action_fit=True)))
    assert grown.config.action_fit and not grown.fit_in.weight.any() and not grown.fit_gate.weight.any()
    enc = encode([np.cumsum(np.ones((6, 2, 2)), 0) + 40], [[0, 1, 1, 0, 1, 0]], [(96, 96)], [4], shape)
    with torch.no_grad():
        a = load_model(without)[0](enc.features, enc.actions, enc.slots, enc.times)[0]
        b = grown.eval()(enc.features, enc.actions, enc.slots, enc.times)[0]
    torch.testing.assert_close(a, b)  # the zero input changes nothing until it is trained
    with pytest.raises(ValueError, match="not the recipe"):
        _initial(without, PretrainConfig(model=ModelConfig(d_model=32, heads=2, layers=2, action_head=False, action_fit=True)))


def test_a_model_given_the_action_head_starts_from_one_without_it(tmp_path):
    from fwm_gym.foundation.config import PretrainConfig
    from fwm_gym.foundation.pretrain import _initial

    torch.manual_seed(1)
    plain = DynamicsTransformer(ModelConfig(d_model=32, heads=2, layers=2))
    torch.nn.init.normal_(plain.head.weight, std=0.05)
    torch.nn.init.normal_(plain.head.bias, std=0.05)
    path = tmp_path / "plain.pt"
    torch.save({"format": 1, "config": plain.config.to_dict(), "state_dict": plain.state_dict(), "meta": {}}, path)
    grown = _initial(path, PretrainConfig(model=replace(plain.config, action_head=True)))
    assert grown.config.action_head and grown.head.out_features > 4 and not grown.head.weight[4:].any() and not grown.head.bias[4:].any()
    enc = encode([np.cumsum(np.ones((6, 2, 2)), 0) + 40], [[0, 1, 1, 0, 1, 0]], [(96, 96)], [4], plain.config)
    with torch.no_grad():
        a = plain.eval()(enc.features, enc.actions, enc.slots, enc.times)
        b = grown.eval()(enc.features, enc.actions, enc.slots, enc.times)
    torch.testing.assert_close(a, b)  # gains of zero move nothing until they are trained


def test_the_action_fit_reads_an_action_effect_from_the_window():
    from fwm_gym.foundation.action_fit import action_fit

    # a pushed body: each step's motion changes by +1 px under action 1 and -1 px under action 0
    rng = np.random.default_rng(0)
    acts = list(rng.integers(0, 2, 12))
    x, v, xs = 50.0, 0.0, []
    for a in acts:
        xs.append(x)
        v += 1.0 if a else -1.0
        x += v
    hist = np.stack([np.array(xs), np.full(12, 40.0)], -1)[:, None]  # (T, 1, 2)
    config = ModelConfig()
    for last in (0, 1):
        enc = encode([hist], [[*acts[:-1], last]], [(200, 400)], [12], config)
        fit = action_fit(enc.features, enc.actions, enc.times)[0, -1, 0].numpy()
        assert fit[0] * MOTION_SCALE == pytest.approx(1.0 if last else -1.0, abs=0.15) and abs(fit[1]) < 1e-3
        assert fit[2] == pytest.approx(np.log1p(10))  # pairs 1..10 end by the last row
    # causal: a row's fit does not change with what comes after it
    enc = encode([hist], [acts], [(200, 400)], [12], config)
    cut = encode([hist[:6]], [acts[:6]], [(200, 400)], [6], config)
    full, part = (action_fit(e.features, e.actions, e.times)[0] for e in (enc, cut))
    torch.testing.assert_close(full[:6], part)


def test_episodes_of_any_length_are_cut_into_windows_with_every_object_seen():
    from fwm_gym.foundation.adapt import RealSequences

    rng = np.random.default_rng(0)
    long = (rng.uniform(10, 80, (25, 2, 2)), list(rng.integers(0, 2, 24)))
    short = (rng.uniform(10, 80, (7, 2, 2)), [0] * 6)
    lost = long[0].copy()
    lost[3, 1] = np.nan  # an object not seen in frame 3
    seqs = RealSequences.from_episodes([long, short, (lost, long[1])], length=10, frame_size=(96, 144), max_objects=4)
    # starts 0, 5, 10, 15 and 15 again as the end window (not twice); with frame 3 lost, 5, 10, 15
    assert len(seqs) == 4 + 3 and seqs.xy.shape == (7, 10, 4, 2)
    np.testing.assert_allclose(seqs.xy[3, :, :2], long[0][15:25])
    assert list(seqs.discrete[3, :-1]) == list(long[1][15:24]) and seqs.discrete[3, -1] == 0
    assert np.isnan(seqs.xy[:, :, 2:]).all() and (seqs.n_objects == 2).all()
    with pytest.raises(ValueError, match="has 3 actions"):
        RealSequences.from_episodes([(long[0][:5], [0, 1, 0])], 4, (96, 144), 4)
    with pytest.raises(ValueError, match="discrete actions"):
        RealSequences.from_episodes([(long[0][:5], [np.array([0.5, 1.0])] * 4)], 4, (96, 144), 4)
    with pytest.raises(ValueError, match="No window of 10 frames"):
        RealSequences.from_episodes([short], 10, (96, 144), 4)
    with pytest.raises(ValueError, match="at most 4 objects"):
        RealSequences.from_episodes([(rng.uniform(0, 9, (12, 5, 2)), [0] * 11)], 10, (96, 144), 4)
