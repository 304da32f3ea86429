"""LoRA adapters of the LLM world model: the manifest, its checks, and merging into a model.

An adapter folder (written by ``fwm-gym finetune``, :mod:`fwm_gym.training.finetune`) holds peft's
``adapter_config.json`` and ``adapter_model.safetensors`` and :data:`MANIFEST`, which says what
the adapter was trained for::

    {"format": 1,
     "base_model": {"fingerprint": "...", "name": "..."},   # the weights it adapts
     "spec": {"name": "cartpole_pymunk", "sha256": "..."},   # what the prompt depends on
     "prompt": {"mode": "absolute", "sha256": "..."},        # the lines it learned to continue
     "m": 4, "data": {...}, "peft_version": "0.22.0", "lora": {...}, "training": {...}}

:func:`apply_adapter` checks the manifest against the model and the predictor's world and mode
(a mismatch is a ``ValueError`` naming the field), then merges the LoRA weights into a *copy*
of the model (the embedded model is shared within a process) and unloads peft, so the backend
sees a plain causal LM: its prefix cache, draft verification and batching run unchanged. The
merge is checked on a probe prompt: the merged model's number-token logits against the
unmerged peft model's (``merge_max_logit_diff`` in the returned info; bf16 rounds the merged
weights).

Example:
    >>> from fwm_gym.world.spec import load_spec
    >>> expected = expected_fields(load_spec("cartpole"), "absolute")
    >>> sorted(expected)
    ['prompt.mode', 'prompt.sha256', 'spec.name', 'spec.sha256']
"""

from __future__ import annotations

import copy
import hashlib
import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from fwm_gym.predict.llm.canonical import canonical_prompt
from fwm_gym.world.spec import WorldSpec

__all__ = [
    "MANIFEST",
    "NUMBER_CHARS",
    "apply_adapter",
    "check_manifest",
    "expected_fields",
    "model_fingerprint",
    "prompt_fingerprint",
    "read_manifest",
    "spec_fingerprint",
]

MANIFEST = "fwm_adapter.json"
FORMAT = 1
NUMBER_CHARS = "0123456789.-"  # the numbers-only head's tokens, in the backend's order


def _sha256(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()


def spec_fingerprint(spec: WorldSpec) -> str:
    """sha256 of what the prompt and its answers depend on: the frame size, the objects' names
    and predicted coordinates, and the prompt fragments (not colours, rewards or horizons)."""
    data = spec.to_dict()
    parts = {
        "frame_size": data["frame_size"],
        "objects": [{"name": o["name"], "coords": o["coords"]} for o in data["objects"]],
        "prompt": data["prompt"],
    }
    return _sha256(json.dumps(parts, sort_keys=True))


def prompt_fingerprint(spec: WorldSpec, mode: str) -> str:
    """sha256 of the prompt the LLM predictor writes in ``mode`` for a fixed synthetic history
    (header, lines, open line and answer template): any change to the format changes it."""
    return _sha256(canonical_prompt(spec, mode))


def expected_fields(spec: WorldSpec, mode: str, m: int | None = None) -> dict[str, Any]:
    """The manifest fields an adapter must have to serve the LLM predictor of ``spec`` in
    ``mode`` (and with ``m`` reset frames, where given), as dotted keys."""
    fields: dict[str, Any] = {
        "spec.name": spec.name,
        "spec.sha256": spec_fingerprint(spec),
        "prompt.mode": mode,
        "prompt.sha256": prompt_fingerprint(spec, mode),
    }
    if m is not None:
        fields["m"] = int(m)
    return fields


def model_fingerprint(model: Any) -> str:
    """sha256 of a causal LM's parameters (names, shapes and a strided sample of the values,
    rounded to bf16), the same for the model loaded in float32 or in bfloat16."""
    import torch

    h = hashlib.sha256()
    with torch.no_grad():
        for name, p in model.named_parameters():
            flat = p.detach().reshape(-1)
            step = max(1, flat.numel() // 4096)
            sample = flat[::step].to("cpu", torch.bfloat16).view(torch.int16).numpy()
            h.update(f"{name}:{tuple(p.shape)}:".encode())
            h.update(np.ascontiguousarray(sample).tobytes())
    return h.hexdigest()


def read_manifest(path: str | os.PathLike) -> dict[str, Any]:
    """The manifest of the adapter folder ``path``, or a ``ValueError`` saying what is missing."""
    folder = Path(path)
    file = folder / MANIFEST
    if not file.is_file():
        raise ValueError(f"No fwm-gym adapter at {folder} (no {MANIFEST}); train one with: fwm-gym finetune --data DATA --out {folder}")
    manifest: dict[str, Any] = json.loads(file.read_text())
    if manifest.get("format") != FORMAT:
        raise ValueError(f"Adapter {folder}: manifest format {manifest.get('format')!r}, expected {FORMAT}")
    if not (folder / "adapter_config.json").is_file():
        raise ValueError(f"Adapter {folder} has a manifest but no adapter_config.json (peft's weights are missing)")
    return manifest


def _get(manifest: Mapping[str, Any], dotted: str) -> Any:
    value: Any = manifest
    for key in dotted.split("."):
        value = value.get(key) if isinstance(value, Mapping) else None
    return value


def check_manifest(manifest: Mapping[str, Any], expected: Mapping[str, Any], where: str = "adapter") -> None:
    """Raise a ``ValueError`` naming the first field of ``expected`` (dotted keys, e.g.
    ``"spec.name"``) whose value differs in ``manifest``."""
    for key, want in expected.items():
        got = _get(manifest, key)
        if got != want:
            hint = " (train it with --mode or use the predictor of that mode, e.g. llm-<mode>)" if key == "prompt.mode" else ""
            raise ValueError(f"The {where} does not fit: its {key} is {got!r}, the predictor's is {want!r}{hint}")


def apply_adapter(model: Any, tokenizer: Any, path: str | os.PathLike, expected: Mapping[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
    """A copy of ``model`` with the LoRA adapter at ``path`` merged in, and what was checked.

    Args:
        model: the base causal LM (left unchanged).
        tokenizer: its tokenizer (for the probe prompt of the merge check).
        path: the adapter folder.
        expected: manifest fields the caller needs (:func:`expected_fields`); the base model's
            fingerprint is always checked.

    Returns:
        ``(merged model, info)``; ``info`` holds the manifest and ``merge_max_logit_diff``.

    Raises:
        ValueError: no adapter at ``path``, or a manifest field that differs (named).
        ImportError: peft is not installed.
    """
    try:
        import peft
    except ImportError as exc:
        raise ImportError('Loading a LoRA adapter needs peft: pip install "fwm-gym[finetune]"') from exc
    import torch

    manifest = read_manifest(path)
    check_manifest(manifest, {"base_model.fingerprint": model_fingerprint(model), **dict(expected or {})}, f"adapter {path}")
    work = copy.deepcopy(model)
    peft_model = peft.PeftModel.from_pretrained(work, str(path))
    peft_model.eval()
    probe = tokenizer("t=0: x=12.5, y=40.2\nt=1: x=13.0, y=40.1\nt=2: x=", return_tensors="pt").input_ids.to(model.device)
    ids = [tokenizer(c, add_special_tokens=False).input_ids[0] for c in NUMBER_CHARS]
    with torch.inference_mode():
        before = number_logits(peft_model.get_base_model(), probe, ids)
        merged = peft_model.merge_and_unload()
        after = number_logits(merged, probe, ids)
    merged.eval()
    info = {"path": str(path), "manifest": manifest, "merge_max_logit_diff": float((before - after).abs().max())}
    return merged, info


def number_logits(model: Any, input_ids: Any, ids: list[int]) -> Any:
    """Logits of the tokens ``ids`` at every position of ``input_ids`` ``(1, T)``: the final
    hidden states times those rows of the output embedding (the numbers-only head), softcapped
    as the model's config says; the full vocabulary is never computed."""
    import torch

    hidden = model.model(input_ids=input_ids).last_hidden_state[0].float()
    head = model.get_output_embeddings().weight[ids].float()
    logits = hidden @ head.T
    cap = getattr(model.config, "final_logit_softcapping", None)
    return torch.tanh(logits / cap) * cap if cap else logits
