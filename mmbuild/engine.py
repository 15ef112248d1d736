"""Where per-scan work runs: in this process (:class:`LocalEngine`) or as tasks on a Dask
cluster (:class:`DaskEngine`).

Stages hand an engine a function of one item and the items: :meth:`~LocalEngine.map`
returns the results in order (the first failure, in item order, is raised),
:meth:`~LocalEngine.try_map` returns an :class:`Outcome` per item (a scan's fault is
recorded, not fatal), and :meth:`~LocalEngine.total` sums per-item partial results (arrays or
tuples of arrays) — in order on one machine, as a tree of pairwise sums on a cluster, so no
node ever holds more than two partial sums. On a cluster the function and its captured state
are serialised (cloudpickle) and every file it reads or writes must be on a file system the
workers share.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from typing import Callable, Iterable

from mmbuild.errors import SCAN_FAULTS, InputError

__all__ = ["Outcome", "LocalEngine", "DaskEngine", "add_partials", "start_engine"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Outcome:
    """The result of one item: ``value``, or the ``error`` it raised (one of the faults)."""

    value: object = None
    error: BaseException | None = None

    @property
    def ok(self) -> bool:
        return self.error is None


def add_partials(a, b):
    """Sum of two partial results: numbers, arrays, or tuples / lists of them (elementwise);
    ``None`` is the empty sum."""
    if a is None:
        return b
    if b is None:
        return a
    if isinstance(a, (tuple, list)):
        return type(a)(add_partials(x, y) for x, y in zip(a, b))
    return a + b


def _identity_bar(iterable, **kw):
    return iterable


class LocalEngine:
    """Runs every item in this process, in order (the reference behaviour).

    Parameters
    ----------
    progress : callable, optional
        ``progress(iterable, desc=..., total=...)``: a progress bar per stage.
    threads : int, optional
        Threads for the maps whose caller marks them ``threaded`` (default: the number of
        cores).
    """

    workers = 1

    def __init__(self, progress: Callable | None = None, *, threads: int | None = None):
        self.bar = progress or _identity_bar
        self.threads = int(threads) if threads is not None else (os.cpu_count() or 1)
        if self.threads < 1:
            raise InputError("threads", f"must be at least 1, got {threads}")

    def map(self, fn: Callable, items: Iterable, *, desc: str | None = None) -> list:
        return [fn(x) for x in self.bar(list(items), desc=desc)]

    def try_map(self, fn: Callable, items: Iterable, *, desc: str | None = None, faults=SCAN_FAULTS,
                threaded: bool = False) -> list:
        """An :class:`Outcome` per item, in order.

        ``threaded``: ``fn`` is thread-safe and spends its time where Python's lock is released
        (NumPy, k-d tree queries), so the items run in ``threads`` threads, with BLAS held to one
        thread meanwhile (measured: two registrations at once on two cores take half the time
        of one after the other with BLAS on both cores).
        """
        items = list(items)

        def one(x):
            try:
                return Outcome(fn(x))
            except faults as exc:
                return Outcome(error=exc)

        n = min(self.threads, len(items)) if threaded else 1
        if n <= 1:
            return [one(x) for x in self.bar(items, desc=desc)]
        from concurrent.futures import ThreadPoolExecutor

        from threadpoolctl import threadpool_limits

        with threadpool_limits(1), ThreadPoolExecutor(n, thread_name_prefix="mmbuild") as pool:
            return list(self.bar(pool.map(one, items), desc=desc, total=len(items)))

    def total(self, fn: Callable, items: Iterable, *, desc: str | None = None):
        acc = None
        for x in self.bar(list(items), desc=desc):
            acc = add_partials(acc, fn(x))
        return acc

    def close(self) -> None:
        pass


class DaskEngine:
    """Runs items as tasks of a ``distributed.Client`` (a task lost with its worker is rerun
    elsewhere; every task writes only its own files, atomically).

    Parameters
    ----------
    client : distributed.Client
    progress : callable, optional
        ``progress(iterable, desc=...)``, advanced as tasks finish.
    own_cluster : object, optional
        A cluster this engine started (closed with it).
    """

    def __init__(self, client, *, progress: Callable | None = None, own_cluster=None):
        self.client = client
        self.bar = progress or _identity_bar
        self._cluster = own_cluster

    @property
    def workers(self) -> int:
        return max(1, len(self.client.scheduler_info().get("workers", {})))

    @property
    def dashboard_link(self) -> str | None:
        return getattr(self.client, "dashboard_link", None)

    def _wait(self, futures, desc):
        from distributed import as_completed

        for _ in self.bar(as_completed(futures), desc=desc, total=len(futures)):
            pass

    def _submit(self, fn, items):
        items = list(items)
        return self.client.map(fn, items, pure=False) if items else []

    def map(self, fn: Callable, items: Iterable, *, desc: str | None = None) -> list:
        futures = self._submit(fn, items)
        self._wait(futures, desc)
        return [f.result() for f in futures]  # the first failure in item order is raised

    def try_map(self, fn: Callable, items: Iterable, *, desc: str | None = None, faults=SCAN_FAULTS,
                threaded: bool = False) -> list:
        """An :class:`Outcome` per item, in order (``threaded`` is ignored: the workers are
        single-threaded processes)."""
        futures = self._submit(fn, items)
        self._wait(futures, desc)
        out = []
        for f in futures:
            if f.status == "error":
                exc = f.exception()
                if not isinstance(exc, faults):
                    raise exc
                out.append(Outcome(error=exc))
            else:
                out.append(Outcome(f.result()))
        return out

    def total(self, fn: Callable, items: Iterable, *, desc: str | None = None):
        futures = self._submit(fn, items)
        if not futures:
            return None
        self._wait(futures, desc)
        level = futures
        while len(level) > 1:  # a tree of pairwise sums on the workers
            nxt = [self.client.submit(add_partials, level[i], level[i + 1], pure=False)
                   for i in range(0, len(level) - 1, 2)]
            if len(level) % 2:
                nxt.append(level[-1])
            level = nxt
        return level[0].result()

    def close(self) -> None:
        self.client.close()
        if self._cluster is not None:
            self._cluster.close()


def _single_threaded_plugin():
    """A worker plugin: one thread for OpenCV and BLAS in each worker process (a cluster's
    parallelism is its processes; threads inside them would oversubscribe the cores)."""
    from distributed.diagnostics.plugin import WorkerPlugin

    class SingleThreaded(WorkerPlugin):
        def setup(self, worker):
            import cv2
            from threadpoolctl import threadpool_limits

            cv2.setNumThreads(1)
            self._limits = threadpool_limits(limits=1)

    return SingleThreaded()


#: Up to this many cores one process is the faster default: its OpenCV, OpenImageIO, BLAS and
#: llvmpipe threads already use them, and separate worker processes only add their overhead
#: (100 scans on 2 cores: 390 s in one process, 474 s with two workers).
IN_PROCESS_CORES = 2


def start_engine(*, workers: int | None = None, scheduler: str | None = None,
                 progress: Callable | None = None):
    """An engine for ``workers`` single-threaded local worker processes, an existing cluster
    at ``scheduler`` (``tcp://host:port``), or this process (``workers=1``).

    Parameters
    ----------
    workers : int, optional
        Default: the number of cores, or 1 on a machine of at most :data:`IN_PROCESS_CORES`
        cores. 1: :class:`LocalEngine`.
    scheduler : str, optional
        Address of a running Dask scheduler (its workers must see the scans and the output
        folder).
    progress : callable, optional
    """
    if scheduler is None:
        cores = os.cpu_count() or 1
        n = int(workers) if workers is not None else (cores if cores > IN_PROCESS_CORES else 1)
        if n < 1:
            raise InputError("workers", f"must be at least 1, got {workers}")
        if n == 1:
            return LocalEngine(progress)
    try:
        from distributed import Client, LocalCluster
    except ImportError:  # pragma: no cover - distributed is a dependency
        raise InputError("workers", "running on a cluster needs the 'distributed' package "
                                    "(pip install 'dask[distributed]')") from None
    if scheduler is not None:
        try:
            client = Client(scheduler, timeout="30s")
        except (OSError, TimeoutError) as exc:
            raise InputError(scheduler, f"no Dask scheduler answers there ({exc})") from None
        engine = DaskEngine(client, progress=progress)
    else:
        one = {k: "1" for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "LP_NUM_THREADS")}
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=":0",
                               silence_logs=logging.WARNING, env=one)
        engine = DaskEngine(Client(cluster), progress=progress, own_cluster=cluster)
        engine.client.register_plugin(_single_threaded_plugin(), name="mmbuild-single-threaded")
    log.info("Dask cluster with %d worker(s); dashboard %s", engine.workers, engine.dashboard_link)
    return engine
