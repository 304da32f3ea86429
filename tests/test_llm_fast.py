"""The fast first load of a GGUF model (:mod:`fwm_gym.predict.llm.gguf_fast`).

The fast test writes a small GGUF file with ``gguf.GGUFWriter`` (string, number and bool arrays,
scalars, quantised and plain tensors) and checks that :class:`FastGGUFReader` reads exactly what
``gguf.GGUFReader`` reads. The slow tests do the same on the embedded model's file, and build the
tokenizer and the weights through ``transformers`` with and without :func:`fast_gguf_reads`:
the vocabulary, the encodings and every weight must be the same.
"""

from __future__ import annotations

import logging

import numpy as np
import pytest

gguf = pytest.importorskip("gguf")

from fwm_gym.predict.llm.gguf_fast import FastGGUFReader, fast_gguf_reads  # noqa: E402


def _assert_same_reads(path) -> None:
    from transformers.integrations.ggml import _gguf_parse_value

    fast, slow = FastGGUFReader(path), gguf.GGUFReader(path)
    assert list(fast.fields) == list(slow.fields)
    for name, want in slow.fields.items():
        got = fast.fields[name]
        assert (got.offset, got.data, got.types) == (want.offset, want.data, want.types), name
        assert got.contents() == want.contents(), name
        parse = [_gguf_parse_value(got.parts[i], got.types) for i in got.data]
        assert parse == [_gguf_parse_value(want.parts[i], want.types) for i in want.data], name
    assert fast.data_offset == slow.data_offset
    assert [t.name for t in fast.tensors] == [t.name for t in slow.tensors]
    for a, b in zip(fast.tensors, slow.tensors):
        assert (a.tensor_type, a.data_offset, a.n_bytes) == (b.tensor_type, b.data_offset, b.n_bytes), a.name
        assert a.data.dtype == b.data.dtype and np.array_equal(a.data, b.data), a.name


def test_the_fast_reader_reads_what_gguf_reads(tmp_path):
    path = tmp_path / "small.gguf"
    writer = gguf.GGUFWriter(str(path), "llama")
    writer.add_string("general.name", "a small file")
    writer.add_uint32("llama.block_count", 2)
    writer.add_float32("llama.rope.freq_base", 10000.0)
    writer.add_bool("tokenizer.ggml.add_bos_token", True)
    tokens = ["<pad>", "a", "bc", "  ", "ünï", "", "x" * 300, "▁the"]
    writer.add_token_list(tokens)
    writer.add_token_scores([0.0, -1.5, 2.25, 3.0, -4.0, 0.5, 1e-3, -7.0])
    writer.add_token_types([3, 1, 1, 1, 1, 4, 1, 1])
    writer.add_array("general.tags", ["one", "two"])
    writer.add_array("llama.ints", [-3, 2, 1 << 20])
    writer.add_array("llama.flags", [True, False, True])
    rng = np.random.default_rng(0)
    writer.add_tensor("plain", rng.standard_normal((4, 64)).astype(np.float32))
    q8 = gguf.quantize(rng.standard_normal((2, 64)).astype(np.float32), gguf.GGMLQuantizationType.Q8_0)
    writer.add_tensor("q8", q8, raw_dtype=gguf.GGMLQuantizationType.Q8_0)
    writer.write_header_to_file()
    writer.write_kv_data_to_file()
    writer.write_tensors_to_file()
    writer.close()
    _assert_same_reads(path)
    fields = FastGGUFReader(path).fields
    assert fields["tokenizer.ggml.tokens"].contents() == tokens


def test_fast_reads_restore_the_reader_and_loader():
    import transformers.modeling_gguf_pytorch_utils as hf_gguf

    before = (gguf.GGUFReader, hf_gguf.load_gguf_checkpoint)
    with pytest.raises(RuntimeError, match="inside"), fast_gguf_reads():
        assert gguf.GGUFReader is not before[0] and hf_gguf.load_gguf_checkpoint is not before[1]
        raise RuntimeError("inside")
    assert (gguf.GGUFReader, hf_gguf.load_gguf_checkpoint) == before


@pytest.mark.slow
def test_the_fast_reader_reads_the_embedded_file_as_gguf_does():
    from fwm_gym.predict.llm.embedded import embedded_gguf

    _assert_same_reads(embedded_gguf())


@pytest.mark.slow
def test_fast_reads_give_the_same_tokenizer_and_weights():
    import torch
    from transformers import AutoModelForCausalLM, AutoTokenizer

    from fwm_gym.predict.llm.embedded import embedded_gguf

    path = embedded_gguf()
    where = {"pretrained_model_name_or_path": str(path.parent), "gguf_file": path.name}

    def build():
        tokenizer = AutoTokenizer.from_pretrained(**where)
        return tokenizer, AutoModelForCausalLM.from_pretrained(**where, dtype=torch.float32)

    with fast_gguf_reads():
        fast_tok, fast_model = build()
    slow_tok, slow_model = build()
    assert fast_tok.get_vocab() == slow_tok.get_vocab()
    text = "t=0: cart x=75.5, pole x=75.1 y=57.3, action=1\n  ünïcode <pad> the end"
    assert fast_tok(text).input_ids == slow_tok(text).input_ids
    assert fast_model.config.to_dict() == slow_model.config.to_dict()
    want = slow_model.state_dict()
    got = fast_model.state_dict()
    assert list(got) == list(want)
    for name, tensor in want.items():
        assert torch.equal(got[name], tensor), name


def test_fast_reads_parse_the_metadata_as_transformers_does(tmp_path):
    from transformers.modeling_gguf_pytorch_utils import load_gguf_checkpoint

    path = tmp_path / "tiny-llama.gguf"
    writer = gguf.GGUFWriter(str(path), "llama")
    writer.add_string("general.name", "tiny")
    for add, value in (("add_context_length", 64), ("add_embedding_length", 8), ("add_block_count", 1), ("add_feed_forward_length", 16)):
        getattr(writer, add)(value)
    writer.add_head_count(2)
    writer.add_layer_norm_rms_eps(1e-5)
    tokens = [f"tok{i}" for i in range(3000)] + ["ünï", ""]
    writer.add_tokenizer_model("llama")
    writer.add_token_list(tokens)
    writer.add_token_scores([float(-i) / 7 for i in range(len(tokens))])
    writer.add_token_types([1] * len(tokens))
    writer.add_bos_token_id(1)
    writer.add_tensor("token_embd.weight", np.zeros((len(tokens), 8), np.float32))
    writer.write_header_to_file()
    writer.write_kv_data_to_file()
    writer.write_tensors_to_file()
    writer.close()
    import transformers.modeling_gguf_pytorch_utils as hf_gguf

    records: list[logging.LogRecord] = []
    handler = logging.Handler()
    handler.emit = records.append  # type: ignore[method-assign]
    hf_logger = logging.getLogger(hf_gguf.__name__)  # transformers' loggers do not propagate to caplog's
    hf_logger.addHandler(handler)
    try:
        want = load_gguf_checkpoint(str(path), return_tensors=False)
        before = len(records)
        with fast_gguf_reads():
            got = hf_gguf.load_gguf_checkpoint(str(path), return_tensors=False)
            again = hf_gguf.load_gguf_checkpoint(str(path), return_tensors=False)
    finally:
        hf_logger.removeHandler(handler)
    assert got == want and again == want and again is not got
    assert got["config"]["vocab_size"] == len(tokens) and got["tokenizer"]["tokens"] == tokens
    assert not [r for r in records[before:] if "vocab_size" in r.getMessage()]  # it is set, not missing


def _write_tiny_llama(path, vocab: int = 1100, hidden: int = 32, ff: int = 64) -> None:
    """A one-layer Llama as a GGUF file, with a vocabulary long enough (>= 1024 tokens) for the
    fast path's own parse of the tokenizer arrays; one tensor Q8_0, the rest float32."""
    w = gguf.GGUFWriter(str(path), "llama")
    w.add_string("general.name", "tiny")
    w.add_context_length(128)
    w.add_embedding_length(hidden)
    w.add_block_count(1)
    w.add_feed_forward_length(ff)
    w.add_head_count(2)
    w.add_head_count_kv(1)
    w.add_layer_norm_rms_eps(1e-5)
    w.add_rope_freq_base(10000.0)
    tokens = ["<unk>", "<s>", "</s>", "▁"] + [chr(c) for c in range(33, 127)]
    tokens += [a + b for a in "0123456789.-=x" for b in "0123456789.,"]
    tokens += [f"<extra{i}>" for i in range(vocab - len(tokens))]
    w.add_tokenizer_model("llama")
    w.add_token_list(tokens)
    w.add_token_scores([-float(i) for i in range(len(tokens))])
    w.add_token_types([2, 3, 3] + [1] * (len(tokens) - 3))
    w.add_bos_token_id(1)
    w.add_eos_token_id(2)
    w.add_unk_token_id(0)
    rng = np.random.default_rng(0)

    def weight(*shape: int) -> np.ndarray:
        return (rng.standard_normal(shape) * 0.1).astype(np.float32)

    w.add_tensor("token_embd.weight", weight(len(tokens), hidden))
    for name, shape in (
        ("attn_q", (hidden, hidden)),
        ("attn_k", (hidden // 2, hidden)),
        ("attn_v", (hidden // 2, hidden)),
        ("attn_output", (hidden, hidden)),
    ):
        w.add_tensor(f"blk.0.{name}.weight", weight(*shape))
    gate = gguf.quantize(weight(ff, hidden), gguf.GGMLQuantizationType.Q8_0)  # one block a row
    w.add_tensor("blk.0.ffn_gate.weight", gate, raw_dtype=gguf.GGMLQuantizationType.Q8_0)
    w.add_tensor("blk.0.ffn_up.weight", weight(ff, hidden))
    w.add_tensor("blk.0.ffn_down.weight", weight(hidden, ff))
    for name in ("blk.0.attn_norm", "blk.0.ffn_norm", "output_norm"):
        w.add_tensor(f"{name}.weight", np.ones(hidden, np.float32))
    w.add_tensor("output.weight", weight(len(tokens), hidden))
    w.write_header_to_file()
    w.write_kv_data_to_file()
    w.write_tensors_to_file()
    w.close()


def test_a_gguf_model_loads_through_the_fast_reads_as_through_transformers(tmp_path, monkeypatch):
    import torch
    from transformers import AutoModelForCausalLM, AutoTokenizer

    from fwm_gym.predict.llm.transformers_backend import load_model

    path = tmp_path / "tiny.gguf"
    _write_tiny_llama(path)
    monkeypatch.setenv("FWM_GYM_CACHE", str(tmp_path / "cache"))
    model, tokenizer = load_model(path, "cpu", "float32")  # the cache is built with fast_gguf_reads
    where = {"pretrained_model_name_or_path": str(tmp_path), "gguf_file": path.name}
    want_tok = AutoTokenizer.from_pretrained(**where)
    want = AutoModelForCausalLM.from_pretrained(**where, dtype=torch.float32)
    assert tokenizer.get_vocab() == want_tok.get_vocab()
    text = "t=0: x=12.5, y=-3.25 <extra7>"
    assert tokenizer(text).input_ids == want_tok(text).input_ids
    assert model.config.vocab_size == want.config.vocab_size == 1100
    got_sd, want_sd = model.state_dict(), want.state_dict()
    assert sorted(got_sd) == sorted(want_sd)
    for name, tensor in want_sd.items():
        assert torch.equal(got_sd[name], tensor), name


@pytest.mark.parametrize("dtype", ["float32", "bfloat16"])
def test_the_process_that_builds_the_cache_gets_what_a_later_process_reads_back(tmp_path, monkeypatch, dtype):
    """The first load keeps the tokenizer (and the fp32 model) it dequantised instead of reading
    them back from the cache it wrote; a later process (the shared copy cleared) reads the cache:
    the two must be the same, weights, config, vocabulary, encodings and logits."""
    import torch

    from fwm_gym.predict.llm import model_loading

    path = tmp_path / "tiny.gguf"
    _write_tiny_llama(path)
    monkeypatch.setenv("FWM_GYM_CACHE", str(tmp_path / "cache"))
    model_loading._load.cache_clear()
    built, built_tok = model_loading.load_model(path, "cpu", dtype)
    model_loading._load.cache_clear()
    read, read_tok = model_loading.load_model(path, "cpu", dtype)
    model_loading._load.cache_clear()
    assert built is not read
    assert built.dtype == read.dtype == getattr(torch, dtype)
    assert built_tok.get_vocab() == read_tok.get_vocab()
    text = "t=0: x=12.5, y=-3.25 <extra7>"
    ids = built_tok(text, return_tensors="pt").input_ids
    assert ids.tolist() == read_tok(text, return_tensors="pt").input_ids.tolist()
    a, b = built.state_dict(), read.state_dict()
    assert sorted(a) == sorted(b)
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert {k: v for k, v in built.config.to_dict().items() if k != "_name_or_path"} == {
        k: v for k, v in read.config.to_dict().items() if k != "_name_or_path"
    }
    assert not built.training and not read.training
    with torch.no_grad():
        assert torch.equal(built(ids).logits, read(ids).logits)
