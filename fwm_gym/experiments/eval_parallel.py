"""The grid's cells run in parallel: one task per cell, on local processes or a Ray cluster
(:mod:`fwm_gym.experiments.executor`).

A task builds its predictor by name, runs its cell (:func:`~fwm_gym.experiments.rollout.run_cell`)
and hands the :class:`~fwm_gym.experiments.cell.Cell` back; the caller keeps it and scores it,
so a parallel grid's rows are a serial one's (exactly for the numpy predictors; for torch ones
up to float rounding, which depends on the thread count). The costliest cells are submitted
first. Local workers share the reference splits of one ``m`` through ``out/splits``; Ray tasks,
which may run on machines without the caller's files, compute their own, and the caller keeps
them beside the cells.
"""

from __future__ import annotations

from collections.abc import Mapping
from concurrent.futures import Future, as_completed
from pathlib import Path
from typing import Any

import numpy as np

from fwm_gym.experiments.cell import Cell, cell_path, splits_path
from fwm_gym.experiments.executor import Executor, cpu_cores, open_executor
from fwm_gym.experiments.predictors import cell_cost, llm_kwargs, rows_per_call
from fwm_gym.world.worlds import World, get_world

__all__ = ["CellKey", "Pending", "check_parallel", "run_cells"]

Pending = tuple[World, str, int, tuple[int, ...]]  # a cell to run: world, predictor name, m, horizons
CellKey = tuple[str, str, int]  # world name, predictor name, m


def _grid_worker(
    world: str,
    pname: str,
    m: int,
    ks: tuple[int, ...],
    sequences: int,
    splits_dir: str | None,
    batch: int | None,
    kwargs: dict[str, Any],
    seed: int,
    fingerprint: str,
) -> Cell:
    """One cell in a worker: run with the parent's ``fingerprint`` and handed back. Its splits
    come from ``splits_dir/splits`` when another cell of the same ``m`` has computed them there."""
    from fwm_gym.experiments.predictors import resolve_predictor
    from fwm_gym.experiments.rollout import cached_splits, run_cell

    w = get_world(world)
    predictor = resolve_predictor(pname, w, m, **kwargs)
    horizon = max(ks)
    splits = cached_splits(w, m, horizon, sequences, seed, splits_dir)
    cell = run_cell(w, predictor, pname, m, horizon, sequences, ks, rows_per_call(pname, batch), splits, None, seed)
    cell.fingerprint = fingerprint
    return cell


def check_parallel(pending: list[Pending], out: str | Path | None) -> None:
    """Refuse what workers cannot run as asked: a world that is not the registry's (a worker
    gets a world by name) and two cells kept in one file (a name listed twice, or two names
    with the same slug)."""
    seen: dict[Path, CellKey] = {}
    for w, p, m, _ in pending:
        if get_world(w.name) is not w:
            raise ValueError(
                f"jobs > 1 and --executor ray run registered worlds only (a worker looks {w.name!r} up by name); run this World with jobs=1"
            )
        path = cell_path(out if out is not None else ".", w.name, p, m)
        if path in seen:
            raise ValueError(f"Cells {seen[path]} and {(w.name, p, m)} would both be kept in {path}; list each predictor and m once")
        seen[path] = (w.name, p, m)


def _keep_splits(out: str | Path, cell: Cell, sequences: int) -> None:
    """Keep a cell's reference splits under ``out/splits``, as a local run would have."""
    path = splits_path(out, cell.world, cell.m, cell.horizon, sequences, cell.seed)
    if get_world(cell.world).has_split and not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        np.save(path, cell.split)


def _submit(pool: Executor, order: list[Pending], sequences: int, splits_dir: str | None, options: dict[str, Any]) -> dict[Future, CellKey]:
    """One task per cell, in ``order``."""
    futures = {}
    for w, p, m, ks in order:
        args = (w.name, p, m, ks, sequences, splits_dir, options["batch"], llm_kwargs(p, options["predictor_kwargs"]), options["seed"])
        futures[pool.submit(_grid_worker, *args, options["fingerprints"][(p, m)])] = (w.name, p, m)
    return futures


def run_cells(
    pending: list[Pending],
    jobs: int,
    sequences: int,
    out: str | Path | None,
    batch: int | None,
    predictor_kwargs: Mapping[str, Any] | None,
    seed: int,
    progress: bool,
    fresh: bool,
    fingerprints: Mapping[tuple[str, int], str],
    executor: str = "local",
    address: str | None = None,
) -> dict[CellKey, Cell]:
    """Run the ``pending`` cells as tasks, the costliest first, each with its predictor's entry
    of ``fingerprints``; each finished cell is saved under ``out`` (when given) as it comes
    back. ``fresh``: the kept splits of these cells are computed again. ``executor``:
    ``"local"`` (``jobs`` spawned processes, each on its share of the cores' torch threads) or
    ``"ray"`` (the cluster at ``address``)."""
    from tqdm.auto import tqdm

    if fresh and out is not None:
        for w, _, m, ks in pending:
            splits_path(out, w.name, m, max(ks), sequences, seed).unlink(missing_ok=True)
    order = sorted(pending, key=lambda c: -cell_cost(c[1], max(c[3]), sequences))
    workers = min(jobs, len(order))
    options = {"batch": batch, "predictor_kwargs": predictor_kwargs, "seed": seed, "fingerprints": fingerprints}
    cells: dict[CellKey, Cell] = {}
    with open_executor(executor, workers, address, threads=max(1, cpu_cores() // workers)) as pool:
        splits_dir = str(out) if pool.shared_files and out is not None else None
        desc = f"eval ({pool.workers} {'processes' if pool.kind == 'local' else 'Ray workers'})"
        futures = _submit(pool, order, sequences, splits_dir, options)
        with tqdm(total=len(order), desc=desc, unit="cell", disable=not progress) as bar:
            for future in as_completed(futures):
                cell = future.result()  # a worker's error is raised here
                key = futures[future]
                cells[key] = cell
                if out is not None:
                    cell.save(cell_path(out, *key))
                    _keep_splits(out, cell, sequences)
                bar.set_postfix_str(f"done {key[0]} {key[1]} m={key[2]}")
                bar.update(1)
    return cells
