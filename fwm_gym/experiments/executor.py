"""Where the experiments' cells run: local worker processes, or tasks on a Ray cluster.

``collect``, ``eval`` and ``fidelity`` cut their work into tasks whose results depend on their
arguments alone (every sequence and start is seeded by its index), so any executor gives the
same rows; the caller orders the results, not the executor. Both executors hand back
:class:`concurrent.futures.Future` objects, so the callers wait on them with
:func:`concurrent.futures.as_completed` alike.

* ``local``: a :class:`~concurrent.futures.ProcessPoolExecutor` of ``jobs`` *spawned*
  processes (a fresh interpreter each: no forked torch or pymunk state), each with ``threads``
  torch threads. Workers see this machine's files (:attr:`Executor.shared_files`).
* ``ray``: each task a Ray task asking ``cpus`` CPUs (torch gets as many threads), on the
  cluster at ``address``, resolved as :func:`ray.init` does (``None``: the one ``RAY_ADDRESS``
  names, else the one ``ray start`` runs here, else a local instance started for the command;
  ``"auto"``: the one ``ray start`` runs here; ``ray://host:10001``: Ray Client). Workers may be other machines, so results travel through Ray's object store and
  the caller writes the files; :meth:`Executor.put` shares a large argument once. Ray is an
  optional dependency (``pip install 'fwm-gym[ray]'``); Ray is shut down at the end only when
  this module started it.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import socket
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ProcessPoolExecutor
from typing import Any, Protocol

__all__ = ["EXECUTORS", "Executor", "LocalExecutor", "RayExecutor", "cpu_cores", "import_ray", "open_executor"]

EXECUTORS = ("local", "ray")


def cpu_cores() -> int:
    """The cores this process may run on (its affinity where the OS tells it)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


class Executor(Protocol):
    """What the experiments ask of an executor."""

    kind: str
    workers: int  # tasks that run at the same time (at most)
    shared_files: bool  # whether the workers read and write this machine's files

    def submit(self, fn: Callable[..., Any], /, *args: Any) -> Future:
        """Run ``fn(*args)`` (a module-level function) in a worker."""
        ...

    def put(self, value: Any) -> Any:
        """``value`` as a task argument: itself, or a handle that the worker receives as it."""
        ...

    def cancel(self) -> None:
        """Drop the tasks that have not started (on an error: the queued ones do not run on)."""
        ...


_THREADS: list[int] = []  # a worker process's torch threads, once set


def _set_threads(threads: int) -> None:
    """Give torch ``threads`` threads in this worker process (once per process)."""
    if [threads] != _THREADS:
        import torch

        torch.set_num_threads(threads)
        _THREADS[:] = [threads]


def _task(threads: int, fn: Callable[..., Any], *args: Any) -> Any:
    """A Ray task's body: the torch threads set, then ``fn(*args)``."""
    _set_threads(threads)
    return fn(*args)


class LocalExecutor:
    """``jobs`` spawned processes of this machine, each with ``threads`` torch threads."""

    kind = "local"
    shared_files = True

    def __init__(self, jobs: int, threads: int = 1):
        if jobs < 1 or threads < 1:
            raise ValueError(f"Expected jobs >= 1 and threads >= 1, got {jobs}, {threads}")
        self.workers, self.threads = jobs, threads
        context = multiprocessing.get_context("spawn")  # a fresh interpreter per worker
        self._pool = ProcessPoolExecutor(jobs, mp_context=context, initializer=_set_threads, initargs=(threads,))

    def submit(self, fn: Callable[..., Any], /, *args: Any) -> Future:
        return self._pool.submit(fn, *args)

    def put(self, value: Any) -> Any:
        return value

    def cancel(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)

    def close(self) -> None:
        self._pool.shutdown(wait=True)


def import_ray() -> Any:
    """The ``ray`` module, or an ImportError that names the install command."""
    try:
        import ray
    except ImportError as exc:
        raise ImportError("--executor ray needs Ray, which is not installed: pip install 'fwm-gym[ray]' (or pip install 'ray>=2.9')") from exc
    return ray


def _check_reachable(address: str | None, timeout_s: float = 5.0) -> None:
    """Refuse a ``HOST:PORT`` (or ``ray://HOST:PORT``) address where nothing listens, at once:
    :func:`ray.init` would retry it for minutes."""
    if address is None or address == "auto" or address.startswith("local"):
        return
    host, sep, port = address.removeprefix("ray://").rpartition(":")
    if not sep or not port.isdigit():
        raise ValueError(f"Expected a Ray address 'auto', 'HOST:PORT' or 'ray://HOST:PORT', got {address!r}")
    try:
        socket.create_connection((host, int(port)), timeout=timeout_s).close()
    except OSError as exc:
        raise ValueError(f"No Ray cluster answers at {address!r} ({exc}); start one with: ray start --head --port={port}") from None


class RayExecutor:
    """Tasks on a Ray cluster, each asking ``cpus`` CPUs (and as many torch threads).

    Args:
        address: the cluster (see the module docstring); ignored when this process is already
            connected to one (:func:`ray.is_initialized`).
        cpus: CPUs per task.
    """

    kind = "ray"
    shared_files = False

    def __init__(self, address: str | None = None, cpus: int = 1):
        if cpus < 1:
            raise ValueError(f"Expected cpus >= 1 per Ray task, got {cpus}")
        self._ray = ray = import_ray()
        self.started = not ray.is_initialized()
        if self.started:
            _check_reachable(address)
            try:
                ray.init(address=address, include_dashboard=False, logging_level="WARNING", log_to_driver=False)
            except (ConnectionError, RuntimeError) as exc:
                one_line = " ".join(str(exc).split())
                raise ValueError(f"Could not start or reach a Ray cluster at address={address!r}: {one_line}") from exc
        self.cpus = cpus
        self.workers = max(1, int(ray.cluster_resources().get("CPU", 1)) // cpus)
        self._remote = ray.remote(num_cpus=cpus, max_retries=0)(_task)
        self._refs: list[Any] = []

    def submit(self, fn: Callable[..., Any], /, *args: Any) -> Future:
        ref = self._remote.remote(self.cpus, fn, *args)
        self._refs.append(ref)
        return ref.future()

    def put(self, value: Any) -> Any:
        return self._ray.put(value)

    def cancel(self) -> None:
        if not self._refs:
            return
        _, pending = self._ray.wait(self._refs, num_returns=len(self._refs), timeout=0)
        for ref in pending:
            self._ray.cancel(ref, force=True)

    def close(self) -> None:
        self._refs.clear()
        if self.started:
            self._ray.shutdown()


@contextlib.contextmanager
def open_executor(kind: str = "local", jobs: int = 1, address: str | None = None, threads: int = 1, cpus: int = 1) -> Iterator[Executor]:
    """An executor for the duration of a ``with`` block (closed after it).

    Args:
        kind: ``"local"`` (``jobs`` processes with ``threads`` torch threads each) or ``"ray"``
            (``address``; ``cpus`` CPUs per task).

    Raises:
        ValueError: an unknown ``kind``, or counts below 1.
        ImportError: ``"ray"`` without Ray installed.
    """
    if kind not in EXECUTORS:
        raise ValueError(f"Expected an executor among {list(EXECUTORS)}, got {kind!r}")
    executor: LocalExecutor | RayExecutor = LocalExecutor(jobs, threads) if kind == "local" else RayExecutor(address, cpus)
    try:
        yield executor
    except BaseException:
        executor.cancel()
        raise
    finally:
        executor.close()
