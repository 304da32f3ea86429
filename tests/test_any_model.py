"""Any causal LM on the transformers backend: tiny, randomly initialised models of other
families (Llama, Qwen 2 with sliding-window layers, GPT-2) built from ``transformers``' own
config classes, saved with a character-level tokenizer and loaded by path as a user's model
would be; the lazy load, the device and dtype options, the fast path's check and its fallback,
and the model cache's housekeeping."""

from __future__ import annotations

import logging
import os
import time

import numpy as np
import pytest
import torch

from fwm_gym.predict import PredictionRequest, SamplingConfig, make_predictor
from fwm_gym.predict.llm import embedded
from fwm_gym.predict.llm.prompt import PromptFormat
from fwm_gym.predict.llm.transformers_backend import TransformersBackend, load_model
from fwm_gym.testing import reference_numbers
from fwm_gym.world.spec import load_spec

GREEDY = SamplingConfig(temperature=0.0)
SPEC = load_spec("cartpole")


def _save_tokenizer(folder):
    """A character-level tokenizer (every character of the prompts is one token)."""
    from tokenizers import Regex, Tokenizer, decoders, models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast

    chars = [chr(c) for c in range(32, 127)] + ["\n"]
    vocab = {"<pad>": 0, "<bos>": 1, "<eos>": 2, "<unk>": 3, **{c: i + 4 for i, c in enumerate(chars)}}
    tok = Tokenizer(models.WordLevel(vocab, unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.Split(Regex(".|\n"), behavior="isolated")
    tok.decoder = decoders.Fuse()
    fast = PreTrainedTokenizerFast(tokenizer_object=tok, bos_token="<bos>", eos_token="<eos>", pad_token="<pad>", unk_token="<unk>")
    fast.save_pretrained(folder)
    return len(vocab)


def _config(family: str, vocab: int):
    common = dict(vocab_size=vocab, hidden_size=64, intermediate_size=128, num_hidden_layers=2, num_attention_heads=4, max_position_embeddings=2048)
    common.update(bos_token_id=1, eos_token_id=2, pad_token_id=0)
    if family == "llama":
        from transformers import LlamaConfig, LlamaForCausalLM

        return LlamaForCausalLM, LlamaConfig(num_key_value_heads=2, **common)
    if family == "qwen2":  # layer 1 slides over 8 tokens: the mixed-layer masks
        from transformers import Qwen2Config, Qwen2ForCausalLM

        return Qwen2ForCausalLM, Qwen2Config(num_key_value_heads=1, use_sliding_window=True, sliding_window=8, max_window_layers=1, **common)
    from transformers import GPT2Config, GPT2LMHeadModel

    return GPT2LMHeadModel, GPT2Config(vocab_size=vocab, n_embd=64, n_layer=2, n_head=4, n_positions=2048, bos_token_id=1, eos_token_id=2)


@pytest.fixture(scope="module", params=["llama", "qwen2", "gpt2"])
def tiny_folder(request, tmp_path_factory):
    folder = tmp_path_factory.mktemp(request.param)
    vocab = _save_tokenizer(folder)
    cls, config = _config(request.param, vocab)
    torch.manual_seed(0)
    model = cls(config).eval()
    with torch.no_grad():  # random weights give near-uniform logits: sharpen them a little
        model.get_output_embeddings().weight.mul_(8.0)
    model.save_pretrained(folder)
    return request.param, folder


def _history(n, speed=0.5):
    return [{"cart": (60.0 + speed * t, 75.6), "pole": (61.1 + 0.3 * t, 57.3 - 0.2 * t)} for t in range(n)]


def test_any_causal_lm_by_path_runs_the_fast_path_or_falls_back(tiny_folder, caplog):
    family, folder = tiny_folder
    backend = TransformersBackend.from_pretrained(str(folder), device="cpu", dtype="float32")
    assert not backend.loaded  # construction loads nothing
    fmt = PromptFormat.from_spec(SPEC)
    with caplog.at_level(logging.WARNING, logger="fwm_gym"):
        model, tokenizer = backend.model, backend.tokenizer
    warned = [r.getMessage() for r in caplog.records if "fast path cannot run" in r.getMessage()]
    if family == "gpt2":  # no `.model` decoder: plain decoding, with a warning, not an error
        assert backend.fast is False and "no `.model` decoder" in backend.fast_problem and len(warned) == 1
    else:
        assert backend.fast is True and backend.fast_problem is None and warned == []
    assert model.device.type == "cpu" and model.dtype == torch.float32
    histories = [_history(4), _history(5, speed=-0.7)]
    actions = [[0, 1, 0, 1], [1, 1, 0, 0, 1]]
    for slot in (0, 1):
        backend.reset(slot, slot)
    for step in range(3):  # consecutive steps: the prefix cache, a draft, two rows batched
        prompts = [fmt.build(h, a) for h, a in zip(histories, actions)]
        drafts = [[f"{h[-1][f.obj][f.index]:.1f}" for f in fmt.fields] for h in histories]
        from fwm_gym.predict.llm.backend import NumberJob

        jobs = [NumberJob(s, p, fmt.pieces(), fmt.grammar, d) for s, (p, d) in enumerate(zip(prompts, drafts))]
        answers = backend.generate_numbers_batch(jobs, GREEDY)
        for (texts, stats), prompt in zip(answers, prompts):
            # Random weights, but every answer is numbers of the grammar, and in float32 the
            # exact greedy numbers of a cache-free masked decoder.
            values = fmt.parse("".join(p + v for p, v in zip(fmt.pieces(), texts)))
            assert len(values) == 3 and all(np.isfinite(values))
            assert texts == reference_numbers(model, tokenizer, prompt, fmt.pieces(), fmt.grammar)
            assert stats["forward_passes"] >= 1
            if backend.fast and step:
                assert stats["tokens_prefilled"] < 60  # only the new line was fed
        for h, a, (texts, _) in zip(histories, actions, answers):
            h.append({"cart": (float(texts[0]), 75.6), "pole": (float(texts[1]), float(texts[2]))})
            a.append(step % 2)


@pytest.mark.gpu
def test_the_predictor_takes_a_model_by_path_and_loads_it_on_first_predict(tiny_folder):
    family, folder = tiny_folder
    predictor = make_predictor("llm-absolute", SPEC, model=str(folder), device="auto", dtype="float32", sampling={"temperature": 0.0})
    assert not predictor.backend.loaded
    names = SPEC.object_names
    xy = np.array([[h[o] for o in names] for h in _history(4)])
    requests = [PredictionRequest.for_world(SPEC, xy, [0, 1, 0, 1], slot=s) for s in (0, 1)]
    for s in (0, 1):
        predictor.reset(s, s)
    predictions = predictor.predict(requests)
    assert predictor.backend.loaded and predictor.backend.fast is (family != "gpt2")
    for p in predictions:  # parseable numbers in the paper's lines each time (the guard may still refuse a far jump)
        assert p.stats["answers"] and all(len(PromptFormat.from_spec(SPEC).parse(a)) == 3 for a in p.stats["answers"])
    expected = "cuda" if torch.cuda.is_available() else "cpu"
    assert predictor.backend.device.type == expected  # device="auto"


def test_device_and_dtype_are_checked_at_construction_without_loading():
    with pytest.raises(ValueError, match="Expected device 'auto', 'cpu', 'cuda'"):
        make_predictor("llm", SPEC, device="quantum")
    with pytest.raises(ValueError, match="Expected dtype"):
        make_predictor("llm", SPEC, dtype="int3")
    with pytest.raises(ValueError, match="got 'float16'"):
        make_predictor("llm", SPEC, device="cpu", dtype="float16")  # float16 only on GPUs
    with pytest.raises(FileNotFoundError, match="GGUF model file not found"):
        make_predictor("llm", SPEC, model="/nonexistent/model.gguf")
    t = time.perf_counter()
    predictor = make_predictor("llm", SPEC)  # the embedded default: nothing loads yet
    assert not predictor.backend.loaded and time.perf_counter() - t < 5.0


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the message on a machine without CUDA")
def test_a_gpu_that_is_not_there_is_a_clear_error_at_load(tiny_folder):
    _, folder = tiny_folder
    with pytest.raises(ValueError, match="torch sees no CUDA GPU"):
        load_model(str(folder), "cuda", "float32")


def test_stale_model_caches_are_reported_and_removed(tmp_path, monkeypatch, caplog):
    monkeypatch.setenv("FWM_GYM_CACHE", str(tmp_path))
    current = embedded.embedded_model_dir()
    assert current.parent == tmp_path and current.name.endswith("-tf" + __import__("transformers").__version__)
    old = tmp_path / (current.name.rsplit("-tf", 1)[0] + "-tf4.40.0")
    abandoned = tmp_path / (current.name + ".x1y2z3")  # a killed builder's temporary folder
    running = tmp_path / (current.name + ".a9b8c7")  # another process building right now
    for folder in (current, old, abandoned, running):
        folder.mkdir()
        (folder / "model.safetensors").write_bytes(b"0" * 1000)
    (current / "COMPLETE").write_text("ok\n")
    (old / "COMPLETE").write_text("ok\n")
    hour_ago = time.time() - 7200
    os.utime(abandoned, (hour_ago, hour_ago))
    (tmp_path / "gguf").mkdir()  # the assembled GGUF's folder is not a weights cache
    assert embedded.stale_caches() == sorted([old, abandoned])
    with caplog.at_level(logging.WARNING, logger="fwm_gym"):
        embedded._report_stale(tmp_path / "new-tf9")
    assert any("remove_stale_caches()" in r.getMessage() and old.name in r.getMessage() for r in caplog.records)
    assert embedded.remove_stale_caches() >= 2000
    assert not old.exists() and not abandoned.exists() and current.exists() and running.exists()
    assert embedded.stale_caches() == []
