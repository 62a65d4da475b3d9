"""What dask costs the driver per task, on trivial tasks shaped like the farm's (no DEM).

    python3 benchmarks/dask_costs.py [--points 100] [--reps 3]

A local cluster with one single-threaded worker process. Per repetition, interleaved:

* submission: ``points`` base-like tasks and five dependants each (a Newton iteration of the rate
  tangent), either one ``client.submit`` per task or one graph per priority through
  ``client.get`` (as ``services.executor.DaskExecutor`` does); wall time and the driver's CPU
  (client and, on a local cluster, the scheduler) per task, until all results are in;
* gather: 80 results shaped like the farm's tangent results (a dict of diagnostics, the stress
  and the base result's summary), the stresses as numpy arrays or as nested floats, fetched
  through the scheduler or directly from the worker; wall time and driver CPU of one gather.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
import uuid

import numpy as np


def base_like(i, opts, key):
    return {"P": np.zeros((2, 2)), "i": i}


def dependant_like(b, F, opts, key):
    return {"P": np.ones((2, 2)) + b["i"]}


def result_like(i, lists, key):
    d = {
        "dem_steps": 1000,
        "residual": 1e-5,
        "converged": True,
        "wall_time_s": 0.1,
        "contacts_gained": 3,
        "contacts_lost": 2,
        "sliding_fraction": 0.1,
        "task_total_s": 0.1,
        "span": (os.getpid(), time.time(), time.time()),
    }
    P = np.random.default_rng(i).standard_normal((2, 2))
    out = {"P": P, "nsteps": 10, **d, "base": {"P": P.copy(), "sigma": P.copy(), "state_key": "x" * 64, **d}}
    if lists:
        out["P"], out["base"]["P"], out["base"]["sigma"] = P.tolist(), P.tolist(), P.tolist()
    return out


def submission(client, mod, n: int, batched: bool) -> tuple[float, float]:
    from dask._expr import LLGExpr
    from dask._task_spec import Task, parse_input
    from distributed import wait

    opts = {"method": "rate", "eps": 2e-5, "df": 0.01, "tol": 1e-4, "max_steps": 10, "seed": None}
    tag = uuid.uuid4().hex[:8]
    t0, c0 = time.perf_counter(), time.process_time()
    if not batched:
        futs = []
        for i in range(n):
            b = client.submit(mod.base_like, i, opts, f"b{i}", key=f"b-{tag}-{i}", pure=False, priority=1)
            futs.append(b)
            futs += [
                client.submit(mod.dependant_like, b, np.eye(2), opts, f"t{i}{k}", key=f"t-{tag}-{i}-{k}", pure=False)
                for k in range(5)
            ]
    else:
        g1 = {f"b-{tag}-{i}": Task(f"b-{tag}-{i}", mod.base_like, i, parse_input(opts), f"b{i}") for i in range(n)}
        bf = client.get(LLGExpr(g1, _determ_token=uuid.uuid4().hex), list(g1), sync=False, priority=1, fifo_timeout=0)
        g2 = {}
        for i, b in enumerate(bf):
            for k in range(5):
                key = f"t-{tag}-{i}-{k}"
                g2[key] = Task(key, mod.dependant_like, b, np.eye(2), parse_input(opts), f"t{i}{k}")
        futs = list(bf) + list(
            client.get(LLGExpr(g2, _determ_token=uuid.uuid4().hex), list(g2), sync=False, fifo_timeout=0)
        )
    wait(futs)
    client.gather(futs)
    per = 1e3 / (6 * n)
    return (time.perf_counter() - t0) * per, (time.process_time() - c0) * per


def gather(client, mod, lists: bool, direct: bool) -> tuple[float, float]:
    from distributed import wait

    tag = uuid.uuid4().hex[:8]
    futs = [client.submit(mod.result_like, i, lists, "k", key=f"r-{tag}-{i}", pure=False) for i in range(80)]
    wait(futs)
    t0, c0 = time.perf_counter(), time.process_time()
    client.gather(futs, direct=direct)
    return (time.perf_counter() - t0) * 1e3, (time.process_time() - c0) * 1e3


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--points", type=int, default=100)
    ap.add_argument("--reps", type=int, default=3)
    args = ap.parse_args()
    import dask_costs as mod  # this file as a module: the workers import its functions by name
    from distributed import Client, LocalCluster

    cluster = LocalCluster(n_workers=1, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address=None)
    client = Client(cluster)
    sub = {False: [], True: []}
    gat = {(l, d): [] for l in (False, True) for d in (False, True)}
    try:
        for _ in range(args.reps):
            for b in (False, True):
                sub[b].append(submission(client, mod, args.points, b))
            for l, d in gat:
                gat[(l, d)].append(gather(client, mod, l, d))
    finally:
        client.close()
        cluster.close()
    med = lambda xs, i: statistics.median(x[i] for x in xs)  # noqa: E731
    print(f"submission, {args.points} points x 6 tasks, medians of {args.reps}:")
    for b, xs in sub.items():
        print(
            f"  {'one graph per priority' if b else 'one submit per task':>24}: {med(xs, 0):5.2f} ms wall, "
            f"{med(xs, 1):5.2f} ms driver CPU per task"
        )
    print("gather of 80 tangent-like results, medians:")
    for (l, d), xs in gat.items():
        print(
            f"  stresses as {'floats' if l else 'arrays':>6}, {'direct' if d else 'through the scheduler':>21}: "
            f"{med(xs, 0):6.1f} ms wall, {med(xs, 1):6.1f} ms driver CPU"
        )


if __name__ == "__main__":
    main()
