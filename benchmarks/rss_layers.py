"""Resident memory of one process over many short runs, one layer of the service at a time.

    python3 benchmarks/rss_layers.py --layer fe2 [--runs 300] [--every 50]
    python3 benchmarks/rss_layers.py --layer manager [--runs 300]
    python3 benchmarks/rss_layers.py --layer manager-dask [--runs 300]

Each run is a 2-step neo-Hookean biaxial (2 x 2 elements), as in ``service_load.py --rss``, on a
fresh store under a temporary directory. The layers:

- ``fe2``: ``services.fe2.run_scene`` in this thread with the serial executor, the store's
  caches of the run dropped after it (what a driver does, without the manager);
- ``manager``: a ``RunManager`` without dask (its run threads, locks, heartbeat and fencing), two
  runs submitted at a time and waited for by polling ``get``;
- ``manager-dask``: the same on a local cluster of one worker process, its scheduler in this
  process (as ``rvefarm serve --workers 1`` has it).

Prints one JSON line every ``--every`` runs: the runs ended, this process's VmRSS [MB] after a
``gc.collect()``, the seconds so far. ``service_load.py --rss`` measures the whole service
(HTTP included) in the same way; the difference between the two locates what grows.
"""

from __future__ import annotations

import argparse
import gc
import json
import tempfile
import time
from pathlib import Path

SPEC = {
    "name": "nh",
    "scene": "biaxial",
    "platen": "smooth",
    "sigma0": 1e5,
    "mesh": {"nx": 2, "ny": 2},
    "loading": {"strain": 0.01, "steps": 2},
    "material": {"kind": "neo-hookean"},
}


def rss_mb() -> float:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmRSS"):
                return int(line.split()[1]) / 1024
    raise RuntimeError("no VmRSS in /proc/self/status")


def sample(runs: int, t0: float) -> None:
    gc.collect()
    print(json.dumps({"runs": runs, "rss_mb": round(rss_mb(), 1), "t_s": round(time.time() - t0, 1)}), flush=True)


def fe2_layer(store_dir: Path, runs: int, every: int) -> None:
    from macro.spec import parse_scene
    from services import fe2
    from services.executor import SerialExecutor
    from services.store import RunStore

    store, spec, t0 = RunStore(str(store_dir)), parse_scene(SPEC), time.time()
    for i in range(runs + 1):
        if i % every == 0:
            sample(i, t0)
        if i < runs:
            rid = f"nh-{i:06d}"
            fe2.run_scene(spec, store, rid, executor=SerialExecutor())
            store.forget_run(rid)


def manager_layer(store_dir: Path, runs: int, every: int, dask: bool) -> None:
    from services.manager import RunManager

    cluster = client = None
    if dask:
        from distributed import Client, LocalCluster

        cluster = LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None)
        client = Client(cluster)
    m = RunManager(client, str(store_dir), max_concurrent=2)
    t0, done = time.time(), 0
    try:
        while done <= runs:
            if done % every == 0:
                sample(done, t0)
            if done == runs:
                break
            ids = [m.submit(SPEC) for _ in range(min(2, runs - done))]
            for rid in ids:
                m.wait(rid, 120)
            done += len(ids)
    finally:
        m.close()
        if client is not None:
            client.close()
            cluster.close()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--layer", choices=("fe2", "manager", "manager-dask"), required=True)
    p.add_argument("--runs", type=int, default=300, help="runs (default 300)")
    p.add_argument("--every", type=int, default=50, help="sample every this many runs, even (default 50)")
    args = p.parse_args(argv)
    if args.runs < 1 or args.every < 2 or args.every % 2:
        p.error("--runs must be >= 1 and --every an even number >= 2")
    with tempfile.TemporaryDirectory(prefix="rss_layers-") as tmp:
        if args.layer == "fe2":
            fe2_layer(Path(tmp) / "store", args.runs, args.every)
        else:
            manager_layer(Path(tmp) / "store", args.runs, args.every, dask=args.layer == "manager-dask")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
