"""``fwm-gym finetune``: a LoRA adapter for the LLM world model, trained on collected sequences.

The training text is the LLM predictor's own prompt (:class:`~fwm_gym.predict.llm.predictor.LLMPredictor`,
the mode chosen) for windows of real sequences recorded by ``fwm-gym collect``, segmented with
the world's colour segmenter into the coverage-weighted centroids the predictor sees
(:class:`~fwm_gym.perception.Perception`; the centroids ``collect`` recorded, where the shards
hold them, else segmented here from the frames). A window of ``m`` reset frames and ``K`` more frames
is the prompt of its last imagined step followed by that step's answer; since the prompt only
grows a line a step, every earlier step's prompt and answer are prefixes of it, token for token
(checked: where one is not, the window is split into another forward pass, counted as
``breaks``). One forward pass over a window so teaches all its ``K`` steps (teacher forcing), as
the backend would decode them: the prompt tokenised with the first template piece, each number
one character token at a time, the next piece encoded alone.

The loss is the cross-entropy of each answer character, over the characters the number grammar
allows there (what constrained decoding draws from), computed through the numbers-only head:
the final hidden states at the answer positions times the 12 rows of the output embedding of
``0123456789.-``. The 262k-row vocabulary head is never computed. The prompt's own tokens
carry no loss.

Sequences are split into training and held-out validation sequences. The first epoch takes each
training sequence whole; every later one takes one window of each with a random start (an
episode may start anywhere in a recording); validation takes each held-out sequence whole. The
default is 3 epochs: on the cart pole's tuning starts it scored 0.55x constant velocity at k = 10
against 0.70x for one epoch, and 0.45x against 0.83x on fresh starts (``docs/results.md``).
Training stops early when the validation loss has not improved for ``patience`` evaluations,
and the best adapter is kept. The adapter folder holds
peft's files and a manifest (:mod:`fwm_gym.predict.llm.adapter`) that the backend checks when it
loads the adapter (``predictor_kwargs={"adapter": "adapters/cartpole"}``).

Example (command line)::

    fwm-gym collect --world cartpole --sequences 200 --out data/cartpole
    fwm-gym finetune --data data/cartpole --out adapters/cartpole
    python -m fwm_gym.finetune --data data/cartpole --out adapters/cartpole   # the same
"""

from __future__ import annotations

import argparse
import copy
import hashlib
import json
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fwm_gym.predict.llm.adapter import MANIFEST, NUMBER_CHARS, model_fingerprint, prompt_fingerprint, spec_fingerprint
from fwm_gym.predict.llm.modes import DEFAULT_MODE, MODES
from fwm_gym.spec import WorldSpec

__all__ = ["Chunk", "FinetuneResult", "add_arguments", "build_chunks", "canonical_prompt", "finetune", "run", "TARGET_MODULES"]

TARGET_MODULES = ("q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj")
"""The decoder's linear layers that get LoRA matrices (the embedding and its tied head do not)."""


@dataclass
class Chunk:
    """One forward pass of training text and its answer characters.

    Attributes:
        ids: the token ids.
        positions: for each answer character, the index of the hidden state that draws it.
        targets: each answer character's row in :data:`~fwm_gym.predict.llm.adapter.NUMBER_CHARS`.
        allowed: ``(len(targets), 12)`` bool, the characters the grammar allows there.
        sequence: the dataset sequence it comes from.
        steps: imagined steps it teaches.
    """

    ids: list[int]
    positions: list[int] = field(default_factory=list)
    targets: list[int] = field(default_factory=list)
    allowed: list[list[bool]] = field(default_factory=list)
    sequence: int = 0
    steps: int = 0


class _NoModel:
    """A backend that is never asked: the predictor here only writes prompts."""

    supports_constrained = True
    deterministic = True
    batched = False

    def reset(self, slot: int, seed: int | None) -> None:
        return None


def _prompt_writer(spec: WorldSpec, mode: str) -> Any:
    from fwm_gym.predict.llm.predictor import LLMPredictor

    return LLMPredictor(spec, _NoModel(), mode=mode)  # type: ignore[arg-type]


def _ask(writer: Any, spec: WorldSpec, history: np.ndarray, actions: Sequence[Any], m: int) -> tuple[Any, str]:
    """The predictor's prompt format and prompt for one imagined step (its own code path)."""
    from fwm_gym.predict.base import PredictionRequest

    req = PredictionRequest.for_world(spec, history, list(actions), observed=m)
    fmt, prompt, _draft = writer._prepare(req)
    return fmt, prompt


def canonical_prompt(spec: WorldSpec, mode: str) -> str:
    """The predictor's prompt in ``mode`` for a fixed synthetic history (every object moving
    half a pixel a frame from the frame's centre, actions alternating), with the answer
    template: its checksum identifies the prompt format an adapter was trained on."""
    h, w = spec.frame_size
    m = max(3, spec.history)
    n = len(spec.object_names)
    history = np.array([[[w / 2 + 0.5 * t + i, h / 2 - 0.25 * t] for i in range(n)] for t in range(m)])
    fmt, prompt = _ask(_prompt_writer(spec, mode), spec, history, [t % 2 for t in range(m)], m)
    return prompt + "#".join(fmt.pieces()) + "#"


def build_chunks(
    spec: WorldSpec,
    tokenizer: Any,
    xy: np.ndarray,
    actions: Sequence[Any],
    m: int,
    mode: str,
    start: int = 0,
    stop: int | None = None,
    sequence: int = 0,
) -> tuple[list[Chunk], int]:
    """The training text of one window: frames ``start .. stop - 1`` of a sequence, the first
    ``m`` of them the reset frames, every later one an answer.

    Args:
        spec: the world.
        tokenizer: the model's tokenizer (every character of ``0123456789.-`` one token).
        xy: ``(T, n, 2)`` centroids of the sequence.
        actions: its ``T`` actions (``actions[t]`` taken at frame ``t``).
        m: reset frames.
        mode: the prompt mode.
        start, stop: the window (default: to the end).
        sequence: its index, kept in the chunks.

    Returns:
        ``(chunks, breaks)``: usually one chunk; ``breaks`` counts the steps whose prompt was
        not the previous step's prompt and answer token for token (each starts a new chunk).
    """
    from fwm_gym.predict.llm.prompt import format_number

    stop = len(xy) if stop is None else stop
    if stop - start <= m:
        raise ValueError(f"Expected a window of more than m={m} frames, got frames {start}..{stop - 1}")
    writer = _prompt_writer(spec, mode)
    char_row = {c: i for i, c in enumerate(NUMBER_CHARS)}
    char_ids = [_single(tokenizer, c) for c in NUMBER_CHARS]
    pieces_cache: dict[str, list[int]] = {}
    names = list(spec.object_names)
    chunks: list[Chunk] = []
    breaks = 0
    current: Chunk | None = None
    for j in range(start + m, stop):
        history, acts = xy[start:j], actions[start:j]
        fmt, prompt = _ask(writer, spec, history, acts, m)
        pieces = fmt.pieces()
        ids = tokenizer(prompt + pieces[0]).input_ids
        if current is not None and ids[: len(current.ids)] == current.ids:
            current.ids.extend(ids[len(current.ids) :])
        else:
            if current is not None:
                breaks += 1
            current = Chunk(list(ids), sequence=sequence)
            chunks.append(current)
        values = writer.mode.values(xy[start : j + 1], m)[-1] + writer.mode.offset
        for i, f in enumerate(fmt.fields):
            text = format_number(float(values[names.index(f.obj), f.index]), fmt.decimals)
            for k, ch in enumerate(text):
                allowed = fmt.grammar.allowed(text[:k])
                if ch not in allowed:
                    raise ValueError(f"The number {text!r} does not fit the prompt grammar {fmt.grammar.pattern} (sequence {sequence}, frame {j})")
                current.positions.append(len(current.ids) - 1)
                current.targets.append(char_row[ch])
                current.allowed.append([c in allowed for c in NUMBER_CHARS])
                current.ids.append(char_ids[char_row[ch]])
            if i + 1 < len(pieces):
                piece = pieces[i + 1]
                if piece not in pieces_cache:
                    pieces_cache[piece] = tokenizer(piece, add_special_tokens=False).input_ids
                current.ids.extend(pieces_cache[piece])
        current.steps += 1
    return chunks, breaks


def _single(tokenizer: Any, ch: str) -> int:
    ids = tokenizer(ch, add_special_tokens=False).input_ids
    if len(ids) != 1:
        raise ValueError(f"Expected {ch!r} to be a single token of this tokenizer, got ids {ids}")
    return int(ids[0])


def _data_checksum(path: Path) -> str:
    """sha256 of the dataset's manifest (its settings and every shard's checksum)."""
    return hashlib.sha256((path / "manifest.json").read_bytes()).hexdigest()


def sequence_latents(data: Any, spec: WorldSpec) -> tuple[list[np.ndarray | None], int]:
    """The ``(T, n, 2)`` centroids of each sequence as the predictor sees them (colour
    segmentation, coverage-weighted centroids, a hidden object backfilled from its next
    position), ``None`` where an object is missing in the last frame; and the backfill count.

    A dataset that recorded its ``latents`` (``fwm-gym collect``, same segmentation) is not
    segmented again: there an object hidden after it was seen keeps its previous position (as
    recorded, not counted), and one hidden from the start takes its first visible position
    (counted); an object never seen leaves ``None``."""
    out: list[np.ndarray | None] = []
    backfilled = 0
    recorded = getattr(data, "latents", None)
    if recorded is not None:
        for z in recorded:
            z = np.array(z, float)
            seen = np.isfinite(z).all(axis=2)  # (T, n)
            if not seen.any(axis=0).all():
                out.append(None)
                continue
            first = seen.argmax(axis=0)
            for j, t in enumerate(first):
                z[:t, j] = z[t, j]
                backfilled += int(t)
            out.append(z)
        return out, backfilled
    from fwm_gym.perception import Perception
    from fwm_gym.segment import ColorSegmenter

    eye = Perception(spec, ColorSegmenter.from_spec(spec))
    for frames in data.frames:
        try:
            xy, b = eye.latents(eye.segment(list(frames)))
        except ValueError:
            out.append(None)
            continue
        out.append(xy)
        backfilled += b
    return out, backfilled


@dataclass
class FinetuneResult:
    """What :func:`finetune` did.

    Attributes:
        out: the adapter folder.
        manifest: the manifest written there.
        history: one record per evaluation (step, epoch, train and validation loss).
    """

    out: Path
    manifest: dict[str, Any]
    history: list[dict[str, Any]]


class _Loss:
    """Cross-entropy of the answer characters through the numbers-only head."""

    def __init__(self, model: Any, tokenizer: Any, device: Any):
        import torch

        self.device = device
        ids = [_single(tokenizer, c) for c in NUMBER_CHARS]
        self.head = model.get_output_embeddings().weight[ids].detach().float()
        self.softcap = getattr(model.config, "final_logit_softcapping", None)
        self.torch = torch

    def __call__(self, body: Any, chunk: Chunk) -> tuple[Any, int, int]:
        """``(summed loss, answer characters, characters whose most likely allowed draw is the
        target)`` of one chunk."""
        torch = self.torch
        ids = torch.tensor([chunk.ids], device=self.device)
        hidden = body(input_ids=ids).last_hidden_state[0]
        pos = torch.tensor(chunk.positions, device=self.device)
        logits = hidden[pos].float() @ self.head.T
        if self.softcap:
            logits = torch.tanh(logits / self.softcap) * self.softcap
        allowed = torch.tensor(chunk.allowed, device=self.device)
        logits = logits.masked_fill(~allowed, float("-inf"))
        targets = torch.tensor(chunk.targets, device=self.device)
        loss = torch.nn.functional.cross_entropy(logits, targets, reduction="sum")
        correct = int((logits.argmax(-1) == targets).sum())
        return loss, len(chunk.targets), correct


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

    from fwm_gym.experiments.data import load_dataset
    from fwm_gym.worlds import get_world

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

    previous = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(int(threads))
    try:
        return _train(
            dataset,
            data_path,
            out,
            spec,
            world,
            m,
            n_seq,
            epochs,
            rank,
            lr,
            mode,
            seed,
            val_frac,
            patience,
            batch,
            eval_every,
            max_frames,
            device,
            dtype,
            model,
            tokenizer,
            progress,
        )
    finally:
        torch.set_num_threads(previous)


def _train(
    dataset: Any,
    data_path: Path,
    out: Path,
    spec: WorldSpec,
    world: Any,
    m: int,
    n_seq: int,
    epochs: int,
    rank: int,
    lr: float,
    mode: str,
    seed: int,
    val_frac: float,
    patience: int,
    batch: int,
    eval_every: int,
    max_frames: int | None,
    device: str,
    dtype: str,
    model: Any,
    tokenizer: Any,
    progress: bool,
) -> FinetuneResult:
    """:func:`finetune` after its arguments are checked."""
    import peft
    import torch
    from tqdm.auto import tqdm

    t_setup = time.perf_counter()
    subset = _Subset(dataset, n_seq)
    latents, backfilled = sequence_latents(subset, spec)
    usable = [i for i, z in enumerate(latents) if z is not None]
    dropped = n_seq - len(usable)
    if not usable:
        raise ValueError(f"No sequence of {data_path} has every object of {spec.name} in view in its last frame")
    rng = np.random.default_rng(seed)
    order = [usable[i] for i in rng.permutation(len(usable))]
    n_val = 0 if val_frac == 0 or len(order) < 2 else max(1, round(val_frac * len(order)))
    val_ids, train_ids = sorted(order[:n_val]), sorted(order[n_val:])
    if not train_ids:
        raise ValueError(
            f"No training sequence left: val_frac={val_frac} holds out all {len(order)} usable sequences; lower val_frac or collect more"
        )

    if model is None:
        from fwm_gym.predict.llm.transformers_backend import load_model, resolve_device

        where = resolve_device(device)
        model, tokenizer = load_model(None, where, dtype)
        base_name = "embedded"
    else:
        where = str(next(model.parameters()).device)
        base_name = type(model).__name__
    fingerprint = model_fingerprint(model)
    work = copy.deepcopy(model)  # the loaded model is shared within the process: adapt a copy
    torch.manual_seed(seed)
    config = peft.LoraConfig(r=rank, lora_alpha=2 * rank, lora_dropout=0.05, target_modules=list(TARGET_MODULES))
    peft_model = peft.get_peft_model(work, config)
    body = peft_model.get_base_model().model
    loss_of = _Loss(work, tokenizer, next(work.parameters()).device)
    trainable = [p for p in peft_model.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(trainable, lr=lr, weight_decay=0.0)
    length = dataset.actions.shape[1]

    def window(i: int, start: int) -> list[Chunk]:
        stop = length if max_frames is None else min(length, start + max_frames)
        chunks, b = build_chunks(spec, tokenizer, latents[i], list(dataset.actions[i]), m, mode, start, stop, sequence=i)  # type: ignore[arg-type]
        counts["breaks"] += b
        return chunks

    counts = {"breaks": 0}
    val_chunks = [c for i in val_ids for c in window(i, 0)]
    setup_s = time.perf_counter() - t_setup

    def evaluate(chunks: list[Chunk]) -> tuple[float, float]:
        peft_model.eval()
        total, n, right = 0.0, 0, 0
        with torch.no_grad():
            for c in chunks:
                loss, k, ok = loss_of(body, c)
                total, n, right = total + float(loss), n + k, right + ok
        peft_model.train()
        return (total / n, right / n) if n else (float("nan"), float("nan"))

    history: list[dict[str, Any]] = []
    best: tuple[float, dict[str, Any] | None] = (math.inf, None)
    stale, stopped_early, step = 0, False, 0
    t0 = time.perf_counter()
    if val_chunks:
        v, acc = evaluate(val_chunks)
        history.append({"step": 0, "epoch": 0, "val_loss": v, "val_char_accuracy": acc})
        best = (v, _lora_state(peft_model))
    eval_s = time.perf_counter() - t0
    train_tokens = train_windows = 0
    train_s = 0.0
    cpu0 = time.process_time()
    peft_model.train()
    steps_per_epoch = math.ceil(len(train_ids) / batch)
    bar = tqdm(total=epochs * len(train_ids), desc=f"finetune {world.name} ({mode})", unit="window", disable=not progress)
    for epoch in range(1, epochs + 1):
        starts = {i: int(rng.integers(0, length - m)) if epoch > 1 else 0 for i in train_ids}
        perm = [train_ids[k] for k in rng.permutation(len(train_ids))]
        running, running_n = 0.0, 0
        for b0 in range(0, len(perm), batch):
            ts = time.perf_counter()
            group = [c for i in perm[b0 : b0 + batch] for c in window(i, starts[i])]
            n_chars = sum(len(c.targets) for c in group)
            optimizer.zero_grad(set_to_none=True)
            for c in group:
                loss, k, _ = loss_of(body, c)
                (loss / n_chars).backward()
                running, running_n = running + float(loss.detach()), running_n + k
                train_tokens += len(c.ids)
            optimizer.step()
            step += 1
            train_windows += len(perm[b0 : b0 + batch])
            train_s += time.perf_counter() - ts
            bar.update(len(perm[b0 : b0 + batch]))
            bar.set_postfix(loss=f"{running / max(running_n, 1):.3f}", tok_s=f"{train_tokens / max(train_s, 1e-9):.0f}")
            at_end = b0 + batch >= len(perm)
            if val_chunks and ((eval_every and step % eval_every == 0) or (not eval_every and at_end)):
                te = time.perf_counter()
                v, acc = evaluate(val_chunks)
                eval_s += time.perf_counter() - te
                history.append({"step": step, "epoch": epoch, "train_loss": running / max(running_n, 1), "val_loss": v, "val_char_accuracy": acc})
                bar.write(
                    f"step {step} (epoch {epoch}): train loss {running / max(running_n, 1):.4f}, validation loss {v:.4f}, char accuracy {acc:.3f}"
                )
                if v < best[0] - 1e-4:
                    best, stale = (v, _lora_state(peft_model)), 0
                else:
                    stale += 1
                if patience and stale >= patience:
                    stopped_early = True
                    break
        if not val_chunks:
            history.append({"step": step, "epoch": epoch, "train_loss": running / max(running_n, 1)})
        if stopped_early:
            break
    bar.close()
    cpu_s = time.process_time() - cpu0
    if best[1] is not None:
        _load_lora_state(peft_model, best[1])
    out.mkdir(parents=True, exist_ok=True)
    peft_model.save_pretrained(str(out))
    manifest = {
        "format": 1,
        "base_model": {"name": base_name, "fingerprint": fingerprint},
        "spec": {"name": spec.name, "sha256": spec_fingerprint(spec)},
        "prompt": {"mode": mode, "sha256": prompt_fingerprint(spec, mode)},
        "m": m,
        "data": {
            "path": str(data_path),
            "sha256": _data_checksum(data_path),
            "world": world.name,
            "sequences": n_seq,
            "seeds": [int(dataset.seeds[0]), int(dataset.seeds[n_seq - 1])],
            "train_sequences": len(train_ids),
            "val_sequences": len(val_ids),
            "dropped_sequences": dropped,
            "backfilled_centroids": backfilled,
        },
        "peft_version": peft.__version__,
        "lora": {"rank": rank, "alpha": 2 * rank, "dropout": 0.05, "target_modules": list(TARGET_MODULES)},
        "training": {
            "epochs": epochs,
            "epochs_run": history[-1]["epoch"] if history else 0,
            "steps": step,
            "steps_per_epoch": steps_per_epoch,
            "batch": batch,
            "lr": lr,
            "seed": seed,
            "val_frac": val_frac,
            "patience": patience,
            "max_frames": max_frames,
            "stopped_early": stopped_early,
            "best_val_loss": None if best[1] is None else best[0],
            "base_val_loss": history[0]["val_loss"] if val_chunks else None,
            "device": str(where),
            "dtype": str(next(work.parameters()).dtype).replace("torch.", ""),
            "torch_threads": torch.get_num_threads(),
            "train_windows": train_windows,
            "train_tokens": train_tokens,
            "train_s": train_s,
            "eval_s": eval_s,
            "setup_s": setup_s,
            "process_cpu_s": cpu_s,
            "tokens_per_s": train_tokens / train_s if train_s else None,
            "s_per_window": train_s / train_windows if train_windows else None,
            "prompt_breaks": counts["breaks"],
        },
        "history": history,
    }
    (out / MANIFEST).write_text(json.dumps(manifest, indent=2, sort_keys=True))
    return FinetuneResult(out, manifest, history)


class _Subset:
    """The first ``n`` sequences of a dataset (their recorded latents, or else their frames)."""

    def __init__(self, dataset: Any, n: int):
        self.frames = dataset.frames[:n]
        self.latents = None if dataset.latents is None else dataset.latents[:n]


def _lora_state(model: Any) -> dict[str, Any]:
    return {k: v.detach().clone() for k, v in model.named_parameters() if v.requires_grad}


def _load_lora_state(model: Any, state: dict[str, Any]) -> None:
    import torch

    params = dict(model.named_parameters())
    with torch.no_grad():
        for k, v in state.items():
            params[k].copy_(v)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``finetune`` subcommand's arguments."""
    parser.add_argument("--data", type=Path, required=True, help="a fwm-gym collect folder")
    parser.add_argument("--out", type=Path, required=True, help="the adapter folder")
    parser.add_argument("--epochs", type=int, default=3, help="passes over the training sequences (the first whole, later ones from random starts)")
    parser.add_argument("--rank", type=int, default=8, help="LoRA rank (alpha = 2 x rank)")
    parser.add_argument("--lr", type=float, default=3e-4, help="AdamW learning rate")
    parser.add_argument("--m", type=int, default=None, help="reset frames of a window (default: the world spec's history)")
    parser.add_argument("--mode", default=DEFAULT_MODE, choices=sorted(MODES), help="the prompt mode the adapter serves")
    parser.add_argument("--seed", type=int, default=0, help="split, window starts and LoRA initialisation")
    parser.add_argument("--val-frac", type=float, default=0.1, help="share of sequences held out for validation")
    parser.add_argument("--patience", type=int, default=2, help="evaluations without improvement before stopping (0: never)")
    parser.add_argument("--batch", type=int, default=4, help="windows per optimiser step")
    parser.add_argument("--eval-every", type=int, default=0, help="optimiser steps between evaluations (0: each epoch's end)")
    parser.add_argument("--max-frames", type=int, default=None, help="frames per window at most (default: the rest of the sequence)")
    parser.add_argument("--max-sequences", type=int, default=None, help="use only the first N sequences")
    parser.add_argument("--device", default="auto", help="auto (CUDA when available), cpu, cuda, cuda:1, ...")
    parser.add_argument("--dtype", default="auto", choices=["auto", "bfloat16", "float32"], help="of the frozen base weights")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's; 1 on a busy shared CPU)")


def run(args: argparse.Namespace) -> int:
    """Run ``fwm-gym finetune`` with parsed ``args``; the exit status."""
    from fwm_gym.cli import progress

    result = finetune(
        args.data,
        args.out,
        epochs=args.epochs,
        rank=args.rank,
        lr=args.lr,
        m=args.m,
        mode=args.mode,
        seed=args.seed,
        val_frac=args.val_frac,
        patience=args.patience,
        batch=args.batch,
        eval_every=args.eval_every,
        max_frames=args.max_frames,
        max_sequences=args.max_sequences,
        device=args.device,
        dtype=args.dtype,
        threads=args.threads,
        progress=progress(args),
    )
    t = result.manifest["training"]
    base, best = t["base_val_loss"], t["best_val_loss"]
    val = f"validation loss {base:.4f} -> {best:.4f}" if base is not None and best is not None else "no validation split"
    print(
        f"saved adapter to {result.out}: {t['steps']} steps, {t['train_windows']} windows, {val}; "
        f"{t['train_s']:.0f} s training ({t['s_per_window']:.2f} s/window, {t['tokens_per_s']:.0f} tokens/s), {t['eval_s']:.0f} s validation"
    )
    print(f'use it with predictor_kwargs={{"adapter": "{result.out}", "mode": "{args.mode}"}}')
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m fwm_gym.finetune", description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
