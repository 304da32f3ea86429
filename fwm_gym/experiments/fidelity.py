"""``fwm-gym fidelity``: an open-loop benchmark that can tell predictors apart.

The same real starts (:mod:`fwm_gym.experiments.fidelity_starts`: ``m`` reset frames, then
``k`` real steps) are imagined by every predictor, open loop: the real actions, no feedback.
Each step is one batched :meth:`~fwm_gym.predict.Predictor.predict` call for up to ``batch``
rows (one forward pass for all of them with the LLM). Stochastic predictors (names starting
with ``llm``, or not ``deterministic``) run ``samples`` rollouts per start with distinct seeds,
as extra rows; their latent is the per-step coordinate-wise median of the rollouts, and the
fraction of rollouts whose latent leaves the safe set within ``k`` is the predicted
probability of being unsafe.

Scored per world, policy, predictor and ``k`` (:func:`score`): the L2 and per-axis absolute
centroid error against the real frame's segmented centroids (and against the exact
:meth:`~fwm_gym.worlds.World.true_latent` where the world has one), in pixels of the spec's
frame, with 95% bootstrap CIs over starts; the paired ratio to the best trivial predictor
(frozen / constant velocity / constant acceleration, whichever has the lowest mean L2 there);
the horizon-safety AUROC, Brier score, F1 and FPR ("safe" positive); seconds per imagined step.
:mod:`fwm_gym.experiments.fidelity_report` writes the tables and the plot.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from fwm_gym.experiments.fidelity_starts import (
    FIDELITY_SEED,
    POLICIES,
    Start,
    Starts,
    cached_starts,
    record_range,
    record_starts,
    save_starts,
    start_rng,
)
from fwm_gym.experiments.metrics import safety_f1_fpr
from fwm_gym.experiments.stats import RESAMPLES, auroc, bootstrap_ci, brier, paired_ratio_ci
from fwm_gym.imagination import Imagination
from fwm_gym.perception import Perception
from fwm_gym.segment import ColorSegmenter
from fwm_gym.worlds import get_world

__all__ = [
    "FIDELITY_SEED",
    "POLICIES",
    "REPORT_KS",
    "TRIVIAL",
    "Fidelity",
    "OpenLoop",
    "check_predictor",
    "cpu_info",
    "is_stochastic",
    "open_loop",
    "report_ks",
    "run_fidelity",
    "score",
]

log = logging.getLogger(__name__)

TRIVIAL = ("frozen", "constant-velocity", "constant-acceleration")
REPORT_KS = (1, 5, 10, 20, 30)


def cpu_info() -> tuple[str, bool]:
    """The CPU's model name and whether it has AMX bf16 (``/proc/cpuinfo``; ``"unknown"``
    where there is none)."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        import platform

        return platform.processor() or "unknown", False
    name = next((line.split(":", 1)[1].strip() for line in text.splitlines() if line.startswith("model name")), "unknown")
    flags = next((line.split(":", 1)[1].split() for line in text.splitlines() if line.startswith("flags")), [])
    return name, "amx_bf16" in flags


def check_predictor(name: str) -> str | None:
    """Why ``name`` is no predictor name of the benchmark, or ``None`` (without loading it)."""
    from fwm_gym.predict import PREDICTORS

    kind, sep, path = name.partition(":")
    if kind in ("pretrained", "pretrained-sampled"):  # the shipped weights, or pretrained:PATH
        return None
    if kind in ("mlp", "lstm", "knn"):  # knn:DATA, an experience bank (fwm-gym collect folder)
        return None if path else f"{kind} needs {'an experience bank' if kind == 'knn' else 'trained weights'}: '{kind}:PATH'"
    # LLM modes are further names of make_predictor ("llm-velocity"): passed through, checked
    # when built (before any start is recorded).
    if sep or not (kind in PREDICTORS or kind.startswith("llm-")):
        return f"expected one of {', '.join(PREDICTORS)}, an llm-MODE, mlp:PATH or lstm:PATH, got {name!r}"
    return None


def is_stochastic(name: str, predictor: Any) -> bool:
    """Whether ``samples`` rollouts per start are run: the LLMs (``llm*``, ``llamacpp``,
    ``http``), predictors that draw their answers (``sampled``), and unseeded predictors."""
    from fwm_gym.experiments.evaluate import _is_llm

    return _is_llm(name) or bool(getattr(predictor, "sampled", False)) or not getattr(predictor, "deterministic", True)


def report_ks(k: int) -> list[int]:
    """The horizons reported for a run of ``k`` steps: :data:`REPORT_KS` up to ``k``, and ``k``."""
    return sorted({h for h in REPORT_KS if h <= k} | {k})


@dataclass
class OpenLoop:
    """One predictor's open-loop rollouts of a set of starts.

    Attributes:
        xy: ``(S, N, k, n, 2)`` imagined latents of the ``N`` rollouts of each start.
        first_unsafe: ``(S, N)`` the first imagined step whose latent is unsafe (``k + 1``: none).
        fallbacks: ``(S, N, k)`` whether the guard replaced the predictor's answer.
        step_s: seconds per imagined step of each batched step (its wall time over its rows).
    """

    xy: np.ndarray
    first_unsafe: np.ndarray
    fallbacks: np.ndarray
    step_s: list[float] = field(default_factory=list)


def open_loop(starts: Starts, predictor: Any, samples: int = 1, batch: int = 32, slots: list[int] | None = None, progress: bool = False) -> OpenLoop:
    """Imagine ``starts.k`` steps from every start with ``predictor`` (a
    :class:`~fwm_gym.predict.Predictor`), open loop, ``samples`` rollouts per start.

    Args:
        slots: the predictor's slots to use, one per batch row; more are opened (and appended)
            when there are fewer than the rows of a batch.
    """
    if samples < 1 or batch < 1:
        raise ValueError(f"Expected samples >= 1 and batch >= 1, got {samples}, {batch}")
    world = get_world(starts.world)
    spec = world.world_spec
    eye = Perception(spec, ColorSegmenter.from_spec(spec))
    drop_static = bool(world.surrogate_kwargs.get("drop_static", False))  # as the surrogate env
    names, k, n = spec.object_names, starts.k, len(starts.starts)
    rows = [(s, j) for s in range(n) for j in range(samples)]
    slots = [] if slots is None else slots
    while len(slots) < min(batch, len(rows)):
        slots.append(predictor.open_slot())
    reset = []
    for st in starts.starts:  # segmented once per start, shared by its rollouts
        segs = eye.segment(list(st.frames))
        reset.append((segs, eye.latents(segs)[0]))
    out = OpenLoop(np.zeros((n, samples, k, len(names), 2)), np.full((n, samples), k + 1), np.zeros((n, samples, k), bool))
    from tqdm.auto import tqdm

    bar = tqdm(total=len(rows) * k, desc="open loop", disable=not progress, leave=False)
    for c in range(0, len(rows), batch):
        chunk = rows[c : c + batch]
        ims = []
        for slot, (s, j) in zip(slots, chunk):
            st = starts.starts[s]
            predictor.reset(slot, int(start_rng(starts.seed, starts.world, starts.policy, st.index, 1, j).integers(2**31)))
            segs, xy = reset[s]
            ims.append(Imagination(spec, list(st.frames), st.reset_actions.tolist(), segs, xy, drop_static=drop_static, slot=slot, max_steps=k))
        for t in range(k):
            actions = [starts.starts[s].actions[t].tolist() for s, _ in chunk]
            tic = time.perf_counter()
            predictions = predictor.predict([im.request(a) for im, a in zip(ims, actions)])  # once per step for the batch
            steps = [im.advance(a, p) for im, a, p in zip(ims, actions, predictions)]
            out.step_s.append((time.perf_counter() - tic) / len(chunk))
            for (s, j), step in zip(chunk, steps):
                out.xy[s, j, t] = [step.latent[name] for name in names]
                out.fallbacks[s, j, t] = step.prediction.fallback is not None
                if not step.safe and out.first_unsafe[s, j] > k:
                    out.first_unsafe[s, j] = t + 1
            bar.update(len(chunk))
    bar.close()
    return out


def _errors(pred: np.ndarray, real: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(S, k)`` L2 distance and ``(S, k, 2)`` absolute error per axis, each averaged over the
    objects, of ``(S, k, n, 2)`` latents (NaN where a real centroid is)."""
    d = pred - real
    return np.sqrt((d**2).sum(-1)).mean(-1), np.abs(d).mean(-2)


def score(
    starts: Starts, results: dict[str, OpenLoop], threshold: float = 0.5, resamples: int = RESAMPLES, seed: int = 0
) -> tuple[list[dict[str, Any]], dict[str, list[float]]]:
    """The report rows (one per predictor and reported ``k``) and each predictor's mean L2
    error at every step 1..k (the plot's curves).

    ``results`` must hold the :data:`TRIVIAL` predictors. The bootstrap of a ``k`` resamples
    the same starts for every predictor (seed ``seed + k``), so the ratios are paired. A start
    whose real frame lost an object at step ``k`` is left out of that ``k``'s errors.
    """
    missing = [t for t in TRIVIAL if t not in results]
    if missing:
        raise ValueError(f"Expected the trivial predictors {list(TRIVIAL)} among the results, missing {missing}")
    real = np.stack([s.real_xy for s in starts.starts])
    has_true = bool(starts.starts) and starts.starts[0].true_xy is not None
    true = np.stack([s.true_xy for s in starts.starts if s.true_xy is not None]) if has_true else None
    labels = np.stack([s.labels for s in starts.starts])
    med = {name: np.median(r.xy, axis=1) for name, r in results.items()}
    err = {name: _errors(p, real) for name, p in med.items()}
    err_true = {name: _errors(p, true) for name, p in med.items()} if true is not None else {}
    curves = {name: [float(np.nanmean(col)) if np.isfinite(col).any() else math.nan for col in e[0].T] for name, e in err.items()}
    rows = []
    for k in report_ks(starts.k):
        valid = np.isfinite(real[:, k - 1]).all(axis=(-1, -2))
        means = {t: float(err[t][0][valid, k - 1].mean()) if valid.any() else math.nan for t in TRIVIAL}
        best = min(TRIVIAL, key=lambda t: means[t] if math.isfinite(means[t]) else math.inf)
        truth = np.asarray(labels[:, :k].all(axis=1), bool)
        for name, r in results.items():
            l2, ax = err[name][0][valid, k - 1], err[name][1][valid, k - 1]
            row: dict[str, Any] = {"world": starts.world, "policy": starts.policy, "predictor": name, "k": k, "starts": int(valid.sum())}
            row["skipped"], row["samples"] = starts.skipped, r.xy.shape[1]
            boot = {"resamples": resamples, "seed": seed + k}
            for key, values in (("l2", l2), ("mae_x", ax[:, 0]), ("mae_y", ax[:, 1])):
                row[key], row[f"{key}_lo"], row[f"{key}_hi"] = bootstrap_ci(values, **boot)
            row["best_trivial"] = best
            row["ratio"], row["ratio_lo"], row["ratio_hi"] = paired_ratio_ci(l2, err[best][0][valid, k - 1], **boot)
            if name in err_true:
                row["l2_true"], row["l2_true_lo"], row["l2_true_hi"] = bootstrap_ci(err_true[name][0][:, k - 1], **boot)
                row["mae_x_true"], row["mae_y_true"] = (float(v) for v in err_true[name][1][:, k - 1].mean(0))
            p_safe = np.asarray(1.0 - (r.first_unsafe <= k).mean(axis=1))
            row["unsafe"] = int((~truth).sum())
            row["auroc"], row["brier"] = auroc(p_safe, truth), brier(p_safe, truth)
            row["f1"], row["fpr"] = safety_f1_fpr((p_safe >= threshold).tolist(), truth.tolist())
            row["fallback_rate"] = float(r.fallbacks[:, :, :k].mean())
            row["s_per_step_p50"], row["s_per_step_p95"] = (float(v) for v in np.percentile(r.step_s, [50, 95]))
            rows.append(row)
    return rows, curves


@dataclass
class Fidelity:
    """A benchmark run: the report rows, the error-vs-k curves and the starts of each
    ``(world, policy)``, its settings and wall time."""

    rows: list[dict[str, Any]]
    curves: dict[tuple[str, str], dict[str, list[float]]]
    starts: dict[tuple[str, str], Starts]
    settings: dict[str, Any]
    wall_s: float


def run_fidelity(
    worlds: Sequence[str],
    policies: Sequence[str] = POLICIES,
    predictors: Sequence[str] = (*TRIVIAL, "llm"),
    n_starts: int = 200,
    m: int = 4,
    k: int = 30,
    batch: int = 32,
    samples: int = 1,
    seed: int = FIDELITY_SEED,
    threshold: float = 0.5,
    cache: str | Path | None = None,
    resamples: int = RESAMPLES,
    keep_frames: bool = False,
    progress: bool = False,
    llm_kwargs: dict[str, Any] | None = None,
    jobs: int = 1,
) -> Fidelity:
    """Run the benchmark; predictor names as :func:`fwm_gym.experiments.evaluate.resolve_predictor`
    takes them (the :data:`TRIVIAL` ones are added when missing); ``llm_kwargs`` go to every
    LLM (``llm*``, ``llamacpp``, ``http``: ``{"sampling": {"temperature": 0}}``, say).

    ``jobs > 1`` runs the work in that many spawned processes (:func:`_run_parallel`): first
    the starts not in ``cache`` yet, in pieces of 25 (kept in ``cache``, a temporary folder when
    ``None``), then every predictor's rollouts in pieces of ``batch`` rows, the LLM's first.
    The rows of a piece are those a serial run batches together, so the results are a serial
    run's. Spawned processes import the caller's main module: a script calling this with
    ``jobs > 1`` needs an ``if __name__ == "__main__":`` guard.
    """
    for p in policies:
        if p not in POLICIES:
            raise ValueError(f"Expected policies among {list(POLICIES)}, got {p!r}")
    if jobs < 1:
        raise ValueError(f"Expected jobs >= 1, got {jobs}")
    if jobs > 1 and keep_frames:
        raise ValueError("keep_frames keeps the real frames in memory of one process: run it with jobs=1")
    names = [*dict.fromkeys([*predictors, *TRIVIAL])]
    settings = {"worlds": list(worlds), "policies": list(policies), "predictors": names, "starts": n_starts, "m": m, "k": k}
    settings.update(batch=batch, samples=samples, seed=seed, threshold=threshold, llm_kwargs=llm_kwargs or {}, jobs=jobs)
    t0 = time.perf_counter()
    cells = [(w, p) for w in worlds for p in policies]
    plan = _Plan(cells, names, n_starts, m, k, batch, samples, seed, cache, llm_kwargs or {}, progress)
    results_of = _run_parallel(plan, jobs) if jobs > 1 else _run_serial(plan, keep_frames)
    rows, curves, all_starts = [], {}, {}
    for cell, (starts, results) in results_of.items():
        all_starts[cell] = starts
        if not starts.starts:
            log.warning("%s/%s: no start recorded, nothing scored", *cell)
            continue
        got, curves[cell] = score(starts, results, threshold, resamples, seed)
        rows += got
    return Fidelity(rows, curves, all_starts, settings, time.perf_counter() - t0)


Cell = tuple[str, str]  # (world, policy)


@dataclass(frozen=True)
class _Plan:
    """What :func:`run_fidelity` runs: its cells, predictor names and settings."""

    cells: list[Cell]
    names: list[str]
    n_starts: int
    m: int
    k: int
    batch: int
    samples: int
    seed: int
    cache: str | Path | None
    llm_kwargs: dict[str, Any]
    progress: bool

    def kwargs(self, name: str) -> dict[str, Any]:
        """The keyword arguments predictor ``name`` is built with: ``llm_kwargs`` for the LLMs
        (``llm*``, ``llamacpp``, ``http``), as in eval."""
        from fwm_gym.experiments.evaluate import _is_llm

        return dict(self.llm_kwargs) if _is_llm(name) else {}


def _run_serial(plan: _Plan, keep_frames: bool) -> dict[Cell, tuple[Starts, dict[str, OpenLoop]]]:
    """Every cell's starts and each predictor's rollouts of them, in this process."""
    from fwm_gym.experiments.evaluate import resolve_predictor

    m, batch, samples, progress = plan.m, plan.batch, plan.samples, plan.progress
    out: dict[Cell, tuple[Starts, dict[str, OpenLoop]]] = {}
    resolved: dict[str, Any] = {}
    world_of_resolved = None
    for world, policy in plan.cells:
        if world != world_of_resolved:  # one predictor per world, its slots reused by the policies
            resolved = {name: (resolve_predictor(name, world, m, **plan.kwargs(name)), []) for name in plan.names}
            world_of_resolved = world
        starts = record_starts(world, policy, plan.n_starts, m, plan.k, plan.seed, plan.cache, keep_frames, progress)
        log.info("%s/%s: %d starts, %d skipped", world, policy, len(starts.starts), starts.skipped)
        results = {}
        if starts.starts:
            for name, (predictor, slots) in resolved.items():
                tic = time.perf_counter()
                results[name] = open_loop(starts, predictor, samples if is_stochastic(name, predictor) else 1, batch, slots, progress)
                log.info("%s/%s/%s: %.1f s", world, policy, name, time.perf_counter() - tic)
        out[(world, policy)] = (starts, results)
    return out


_RECORD_PIECE = 25  # starts a worker records in one task

# A worker process's predictors (with their slots) and starts, kept between its tasks.
_WORKER_PREDICTORS: dict[tuple[str, str, int, str], tuple[Any, list[int]]] = {}
_WORKER_STARTS: dict[tuple[str, str, int, int, int, int, str], Starts] = {}


def _worker_init(threads: int) -> None:
    import torch

    torch.set_num_threads(threads)


def _worker_starts(world: str, policy: str, n: int, m: int, k: int, seed: int, cache: str) -> Starts:
    key = (world, policy, n, m, k, seed, cache)
    if key not in _WORKER_STARTS:
        _WORKER_STARTS.clear()  # one cell's starts held at a time (the tasks come cell by cell)
        _WORKER_STARTS[key] = record_starts(world, policy, n, m, k, seed, cache)
    return _WORKER_STARTS[key]


def _piece(stochastic: bool, batch: int, samples: int) -> int:
    """Starts per rollout task of a predictor: a whole number of a serial run's batches of
    ``batch`` rows, so that each row is batched with the same rows as in a serial run. A
    ``stochastic`` one (:func:`is_stochastic`) has ``samples`` rows per start."""
    return batch // math.gcd(batch, samples) if stochastic else batch


def _open_loop_worker(
    world: str,
    policy: str,
    n: int,
    m: int,
    k: int,
    seed: int,
    cache: str,
    name: str,
    kwargs: dict[str, Any],
    lo: int,
    hi: int,
    samples: int,
    batch: int,
) -> OpenLoop:
    """One predictor's rollouts of starts ``lo:hi`` of a cell (a worker task)."""
    import json

    from fwm_gym.experiments.evaluate import resolve_predictor

    starts = _worker_starts(world, policy, n, m, k, seed, cache)
    key = (name, world, m, json.dumps(kwargs, sort_keys=True, default=str))
    if key not in _WORKER_PREDICTORS:
        _WORKER_PREDICTORS[key] = (resolve_predictor(name, world, m, **kwargs), [])
    predictor, slots = _WORKER_PREDICTORS[key]
    part = replace(starts, starts=starts.starts[lo:hi])
    return open_loop(part, predictor, samples if is_stochastic(name, predictor) else 1, batch, slots)


def _concat(parts: list[OpenLoop]) -> OpenLoop:
    """The rollouts of consecutive pieces of starts, as one."""
    return OpenLoop(
        np.concatenate([p.xy for p in parts]),
        np.concatenate([p.first_unsafe for p in parts]),
        np.concatenate([p.fallbacks for p in parts]),
        [s for p in parts for s in p.step_s],
    )


def _run_parallel(plan: _Plan, jobs: int) -> dict[Cell, tuple[Starts, dict[str, OpenLoop]]]:
    """:func:`_run_serial` in ``jobs`` spawned processes: the cells' starts (kept in
    ``cache``), then the rollouts in pieces, the LLM's (the costliest) first."""
    import multiprocessing
    import tempfile
    from concurrent.futures import ProcessPoolExecutor, as_completed

    from tqdm.auto import tqdm

    from fwm_gym.experiments.evaluate import _is_llm, cpu_cores, resolve_predictor
    from fwm_gym.predict import PREDICTORS

    cells, names, n_starts, m, k, seed = plan.cells, plan.names, plan.n_starts, plan.m, plan.k, plan.seed
    bad = [n for n in names if n.partition(":")[0] not in (*PREDICTORS, "mlp", "lstm", "knn") and not n.startswith("llm-")]
    if bad:
        raise ValueError(f"jobs > 1 runs the predictor names of the CLI (a worker builds each by name; no 'vae:'), got {bad}")
    stochastic = {name: True for name in names if _is_llm(name)}  # the models are loaded in the workers only
    for world in dict.fromkeys(w for w, _ in cells):  # an unknown world, missing weights: an error before any start
        for name in names:
            if not _is_llm(name):
                stochastic[name] = is_stochastic(name, resolve_predictor(name, world, m))
    with tempfile.TemporaryDirectory(prefix="fwm_fidelity_") as tmp:
        folder = str(plan.cache if plan.cache is not None else tmp)
        workers, threads = jobs, max(1, cpu_cores() // jobs)
        ctx = multiprocessing.get_context("spawn")  # a fresh interpreter per worker (no forked torch / pymunk state)
        with ProcessPoolExecutor(workers, mp_context=ctx, initializer=_worker_init, initargs=(threads,)) as pool:
            try:
                kept = {cell: cached_starts(*cell, n_starts, m, k, seed, folder) for cell in cells}
                starts = {cell: got for cell, got in kept.items() if got is not None}
                # The starts not kept yet, in pieces (some cells' take far longer: CartPole-v1's
                # random starts often end early and are tried again); each cell kept when done.
                record = {
                    pool.submit(record_range, *cell, lo, min(lo + _RECORD_PIECE, n_starts), m, k, seed): (cell, lo)
                    for cell in cells
                    if cell not in starts
                    for lo in range(0, n_starts, _RECORD_PIECE)
                }
                pieces: dict[Cell, dict[int, list[Start]]] = {}
                for future in tqdm(
                    as_completed(record), total=len(record), desc=f"starts ({workers} processes)", unit="piece", disable=not plan.progress
                ):
                    cell, lo = record[future]
                    pieces.setdefault(cell, {})[lo] = future.result()
                    if len(pieces[cell]) == -(-n_starts // _RECORD_PIECE):
                        recorded = [st for _, part in sorted(pieces[cell].items()) for st in part]
                        starts[cell] = Starts(*cell, m, k, seed, recorded, n_starts)
                        save_starts(folder, starts[cell])
                tasks = []
                for name in sorted(names, key=lambda n: not _is_llm(n)):  # the costliest first
                    per = _piece(stochastic[name], plan.batch, plan.samples)
                    for cell in cells:
                        count = len(starts[cell].starts)
                        tasks += [(cell, name, lo, min(lo + per, count)) for lo in range(0, count, per)]
                futures = {
                    pool.submit(_open_loop_worker, *cell, n_starts, m, k, seed, folder, name, plan.kwargs(name), lo, hi, plan.samples, plan.batch): (
                        cell,
                        name,
                        lo,
                    )
                    for cell, name, lo, hi in tasks
                }
                parts: dict[tuple[Cell, str], dict[int, OpenLoop]] = {}
                bar = tqdm(total=len(futures), desc=f"open loop ({workers} processes)", unit="piece", disable=not plan.progress)
                for future in as_completed(futures):
                    cell, name, lo = futures[future]
                    parts.setdefault((cell, name), {})[lo] = future.result()  # a worker's error is raised here
                    bar.update(1)
                bar.close()
            except BaseException:
                pool.shutdown(wait=True, cancel_futures=True)  # the queued tasks do not run on
                raise
    out: dict[Cell, tuple[Starts, dict[str, OpenLoop]]] = {}
    for cell in cells:
        joined = {name: _concat([p for _, p in sorted(parts[(cell, name)].items())]) for name in names if (cell, name) in parts}
        out[cell] = (starts[cell], joined)
    return out
