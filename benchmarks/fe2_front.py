#!/usr/bin/env python3
"""The FE2 time / error front at the paper's size: which integrator, relaxation, inertial numbers
and Newton operator the scene defaults should be.

    NUMBA_CACHE_DIR=.numba_cache python3 benchmarks/fe2_front.py [--strain 0.01] [--steps 10]
        [--workers 2] [--only LABEL ...] [--out docs/fe2_front]

The paper-size smooth biaxial (``scenes/biaxial-smooth.toml``: 2 x 2 elements, 16 Gauss points,
400-disc cells, one shared sample) to ``--strain`` in ``--steps`` load steps (default: the first
1 % at the scene's 100-step schedule) on a local cluster of ``--workers`` processes, once per
variant. Every variant changes one thing (or a named pair) against "today", the scene defaults
before this front was measured, spelled out (Gear at 0.05, damped relaxation 0.7, no FIRE,
Ii 1.5e-4, It 1.5e-5, solver.tol 1e-3, rate tangent in Newton, tangent runs relaxed). All variants start from the
same prepared sample (the preparation does not depend on the integrator or the relaxation:
``worker.rve.prep_params``), prepared once in the first run's store and copied.

Errors of -sigma_yy and q/p against (a) a fine reference FE2 run (Verlet, damped relaxation,
inertial numbers 30x below the paper's, tight tolerances), and (b) the run's direct-DEM twin on
the same sample, on the FE2 strain grid: max and mean relative error of sigma_yy, and of q/p
relative to the reference's largest q/p. Wall time: the whole run minus the preparation; the
twin runs in the background on the same workers and is in it. Writes ``OUT/front.json`` and
``OUT/front.md``.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
import tomllib
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

TODAY = {
    "material.dem.integrator": "gear",
    "tangent.relax_damping": 0.7,
    "tangent.relax_fire": False,
    "tangent.inertial_iter": 1.5e-4,
    "tangent.inertial_tangent": 1.5e-5,
    "solver.tol": 1e-3,
    "solver.floor_tol": 1e-2,
    "tangent.newton": "rate",
    "tangent.relax_tangent_runs": True,
}
FIRE = {"material.dem.integrator": "verlet", "tangent.relax_damping": 0.0, "tangent.relax_fire": True}
VARIANTS = [
    ("today (gear, damped 0.7, Ii 1.5e-4)", {}),
    ("verlet", {"material.dem.integrator": "verlet"}),
    ("verlet + FIRE", FIRE),
    ("verlet + FIRE, Ii 5e-4 It 5e-5", {**FIRE, "tangent.inertial_iter": 5e-4, "tangent.inertial_tangent": 5e-5}),
    (
        "verlet + FIRE, Ii 1.5e-3 It 1.5e-4 (paper)",
        {**FIRE, "tangent.inertial_iter": 1.5e-3, "tangent.inertial_tangent": 1.5e-4},
    ),
    ("verlet + FIRE, condensed Newton", {**FIRE, "tangent.newton": "condensed"}),
    ("verlet + FIRE, eps relative 0.1", {**FIRE, "tangent.eps_relative": 0.1}),
    (
        "verlet + damped 0.7, Ii 5e-4 It 5e-5",
        {"material.dem.integrator": "verlet", "tangent.inertial_iter": 5e-4, "tangent.inertial_tangent": 5e-5},
    ),
]
# ensembles against single larger cells at the same DEM work per point (--only ensemble)
ENSEMBLES = [
    ("ensemble: 2 cells of 400", {**FIRE, "material.cells": 2}),
    ("ensemble: 4 cells of 400", {**FIRE, "material.cells": 4}),
    ("one cell of 800", {**FIRE, "material.dem.n": 800}),
    ("one cell of 1600", {**FIRE, "material.dem.n": 1600}),
]
VARIANTS += ENSEMBLES
# the Newton iterations of the FIRE default: tangent reuse and the solver tolerance (--only newton:);
# "newton: defaults" is the FIRE row at this script's solver.tol 1e-3 (TODAY), the spec's default
NEWTON = [
    ("newton: defaults", FIRE),
    ("newton: tangent reuse 1", {**FIRE, "solver.tangent_reuse": 1}),
    ("newton: solver tol 3e-3", {**FIRE, "solver.tol": 3e-3}),
    ("newton: solver tol 5e-3", {**FIRE, "solver.tol": 5e-3}),
    ("newton: tangent reuse 2", {**FIRE, "solver.tangent_reuse": 2}),
    ("newton: solver tol 3e-3, tangent reuse 1", {**FIRE, "solver.tol": 3e-3, "solver.tangent_reuse": 1}),
    ("newton: solver tol 3e-3, tangent reuse 2", {**FIRE, "solver.tol": 3e-3, "solver.tangent_reuse": 2}),
]
VARIANTS += NEWTON
# the tangent runs' relaxations (--only "tangent:"): "tangent: runs relaxed" is the FIRE row again
# (the earlier default), beside the default since then, for a side-by-side pair in one sitting
TANGENT = [
    ("tangent: runs relaxed", FIRE),
    ("tangent: runs unrelaxed (the default)", {**FIRE, "tangent.relax_tangent_runs": False}),
]
VARIANTS += TANGENT
FINE = (
    "fine reference (verlet, damped 0.7, Ii 5e-5 It 5e-6, ttol 1e-6, stol 1e-4)",
    {
        "material.dem.integrator": "verlet",
        "tangent.inertial_iter": 5e-5,
        "tangent.inertial_tangent": 5e-6,
        "tangent.tol": 1e-6,
        "solver.tol": 1e-4,
        "solver.floor_tol": 1e-3,
    },
)


def spec_for(strain: float, steps: int, overrides: dict) -> dict:
    spec = tomllib.loads((ROOT / "scenes" / "biaxial-smooth.toml").read_text())
    spec["name"] = "front"
    spec["loading"] = {"strain": strain, "steps": steps}
    spec.setdefault("farm", {})["twin_points"] = max(2, steps)
    for k, v in {**TODAY, **overrides}.items():
        *path, last = k.split(".")
        node = spec
        for p in path:
            node = node.setdefault(p, {})
        node[last] = v
    return spec


def curve(doc: dict, key: str = "curves"):
    c = doc[key]
    E = np.asarray(c["E"])
    s = np.asarray(c["sigma"])
    e = -E[:, 1, 1]
    syy = -s[:, 1, 1]
    p = -0.5 * (s[:, 0, 0] + s[:, 1, 1])
    q = np.sqrt((0.5 * (s[:, 0, 0] - s[:, 1, 1])) ** 2 + (0.5 * (s[:, 0, 1] + s[:, 1, 0])) ** 2)
    return e, syy, q / p


def errors(e, syy, qp, e_ref, syy_ref, qp_ref) -> dict:
    """On the points of (e, syy, qp) past 0 within the reference's range, the reference interpolated."""
    o = np.argsort(e_ref)
    m = (e > 0) & (e <= e_ref[o][-1] * (1 + 1e-9))
    s_i = np.interp(e[m], e_ref[o], syy_ref[o])
    q_i = np.interp(e[m], e_ref[o], qp_ref[o])
    rs = np.abs(syy[m] - s_i) / np.abs(s_i)
    rq = np.abs(qp[m] - q_i) / np.max(np.abs(qp_ref))
    return {
        "syy_max": float(rs.max()),
        "syy_mean": float(rs.mean()),
        "qp_max": float(rq.max()),
        "qp_mean": float(rq.mean()),
        "points": int(m.sum()),
    }


def big_dem_reference(n: int, strain: float, points: int, cache: Path) -> dict:
    """The drained biaxial element test on one n-disc cell (the scene's DEM parameters, Verlet,
    I = 1e-4), to the front's strain: the material's response without FE2, a reference that the
    ensembles and larger cells are compared with; cached in ``cache``."""
    from worker import element
    from worker.io import cached_prepare
    from worker.params import DemParams

    path = cache / f"dem-ref-{n}-{strain:g}.json"
    if path.exists():
        return json.loads(path.read_text())
    st, _ = cached_prepare(DemParams(n=n, seed=1, sigma0=1e5), cache / "samples")
    st.params = st.params.replace(inertial_number=1e-4)
    res = element.run_test(st, "biaxial", strain, points=points)
    c = element.columns(res["curves"])
    doc = {
        "n": n,
        "e": [-E[1][1] for E in c["E"]],
        "syy": [-s[1][1] for s in c["sigma"]],
        "qp": c["q_over_p"],
        "dem_steps": res["dem_steps"],
    }
    path.write_text(json.dumps(doc))
    return doc


def run_one(label: str, overrides: dict, args, client, sample_store: Path | None, run_id: str) -> dict:
    from macro.spec import parse_scene
    from services import fe2
    from services.executor import DaskExecutor
    from services.store import RunStore

    spec = parse_scene(spec_for(args.strain, args.steps, overrides))
    with tempfile.TemporaryDirectory() as d:
        if sample_store is not None and sample_store.exists():
            shutil.copytree(sample_store, f"{d}/store")
        store = RunStore(f"{d}/store")
        t0 = time.perf_counter()
        doc = fe2.run_scene(spec, store, run_id, executor=DaskExecutor(client))  # a new run: its own samples
        wall = time.perf_counter() - t0
        if sample_store is not None and not sample_store.exists():
            shutil.copytree(f"{d}/store", sample_store)
    prep = sum(float(v.get("wall_time_s", 0.0)) for v in (doc["samples"] or {}).values() if not v.get("reused"))
    r = {
        "label": label,
        "overrides": overrides,
        "status": doc["status"],
        "message": doc.get("message"),
        "wall_s": wall - prep,
        "prep_s": prep,
        "newton": doc["newton"],
        "residuals": doc.get("residuals"),
        "iterations": int(sum(doc["newton"])),
        "dem_steps": doc["dem_steps"],
        "tasks": doc["tasks"],
        "forced_steps": doc["forced_steps"],
        "dem_task_time_s": doc["timings"]["dem_task_time_s"],
        "noise": doc.get("noise"),
        "accepted_at_noise": doc.get("accepted_at_noise", 0),
    }
    e, s, q = curve(doc)
    r["curves"] = {"e": e.tolist(), "syy": s.tolist(), "qp": q.tolist()}
    if doc.get("twin"):
        te, ts, tq = curve(doc, "twin")
        r["twin"] = {"e": te.tolist(), "syy": ts.tolist(), "qp": tq.tolist()}
        r["error_twin"] = errors(e, s, q, te, ts, tq)
    print(
        f"{label:55s} {doc['status']:8s} wall {r['wall_s']:7.1f} s  iterations {r['iterations']:3d}  "
        f"DEM steps {doc['dem_steps']:.3g}  err_twin {r.get('error_twin')}",
        flush=True,
    )
    return r


def big_err(r: dict) -> str:
    e = r.get("error_big")
    return "-" if not e else f"{100 * e['syy_mean']:.2f} / {100 * e['qp_mean']:.2f} %"


def noise_of(r: dict) -> str:
    n = r.get("noise")
    if not n:
        return "-"
    v = [x for x in n["mean_se"][1:] if x is not None]
    return f"{np.mean(v):.3g}" if v else "-"


def table(rows: list, ref: dict | None) -> str:
    lines = [
        "| variant | status | wall [s] | x today | Newton iterations | DEM steps | sigma_yy err max / mean "
        "(fine ref) | q/p err max / mean (fine ref) | sigma_yy err mean (twin) | q/p err mean (twin) | "
        "sigma_yy / q/p err mean (big DEM) | mean SE of P [N/m] |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    today = rows[0]["wall_s"] if rows else None
    for r in rows:
        ef = r.get("error_ref") or {}
        et = r.get("error_twin") or {}

        def f(k, ef=ef):
            return f"{100 * ef[k]:.2f} %" if ef else "-"

        lines.append(
            f"| {r['label']} | {r['status']} | {r['wall_s']:.0f} | {r['wall_s'] / today:.2f} | "
            f"{r['iterations']} | {r['dem_steps']:.3g} | {f('syy_max')} / {f('syy_mean')} | "
            f"{f('qp_max')} / {f('qp_mean')} | {100 * et.get('syy_mean', float('nan')):.2f} % | "
            f"{100 * et.get('qp_mean', float('nan')):.2f} % | {big_err(r)} | {noise_of(r)} |"
        )
    return "\n".join(lines) + "\n"


def save(jpath: Path, args, rows: dict, ref: dict | None) -> list:
    """Write the JSON (rows in the variants' order, errors against the reference when there is one)."""
    ordered = [rows[lab] for lab, _ in VARIANTS if lab in rows]
    if ref is not None:
        e_r, s_r, q_r = (np.asarray(ref["curves"][k]) for k in ("e", "syy", "qp"))
        for r in ordered:
            c = r["curves"]
            r["error_ref"] = errors(np.asarray(c["e"]), np.asarray(c["syy"]), np.asarray(c["qp"]), e_r, s_r, q_r)
    big = getattr(args, "_big", None)
    if big is not None:
        e_b, s_b, q_b = (np.asarray(big[k]) for k in ("e", "syy", "qp"))
        for r in ordered:
            c = r["curves"]
            r["error_big"] = errors(np.asarray(c["e"]), np.asarray(c["syy"]), np.asarray(c["qp"]), e_b, s_b, q_b)
    doc = {
        "command": "python3 benchmarks/fe2_front.py " + " ".join(sys.argv[1:]),
        "strain": args.strain,
        "steps": args.steps,
        "workers": args.workers,
        "today": TODAY,
        "rows": ordered,
        "reference": ref,
    }
    jpath.write_text(json.dumps(doc, indent=1))
    return ordered


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--strain", type=float, default=0.01)
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument(
        "--only",
        nargs="*",
        default=None,
        help="labels containing any of these (the fine reference is kept from the JSON when not run)",
    )
    ap.add_argument("--no-fine", action="store_true", help="do not run the fine reference")
    ap.add_argument("--out", default=str(ROOT / "docs" / "fe2_front"))
    ap.add_argument(
        "--big-n",
        type=int,
        default=None,
        help="also compare every row with the direct DEM "
        "biaxial on one cell of this many discs (e.g. 4900; prepared once, cached in OUT)",
    )
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    from services.cluster import start_local_cluster

    old = {}
    jpath = out / "front.json"
    if jpath.exists():
        old = json.loads(jpath.read_text())
    args._big = None
    if args.big_n:
        args._big = big_dem_reference(args.big_n, args.strain, 4 * args.steps, out)
    cluster, client = start_local_cluster(args.workers, dashboard=False)
    client.run(lambda: __import__("worker.rve"))  # numba's cache loaded before any timing
    rows = {r["label"]: r for r in old.get("rows", [])}
    ref = old.get("reference")
    sample_store = out / "_sample_store"
    try:
        variants = VARIANTS if not args.only else [v for v in VARIANTS if any(o in v[0] for o in args.only)]
        for i, (label, ov) in enumerate(variants):
            rows[label] = run_one(label, ov, args, client, sample_store, f"v{i}")
            save(jpath, args, rows, ref)  # each row as soon as it is measured
        if not args.no_fine:
            ref = run_one(*FINE, args, client, sample_store, "fine")
    finally:
        client.close()
        cluster.close()
        shutil.rmtree(sample_store, ignore_errors=True)
    ordered = save(jpath, args, rows, ref)
    md = table(ordered, ref)
    if ref is not None:
        md += f"\nFine reference: {ref['label']}, {ref['status']}, {ref['wall_s']:.0f} s, {ref['iterations']} iterations.\n"
    (out / "front.md").write_text(md)
    print(md)


if __name__ == "__main__":
    main()
