"""The experience bank: segmented once and cached, nearest transitions, seeds apart from the benchmarks'."""

from __future__ import annotations

import numpy as np
import pytest

from fwm_gym.data.experience import RESERVED_SEEDS, ExperienceBank, reserved_overlap
from fwm_gym.experiments.data import collect, load_dataset
from fwm_gym.world.spec import load_spec
from fwm_gym.world.worlds import get_world

SPEC = load_spec("cartpole")


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """A small real cart-pole dataset (pymunk world, controller, default seeds 0..3)."""
    return collect("cartpole", 4, 3, 5, tmp_path_factory.mktemp("bank") / "cartpole", shard_size=2, progress=False)


def _bank(latents, actions, **kwargs):
    return ExperienceBank(("cart", "pole"), (100, 150), latents, actions, **kwargs)


def test_from_dataset_segments_once_and_caches_beside_the_shards(dataset, monkeypatch):
    spec = get_world("cartpole").world_spec
    bank = ExperienceBank.from_dataset(dataset)
    data = load_dataset(dataset)
    assert bank.names == spec.object_names and bank.frame_size == spec.frame_size
    assert [len(z) for z in bank.latents] == [8] * 4
    assert bank.seeds.tolist() == data.seeds.tolist() == [0, 1, 2, 3]
    assert len(bank) == 4 * 6  # every t -> t + 1 with a frame before t
    caches = list(dataset.glob("experience_*.npz"))
    assert len(caches) == 1
    # The second load reads the cache: no frame is segmented again.
    import fwm_gym.data.experience as experience

    def refuse(*args, **kwargs):
        raise AssertionError("segmented again")

    monkeypatch.setattr(experience, "segment_sequence", refuse)
    again = ExperienceBank.from_dataset(dataset)
    np.testing.assert_array_equal(np.concatenate(again.latents), np.concatenate(bank.latents))
    assert again.seeds.tolist() == bank.seeds.tolist()
    # Another segmenter setting (here: the spec) is another cache file, segmented anew.
    other = spec.replace(max_step_fraction=spec.max_step_fraction / 2)
    with pytest.raises(AssertionError, match="segmented again"):
        ExperienceBank.from_dataset(dataset, other)


def test_from_dataset_reads_the_recorded_latents_without_the_frames(dataset, monkeypatch):
    """Shards holding collect's latents are not segmented again (and their frames not loaded);
    the latents are those the frames segment into."""
    import fwm_gym.data.experience as experience

    data = load_dataset(dataset)
    assert data.latents is not None
    segmented = [experience.segment_sequence(get_world("cartpole").world_spec, seq) for seq in data.frames]

    def refuse(*args, **kwargs):
        raise AssertionError("segmented again")

    monkeypatch.setattr(experience, "segment_sequence", refuse)
    bank = ExperienceBank.from_dataset(dataset, cache=False)
    np.testing.assert_allclose(np.concatenate(bank.latents), np.concatenate(segmented), atol=1e-3)


def test_from_dataset_refuses_another_worlds_spec(dataset):
    """Cart-pole (pymunk) sequences segmented with Gymnasium's cart-pole spec are refused."""
    with pytest.raises(ValueError, match="'cartpole_pymunk'.*'cartpole'"):
        ExperienceBank.from_dataset(dataset, load_spec("cartpole"))


def test_cache_of_another_dataset_is_not_used(dataset, tmp_path):
    import shutil

    ExperienceBank.from_dataset(dataset)
    copy = tmp_path / "copy"
    shutil.copytree(dataset, copy)
    cache = next(copy.glob("experience_*.npz"))
    with np.load(cache) as d:
        arrays = {k: d[k] for k in d.files}
    arrays["latents"] = arrays["latents"] + 1.0  # a stale file: its data checksum no longer matches
    arrays["data_sha256"] = np.asarray("0" * 64)
    np.savez_compressed(cache, **arrays)
    bank = ExperienceBank.from_dataset(copy)
    np.testing.assert_allclose(np.concatenate(bank.latents), np.concatenate(ExperienceBank.from_dataset(dataset).latents))


def test_from_sequences_segments_frames(scene):
    frames = [scene(cart_x=60 + 2 * t, pole_dx=0.5 * t) for t in range(6)]
    bank = ExperienceBank.from_sequences([frames], [[1] * 5], SPEC)  # T - 1 actions: the last repeated
    assert bank.unknown_seeds == 1 and bank.seeds.tolist() == [-1]
    cart = bank.latents[0][:, 0, 0]
    np.testing.assert_allclose(np.diff(cart), 2.0, atol=0.1)
    nb = bank.neighbours(bank.latents[0][:3], action=1, k=2)
    np.testing.assert_allclose(nb.displacement[:, 0, 0], 2.0, atol=0.1)
    with pytest.raises(ValueError, match="actions for 6 frames"):
        ExperienceBank.from_sequences([frames], [[1] * 3], SPEC)


def test_neighbours_nearest_first_same_action_deterministic():
    rng = np.random.default_rng(0)
    latents, actions = [], []
    for _ in range(5):
        a = rng.integers(0, 2, 20)
        v = np.cumsum(np.where(a == 1, 0.2, -0.2))
        x = 75 + np.cumsum(v)
        latents.append(np.stack([np.stack([x, np.full(20, 80.0)], 1), np.stack([x + 1, np.full(20, 60.0)], 1)], 1))
        actions.append(a)
    bank = _bank(latents, actions, seeds=range(5))
    assert len(bank) == 5 * 18
    query = latents[2][:7]
    nb = bank.neighbours(query, actions[2][:7], k=6)
    assert np.all(np.diff(nb.distance) >= 0)
    assert nb.distance[0] == pytest.approx(0.0)  # the query's own transition is in this bank
    assert (nb.sequence[0], nb.t[0]) == (2, 6)
    assert all(actions[i][t] == actions[2][6] for i, t in zip(nb.sequence, nb.t))
    again = bank.neighbours(query, actions[2][:7], k=6)
    assert nb.sequence.tolist() == again.sequence.tolist() and nb.t.tolist() == again.t.tolist()
    assert len(bank.neighbours(query, action=0, k=10_000).t) == len(bank)
    with pytest.raises(ValueError, match="k >= 1"):
        bank.neighbours(query, action=0, k=0)
    with pytest.raises(ValueError, match="shape"):
        bank.neighbours(query[:, :1], action=0)
    z, a = bank.window(2, 6, lines=3, order=1)
    assert len(z) == 4 and len(a) == 4
    np.testing.assert_array_equal(z[-1], latents[2][7])


def test_incomplete_transitions_are_left_out():
    z = np.full((6, 2, 2), 50.0) + np.arange(6)[:, None, None]
    z[3, 1] = np.nan  # the pole lost in frame 3: transitions 2->3, 3->4 and 4->5 (motion into 4) go
    bank = _bank([z], [np.zeros(6, int)])
    assert sorted(bank.t.tolist()) == [1]
    with pytest.raises(ValueError, match="no complete transition"):
        _bank([z[:2]], [np.zeros(2, int)])


def test_a_worked_example_starts_after_a_frame_that_lost_an_object():
    # A lander sequence with a lost frame: its example windows must not write the NaN into a prompt.
    z = np.full((9, 2, 2), 50.0) + np.arange(9)[:, None, None]
    z[2, 0] = np.nan
    bank = _bank([z], [np.zeros(9, int)])
    assert 5 in bank.t.tolist()
    lines, order = 4, 1
    w, a = bank.window(0, 5, lines, order)  # frames 3..6: frame 2 cut off (it would be 2..6)
    assert np.isfinite(w).all() and len(w) == len(a) == 4
    np.testing.assert_array_equal(w, z[3:7])
    w, _ = bank.window(0, 6, lines, order)  # 3..7: nothing lost, the full window
    np.testing.assert_array_equal(w, z[3:8])


def test_benchmark_seed_ranges_are_the_benchmarks():
    """The reserved ranges hold the seeds the benchmarks draw their test sequences from."""
    from fwm_gym.experiments.evaluate import TEST_SEED
    from fwm_gym.experiments.fidelity_starts import FIDELITY_SEED

    lo, hi = RESERVED_SEEDS["fidelity"]
    assert lo <= FIDELITY_SEED < hi
    lo, hi = RESERVED_SEEDS["eval"]
    assert lo <= TEST_SEED < hi
    assert reserved_overlap(range(10_000)) == {}
    assert reserved_overlap([5, TEST_SEED + 3, FIDELITY_SEED]) == {"eval": [TEST_SEED + 3], "fidelity": [FIDELITY_SEED]}


def test_bank_with_a_benchmark_seed_is_refused():
    z = [np.full((4, 2, 2), 50.0) + np.arange(4)[:, None, None]]
    with pytest.raises(ValueError, match="benchmarks' test sequences"):
        _bank(z, [np.zeros(4, int)], seeds=[20_003])
    with pytest.warns(UserWarning, match="benchmarks' test sequences"):
        _bank(z, [np.zeros(4, int)], seeds=[10_000], allow_overlap=True)


def test_collected_bank_and_fidelity_starts_are_disjoint(dataset):
    """The bank's seeds are outside the benchmark's, and no fidelity start (its seed 20000) is
    in the bank: none of the starts' real reset frames is any of the bank's frames."""
    from fwm_gym.experiments.fidelity_starts import FIDELITY_SEED, record_start

    bank = ExperienceBank.from_dataset(dataset)
    assert reserved_overlap(bank.seeds) == {}
    frames = load_dataset(dataset).frames.reshape(-1, *get_world("cartpole").world_spec.frame_size, 3)
    seen = {f.tobytes() for f in frames}
    for policy in ("controller", "random"):
        for i in range(2):
            start = record_start("cartpole", policy, i, 3, 2, FIDELITY_SEED)
            assert start is not None
            assert not any(f.tobytes() in seen for f in start.frames)


@pytest.mark.slow
def test_llm_with_experience_in_gym_make_and_make_vec_env(dataset):
    """The embedded LLM with a bank: worked examples in the real prompt, one retrieval per
    episode, in a single env and in a batched vector env sharing the predictor."""
    import gymnasium as gym

    import fwm_gym  # noqa: F401
    from fwm_gym.gym.vector import make_vec_env

    kwargs = {"experience": str(dataset), "examples": 2}
    env = gym.make("FWM-CartPole-v0", predictor="llm-smooth-velocity", predictor_kwargs=kwargs)
    env.reset(seed=0)
    for _ in range(2):
        _, _, _, _, info = env.step(1)
    assert not info["fallbacks"]
    predictor = env.get_wrapper_attr("predictor")
    assert predictor.retrievals == 1 and predictor.experience.source == str(dataset)
    env.close()
    venv = make_vec_env("FWM-CartPole-v0", n_envs=2, seed=0, predictor="llm-smooth-velocity", predictor_kwargs=kwargs)
    venv.reset()
    for _ in range(2):
        venv.step(np.array([0, 1]))
    venv.close()


def test_worked_examples_query_the_bank_in_its_object_order():
    """A request listing the objects in another order retrieves the same worked examples."""
    from fwm_gym.predict import PredictionRequest
    from fwm_gym.predict.llm import LLMPredictor
    from fwm_gym.training.finetune import _NoModel

    rng = np.random.default_rng(0)
    latents = [np.cumsum(rng.normal(0.5, 0.3, (10, 2, 2)), axis=0) + [[60.0, 80.0], [60.5, 40.0]] for _ in range(4)]
    actions = [rng.integers(0, 2, 10) for _ in range(4)]
    bank = ExperienceBank(SPEC.object_names, SPEC.frame_size, latents, actions, seeds=range(4))
    p = LLMPredictor(SPEC, _NoModel(), experience=bank, examples=2)  # type: ignore[arg-type]
    z, a = latents[1][:5] + 0.2, list(actions[1][:5])
    req = PredictionRequest.for_world(SPEC, z, a, observed=5)
    swapped = PredictionRequest(req.names[::-1], z[:, ::-1], a, SPEC.frame_size, observed=5, slot=1)
    seen = []
    search = bank.neighbours
    bank.neighbours = lambda history, *args, **kwargs: seen.append(history) or search(history, *args, **kwargs)  # type: ignore[method-assign]
    fmt = p._prepare(req)[0]
    assert p._worked_examples(req, fmt) == p._worked_examples(swapped, fmt)
    np.testing.assert_array_equal(seen[-1], seen[-2])
    np.testing.assert_array_equal(seen[-1], z)
