"""A solver or Gauss-point option measured from the middle of an FE2 run, beside the run itself.

    NUMBA_CACHE_DIR=.numba_cache python3 benchmarks/fork_run.py --store out/paper/store --run biaxial-smooth \
        --from-step 32 --steps 10 --set solver.tangent_reuse=3 [--scratch out/fork] [--json docs/fork/....json]

Copies the run's checkpoint at ``--from-step`` (its run group, and the committed states and
samples it names) into a scratch store, changes the scene options given by ``--set`` (dotted
scene-file keys, values in TOML syntax), resumes the copy (in this process, serial, or on a local
cluster of ``--workers`` dask workers) for ``--steps`` committed steps and compares them with the original run's own records
over the same load range:

- cost per unit of load: Newton iterations, tangent evaluations, DEM steps and DEM task time per
  0.1 % of the loading parameter (DEM steps do not depend on how busy the machine is);
- the answer (where both runs have records: an original that failed earlier is compared up to its
  end): q/p' and sigma_yy of the fork against the original's, interpolated linearly at the
  fork's load levels, relative to the original's max |q/p'| and |sigma_yy| over the range; beside
  it the original's own step-to-step scatter over that range (the size of a difference that is
  noise).

The original run is only read. The fork's direct-DEM twin is switched off.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def fork(src, run: str, step: int, scratch: Path, sets: list[str]):
    """The scratch store with a copy of ``run`` at checkpoint ``step``, options changed."""
    from services.store import RunStore

    rg = src.run_group(run)
    if str(step) not in rg["checkpoints"]:
        raise SystemExit(
            f"run {run} has no checkpoint {step}; kept: {sorted(map(int, rg['checkpoints'].group_keys()))}"
        )
    cp = json.loads(rg["checkpoints"][str(step)].attrs["attrs"])
    if scratch.exists():
        shutil.rmtree(scratch)
    dst = RunStore(scratch)
    attrs = src.run_attrs(run)
    keys = set(cp["committed_keys"]) | set(attrs["samples"])
    for k in keys:
        shutil.copytree(Path(src.url) / "states" / k, scratch / "states" / k)
    name = "fork"
    shutil.copytree(Path(src.url) / "runs" / run, scratch / "runs" / name)
    from paper_figures import set_option

    spec = json.loads(attrs["spec"])
    spec["farm"]["twin"] = False
    for s in sets:
        set_option(spec, s)
    from macro.spec import parse_scene

    try:
        parse_scene(spec)
    except ValueError as exc:
        raise SystemExit(f"--set: {exc}") from None
    keep = {k: v for k, v in attrs.items() if k not in ("twin", "result")}
    keep.update(spec=json.dumps(spec), checkpoint=step, status="cancelled", name=name)
    dst.run_group(name).attrs.put(keep)
    return dst, name


def records(store, run: str) -> dict:
    """A run's per-step costs and its mean-field curves (q/p', -sigma_yy, E_v as paper_figures.py
    defines them)."""
    from paper_figures import curves_of

    h = {k: store.history(run, k) for k in ("load", "newton_iter", "dem_steps", "task_time_s", "cutbacks")}
    c = curves_of("biaxial", {k: store.history(run, k) for k in ("E", "sigma", "p", "q", "E_v")})
    h.update(qp=c["qp"], syy=c["syy"], E_v=c["Ev"])
    return h


def plot(path: str, src, run: str, a: dict, b: dict, start: int, sets: list[str]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from paper_figures import curves_of

    twin = src.run_attrs(run).get("twin")
    tw = curves_of("biaxial", json.loads(twin)["curves"]) if twin else None
    fig, ax = plt.subplots(1, 3, figsize=(15, 4.2))
    series = [("original run", a, slice(0, None), "k-"), (f"fork: {' '.join(sets)}", b, slice(start - 1, None), "C3-")]
    for label, h, sl, style in series:
        x = 100.0 * h["load"][sl]
        ax[0].plot(x, h["syy"][sl], style, label=label)
        ax[1].plot(x, h["qp"][sl], style)
        ax[2].plot(x, h["E_v"][sl], style)
    if tw is not None:
        x = 100.0 * tw["x"]
        ax[0].plot(x, tw["syy"], "C0--", label="direct-DEM twin (same sample)")
        ax[1].plot(x, tw["qp"], "C0--")
        ax[2].plot(x, tw["Ev"], "C0--")
    for a_, yl in zip(
        ax,
        (
            "-sigma_yy [N/m] (compression > 0)",
            "q / p'  (q = (s1 - s2)/2, p' = -(s1 + s2)/2)",
            "E_v = det F - 1 (dilation > 0)",
        ),
    ):
        a_.set_xlabel("loading parameter [%] (axial strain -E_yy)")
        a_.set_ylabel(yl)
        a_.grid(alpha=0.3)
    ax[0].legend(fontsize=8)
    fig.suptitle(f"{run}: forked at record {start - 1}")
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--store", required=True)
    ap.add_argument("--run", required=True)
    ap.add_argument("--from-step", type=int, required=True)
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--scratch", default="out/fork")
    ap.add_argument("--json", default=None)
    ap.add_argument("--workers", type=int, default=0, help="dask workers (0: serial, in this process)")
    ap.add_argument(
        "--report-only",
        action="store_true",
        help="no new fork: report (and plot) the fork already in --scratch, e.g. one stopped by hand",
    )
    ap.add_argument(
        "--max-wall",
        type=float,
        default=None,
        metavar="S",
        help="stop the fork after S seconds (between evaluations) and report what it reached",
    )
    ap.add_argument(
        "--plot",
        default=None,
        metavar="PNG",
        help="-sigma_yy, q/p' and E_v against the loading parameter: the original run, the fork and "
        "the original's direct-DEM twin (biaxial and oedometer scenes)",
    )
    args = ap.parse_args()

    from services import fe2
    from services.executor import SerialExecutor
    from services.store import RunStore

    src = RunStore(args.store)
    start_rows = args.from_step + 1
    stop_at = args.from_step + args.steps
    if args.report_only:  # an earlier fork in --scratch, stopped by hand: report it
        dst, name = RunStore(args.scratch), "fork"
        report(args, src, dst, name, start_rows, stop_at, None, dst.run_attrs(name).get("error"))
        return
    dst, name = fork(src, args.run, args.from_step, Path(args.scratch), args.set)

    t_start = time.perf_counter()

    def should_stop():
        if args.max_wall is not None and time.perf_counter() - t_start > args.max_wall:
            return True
        h = dst.history(name, "load")
        return h is not None and h.shape[0] > stop_at

    cluster = client = None
    executor = SerialExecutor()
    if args.workers:
        from services.cluster import start_local_cluster
        from services.executor import DaskExecutor

        cluster, client = start_local_cluster(args.workers, dashboard=False)
        executor = DaskExecutor(client)
    t0 = time.perf_counter()
    message = None
    try:
        doc = fe2.run_scene(None, dst, name, executor=executor, resume=True, should_stop=should_stop)
        message = doc.get("message")
    except fe2.Cancelled:
        pass
    finally:
        if client is not None:
            client.close()
            cluster.close()
    wall = time.perf_counter() - t0
    report(args, src, dst, name, start_rows, stop_at, wall, message)


def report(args, src, dst, name: str, start_rows: int, stop_at: int, wall, message) -> None:
    a, b = records(src, args.run), records(dst, name)
    nb = min(b["load"].shape[0], stop_at + 1)
    lo, hi = float(b["load"][start_rows - 1]), float(b["load"][nb - 1])
    ib = np.arange(start_rows, nb)
    if a["load"][-1] < hi and src.run_attrs(args.run).get("status") == "running":
        raise SystemExit(f"the original run has not reached load {hi:.5g} yet (at {a['load'][-1]:.5g})")
    top = min(hi, float(a["load"][-1]))  # an original that ended earlier: compared where both are
    ia = np.nonzero((a["load"] > lo) & (a["load"] <= top + 1e-15))[0]

    def cost(h, idx, upto):
        dl = 1000.0 * (upto - lo)  # per 0.1 % of the loading parameter
        return {
            "records": int(idx.size),
            "reached": upto,
            "newton_per_0.1%": float(h["newton_iter"][idx].sum() / dl),
            "dem_steps_per_0.1%": float(h["dem_steps"][idx].sum() / dl),
            "task_time_s_per_0.1%": float(h["task_time_s"][idx].sum() / dl),
            "cutbacks": int(h["cutbacks"][idx].sum()),
        }

    forced = dst.history(name, "forced")
    out = {
        "command": " ".join(sys.argv),
        "set": args.set,
        "from_step": args.from_step,
        "load_range": [lo, hi],
        "fork": cost(b, ib, hi),
        "fork_wall_s": wall,
        "fork_workers": args.workers,
        "forced_steps": 0 if forced is None else int(np.count_nonzero(forced[ib])),
        "fork_status": dst.run_attrs(name).get("status"),
        "fork_message": message,
        "fork_solver": json.loads(dst.run_attrs(name)["spec"])["solver"],
        "original_status": src.run_attrs(args.run).get("status"),
        "fork_curve": {
            "load": b["load"][ib].tolist(),
            "qp": b["qp"][ib].tolist(),
            "syy": b["syy"][ib].tolist(),
            "newton": b["newton_iter"][ib].tolist(),
            "cutbacks": b["cutbacks"][ib].tolist(),
        },
    }
    if ia.size and top > lo:
        out["original"] = cost(a, ia, top)
        x = a["load"][: ia[-1] + 1]
        jb = ib[b["load"][ib] <= top + 1e-15]
        for k in ("qp", "syy"):
            ref = np.interp(b["load"][jb], x, a[k][: ia[-1] + 1])
            scale = float(np.max(np.abs(a[k][ia])))
            out[f"{k}_max_diff"] = float(np.max(np.abs(b[k][jb] - ref)) / scale) if jb.size else None
            out[f"{k}_mean_diff"] = float(np.mean(np.abs(b[k][jb] - ref)) / scale) if jb.size else None
            out[f"{k}_original_scatter"] = float(np.mean(np.abs(np.diff(a[k][np.r_[ia[0] - 1, ia]]))) / scale)
        out["ratio_dem_steps"] = out["fork"]["dem_steps_per_0.1%"] / out["original"]["dem_steps_per_0.1%"]
        out["ratio_task_time"] = out["fork"]["task_time_s_per_0.1%"] / out["original"]["task_time_s_per_0.1%"]
    if args.plot:
        plot(args.plot, src, args.run, a, b, start_rows, args.set)
    print(json.dumps(out, indent=1))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
