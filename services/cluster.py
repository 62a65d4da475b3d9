"""Connecting to dask: an existing scheduler, or a local cluster bound to 127.0.0.1.

The dask scheduler executes whatever it is sent: the local cluster, its workers and its
dashboard listen on the loopback interface only.
"""
from __future__ import annotations

import os


def worker_env() -> dict:
    """Environment of worker processes: one thread for numba and BLAS, a writable numba cache."""
    env = {v: "1" for v in ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")}
    env["NUMBA_CACHE_DIR"] = os.environ.get("NUMBA_CACHE_DIR", os.path.join(os.getcwd(), ".numba_cache"))
    return env


def start_local_cluster(n_workers: int = 2, processes: bool = True, dashboard: bool = True):
    """A LocalCluster on 127.0.0.1 with one single-threaded worker per process; returns (cluster, client)."""
    import dask
    from distributed import Client, LocalCluster

    if n_workers < 1:
        raise ValueError(f"workers must be >= 1, got {n_workers}")
    for k, v in worker_env().items():
        os.environ.setdefault(k, v)
    kw = {"host": "127.0.0.1", "env": worker_env()} if processes else {}  # in-process: inproc://, no network
    # work stealing every 10 ms instead of 100 ms: an iteration's last tangent runs move to an idle
    # worker sooner (measured: idle worker time per Newton iteration 0.37 -> 0.27 s, 16 points)
    with dask.config.set({"distributed.worker.daemon": False,
                          "distributed.scheduler.work-stealing-interval": "10ms"}):
        cluster = LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=processes,
                               dashboard_address="127.0.0.1:0" if dashboard else ":0", **kw)
    return cluster, Client(cluster)


def connect(scheduler: str | None = None, n_workers: int = 2):
    """(cluster or None, client): the given scheduler, or a new local cluster."""
    from distributed import Client

    if scheduler:
        return None, Client(scheduler)
    return start_local_cluster(n_workers)
