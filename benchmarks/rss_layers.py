"""Resident memory of one process over many short runs, one layer of the service at a time.

    python3 benchmarks/rss_layers.py --layer fe2 [--runs 300] [--every 50]
    python3 benchmarks/rss_layers.py --layer manager [--runs 300]
    python3 benchmarks/rss_layers.py --layer manager-dask [--runs 300]
    python3 benchmarks/rss_layers.py --layer http [--runs 300] [--listing full|page] [--trace 100]
    python3 benchmarks/rss_layers.py --layer listing --store DIR [--repeat 6]

Each run is a 2-step neo-Hookean biaxial (2 x 2 elements; ``service_load.py --rss`` runs
oedometer-small, 1 x 1 element, neo-Hookean, 2 steps: neither sends DEM work to dask), on a
fresh store under a temporary directory. The layers:

- ``fe2``: ``services.fe2.run_scene`` in this thread with the serial executor, the store's
  caches of the run dropped after it (what a driver does, without the manager);
- ``manager``: a ``RunManager`` without dask (its run threads, locks, heartbeat and fencing), two
  runs submitted at a time and waited for by polling ``get``;
- ``manager-dask``: the same on a local cluster of one worker process, its scheduler in this
  process (as ``rvefarm serve --workers 1`` has it);
- ``http``: the manager without dask behind the service's app (``api.app.create_app``), served by
  uvicorn on a loopback port in a thread of this process and driven over HTTP by this thread as
  ``service_load.py --rss`` drives serve: ``POST /runs``, then ``GET /runs/{id}`` every 0.1 s
  until the run has ended, two runs in flight; at every sample one ``GET /runs``, the whole
  listing (``--listing full``, as that benchmark asks) or a one-run page (``page``).

- ``listing``: no runs; the whole listing ``GET /runs`` of an existing store ``--store`` (e.g. a
  copy of the store ``service_load.py --rss`` filled, ``--keep-store``), ``--repeat`` times
  through the app (Starlette's test client, the manager without dask): per call the response's
  size, this process's VmRSS after ``gc.collect()``, and tracemalloc's retained and peak memory.
  It tells a listing's transient high-water mark from memory it keeps.

``--trace K`` (any layer) starts tracemalloc after K runs and, at the end, prints the 15 sources
of the largest growth in traced memory since then (tracebacks of ``--trace-frames`` frames, as
JSON lines; tracing slows the runs several times over).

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


def fe2_layer(store_dir: Path, runs: int, every: int, hooks) -> None:
    from macro.spec import parse_scene
    from services import fe2
    from services.executor import SerialExecutor
    from services.store import RunStore

    store, spec, t0 = RunStore(str(store_dir)), parse_scene(SPEC), time.time()
    for i in range(runs + 1):
        if i % every == 0:
            sample(i, t0)
        hooks(i)
        if i < runs:
            rid = f"nh-{i:06d}"
            fe2.run_scene(spec, store, rid, executor=SerialExecutor())
            store.forget_run(rid)


def manager_layer(store_dir: Path, runs: int, every: int, dask: bool, hooks) -> None:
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
            hooks(done)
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


def http_layer(store_dir: Path, runs: int, every: int, listing: str, hooks) -> None:
    import threading

    import httpx
    import uvicorn

    from api.app import create_app
    from api.settings import Settings
    from services.manager import RunManager

    m = RunManager(None, str(store_dir), max_concurrent=2)
    app = create_app(m, Settings(port=0, store=str(store_dir)))
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=0, log_level="warning", lifespan="on"))
    th = threading.Thread(target=server.run, daemon=True)
    th.start()
    while not server.started:
        time.sleep(0.05)
    port = server.servers[0].sockets[0].getsockname()[1]
    query = {} if listing == "full" else {"limit": 1}
    t0, done = time.time(), 0
    try:
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=60.0) as c:
            while done <= runs:
                if done % every == 0:
                    c.get("/runs", params=query).raise_for_status()
                    sample(done, t0)
                hooks(done)
                if done == runs:
                    break
                ids = []
                for _ in range(min(2, runs - done)):
                    r = c.post("/runs", json=SPEC)
                    r.raise_for_status()
                    ids.append(r.json()["id"])
                for rid in ids:
                    t_run = time.time()
                    while c.get(f"/runs/{rid}").json()["status"] not in ("finished", "failed", "cancelled"):
                        if time.time() - t_run > 120:
                            raise RuntimeError(f"run {rid} has not ended after 120 s")
                        time.sleep(0.1)
                done += len(ids)
    finally:
        server.should_exit = True
        th.join(30)


class Trace:
    """tracemalloc from run ``start`` on; :meth:`report` prints the largest growths since."""

    def __init__(self, start: int | None, frames: int):
        self.start, self.frames, self.base = start, frames, None

    def __call__(self, done: int) -> None:
        import tracemalloc

        if self.start is not None and self.base is None and done >= self.start:
            gc.collect()
            tracemalloc.start(self.frames)
            self.base = tracemalloc.take_snapshot()

    def report(self) -> None:
        import tracemalloc

        if self.base is None:
            return
        gc.collect()
        snap = tracemalloc.take_snapshot()
        filt = [tracemalloc.Filter(False, tracemalloc.__file__)]
        diff = snap.filter_traces(filt).compare_to(self.base.filter_traces(filt), "traceback")
        print(json.dumps({"traced_mb_growth": round(sum(d.size_diff for d in diff) / 2**20, 3)}), flush=True)
        for d in diff[:15]:
            frames = [f"{f.filename.split('site-packages/')[-1]}:{f.lineno}" for f in d.traceback]
            print(json.dumps({"kb": round(d.size_diff / 1024, 1), "blocks": d.count_diff, "at": frames}), flush=True)


def listing_layer(store_dir: Path, repeat: int) -> None:
    import tracemalloc

    from fastapi.testclient import TestClient

    from api.app import create_app
    from services.manager import RunManager

    m = RunManager(None, str(store_dir), max_concurrent=1)
    with TestClient(create_app(m), base_url="http://127.0.0.1") as client:
        gc.collect()
        print(json.dumps({"call": 0, "rss_mb": round(rss_mb(), 1)}), flush=True)
        tracemalloc.start()
        for i in range(1, repeat + 1):
            t = time.perf_counter()
            r = client.get("/runs")
            r.raise_for_status()
            size, listed = len(r.content), len(r.json()["runs"])
            del r
            gc.collect()
            cur, peak = tracemalloc.get_traced_memory()
            tracemalloc.reset_peak()
            row = {
                "call": i,
                "runs_listed": listed,
                "response_bytes": size,
                "rss_mb": round(rss_mb(), 1),
                "traced_retained_mb": round(cur / 1e6, 2),
                "traced_peak_mb": round(peak / 1e6, 2),
                "s": round(time.perf_counter() - t, 3),
            }
            print(json.dumps(row), flush=True)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--layer", choices=("fe2", "manager", "manager-dask", "http", "listing"), required=True)
    p.add_argument("--store", default=None, help="listing: the store to list (required)")
    p.add_argument("--repeat", type=int, default=6, help="listing: calls of GET /runs (default 6)")
    p.add_argument("--listing", choices=("full", "page"), default="full", help="http: the GET /runs of a sample")
    p.add_argument("--trace", type=int, default=None, help="tracemalloc from this many runs on")
    p.add_argument("--trace-frames", type=int, default=3, help="frames kept per traced block (default 3)")
    p.add_argument("--runs", type=int, default=300, help="runs (default 300)")
    p.add_argument("--every", type=int, default=50, help="sample every this many runs, even (default 50)")
    args = p.parse_args(argv)
    if args.runs < 1 or args.every < 2 or args.every % 2:
        p.error("--runs must be >= 1 and --every an even number >= 2")
    if args.layer == "listing":
        if not args.store or not Path(args.store).is_dir():
            p.error("--layer listing needs --store DIR, an existing store")
        listing_layer(Path(args.store), args.repeat)
        return 0
    trace = Trace(args.trace, args.trace_frames)
    with tempfile.TemporaryDirectory(prefix="rss_layers-") as tmp:
        if args.layer == "fe2":
            fe2_layer(Path(tmp) / "store", args.runs, args.every, trace)
        elif args.layer == "http":
            http_layer(Path(tmp) / "store", args.runs, args.every, args.listing, trace)
        else:
            manager_layer(Path(tmp) / "store", args.runs, args.every, args.layer == "manager-dask", trace)
    trace.report()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
