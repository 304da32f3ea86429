"""Many envs in one forward pass: the row cache, the batched decoder, the batching VecEnv.

The decoder tests run a tiny, randomly initialised Gemma 3 built from ``transformers``' own
classes (two layers, one of them with a sliding window of 4 tokens, so that the window and
the hole bookkeeping are exercised on short prompts) in float32, with a character-level
tokenizer; the embedded Gemma 3 270M runs the same checks in ``tests/test_llm_slow.py``.
"""

from __future__ import annotations

import copy
import os
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

import fwm_gym
from fwm_gym.gym.vector import FoundationWorldVecEnv, find_world, make_vec_env
from fwm_gym.predict import KinematicPredictor, LLMPredictor, PredictionRequest, SamplingConfig
from fwm_gym.predict.llm.backend import BackendBase, NumberJob
from fwm_gym.predict.llm.prompt import PromptFormat, format_number
from fwm_gym.predict.llm.row_cache import RowCache
from fwm_gym.predict.llm.transformers_backend import TransformersBackend
from fwm_gym.testing import reference_numbers
from fwm_gym.world.spec import load_spec

GREEDY = SamplingConfig(temperature=0.0)


class CharTokenizer:
    """One token per character (ids 2..), BOS = 1, pad = 0: enough for the backend's needs."""

    pad_token_id = 0

    class _Enc:
        def __init__(self, ids):
            self.input_ids = ids

    def __call__(self, text, add_special_tokens=True):
        ids = [2 + (ord(c) % 120) for c in text]
        return self._Enc(([1] if add_special_tokens else []) + ids)


@pytest.fixture(scope="module")
def tiny():
    from transformers import Gemma3ForCausalLM, Gemma3TextConfig

    torch.manual_seed(0)
    config = Gemma3TextConfig(
        vocab_size=128,
        hidden_size=64,
        intermediate_size=128,
        num_hidden_layers=2,
        num_attention_heads=4,
        num_key_value_heads=1,
        head_dim=16,
        sliding_window=4,
        layer_types=["sliding_attention", "full_attention"],
        max_position_embeddings=4096,
    )
    model = Gemma3ForCausalLM(config).eval()
    with torch.no_grad():  # random weights give near-uniform logits: sharpen them a little
        model.lm_head.weight.mul_(8.0)
    return model, CharTokenizer()


def _history(i, n):
    return [{"cart": (60.0 + 3 * i + (0.5 + 0.1 * i) * t, 75.6), "pole": (61.1 + 3 * i + 0.3 * t, 57.3 - 0.2 * i * t)} for t in range(n)]


def _draft(history, fmt, kind):
    last = history[-1]
    copy_ = [format_number(last[f.obj][f.index], 1) for f in fmt.fields]
    return [None, copy_, ["9.9", copy_[1], "-1.0"]][kind % 3]


@pytest.mark.parametrize(
    "sampling, solo_prefill",
    [(GREEDY, 48), (SamplingConfig(temperature=1.0, top_p=0.9), 48), (GREEDY, 4)],  # 4: every step's new line is long
)
def test_batched_decoding_equals_each_slot_alone(tiny, sampling, solo_prefill):
    model, tok = tiny
    fmt = PromptFormat.from_spec(load_spec("cartpole"))
    n = 5
    histories = [_history(i, 3 + i) for i in range(n)]
    actions = [[(t + i) % 2 for t in range(len(h))] for i, h in enumerate(histories)]
    alone, batched = TransformersBackend(model, tok), TransformersBackend(model, tok, solo_prefill=solo_prefill)
    for i in range(n):
        alone.reset(i, 100 + i)
        batched.reset(i, 100 + i)
    for step in range(6):
        if step == 3:  # slot 2 starts a new episode: its cache is dropped and refilled alone
            histories[2], actions[2] = _history(7, 4), [0, 1, 0, 1]
            alone.reset(2, 7)
            batched.reset(2, 7)
        jobs = [NumberJob(i, fmt.build(histories[i], actions[i]), fmt.pieces(), fmt.grammar, _draft(histories[i], fmt, i + step)) for i in range(n)]
        one = [alone.generate_numbers(j.slot, j.prompt, j.pieces, j.grammar, sampling, j.draft) for j in jobs]
        together = batched.generate_numbers_batch(jobs, sampling)
        assert [t for t, _ in together] == [t for t, _ in one]
        if sampling.temperature == 0:  # alone = transformers' own masks, no cache
            for j, (texts, _) in zip(jobs, one):
                assert texts == reference_numbers(model, tok, j.prompt, j.pieces, j.grammar)
        if step == 4:  # a resample of one slot, inside the group, the others sitting it out
            again = batched.generate_numbers(1, jobs[1].prompt, jobs[1].pieces, jobs[1].grammar, sampling, None)
            assert again[0] == alone.generate_numbers(1, jobs[1].prompt, jobs[1].pieces, jobs[1].grammar, sampling, None)[0]
        for i, (texts, _) in enumerate(together):
            v = [float(x) for x in texts]
            histories[i].append({"cart": (v[0], 75.6), "pole": (v[1], v[2])})
            actions[i].append(step % 2)
    cache = batched._groups[tuple(range(n))].cache
    assert cache.storage < 2 * int(cache.lengths().max()) + 64  # holes are squeezed out


def test_the_samples_of_a_request_share_its_first_pass_and_decode_as_alone(tiny):
    """Slots given the same prompt and draft (a request's samples: their prompt is the median's)
    are fed once, in the slot with most tokens cached; the others take its keys and values, then
    draw their own digits, exactly as each slot decoding alone."""
    model, tok = tiny
    fmt = PromptFormat.from_spec(load_spec("cartpole"))
    sampling = SamplingConfig(temperature=1.0, top_p=0.9)
    requests, samples = 3, 4
    histories = [_history(i, 3 + i) for i in range(requests)]
    actions = [[(t + i) % 2 for t in range(len(h))] for i, h in enumerate(histories)]
    alone, batched = TransformersBackend(model, tok), TransformersBackend(model, tok)
    for slot in range(requests * samples):
        alone.reset(slot, 200 + slot)
        batched.reset(slot, 200 + slot)
    differed = 0
    for step in range(5):
        jobs = []
        for i in range(requests):
            prompt, draft = fmt.build(histories[i], actions[i]), _draft(histories[i], fmt, 1)
            jobs += [NumberJob(i * samples + j, prompt, fmt.pieces(), fmt.grammar, draft) for j in range(samples)]
        one = [alone.generate_numbers(j.slot, j.prompt, j.pieces, j.grammar, sampling, j.draft) for j in jobs]
        together = batched.generate_numbers_batch(jobs, sampling)
        assert [t for t, _ in together] == [t for t, _ in one]
        for i in range(requests):
            got = together[i * samples : (i + 1) * samples]
            assert sum(stats["tokens_shared"] > 0 for _, stats in got) == samples - 1  # one leader fed the pass
            differed += len({tuple(t) for t, _ in got}) > 1
            v = [float(x) for x in got[step % samples][0]]  # a different sample each step: the caches differ
            histories[i].append({"cart": (v[0], 75.6), "pole": (v[1], v[2])})
            actions[i].append(step % 2)
    assert differed  # the samples drew different digits


def test_row_cache_bookkeeping_keeps_every_rows_stream():
    torch.manual_seed(1)
    cache = RowCache(3, window=4, layer_types=["sliding_attention"], initial_capacity=0, margin=0)

    def feed(qpos):
        cache.masks(qpos)
        key = torch.randn(3, 1, qpos.shape[1], 2)
        cache.update(key, key + 1, 0)
        cache.commit(qpos)
        return key

    feed(torch.tensor([[0, 1, 2], [0, 1, -1], [0, -1, -1]]))
    feed(torch.tensor([[3, 4], [2, -1], [1, 2]]))
    cache.keep(0, 4)  # row 0 rejects its last token
    assert cache.lengths().tolist() == [4, 3, 3]

    def streams():
        out = []
        store = cache.slide  # the layer is a sliding one: it has its own storage
        for r in range(3):
            cols = (store.pos[r] >= 0).nonzero()[:, 0]
            out.append((store.pos[r, cols].tolist(), store.keys[0][r, 0, cols].clone()))
        return out

    before = streams()
    sub = cache.select([1])
    sub.masks(torch.tensor([[3]]))
    sub.update(torch.ones(1, 1, 1, 2), torch.ones(1, 1, 1, 2), 0)
    sub.commit(torch.tensor([[3]]))
    cache.merge(sub, [1])
    assert cache.lengths().tolist() == [4, 4, 3]
    assert torch.isfinite(cache.slide.keys[0][:, :, : cache.slide.storage]).all()  # holes hold finite numbers
    cache.compact(slack=0.0, minimum=0)
    after = streams()
    assert cache.storage == cache.slide.storage == 4
    for r in (0, 2):
        assert after[r][0] == before[r][0] and torch.equal(after[r][1], before[r][1])
    assert after[1][0] == [0, 1, 2, 3]
    # The sliding layer's masks: a query at position 5 sees positions 2..5 only (window 4).
    qpos = torch.tensor([[4, 5], [4, -1], [3, -1]])
    masks = cache.masks(qpos)
    seen = masks["sliding_attention"][0, 0, 1]
    visible = torch.cat([cache.slide.pos, qpos], 1)[0, cache._slide_from :][seen]
    assert sorted(visible.tolist()) == [2, 3, 4, 5]
    # Eviction: once row 0 is 9 tokens long, positions before 5 can never be seen again.
    cache.update(torch.zeros(3, 1, 2, 2), torch.zeros(3, 1, 2, 2), 0)
    cache.commit(qpos)
    feed(torch.tensor([[6, 7, 8], [-1, -1, -1], [-1, -1, -1]]))
    assert cache.lengths().tolist() == [9, 5, 4]
    cache.compact(slack=0.0, minimum=0)
    assert min(p for p in cache.slide.pos[0].tolist() if p >= 0) == 5
    # Row 0 (9 tokens, positions 5.. held) can be cut back to 8 (a query at 8 sees 5..8), not 7.
    assert cache.reusable(0, 8) and cache.reusable(0, 9)
    assert not cache.reusable(0, 7) and not cache.reusable(0, 10) and not cache.reusable(0, 0)


def test_a_row_cache_margin_keeps_keys_for_cutting_back():
    cache = RowCache(1, window=4, layer_types=["sliding_attention"], initial_capacity=0, margin=3)
    for start in range(0, 12, 3):
        qpos = torch.arange(start, start + 3)[None]
        cache.masks(qpos)
        cache.update(torch.zeros(1, 1, 3, 2), torch.zeros(1, 1, 3, 2), 0)
        cache.commit(qpos)
    cache.compact(slack=0.0, minimum=0)
    assert min(p for p in cache.slide.pos[0].tolist() if p >= 0) == 12 - 4 - 3
    assert cache.reusable(0, 8) and not cache.reusable(0, 7)  # a query at 8 sees 5..8


@pytest.mark.parametrize("margin", [None, 0])  # 0: no key is kept to cut back with, all is fed again
def test_a_prompt_that_differs_in_its_last_line_feeds_that_line_only(tiny, monkeypatch, margin):
    """What the imagined world writes back can differ from what the model wrote (a clipped
    motion, an object moved by a constraint): the cache is cut back to the common prefix."""
    import fwm_gym.predict.llm.row_cache as row_cache

    if margin is not None:
        monkeypatch.setattr(row_cache, "REUSE_MARGIN", margin)
    model, tok = tiny
    fmt = PromptFormat.from_spec(load_spec("cartpole"))
    n = 3
    histories = [_history(i, 4) for i in range(n)]
    actions = [[t % 2 for t in range(4)] for _ in range(n)]
    backend = TransformersBackend(model, tok)
    for i in range(n):
        backend.reset(i, i)
    for step in range(4):
        jobs = [NumberJob(i, fmt.build(histories[i], actions[i]), fmt.pieces(), fmt.grammar, None) for i in range(n)]
        out = backend.generate_numbers_batch(jobs, GREEDY)
        for j, (texts, stats) in zip(jobs, out):
            assert texts == reference_numbers(model, tok, j.prompt, j.pieces, j.grammar)
            prompt_tokens = len(tok(j.prompt + j.pieces[0]).input_ids)
            if step > 0 and margin is None:  # the edited line and the new one, not the history
                assert stats["tokens_prefilled"] < 60 < prompt_tokens
            if step > 0 and margin == 0:
                assert stats["tokens_prefilled"] >= prompt_tokens - 1
        for i, (texts, _) in enumerate(out):
            v = [float(x) for x in texts]
            histories[i].append({"cart": (v[0], 75.6), "pole": (v[1] + 0.3 * (i + 1), v[2])})  # the pole moved after it
            actions[i].append(step % 2)


def test_a_shared_predictor_is_named_in_env_specs_never_copied():
    # Gymnasium deep-copies env specs; an env made with predictor=<instance> must not copy a model.
    class Uncopyable(KinematicPredictor):
        def __deepcopy__(self, memo):
            raise AssertionError("the predictor was deep-copied")

    shared = Uncopyable("constant-velocity")
    env = gym.make("FWM-CartPole-v0", predictor=shared)
    assert env.spec.kwargs["predictor"] == "<Uncopyable>" and env.spec.to_json()
    assert env.get_wrapper_attr("predictor") is shared


def test_llm_predictor_batches_first_attempts(tiny):
    model, tok = tiny
    spec = load_spec("cartpole")
    backend = TransformersBackend(model, tok)
    calls = []
    original = backend.generate_numbers_batch
    backend.generate_numbers_batch = lambda jobs, s: calls.append(len(jobs)) or original(jobs, s)
    predictor = LLMPredictor(spec, backend, sampling=GREEDY, max_resamples=0)
    names = spec.object_names
    requests = []
    for i in range(3):
        h = _history(i, 4)
        xy = np.array([[[z[n][0], z[n][1]] for n in names] for z in h])
        requests.append(PredictionRequest.for_world(spec, xy, [0, 1, 0, 1], slot=i))
        predictor.reset(i, i)
    out = predictor.predict(requests)
    assert calls == [3] and len(out) == 3
    assert all(p.stats["tokens_generated"] > 0 for p in out)


def test_vec_env_steps_like_separate_envs_and_auto_resets():
    kwargs = {"predictor": "constant-velocity"}
    venv = make_vec_env("FWM-CartPole-v0", n_envs=3, seed=4, **kwargs)
    plain = [gym.make("FWM-CartPole-v0", **kwargs) for i in range(3)]
    obs = venv.reset()
    assert np.array_equal(obs, np.stack([e.reset(seed=4 + i)[0] for i, e in enumerate(plain)]))
    rng = np.random.default_rng(0)
    done_seen = False
    for _ in range(60):
        actions = rng.integers(0, 2, 3)
        obs, rewards, dones, infos = venv.step(actions)
        for i, e in enumerate(plain):
            o, _, term, trunc, info = e.step(int(actions[i]))
            if dones[i]:
                done_seen = True
                assert np.array_equal(infos[i]["terminal_observation"], o)
                assert infos[i]["TimeLimit.truncated"] == (trunc and not term)
                o, _ = e.reset()
                break  # after an auto-reset the seeds of the two differ: stop comparing this env
            assert np.array_equal(obs[i], o) and infos[i]["latent"] == info["latent"]
        if done_seen:
            break
    assert done_seen, "constant velocity should topple the pole within 60 steps"


def test_worlds_sharing_a_predictor_get_their_slots_from_it_and_wrapped_envs_are_refused():
    shared = KinematicPredictor("constant-velocity")
    worlds = [fwm_gym.gym.registration.make_surrogate("fwm/CartPolePixels-v0", "cartpole_pymunk", predictor=shared) for _ in range(3)]
    assert [w.slot for w in worlds] == [0, 1, 2]
    with pytest.raises(ValueError, match="FoundationWorldEnv itself.*VecMonitor"):
        FoundationWorldVecEnv([lambda: gym.make("FWM-CartPole-v0", predictor=shared) for _ in range(2)])


def test_vec_env_trains_ppo():
    from stable_baselines3 import PPO

    venv = make_vec_env("FWM-CartPole-v0", n_envs=2, seed=0, predictor="constant-velocity")
    assert isinstance(find_world(venv.venv.envs[0]), fwm_gym.FoundationWorldEnv)
    model = PPO("CnnPolicy", venv, n_steps=16, batch_size=16, n_epochs=1, seed=0)
    model.learn(32)
    assert model.num_timesteps >= 32


def test_predictor_prompt_reuses_lines_yet_equals_a_fresh_build():
    class Backend(BackendBase):
        supports_constrained = True

    spec = load_spec("cartpole")
    predictor = LLMPredictor(spec, Backend(), mode="absolute", max_context_steps=6)
    fmt = PromptFormat.from_spec(spec)
    names = spec.object_names
    rng = np.random.default_rng(0)
    xy, actions = rng.uniform(0, 100, (1, 2, 2)), [0]
    for step in range(14):
        request = PredictionRequest.for_world(spec, xy, actions, slot=3)
        got = predictor._prompt(request, fmt)
        start = predictor._window_start.get(3, 0)  # the window moves past 6 lines
        assert got == fmt.build([dict(zip(names, z)) for z in xy[start:]], actions[start:], t0=start)
        xy = np.concatenate([xy, rng.uniform(0, 100, (1, 2, 2))])
        actions = actions + [int(rng.integers(2))]
        if step == 4:
            actions[-3] = 1 - actions[-3]  # an earlier line changed: it is written anew
        if step == 9:
            xy[-3] += 1.0


def test_gymnasium_make_vec_batches_the_predictor_calls():
    from gymnasium.vector import AutoresetMode

    venv = gym.make_vec("FWM-CartPole-v0", num_envs=3, predictor="constant-velocity")
    assert type(venv).__name__ == "FoundationWorldVectorEnv"
    predictor = venv.worlds[0].predictor
    assert all(w.predictor is predictor for w in venv.worlds) and [w.slot for w in venv.worlds] == [0, 1, 2]
    calls = []
    original = predictor.predict
    predictor.predict = lambda requests: calls.append(len(requests)) or original(requests)
    obs, _ = venv.reset(seed=0)
    assert obs.shape == (3, 96, 144, 3) and venv.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
    ended = np.zeros(3, bool)
    for _ in range(80):
        obs, rewards, terminated, truncated, infos = venv.step(venv.action_space.sample())
        ended |= terminated | truncated
        if ended.any() and len(calls) > 1 and calls[-1] < 3:
            break
    assert calls[0] == 3, calls  # one call for all envs
    assert ended.any() and min(calls) < 3  # an env being auto-reset is not asked


def test_a_prompt_past_the_models_context_is_a_clear_error(tiny):
    # A tiny Gemma 3 whose context holds the header and two history lines (one token per
    # character) plus the answer: a 6-line prompt does not fit. The backend refuses it before
    # touching any cache; the predictor raises it, or with on_backend_error="fallback" counts
    # it and falls back to constant velocity; with max_context_steps=2 the oldest lines are
    # dropped and the episode fits.
    from transformers import Gemma3ForCausalLM

    from fwm_gym.predict.llm.backend import BackendError

    model, tok = tiny
    spec = load_spec("cartpole")
    fmt = PromptFormat.from_spec(spec)
    history = _history(0, 6)
    context = len(tok(fmt.build(history[:2], [0, 0])).input_ids) + 50
    short = Gemma3ForCausalLM(copy.deepcopy(model.config)).eval()
    short.config.max_position_embeddings = context
    backend = TransformersBackend(short, tok)
    prompt = fmt.build(history, [0] * 6)
    with pytest.raises(BackendError, match=rf"does not fit the model's context of {context} positions; lower the predictor's max_context_steps"):
        backend.generate_numbers(0, prompt, fmt.pieces(), fmt.grammar, GREEDY)
    assert backend._groups == {}  # nothing was cached for the refused prompt

    names = spec.object_names
    xy = np.array([[h[o] for o in names] for h in history])
    requests = [PredictionRequest.for_world(spec, xy, [0] * 6, slot=s) for s in (0, 1)]
    with pytest.raises(BackendError, match=f"context of {context}"):
        LLMPredictor(spec, backend, mode="absolute").predict(requests)
    predictions = LLMPredictor(spec, backend, mode="absolute", on_backend_error="fallback").predict(requests)
    assert [p.fallback for p in predictions] == ["constant_velocity"] * 2
    assert [p.stats["backend_errors"] for p in predictions] == [3, 3]  # the first try and two resamples
    fits = LLMPredictor(spec, backend, mode="absolute", max_context_steps=2).predict(requests)
    assert all("backend_errors" not in p.stats and p.stats["tokens_generated"] > 0 for p in fits)


def test_auto_dtype_follows_the_cpus_bf16_support(monkeypatch):
    from fwm_gym.predict.llm import embedded

    for native, expected in ((True, "bfloat16"), (False, "float32")):
        monkeypatch.setattr(embedded, "native_bf16", lambda native=native: native)
        assert embedded.resolve_dtype("auto") == expected
    assert embedded.resolve_dtype("bfloat16") == "bfloat16" and embedded.resolve_dtype("float32") == "float32"
    with pytest.raises(ValueError, match="Expected dtype 'auto', 'bfloat16' or 'float32', got 'float16'"):
        embedded.resolve_dtype("float16")
    monkeypatch.undo()
    flags = Path("/proc/cpuinfo").read_text().split() if os.path.exists("/proc/cpuinfo") else []
    if flags:  # torch's probe and the kernel's flags agree about this machine
        assert embedded.native_bf16() == ("amx_bf16" in flags or "avx512_bf16" in flags)


def test_make_vec_env_has_sb3s_signature_and_its_worlds_their_fwm_id(tmp_path):
    import inspect

    from stable_baselines3.common.env_util import make_vec_env as sb3_make_vec_env
    from stable_baselines3.common.vec_env import DummyVecEnv

    from fwm_gym.gym.vector import make_vec_env

    ours = list(inspect.signature(make_vec_env).parameters)
    theirs = list(inspect.signature(sb3_make_vec_env).parameters)
    assert ours[: len(theirs)] == theirs  # positional order included
    venv = make_vec_env("FWM-CartPole-v0", 2, 0, monitor_dir=str(tmp_path), env_kwargs={"history": 3}, predictor="constant-velocity")
    assert [w.spec.id for w in venv.venv.worlds] == ["FWM-CartPole-v0"] * 2
    assert venv.venv.worlds[0].m == 3
    venv.reset()
    for _ in range(80):
        venv.step([0, 1])
    assert (tmp_path / "vec.monitor.csv").read_text().count("\n") > 2  # header lines and finished episodes
    with pytest.raises(ValueError, match="wrap the vector env instead.*vec_env_cls=DummyVecEnv"):
        make_vec_env("FWM-CartPole-v0", 2, wrapper_class=gym.wrappers.RecordEpisodeStatistics, predictor="constant-velocity")
    one_by_one = make_vec_env(
        "FWM-CartPole-v0", 2, 0, vec_env_cls=DummyVecEnv, wrapper_class=gym.wrappers.RecordEpisodeStatistics, predictor="constant-velocity"
    )
    assert one_by_one.reset().shape == (2, 96, 144, 3)
    assert one_by_one.envs[0].spec.id == "FWM-CartPole-v0"


def test_gymnasium_make_vec_worlds_have_the_fwm_id_and_wrappers_need_sync_mode():
    venv = gym.make_vec("FWM-CartPole-v0", num_envs=2, predictor="constant-velocity")
    assert [w.spec.id for w in venv.worlds] == ["FWM-CartPole-v0"] * 2
    with pytest.raises(gym.error.Error, match="Cannot use `vector_entry_point` vectorization mode with the wrappers argument"):
        gym.make_vec("FWM-CartPole-v0", num_envs=2, predictor="constant-velocity", wrappers=[gym.wrappers.RecordEpisodeStatistics])
    sync = gym.make_vec(
        "FWM-CartPole-v0", num_envs=2, vectorization_mode="sync", predictor="constant-velocity", wrappers=[gym.wrappers.RecordEpisodeStatistics]
    )
    obs, _ = sync.reset(seed=0)
    assert obs.shape == (2, 96, 144, 3)
