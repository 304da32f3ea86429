"""``fwm-gym finetune``: a LoRA adapter for the LLM world model, trained on collected sequences.

The training text is the LLM predictor's own prompt (:class:`~fwm_gym.predict.llm.predictor.LLMPredictor`,
the mode chosen) for windows of real sequences recorded by ``fwm-gym collect``, segmented with
the world's colour segmenter into the coverage-weighted centroids the predictor sees
(:class:`~fwm_gym.pipeline.perception.Perception`; the centroids ``collect`` recorded, where the shards
hold them, else segmented here from the frames). One forward pass over a window teaches all its
steps (teacher forcing), as the backend would decode them (:mod:`fwm_gym.training.finetune_text`); the
loss is the answer characters' cross-entropy through the numbers-only head
(:mod:`fwm_gym.training.finetune_train`).

Sequences are split into training and held-out validation sequences. The default is 3 epochs
(the comparison of epoch counts is in the lab pages of the docs). Training stops early when the
validation loss has not improved for ``patience`` evaluations, and the best adapter is kept.
The adapter folder holds peft's files and a manifest (:mod:`fwm_gym.predict.llm.adapter`) that
the backend checks when it loads the adapter (``predictor_kwargs={"adapter": "adapters/cartpole"}``).

Example (command line)::

    fwm-gym collect --world cartpole --sequences 200 --out data/cartpole
    fwm-gym finetune --data data/cartpole --out adapters/cartpole
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from fwm_gym.data.dataset import load_dataset
from fwm_gym.predict.llm.canonical import NoModel as _NoModel  # noqa: F401
from fwm_gym.predict.llm.canonical import canonical_prompt
from fwm_gym.predict.llm.canonical import prompt_writer as _prompt_writer  # noqa: F401
from fwm_gym.predict.llm.modes import DEFAULT_MODE, MODES
from fwm_gym.training.finetune_text import Chunk, build_chunks, dataset_sequence_latents

# _Loss, _NoModel and _prompt_writer: imported from here (by the tests) before the module was split.
from fwm_gym.training.finetune_train import (
    TARGET_MODULES,
    FinetuneResult,
    Settings,
    _Loss,  # noqa: F401
    train,
)
from fwm_gym.world.worlds import get_world

__all__ = ["TARGET_MODULES", "Chunk", "FinetuneResult", "build_chunks", "canonical_prompt", "dataset_sequence_latents", "finetune"]


def finetune(
    data: str | Path,
    out: str | Path,
    *,
    epochs: int = 3,
    rank: int = 8,
    lr: float = 3e-4,
    m: int | None = None,
    mode: str = DEFAULT_MODE,
    seed: int = 0,
    val_frac: float = 0.1,
    patience: int = 2,
    batch: int = 4,
    eval_every: int = 0,
    max_frames: int | None = None,
    max_sequences: int | None = None,
    device: str = "auto",
    dtype: str = "auto",
    threads: int | None = None,
    model: Any = None,
    tokenizer: Any = None,
    progress: bool = True,
) -> FinetuneResult:
    """Train a LoRA adapter of the LLM world model on a collected dataset and save it.

    Args:
        data: a ``fwm-gym collect`` folder.
        out: the adapter folder (created; its adapter files are replaced).
        epochs: passes over the training sequences (the first takes each sequence whole, every
            later one a window of each with a random start).
        rank: LoRA rank (``alpha = 2 * rank``).
        lr: AdamW learning rate.
        m: reset frames of a window (default: the world spec's ``history``).
        mode: the prompt mode the adapter serves (:data:`~fwm_gym.predict.llm.modes.MODES`).
        seed: the split, the window starts and the LoRA initialisation.
        val_frac: share of the sequences held out for validation (at least one when > 0).
        patience: evaluations without a better validation loss before stopping (0: never).
        batch: windows per optimiser step.
        eval_every: optimiser steps between evaluations (0: at the end of each epoch).
        max_frames: frames per window at most (default: the whole rest of the sequence).
        max_sequences: use only the first sequences of the dataset.
        device: ``"auto"`` (CUDA when available, else the CPU), ``"cpu"``, ``"cuda"``, ...
        dtype: ``"auto"``, ``"bfloat16"`` or ``"float32"`` (of the frozen base weights; the
            LoRA weights train in float32).
        threads: torch intra-op threads (default: torch's; on a CPU shared with other work, 1
            wastes the least: two threads wait for each other whenever one is descheduled).
        model, tokenizer: a causal LM to adapt instead of the embedded model (tests use tiny ones).
        progress: show a progress bar.
    """
    try:
        import peft  # noqa: F401  (checked before any work)
    except ImportError as exc:
        raise ImportError('fwm-gym finetune needs peft: pip install "fwm-gym[finetune]"') from exc
    import torch

    _check(mode, epochs, rank, lr, patience, batch, eval_every, val_frac, model, tokenizer)
    data_path, out = Path(data), Path(out)
    dataset = load_dataset(data_path, frames=False)  # the frames only where no latents were recorded
    world = get_world(dataset.config["world"])
    spec = world.world_spec
    m = spec.history if m is None else int(m)
    if m < 1:
        raise ValueError(f"Expected m >= 1, got {m}")
    n_seq = len(dataset) if max_sequences is None else min(len(dataset), int(max_sequences))
    if n_seq < 1:
        raise ValueError(f"Expected at least one sequence, got {n_seq}")
    if dataset.actions.shape[1] <= m:
        raise ValueError(f"The dataset's sequences have {dataset.actions.shape[1]} frames; a window needs more than m={m}")
    if max_frames is not None and max_frames <= m:
        raise ValueError(f"Expected max_frames > m={m}, got {max_frames}")

    settings = Settings(m, n_seq, epochs, rank, lr, mode, seed, val_frac, patience, batch, eval_every, max_frames)
    previous = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(int(threads))
    try:
        return train(dataset, data_path, out, world, settings, device, dtype, model, tokenizer, progress)
    finally:
        torch.set_num_threads(previous)


def _check(
    mode: str, epochs: int, rank: int, lr: float, patience: int, batch: int, eval_every: int, val_frac: float, model: Any, tokenizer: Any
) -> None:
    """Refuse the arguments of :func:`finetune` that need no dataset to be wrong."""
    if mode not in MODES:
        raise ValueError(f"Expected a prompt mode in {sorted(MODES)}, got {mode!r}")
    if epochs < 1 or rank < 1 or batch < 1 or not lr > 0 or patience < 0 or eval_every < 0:
        raise ValueError(
            f"Expected epochs, rank, batch >= 1, lr > 0, patience, eval_every >= 0; got {epochs}, {rank}, {batch}, {lr}, {patience}, {eval_every}"
        )
    if not 0 <= val_frac < 1:
        raise ValueError(f"Expected val_frac in [0, 1), got {val_frac}")
    if (model is None) != (tokenizer is None):
        raise ValueError("Expected both a model and its tokenizer, or neither (the embedded model)")
