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


# dask's periodic chores, made rarer on the local cluster: on a machine with no spare core their
# CPU is taken from the DEM work. By default a worker samples its own stack every 10 ms (the
# dashboard's profile), reads its memory every 100 ms and the system's counters every 500 ms; a
# py-spy profile of a 2-worker FE2 run showed those chores and the event loop's bookkeeping
# around them at 11-17 % of a core per worker, against DEM tasks that keep it busy (numbers in
# docs/farm_overhead.md). Tasks, results and the memory limits are unchanged.
QUIET_DASK = {
    "distributed.worker.profile.enabled": False,
    "distributed.worker.memory.monitor-interval": "1s",
    "distributed.admin.system-monitor.interval": "2s",
    "distributed.admin.system-monitor.disk": False,  # psutil's disk counters walk every block device
    "distributed.admin.tick.interval": "200ms",
}


def start_local_cluster(n_workers: int = 2, processes: bool = True, dashboard: bool = True, quiet: bool = True):
    """A LocalCluster on 127.0.0.1 with one single-threaded worker per process; returns (cluster, client).

    ``quiet``: with :data:`QUIET_DASK` (False: dask's own intervals, for the farm benchmark)."""
    import dask
    from distributed import Client, LocalCluster

    if n_workers < 1:
        raise ValueError(f"workers must be >= 1, got {n_workers}")
    for k, v in worker_env().items():
        os.environ.setdefault(k, v)
    kw = {"host": "127.0.0.1", "env": worker_env()} if processes else {}  # in-process: inproc://, no network
    # work stealing every 10 ms instead of 100 ms: an iteration's last tangent runs move to an idle
    # worker sooner (measured: idle worker time per Newton iteration 0.37 -> 0.27 s, 16 points)
    cfg = {
        "distributed.worker.daemon": False,
        "distributed.scheduler.work-stealing-interval": "10ms",
        **(QUIET_DASK if quiet else {}),
    }
    with dask.config.set(cfg):
        cluster = LocalCluster(
            n_workers=n_workers,
            threads_per_worker=1,
            processes=processes,
            dashboard_address="127.0.0.1:0" if dashboard else ":0",
            **kw,
        )
    return cluster, Client(cluster)


def connect(scheduler: str | None = None, n_workers: int = 2):
    """(cluster or None, client): the given scheduler, or a new local cluster."""
    from distributed import Client

    if scheduler:
        return None, Client(scheduler)
    return start_local_cluster(n_workers)
