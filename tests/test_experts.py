"""The pretrained experts (``pretrained-experts``): one model per scene template, the expert of
an episode chosen from its history's likelihood; the shipped experts and ``fwm-gym pretrain
--experts``."""

import gymnasium as gym
import numpy as np
import pytest
import torch
from benchmarks_import import load_benchmark

import fwm_gym  # noqa: F401  (registers the ids)
from fwm_gym.cli import main
from fwm_gym.foundation.checkpoint import load_model
from fwm_gym.foundation.scenes import TEMPLATES
from fwm_gym.foundation.template_prior import load_prior
from fwm_gym.foundation.universe import generate, scene_requests
from fwm_gym.predict import PredictionRequest, make_predictor
from fwm_gym.predict.experts import PRIOR, ExpertsPredictor, shipped_experts
from fwm_gym.predict.pretrained import PretrainedPredictor
from fwm_gym.world.spec import load_spec


def _cart_request(t: int = 4, slot: int = 0, push: float = 1.0) -> PredictionRequest:
    rng = np.random.default_rng(t)
    x = 70.0 + np.cumsum(push * rng.choice([-0.3, 0.3], t))
    hist = np.stack([np.stack([x, np.full(t, 80.0)], -1), np.stack([x + 0.2 * np.arange(t), np.full(t, 60.0)], -1)], 1)
    return PredictionRequest(("cart", "pole"), hist, [int(a) for a in rng.integers(0, 2, t)], (96, 144), slot=slot, observed=min(t, 4))


def test_one_expert_per_template_is_shipped_with_a_prior_and_none_saw_a_benchmark_seed():
    files = sorted(f for f in shipped_experts().glob("*.pt") if f.name != PRIOR)
    assert sorted(f.stem for f in files) == sorted(TEMPLATES)
    for f in files:
        _, meta = load_model(f)
        assert meta["recipe"]["templates"] == [f.stem]
        assert meta["recipe"]["seed"] not in (7, 8, 10, 11)  # the held-out universes of the tests and bench_experts
        # one fine-tuned from the universal model (the point robot's) starts from the shipped weights (seed 0)
        assert meta["init"] in (None, "fwm_gym/foundation/weights/dynamics.pt")
    prior = load_prior(shipped_experts() / PRIOR)
    assert sorted(prior.templates) == sorted(TEMPLATES)
    assert torch.load(shipped_experts() / PRIOR, weights_only=True)["meta"]["seed"] not in (7, 8, 10, 11)


@pytest.mark.parametrize("likelihood", [0.0, None])
def test_the_history_tells_the_templates_apart_on_held_out_scenes(tmp_path, likelihood):
    # Scenes of universe seed 8 (neither an expert nor the prior trained on it; chance is 1 in
    # 6), four noisy rows each: the chosen expert should be the scene's own template's, more
    # often with the prior (0.69 of 300 scenes of the default mix, stop 46) than by the likelihood alone (0.34).
    if likelihood is None:  # the experts without their prior: the likelihood chooses
        for f in shipped_experts().glob("*.pt"):
            if f.name != PRIOR:
                (tmp_path / f.name).symlink_to(f)
    p = ExpertsPredictor(weights=tmp_path if likelihood is None else None, threads=1)
    u = generate(120, steps=5, seed=8)
    reqs = scene_requests(u, 4)
    picks, score = p.choose(reqs)
    assert score.shape == (len(reqs), len(TEMPLATES))
    right = sum(TEMPLATES[int(t)] == p.names[int(e)] for t, e in zip(u.template, picks))
    assert right >= (0.25 if likelihood is None else 0.5) * len(reqs)


def test_the_prior_reads_windows_from_later_in_a_scene_where_every_object_is_seen():
    from fwm_gym.foundation.prior_training import _later_start, universe_features

    seen = np.zeros((12, 2), bool)
    seen[5:9] = True  # only rows 5-8 see both objects
    rng = np.random.default_rng(0)
    assert {_later_start(seen, 4, 10, rng) for _ in range(20)} == {5}
    assert _later_start(seen, 4, 3, rng) == 0  # no such window starts in [0, 3]: the first rows
    u = generate(40, steps=25, seed=8)
    first, later = universe_features(u, 4), universe_features(u, 4, later=20, seed=1)
    np.testing.assert_array_equal(universe_features(u, 4, later=0, seed=1), first)
    assert (np.abs(first - later).sum(axis=1) > 0).mean() > 0.5  # most scenes are read from a later row


def test_the_answer_is_the_chosen_experts_own():
    spec = load_spec("cartpole_pymunk")
    p = make_predictor("pretrained-experts", spec)
    req = _cart_request(6)
    got = p.predict([req])[0]
    alone = PretrainedPredictor(spec, weights=shipped_experts() / f"{got.stats['expert']}.pt")
    np.testing.assert_allclose(got.xy, alone.predict([req])[0].xy, atol=1e-6)
    assert set(got.stats["choice"]) == set(p.names)
    assert got.stats["expert"] == max(got.stats["choice"], key=got.stats["choice"].get)


def test_the_choice_is_kept_while_the_history_grows_and_made_again_on_reset():
    p = ExpertsPredictor(load_spec("cartpole_pymunk"))
    slot = p.open_slot()
    p.reset(slot, 0)
    first = p.predict([_cart_request(5, slot)])[0]
    later = p.predict([_cart_request(6, slot)])[0]  # not the same rows, but one more: a growing history
    assert "choice" in first.stats and "choice" not in later.stats
    assert later.stats["expert"] == first.stats["expert"]
    p.reset(slot, 0)
    assert "choice" in p.predict([_cart_request(7, slot)])[0].stats


def test_batched_rows_equal_one_by_one():
    spec = load_spec("cartpole_pymunk")
    reqs = [_cart_request(t, slot=s, push=push) for s, (t, push) in enumerate([(4, 0.0), (9, 1.0), (30, 3.0)])]
    together = ExpertsPredictor(spec).predict(reqs)
    for r, a in zip(reqs, together):
        b = ExpertsPredictor(spec).predict([r])[0]
        assert a.stats["expert"] == b.stats["expert"]
        np.testing.assert_allclose(a.xy, b.xy, atol=1e-4)


def test_what_the_experts_cannot_read_is_refused(tmp_path):
    spec = load_spec("robot")
    too_many = spec.from_dict({**spec.to_dict(), "objects": [*spec.to_dict()["objects"], {**spec.to_dict()["objects"][0], "name": "extra"}]})
    with pytest.raises(ValueError, match="at most 4 objects"):
        make_predictor("pretrained-experts", too_many)
    with pytest.raises(ValueError, match="No expert weights"):
        make_predictor(f"pretrained-experts:{tmp_path}", spec)
    with pytest.raises(ValueError, match="weights once"):
        make_predictor(f"pretrained-experts:{tmp_path}", spec, weights=str(tmp_path))


def test_the_experts_surrogate_is_a_gymnasium_env():
    env = gym.make("FWM-CartPole-v0", predictor="pretrained-experts")
    frame, info = env.reset(seed=0)
    for _ in range(3):
        frame, reward, terminated, truncated, info = env.step(1)
        assert info["prediction"]["fallback"] is None
    assert frame.shape == env.observation_space.shape
    env.close()


def test_pretrain_experts_trains_one_model_per_template(tmp_path):
    argv = ["-q", "pretrain", "--out", str(tmp_path), "--scenes", "20", "--steps", "2", "--batch", "4", "--d-model", "32", "--layers", "1"]
    assert main([*argv, "--experts", "--templates", "cartpole,thruster", "--prior-scenes", "100"]) == 0
    assert sorted(f.name for f in (tmp_path / "experts").iterdir()) == ["cartpole.pt", "prior.pt", "thruster.pt"]
    p = make_predictor(f"pretrained-experts:{tmp_path / 'experts'}", load_spec("cartpole_pymunk"))
    assert p.names == ["cartpole", "thruster"] and p.prior is not None and sorted(p.prior.templates) == p.names
    assert load_model(tmp_path / "experts" / "thruster.pt")[1]["recipe"]["templates"] == ["thruster"]


def test_one_shipped_expert_by_its_templates_name():
    spec = load_spec("cartpole_pymunk")
    named = make_predictor("pretrained:cartpole", spec)
    by_path = make_predictor(f"pretrained:{shipped_experts() / 'cartpole.pt'}", spec)
    req = _cart_request(6)
    np.testing.assert_array_equal(named.predict([req])[0].xy, by_path.predict([req])[0].xy)
    with pytest.raises(ValueError, match="No pretrained dynamics weights"):
        make_predictor("pretrained:no_such_template", spec)


def test_an_unlikely_choice_falls_back_to_the_universal_model():
    spec = load_spec("cartpole_pymunk")
    reqs = [_cart_request(t, slot=s, push=push) for s, (t, push) in enumerate([(4, 0.0), (9, 1.0), (30, 3.0)])]
    plain = ExpertsPredictor(spec)
    _, score = plain.choose(reqs)
    p = np.exp(score - score.max(1, keepdims=True))
    top = p.max(1) / p.sum(1)
    cut = float(np.sort(top)[1])  # between the rows' probabilities: some fall back, some do not
    strict = ExpertsPredictor(spec, confidence=cut)
    universal = PretrainedPredictor(spec)
    for r, got, base in zip(reqs, strict.predict(reqs), plain.predict(reqs)):
        kept = r.slot in np.flatnonzero(top >= cut)
        assert got.stats["expert"] == (base.stats["expert"] if kept else "universal")
        np.testing.assert_allclose(got.xy, (base if kept else universal.predict([r])[0]).xy, atol=1e-4)
    for bad in (-0.1, 1.0):
        with pytest.raises(ValueError, match="confidence"):
            ExpertsPredictor(spec, confidence=bad)


def test_the_benchmarks_take_a_folder_of_experts(tmp_path):
    from fwm_gym.experiments.fidelity import check_predictor
    from fwm_gym.experiments.predictors import resolve_predictor

    assert check_predictor("pretrained-experts:some/folder") is None
    assert check_predictor("no-such-kind:some/folder") is not None
    for name in ("cartpole.pt", "thruster.pt"):
        (tmp_path / name).symlink_to(shipped_experts() / name)
    assert resolve_predictor(f"pretrained-experts:{tmp_path}", "cartpole", 4).names == ["cartpole", "thruster"]  # the folder's, not the shipped set


def test_a_body_with_a_heading_point_is_read_as_the_heading_thruster():
    # the pymunk lander's spec has a heading point; stop 45's prior, without that template,
    # read it as a pendulum chain in every start
    import dataclasses

    from fwm_gym.experiments.fidelity_starts import record_starts
    from fwm_gym.experiments.open_loop import open_loop

    class Recording(ExpertsPredictor):
        chosen: list[str] = []

        def predict(self, requests):
            out = super().predict(requests)
            self.chosen.extend(q.stats["expert"] for q in out if "choice" in q.stats)
            return out

    starts = record_starts("lunar_lander", "controller", 6, 4, 2, 123)
    p = Recording(threads=1)
    open_loop(dataclasses.replace(starts, k=1), p)  # the reset rows as the benchmarks segment them
    assert len(p.chosen) == 6 and p.chosen.count("thruster_heading") >= 5, p.chosen


def test_the_experts_say_which_one_each_slot_chose():
    p = ExpertsPredictor(load_spec("cartpole_pymunk"))
    a, b = p.open_slot(), p.open_slot()
    got = p.predict([_cart_request(5, a), _cart_request(6, b)])
    assert p.chosen == {a: got[0].stats["expert"], b: got[1].stats["expert"]}
    p.reset(a, 0)
    assert list(p.chosen) == [b]


def _real_cart_pole_episodes(seeds=(0, 1), steps=80, predictor="constant-velocity"):
    """Episodes of the pymunk cart pole's noisy controller, as a shield records them."""
    from fwm_gym.experiments.data import make_controller
    from fwm_gym.gym.shield import SafetyShield
    from fwm_gym.world.worlds import get_world

    world = get_world("cartpole")
    episodes = []
    for seed in seeds:
        env = SafetyShield(gym.make(world.real_id, **world.real_kwargs), world=world, predictor=predictor, k=1)
        controller = make_controller(world, seed=seed, noise=0.5)
        obs, info = env.reset(seed=seed)
        for _ in range(steps):
            obs, _, _, _, info = env.step(controller(obs))
            if not world.label(info):
                break
        episodes.append(env.episode.recorded())
    return world, episodes


def test_whole_real_episodes_tell_the_cart_pole_expert_apart():
    """Four rows do not tell the templates apart (the prior reads the layout instead); the
    one-step evidence of whole real episodes does: the pymunk cart pole, two episodes of its
    noisy controller, is likeliest under the cart-pole expert."""
    from fwm_gym.foundation.adapt import RealSequences, likeliest_expert

    world, episodes = _real_cart_pole_episodes()
    seqs = RealSequences.from_episodes(episodes, 38, world.world_spec.frame_size, 4)
    best, nll = likeliest_expert(seqs)
    assert best == shipped_experts() / "cartpole.pt" and set(nll) == set(ExpertsPredictor().names), nll
    assert nll["cartpole"] < min(v for n, v in nll.items() if n != "cartpole") - 0.1  # by a margin (0.35 when written)


def test_a_few_wild_real_steps_do_not_decide_the_evidence():
    """A lost and refound object makes a step of many standard deviations; unclipped, such
    steps chose the point robot for both landers (stop 47). Each error counts as at most
    EVIDENCE_Z_CAP standard deviations, so one wild frame an episode leaves the cart pole the
    cart pole's (unclipped it is the point robot's, by far)."""
    from fwm_gym.foundation.adapt import RealSequences, likeliest_expert

    world, episodes = _real_cart_pole_episodes()
    wild = []
    for xy, taken in episodes:
        xy = xy.copy()
        xy[20, 1] += 40.0  # the pole found 40 px away on one frame
        wild.append((xy, taken))
    best, _ = likeliest_expert(RealSequences.from_episodes(wild, 38, world.world_spec.frame_size, 4))
    assert best.stem == "cartpole"


def test_finetune_adapts_the_likeliest_expert(tmp_path, capsys):
    from fwm_gym.experiments.data import collect

    data = tmp_path / "data"
    collect("cartpole", 6, m=4, k=34, out=data, seed=0, progress=False)
    out = tmp_path / "adapted.pt"
    assert main(["-q", "finetune", "--predictor", "pretrained-experts", "--data", str(data), "--out", str(out), "--steps", "2"]) == 0
    said = capsys.readouterr().out
    assert "the likeliest expert on 6 sequences: cartpole" in said, said
    _, record = load_model(out)
    assert record["adapted_from"].endswith("cartpole.pt")


def test_a_real_episode_pins_the_expert_it_is_likeliest_under():
    world, episodes = _real_cart_pole_episodes(seeds=(0,), steps=40)
    xy, taken = episodes[0]
    p = ExpertsPredictor(world.world_spec)
    req = _cart_request(5)
    alone = p.names[int(p.choose([req])[0][0])]  # what the request's own rows choose
    real = PredictionRequest(("cart", "pole"), xy[-32:], [*taken[-31:], 0], world.world_spec.frame_size, observed=32)
    assert p.observe(real) == "cartpole" and set(p.evidence) == set(p.names)
    assert p.evidence["cartpole"] == max(p.evidence.values())
    got = p.predict([req])[0]
    assert got.stats["expert"] == "cartpole" and "choice" not in got.stats  # pinned: nothing chosen
    expert = PretrainedPredictor(world.world_spec, weights=shipped_experts() / "cartpole.pt")
    np.testing.assert_allclose(got.xy, expert.predict([req])[0].xy, atol=1e-6)
    p.unpin()
    p.reset(0, 0)
    assert p.pinned is None and p.predict([req])[0].stats["expert"] == alone
    with pytest.raises(ValueError, match="evidence >= 0"):
        ExpertsPredictor(world.world_spec, evidence=-1.0)


def test_the_shield_shows_the_experts_its_real_episode():
    from fwm_gym.gym.shield import SafetyShield
    from fwm_gym.world.worlds import get_world

    world = get_world("cartpole")
    for observe in (True, False):
        env = SafetyShield(gym.make(world.real_id, **world.real_kwargs), world=world, predictor="pretrained-experts", k=2, observe=observe)
        env.reset(seed=0)
        assert env.predictor.pinned is None
        for action in (0, 1, 0):
            env.step(action)
        assert (env.predictor.pinned is not None) == observe
        assert (env.predictor.evidence != {}) == observe
        env.reset(seed=1)
        assert env.predictor.pinned is None


def test_a_longer_real_history_lets_the_cart_pole_expert_read_the_push():
    """In context, not in the weights: after 4 real frames the cart-pole expert tips its
    imagined pole under a held push a sixth as far as the real pole tips; after 16 (the same
    starts, more random pushes seen) it tips it more than twice as far. The lean of
    ``bench_action_probe``: the pole's x less the cart's, 10 steps of each held action."""
    probe = load_benchmark("bench_action_probe")
    expert = make_predictor("pretrained:cartpole", spec=load_spec("cartpole_pymunk"))
    rng = np.random.default_rng(3)
    gaps = {}
    for history in (4, 16):
        imagined, real = [], []
        for r in range(6):
            acts = [int(a) for a in rng.integers(0, 2, history - 1)]
            runs = {a: probe._real("cartpole", 60_000 + r, acts + [a] * 10) for a in (0, 1)}
            lean = {a: probe._lean(runs[a][-1]) - probe._lean(runs[a][history - 1]) for a in (0, 1)}
            im = {a: probe._imagine(expert, "cartpole", runs[a][:history], acts, a, 10) for a in (0, 1)}
            im_lean = {a: probe._lean(im[a][-1]) - probe._lean(runs[a][history - 1]) for a in (0, 1)}
            real.append(lean[1] - lean[0])
            imagined.append((im_lean[1] - im_lean[0]) * np.sign(lean[1] - lean[0]))
        gaps[history] = float(np.mean(imagined) / np.mean(np.abs(real)))
    assert gaps[16] > 1.5 * gaps[4] and gaps[16] > 0.25, gaps  # 0.16 and 0.36 when written
