"""``rvefarm run SCENE.toml``: an FE2 run of a scene on a dask cluster (or serially)."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path


def register(sub) -> None:
    p = sub.add_parser("run", help="FE2 run of a scene file, farmed out to dask")
    p.add_argument("scene", nargs="?", help="scene file (TOML); omit with --resume")
    p.add_argument("--out", default=None, help="output directory (result.json, plots); default out/<run id>")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--scheduler", default=None, help="address of an existing dask scheduler")
    g.add_argument("--workers", type=int, default=None, help="local cluster worker processes (default 2)")
    g.add_argument("--serial", action="store_true", help="no dask: run every task in this process")
    g.add_argument(
        "--cluster",
        default=None,
        metavar="FILE",
        help="a cluster spec (TOML): local, an address, or SLURM / PBS through dask-jobqueue (docs/deploy.md)",
    )
    p.add_argument("--store", default="rvefarm-store", help="run store: a directory or an fsspec URL")
    p.add_argument("--resume", default=None, metavar="RUN_ID", help="continue a run from its last checkpoint")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="solver.KEY=VALUE",
        dest="sets",
        help="with --resume: change a solver option (TOML value) for the steps after the checkpoint, "
        "e.g. solver.max_cutbacks=4 (repeatable; recorded in the run's solver_changes)",
    )
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=run)


def run(args) -> int:
    from macro.spec import load_scene
    from services import fe2
    from services.store import RunStore

    if not args.resume and not args.scene:
        raise ValueError("give a scene file or --resume RUN_ID")
    if args.sets and not args.resume:
        raise ValueError(
            "--set changes a stored run's solver options: use it with --resume RUN_ID "
            "(a new run takes its options from the scene file)"
        )
    changes = parse_solver_sets(args.sets)
    store = RunStore(args.store)  # refuses a store that is not writable, before any task
    if args.resume:
        if args.resume not in store.run_ids():
            raise ValueError(f"--resume: no run {args.resume!r} in store {args.store!r}")
        run_id, spec = args.resume, None
        if changes:
            fe2.change_solver(store, run_id, changes)
    else:
        spec = fe2.validate(load_scene(args.scene))
        run_id = fe2.new_run_id(spec.name)
    out = Path(args.out or f"out/{run_id}")
    cluster = client = None
    from services.executor import DaskExecutor, SerialExecutor

    if args.serial:
        executor = SerialExecutor()
    else:
        from services.cluster import connect, start_from_file

        if args.cluster:
            cluster, client = start_from_file(args.cluster)
        else:
            cluster, client = connect(scheduler=args.scheduler, n_workers=args.workers or 2)
        executor = DaskExecutor(client)
    bar = None
    if not args.no_progress:
        from tqdm import tqdm

        # the bar is the load fraction (cut-backs add records, not load); the time left is the
        # driver's estimate from the rate of load over the last records
        bar = tqdm(
            total=100.0,
            desc=run_id,
            file=sys.stderr,
            bar_format="{desc}: {percentage:5.1f}% of the load |{bar}| [{elapsed}{postfix}]",
        )

    def progress(p):
        if bar is not None:
            bar.n = round(100.0 * p.load_factor, 2)
            bar.set_postfix_str(progress_text(p), refresh=True)

    print(json.dumps({"run_id": run_id, "store": args.store}), flush=True)
    t0 = time.perf_counter()
    try:
        doc = fe2.run_scene(spec, store, run_id, executor=executor, resume=bool(args.resume), progress=progress)
    finally:
        if bar is not None:
            bar.close()
        if client is not None:
            client.close()
        if cluster is not None:
            cluster.close()
    out.mkdir(parents=True, exist_ok=True)
    (out / "result.json").write_text(json.dumps(doc, indent=1))
    from api.plots import plot_fe2, plot_specimen

    plot_fe2(doc, out)
    plot_specimen(store, run_id, out)  # the deformed specimen coloured by det Q, and a strip of steps
    print(
        json.dumps(
            {
                "run_id": run_id,
                "out": str(out),
                "status": doc["status"],
                "dem_steps": doc["dem_steps"],
                "tasks": doc["tasks"],
                "wall_time_s": time.perf_counter() - t0,
            }
        )
    )
    return 0 if doc["status"] == "finished" else 1


def progress_text(p) -> str:
    """The figures beside the load fraction: strain, records, cut-backs, Newton, tasks, time left."""
    parts = [
        f"strain {p.strain:.4g}",
        f"{p.step} rec",
        f"{p.cutbacks} cutbacks",
        f"newton {p.newton_iteration}",
        f"tasks {p.tasks.get('done', 0)}/{p.tasks.get('submitted', 0)}",
    ]
    if p.eta_s is not None:
        m, sec = divmod(int(round(p.eta_s)), 60)
        parts.append(f"~{m // 60}:{m % 60:02d}:{sec:02d} left")
    return ", ".join(parts)


def parse_solver_sets(sets: list[str]) -> dict:
    """``--set solver.KEY=VALUE`` (TOML value) into ``{KEY: value}``; a key outside the solver
    section or a malformed item is refused, naming it."""
    import tomllib

    out = {}
    for item in sets:
        key, eq, text = item.partition("=")
        key = key.strip()
        if not eq or not text.strip():
            raise ValueError(f"--set {item!r}: expected solver.KEY=VALUE")
        section, dot, name = key.partition(".")
        if section != "solver" or not dot or not name or "." in name:
            raise ValueError(f"--set {key}: only solver options can change on resume (solver.KEY=VALUE)")
        try:
            out[name] = tomllib.loads(f"v = {text}")["v"]
        except tomllib.TOMLDecodeError as exc:
            raise ValueError(f"--set {key}: {text!r} is not a TOML value ({exc})") from None
    return out
