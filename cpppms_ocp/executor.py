"""One executor for every sweep: a local process pool, or Dask distributed.

Tasks are plain data (dicts of numbers and strings); the work function runs in the
workers, which rebuild their CasADi Functions from the parameters (cached per
process; compiled libraries are cached on disk, see :mod:`cpppms_ocp.compiled`), so
no CasADi object is pickled. Results stream back as tasks finish, in completion
order, as ``(key, value, error)``: a task that raises, or whose worker dies, yields
its error text and the sweep goes on.
"""

from __future__ import annotations

import concurrent.futures as cf
import ctypes
import ctypes.util
import multiprocessing as mp
import os
import signal
import sys
import traceback
from collections.abc import Callable, Iterable, Iterator
from typing import Any

from .errors import OptionError
from .options import checked_keywords

__all__ = [
    "DaskExecutor",
    "Executor",
    "LocalExecutor",
    "SerialExecutor",
    "die_with_parent",
    "make_executor",
]

#: seconds to wait for a Dask scheduler before giving up
CONNECT_TIMEOUT = 5.0


def die_with_parent(parent_pid: int) -> None:
    """Worker initializer: the worker is killed when its parent dies, even by SIGKILL
    (Linux ``prctl(PR_SET_PDEATHSIG, SIGKILL)``; elsewhere a no-op).

    Parameters
    ----------
    parent_pid : int
        The parent's process id (a worker whose parent is already gone exits).
    """
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
            libc.prctl(1, signal.SIGKILL, 0, 0, 0)  # PR_SET_PDEATHSIG = 1
        except (OSError, AttributeError):  # pragma: no cover - unusual libc
            pass
    if os.getppid() != parent_pid:  # the parent died before the prctl
        os._exit(1)


def _guarded(fn: Callable[[Any], Any], task: Any) -> tuple[Any, str | None]:
    try:
        return fn(task), None
    except Exception as exc:  # reported per task, never lost
        return None, f"{type(exc).__name__}: {exc}\n{traceback.format_exc(limit=3)}"


class Executor:
    """Base class. ``map(fn, tasks, key)`` yields ``(key(task), value, error)``."""

    name = "executor"
    workers = 1

    def map(
        self, fn, tasks: Iterable[Any], key=lambda t: t
    ) -> Iterator[tuple[Any, Any, str | None]]:
        raise NotImplementedError

    def close(self) -> None:
        pass

    def gather(self, fn, tasks: list[dict], what: str = "chunk") -> list[Any]:
        """Run ``fn`` on every task (dicts with an ``"i"`` key) and return the values in
        task order; a failed task raises with its error."""
        values = {}
        for i, value, err in self.map(fn, tasks, key=lambda t: t["i"]):
            if err is not None:
                raise RuntimeError(f"{what} {i} failed: {err}")
            values[i] = value
        return [values[t["i"]] for t in tasks]

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def describe(self) -> str:
        return f"{self.name} ({self.workers} workers)"


class SerialExecutor(Executor):
    """In-process, one task after the other (debugging, tiny sweeps)."""

    name = "serial"

    def map(self, fn, tasks, key=lambda t: t):
        for t in tasks:
            value, err = _guarded(fn, t)
            yield key(t), value, err


class LocalExecutor(Executor):
    """A local process pool (``spawn`` start: workers import the package afresh).

    Parameters
    ----------
    workers : int, optional
        Worker processes (default: the number of cores).
    """

    name = "local pool"

    def __init__(self, workers: int | None = None):
        n = workers or os.cpu_count() or 1
        if not (isinstance(n, int) and n >= 1):
            raise OptionError(f"workers = {workers!r} must be an integer >= 1")
        self.workers = n
        self._ctx = mp.get_context("spawn")
        self._pool: cf.ProcessPoolExecutor | None = None

    def _ensure(self) -> cf.ProcessPoolExecutor:
        if self._pool is None:
            self._pool = self._new_pool(self.workers)
        return self._pool

    def _new_pool(self, n: int) -> cf.ProcessPoolExecutor:
        # workers die with this process, SIGKILL included (no orphaned pool)
        return cf.ProcessPoolExecutor(
            n, mp_context=self._ctx, initializer=die_with_parent, initargs=(os.getpid(),)
        )

    def map(self, fn, tasks, key=lambda t: t):
        pool = self._ensure()
        futures = {pool.submit(_guarded, fn, t): t for t in tasks}
        unfinished = []
        for fut in cf.as_completed(futures):
            t = futures[fut]
            try:
                value, err = fut.result()
            except cf.process.BrokenProcessPool:
                unfinished.append(t)  # a worker died; which task killed it is not known yet
                continue
            yield key(t), value, err
        if unfinished:
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = None
            # retry each alone in a fresh single-worker pool: a task that kills its worker
            # again is the culprit and is reported; the others complete normally
            for t in unfinished:
                with self._new_pool(1) as solo:
                    try:
                        value, err = solo.submit(_guarded, fn, t).result()
                    except cf.process.BrokenProcessPool as exc:
                        value, err = None, f"worker died while running this task: {exc}"
                yield key(t), value, err

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None


class DaskExecutor(Executor):
    """Dask distributed: a scheduler address, or a local cluster of ``local`` workers.

    Parameters
    ----------
    scheduler : str, optional
        Address of a running scheduler, ``tcp://host:port``.
    local : int, optional
        Start a local cluster with this many workers instead.
    """

    name = "dask"

    def __init__(self, scheduler: str | None = None, local: int | None = None):
        try:
            from dask.distributed import Client, LocalCluster
        except ImportError as exc:  # pragma: no cover - depends on the environment
            raise OptionError(
                "Dask is not installed; install it with: pip install -e '.[distributed]' "
                "(or pip install 'dask[distributed]')"
            ) from exc
        if (scheduler is None) == (local is None):
            raise OptionError("give exactly one of scheduler='tcp://host:port' or local=N")
        self._cluster = None
        if local is not None:
            if not (isinstance(local, int) and local >= 1):
                raise OptionError(f"dask_local = {local!r} must be an integer >= 1")
            self._cluster = LocalCluster(
                n_workers=local, threads_per_worker=1, processes=True, dashboard_address=None
            )
            self._client = Client(self._cluster)
            self.workers = local
            self.name = "dask LocalCluster"
        else:
            if not (isinstance(scheduler, str) and "://" in scheduler):
                raise OptionError(
                    f"scheduler = {scheduler!r} must be an address like tcp://host:port"
                )
            try:
                self._client = Client(scheduler, timeout=CONNECT_TIMEOUT)
            except (OSError, TimeoutError) as exc:
                raise OptionError(
                    f"cannot reach the Dask scheduler at {scheduler} within "
                    f"{CONNECT_TIMEOUT:g} s ({type(exc).__name__})"
                ) from None
            self.workers = len(self._client.scheduler_info().get("workers", {})) or 1
            self.name = f"dask at {scheduler}"

    def map(self, fn, tasks, key=lambda t: t):
        from dask.distributed import as_completed

        tasks = list(tasks)
        futures = [self._client.submit(_guarded, fn, t, pure=False) for t in tasks]
        index = {f.key: t for f, t in zip(futures, tasks)}
        for fut in as_completed(futures):
            t = index[fut.key]
            try:
                value, err = fut.result()
            except Exception as exc:  # worker lost, task killed
                value, err = None, f"{type(exc).__name__}: {exc}"
            yield key(t), value, err

    def close(self) -> None:
        self._client.close()
        if self._cluster is not None:
            self._cluster.close()


@checked_keywords
def make_executor(
    workers: int | None = None, scheduler: str | None = None, dask_local: int | None = None
) -> Executor:
    """The executor the command-line options ask for (a local pool by default).

    Parameters
    ----------
    workers : int, optional
        Local worker processes (0: in-process, serial).
    scheduler : str, optional
        Dask scheduler address.
    dask_local : int, optional
        Start a local Dask cluster with this many workers.

    Returns
    -------
    Executor
    """
    if scheduler is not None or dask_local is not None:
        if scheduler is not None and dask_local is not None:
            raise OptionError("give either --scheduler or --dask-local, not both")
        return DaskExecutor(scheduler=scheduler, local=dask_local)
    if workers == 0:
        return SerialExecutor()
    return LocalExecutor(workers)
