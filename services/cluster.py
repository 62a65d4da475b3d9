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


def start_local_cluster(
    n_workers: int = 2, processes: bool = True, dashboard: bool = True, quiet: bool = True, adaptive: bool = False
):
    """A LocalCluster on 127.0.0.1 with one single-threaded worker per process; returns (cluster, client).

    ``quiet``: with :data:`QUIET_DASK` (False: dask's own intervals, for the farm benchmark).
    ``adaptive``: the caller scales it (``cluster.adapt``), so it may start with no worker."""
    import dask
    from distributed import Client, LocalCluster

    if n_workers < (0 if adaptive else 1):
        raise ValueError(f"workers must be >= {0 if adaptive else 1}, got {n_workers}")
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


# ---------------------------------------------------------------------------- cluster specs
# ``rvefarm serve --cluster FILE`` / ``rvefarm run --cluster FILE``: where the workers come from.
# A TOML file with one [cluster] table (docs/deploy.md). Workers are single-threaded everywhere:
# a jobqueue job runs ``cores`` worker processes of one thread each.

_JOBQUEUE_KINDS = ("slurm", "pbs")


def _cluster_spec_model():
    from typing import Literal

    from pydantic import BaseModel, ConfigDict, Field, model_validator

    class ClusterSpec(BaseModel):
        """The [cluster] table of a cluster spec file."""

        model_config = ConfigDict(extra="forbid", strict=True)

        kind: Literal["local", "address", "slurm", "pbs"] = Field(
            "local",
            description="local: a cluster on this machine; address: an existing scheduler; slurm, pbs: dask-jobqueue",
        )
        workers: int = Field(2, ge=1, le=1024, description="local: worker processes (without adaptive bounds)")
        address: str | None = Field(None, description="address: the scheduler, e.g. tcp://10.0.0.5:8786")
        cores: int = Field(1, ge=1, le=1024, description="jobqueue: cores per job, one single-threaded worker each")
        memory: str | None = Field(None, description="jobqueue: memory per job, e.g. '16GiB' (required)")
        walltime: str | None = Field(None, pattern=r"^\d+(:\d{2}){0,2}$", description="jobqueue: e.g. '02:00:00'")
        account: str | None = Field(None, description="jobqueue: the account / project charged")
        queue: str | None = Field(None, description="jobqueue: the partition (SLURM) or queue (PBS)")
        interface: str | None = Field(
            None, description="jobqueue: the network interface of workers and scheduler, e.g. 'ib0'"
        )
        scheduler_host: str | None = Field(
            None, description="jobqueue: the address the scheduler binds (default: dask's)"
        )
        python: str | None = Field(None, description="jobqueue: the python of the worker jobs (default this one)")
        job_extra_directives: list[str] = Field(
            default_factory=list, description="jobqueue: extra #SBATCH / #PBS lines"
        )
        job_script_prologue: list[str] = Field(
            default_factory=list, description="jobqueue: shell lines before the worker starts (module load, venv)"
        )
        local_directory: str | None = Field(None, description="jobqueue: the workers' scratch directory")
        adaptive_minimum: int | None = Field(None, ge=0, description="adaptive scaling: minimum workers")
        adaptive_maximum: int | None = Field(None, ge=1, description="adaptive scaling: maximum workers")

        @model_validator(mode="after")
        def _consistent(self):
            if self.kind == "address" and not self.address:
                raise ValueError("cluster.address: required with kind = 'address'")
            if self.kind != "address" and self.address:
                raise ValueError(f"cluster.address: only with kind = 'address', not {self.kind!r}")
            if self.kind in _JOBQUEUE_KINDS:
                for name in ("memory", "walltime"):
                    if getattr(self, name) is None:
                        raise ValueError(f"cluster.{name}: required with kind = {self.kind!r}")
            lo, hi = self.adaptive_minimum, self.adaptive_maximum
            if (lo is None) != (hi is None):
                raise ValueError("cluster.adaptive_minimum and cluster.adaptive_maximum: give both or neither")
            if lo is not None and lo > hi:
                raise ValueError(f"cluster.adaptive_minimum: {lo} exceeds adaptive_maximum {hi}")
            if self.kind == "address" and lo is not None:
                raise ValueError("cluster.adaptive_*: the scheduler at an address scales its own workers")
            return self

    return ClusterSpec


def load_cluster_spec(source) -> "object":
    """A validated cluster spec from a TOML file path or a dict (the [cluster] table or the
    whole file); ValueError naming the field and the bound."""
    import tomllib

    from pydantic import ValidationError

    if not isinstance(source, dict):
        try:
            with open(source, "rb") as fh:
                source = tomllib.load(fh)
        except OSError as exc:
            raise ValueError(f"cluster spec {source}: {exc.strerror or exc}") from None
        except tomllib.TOMLDecodeError as exc:
            raise ValueError(f"cluster spec {source}: not TOML ({exc})") from None
    table = source.get("cluster", source) if isinstance(source, dict) else source
    extra = set(source) - {"cluster"} if "cluster" in source else set()
    if extra:
        raise ValueError(f"cluster spec: unknown table(s) {sorted(extra)}: only [cluster]")
    try:
        return _cluster_spec_model().model_validate(table)
    except ValidationError as exc:
        e = exc.errors(include_url=False)[0]
        loc = ".".join(str(x) for x in e["loc"])
        raise ValueError(f"cluster.{loc}: {e['msg']}" if loc else e["msg"].removeprefix("Value error, ")) from None


def _jobqueue_cluster(spec):
    try:
        from dask_jobqueue import PBSCluster, SLURMCluster
    except ModuleNotFoundError:
        raise ModuleNotFoundError(f"cluster kind {spec.kind!r} needs dask-jobqueue: pip install -e '.[hpc]'") from None
    import sys

    env = worker_env()
    prologue = [f"export {k}={v}" for k, v in env.items()] + list(spec.job_script_prologue)
    kw = dict(
        cores=spec.cores,
        processes=spec.cores,  # one single-threaded worker per core, as the local ones
        memory=spec.memory,
        walltime=spec.walltime,
        account=spec.account,
        queue=spec.queue,
        interface=spec.interface,
        python=spec.python or sys.executable,
        job_extra_directives=list(spec.job_extra_directives),
        job_script_prologue=prologue,
        local_directory=spec.local_directory,
        job_name="rvefarm-worker",
    )
    if spec.scheduler_host:
        kw["scheduler_options"] = {"host": spec.scheduler_host}
    cls = SLURMCluster if spec.kind == "slurm" else PBSCluster
    return cls(**kw)


def job_script(spec) -> str:
    """The batch script a jobqueue spec submits for each job (starts and closes its scheduler)."""
    if spec.kind not in _JOBQUEUE_KINDS:
        raise ValueError(f"cluster.kind: {spec.kind!r} submits no batch jobs (slurm or pbs do)")
    cluster = _jobqueue_cluster(spec)
    try:
        return cluster.job_script()
    finally:
        cluster.close()


def start_cluster(spec):
    """(cluster or None, client) for a cluster spec: a local cluster, a scheduler at an address,
    or a dask-jobqueue cluster; adaptive between the spec's bounds where they are given."""
    from distributed import Client

    if spec.kind == "address":
        return None, Client(spec.address, timeout="20s")
    if spec.kind == "local":
        adaptive = spec.adaptive_minimum is not None
        cluster, client = start_local_cluster(spec.adaptive_minimum if adaptive else spec.workers, adaptive=adaptive)
    else:
        cluster = _jobqueue_cluster(spec)
        client = Client(cluster)
    if spec.adaptive_minimum is not None:
        cluster.adapt(minimum=spec.adaptive_minimum, maximum=spec.adaptive_maximum)
    return cluster, client


def start_from_file(path):
    """(cluster or None, client) for the cluster spec file at ``path`` (``--cluster FILE``):
    ValueError naming the field for a bad spec, the extra to install when it is missing, or the
    cluster that could not be started or reached."""
    spec = load_cluster_spec(path)
    try:
        return start_cluster(spec)
    except ModuleNotFoundError as exc:
        raise ValueError(str(exc)) from None
    except OSError as exc:
        raise ValueError(f"cluster spec {path}: cannot start or reach the cluster: {exc}") from None
