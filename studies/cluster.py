"""Where a study's tasks run: in process, on local worker processes, or on a Dask cluster
(issue #16; ``--workers N`` / ``--jobs N`` and ``--scheduler tcp://HOST:PORT`` of
``mavquad study basin``, ``mavquad reproduce``, ``mavquad tune``).

:func:`run_tasks` is ``[fn(t) for t in tasks]`` with the work spread out; the caller's results
do not depend on where they ran. A task should be coarse (a batch of vehicles flown on the
compiled path, seconds of work), and its result small (per-sample summaries, not records), so
the scheduler's per-task overhead (milliseconds) and the result traffic stay negligible and a
million samples are a matter of workers, not of the client's memory.

* ``scheduler=None`` and ``workers`` None or 1: in this process, Dask never imported (the core
  install has no Dask: ``pip install -e '.[cluster]'`` adds it).
* ``workers=N``: a ``distributed.LocalCluster`` of N single-threaded worker processes on
  127.0.0.1, started for the call and closed after (no dashboard, no port beyond loopback).
* ``scheduler="tcp://HOST:PORT"``: an existing cluster (``dask scheduler`` + ``dask worker``
  by hand, dask-jobqueue on Slurm, dask-kubernetes; docs/scaling.md). Its workers must have
  this package installed (``fn`` is sent by reference, as ``module.name``).

Worker loss: the scheduler reruns the lost worker's tasks on the others; a task that has been on
more than ``distributed.scheduler.allowed-failures`` dying workers fails the call (our
LocalCluster sets that to ``retries``; an existing cluster's scheduler keeps its own, default
3). A task that raises is rerun ``retries`` times, then its exception is raised here.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from typing import Callable, Iterable, Optional, Union

Progress = Union[None, str, Callable[[int, int], None]]

INSTALL_HINT = "pip install -e '.[cluster]'"


class ClusterError(OSError):
    """The tasks could not be run where asked: Dask missing, scheduler unreachable, workers lost.
    An ``OSError`` (an environment failure), so the command line reports it in one line, exit 2."""


def dask_available() -> bool:
    """Whether ``dask.distributed`` can be imported (without importing it)."""
    import importlib.util

    return importlib.util.find_spec("distributed") is not None


def run_tasks(fn: Callable, tasks: Iterable, *, scheduler: Optional[str] = None, workers: Optional[int] = None,
              retries: int = 2, progress: Progress = None) -> list:
    """``[fn(t) for t in tasks]``, in the order of ``tasks``, run where the module docstring says.

    ``fn`` must be a module-level function and the tasks and results picklable (they travel to
    worker processes). ``progress``: None; a label (a tqdm bar on stderr, a terminal only,
    :mod:`mavquad.progress`); or a callable ``progress(done, total)`` called as tasks finish.
    Raises :class:`ClusterError` (one line) when Dask is missing or the scheduler unreachable,
    ``ValueError`` on bad arguments; a task's own exception propagates.
    """
    tasks = list(tasks)
    _check_where(scheduler, workers, retries)
    if not tasks:
        return []
    tick, close = _ticker(progress, len(tasks))
    try:
        if scheduler is None and (workers is None or workers == 1):
            out = []
            for t in tasks:
                out.append(fn(t))
                tick()
            return out
        client, cluster = _connect(scheduler, workers, retries)
        try:
            return _run_on(client, fn, tasks, retries, tick)
        finally:
            client.close()
            if cluster is not None:
                cluster.close()
    finally:
        close()


def _check_where(scheduler: Optional[str], workers: Optional[int], retries: int) -> None:
    if scheduler is not None and (not isinstance(scheduler, str) or not scheduler.strip()):
        raise ValueError(f"scheduler must be an address such as tcp://HOST:PORT, got {scheduler!r}")
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
        raise ValueError(f"workers must be a positive integer, got {workers!r}")
    if scheduler is not None and workers is not None:
        raise ValueError("give either workers (a local cluster) or scheduler (an existing cluster), not both")
    if isinstance(retries, bool) or not isinstance(retries, int) or retries < 0:
        raise ValueError(f"retries must be an integer >= 0, got {retries!r}")


@contextlib.contextmanager
def task_map(*, scheduler: Optional[str] = None, workers: Optional[int] = None, retries: int = 2):
    """A ``map_fn(fn, tasks) -> list`` over one connection kept for the whole ``with`` block, for a
    caller that hands out work in many rounds (``mavquad tune``: a batch of trials per round,
    each round waiting on the previous one's results). Where it runs: as :func:`run_tasks`
    (``scheduler=None`` and ``workers`` None or 1: the built-in map, in this process). The
    LocalCluster of ``workers=N`` is started once, not once per round."""
    _check_where(scheduler, workers, retries)
    if scheduler is None and (workers is None or workers == 1):
        yield lambda fn, tasks: [fn(t) for t in tasks]
        return
    client, cluster = _connect(scheduler, workers, retries)
    try:
        yield lambda fn, tasks: _run_on(client, fn, list(tasks), retries, lambda: None) if tasks else []
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def _ticker(progress: Progress, total: int) -> tuple:
    """``(tick, close)``: call ``tick`` once per finished task, ``close`` at the end."""
    if progress is None:
        return (lambda: None), (lambda: None)
    if isinstance(progress, str):
        from mavquad.progress import bar

        it = bar(range(total), total=total, desc=progress, unit="task")
        # Running the iterator to its end closes the bar (it leaves no line behind).
        return (lambda: next(it, None)), (lambda: [None for _ in it])
    if not callable(progress):
        raise ValueError(f"progress must be None, a label or a callable(done, total), got {progress!r}")
    done = [0]

    def tick() -> None:
        done[0] += 1
        progress(done[0], total)

    return tick, (lambda: None)


def _connect(scheduler: Optional[str], workers: Optional[int], retries: int):
    """``(client, cluster)``; ``cluster`` is the LocalCluster we started (None for an existing one)."""
    try:
        import dask
        import distributed
    except ImportError:
        where = f"--scheduler {scheduler}" if scheduler else f"{workers} workers"
        raise ClusterError(f"dask[distributed] is not installed, needed for {where} ({INSTALL_HINT})") from None
    if scheduler is not None:
        # Probe first: a Client that failed to connect still tries to close itself when collected,
        # which blocks for seconds and prints a traceback at exit. The connect timeout is Dask's
        # own setting (distributed.comm.timeouts.connect, 30 s by default).
        try:
            asyncio.run(_probe(scheduler))
        except (OSError, TimeoutError, ValueError, TypeError) as exc:
            detail = " ".join(str(exc).split()) or type(exc).__name__
            raise ClusterError(f"no Dask scheduler reachable at {scheduler}: {detail}") from None
        return distributed.Client(scheduler, set_as_default=False), None
    with dask.config.set({"distributed.scheduler.allowed-failures": retries}):
        # Each worker's batches get its share of this machine's cores (studies.compiled
        # default_threads), not all of them: N workers x all cores would oversubscribe.
        share = max(1, _cores() // workers)
        cluster = distributed.LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                           env={"MAVQUAD_THREADS": str(share)},
                                           host="127.0.0.1", scheduler_port=0, dashboard_address=None,
                                           # no dashboard, and its HTTP endpoint on a free loopback
                                           # port (the default is a fixed 8787)
                                           scheduler_kwargs={"dashboard_address": "127.0.0.1:0"},
                                           silence_logs=logging.ERROR)
    try:
        return distributed.Client(cluster, set_as_default=False), cluster
    except BaseException:
        cluster.close()
        raise


def _cores() -> int:
    import os

    try:
        return len(os.sched_getaffinity(0)) or 1
    except (AttributeError, OSError):
        return os.cpu_count() or 1


async def _probe(address: str) -> None:
    from distributed.comm import connect

    comm = await connect(address)
    await comm.close()


def _run_on(client, fn: Callable, tasks: list, retries: int, tick: Callable[[], None]) -> list:
    from distributed import KilledWorker, as_completed

    futures = client.map(fn, tasks, pure=False, retries=retries)
    index = {f.key: i for i, f in enumerate(futures)}
    out: list = [None] * len(tasks)
    try:
        for fut, result in as_completed(futures, with_results=True, loop=client.loop):
            i = index[fut.key]
            out[i] = result
            futures[i] = None  # release it: the cluster may drop the result once we hold it
            tick()
    except KilledWorker as exc:
        raise ClusterError(f"workers kept dying under a task, giving up (more than "
                           f"distributed.scheduler.allowed-failures): {' '.join(str(exc).split())}") from None
    return out
