"""The fidelity benchmark's work as tasks on local processes or a Ray cluster
(:mod:`fwm_gym.experiments.executor`), with the results of a serial run.

First the starts not kept yet, in pieces of consecutive indices (a start depends on its index
alone); each cell's starts are kept in the cache folder once all its pieces are back. Then
every predictor's rollouts, in pieces of whole serial batches (:func:`piece`), the LLM's (the
costliest) first: the rows of a piece are those a serial run batches together, so its results
are a serial run's. Local workers read a cell's starts from the cache folder (once per
process); Ray tasks, which may run on machines without it, get them through Ray's object store.
"""

from __future__ import annotations

import json
import math
import tempfile
from concurrent.futures import Future, as_completed
from dataclasses import replace
from typing import Any

from fwm_gym.experiments.executor import Executor, cpu_cores, open_executor
from fwm_gym.experiments.fidelity_starts import Start, Starts, cached_starts, record_range, record_starts, save_starts
from fwm_gym.experiments.open_loop import FidelityCell, OpenLoop, Plan, concat, is_stochastic, open_loop
from fwm_gym.experiments.predictors import is_llm

__all__ = ["piece", "run_parallel"]

Results = dict[FidelityCell, tuple[Starts, dict[str, OpenLoop]]]

# A worker process's predictors (with their slots) and starts, kept between its tasks.
_WORKER_PREDICTORS: dict[tuple[str, str, int, str], tuple[Any, list[int]]] = {}
_WORKER_STARTS: dict[tuple[str, str, int, int, int, int, str], Starts] = {}


def _worker_starts(world: str, policy: str, n: int, m: int, k: int, seed: int, cache: str) -> Starts:
    """A cell's starts from the cache folder, held while the tasks of that cell come."""
    key = (world, policy, n, m, k, seed, cache)
    if key not in _WORKER_STARTS:
        _WORKER_STARTS.clear()  # one cell's starts held at a time (the tasks come cell by cell)
        _WORKER_STARTS[key] = record_starts(world, policy, n, m, k, seed, cache)
    return _WORKER_STARTS[key]


def piece(stochastic: bool, batch: int, samples: int) -> int:
    """Starts per rollout task of a predictor: a whole number of a serial run's batches of
    ``batch`` rows, so that each row is batched with the same rows as in a serial run. A
    ``stochastic`` one (:func:`is_stochastic`) has ``samples`` rows per start."""
    return batch // math.gcd(batch, samples) if stochastic else batch


def _open_loop_worker(source: Starts | tuple[Any, ...], name: str, kwargs: dict[str, Any], lo: int, hi: int, samples: int, batch: int) -> OpenLoop:
    """One predictor's rollouts of starts ``lo:hi`` of a cell (a task); ``source``: the cell's
    starts, or the key of :func:`_worker_starts` that reads them from the cache folder."""
    from fwm_gym.experiments.predictors import resolve_predictor

    starts = source if isinstance(source, Starts) else _worker_starts(*source)
    key = (name, starts.world, starts.m, json.dumps(kwargs, sort_keys=True, default=str))
    if key not in _WORKER_PREDICTORS:
        _WORKER_PREDICTORS[key] = (resolve_predictor(name, starts.world, starts.m, **kwargs), [])
    predictor, slots = _WORKER_PREDICTORS[key]
    part = replace(starts, starts=starts.starts[lo:hi])
    return open_loop(part, predictor, samples if is_stochastic(name, predictor) else 1, batch, slots)


def _stochastic(plan: Plan) -> dict[str, bool]:
    """Whether each predictor runs ``samples`` rollouts per start, every non-LLM predictor
    built here first (an unknown world, missing weights: an error before any start). The LLMs
    are loaded in the workers only."""
    from fwm_gym.experiments.predictors import resolve_predictor
    from fwm_gym.predict import PREDICTORS

    bad = [n for n in plan.names if n.partition(":")[0] not in (*PREDICTORS, "mlp", "lstm", "knn") and not n.startswith("llm-")]
    if bad:
        raise ValueError(f"jobs > 1 and --executor ray run the predictor names of the CLI (a worker builds each by name; no 'vae:'), got {bad}")
    stochastic = {name: True for name in plan.names if is_llm(name)}
    for world in dict.fromkeys(w for w, _ in plan.cells):
        for name in plan.names:
            if not is_llm(name):
                stochastic[name] = is_stochastic(name, resolve_predictor(name, world, plan.m))
    return stochastic


def _record(pool: Executor, plan: Plan, folder: str, record_piece: int) -> dict[FidelityCell, Starts]:
    """Every cell's starts: those kept in ``folder``, the others recorded in pieces of
    ``record_piece`` (some cells' take far longer: CartPole-v1's random starts often end early
    and are tried again), each cell kept in ``folder`` when done."""
    from tqdm.auto import tqdm

    n_starts, m, k, seed = plan.n_starts, plan.m, plan.k, plan.seed
    kept = {cell: cached_starts(*cell, n_starts, m, k, seed, folder) for cell in plan.cells}
    starts = {cell: got for cell, got in kept.items() if got is not None}
    record = {
        pool.submit(record_range, *cell, lo, min(lo + record_piece, n_starts), m, k, seed): (cell, lo)
        for cell in plan.cells
        if cell not in starts
        for lo in range(0, n_starts, record_piece)
    }
    pieces: dict[FidelityCell, dict[int, list[Start]]] = {}
    desc = f"starts ({pool.workers} {'processes' if pool.kind == 'local' else 'Ray workers'})"
    for future in tqdm(as_completed(record), total=len(record), desc=desc, unit="piece", disable=not plan.progress):
        cell, lo = record[future]
        pieces.setdefault(cell, {})[lo] = future.result()
        if len(pieces[cell]) == -(-n_starts // record_piece):
            recorded = [st for _, part in sorted(pieces[cell].items()) for st in part]
            starts[cell] = Starts(*cell, m, k, seed, recorded, n_starts)
            save_starts(folder, starts[cell])
    return starts


def _roll(
    pool: Executor, plan: Plan, starts: dict[FidelityCell, Starts], folder: str, stochastic: dict[str, bool]
) -> dict[tuple[FidelityCell, str], OpenLoop]:
    """Every predictor's rollouts of every cell's starts, in pieces, the LLM's first."""
    from tqdm.auto import tqdm

    source: dict[FidelityCell, Any] = {}
    for cell in plan.cells:  # the starts themselves through Ray's object store, once; local workers read the folder
        key = (*cell, plan.n_starts, plan.m, plan.k, plan.seed, folder)
        source[cell] = key if pool.shared_files else pool.put(starts[cell])
    futures: dict[Future, tuple[FidelityCell, str, int]] = {}
    for name in sorted(plan.names, key=lambda n: not is_llm(n)):  # the costliest first
        per = piece(stochastic[name], plan.batch, plan.samples)
        for cell in plan.cells:
            for lo in range(0, len(starts[cell].starts), per):
                hi = min(lo + per, len(starts[cell].starts))
                futures[pool.submit(_open_loop_worker, source[cell], name, plan.kwargs(name), lo, hi, plan.samples, plan.batch)] = (cell, name, lo)
    parts: dict[tuple[FidelityCell, str], dict[int, OpenLoop]] = {}
    desc = f"open loop ({pool.workers} {'processes' if pool.kind == 'local' else 'Ray workers'})"
    for future in tqdm(as_completed(futures), total=len(futures), desc=desc, unit="piece", disable=not plan.progress):
        cell, name, lo = futures[future]
        parts.setdefault((cell, name), {})[lo] = future.result()  # a worker's error is raised here
    return {key: concat([p for _, p in sorted(got.items())]) for key, got in parts.items()}


def run_parallel(plan: Plan, jobs: int, record_piece: int, executor: str = "local", address: str | None = None) -> Results:
    """Every cell's starts and each predictor's rollouts of them, as tasks: ``jobs`` spawned
    processes (``executor="local"``) or the Ray cluster at ``address`` (``"ray"``). The
    starts are kept in ``plan.cache`` (a temporary folder when ``None``)."""
    stochastic = _stochastic(plan)
    with tempfile.TemporaryDirectory(prefix="fwm_fidelity_") as tmp:
        folder = str(plan.cache if plan.cache is not None else tmp)
        with open_executor(executor, jobs, address, threads=max(1, cpu_cores() // jobs)) as pool:
            starts = _record(pool, plan, folder, record_piece)
            rolled = _roll(pool, plan, starts, folder, stochastic)
    return {cell: (starts[cell], {name: rolled[(cell, name)] for name in plan.names if (cell, name) in rolled}) for cell in plan.cells}
