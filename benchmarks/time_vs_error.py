#!/usr/bin/env python3
"""Run time against error: settings that trade speed for accuracy, timed and compared to a fine reference.

    NUMBA_CACHE_DIR=.numba_cache python3 benchmarks/time_vs_error.py --level dem [--quick]
    NUMBA_CACHE_DIR=.numba_cache python3 benchmarks/time_vs_error.py --level fe2 [--quick]

Writes ``docs/time_vs_error/{level}[-quick].json``, ``.md`` (the table) and ``.png`` (Pareto plot:
wall time against error, log-log, Pareto front highlighted, points labelled), see
docs/time_vs_error.md.

Level ``dem``: the drained biaxial direct-DEM element test (sigma_xx = -sigma0 servo, F_yy = 1 - e)
to 5 % axial strain, 50 output points (``worker.element.run_test``). Samples are prepared once per
(N, seed) with the default DEM parameters (``worker.io.cached_prepare``, cached in ``--cache``) and
the test-stage settings (integrator, dt_factor, inertial number) are swapped into the prepared
state's parameters, so a variant at the reference N and seed runs on the very same packing as the
reference and its error is purely numerical. Reference: N = 400, seed 1, Gear at dt = 0.05 t_c,
I = 1e-4. Variants: I in {1e-3, 3e-3, 1e-2} (and 3e-4), Gear 0.05 / 0.06, Verlet 0.15 / 0.2, and
N = 100 (seeds 1..3, mean error: includes sample-to-sample scatter and size effect) plus N = 400
seeds 2, 3 (the scatter floor at the reference N). Errors, on the reference strain grid (|E_yy|,
linear interpolation): sigma_yy pointwise relative error (max, mean over points 1..50); q/p error
relative to the reference peak q/p (pointwise relative error of q/p is meaningless near e = 0 where
q/p = 0), max and mean; relative error of the peak q/p. Wall time: of ``run_test`` only (median of
``--reps`` runs, default 2); the preparation is reported separately.

Level ``fe2``: ``services.fe2.run_scene`` on the smooth biaxial scene (spec as in
benchmarks/fe2_farm.py), 1 element, n = 64 discs, shared sample, serial executor, with the
direct-DEM twin (farm.twin = true). Every row starts from the paper's Gauss-point settings spelled
out (Ii 1.5e-3, It 1.5e-4, ttol 1e-5, undamped relaxation), whatever the scene defaults are.
Variants sweep tangent.relax_damping and tangent.relax_fire with tangent.inertial_iter/inertial_tangent,
tangent.tol, solver.tol, tangent.method (rate / condensed) and loading.steps; without --quick also
tangent reuse, adaptive load steps, the Verlet integrator and another RVE size. Errors of the macro
sigma_yy and q/p against (a) the run's own twin (``doc["twin"]``, interpolated at the FE2 strains)
and (b) a fine FE2 reference (inertial numbers 30x below the paper's, damped relaxation, tight
tolerances, the most steps). Wall time:
the whole run_scene minus the preparation and the twin (both reported).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
OUT = ROOT / "docs" / "time_vs_error"


# ---------------------------------------------------------------------------- errors
def curve_errors(e, syy, qp, e_ref, syy_ref, qp_ref) -> dict:
    """Errors of a curve (e, syy, qp) against a reference, on the reference grid e_ref (|E_yy|).

    Reference points beyond the curve's strain range are dropped (no extrapolation).
    """
    e, syy, qp = map(np.asarray, (e, syy, qp))
    e_ref, syy_ref, qp_ref = map(np.asarray, (e_ref, syy_ref, qp_ref))
    o = np.argsort(e)
    e, syy, qp = e[o], syy[o], qp[o]
    m = (e_ref > 0) & (e_ref <= e[-1] * (1 + 1e-9)) & (e_ref >= e[0] - 1e-12)
    if not m.any():
        return {"n_points": 0}
    s_i = np.interp(e_ref[m], e, syy)
    q_i = np.interp(e_ref[m], e, qp)
    rs = np.abs(s_i - syy_ref[m]) / np.abs(syy_ref[m])
    peak_ref = float(np.max(np.abs(qp_ref)))
    rq = np.abs(q_i - qp_ref[m]) / peak_ref
    return {
        "n_points": int(m.sum()),
        "syy_max": float(rs.max()),
        "syy_mean": float(rs.mean()),
        "qp_max": float(rq.max()),
        "qp_mean": float(rq.mean()),
        "qp_peak": float(abs(np.max(q_i) - np.max(qp_ref[m])) / abs(np.max(qp_ref[m]))),
    }


def mean_errors(errs: list[dict]) -> dict:
    keys = [k for k in errs[0] if k != "n_points"]
    out = {k: float(np.mean([e[k] for e in errs])) for k in keys}
    out["n_points"] = errs[0]["n_points"]
    out["per_seed"] = errs
    return out


# ---------------------------------------------------------------------------- Pareto plot
def pareto_mask(t, err) -> np.ndarray:
    """True for points no other point beats in both time and error (ties kept)."""
    t, err = np.asarray(t), np.asarray(err)
    keep = np.ones(len(t), dtype=bool)
    for i in range(len(t)):
        dom = (t <= t[i]) & (err <= err[i]) & ((t < t[i]) | (err < err[i]))
        keep[i] = not dom.any()
    return keep


def plot(rows, metrics, path, title):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(metrics), figsize=(6.2 * len(metrics), 5.2))
    axes = np.atleast_1d(axes)
    for ax, (key, label) in zip(axes, metrics):
        rr = [r for r in rows if r.get("error") and r["error"].get(key) is not None and r["error"][key] > 0]
        if not rr:
            continue
        t = np.array([r["wall_s"] for r in rr])
        err = np.array([r["error"][key] for r in rr])
        pm = pareto_mask(t, err)
        ax.scatter(t[~pm], err[~pm], c="0.55", s=28, label="dominated")
        ax.scatter(t[pm], err[pm], c="C3", s=40, label="Pareto front", zorder=3)
        o = np.argsort(t[pm])
        ax.plot(t[pm][o], err[pm][o], "C3-", lw=1.2, drawstyle="steps-post")
        for r, x, y in zip(rr, t, err):
            ax.annotate(r["label"], (x, y), fontsize=7, xytext=(3, 3), textcoords="offset points")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("wall time [s]")
        ax.set_ylabel(label)
        ax.grid(True, which="both", lw=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def fmt(x, p=3):
    if x is None:
        return "-"
    if isinstance(x, float):
        return f"{x:.{p}g}" if abs(x) < 1e4 else f"{x:.3e}"
    return str(x)


# ---------------------------------------------------------------------------- level dem
def dem_curve(res):
    c = res["curves"]
    e = np.array([-pt["E"][1][1] for pt in c])
    syy = np.array([pt["sigma"][1][1] for pt in c])
    qp = np.array([pt["q_over_p"] for pt in c])
    return e, syy, qp


def run_dem(args) -> dict:
    from worker import element
    from worker.io import cached_prepare
    from worker.params import DemParams

    cache = Path(args.cache)
    strain, points = args.strain, args.points
    preps: dict = {}

    def sample(n, seed):
        if (n, seed) not in preps:
            t0 = time.perf_counter()
            st, info = cached_prepare(DemParams(n=n, seed=seed), cache)
            preps[(n, seed)] = (
                st,
                {
                    "n": n,
                    "seed": seed,
                    "cached": info is None,
                    "prepare_wall_s": None if info is None else info.wall_time_s,
                    "load_or_prepare_s": time.perf_counter() - t0,
                },
            )
            print(f"  sample n={n} seed={seed}: {preps[(n, seed)][1]}", flush=True)
        return preps[(n, seed)][0]

    def one(n, seed, integrator, dt, I, reps):
        base = sample(n, seed)
        walls, res = [], None
        for _ in range(reps):
            st = dataclasses.replace(
                base.copy(), params=base.params.replace(integrator=integrator, dt_factor=dt, inertial_number=I)
            )
            res = element.run_test(st, "biaxial", strain, points=points, inertial_number=I)
            walls.append(res["wall_time_s"])
        return res, walls

    # warm-up: load/compile numba kernels outside any timing
    w0 = time.perf_counter()
    st = sample(100, 1)
    for integ in ("gear", "verlet"):
        s2 = dataclasses.replace(st.copy(), params=st.params.replace(integrator=integ))
        element.run_test(s2, "biaxial", 0.002, points=2, inertial_number=1e-2)
    print(f"warm-up {time.perf_counter() - w0:.1f} s", flush=True)

    ref_I = args.ref_inertial
    print(f"reference: n={args.ref_n} gear 0.05 I={ref_I}", flush=True)
    ref_res, ref_walls = one(args.ref_n, 1, "gear", 0.05, ref_I, args.reps)
    e_ref, s_ref, q_ref = dem_curve(ref_res)
    reference = {
        "n": args.ref_n,
        "seed": 1,
        "integrator": "gear",
        "dt_factor": 0.05,
        "inertial_number": ref_I,
        "wall_s": statistics.median(ref_walls),
        "walls": ref_walls,
        "dem_steps": ref_res["dem_steps"],
        "peak_q_over_p": float(np.max(q_ref)),
        "curves": {"e": e_ref.tolist(), "sigma_yy": s_ref.tolist(), "q_over_p": q_ref.tolist()},
    }

    integrators = [("gear", 0.05), ("gear", 0.06), ("verlet", 0.15), ("verlet", 0.2)]
    Is = [1e-3, 3e-3, 1e-2] if args.quick else [3e-4, 1e-3, 3e-3, 1e-2]
    variants = []  # (label, n, seeds, integrator, dt, I)
    for integ, dt in integrators:
        for I in Is:
            variants.append((f"{integ[0].upper()}{dt:g} I{I:.0e} N{args.ref_n}", args.ref_n, [1], integ, dt, I))
    if not args.quick:
        variants.append((f"V0.15 I{ref_I:.0e} N{args.ref_n}", args.ref_n, [1], "verlet", 0.15, ref_I))
        variants.append((f"V0.2 I{ref_I:.0e} N{args.ref_n}", args.ref_n, [1], "verlet", 0.2, ref_I))
    seeds = [1, 2] if args.quick else [1, 2, 3]
    for integ, dt, I in [("gear", 0.05, 1e-3), ("verlet", 0.15, 1e-3), ("verlet", 0.2, 1e-2), ("gear", 0.05, ref_I)]:
        variants.append(
            (f"{integ[0].upper()}{dt:g} I{I:.0e} N100 (mean s{seeds[0]}-{seeds[-1]})", 100, seeds, integ, dt, I)
        )
    if not args.quick:
        # scatter floor at the reference N: other seeds at the reference settings and at a cheap setting
        variants.append((f"G0.05 I{ref_I:.0e} N{args.ref_n} (mean s2-3)", args.ref_n, [2, 3], "gear", 0.05, ref_I))
        variants.append((f"G0.05 I1e-03 N{args.ref_n} (mean s2-3)", args.ref_n, [2, 3], "gear", 0.05, 1e-3))

    rows = []
    for label, n, sds, integ, dt, I in variants:
        errs, walls_all, steps = [], [], []
        for sd in sds:
            reps = args.reps if len(sds) == 1 else 1
            res, walls = one(n, sd, integ, dt, I, reps)
            e, s, q = dem_curve(res)
            errs.append(curve_errors(e, s, q, e_ref, s_ref, q_ref))
            walls_all.append(statistics.median(walls))
            steps.append(res["dem_steps"])
        err = errs[0] if len(errs) == 1 else mean_errors(errs)
        row = {
            "label": label,
            "n": n,
            "seeds": sds,
            "integrator": integ,
            "dt_factor": dt,
            "inertial_number": I,
            "wall_s": float(np.mean(walls_all)),
            "walls": walls_all,
            "dem_steps": float(np.mean(steps)),
            "error": err,
            "scatter": len(sds) > 1 or sds != [1] or n != args.ref_n,
        }
        rows.append(row)
        print(
            f"{label:40s} wall {row['wall_s']:7.2f} s  syy max {err['syy_max']:.3g}  "
            f"qp max {err['qp_max']:.3g} mean {err['qp_mean']:.3g} peak {err['qp_peak']:.3g}",
            flush=True,
        )
    return {
        "level": "dem",
        "quick": args.quick,
        "strain": strain,
        "points": points,
        "reps": args.reps,
        "reference": reference,
        "rows": rows,
        "samples": [v[1] for v in preps.values()],
    }


def dem_table(doc) -> str:
    ref = doc["reference"]
    pm_q = pareto_mask([r["wall_s"] for r in doc["rows"]], [r["error"]["qp_max"] for r in doc["rows"]])
    pm_s = pareto_mask([r["wall_s"] for r in doc["rows"]], [r["error"]["qp_mean"] for r in doc["rows"]])
    lines = [
        f"Reference: N = {ref['n']}, seed 1, Gear dt = 0.05 t_c, I = {ref['inertial_number']:g}: "
        f"run_test {ref['wall_s']:.2f} s (median of {len(ref['walls'])}), {ref['dem_steps']} DEM steps, "
        f"peak q/p {ref['peak_q_over_p']:.4f}.",
        "",
        "| setting | N | seeds | integrator dt | I | wall [s] | speed-up | DEM steps | sigma_yy err max / mean "
        "| q/p err max / mean (of peak) | peak q/p err | Pareto (q/p max: Q, q/p mean: M) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r, a, b in zip(doc["rows"], pm_q, pm_s):
        e = r["error"]
        lines.append(
            f"| {r['label']} | {r['n']} | {','.join(map(str, r['seeds']))} | {r['integrator']} {r['dt_factor']:g} "
            f"| {r['inertial_number']:g} | {r['wall_s']:.3g} | {ref['wall_s'] / r['wall_s']:.3g} "
            f"| {r['dem_steps']:.0f} | {100 * e['syy_max']:.2f} % / {100 * e['syy_mean']:.2f} % "
            f"| {100 * e['qp_max']:.2f} % / {100 * e['qp_mean']:.2f} % | {100 * e['qp_peak']:.2f} % "
            f"| {'Q' if a else ''}{' M' if b else ''} |"
        )
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------- level fe2
def fe2_spec(n, steps, strain, overrides: dict) -> dict:
    d = {
        "name": "tve-biaxial",
        "scene": "biaxial",
        "platen": "smooth",
        "sigma0": 1e5,
        "mesh": {"width": 0.05, "height": 0.1, "nx": 1, "ny": 1},
        "loading": {"strain": strain, "steps": steps},
        "material": {"kind": "dem", "dem": {"n": n, "seed": 1}},
        # the paper's settings, spelled out: rows do not depend on the scene defaults
        "tangent": {"inertial_iter": 1.5e-3, "inertial_tangent": 1.5e-4, "tol": 1e-5, "relax_damping": 0.0},
        "solver": {"tol": 1e-3, "floor_tol": 1e-2, "max_iter": 12},
        "farm": {"twin": True},
    }
    for path, val in overrides.items():
        *secs, key = path.split(".")
        node = d
        for sec in secs:
            node = node.setdefault(sec, {})
        node[key] = val
    if d["solver"]["floor_tol"] < d["solver"]["tol"]:
        d["solver"]["floor_tol"] = d["solver"]["tol"]
    return d


def fe2_curve(doc):
    c = doc["curves"]
    e = np.array([-E[1][1] for E in c["E"]])
    syy = np.array([s[1][1] for s in c["sigma"]])
    p, q = np.array(c["p"]), np.array(c["q"])
    return e, syy, q / p


def twin_curve(tw):
    e = np.array([-E[1][1] for E in tw["E"]])
    syy = np.array([s[1][1] for s in tw["sigma"]])
    return e, syy, np.array(tw["q_over_p"])


def run_fe2(args) -> dict:
    from macro.spec import parse_scene
    from services import fe2
    from services.executor import SerialExecutor
    from services.store import RunStore

    n = args.fe2_n
    strain = args.fe2_strain
    steps = args.fe2_steps
    default = {}
    # quasi-static reference: inertial numbers 30x below the paper's (the relaxation damped: at
    # these numbers it moves P by 3-6e-5; benchmarks/relax_damping.py), tight tolerances
    fine = {
        "tangent.inertial_iter": 5e-5,
        "tangent.inertial_tangent": 5e-6,
        "tangent.relax_damping": 0.7,
        "tangent.tol": 1e-6,
        "solver.tol": 1e-4,
        "solver.floor_tol": 1e-3,
    }
    damped = {"tangent.relax_damping": 0.7}
    variants = [
        ("paper settings (rate, Ii 1.5e-3, It 1.5e-4, ttol 1e-5, stol 1e-3, undamped)", steps, default),
        ("damped 0.7", steps, damped),
        (
            "damped 0.7, Ii 5e-4 It 5e-5",
            steps,
            {**damped, "tangent.inertial_iter": 5e-4, "tangent.inertial_tangent": 5e-5},
        ),
        (
            "damped 0.7, Ii 1.5e-4 It 1.5e-5 (scene default)",
            steps,
            {**damped, "tangent.inertial_iter": 1.5e-4, "tangent.inertial_tangent": 1.5e-5},
        ),
        (
            "FIRE, Ii 1.5e-4 It 1.5e-5",
            steps,
            {"tangent.relax_fire": True, "tangent.inertial_iter": 1.5e-4, "tangent.inertial_tangent": 1.5e-5},
        ),
        (
            "FIRE + damped 0.7, Ii 1.5e-4 It 1.5e-5",
            steps,
            {**damped, "tangent.relax_fire": True, "tangent.inertial_iter": 1.5e-4, "tangent.inertial_tangent": 1.5e-5},
        ),
        (
            "FIRE, Ii 5e-4 It 5e-5",
            steps,
            {"tangent.relax_fire": True, "tangent.inertial_iter": 5e-4, "tangent.inertial_tangent": 5e-5},
        ),
        (
            "Ii 1.5e-4 It 1.5e-5 (undamped)",
            steps,
            {"tangent.inertial_iter": 1.5e-4, "tangent.inertial_tangent": 1.5e-5},
        ),
        ("Ii 5e-4 It 5e-5 (undamped)", steps, {"tangent.inertial_iter": 5e-4, "tangent.inertial_tangent": 5e-5}),
        ("Ii 5e-3 It 5e-4", steps, {"tangent.inertial_iter": 5e-3, "tangent.inertial_tangent": 5e-4}),
        ("Ii 1.5e-2 It 1.5e-3", steps, {"tangent.inertial_iter": 1.5e-2, "tangent.inertial_tangent": 1.5e-3}),
        ("ttol 1e-4", steps, {"tangent.tol": 1e-4}),
        ("stol 1e-2", steps, {"solver.tol": 1e-2}),
        ("stol 1e-4", steps, {"solver.tol": 1e-4, "solver.floor_tol": 1e-3}),
        ("condensed", steps, {"tangent.method": "condensed"}),
        (f"steps {max(1, steps // 2)}", max(1, steps // 2), default),
    ]
    if not args.quick:
        variants.append((f"steps {2 * steps}", 2 * steps, default))
        variants.append(
            (
                "condensed Ii 5e-3",
                steps,
                {"tangent.method": "condensed", "tangent.inertial_iter": 5e-3, "tangent.inertial_tangent": 5e-4},
            )
        )
        variants.append(("tangent reuse 2", steps, {"solver.tangent_reuse": 2}))
        variants.append(
            (
                f"adaptive: nominal {2 * steps} steps, growth x4, hard > 6",
                2 * steps,
                {"solver.max_growth": 4.0, "solver.hard_iterations": 6},
            )
        )
        variants.append(("verlet 0.15", steps, {"material.dem.integrator": "verlet", "material.dem.dt_factor": 0.15}))
        variants.append(("N 100 (another sample)", steps, {"material.dem.n": 100}))
        variants.append(
            (
                "damped 0.7, Ii 1.5e-4 It 1.5e-5, tangent reuse 2",
                steps,
                {
                    **damped,
                    "tangent.inertial_iter": 1.5e-4,
                    "tangent.inertial_tangent": 1.5e-5,
                    "solver.tangent_reuse": 2,
                },
            )
        )
        variants.append(
            (
                "damped 0.7, Ii 5e-4 It 5e-5, tangent reuse 2",
                steps,
                {**damped, "tangent.inertial_iter": 5e-4, "tangent.inertial_tangent": 5e-5, "solver.tangent_reuse": 2},
            )
        )
        variants.append(
            (
                "damped 0.7, Ii 5e-4 It 5e-5, condensed",
                steps,
                {
                    **damped,
                    "tangent.inertial_iter": 5e-4,
                    "tangent.inertial_tangent": 5e-5,
                    "tangent.method": "condensed",
                },
            )
        )
    ref_steps = steps if args.quick else 2 * steps
    ref_label = f"fine reference (Ii 5e-5 It 5e-6 damped 0.7, ttol 1e-6, stol 1e-4, steps {ref_steps})"

    def one(label, st, ov):
        spec = fe2_spec(n, st, strain, ov)
        with tempfile.TemporaryDirectory() as d:
            t0 = time.perf_counter()
            doc = fe2.run_scene(parse_scene(spec), RunStore(f"{d}/store"), "id", executor=SerialExecutor())
            wall = time.perf_counter() - t0
        prep = sum(v["wall_time_s"] for v in (doc["samples"] or {}).values())
        twin_s = (doc.get("twin_info") or {}).get("wall_time_s", 0.0) or 0.0
        r = {
            "label": label,
            "steps": st,
            "overrides": ov,
            "tangent": spec["tangent"],
            "status": doc["status"],
            "message": doc.get("message"),
            "wall_total_s": wall,
            "prep_s": prep,
            "twin_s": twin_s,
            "wall_s": wall - prep - twin_s,
            "dem_task_time_s": doc["timings"]["dem_task_time_s"],
            "dem_steps": doc["dem_steps"],
            "newton": doc["newton"],
            "tasks": doc["tasks"],
        }
        e, s, q = fe2_curve(doc)
        r["curves"] = {"e": e.tolist(), "sigma_yy": s.tolist(), "q_over_p": q.tolist()}
        if doc["twin"]:
            te, ts, tq = twin_curve(doc["twin"])
            r["twin_curves"] = {"e": te.tolist(), "sigma_yy": ts.tolist(), "q_over_p": tq.tolist()}
            # twin interpolated at the FE2 strains (twin is the finer grid)
            r["error_twin"] = curve_errors(te, ts, tq, e, s, q)
        print(
            f"{label:60s} {doc['status']} wall {r['wall_s']:.1f} s (total {wall:.1f}, prep {prep:.1f}, "
            f"twin {twin_s:.1f}) newton {doc['newton']} err_twin {r.get('error_twin')}",
            flush=True,
        )
        return r

    if args.only:
        variants = [v for v in variants if any(o in v[0] for o in args.only)]
    ref = one(ref_label, ref_steps, fine)
    rows = [one(*v) for v in variants]
    er, sr, qr = (np.array(ref["curves"][k]) for k in ("e", "sigma_yy", "q_over_p"))
    for r in rows:
        e, s, q = (np.array(r["curves"][k]) for k in ("e", "sigma_yy", "q_over_p"))
        # the reference at the variant's strains (the reference has at least as many steps)
        r["error"] = _errors_at(e, s, q, er, sr, qr)
    ref["error"] = None
    return {
        "level": "fe2",
        "quick": args.quick,
        "n": n,
        "strain": strain,
        "steps": steps,
        "reference": ref,
        "rows": rows,
    }


def _errors_at(e, s, q, er, sr, qr) -> dict:
    """Errors of the curve (e, s, q) against the reference (er, sr, qr) at the curve's own points."""
    m = (e > 0) & (e <= er.max() * (1 + 1e-9))
    si = np.interp(e[m], er, sr)
    qi = np.interp(e[m], er, qr)
    rs = np.abs(s[m] - si) / np.abs(si)
    peak = float(np.max(np.abs(qr)))
    rq = np.abs(q[m] - qi) / peak
    return {
        "n_points": int(m.sum()),
        "syy_max": float(rs.max()),
        "syy_mean": float(rs.mean()),
        "qp_max": float(rq.max()),
        "qp_mean": float(rq.mean()),
        "qp_final": float(abs(q[m][-1] - qi[-1]) / peak),
    }


def fe2_table(doc) -> str:
    ref = doc["reference"]
    rows = doc["rows"]
    pm = pareto_mask([r["wall_s"] for r in rows], [r["error"]["qp_max"] for r in rows])
    lines = [
        f"Fine FE2 reference: {ref['label']}: status {ref['status']}, {ref['wall_s']:.1f} s "
        f"(total {ref['wall_total_s']:.1f} s, preparation {ref['prep_s']:.1f} s, twin {ref['twin_s']:.1f} s), "
        f"Newton iterations {ref['newton']}, twin error sigma_yy max {100 * ref['error_twin']['syy_max']:.2f} %, "
        f"q/p max {100 * ref['error_twin']['qp_max']:.2f} % (of peak).",
        "",
        "| setting | steps | status | wall [s] | speed-up | Newton its | DEM steps | vs fine FE2: sigma_yy max "
        "| q/p max (of peak) | vs twin: sigma_yy max | q/p max (of peak) | Pareto (q/p vs fine) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r, p in zip(rows, pm):
        e, t = r["error"], r.get("error_twin") or {}
        lines.append(
            f"| {r['label']} | {r['steps']} | {r['status']} | {r['wall_s']:.3g} | {ref['wall_s'] / r['wall_s']:.3g} "
            f"| {sum(r['newton'][1:]) if len(r['newton']) > 1 else r['newton']} | {r['dem_steps']} "
            f"| {100 * e['syy_max']:.3f} % | {100 * e['qp_max']:.3f} % "
            f"| {100 * t.get('syy_max', float('nan')):.3f} % | {100 * t.get('qp_max', float('nan')):.3f} % "
            f"| {'Q' if p else ''} |"
        )
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------- main
def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--level", choices=("dem", "fe2"), default="dem")
    ap.add_argument("--quick", action="store_true", help="fewer variants (and one repetition)")
    ap.add_argument("--reps", type=int, default=None, help="timed repetitions per variant (default 2, quick 1)")
    ap.add_argument(
        "--cache",
        default="/tmp/rvefarm_time_vs_error_samples",
        help="cache of prepared samples (worker.io.cached_prepare)",
    )
    ap.add_argument("--strain", type=float, default=0.05)
    ap.add_argument("--points", type=int, default=50)
    ap.add_argument("--ref-n", type=int, default=400)
    ap.add_argument("--ref-inertial", type=float, default=1e-4)
    ap.add_argument("--fe2-n", type=int, default=64)
    ap.add_argument("--fe2-steps", type=int, default=4)
    ap.add_argument("--fe2-strain", type=float, default=0.004)
    ap.add_argument("--out", default=str(OUT))
    ap.add_argument("--only", nargs="+", default=None, help="fe2: only the variants whose label contains one of these")
    ap.add_argument("--tag", default=None, help="suffix of the output files' names")
    ap.add_argument("--replot", action="store_true", help="redo table and plot from the stored JSON (no runs)")
    args = ap.parse_args()
    if args.reps is None:
        args.reps = 1 if args.quick else 2
    os.environ.setdefault("NUMBA_CACHE_DIR", str(ROOT / ".numba_cache"))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    stem = args.level + ("-quick" if args.quick else "") + (f"-{args.tag}" if args.tag else "")
    old = json.loads((out / f"{stem}.json").read_text()) if args.replot else None
    if args.level == "dem":
        doc = old or run_dem(args)
        table = dem_table(doc)
        metrics = [
            ("qp_mean", "mean |q/p - ref| / peak ref q/p"),
            ("qp_max", "max |q/p - ref| / peak ref q/p"),
            ("syy_mean", "mean rel. error of sigma_yy"),
        ]
        title = (
            f"biaxial DEM element test to {args.strain:g}: run_test wall time vs error "
            f"(ref N={args.ref_n} Gear 0.05 I={args.ref_inertial:g})"
        )
    else:
        doc = old or run_fe2(args)
        table = fe2_table(doc)
        metrics = [("qp_max", "max |q/p - fine FE2| / peak"), ("syy_max", "max rel. error of sigma_yy vs fine FE2")]
        title = (
            f"FE2 smooth biaxial, 1 element, n={args.fe2_n}, strain {args.fe2_strain:g}: wall time "
            f"(excl. prep, twin) vs error against the fine FE2 run"
        )
    if old is None:
        doc["total_wall_s"] = time.perf_counter() - t0
        doc["command"] = " ".join(sys.argv)
    (out / f"{stem}.json").write_text(json.dumps(doc, indent=1))
    (out / f"{stem}.md").write_text(table)
    plot(doc["rows"], metrics, out / f"{stem}.png", title)
    print(table)
    print(f"wrote {out}/{stem}.json .md .png in {doc.get('total_wall_s', 0):.0f} s")


if __name__ == "__main__":
    main()
