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
:meth:`~fwm_gym.world.worlds.World.true_latent` where the world has one), in pixels of the spec's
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
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from fwm_gym.experiments.fidelity_parallel import piece as _piece  # noqa: F401  (imported from here until today)
from fwm_gym.experiments.fidelity_parallel import run_parallel
from fwm_gym.experiments.fidelity_starts import FIDELITY_SEED, POLICIES, Starts, record_starts
from fwm_gym.experiments.metrics import safety_f1_fpr
from fwm_gym.experiments.open_loop import FidelityCell, OpenLoop, Plan, is_stochastic, open_loop
from fwm_gym.experiments.stats import RESAMPLES, auroc, bootstrap_ci, brier, paired_ratio_ci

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
    from fwm_gym.predict import PREDICTORS, WEIGHTS_KINDS

    kind, sep, path = name.partition(":")
    if kind in WEIGHTS_KINDS:  # the shipped weights, or KIND:PATH
        return None
    if kind in ("mlp", "lstm", "knn"):  # knn:DATA, an experience bank (fwm-gym collect folder)
        return None if path else f"{kind} needs {'an experience bank' if kind == 'knn' else 'trained weights'}: '{kind}:PATH'"
    # LLM modes are further names of make_predictor ("llm-velocity"): passed through, checked
    # when built (before any start is recorded).
    if sep or not (kind in PREDICTORS or kind.startswith("llm-")):
        return f"expected one of {', '.join(PREDICTORS)}, an llm-MODE, mlp:PATH or lstm:PATH, got {name!r}"
    return None


def report_ks(k: int) -> list[int]:
    """The horizons reported for a run of ``k`` steps: :data:`REPORT_KS` up to ``k``, and ``k``."""
    return sorted({h for h in REPORT_KS if h <= k} | {k})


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
    executor: str = "local",
    address: str | None = None,
) -> Fidelity:
    """Run the benchmark; predictor names as :func:`fwm_gym.experiments.evaluate.resolve_predictor`
    takes them (the :data:`TRIVIAL` ones are added when missing); ``llm_kwargs`` go to every
    LLM (``llm*``, ``llamacpp``, ``http``: ``{"sampling": {"temperature": 0}}``, say).

    ``jobs > 1`` runs the work in that many spawned processes, ``executor="ray"`` as tasks on
    the Ray cluster at ``address`` (:mod:`fwm_gym.experiments.fidelity_parallel`): first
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
    if executor not in ("local", "ray"):
        raise ValueError(f"Expected executor 'local' or 'ray', got {executor!r}")
    if (jobs > 1 or executor == "ray") and keep_frames:
        raise ValueError("keep_frames keeps the real frames in memory of one process: run it with jobs=1 and the local executor")
    names = [*dict.fromkeys([*predictors, *TRIVIAL])]
    settings = {"worlds": list(worlds), "policies": list(policies), "predictors": names, "starts": n_starts, "m": m, "k": k}
    settings.update(batch=batch, samples=samples, seed=seed, threshold=threshold, llm_kwargs=llm_kwargs or {}, jobs=jobs, executor=executor)
    t0 = time.perf_counter()
    cells = [(w, p) for w in worlds for p in policies]
    plan = Plan(cells, names, n_starts, m, k, batch, samples, seed, cache, llm_kwargs or {}, progress)
    if jobs > 1 or executor == "ray":
        results_of = run_parallel(plan, jobs, _RECORD_PIECE, executor, address)
    else:
        results_of = _run_serial(plan, keep_frames)
    rows, curves, all_starts = [], {}, {}
    for cell, (starts, results) in results_of.items():
        all_starts[cell] = starts
        if not starts.starts:
            log.warning("%s/%s: no start recorded, nothing scored", *cell)
            continue
        got, curves[cell] = score(starts, results, threshold, resamples, seed)
        rows += got
    return Fidelity(rows, curves, all_starts, settings, time.perf_counter() - t0)


def _run_serial(plan: Plan, keep_frames: bool) -> dict[FidelityCell, tuple[Starts, dict[str, OpenLoop]]]:
    """Every cell's starts and each predictor's rollouts of them, in this process."""
    from fwm_gym.experiments.predictors import resolve_predictor

    m, batch, samples, progress = plan.m, plan.batch, plan.samples, plan.progress
    out: dict[FidelityCell, tuple[Starts, dict[str, OpenLoop]]] = {}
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
_Plan = Plan  # its name until today
