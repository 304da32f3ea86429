"""``fwm-gym finetune``: training text in the predictor's format, the numbers-only loss, the
adapter manifest and its checks, and a predictor running with a merged adapter.

The fast tests train a tiny random Gemma 3 (the embedded model's config, 2 small layers) with
the embedded tokenizer on real collected sequences (both read from the installed GGUF package
where the dequantised cache is not built yet); the slow one adapts the embedded model.
"""

from __future__ import annotations

import copy
import functools
import json
from typing import Any

import numpy as np
import pytest

pytest.importorskip("peft")
torch = pytest.importorskip("torch")

from fwm_gym.experiments.data import collect, load_dataset  # noqa: E402
from fwm_gym.predict.base import PredictionRequest  # noqa: E402
from fwm_gym.predict.llm.adapter import (  # noqa: E402
    MANIFEST,
    NUMBER_CHARS,
    apply_adapter,
    check_manifest,
    expected_fields,
    model_fingerprint,
    read_manifest,
)
from fwm_gym.predict.llm.prompt import format_number  # noqa: E402
from fwm_gym.training.finetune import _Loss, build_chunks, dataset_sequence_latents, finetune  # noqa: E402
from fwm_gym.world.spec import load_spec  # noqa: E402
from fwm_gym.world.worlds import get_world  # noqa: E402

M = 4


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """Four real cart-pole sequences of 9 frames (seeds 0..3: disjoint from the benchmarks')."""
    return collect("cartpole", 4, m=M, k=5, out=tmp_path_factory.mktemp("data") / "cartpole", seed=0, progress=False)


@functools.cache
def _embedded_source() -> tuple[str, dict[str, str]]:
    """Where the embedded model's tokenizer and config are read from: its dequantised cache
    when built (fast), else the installed GGUF package itself, as the cache is built from it
    (about 30 s on a fresh machine; no weights are dequantised)."""
    from fwm_gym.predict.llm.embedded import embedded_gguf, embedded_model_dir

    folder = embedded_model_dir()
    if (folder / "COMPLETE").exists():
        return str(folder), {}
    gguf = embedded_gguf()
    return str(gguf.parent), {"gguf_file": gguf.name}


@pytest.fixture(scope="module")
def tokenizer():
    from transformers import AutoTokenizer

    folder, kwargs = _embedded_source()
    return AutoTokenizer.from_pretrained(folder, **kwargs)


@functools.cache
def _embedded_config() -> Any:
    from transformers import AutoConfig

    folder, kwargs = _embedded_source()
    config = AutoConfig.from_pretrained(folder, **kwargs)
    assert type(config).__name__ == "Gemma3TextConfig", type(config)
    return config


def tiny_gemma(seed: int = 0):
    """A random Gemma 3 with the embedded model's vocabulary and layout, 2 layers of width 32."""
    from transformers import Gemma3ForCausalLM

    config = copy.deepcopy(_embedded_config())
    config.update(
        dict(
            hidden_size=32,
            intermediate_size=64,
            num_hidden_layers=2,
            num_attention_heads=2,
            num_key_value_heads=1,
            head_dim=16,
            query_pre_attn_scalar=16,
        )
    )
    config.layer_types = ["sliding_attention", "full_attention"]
    torch.manual_seed(seed)
    return Gemma3ForCausalLM(config).eval()


@pytest.fixture(scope="module")
def trained(data, tokenizer, tmp_path_factory):
    """A LoRA adapter of the tiny model, trained hard on the four sequences."""
    model = tiny_gemma()
    out = tmp_path_factory.mktemp("adapter") / "cartpole"
    result = finetune(
        data,
        out,
        mode="absolute",
        epochs=12,
        rank=4,
        lr=2e-2,
        batch=2,
        val_frac=0.25,
        patience=0,
        threads=1,
        model=model,
        tokenizer=tokenizer,
        progress=False,
    )
    return model, result


def _spec():
    return get_world("cartpole").world_spec


def _latents(ds, spec) -> list[np.ndarray]:
    """Every sequence's centroids (all four have both objects in view)."""
    out = dataset_sequence_latents(ds, spec)[0]
    assert all(z is not None for z in out)
    return [z for z in out if z is not None]


def test_recorded_latents_are_the_segmented_ones_and_fill_as_documented(data):
    from types import SimpleNamespace

    spec = _spec()
    ds = load_dataset(data)
    assert ds.latents is not None
    recorded, _ = dataset_sequence_latents(ds, spec)
    segmented, _ = dataset_sequence_latents(SimpleNamespace(frames=ds.frames, latents=None), spec)
    for a, b in zip(recorded, segmented):
        assert a is not None and b is not None
        np.testing.assert_allclose(a, b, atol=1e-3)
    z = np.array(ds.latents[:2], float)
    z[0, :2, 1] = np.nan  # the pole hidden in the first two frames: takes its first position
    z[0, 5, 1] = np.nan  # and in frame 5: keeps its position of frame 4
    z[1, :, 0] = np.nan  # the cart never seen: the sequence is unusable
    out, filled = dataset_sequence_latents(SimpleNamespace(frames=None, latents=z), spec)
    assert out[1] is None and out[0] is not None and filled == 3
    np.testing.assert_array_equal(out[0][:2, 1], [z[0, 2, 1]] * 2)
    np.testing.assert_array_equal(out[0][5, 1], z[0, 4, 1])
    np.testing.assert_array_equal(out[0][6:, 1], z[0, 6:, 1])


@pytest.mark.parametrize("mode", ["absolute", "smooth-velocity", "state"])
def test_training_text_is_the_predictors_prompt_token_for_token(data, tokenizer, mode):
    from fwm_gym.training.finetune import _prompt_writer

    spec = _spec()
    ds = load_dataset(data)
    xy = _latents(ds, spec)[0]
    actions = list(ds.actions[0])
    chunks, breaks = build_chunks(spec, tokenizer, xy, actions, M, mode)
    assert breaks == 0 and len(chunks) == 1
    (chunk,) = chunks
    writer = _prompt_writer(spec, mode)
    assert chunk.steps == len(xy) - M
    offset = 0
    for j in range(M, len(xy)):
        req = PredictionRequest.for_world(spec, xy[:j], actions[:j], observed=M)
        fmt, prompt, _ = writer._prepare(req)
        ids = tokenizer(prompt + fmt.pieces()[0]).input_ids
        assert chunk.ids[: len(ids)] == ids  # what the backend feeds at this step
        assert chunk.positions[offset] == len(ids) - 1  # the first digit is drawn after it
        # the answer: the numbers of the next frame's line, as the predictor writes them
        values = writer.mode.values(xy[: j + 1], M)[-1] + writer.mode.offset
        answer = "".join(format_number(float(values[spec.object_names.index(f.obj), f.index]), fmt.decimals) for f in fmt.fields)
        assert "".join(NUMBER_CHARS[t] for t in chunk.targets[offset : offset + len(answer)]) == answer
        offset += len(answer)
    assert offset == len(chunk.targets)
    for p, t, a in zip(chunk.positions, chunk.targets, chunk.allowed):
        assert chunk.ids[p + 1] == tokenizer(NUMBER_CHARS[t], add_special_tokens=False).input_ids[0] and a[t]


def test_loss_through_the_number_rows_is_the_full_heads_renormalised(data, tokenizer):
    spec = _spec()
    ds = load_dataset(data)
    xy = _latents(ds, spec)[1]
    (chunk,), _ = build_chunks(spec, tokenizer, xy, list(ds.actions[1]), M, "absolute")
    model = tiny_gemma(3)
    with torch.no_grad():
        loss, n, _ = _Loss(model, tokenizer, "cpu")(model.model, chunk)
        logits = model(input_ids=torch.tensor([chunk.ids])).logits[0, chunk.positions]  # all 262k rows
        ids = [tokenizer(c, add_special_tokens=False).input_ids[0] for c in NUMBER_CHARS]
        sub = logits[:, ids].masked_fill(~torch.tensor(chunk.allowed), float("-inf"))
        full = torch.nn.functional.cross_entropy(sub, torch.tensor(chunk.targets), reduction="sum")
    assert n == len(chunk.targets) > 0
    assert float(loss) == pytest.approx(float(full), rel=1e-5)


def test_training_lowers_the_loss_and_the_merged_adapter_keeps_it(data, tokenizer, trained):
    model, result = trained
    spec = _spec()
    ds = load_dataset(data)
    latents = _latents(ds, spec)
    chunks = [c for i, xy in enumerate(latents) for c in build_chunks(spec, tokenizer, xy, list(ds.actions[i]), M, "absolute")[0]]
    merged, info = apply_adapter(model, tokenizer, result.out, expected_fields(spec, "absolute", M))
    loss = _Loss(model, tokenizer, "cpu")
    with torch.no_grad():
        before = sum(float(loss(model.model, c)[0]) for c in chunks)
        after = sum(float(loss(merged.model, c)[0]) for c in chunks)
    assert after < 0.9 * before, (before, after)
    assert info["merge_max_logit_diff"] < 1e-3  # fp32: merged weights = base + LoRA
    history = result.history
    assert history[0]["step"] == 0 and len(history) == 13  # the base model, then each epoch
    assert result.manifest["training"]["best_val_loss"] == min(h["val_loss"] for h in history)
    # the base model is untouched
    assert model_fingerprint(model) == result.manifest["base_model"]["fingerprint"]


def test_manifest_round_trips_and_names_what_differs(data, tokenizer, trained):
    model, result = trained
    spec = _spec()
    manifest = read_manifest(result.out)
    assert manifest == json.loads(json.dumps(result.manifest))
    assert manifest["spec"]["name"] == spec.name == "cartpole_pymunk"
    assert manifest["m"] == M and manifest["prompt"]["mode"] == "absolute"
    assert manifest["data"]["seeds"] == [0, 3] and len(manifest["data"]["sha256"]) == 64
    assert manifest["peft_version"] and manifest["training"]["prompt_breaks"] == 0
    check_manifest(manifest, expected_fields(spec, "absolute", M))
    with pytest.raises(ValueError, match="spec.name"):
        check_manifest(manifest, expected_fields(load_spec("cartpole"), "absolute"))  # Gymnasium's cart pole
    with pytest.raises(ValueError, match="prompt.mode"):
        check_manifest(manifest, expected_fields(spec, "velocity"))
    with pytest.raises(ValueError, match="spec.sha256"):
        check_manifest(manifest, expected_fields(spec.replace(frame_size=(120, 180)), "absolute"))
    with pytest.raises(ValueError, match=r"\bm\b"):
        check_manifest(manifest, expected_fields(spec, "absolute", 8))
    prompt = copy.deepcopy(spec.to_dict()["prompt"])
    prompt["r1"] = "Another header.\n"
    other = load_spec({**spec.to_dict(), "prompt": prompt})
    with pytest.raises(ValueError, match="spec.sha256"):
        check_manifest(manifest, expected_fields(other, "absolute"))
    with pytest.raises(ValueError, match="base_model.fingerprint"):
        apply_adapter(tiny_gemma(seed=1), tokenizer, result.out)
    with pytest.raises(ValueError, match="No fwm-gym adapter"):
        read_manifest(result.out.parent / "missing")


def test_fingerprint_ignores_the_dtype_but_not_the_weights():
    model = tiny_gemma()
    bf16 = copy.deepcopy(model).to(torch.bfloat16)
    assert model_fingerprint(model) == model_fingerprint(bf16)
    assert model_fingerprint(model) != model_fingerprint(tiny_gemma(seed=1))


def test_bad_arguments_are_refused(data, tmp_path):
    with pytest.raises(ValueError, match="prompt mode"):
        finetune(data, tmp_path / "a", mode="sideways")
    with pytest.raises(ValueError, match="val_frac"):
        finetune(data, tmp_path / "a", val_frac=1.0)
    with pytest.raises(ValueError, match="max_frames"):
        finetune(data, tmp_path / "a", max_frames=M)
    with pytest.raises(ValueError, match="No training sequence left"):
        finetune(data, tmp_path / "a", val_frac=0.9)  # all four held out
    assert not (tmp_path / "a").exists()  # refused before any training or saving


@pytest.mark.slow
def test_embedded_model_with_an_adapter_steps_an_imagined_env(data, tmp_path):
    """Adapt the embedded Gemma for two steps, then run imagined steps with it merged: the
    backend's fast path (its own check at load) and the draft verification still run."""
    import gymnasium as gym

    import fwm_gym  # noqa: F401

    out = tmp_path / "adapter"
    result = finetune(data, out, epochs=1, batch=2, max_frames=M + 2, val_frac=0.25, dtype="float32", threads=1, progress=False)
    assert (out / MANIFEST).is_file() and result.manifest["base_model"]["name"] == "embedded"
    env = gym.make("FWM-CartPole-v0", predictor="llm", predictor_kwargs={"adapter": str(out), "dtype": "float32", "sampling": {"temperature": 0}})
    env.reset(seed=3)
    for _ in range(2):
        _, _, _, _, info = env.step(1)
    backend = env.get_wrapper_attr("predictor").backend
    assert backend.fast, backend.fast_problem
    assert backend.adapter_info["merge_max_logit_diff"] < 1e-2
    assert info["predictor"]["tokens_generated"] > 0 and np.isfinite(np.asarray(info["latent"]["cart"])).all()
    with pytest.raises(ValueError, match="prompt.mode"):
        gym.make("FWM-CartPole-v0", predictor="llm-velocity", predictor_kwargs={"adapter": str(out)}).reset(seed=0)


def test_a_mismatched_adapter_is_refused_before_the_model_loads(trained):
    from fwm_gym.predict import make_predictor

    _, result = trained
    with pytest.raises(ValueError, match="prompt.mode"):
        make_predictor("llm-velocity", _spec(), adapter=str(result.out))
    with pytest.raises(ValueError, match="spec.name"):
        make_predictor("llm-absolute", load_spec("cartpole"), adapter=str(result.out))
    predictor = make_predictor("llm-absolute", _spec(), adapter=str(result.out))  # fits: nothing loaded yet
    assert not predictor.backend.loaded and predictor.backend.adapter_info is None
