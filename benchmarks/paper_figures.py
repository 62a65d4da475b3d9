"""FE2 against the direct DEM, the paper's section 5 (figures 9 to 12) redrawn from our runs.

    NUMBA_CACHE_DIR=.numba_cache python3 benchmarks/paper_figures.py [--scenes oedometer isochoric shear biaxial-smooth biaxial-rough]
        [--workers 2] [--store out/paper/store] [--samples out/samples] [--twin-n 4900] [--out docs/paper_figures]

For each scene file in ``scenes/`` (the paper's size: 4 elements, 400-disc RVEs, df = 0.01,
eps = 2e-5, 100 load steps; Gauss-point settings at the scene defaults) it runs FE2 on a local
dask cluster (``services.fe2.run_scene``; an interrupted run is resumed from the store), takes
the run's direct-DEM twin on the same 400-disc sample (``farm.twin``) and runs the twin test
again on a ``--twin-n`` disc sample (``worker.element.run_test``, prepared once in
``--samples``). It writes per scene ``OUT/<scene>.json`` (curves of FE2 and both twins, wall
times, Newton iterations, task counts, det Q minimum per step) and ``OUT/<scene>.png``, and
``OUT/summary.json`` (rows of scenes not run in this call are kept) plus ``OUT/table.md`` with, against each twin:

- sigma_yy (shear: sigma_xy, > 0 along +gamma): max and mean of |FE2 - twin| / |twin| over the FE2 points;
- q/p': max and mean of |FE2 - twin| / max|twin q/p'| (q/p' is 0 at the start: a pointwise
  relative error is meaningless there);
- E_v: max and mean of |FE2 - twin| / max|twin E_v| (E_v also passes through 0);
- oedometer: K0 = sigma_xx / sigma_yy at the last point; biaxial: peak and residual (last) q/p'.

Definitions (2D): p' = -(sigma_1 + sigma_2) / 2, q = (sigma_1 - sigma_2) / 2, tension
positive; plots show compression positive (-sigma_yy, -E_yy), E_v = det F - 1 (dilation > 0).
An FE2 run that stops before the end (a failed step: the solver's reason is in the JSON) is
compared over the path it reached.
The twin is interpolated (linearly) at the FE2 loading parameter: the axial strain -E_yy, or
the shear strain gamma = 2 E_xy of the homogeneous field (F_xy).
"""

from __future__ import annotations

import argparse
import json
import logging
import time
import tomllib
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SCENES = ("oedometer", "isochoric", "shear", "biaxial-smooth", "biaxial-rough")


def set_option(spec: dict, dotted: str) -> None:
    """``--set KEY=VALUE``: a dotted scene-file key set to a value in TOML syntax, in place."""
    key, _, text = dotted.partition("=")
    if not text:
        raise SystemExit(f"--set {dotted!r}: expected KEY=VALUE")
    value = tomllib.loads(f"v = {text}")["v"]
    *path, last = key.split(".")
    node = spec
    for p in path:
        if p not in node or not isinstance(node[p], dict):
            raise SystemExit(f"--set {key}: no section {p!r} in the scene")
        node = node[p]
    node[last] = value  # an option the stored spec predates is added; parse_scene checks the name


def scene_spec(name: str, sets: list[str]):
    """The scene file ``scenes/<name>.toml`` with the ``--set`` options applied, parsed."""
    from macro.spec import parse_scene

    d = tomllib.loads((ROOT / "scenes" / f"{name}.toml").read_text())
    for s in sets:
        set_option(d, s)
    try:
        return parse_scene(d)
    except ValueError as exc:
        raise SystemExit(f"scene {name} with --set {' '.join(sets)}: {exc}") from None


def loading_parameter(test: str, E) -> np.ndarray:
    E = np.asarray(E, dtype=np.float64)
    if test == "shear":
        return E[:, 0, 1] + E[:, 1, 0]  # F_xy of a simple shear (E = F - I)
    return -E[:, 1, 1]


def stress_measure(test: str, sigma) -> np.ndarray:
    s = np.asarray(sigma, dtype=np.float64)
    return s[:, 0, 1] if test == "shear" else -s[:, 1, 1]  # shear: sigma_xy > 0 along +gamma


def curves_of(test: str, c: dict) -> dict:
    E, sigma = c["E"], c["sigma"]
    p, q = np.asarray(c["p"], dtype=np.float64), np.asarray(c["q"], dtype=np.float64)
    s = np.asarray(sigma, dtype=np.float64)
    return {
        "x": loading_parameter(test, E),
        "s": stress_measure(test, sigma),
        "qp": q / p,
        "Ev": np.asarray(c["E_v"], dtype=np.float64),
        "sxx": -s[:, 0, 0],
        "syy": -s[:, 1, 1],
        "p": p,
        "q": q,
    }


def errors(test: str, fe: dict, tw: dict) -> dict:
    x = fe["x"]
    m = (x > 0) & (x <= tw["x"].max() * (1 + 1e-9))
    out = {"n_points": int(m.sum())}
    ts = np.interp(x[m], tw["x"], tw["s"])
    rs = np.abs(fe["s"][m] - ts) / np.abs(ts)
    out.update(s_max=float(rs.max()), s_mean=float(rs.mean()))
    tq = np.interp(x[m], tw["x"], tw["qp"])
    rq = np.abs(fe["qp"][m] - tq) / np.max(np.abs(tw["qp"]))
    out.update(qp_max=float(rq.max()), qp_mean=float(rq.mean()))
    tv = np.interp(x[m], tw["x"], tw["Ev"])
    scale = np.max(np.abs(tw["Ev"]))
    if test in ("biaxial", "shear") and scale > 0:  # oedometer, isochoric: E_v prescribed
        rv = np.abs(fe["Ev"][m] - tv) / scale
        out.update(Ev_max=float(rv.max()), Ev_mean=float(rv.mean()))
    return out


def indicators(test: str, c: dict) -> dict:
    out = {
        "qp_peak": float(np.nanmax(c["qp"])),
        "qp_residual": float(c["qp"][-1]),
        "x_peak": float(c["x"][int(np.nanargmax(c["qp"]))]),
    }
    if test == "oedometer":
        out["K0"] = float(c["sxx"][-1] / c["syy"][-1])
    return out


def plot(name: str, test: str, fe: dict, twins: dict, path: Path, fe_label: str = "FE2") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    xl = "shear strain gamma = F_xy [-]" if test == "shear" else "axial strain -E_yy [-]"
    sl = "sigma_xy [N/m] (shear stress)" if test == "shear" else "-sigma_yy [N/m] (compression > 0)"
    fig, ax = plt.subplots(1, 4, figsize=(17, 3.9))
    styles = ("C0--", "C3:")
    if test == "oedometer":
        for c in (fe, *twins.values()):
            c["K0"] = c["sxx"] / c["syy"]
        third = ("K0", "K0 = sigma_xx / sigma_yy")
    elif test == "isochoric":
        third = ("sxx", "-sigma_xx [N/m] (lateral)")
    else:
        third = ("Ev", "E_v = det F - 1 (dilation > 0)")
    for a, key, lab in (
        (ax[0], "s", sl),
        (ax[1], "qp", "q / p'  (q = (s1 - s2)/2, p' = -(s1 + s2)/2)"),
        (ax[2], *third),
    ):
        a.plot(fe["x"], fe[key], "k-", lw=2, label=fe_label)
        for (lbl, tw), st in zip(twins.items(), styles):
            a.plot(tw["x"], tw[key], st, lw=1.5, label=lbl)
        a.set_xlabel(xl)
        a.set_ylabel(lab)
        a.grid(alpha=0.3)
    if test == "oedometer":  # the paper's figure 9: both stresses; K0 = sigma_xx / sigma_yy
        a = ax[3]
        a.plot(fe["x"], fe["sxx"], "k-", lw=2, label="FE2 -sigma_xx")
        for (lbl, tw), st in zip(twins.items(), styles):
            a.plot(tw["x"], tw["sxx"], st, lw=1.5, label=f"{lbl.split(',')[0]} {lbl.split(',')[1].strip()}: -sigma_xx")
        a.set_xlabel(xl)
        a.set_ylabel("-sigma_xx [N/m] (lateral)")
    else:  # the stress path (the paper's figure 11)
        a = ax[3]
        a.plot(fe["p"], fe["q"], "k-", lw=2)
        for tw, st in zip(twins.values(), styles):
            a.plot(tw["p"], tw["q"], st, lw=1.5)
        a.set_xlabel("p' [N/m]")
        a.set_ylabel("q [N/m]")
    a.grid(alpha=0.3)
    ax[0].legend(fontsize=7)
    fig.suptitle(f"{name}: FE2 against the direct DEM")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", nargs="+", default=list(SCENES))
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--store", default="out/paper/store")
    ap.add_argument("--samples", default="out/samples")
    ap.add_argument("--twin-n", type=int, default=4900)
    ap.add_argument("--out", default=str(ROOT / "docs" / "paper_figures"))
    ap.add_argument(
        "--partial", action="store_true", help="report an interrupted run as far as it got instead of resuming it"
    )
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="change a scene option (dotted scene-file key, TOML value), e.g. solver.accept_tol=0.03; needs --tag",
    )
    ap.add_argument(
        "--tag",
        default=None,
        help="run, output files and table rows named <scene>-<tag> (a variant beside the scene's own run)",
    )
    ap.add_argument(
        "--twin-big-from",
        default=None,
        metavar="DIR",
        help="take the --twin-n disc curves from DIR/<scene>.json of an earlier call (same scene "
        "loading, same n) instead of running that test again",
    )
    args = ap.parse_args()
    if args.set and not args.tag:
        raise SystemExit("--set changes the scene: name the variant with --tag")

    # the solver's per-step lines (iterations, residuals, cut-backs and their reasons) in the log
    handler = logging.StreamHandler()
    handler.setFormatter(logging.Formatter("%(asctime)s %(name)s: %(message)s"))
    logging.getLogger("macro").addHandler(handler)
    logging.getLogger("macro").setLevel(logging.INFO)

    from macro.spec import parse_scene
    from services import fe2
    from services.cluster import start_local_cluster
    from services.executor import DaskExecutor
    from services.store import RunStore
    from worker import element
    from worker.io import cached_prepare

    # (scene file, run name, spec) of each run: a bad --set is refused before anything starts
    runs = [(sc, f"{sc}-{args.tag}" if args.tag else sc, scene_spec(sc, args.set)) for sc in args.scenes]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    store = RunStore(args.store)
    cluster, client = start_local_cluster(args.workers, dashboard=False)
    old = out / "summary.json"  # rows of scenes not run this call are kept
    summary = json.loads(old.read_text()) if old.exists() else {}
    try:
        docs, walls, specs = {}, {}, {}
        for _scene, name, spec in runs:  # every FE2 run first (the twins' samples meanwhile)
            t0 = time.perf_counter()
            known = name in store.run_ids()
            status = store.run_attrs(name).get("status") if known else None
            if known:  # a stored run is reported with its own spec, whatever the scene file says now
                spec = parse_scene(store.spec(name))
            specs[name] = spec
            resume = status in ("running", "cancelled")
            doc = None
            if known and status in ("finished", "failed") and store.run_attrs(name).get("result"):
                doc = json.loads(store.run_attrs(name)["result"])  # ended earlier: its result
            elif resume and args.partial:
                # an interrupted run reported as far as it got: its committed steps, and its twin,
                # stored by the run once done, else (interrupted before) run again here
                from worker.state import RVEState

                attrs = store.run_attrs(name)
                if "twin" in attrs:
                    twin = json.loads(attrs["twin"])
                else:
                    tw = element.run_test(
                        RVEState.from_dict(store.get_state(attrs["samples"][0])),
                        fe2.TWIN_TEST[spec.scene],
                        spec.loading.strain,
                        points=spec.farm.twin_points,
                    )
                    twin = {
                        "curves": element.columns(tw["curves"]),
                        "dem_steps": tw["dem_steps"],
                        "wall_time_s": tw["wall_time_s"],
                    }
                doc = fe2.build_result(store, name, spec, twin)
                doc["status"] = f"partial: {len(doc['newton']) - 1} of {spec.loading.steps} steps"
            if doc is None:
                doc = fe2.run_scene(None if resume else spec, store, name, executor=DaskExecutor(client), resume=resume)
            docs[name], walls[name] = doc, time.perf_counter() - t0
            print(f"{name}: {doc['status']} in {walls[name]:.0f} s, Newton {sum(doc['newton'])}", flush=True)
        for scene, name, _ in runs:
            spec = specs[name]
            test = fe2.TWIN_TEST[spec.scene]
            doc, wall_fe2 = docs[name], walls[name]
            fe = curves_of(test, doc["curves"])
            twins = {}
            tw400 = curves_of(test, doc["twin"])
            twins[f"DEM twin, {spec.material.dem.get('n', 400)} discs (same sample)"] = tw400
            if args.twin_big_from:
                twbig, t_prep, wall_big, big_from = earlier_twin_big(
                    Path(args.twin_big_from) / f"{scene}.json", test, spec, args.twin_n
                )
            else:
                big = fe2.dem_params(spec).replace(n=args.twin_n)
                t1 = time.perf_counter()
                st, _ = cached_prepare(big, args.samples)
                t_prep = time.perf_counter() - t1
                t2 = time.perf_counter()
                res = element.run_test(st, test, spec.loading.strain, points=spec.farm.twin_points)
                wall_big = time.perf_counter() - t2
                twbig, big_from = curves_of(test, element.columns(res["curves"])), None
            twins[f"DEM, {args.twin_n} discs"] = twbig
            row = {
                "scene": name,
                "set": args.set,
                "solver_changes": doc.get("solver_changes") or None,
                "twin_big_from": big_from,
                "test": test,
                "n": int(spec.material.dem.get("n", 400)),
                "status": doc["status"],
                "message": doc.get("message"),
                "fe2_wall_s": doc["wall_time_s"],
                "fe2_wall_this_call_s": wall_fe2,
                "newton": doc["newton"],
                "tasks": doc["tasks"],
                "dem_steps": doc["dem_steps"],
                "twin400_wall_s": (doc.get("twin_info") or {}).get("wall_time_s"),
                "twin_big_wall_s": wall_big,
                "twin_big_prep_s": t_prep,
                "vs_twin400": errors(test, fe, tw400),
                "vs_twin_big": errors(test, fe, twbig),
                "fe2": indicators(test, fe),
                "twin400": indicators(test, tw400),
                "twin_big": indicators(test, twbig),
                "unstable_points_max": (
                    max(sum(u) for u in doc["detq"]["unstable"])
                    if doc.get("detq") and doc["detq"].get("unstable")
                    else None
                ),
            }
            summary[name] = row
            keep = {
                "fe2": {k: v.tolist() for k, v in fe.items()},
                "twin400": {k: v.tolist() for k, v in tw400.items()},
                "twin_big": {k: v.tolist() for k, v in twbig.items()},
                "row": row,
                "definitions": "x: -E_yy (shear: gamma = F_xy); s: -sigma_yy (shear: -sigma_xy); qp: q/p'; "
                "Ev: det F - 1; sxx, syy: -sigma_xx, -sigma_yy; p' = -(s1+s2)/2, q = (s1-s2)/2 [N/m]",
                "detq_min": (doc.get("detq") or {}).get("min"),
            }
            (out / f"{name}.json").write_text(json.dumps(keep))
            plot(
                name,
                test,
                fe,
                twins,
                out / f"{name}.png",
                f"FE2 ({spec.mesh.nx * spec.mesh.ny} elements, {row['n']}-disc RVEs)",
            )
            print(json.dumps(row), flush=True)
            (out / "summary.json").write_text(json.dumps(summary, indent=1))
    finally:
        client.close()
        cluster.close()
    (out / "table.md").write_text(table(summary, args.twin_n))
    print(table(summary, args.twin_n))


def earlier_twin_big(path: Path, test: str, spec, n: int):
    """The ``n``-disc DEM curves an earlier call wrote in ``path``, checked to be the same test
    over the same loading on the same number of discs; with that call's wall times."""
    if not path.exists():
        raise SystemExit(f"--twin-big-from: no {path}")
    old = json.loads(path.read_text())
    row = old["row"]
    if row.get("test") != test or row.get("n") != int(spec.material.dem.get("n", 400)):
        raise SystemExit(
            f"--twin-big-from {path}: test {row.get('test')!r} / n {row.get('n')}, "
            f"not {test!r} / {spec.material.dem.get('n', 400)}"
        )
    x = np.asarray(old["twin_big"]["x"], dtype=np.float64)
    if abs(float(np.max(np.abs(x))) - spec.loading.strain) > 1e-9 * spec.loading.strain:
        raise SystemExit(
            f"--twin-big-from {path}: the {n}-disc curve ends at {np.max(np.abs(x)):.6g}, "
            f"the scene's loading at {spec.loading.strain:.6g}"
        )
    tw = {k: np.asarray(v, dtype=np.float64) for k, v in old["twin_big"].items()}
    return tw, row.get("twin_big_prep_s"), row.get("twin_big_wall_s"), str(path)


def table(summary: dict, nbig: int) -> str:
    lines = [
        "| scene | FE2 wall [s] | Newton its | twin | sigma max / mean | q/p' max / mean (of peak) "
        "| E_v max / mean (of max) | FE2 peak q/p' | twin peak | FE2 residual | twin residual | K0 FE2 / twin |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, r in summary.items():
        for tw, key in ((f"{r.get('n', 400)} (same sample)", "twin400"), (f"{nbig}", "twin_big")):
            e = r["vs_" + ("twin400" if key == "twin400" else "twin_big")]
            k0 = f"{r['fe2']['K0']:.3f} / {r[key]['K0']:.3f}" if "K0" in r["fe2"] else ""
            ev = f"{100 * e['Ev_max']:.1f} / {100 * e['Ev_mean']:.1f} %" if "Ev_max" in e else "prescribed"
            lines.append(
                f"| {name} | {r['fe2_wall_s']:.0f} | {sum(r['newton'])} | {tw} "
                f"| {100 * e['s_max']:.1f} / {100 * e['s_mean']:.1f} % | {100 * e['qp_max']:.1f} / {100 * e['qp_mean']:.1f} % "
                f"| {ev} | {r['fe2']['qp_peak']:.3f} | {r[key]['qp_peak']:.3f} | {r['fe2']['qp_residual']:.3f} "
                f"| {r[key]['qp_residual']:.3f} | {k0} |"
            )
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
