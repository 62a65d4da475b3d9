"""FE2 under hostile settings: does every run converge, or stop with a clear reason?

    python3 benchmarks/hostile.py [--scenes oedometer biaxial isochoric shear] [--timeout 600]
                                  [--only NAME ...] [--jobs 1] [--json FILE] [--table FILE]
                                  [--set KEY=VALUE ...]

Each of the four scenes (one element, four Gauss points, a shared 64-disc sample, three steps to
0.3 % strain, serial executor, no twin) is run once at its baseline settings and once per hostile
variant, one knob at a time:

- perturbation eps 1e-9 and 1e-1 (baseline 2e-5), variation step df 1e-4 and 2 (baseline 0.01);
- contact stiffness number kappa 1e2 and 1e5 (baseline 1e3); friction mu 0 and 1 (0.5);
- a tiny RVE of 16 discs;
- one large load step (the whole 0.3 % in one step; and 3 % in one step).

``--set`` (dotted scene keys, TOML values, e.g. ``tangent.relax_fire=true``) changes every run,
the baseline included, before its variant's knob: the same stress test of another setting.
Every run is a separate process with a wall-time limit, so a hang would be reported, not suffered.
Per run: status (finished / failed with the solver's or the material's message / error with
the exception / time limit: not finished within --timeout, terminated by the harness), Newton iterations per step, cut-backs, unstable Gauss points (det Q <=
noise) at the last step with a tangent, non-finite values anywhere in the curves (must be 0:
a NaN is never silent), DEM steps and wall time. Writes a JSON file and a Markdown table.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import os
import tempfile
import time
import traceback

SCENES = ("oedometer", "biaxial", "isochoric", "shear")

VARIANTS = {
    "baseline": {},
    "eps=1e-9": {"tangent": {"eps": 1e-9}},
    "eps=1e-1": {"tangent": {"eps": 1e-1}},
    "df=1e-4": {"tangent": {"df": 1e-4}},
    "df=2": {"tangent": {"df": 2.0}},
    "kappa=1e2": {"dem": {"kappa": 1e2}},
    "kappa=1e5": {"dem": {"kappa": 1e5}},
    "mu=0": {"dem": {"mu": 0.0}},
    "mu=1": {"dem": {"mu": 1.0}},
    "n=16": {"dem": {"n": 16}},
    "1 step": {"loading": {"steps": 1}},
    "1 step of 3%": {"loading": {"steps": 1, "strain": 0.03}},
}


def scene(name: str, variant: dict, sets=()) -> dict:
    """The scene of one run: the baseline, the ``--set`` options, then the variant's knob (which wins)."""
    from paper_figures import set_option

    d = {
        "name": f"hostile-{name}",
        "scene": name,
        "sigma0": 1e5,
        "mesh": {"width": 0.05, "height": 0.05 if name in ("oedometer", "shear") else 0.1, "nx": 1, "ny": 1},
        "loading": {"strain": 0.003, "steps": 3},
        "material": {"kind": "dem", "samples": "shared", "dem": {"n": 64, "seed": 1}},
        "tangent": {"method": "rate", "df": 0.01, "eps": 2e-5},
        "solver": {"tol": 1e-4, "floor_tol": 1e-2, "max_iter": 20},
        "farm": {"twin": False},
    }
    if name in ("oedometer", "biaxial"):
        d["platen"] = "smooth"
    for s in sets:
        set_option(d, s)
    for sec, node in (("tangent", d["tangent"]), ("dem", d["material"]["dem"]), ("loading", d["loading"])):
        node.update(variant.get(sec, {}))
    return d


def _child(spec: dict, out: str) -> None:
    from macro.spec import parse_scene
    from services import fe2
    from services.executor import SerialExecutor
    from services.store import RunStore

    t0 = time.perf_counter()
    try:
        with tempfile.TemporaryDirectory() as d:
            store = RunStore(f"{d}/store")
            doc = fe2.run_scene(parse_scene(spec), store, "h", executor=SerialExecutor())
            cut = store.history("h", "cutbacks")
            rec = {
                "status": doc["status"],
                "message": doc.get("message"),
                "tasks": doc["tasks"],
                "newton": doc["newton"],
                "cutbacks": int(cut.sum()) if cut is not None else 0,
                "dem_steps": doc["dem_steps"],
                "load_reached": doc["curves"]["load"][-1],
                "nonfinite": _nonfinite(doc["curves"]) + _nonfinite((doc["detq"] or {}).get("min")),
                "unstable_last": (
                    sum(doc["detq"]["unstable"][-1]) if doc["detq"] and doc["detq"]["unstable"] else None
                ),
                "unstable_any": (
                    sum(any(u) for u in zip(*doc["detq"]["unstable"]))
                    if doc["detq"] and doc["detq"]["unstable"]
                    else None
                ),
            }
    except Exception as exc:  # a clear stop is fine; record what it said
        rec = {"status": "error", "message": f"{type(exc).__name__}: {exc}", "trace": traceback.format_exc(limit=3)}
    rec["wall_time_s"] = time.perf_counter() - t0
    with open(out, "w") as fh:
        json.dump(rec, fh)


def _nonfinite(x) -> int:
    if x is None:
        return 0
    if isinstance(x, dict):
        return sum(_nonfinite(v) for v in x.values())
    if isinstance(x, (list, tuple)):
        return sum(_nonfinite(v) for v in x)
    return int(isinstance(x, float) and not math.isfinite(x))


def run_one(spec: dict, timeout: float) -> dict:
    ctx = mp.get_context("spawn")
    with tempfile.TemporaryDirectory() as d:
        out = os.path.join(d, "r.json")
        p = ctx.Process(target=_child, args=(spec, out))
        t0 = time.perf_counter()
        p.start()
        p.join(timeout)
        if p.is_alive():
            p.terminate()
            p.join(10)
            return {
                "status": "time limit",
                "message": f"no result within {timeout:.0f} s (terminated by the harness)",
                "wall_time_s": time.perf_counter() - t0,
            }
        if not os.path.exists(out):
            return {
                "status": "crashed",
                "message": f"process exit code {p.exitcode}",
                "wall_time_s": time.perf_counter() - t0,
            }
        with open(out) as fh:
            return json.load(fh)


def table(rows: list[dict]) -> str:
    lines = [
        "| scene | setting | status | Newton iterations per step | cut-backs | unstable points (last / ever, of 4) "
        "| non-finite | DEM steps | wall [s] | message |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        msg = (r.get("message") or "").replace("|", "/")
        if r["status"] == "finished":
            msg = ""
        un = "-" if r.get("unstable_last") is None else f"{r['unstable_last']} / {r['unstable_any']}"
        lines.append(
            f"| {r['scene']} | {r['variant']} | {r['status']} | {r.get('newton', '-')} | "
            f"{r.get('cutbacks', '-')} | {un} | {r.get('nonfinite', '-')} | {r.get('dem_steps', '-')} | "
            f"{r['wall_time_s']:.1f} | {msg[:160]} |"
        )
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenes", nargs="+", default=list(SCENES), choices=SCENES)
    ap.add_argument("--only", nargs="+", default=None, help="variant names (default all)")
    ap.add_argument("--timeout", type=float, default=600.0, help="wall-time limit per run [s]")
    ap.add_argument("--json", default=None)
    ap.add_argument("--table", default=None)
    ap.add_argument(
        "--jobs",
        type=int,
        default=1,
        help="runs at once, each in its own process (default 1; at most one per free core, or the "
        "wall-time limit measures the contention)",
    )
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a scene option changed in every run (dotted key, TOML value), e.g. tangent.relax_fire=true",
    )
    args = ap.parse_args()
    if args.jobs < 1:
        raise SystemExit(f"--jobs must be >= 1, got {args.jobs}")
    todo = [
        (sc, name, var) for sc in args.scenes for name, var in VARIANTS.items() if not args.only or name in args.only
    ]

    def go(item):
        sc, name, var = item
        r = run_one(scene(sc, var, args.set), args.timeout)
        r.update(scene=sc, variant=name)
        print(json.dumps({k: v for k, v in r.items() if k != "trace"}), flush=True)
        return r

    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(args.jobs) as pool:  # threads only wait: every run is its own process
        rows = list(pool.map(go, todo))  # in the order of the table
    md = table(rows)
    print("\n" + md)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=1)
    if args.table:
        with open(args.table, "w") as fh:
            fh.write(md + "\n")


if __name__ == "__main__":
    main()
