"""The grid's predictors by command-line name: built, told apart on resume, and batched.

A name is a :func:`~fwm_gym.predict.make_predictor` name (``llm``, ``llm-MODE``, ``llamacpp``,
``http``, ``constant-velocity``, ``knn:DATA``, ``pretrained[:WEIGHTS]`` ...), a trained centroid
baseline ``mlp:PATH`` / ``lstm:PATH`` (``{m}`` in PATH: one model per ``m``), or ``vae:PATH``
(the VAE + MDN-LSTM frame world model). The LLM backends get the grid's predictor keyword
arguments and a smaller batch (their KV cache grows with the rows).
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from fwm_gym.experiments.rollout import BATCH
from fwm_gym.world.worlds import World, get_world

__all__ = ["LLM_BATCH", "cell_cost", "is_llm", "llm_kwargs", "per_m", "predictor_fingerprint", "resolve_predictor", "rows_per_call"]

LLM_BATCH = 16  # rows per batched predict call of the LLM backends


def resolve_predictor(name: str, world: str | World, m: int, **kwargs: Any) -> Any:
    """A predictor from its command-line name.

    ``"llm"``, ``"llamacpp"``, ``"constant-velocity"``, ``"mlp:PATH"`` / ``"lstm:PATH"`` (a
    trained baseline; ``{m}`` in PATH is replaced by the history length), or ``"vae:PATH"``
    (the VAE + MDN-LSTM world model with its CNN safety evaluator). A baseline trained for
    another world or ``m`` is a ``ValueError``.
    """
    from fwm_gym.predict import WEIGHTS_KINDS, make_predictor
    from fwm_gym.predict.learned import load_baseline

    kind, _, path = name.partition(":")
    if kind == "vae":
        from fwm_gym.experiments.world_model import load_world_model

        if not path:
            raise ValueError(
                "The VAE + MDN-LSTM baseline needs trained weights: 'vae:PATH'; train them with: fwm-gym train --kind vae --data DATA --m 1 --out PATH"
            )
        return load_world_model(path, world=get_world(world).name)
    if kind in ("mlp", "lstm"):
        if not path:
            raise ValueError(
                f"The {kind} baseline needs trained weights: '{kind}:PATH'; train them with: fwm-gym train --kind {kind} --data DATA --m {m} --out PATH"
            )
        return load_baseline(path.format(m=m), world=get_world(world).name, m=m, kind=kind)
    keep_path = kind == "knn" or kind in WEIGHTS_KINDS  # knn:DATA, pretrained:WEIGHTS, pretrained-experts:FOLDER keep their path
    return make_predictor(name if keep_path else kind, get_world(world).world_spec, **kwargs)


def per_m(name: str) -> bool:
    """Whether a predictor name is one model per ``m`` (the trained centroid baselines)."""
    return name.split(":")[0] in ("mlp", "lstm")


def is_llm(name: str) -> bool:
    """Whether a predictor name is an LLM backend (takes ``predictor_kwargs``, the LLM batch)."""
    return name.startswith(("llm", "llamacpp", "http"))


def file_digest(path: Path) -> str:
    """sha256 of a file; of a folder (a ``knn:DATA`` dataset), of its files' names, sizes and
    modification times; ``""`` where nothing is there."""
    h = hashlib.sha256()
    if path.is_file():
        with path.open("rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
    elif path.is_dir():
        for file in sorted(p for p in path.rglob("*") if p.is_file()):
            st = file.stat()
            h.update(f"{file.relative_to(path)}:{st.st_size}:{st.st_mtime_ns};".encode())
    else:
        return ""
    return h.hexdigest()


def predictor_fingerprint(name: str, m: int, kwargs: Mapping[str, Any] | None = None) -> str:
    """What else than its name identifies a predictor's cells on resume: a hash of its keyword
    arguments (JSON, sorted keys) and of its model file (``mlp:PATH`` ..., ``{m}`` filled in)."""
    args = hashlib.sha256(json.dumps(dict(kwargs or {}), sort_keys=True, default=str).encode()).hexdigest()[:16]
    _, _, path = name.partition(":")
    model = file_digest(Path(path.format(m=m) if per_m(name) else path))[:16] if path else ""
    return f"kwargs:{args} model:{model}"


def llm_kwargs(pname: str, predictor_kwargs: Mapping[str, Any] | None) -> dict[str, Any]:
    """The keyword arguments a predictor gets: ``predictor_kwargs`` for the LLM backends only."""
    return dict(predictor_kwargs or {}) if is_llm(pname) else {}


def rows_per_call(pname: str, batch: int | None) -> int:
    """Sequences stepped together: ``batch``, or the LLM's or the others' default."""
    return batch or (LLM_BATCH if is_llm(pname) else BATCH)


def cell_cost(pname: str, horizon: int, sequences: int) -> float:
    """A rough cost of a cell (seq-steps; an LLM step costs about 10 of the others' here)."""
    return sequences * horizon * (10.0 if is_llm(pname) else 1.0)
