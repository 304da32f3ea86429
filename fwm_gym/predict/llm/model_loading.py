"""Loading a causal LM for :class:`~fwm_gym.predict.llm.transformers_backend.TransformersBackend`:
the device checked and resolved, the model's source (the embedded Gemma 3 270M, a GGUF file, a
Hugging Face id or folder) and one shared copy per process of each model, device and dtype."""

from __future__ import annotations

import functools
import logging
import os
import time
from pathlib import Path

import torch

__all__ = ["check_device", "load_embedded", "load_model", "model_source", "resolve_device"]

logger = logging.getLogger(__name__)


def check_device(device: str) -> str:
    """``device`` checked without touching the GPU (CUDA must not be initialised before a fork):
    ``"auto"``, ``"cpu"``, ``"cuda"``, ``"cuda:1"``, ``"mps"``, ..."""
    if device == "auto":
        return device
    try:
        torch.device(device)
    except (RuntimeError, TypeError) as exc:
        raise ValueError(f"Expected device 'auto', 'cpu', 'cuda', 'cuda:<index>' or another torch device, got {device!r}") from exc
    return device


def resolve_device(device: str = "auto") -> str:
    """``"auto"``: ``"cuda"`` when a CUDA GPU is available, else ``"cpu"``; a named GPU that is
    not available is a ``ValueError``."""
    check_device(device)
    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    kind = torch.device(device).type
    if kind == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device={device!r} but torch sees no CUDA GPU (torch {torch.__version__}); use device='auto' or 'cpu'")
    if kind == "mps" and not torch.backends.mps.is_available():
        raise ValueError(f"device={device!r} but torch sees no MPS device; use device='auto' or 'cpu'")
    return device


def model_source(model: str | os.PathLike | None) -> tuple[str, str]:
    """``(kind, reference)``: the embedded model, a GGUF file, or a Hugging Face id / folder."""
    if model is None or str(model) == "embedded":
        return "embedded", ""
    text = str(model)
    if text.lower().endswith(".gguf"):
        path = Path(text).expanduser()
        if not path.is_file():
            raise FileNotFoundError(f"GGUF model file not found: {text}")
        return "gguf", str(path.resolve())
    local = Path(text).expanduser()
    return "pretrained", str(local.resolve()) if local.exists() else text


def load_model(model: str | os.PathLike | None = None, device: str = "auto", dtype: str = "auto"):
    """``(model, tokenizer)`` of a causal LM in eval mode on ``device``, shared within a process.

    Args:
        model: ``None`` or ``"embedded"`` (the packaged Gemma 3 270M), a path to a ``.gguf``
            file (dequantised once into the cache, see :mod:`fwm_gym.predict.llm.embedded`), or
            a Hugging Face model id or local folder (``AutoModelForCausalLM.from_pretrained``).
        device: ``"auto"`` (CUDA when available, else the CPU), ``"cpu"``, ``"cuda:0"``, ...
        dtype: ``"auto"`` (:func:`~fwm_gym.predict.llm.embedded.resolve_dtype`: bf16 on a GPU or
            on a CPU with native bf16, else fp32), ``"bfloat16"``, ``"float32"``, or
            ``"float16"`` (GPUs only).
    """
    from fwm_gym.predict.llm.embedded import resolve_dtype

    kind, ref = model_source(model)
    where = resolve_device(device)
    return _load(kind, ref, where, resolve_dtype(dtype, where))


@functools.lru_cache(maxsize=4)
def _load(kind: str, ref: str, device: str, dtype: str):
    from transformers import AutoModelForCausalLM, AutoTokenizer

    from fwm_gym.predict.llm import embedded

    t = time.perf_counter()
    if kind == "pretrained":
        tokenizer = AutoTokenizer.from_pretrained(ref)
        model = AutoModelForCausalLM.from_pretrained(ref, dtype=getattr(torch, dtype))
    else:
        folder = embedded.embedded_model_dir() if kind == "embedded" else embedded.gguf_model_dir(ref)
        gguf = None if kind == "embedded" else Path(ref)
        # The process that dequantises the GGUF keeps what it built instead of reading it back
        # (the tokenizer, and the fp32 model; a narrower dtype is loaded from its own copy, as
        # casting in memory would also cast buffers that from_pretrained keeps in fp32).
        built = embedded.ensure_cache(folder, gguf)
        tokenizer = built[1] if built is not None else AutoTokenizer.from_pretrained(folder)
        if built is not None and dtype == "float32":
            model = built[0]
        else:
            built = None  # an unused fp32 model goes before the narrower copy is read (peak memory)
            model = AutoModelForCausalLM.from_pretrained(embedded.ensure_weights(folder, gguf, dtype), dtype=getattr(torch, dtype))
    if device != "cpu":
        model = model.to(device)
    model.eval()
    name = "the embedded Gemma 3 270M" if kind == "embedded" else ref
    logger.info("Loaded %s (%s) on %s in %s in %.1f s", name, type(model).__name__, device, dtype, time.perf_counter() - t)
    return model, tokenizer


def load_embedded(dtype: str = "auto"):
    """``(model, tokenizer)`` of the embedded Gemma 3 270M on the CPU, shared within a process.

    Args:
        dtype: ``"auto"`` (default: bf16 where the CPU multiplies bf16 natively, else fp32;
            :func:`~fwm_gym.predict.llm.embedded.resolve_dtype`), ``"bfloat16"`` or ``"float32"``. The two dtypes can
            round a borderline digit differently, so greedy answers may differ between them.
    """
    return load_model(None, "cpu", dtype)
