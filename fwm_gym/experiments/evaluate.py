"""The paper's experiments: closed-loop imagined rollouts scored against the real world, batched.

For each world, predictor, history length ``m`` (a *cell*) and test sequence:

1. the real world runs its image-based controller for a seeded burn-in, then for ``m`` frames
   (:func:`fwm_gym.pipeline.perception.gather`, waiting until every object is in view);
2. those frames and actions start an :class:`~fwm_gym.pipeline.imagination.Imagination`;
3. for ``max(k)`` steps the sequence's controller acts on its *own imagined* frame (closed loop,
   as in the paper) and the same action also drives its own real world, which gives the truth.

Many sequences run at once (:func:`run_cell`): each step asks the predictor once for every live
sequence (one batched forward pass for the LLM and the learned baselines), then each sequence
advances on its own answer. The VAE + MDN-LSTM baseline (:class:`FrameWorldModel`) steps its
rows in one batch too.

Scored at each horizon ``k`` (:func:`summarise`), with 95% bootstrap CIs over sequences
(:mod:`fwm_gym.experiments.stats`): centroid distance per object (L2, L1 and per axis, ``x``
horizontal and ``y`` vertical; world units where the world has a ``world_width``, pixels
otherwise), the pole's angle MAE where the world's safety is a pole angle, MSE and SSIM of the
imagined vs the real frame, and F1 / FPR of the horizon safety verdict ("safe" positive)
against the ground-truth labels of :meth:`fwm_gym.world.worlds.World.label`; AUROC and Brier score
where the predictor gives a probability of safety (the VAE's CNN evaluator). The base rate is
the fraction of sequences unsafe within ``k``.

Worlds with the upright/falling split (:attr:`fwm_gym.world.worlds.World.has_split`) also get rows per
split. The split is a property of the *test sequence*, the same for every predictor: whether
the pole stays upright (the spec's termination predicate on the true state) for ``max(k)``
steps when the same controller, with the same noise stream, acts on the *real* frames
(:func:`reference_splits`). Test sequences use seeds from ``10_000`` on, apart from the
training seeds of ``collect``.

:func:`run_grid` writes each finished cell to ``out/cells/`` and does not recompute a cell
found there with the same settings (resumable: world, predictor, ``m``, horizons, sequences,
seed and :func:`predictor_fingerprint`, a hash of its keyword arguments and model file); a tqdm
bar gives the ETA. Its cells run here, in local processes (``jobs``) or as tasks on a Ray
cluster (``executor="ray"``, :mod:`fwm_gym.experiments.eval_parallel`), with the same rows.

The pieces live in their own modules and are re-exported here: :mod:`~fwm_gym.experiments.cell`
(the records and where they are kept), :mod:`~fwm_gym.experiments.rollout` (the batched
closed loop), :mod:`~fwm_gym.experiments.summary` (a row with its CIs),
:mod:`~fwm_gym.experiments.predictors` (names to predictors) and
:mod:`~fwm_gym.experiments.tables` (the report).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from fwm_gym.experiments.cell import CELL_FORMAT, TEST_SEED, Cell, cell_path, finished_cell, splits_path
from fwm_gym.experiments.eval_parallel import Pending, check_parallel, run_cells
from fwm_gym.experiments.executor import EXECUTORS, cpu_cores
from fwm_gym.experiments.predictors import LLM_BATCH as _LLM_BATCH  # noqa: F401  (read here by tests)
from fwm_gym.experiments.predictors import is_llm as _is_llm  # noqa: F401  (imported from here until today)
from fwm_gym.experiments.predictors import llm_kwargs, per_m, predictor_fingerprint, resolve_predictor, rows_per_call
from fwm_gym.experiments.rollout import BATCH as _BATCH  # noqa: F401  (imported from here until today)
from fwm_gym.experiments.rollout import cached_splits, reference_splits, run_cell
from fwm_gym.experiments.summary import summarise
from fwm_gym.experiments.tables import markdown, write_tables
from fwm_gym.predict.learned import ModelFileError
from fwm_gym.world.worlds import World, get_world

__all__ = [
    "CELL_FORMAT",
    "TEST_SEED",
    "Cell",
    "ModelFileError",
    "cached_splits",
    "cell_path",
    "cpu_cores",
    "markdown",
    "predictor_fingerprint",
    "reference_splits",
    "resolve_predictor",
    "run_cell",
    "run_grid",
    "splits_path",
    "summarise",
    "write_tables",
]

_Plan = list[tuple[World, str, int, tuple[int, ...], Cell | None]]  # every cell: world, predictor, m, horizons, its finished cell


def _check_grid(
    worlds: Sequence[Any], predictors: Sequence[str], ms: Sequence[int], ks: Sequence[int] | None, sequences: int, options: dict[str, Any]
) -> None:
    """Refuse a grid that cannot run, before anything runs (one-line ``ValueError``)."""
    batch, jobs, out, executor = options["batch"], options["jobs"], options["out"], options["executor"]
    if sequences < 1:
        raise ValueError(f"Expected at least 1 test sequence per cell, got sequences={sequences} (a grid with no sequences)")
    if not worlds or not predictors or not ms:
        raise ValueError(f"Expected at least one world, predictor and m, got worlds={list(worlds)}, predictors={list(predictors)}, m={list(ms)}")
    if min(ms) < 1 or (ks is not None and (not ks or min(ks) < 1)):
        raise ValueError(f"Expected m >= 1 and k >= 1, got m={list(ms)}, k={None if ks is None else list(ks)}")
    if batch is not None and batch < 1:
        raise ValueError(f"Expected batch >= 1, got {batch}")
    if executor not in EXECUTORS:
        raise ValueError(f"Expected executor among {list(EXECUTORS)}, got {executor!r}")
    if jobs < 1 or (jobs > 1 and out is None and executor == "local"):
        raise ValueError(
            f"Expected jobs >= 1 (and an out folder when jobs > 1: the workers share the reference splits there), got jobs={jobs}, out={out}"
        )


def _plan(
    chosen: list[World], predictors: Sequence[str], ms: Sequence[int], ks: Sequence[int] | None, sequences: int, options: dict[str, Any]
) -> tuple[_Plan, dict[tuple[str, int], str], dict[tuple[str, str, int], dict[str, Any]]]:
    """Every cell with its finished cell (when ``out`` holds one with the same settings), the
    predictors' fingerprints per (predictor, m), and what each cell's file must say."""
    out, fresh, seed, kwargs_of = options["out"], options["fresh"], options["seed"], options["predictor_kwargs"]
    plan: _Plan = []
    prints: dict[tuple[str, int], str] = {}
    wants: dict[tuple[str, str, int], dict[str, Any]] = {}
    for world in chosen:
        world_ks = tuple(sorted(set(world.horizons if ks is None else ks)))
        for pname in predictors:
            for m in ms:
                fingerprint = prints.setdefault((pname, m), predictor_fingerprint(pname, m, llm_kwargs(pname, kwargs_of)))
                want = {"format": CELL_FORMAT, "world": world.name, "predictor": pname, "m": m, "horizon": max(world_ks), "sequences": sequences}
                want.update(scored=list(world_ks), seed=seed, fingerprint=fingerprint)
                wants[(world.name, pname, m)] = want
                done = None if (out is None or fresh) else finished_cell(cell_path(out, world.name, pname, m), want)
                plan.append((world, pname, m, world_ks, done))
    return plan, prints, wants


def _build(plan: _Plan, predictor_kwargs: Mapping[str, Any] | None) -> dict[tuple[str, str, int], Any]:
    """The predictors of the unfinished cells, one per world and name (and ``m`` for the
    per-``m`` baselines): built even when workers run the cells, so that bad names, files and
    keyword arguments fail before any rollout."""
    built: dict[tuple[str, str, int], Any] = {}
    for world, pname, m, _, done in plan:
        key = (world.name, pname, m if per_m(pname) else 0)
        if done is None and key not in built:
            built[key] = resolve_predictor(pname, world, m, **llm_kwargs(pname, predictor_kwargs))
    return built


def _rows(world: World, pname: str, m: int, world_ks: tuple[int, ...], cell: Cell) -> list[dict[str, Any]]:
    """The table rows of a cell: per split (all, and upright / falling where the world has them) and ``k``."""
    groups = {"all": np.ones(len(cell.split), bool)}
    if world.has_split:
        groups.update({s: cell.split == s for s in ("upright", "falling")})
    rows = []
    for split, select in groups.items():
        if select.any():
            for k in world_ks:
                rows.append({"world": world.name, "predictor": pname, "m": m, "k": k, "split": split, **summarise(world, cell, k, select)})
    return rows


def _run_here(
    plan: _Plan, built: dict[tuple[str, str, int], Any], sequences: int, options: dict[str, Any], prints: Mapping[tuple[str, int], str]
) -> _Plan:
    """Run the plan's unfinished cells in this process (each saved under ``out`` when given),
    one set of slots per built predictor reused by all its cells (reset per sequence)."""
    from tqdm.auto import tqdm

    out, seed, fresh = options["out"], options["seed"], options["fresh"]
    slots: dict[tuple[str, str, int], list[int]] = {key: [] for key in built}
    total = sum(sequences * max(w_ks) for _, _, _, w_ks, done in plan if done is None)
    splits: dict[tuple[str, int, int], np.ndarray] = {}
    finished: _Plan = []
    with tqdm(total=total, desc="eval", unit="seq-step", disable=not options["progress"]) as bar:
        for world, pname, m, world_ks, done in plan:
            if done is None:
                horizon = max(world_ks)
                if (world.name, m, horizon) not in splits:
                    bar.set_postfix_str(f"{world.name} m={m}: reference splits")
                    splits[(world.name, m, horizon)] = cached_splits(world, m, horizon, sequences, seed, out, fresh)
                bar.set_postfix_str(f"{world.name} {pname} m={m}")
                key = (world.name, pname, m if per_m(pname) else 0)
                batch = rows_per_call(pname, options["batch"])
                done = run_cell(
                    world, built[key], pname, m, horizon, sequences, world_ks, batch, splits[(world.name, m, horizon)], bar.update, seed, slots[key]
                )
                done.fingerprint = prints[(pname, m)]
                if out is not None:
                    done.save(cell_path(out, world.name, pname, m))
            finished.append((world, pname, m, world_ks, done))
    return finished


def run_grid(
    worlds: Sequence[str | World],
    predictors: Sequence[str],
    ms: Sequence[int],
    ks: Sequence[int] | None,
    sequences: int,
    progress: bool = True,
    out: str | Path | None = None,
    batch: int | None = None,
    fresh: bool = False,
    predictor_kwargs: Mapping[str, Any] | None = None,
    seed: int = TEST_SEED,
    jobs: int = 1,
    executor: str = "local",
    address: str | None = None,
) -> tuple[list[dict[str, Any]], dict[tuple[str, str], np.ndarray]]:
    """Run the grid for predictor names (see :func:`resolve_predictor`).

    Args:
        worlds: worlds (or their names).
        predictors: predictor names.
        ms: history lengths.
        ks: horizons; ``None`` takes each world's (:attr:`World.horizons`, the paper's).
        sequences: test sequences per world, predictor and ``m``.
        progress: show a progress bar (with the ETA).
        out: folder of finished cells (``out/cells``); a cell found there with the same
            settings is loaded, not recomputed. The reference splits are kept there too
            (``out/splits``, one file per world, ``m`` and horizon). ``None``: nothing is kept.
        batch: sequences stepped together (default 16 for the LLM backends, ``llm*``, ``llamacpp`` and
            ``http``, whose KV cache grows with the rows; 64 otherwise).
        fresh: recompute every cell even when a finished one is found.
        predictor_kwargs: keyword arguments of the LLM predictors (``llm*``, ``llamacpp``, ``http``).
        seed: base seed of the test sequences (sequence ``i`` depends on ``(seed, i)`` alone).
        jobs: worker processes running the unfinished cells in parallel (needs ``out``), each
            on its share of the cores' torch threads, the costliest cells first. A sequence
            depends on its seed alone, so the cells are those of one process (exactly for the
            numpy predictors; for torch ones up to float rounding, which depends on the thread
            count). Registered worlds only; each cell listed once.
        executor: ``"local"`` (this process, or ``jobs`` processes) or ``"ray"``: each
            unfinished cell a task on the Ray cluster at ``address``
            (:mod:`fwm_gym.experiments.executor`), with the same rows as ``jobs``.

    Returns:
        The table rows (per cell, split and ``k``) and, per (world name, predictor), the frame
        strip of sequence 0 at the largest ``m``.

    Raises:
        ValueError: an unknown world or predictor, a model trained for another world or ``m``,
            no sequences, no ``m`` or ``k``, or values below 1 (before any rollout runs).
        ImportError: ``executor="ray"`` without Ray installed.
    """
    options: dict[str, Any] = {"batch": batch, "jobs": jobs, "out": out, "executor": executor, "fresh": fresh, "seed": seed, "progress": progress}
    options["predictor_kwargs"] = predictor_kwargs
    _check_grid(worlds, predictors, ms, ks, sequences, options)
    plan, prints, wants = _plan([get_world(w) for w in worlds], predictors, ms, ks, sequences, options)
    pending: list[Pending] = [(w, p, m, w_ks) for w, p, m, w_ks, done in plan if done is None]
    built = _build(plan, predictor_kwargs)
    if pending and (executor == "ray" or (jobs > 1 and len(pending) > 1)):
        check_parallel(pending, out)
        built.clear()  # the workers build their own (an LLM loads its weights on first use)
        cells = run_cells(pending, jobs, sequences, out, batch, predictor_kwargs, seed, progress, fresh, prints, executor, address)
        plan = [(w, p, m, w_ks, done if done is not None else cells[(w.name, p, m)]) for w, p, m, w_ks, done in plan]
    else:
        plan = _run_here(plan, built, sequences, options, prints)
    rows: list[dict[str, Any]] = []
    strips: dict[tuple[str, str], np.ndarray] = {}
    for world, pname, m, world_ks, cell in plan:
        assert cell is not None  # every cell ran or was found
        if m == max(ms) and cell.strip.shape[1]:
            strips[(world.name, pname)] = cell.strip
        rows += _rows(world, pname, m, world_ks, cell)
    return rows, strips
