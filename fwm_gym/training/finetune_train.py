"""The training loop of a LoRA adapter (:func:`fwm_gym.training.finetune.finetune` after its checks).

The loss is the cross-entropy of each answer character, over the characters the number grammar
allows there (what constrained decoding draws from), computed through the numbers-only head:
the final hidden states at the answer positions times the 12 rows of the output embedding of
``0123456789.-``. The 262k-row vocabulary head is never computed; the prompt's own tokens carry
no loss. The first epoch takes each training sequence whole, every later one a window of each
with a random start; validation takes each held-out sequence whole. Training stops early when
the validation loss has not improved for ``patience`` evaluations, and the best adapter is kept.
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fwm_gym.predict.llm.adapter import MANIFEST, NUMBER_CHARS, model_fingerprint, prompt_fingerprint, spec_fingerprint
from fwm_gym.training.finetune_text import Chunk, build_chunks, dataset_sequence_latents, single_token
from fwm_gym.world.spec import WorldSpec

__all__ = ["TARGET_MODULES", "FinetuneResult", "Settings", "train"]

TARGET_MODULES = ("q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj")
"""The decoder's linear layers that get LoRA matrices (the embedding and its tied head do not)."""


@dataclass
class FinetuneResult:
    """What :func:`~fwm_gym.training.finetune.finetune` did.

    Attributes:
        out: the adapter folder.
        manifest: the manifest written there.
        history: one record per evaluation (step, epoch, train and validation loss).
    """

    out: Path
    manifest: dict[str, Any]
    history: list[dict[str, Any]]


@dataclass(frozen=True)
class Settings:
    """The checked arguments of :func:`~fwm_gym.training.finetune.finetune` that shape the training."""

    m: int
    n_seq: int
    epochs: int
    rank: int
    lr: float
    mode: str
    seed: int
    val_frac: float
    patience: int
    batch: int
    eval_every: int
    max_frames: int | None


class _Loss:
    """Cross-entropy of the answer characters through the numbers-only head."""

    def __init__(self, model: Any, tokenizer: Any, device: Any):
        import torch

        self.device = device
        ids = [single_token(tokenizer, c) for c in NUMBER_CHARS]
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


class _Subset:
    """The first ``n`` sequences of a dataset (their recorded latents, or else their frames)."""

    def __init__(self, dataset: Any, n: int):
        self.frames = dataset.frames[:n]
        self.latents = None if dataset.latents is None else dataset.latents[:n]


@dataclass
class _Split:
    """The usable sequences' centroids and their training / validation split."""

    latents: list[np.ndarray | None]
    filled: int  # centroids filled where an object was missing (fwm_gym.pipeline.perception.fill_missing)
    train_ids: list[int]
    val_ids: list[int]
    dropped: int
    rng: np.random.Generator


def _split(dataset: Any, data_path: Path, spec: WorldSpec, s: Settings) -> _Split:
    """Segment (or read) the first ``n_seq`` sequences and hold out ``val_frac`` of the usable ones."""
    latents, filled = dataset_sequence_latents(_Subset(dataset, s.n_seq), spec)
    usable = [i for i, z in enumerate(latents) if z is not None]
    if not usable:
        raise ValueError(f"No sequence of {data_path} sees every object of {spec.name} in at least one frame")
    rng = np.random.default_rng(s.seed)
    order = [usable[i] for i in rng.permutation(len(usable))]
    n_val = 0 if s.val_frac == 0 or len(order) < 2 else max(1, round(s.val_frac * len(order)))
    val_ids, train_ids = sorted(order[:n_val]), sorted(order[n_val:])
    if not train_ids:
        raise ValueError(
            f"No training sequence left: val_frac={s.val_frac} holds out all {len(order)} usable sequences; lower val_frac or collect more"
        )
    return _Split(latents, filled, train_ids, val_ids, s.n_seq - len(usable), rng)


@dataclass
class _Record:
    """What the loop measured: the evaluations, the best adapter and the timings."""

    history: list[dict[str, Any]] = field(default_factory=list)
    best_loss: float = math.inf
    best_state: dict[str, Any] | None = None
    step: int = 0
    stale: int = 0
    stopped_early: bool = False
    breaks: int = 0
    train_tokens: int = 0
    train_windows: int = 0
    train_s: float = 0.0
    eval_s: float = 0.0
    setup_s: float = 0.0
    cpu_s: float = 0.0


class _Loop:
    """One LoRA training run over the split's sequences."""

    def __init__(self, peft_model: Any, work: Any, tokenizer: Any, spec: WorldSpec, actions: np.ndarray, split: _Split, s: Settings):
        import torch

        self.torch, self.peft_model, self.tokenizer = torch, peft_model, tokenizer
        self.spec, self.actions, self.split, self.s = spec, actions, split, s
        self.body = peft_model.get_base_model().model
        self.loss_of = _Loss(work, tokenizer, next(work.parameters()).device)
        trainable = [p for p in peft_model.parameters() if p.requires_grad]
        self.optimizer = torch.optim.AdamW(trainable, lr=s.lr, weight_decay=0.0)
        self.record = _Record()

    def window(self, i: int, start: int) -> list[Chunk]:
        """The chunks of sequence ``i`` from frame ``start`` (at most ``max_frames`` frames)."""
        length = self.actions.shape[1]
        stop = length if self.s.max_frames is None else min(length, start + self.s.max_frames)
        xy = self.split.latents[i]
        assert xy is not None  # only usable sequences are split
        chunks, b = build_chunks(self.spec, self.tokenizer, xy, list(self.actions[i]), self.s.m, self.s.mode, start, stop, sequence=i)
        self.record.breaks += b
        return chunks

    def evaluate(self, chunks: list[Chunk]) -> tuple[float, float]:
        """Mean loss and character accuracy of ``chunks`` (``nan`` for none)."""
        self.peft_model.eval()
        total, n, right = 0.0, 0, 0
        with self.torch.no_grad():
            for c in chunks:
                loss, k, ok = self.loss_of(self.body, c)
                total, n, right = total + float(loss), n + k, right + ok
        self.peft_model.train()
        return (total / n, right / n) if n else (float("nan"), float("nan"))

    def validate(self, val_chunks: list[Chunk], epoch: int, train_loss: float | None, bar: Any) -> None:
        """Evaluate, keep the best adapter and count evaluations without improvement."""
        r = self.record
        te = time.perf_counter()
        v, acc = self.evaluate(val_chunks)
        r.eval_s += time.perf_counter() - te
        entry = {"step": r.step, "epoch": epoch, "val_loss": v, "val_char_accuracy": acc}
        if train_loss is None:
            r.history.append(entry)
            r.best_loss, r.best_state = v, _lora_state(self.peft_model)
            return
        r.history.append({**entry, "train_loss": train_loss})
        bar.write(f"step {r.step} (epoch {epoch}): train loss {train_loss:.4f}, validation loss {v:.4f}, char accuracy {acc:.3f}")
        if v < r.best_loss - 1e-4:
            r.best_loss, r.best_state, r.stale = v, _lora_state(self.peft_model), 0
        else:
            r.stale += 1
        r.stopped_early = bool(self.s.patience and r.stale >= self.s.patience)

    def epoch(self, epoch: int, val_chunks: list[Chunk], bar: Any) -> None:
        """One pass over the training sequences, ``batch`` windows an optimiser step."""
        s, r, rng, ids = self.s, self.record, self.split.rng, self.split.train_ids
        starts = {i: int(rng.integers(0, self.actions.shape[1] - s.m)) if epoch > 1 else 0 for i in ids}
        perm = [ids[k] for k in rng.permutation(len(ids))]
        running, running_n = 0.0, 0
        for b0 in range(0, len(perm), s.batch):
            ts = time.perf_counter()
            group = [c for i in perm[b0 : b0 + s.batch] for c in self.window(i, starts[i])]
            n_chars = sum(len(c.targets) for c in group)
            self.optimizer.zero_grad(set_to_none=True)
            for c in group:
                loss, k, _ = self.loss_of(self.body, c)
                (loss / n_chars).backward()
                running, running_n = running + float(loss.detach()), running_n + k
                r.train_tokens += len(c.ids)
            self.optimizer.step()
            r.step += 1
            r.train_windows += len(perm[b0 : b0 + s.batch])
            r.train_s += time.perf_counter() - ts
            bar.update(len(perm[b0 : b0 + s.batch]))
            bar.set_postfix(loss=f"{running / max(running_n, 1):.3f}", tok_s=f"{r.train_tokens / max(r.train_s, 1e-9):.0f}")
            at_end = b0 + s.batch >= len(perm)
            if val_chunks and ((s.eval_every and r.step % s.eval_every == 0) or (not s.eval_every and at_end)):
                self.validate(val_chunks, epoch, running / max(running_n, 1), bar)
                if r.stopped_early:
                    return
        if not val_chunks:
            r.history.append({"step": r.step, "epoch": epoch, "train_loss": running / max(running_n, 1)})

    def run(self, desc: str, progress: bool, t_setup: float) -> _Record:
        """Validate the base, train ``epochs`` epochs (or until patience runs out), load the best."""
        from tqdm.auto import tqdm

        r = self.record
        val_chunks = [c for i in self.split.val_ids for c in self.window(i, 0)]
        r.setup_s = time.perf_counter() - t_setup
        if val_chunks:
            self.validate(val_chunks, 0, None, None)
        cpu0 = time.process_time()
        self.peft_model.train()
        bar = tqdm(total=self.s.epochs * len(self.split.train_ids), desc=desc, unit="window", disable=not progress)
        for epoch in range(1, self.s.epochs + 1):
            self.epoch(epoch, val_chunks, bar)
            if r.stopped_early:
                break
        bar.close()
        r.cpu_s = time.process_time() - cpu0
        if r.best_state is not None:
            _load_lora_state(self.peft_model, r.best_state)
        return r


def _lora_state(model: Any) -> dict[str, Any]:
    return {k: v.detach().clone() for k, v in model.named_parameters() if v.requires_grad}


def _load_lora_state(model: Any, state: dict[str, Any]) -> None:
    import torch

    params = dict(model.named_parameters())
    with torch.no_grad():
        for k, v in state.items():
            params[k].copy_(v)


def _data_checksum(path: Path) -> str:
    """sha256 of the dataset's manifest (its settings and every shard's checksum)."""
    return hashlib.sha256((path / "manifest.json").read_bytes()).hexdigest()


def _manifest(
    base: dict[str, str], spec: WorldSpec, world: Any, data: tuple[Any, Path], split: _Split, s: Settings, r: _Record, where: Any, work: Any
) -> dict[str, Any]:
    """The adapter's manifest (:mod:`fwm_gym.predict.llm.adapter`): what it was trained for and how."""
    import peft
    import torch

    dataset, data_path = data
    training = {
        "epochs": s.epochs,
        "epochs_run": r.history[-1]["epoch"] if r.history else 0,
        "steps": r.step,
        "steps_per_epoch": math.ceil(len(split.train_ids) / s.batch),
        "batch": s.batch,
        "lr": s.lr,
        "seed": s.seed,
        "val_frac": s.val_frac,
        "patience": s.patience,
        "max_frames": s.max_frames,
        "stopped_early": r.stopped_early,
        "best_val_loss": None if r.best_state is None else r.best_loss,
        "base_val_loss": r.history[0]["val_loss"] if split.val_ids else None,
        "device": str(where),
        "dtype": str(next(work.parameters()).dtype).replace("torch.", ""),
        "torch_threads": torch.get_num_threads(),
        "train_windows": r.train_windows,
        "train_tokens": r.train_tokens,
        "train_s": r.train_s,
        "eval_s": r.eval_s,
        "setup_s": r.setup_s,
        "process_cpu_s": r.cpu_s,
        "tokens_per_s": r.train_tokens / r.train_s if r.train_s else None,
        "s_per_window": r.train_s / r.train_windows if r.train_windows else None,
        "prompt_breaks": r.breaks,
    }
    return {
        "format": 1,
        "base_model": base,
        "spec": {"name": spec.name, "sha256": spec_fingerprint(spec)},
        "prompt": {"mode": s.mode, "sha256": prompt_fingerprint(spec, s.mode)},
        "m": s.m,
        "data": {
            "path": str(data_path),
            "sha256": _data_checksum(data_path),
            "world": world.name,
            "sequences": s.n_seq,
            "seeds": [int(dataset.seeds[0]), int(dataset.seeds[s.n_seq - 1])],
            "train_sequences": len(split.train_ids),
            "val_sequences": len(split.val_ids),
            "dropped_sequences": split.dropped,
            "filled_centroids": split.filled,
        },
        "peft_version": peft.__version__,
        "lora": {"rank": s.rank, "alpha": 2 * s.rank, "dropout": 0.05, "target_modules": list(TARGET_MODULES)},
        "training": training,
        "history": r.history,
    }


def train(
    dataset: Any, data_path: Path, out: Path, world: Any, s: Settings, device: str, dtype: str, model: Any, tokenizer: Any, progress: bool
) -> FinetuneResult:
    """Train and save the adapter of ``world`` on ``dataset`` (checked), on the embedded model
    unless ``model`` and ``tokenizer`` are given; the result."""
    import peft
    import torch

    t_setup = time.perf_counter()
    spec = world.world_spec
    split = _split(dataset, data_path, spec, s)
    if model is None:
        from fwm_gym.predict.llm.transformers_backend import load_model, resolve_device

        where = resolve_device(device)
        model, tokenizer = load_model(None, where, dtype)
        base_name = "embedded"
    else:
        where = str(next(model.parameters()).device)
        base_name = type(model).__name__
    base = {"name": base_name, "fingerprint": model_fingerprint(model)}
    work = copy.deepcopy(model)  # the loaded model is shared within the process: adapt a copy
    torch.manual_seed(s.seed)
    config = peft.LoraConfig(r=s.rank, lora_alpha=2 * s.rank, lora_dropout=0.05, target_modules=list(TARGET_MODULES))
    peft_model = peft.get_peft_model(work, config)
    loop = _Loop(peft_model, work, tokenizer, spec, dataset.actions, split, s)
    record = loop.run(f"finetune {world.name} ({s.mode})", progress, t_setup)
    out.mkdir(parents=True, exist_ok=True)
    peft_model.save_pretrained(str(out))
    manifest = _manifest(base, spec, world, (dataset, data_path), split, s, record, where, work)
    (out / MANIFEST).write_text(json.dumps(manifest, indent=2, sort_keys=True))
    return FinetuneResult(out, manifest, record.history)
