"""A dask.distributed client for sweeps: a LocalCluster of single-threaded worker processes, or
an existing cluster's scheduler.

Training (:mod:`agents.core.sweep`) and analysis (``volatility analyze --workers``) both get
their client here, so ``--workers N`` and ``--scheduler ADDRESS`` mean the same everywhere.
dask.distributed is the engine: its scheduler places the tasks, restarts a killed worker and
retries the task that worker held (``distributed.scheduler.allowed-failures``, default 3). It
is an optional extra (``pip install -e ".[distributed]"``), imported only here and in the
tasks a cluster runs: without it ``--workers``/``--scheduler`` are :data:`MISSING`, one line.
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Iterator
from typing import Any

__all__ = ["ClusterError", "cluster_client", "WORKER_ENV", "MISSING"]

MISSING = ("--workers/--scheduler need dask.distributed, an optional extra: pip install -e "
           "'.[distributed]' (or pip install 'crowd-volatility[distributed]')")
"""The one line said where dask.distributed is not installed (the ``distributed`` extra of
``pyproject.toml``; nothing on one machine needs it)."""

WORKER_ENV = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1",
              "NUMBA_NUM_THREADS": "1"}
"""Environment of the LocalCluster's worker processes: one thread each (a task sets torch's own
thread count as ``--threads`` says), so W workers use W cores."""


class ClusterError(RuntimeError):
    """A cluster that cannot be started or reached (a one-line message naming the fix)."""


@contextlib.contextmanager
def cluster_client(workers: int | None = None, scheduler: str | None = None, *,
                   timeout: float | str | None = None) -> Iterator[Any]:
    """A :class:`distributed.Client` for the life of the block.

    ``workers``: start a LocalCluster of that many worker processes, one thread each (closed
    with the block); ``scheduler``: connect to an existing scheduler (``tcp://host:8786``;
    the cluster is left running). Exactly one of the two. Raise :class:`ClusterError` if
    distributed is missing, the arguments are wrong or the scheduler cannot be reached within
    ``timeout`` (seconds or a dask duration such as ``"5s"``; default dask's
    ``distributed.comm.timeouts.connect``, 30 s unless configured, e.g. with the environment
    variable ``DASK_DISTRIBUTED__COMM__TIMEOUTS__CONNECT=5s``).
    """
    if (workers is None) == (scheduler is None):
        raise ClusterError("give either --workers N (a local cluster) or --scheduler ADDRESS "
                           "(an existing one), not both")
    if workers is not None and workers < 1:
        raise ClusterError(f"--workers must be >= 1, got {workers}")
    try:
        import distributed
    except ImportError:
        raise ClusterError(MISSING) from None
    if scheduler is not None:
        try:
            client = distributed.Client(scheduler, **({} if timeout is None
                                                      else {"timeout": timeout}))
        except (OSError, TimeoutError, ValueError) as error:
            reason = str(error).splitlines()[0] if str(error) else type(error).__name__
            raise ClusterError(f"cannot reach the dask scheduler at {scheduler!r} ({reason}); "
                               "start one (`dask scheduler` and `dask worker ADDRESS "
                               "--nthreads 1`) or use --workers N for a local cluster"
                               ) from None
        try:
            yield client
        finally:
            client.close()
        return
    cluster = distributed.LocalCluster(
        n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None,
        scheduler_kwargs={"dashboard_address": "127.0.0.1:0"},  # its HTTP routes: any free port
        silence_logs=logging.ERROR, env=dict(WORKER_ENV))
    client = distributed.Client(cluster)
    try:
        yield client
    finally:
        client.close()
        cluster.close()
