"""FE2 farm benchmark: wall time with 1 and 2 dask worker processes, and the overhead share.

    python3 benchmarks/fe2_farm.py [--n 64] [--steps 3] [--nx 2 --ny 2] [--workers 1 2] [--reps 1]
        [--variants shipped] [--sample-store DIR]

Runs the smooth biaxial scene (16 Gauss points on the paper's 2 x 2 mesh by default) serially and
on local clusters with W worker processes (one thread each), side by side, and prints per run:
wall time, the time spent inside DEM drives by all tasks (``dem_task_time_s``), the overhead
share 1 - dem_task_time / (W wall) (dask scheduling, store I/O, the macro solver and idle
workers together), and the parallel efficiency T_1 / (W T_W); and the CPU seconds of the driver
process (macro solver, client and, on a local cluster, the dask scheduler) and of the workers,
with the share of the cores' time spent on anything but DEM drives (``non_dem_cpu_share``: on a
machine with no spare core that CPU is taken from the DEM work).

``--variants`` compares ways of driving dask on the same runs, interleaved (each repetition runs
every variant): ``shipped`` (the defaults: a batch's jobs submitted as one graph per priority,
dask's periodic chores made rarer by ``services.cluster.QUIET_DASK``), ``per-job`` (one
``client.submit`` per job), ``dask-defaults`` (dask's own intervals), ``before`` (both: the farm
as it was before those two changes). ``--sample-store DIR`` prepares the sample once in DIR and
copies it into each run's fresh store (a 400-disc preparation is minutes on a slow machine).
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time

from macro.spec import parse_scene


def spec(args) -> dict:
    return {
        "name": "bench-biaxial",
        "scene": "biaxial",
        "platen": "smooth",
        "sigma0": 1e5,
        "mesh": {"width": 0.05, "height": 0.1, "nx": args.nx, "ny": args.ny},
        "loading": {"strain": 0.001 * args.steps, "steps": args.steps},
        "material": {"kind": "dem", "dem": {"n": args.n, "seed": 1}},
        "solver": {"tol": args.tol, "floor_tol": 1e-2, "max_iter": 12},
        "farm": {"twin": False},
    }


def _cpu_seconds() -> float:
    import psutil

    t = psutil.Process().cpu_times()
    return t.user + t.system


def _worker_cpu(client) -> float:
    """CPU seconds used so far by all worker processes (0 without a cluster)."""
    if client is None:
        return 0.0
    return float(sum(client.run(_cpu_seconds).values()))


VARIANTS = {
    "shipped": (True, True),
    "per-job": (False, True),
    "dask-defaults": (True, False),
    "before": (False, False),
}  # name -> (batched submission, quiet cluster)


def _task_cpu(client) -> float:
    """CPU seconds of the task threads of all workers so far (0 without a cluster)."""
    if client is None:
        return 0.0
    try:
        from services.tasks import task_cpu_seconds
    except ImportError:  # older code (PYTHONPATH at an older tree, for a before / after comparison)
        return float("nan")
    return float(sum(client.run(task_cpu_seconds).values()))


def _accepts(fn, name: str) -> bool:
    import inspect

    return name in inspect.signature(fn).parameters


def _worker_intervals(spans) -> dict:
    """A farm call's task spans, (start, end) sorted by start, per worker process."""
    by_pid: dict = {}
    for _, (pid, a, b) in spans:
        by_pid.setdefault(pid, []).append((a, b))
    return {pid: sorted(iv) for pid, iv in by_pid.items()}


def _gaps(iv: list) -> tuple[list, float]:
    """The idle gaps between a worker's sorted task intervals, and the end of its last task."""
    gaps, end = [], iv[0][1]
    for a, b in iv[1:]:
        gaps.append(max(0.0, a - end))
        end = max(end, b)
    return gaps, end


def idle_breakdown(batches: list, workers: int, wall: float) -> dict:
    """Where the workers waited inside farm calls, from the executor's timeline (per call: submit
    time, gather time, each task's worker and span): before their first task (``lead``: submit
    and scheduling latency, or a base run that dependants wait for), between tasks (``gaps``:
    latency from one task to the next), after their last task (``tail``: the others still finish
    the call's last runs), and calls in which a worker got no task at all (``unused``); each as a
    share of the cores' time W wall."""
    pids = sorted({sp[0] for _, _, spans in batches for _, sp in spans})
    out = {"lead": 0.0, "gaps": 0.0, "tail": 0.0, "unused": 0.0}
    for t0, t1, spans in batches:
        by_pid = _worker_intervals(spans)
        for pid in pids:
            iv = by_pid.get(pid)
            if not iv:
                out["unused"] += t1 - t0
                continue
            gaps, end = _gaps(iv)
            out["lead"] += max(0.0, iv[0][0] - t0)
            out["gaps"] += sum(gaps)
            out["tail"] += max(0.0, t1 - end)
    return {f"{k}_share": v / (workers * wall) for k, v in out.items()}


def print_calls(batches: list, min_tasks: int = 20) -> None:
    """Per farm call with at least ``min_tasks`` results: its length, the tail from the last
    task's end to the results in hand, and the median gap between tasks on a worker [ms]."""
    import statistics as st

    for i, (t0, t1, spans) in enumerate(batches):
        if len(spans) < min_tasks:
            continue
        gaps = [g for iv in _worker_intervals(spans).values() for g in _gaps(iv)[0]]
        last = max(b for _, (_, _, b) in spans)
        print(
            f"  call {i}: {len(spans)} results, {1e3 * (t1 - t0):.0f} ms, tail {1e3 * (t1 - last):.1f} ms, "
            f"median gap {1e3 * st.median(gaps) if gaps else float('nan'):.1f} ms",
            flush=True,
        )


def task_times(batches: list) -> dict:
    """Median task duration [s] per kind (base, variation, perturbation, ...) from the timeline,
    and what they cap the parallel efficiency of a single Gauss-point job at on 2 workers: its
    base run, then its five tangent runs over two workers, (B + 5 T) / (2 (B + 3 T))."""
    import statistics as st

    kinds: dict = {}
    for _, _, spans in batches:
        for k, (_, a, b) in spans:
            kind = (
                "write"
                if k.endswith("-write")
                else "base"
                if k.endswith(":base") or k.endswith("-summary")
                else k.split("-")[0]
            )
            kinds.setdefault(kind, []).append(b - a)
    med = {k: st.median(v) for k, v in kinds.items()}
    out = {"median_task_s": med}
    if "base" in med and "perturbation" in med:
        B, T = med["base"], med["perturbation"]
        out["single_job_efficiency_cap_2w"] = (B + 5 * T) / (2 * (B + 3 * T))
    return out


def one(args, workers: int | None, variant: str = "shipped") -> dict:
    from services import fe2
    from services.executor import DaskExecutor, SerialExecutor
    from services.store import RunStore

    batched, quiet = VARIANTS[variant]
    cluster = client = None
    if workers:
        from services.cluster import start_local_cluster

        kw = {"quiet": quiet} if _accepts(start_local_cluster, "quiet") else {}
        cluster, client = start_local_cluster(workers, dashboard=False, **kw)
        client.run(lambda: __import__("worker.rve"))  # import (and load numba's cache) before timing
    try:
        with tempfile.TemporaryDirectory() as d:
            scene = parse_scene(spec(args))
            if not args.with_prep:
                # the sample is prepared before the timing (a one-off cost that a 100-step run does
                # not notice) in the run's store, or once in --sample-store and copied; the run
                # reuses it
                pj = fe2.dem_params(scene).to_json()
                key = fe2.sample_key(pj)
                seed_store = RunStore(args.sample_store or f"{d}/store")
                if key not in seed_store.prepared():
                    seed_store.add_prepared(key, fe2.prepare_task(seed_store.url, pj, key))
                if args.sample_store:
                    import shutil

                    shutil.copytree(args.sample_store, f"{d}/store")
            store = RunStore(f"{d}/store")
            kw = {"batched": batched} if _accepts(DaskExecutor, "batched") else {}
            ex = DaskExecutor(client, timeline=True, **kw) if client else SerialExecutor()
            wcpu0, tcpu0 = _worker_cpu(client), _task_cpu(client)
            t0, c0 = time.perf_counter(), time.process_time()
            doc = fe2.run_scene(scene, store, "b", executor=ex)
            wall = time.perf_counter() - t0
            # CPU of this process (the macro driver and, on a local cluster, the dask scheduler
            # and the client's threads) and of the worker processes during the run
            driver_cpu = time.process_time() - c0
            worker_cpu = _worker_cpu(client) - wcpu0
            if args.calls and client:
                print_calls(ex.batches)
            task_cpu = _task_cpu(client) - tcpu0
    finally:
        if client:
            client.close()
        if cluster:
            cluster.close()
    prep = sum(v["wall_time_s"] for v in (doc["samples"] or {}).values() if not v.get("reused"))
    task = doc["timings"]["dem_task_time_s"]
    total = doc["timings"]["task_total_time_s"]
    farm = doc["timings"]["farm_call_time_s"]
    w = workers or 1
    return {
        "workers": workers or 0,
        "variant": variant if workers else "serial",
        "wall_s": wall,
        "prep_s": prep,
        "dem_task_time_s": task,
        "task_total_time_s": total,
        "overhead_share": 1.0 - (task + prep) / (w * wall),
        # split of the overhead: inside the tasks (state load / write, option parsing) and
        # outside them (scheduling, transfers, the macro solver, idle workers)
        "in_task_share": (total - task) / (w * wall),
        "outside_share": 1.0 - (total + prep) / (w * wall),
        # the outside part split: workers idle while the driver waits for the farm (scheduling
        # latency, a point's base -> tangent chain, the tail of an iteration), and all workers
        # idle while the driver works (macro solve, history writes, start and end of the run)
        "idle_in_farm_share": (w * farm - total) / (w * wall),
        "driver_share": 1.0 - (w * farm + prep) / (w * wall),
        "driver_cpu_s": driver_cpu,
        "worker_cpu_s": worker_cpu,
        "task_cpu_s": task_cpu,
        # the cores' time not spent computing in the task threads: the tasks' own wall time
        # (in dem_task_time_s) also counts the time their thread waited for a core taken by
        # dask's event loops or the driver, which the overhead_share above does not see
        "cpu_overhead_share": (1.0 - task_cpu / (w * wall)) if workers else float("nan"),
        # CPU spent on anything but DEM drives, as a share of the cores' time (W workers on
        # W cores): on a machine with no spare core it is taken from the DEM work
        "non_dem_cpu_share": (driver_cpu + worker_cpu - task) / (w * wall),
        **(idle_breakdown(ex.batches, w, wall) if workers else {}),
        **(task_times(ex.batches) if workers else {}),
        "dem_steps": doc["dem_steps"],
        "tasks": doc["tasks"],
        "newton": doc["newton"],
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=64)
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--nx", type=int, default=2)
    ap.add_argument("--ny", type=int, default=2)
    ap.add_argument("--tol", type=float, default=1e-3)
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--reps", type=int, default=1)
    ap.add_argument("--json", default=None)
    ap.add_argument("--no-serial", action="store_true", help="skip the serial (no dask) variant")
    ap.add_argument(
        "--calls", action="store_true", help="print each large farm call's length, tail and median gap between tasks"
    )
    ap.add_argument("--variants", nargs="+", default=["shipped"], choices=sorted(VARIANTS))
    ap.add_argument("--sample-store", default=None, help="prepare the sample once in this store and copy it")
    ap.add_argument(
        "--with-prep",
        action="store_true",
        help="time the sample preparation too (by default it is done before the timing)",
    )
    args = ap.parse_args()
    rows = []
    runs = ([] if args.no_serial else [(None, "serial")]) + [(w, v) for v in args.variants for w in args.workers]
    for _ in range(args.reps):
        for w, v in runs:  # interleaved: serial, each variant's 1 and 2 workers, serial, ...
            r = one(args, w, "shipped" if w is None else v)
            rows.append(r)
            print(json.dumps(r), flush=True)
    med = {}
    for w, v in runs:
        rs = [r for r in rows if r["workers"] == (w or 0) and r["variant"] == v]
        med[f"{v}/{w or 0}"] = {
            k: statistics.median(r[k] for r in rs)
            for k in (
                "wall_s",
                "dem_task_time_s",
                "overhead_share",
                "cpu_overhead_share",
                "in_task_share",
                "idle_in_farm_share",
                "driver_share",
                "driver_cpu_s",
                "worker_cpu_s",
                "task_cpu_s",
                "non_dem_cpu_share",
            )
        }
    print(
        f"\n{'variant':>14} {'workers':>8} {'wall [s]':>9} {'DEM task [s]':>13} {'overhead':>9} {'CPU ovh':>8} "
        f"{'in tasks':>9} {'idle':>9} {'driver':>9} {'efficiency':>10} {'driver CPU':>11} {'non-DEM CPU':>12}"
    )
    for w, v in runs:
        m = med[f"{v}/{w or 0}"]
        t1 = med.get(f"{v}/1", {}).get("wall_s")
        eff = (t1 / (w * m["wall_s"])) if (t1 and w) else float("nan")
        print(
            f"{v:>14} {w or 'serial':>8} {m['wall_s']:9.1f} {m['dem_task_time_s']:13.1f} {m['overhead_share']:9.1%} "
            f"{m['cpu_overhead_share']:8.1%} {m['in_task_share']:9.1%} {m['idle_in_farm_share']:9.1%} "
            f"{m['driver_share']:9.1%} {eff:10.2f} {m['driver_cpu_s']:10.1f}s {m['non_dem_cpu_share']:12.1%}"
        )
    per_step = rows[0]["wall_s"] / max(rows[0]["dem_steps"], 1) / args.n
    print(f"\nserial cost: {per_step * 1e9:.0f} ns per disc-step including overheads")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"args": vars(args), "rows": rows, "median": med}, fh, indent=1)


if __name__ == "__main__":
    main()
