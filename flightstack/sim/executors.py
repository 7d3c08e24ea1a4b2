"""Where a campaign's runs execute: local worker processes or a Dask distributed cluster.

``local`` runs worker processes (spawned, each with one BLAS/OpenMP thread); ``dask`` submits the runs to a Dask
distributed cluster (a scheduler address, or a ``LocalCluster`` started for the campaign).
"""

from __future__ import annotations

import contextlib
import logging
import os
import uuid
from collections.abc import Iterator, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from flightstack.sim.campaign_runs import CampaignError, RunSpec, error_row, execute_run

if TYPE_CHECKING:
    pass

__all__ = [
    "EXECUTORS",
    "THREAD_ENV_VARS",
    "check_executor",
    "execute_runs",
    "local_pool",
    "single_thread_env",
]

log = logging.getLogger(__name__)

Array = NDArray[np.float64]

#: Allowed executors of :func:`flightstack.sim.campaign.run_campaign`.
EXECUTORS = ("local", "dask")
#: Environment variables set to ``1`` for the worker processes (one BLAS/OpenMP thread each).
THREAD_ENV_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS",
                   "VECLIB_MAXIMUM_THREADS")


# --------------------------------------------------------------------------------------------------------------------
# Executors


@contextlib.contextmanager
def single_thread_env() -> Iterator[None]:
    """Set :data:`THREAD_ENV_VARS` to ``1`` while the block runs (for the worker processes started in it).

    Spawned worker processes inherit the environment when they start, before they import NumPy, so their BLAS and
    OpenMP libraries start with one thread. The previous values are restored on exit.
    """
    saved = {name: os.environ.get(name) for name in THREAD_ENV_VARS}
    os.environ.update({name: "1" for name in THREAD_ENV_VARS})
    try:
        yield
    finally:
        for name, value in saved.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value


@contextlib.contextmanager
def local_pool(workers: int) -> Iterator[Any]:
    """A ``ProcessPoolExecutor`` of ``workers`` spawned single-threaded processes (see :func:`single_thread_env`).

    Parameters
    ----------
    workers : int
        Number of processes, >= 1.

    Yields
    ------
    concurrent.futures.ProcessPoolExecutor
    """
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    with single_thread_env():
        pool = ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"))
        try:
            yield pool
        except BaseException:
            pool.shutdown(wait=True, cancel_futures=True)
            raise
        else:
            pool.shutdown(wait=True)


def _run_local(specs: Sequence[RunSpec], workers: int, log_level: int) -> Iterator[dict[str, Any]]:
    from concurrent.futures import as_completed

    with local_pool(workers) as pool:
        futures = {pool.submit(execute_run, spec, log_level): spec for spec in specs}
        for future in as_completed(futures):
            try:
                yield future.result()
            except Exception as exc:  # the worker process died
                yield error_row(futures[future], exc)


def _run_dask(specs: Sequence[RunSpec], workers: int, log_level: int,
              scheduler: str | None) -> Iterator[dict[str, Any]]:
    from distributed import Client, LocalCluster, as_completed

    with contextlib.ExitStack() as stack:
        if scheduler:
            client = stack.enter_context(Client(scheduler))
        else:
            cluster = stack.enter_context(LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                                       dashboard_address=None))
            client = stack.enter_context(Client(cluster))
        log.info("dask client %s", client)
        token = uuid.uuid4().hex[:12]
        futures = {client.submit(execute_run, spec, log_level, pure=False, key=f"flightstack-{token}-{k}"): spec
                   for k, spec in enumerate(specs)}
        try:
            for future in as_completed(futures):
                try:
                    yield future.result()
                except Exception as exc:  # the worker died or the cluster failed the task
                    yield error_row(futures[future], exc)
        finally:
            client.cancel(list(futures))


def check_executor(executor: str, workers: int, scheduler: str | None) -> None:
    if executor not in EXECUTORS:
        raise CampaignError(f"unknown executor {executor!r}; use one of {', '.join(EXECUTORS)}")
    if workers < 1:
        raise CampaignError(f"--workers must be >= 1, got {workers}")
    if scheduler and executor != "dask":
        raise CampaignError("--scheduler needs --executor dask")


def execute_runs(specs: Sequence[RunSpec], *, workers: int = 1, executor: str = "local",
                 scheduler: str | None = None, log_level: int = logging.ERROR) -> Iterator[dict[str, Any]]:
    """Run campaign runs in parallel and yield their rows as they finish (in completion order).

    Parameters
    ----------
    specs : sequence of RunSpec
    workers : int
        Worker processes (``local``) or ``LocalCluster`` workers (``dask`` without a scheduler), >= 1.
    executor : str
        ``local`` or ``dask``.
    scheduler : str, optional
        Address of a running Dask scheduler (``dask`` only), e.g. ``tcp://10.0.0.5:8786``; the cluster's workers
        must have flightstack installed.
    log_level : int
        Log level of the ``flightstack`` loggers in the workers.

    Yields
    ------
    dict
        One row per run (see :func:`execute_run`).

    Raises
    ------
    CampaignError
        On an unknown executor, fewer than one worker, or a scheduler without the ``dask`` executor.
    """
    check_executor(executor, workers, scheduler)
    if not specs:
        return
    if executor == "local":
        yield from _run_local(specs, workers, log_level)
    else:
        yield from _run_dask(specs, workers, log_level, scheduler)
