"""Surrogate dynamics P: the protocol, the guard, the kinematic and learned predictors, the LLM.

``base`` (the protocol), ``guard`` (bounds, masking, counted fallback for every predictor),
``kinematic`` (frozen, constant velocity / acceleration), ``learned`` (MLP / LSTM baselines),
``llm/`` (the LLM world model and its backends), ``knn`` (nearest real transitions of an
experience bank). :func:`make_predictor` builds one by name.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from fwm_gym.predict.base import BasePredictor, Prediction, PredictionRequest, Predictor
from fwm_gym.predict.guard import guarded
from fwm_gym.predict.kinematic import KINDS, KinematicPredictor, constant_acceleration, constant_velocity, frozen
from fwm_gym.predict.llm import BackendError, LLMBackend, LLMPredictor, SamplingConfig
from fwm_gym.predict.llm.modes import DEFAULT_MODE, MODES, get_mode
from fwm_gym.world.spec import WorldSpec

__all__ = [
    "Prediction",
    "PredictionRequest",
    "Predictor",
    "BasePredictor",
    "guarded",
    "KinematicPredictor",
    "frozen",
    "constant_velocity",
    "constant_acceleration",
    "LLMBackend",
    "BackendError",
    "LLMPredictor",
    "SamplingConfig",
    "PREDICTORS",
    "LLM_PREDICTORS",
    "WEIGHTS_KINDS",
    "make_predictor",
]

WEIGHTS_KINDS = ("pretrained", "pretrained-sampled", "pretrained-experts")
"""The kinds whose name may carry their weights (``KIND:PATH``; without: the shipped ones)."""
PREDICTORS = ("llm", *(f"llm-{mode}" for mode in MODES), "llamacpp", "http", *KINDS, "knn", *WEIGHTS_KINDS)


def make_predictor(name: str, spec: WorldSpec, **kwargs: Any) -> Predictor:
    """A predictor by name, with JSON-safe keyword arguments.

    * ``"llm"`` — a causal LM on ``transformers``, loaded on first use. Keywords: ``model``
      (default: the embedded Gemma 3 270M; or a Hugging Face id, a local folder, a ``.gguf``
      file), ``device`` (``"auto"``: CUDA when available, else the CPU), ``dtype`` (``"auto"``:
      bf16 on a GPU or where the CPU has native bf16, else ``"float32"``), ``threads``, ``sampling`` (dict of :class:`SamplingConfig` fields), ``decoding``
      (``"constrained"`` or ``"free"``), ``max_resamples``, ``max_context_steps``,
      ``prefix_cache``, ``restricted_head``, ``speculate``, ``mode`` (``"smooth-velocity"``, the
      default; ``"absolute"``, the paper's lines; ``"velocity"``; ``"acceleration"``: see
      :mod:`fwm_gym.predict.llm.modes`) and
      ``samples`` (answers per step, the median used). ``"llm-<mode>"`` names a mode directly.
      ``adapter`` (a ``fwm-gym finetune`` folder) merges a LoRA adapter trained for this world
      and mode (:mod:`fwm_gym.predict.llm.adapter`).
      ``experience`` (a ``fwm-gym collect`` folder or an
      :class:`~fwm_gym.data.experience.ExperienceBank`) writes the nearest real transitions into the
      prompt as worked examples; ``examples``, ``example_lines``, ``example_order``,
      ``refresh`` tune them (:class:`~fwm_gym.predict.llm.predictor.LLMPredictor`).
    * ``"llamacpp"`` — the embedded GGUF on llama.cpp (optional extra ``llamacpp``). Keywords:
      ``model_path``, ``n_ctx``, ``threads``, and the predictor's ``sampling``, ``decoding``,
      ``max_resamples``, ``max_context_steps``, ``on_backend_error``.
    * ``"http"`` — an OpenAI-compatible server (llama.cpp's and vLLM's constrain the numbers;
      others: free decoding, parsed). Keywords: ``base_url`` (required), ``model``,
      ``api_key_env``, ``timeout_s``, ``retries``, ``backoff_s``, ``max_backoff_s``,
      ``max_retry_after_s``, ``max_concurrency``, ``server``, ``api`` (``"chat"`` for
      chat-only servers), ``constrain``, ``cache_prompt``, ``system_prompt``, and the
      predictor's ``sampling``, ``decoding``, ``max_resamples``, ``max_context_steps``,
      ``on_backend_error``.
    * ``"frozen"``, ``"constant-velocity"``, ``"constant-acceleration"``, ``"linear-fit"``,
      ``"quadratic-fit"`` (least-squares fits over the last frames) — no keywords.
    * ``"pretrained"`` or ``"pretrained:PATH"`` — the foundation dynamics model pretrained on a
      universe of simulated object worlds (:class:`~fwm_gym.predict.pretrained.PretrainedPredictor`;
      default: the shipped weights, or a ``fwm-gym pretrain`` / ``finetune`` file);
      ``"pretrained-sampled"`` draws each answer from its predicted distribution. Keywords:
      ``weights`` (unless in the name), ``sample``, ``threads``, ``cache``.
    * ``"pretrained-experts"`` or ``"pretrained-experts:FOLDER"`` — one pretrained model per
      kind of scene, the expert chosen per episode from the reset rows by a classifier of the
      template (:class:`~fwm_gym.predict.experts.ExpertsPredictor`; default: the shipped
      experts). Keywords as ``"pretrained"``'s, ``likelihood`` (the weight of the experts'
      own likelihood of the rows beside it), ``confidence`` and ``universal`` (below that
      probability of its choice, an episode goes to the universal model). ``"pretrained:TEMPLATE"`` (e.g.
      ``"pretrained:cartpole"``) is one shipped expert, for a user who knows the kind of world.
    * ``"knn"`` or ``"knn:PATH"`` — the mean next motion of the nearest real transitions of an
      experience bank (:class:`~fwm_gym.predict.knn.KNNPredictor`). Keywords: ``experience``
      (the folder, unless in the name), ``k``, ``target``.
    """
    family = name.split(":")[0]
    if family == "knn" or family in WEIGHTS_KINDS:
        return (_knn if family == "knn" else _pretrained)(name, spec, dict(kwargs))
    if name.startswith("llm-"):  # llm-velocity: the embedded LLM in that prompt mode
        return make_predictor("llm", spec, **{"mode": name[len("llm-") :], **kwargs})
    if name in KINDS:
        if kwargs:
            raise ValueError(f"The {name} predictor takes no arguments, got {sorted(kwargs)}")
        return KinematicPredictor(name)
    if name in _LLM_BUILDERS:
        return _LLM_BUILDERS[name](spec, dict(kwargs))
    raise ValueError(f"Unknown predictor {name!r}; known: {list(PREDICTORS)}, and 'knn:DATA', 'pretrained:WEIGHTS' with a path")


def _knn(name: str, spec: WorldSpec, kwargs: dict[str, Any]) -> Predictor:
    """``knn`` or ``knn:PATH``."""
    from fwm_gym.predict.knn import KNNPredictor

    path = name[len("knn:") :] or kwargs.pop("experience", None)
    if name != "knn" and "experience" in kwargs:
        raise ValueError(f"Give the knn predictor's experience once: in the name {name!r} or as experience=, not both")
    if not path:
        raise ValueError("The knn predictor needs an experience bank: 'knn:DATA' or predictor_kwargs={'experience': DATA} (a fwm-gym collect folder)")
    unknown = set(kwargs) - {"k", "target"}
    if unknown:
        raise ValueError(f"The knn predictor takes k and target, got {sorted(unknown)}")
    return KNNPredictor(path, spec=spec, **kwargs)


def _pretrained(name: str, spec: WorldSpec, kwargs: dict[str, Any]) -> Predictor:
    """``pretrained``, ``pretrained-sampled``, either with ``:PATH`` or ``:TEMPLATE``; ``pretrained-experts[:FOLDER]``."""
    from fwm_gym.predict.experts import ExpertsPredictor, shipped_experts
    from fwm_gym.predict.pretrained import PretrainedPredictor

    kind, _, path = name.partition(":")
    if path and "weights" in kwargs:
        raise ValueError(f"Give the pretrained predictor's weights once: in the name {name!r} or as weights=, not both")
    extra = ["likelihood", "confidence", "universal", "evidence"] if kind == "pretrained-experts" else []
    unknown = set(kwargs) - {"weights", "sample", "threads", "cache", *extra}
    if unknown:
        raise ValueError(
            f"The {kind} predictor takes weights, sample, threads, cache{', ' + ', '.join(extra) if extra else ''}, got {sorted(unknown)}"
        )
    if kind == "pretrained-sampled":
        kwargs["sample"] = True
    if path and kind != "pretrained-experts" and not Path(path).suffix and (shipped_experts() / f"{path}.pt").is_file():
        path = str(shipped_experts() / f"{path}.pt")  # pretrained:cartpole, one shipped expert by its template's name
    if path:
        kwargs["weights"] = path
    return (ExpertsPredictor if kind == "pretrained-experts" else PretrainedPredictor)(spec, **kwargs)


def _llm(spec: WorldSpec, kwargs: dict[str, Any]) -> Predictor:
    """``llm``: a causal LM on transformers, loaded on first use."""
    from fwm_gym.predict.llm.transformers_backend import TransformersBackend

    get_mode(kwargs.get("mode", DEFAULT_MODE))  # a bad mode is refused before the model loads
    backend_keys = ("model", "device", "dtype", "threads", "prefix_cache", "restricted_head", "speculate")
    backend_kwargs = {k: kwargs.pop(k) for k in backend_keys if k in kwargs}
    adapter = kwargs.pop("adapter", None)
    if adapter is not None:  # a LoRA adapter (fwm-gym finetune) for this world and mode
        from fwm_gym.predict.llm.adapter import expected_fields

        backend_kwargs.update(adapter=adapter, adapter_expect=expected_fields(spec, kwargs.get("mode", DEFAULT_MODE)))
    if isinstance(kwargs.get("experience"), (str, Path)):  # a bad folder is refused before the model loads
        from fwm_gym.data.experience import ExperienceBank

        kwargs["experience"] = ExperienceBank.from_dataset(kwargs["experience"], spec)
    lazy = TransformersBackend.from_pretrained(**backend_kwargs)  # the model loads on first use (fork-safe construction)
    return LLMPredictor(spec, lazy, sampling=kwargs.pop("sampling", None), **kwargs)  # None / a dict: the mode's defaults


def _llamacpp(spec: WorldSpec, kwargs: dict[str, Any]) -> Predictor:
    """``llamacpp``: the embedded GGUF on llama.cpp."""
    from fwm_gym.predict.llm.llamacpp_backend import LlamaCppBackend

    backend = LlamaCppBackend(**{k: kwargs.pop(k) for k in ("model_path", "n_ctx", "threads") if k in kwargs})
    return LLMPredictor(spec, backend, sampling=kwargs.pop("sampling", None), **kwargs)


def _http(spec: WorldSpec, kwargs: dict[str, Any]) -> Predictor:
    """``http``: an OpenAI-compatible server."""
    from fwm_gym.predict.llm.http_backend import HTTPBackend

    if "base_url" not in kwargs:
        raise ValueError("The http predictor needs base_url, e.g. 'http://127.0.0.1:8000/v1'")
    keys: tuple[str, ...] = ("base_url", "model", "api_key_env", "timeout_s", "retries", "backoff_s", "max_backoff_s", "max_retry_after_s")
    keys += ("max_concurrency", "server", "api", "constrain", "cache_prompt", "system_prompt")
    keys += ("deadline_s", "max_response_bytes", "breaker_failures", "breaker_cooldown_s")
    http = HTTPBackend(**{k: kwargs.pop(k) for k in keys if k in kwargs})
    kwargs.setdefault("decoding", "constrained" if http.supports_constrained else "free")  # the server's own grammar where it has one
    return LLMPredictor(spec, http, sampling=kwargs.pop("sampling", None), **kwargs)


_LLM_BUILDERS = {"llm": _llm, "llamacpp": _llamacpp, "http": _http}
"""The LLM predictors' builders by name (each takes a spec and a copy of the keywords)."""

LLM_PREDICTORS = ("llm", *(f"llm-{mode}" for mode in MODES), "llamacpp", "http")
"""The names of :data:`PREDICTORS` that decode with an LLM (and so take ``sampling``)."""
