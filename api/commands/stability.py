"""``rvefarm stability [TEST]``: det Q of the DEM tangent along a direct element test (paper section 4).

Writes ``DIR/result.json`` (``kind: "stability"``, see ``docs/stability.md``) and the plots
``stress_strain.png`` (paper fig. 5), ``size.png`` (fig. 6), ``df.png`` (fig. 7), ``eps.png``
(fig. 8), ``detq.png`` and ``stress_test.png``; prints one JSON line with the unstable counts.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from worker.catalog import TESTS  # noqa: E402 - the element tests' one list

from ._dem_options import add_dem_options, params_from_args


def register(sub) -> None:
    p = sub.add_parser("stability", help="micro-scale stability study: det Q of the DEM tangent along an element test")
    p.add_argument("test", nargs="?", default="biaxial", choices=TESTS, help="element test (default biaxial)")
    add_dem_options(p)
    g = p.add_argument_group("study")
    g.add_argument("--strain", type=float, default=0.1, help="final axial (shear) strain, magnitude (default 0.1)")
    g.add_argument(
        "--de",
        "--dE",
        dest="dE",
        type=float,
        default=1e-3,
        help="reference increment dE between samples; df is relative to it (default 1e-3)",
    )
    g.add_argument(
        "--points",
        type=int,
        default=None,
        help="M, sample points with a tangent (default 20; with --protocol driven every increment, strain / dE)",
    )
    g.add_argument(
        "--sizes",
        type=int,
        nargs="+",
        default=None,
        help="specimen sizes N (default 400 1024 3025 4900; --n N alone means --sizes N)",
    )
    g.add_argument(
        "--seeds",
        type=int,
        nargs="+",
        default=None,
        help="K: seeds 1..K; several values: those seeds (default: --seed, else 1). With several "
        "seeds det Q gets an error bar (detq_se) and unstable points are counted beyond it",
    )
    g.add_argument(
        "--protocol",
        choices=("relaxed", "driven"),
        default="driven",
        help="driven (default): no relaxation, the base state is the flowing state of the test at the "
        "paper's inertial numbers, the variation (df = 1: dE) and perturbations drive on from it, eps "
        "relative to the variation; relaxed: every run ends in a relaxation at fixed F (the earlier "
        "default, and what FE2's Gauss points do)",
    )
    g.add_argument(
        "--eps-relative",
        type=float,
        default=None,
        help="eps = r df max|dF| (within 2e-7 .. 1e-3) instead of the absolute --eps (driven: 0.01)",
    )
    g.add_argument(
        "--df",
        type=float,
        default=None,
        help="variation factor of the size sweep (default 0.01; with --protocol driven 1: a variation of "
        "dE, past the contacts' elastic range)",
    )
    g.add_argument("--eps", type=float, default=2e-5, help="perturbation of the size sweep (default 2e-5)")
    g.add_argument(
        "--df-list",
        type=float,
        nargs="+",
        default=[0.05, 0.1, 0.2, 0.5, 1.0],
        help="variation sweep (paper fig. 7; default 0.05 0.1 0.2 0.5 1)",
    )
    g.add_argument("--df-list-eps", type=float, default=2e-6, help="eps of the variation sweep (default 2e-6)")
    g.add_argument(
        "--eps-list",
        type=float,
        nargs="+",
        default=[2e-6, 2e-5, 2e-4, 2e-3],
        help="perturbation sweep (paper fig. 8; default 2e-6 2e-5 2e-4 2e-3; relaxed protocol)",
    )
    g.add_argument(
        "--eps-relative-list",
        type=float,
        nargs="+",
        default=[1e-3, 1e-2, 1e-1, 1.0],
        help="the driven protocol's perturbation sweep and stress-test eps, as eps / (df max|dF|) "
        "(default 0.001 0.01 0.1 1)",
    )
    g.add_argument(
        "--eps-list-df",
        type=float,
        default=None,
        help="df of the perturbation sweep (default 0.01; driven: 1, the variation of the size sweep)",
    )
    g.add_argument(
        "--sweep-n",
        type=int,
        default=None,
        help="size of the df / eps sweeps and the stress test (default 3025 if among the sizes, else the largest size)",
    )
    g.add_argument("--inertial-iter", type=float, default=1.5e-3, help="inertial number of base runs (default 1.5e-3)")
    g.add_argument(
        "--inertial-tangent",
        type=float,
        default=1.5e-4,
        help="inertial number of variation / perturbation runs (default 1.5e-4)",
    )
    g.add_argument(
        "--relax-damping",
        type=float,
        default=0.0,
        help="local (Cundall) damping alpha of the relaxations ending base and tangent runs (default 0: none)",
    )
    g.add_argument(
        "--relax-fire",
        action="store_true",
        help="FIRE relaxation (velocities turned along the forces, stopped when the power turns "
        "negative) in those relaxations (default: plain dynamics)",
    )
    g.add_argument("--rel-noise", type=float, default=1e-6, help="det Q noise band / max|D|^2 (default 1e-6)")
    g.add_argument(
        "--collapse-p",
        type=float,
        default=0.1,
        help="base states with p < collapse_p sigma0 after relaxation count as collapsed (default 0.1)",
    )
    g.add_argument("--no-condensed", action="store_true", help="skip the condensed tangent at the base states")
    g.add_argument("--no-stress-test", action="store_true", help="skip the stress test of the tangent")
    g.add_argument(
        "--no-sweeps",
        action="store_true",
        help="skip the df / eps sweeps (figures 7, 8); with --no-stress-test the size sweep alone (figures 5, 6)",
    )
    g.add_argument("--stress-eps", type=float, nargs="+", default=[2e-7, 2e-6, 2e-5, 2e-4])
    g.add_argument(
        "--stress-inertial",
        type=float,
        nargs="+",
        default=[5e-5, 1.2e-4, 1.5e-4, 2.1e-4, 5e-4],
        help="tangent inertial numbers of the stress test (iteration: 10x)",
    )
    g.add_argument("--stress-tol", type=float, nargs="+", default=[1e-4, 1e-5, 1e-6, 1e-7])
    p.add_argument(
        "--sample-cache", default=None, help="directory of cached prepared samples (prepared once per parameter set)"
    )
    p.add_argument(
        "--part-cache",
        default=None,
        metavar="DIR",
        help="directory of finished pieces (base runs, tangents, stress-test variants) so that an "
        "interrupted study resumes where it stopped (default OUT/parts)",
    )
    p.add_argument("--no-part-cache", action="store_true", help="keep finished pieces in memory only")
    p.add_argument(
        "--reverse-points",
        action="store_true",
        help="take the size sweep's points from the last one back: a second process on the same "
        "--part-cache (with its own --out) then shares that work with the first (each skips "
        "what the other finished; the sweeps and the stress test are not split)",
    )
    p.add_argument(
        "--replot",
        default=None,
        metavar="RESULT",
        help="re-summarise an earlier result.json (classification, counts) and redraw its plots next to it",
    )
    p.add_argument(
        "--estimate-from",
        default=None,
        help="print the expected wall time of this study from the costs in an earlier result.json and exit",
    )
    p.add_argument(
        "--fe2-count",
        nargs="+",
        default=None,
        metavar="FE2",
        help="count the unstable Gauss points along FE2 paths (a run's result.json, or a figure file of "
        "benchmarks/paper_figures.py) against the seed noise of --noise-from; writes OUT/fe2_count.json and exits",
    )
    p.add_argument(
        "--noise-from",
        default=None,
        metavar="RESULT",
        help="with --fe2-count: a study result.json at the FE2 Gauss-point settings with 2 or more seeds",
    )
    p.add_argument(
        "--merge",
        nargs="+",
        default=None,
        metavar="RESULT",
        help="one study from parts run separately (the same settings, other sizes or seeds): writes "
        "OUT/result.json and its plots, summarised anew, and exits",
    )
    p.add_argument(
        "--noise-n", type=int, default=400, help="with --fe2-count: the cell size N of the noise (default 400)"
    )
    p.add_argument("--out", default="out/stability", help="output directory (result.json, PNG plots)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def study_from_args(args):
    import dataclasses

    from worker.stability import DRIVEN_DF, StudySettings

    sizes = args.sizes or ([args.n] if args.n is not None else [400, 1024, 3025, 4900])
    seeds = args.seeds or ([args.seed] if args.seed is not None else [1])
    if args.seeds and len(args.seeds) == 1:  # --seeds K: K samples, seeds 1..K
        if args.seeds[0] < 1:
            raise ValueError(f"--seeds: K must be >= 1, got {args.seeds[0]}")
        seeds = list(range(1, args.seeds[0] + 1))
    sweep_n = args.sweep_n if args.sweep_n is not None else (3025 if 3025 in sizes else max(sizes))
    study = StudySettings(
        test=args.test,
        strain=args.strain,
        dE=args.dE,
        points=20 if args.points is None else args.points,
        sizes=tuple(sizes),
        seeds=tuple(seeds),
        df=0.01 if args.df is None else args.df,
        eps=args.eps,
        df_list=tuple(args.df_list),
        df_list_eps=args.df_list_eps,
        eps_list=tuple(args.eps_list),
        eps_list_df=0.01 if args.eps_list_df is None else args.eps_list_df,
        eps_relative_list=tuple(args.eps_relative_list),
        sweep_n=sweep_n,
        inertial_iter=args.inertial_iter,
        inertial_tangent=args.inertial_tangent,
        tol=None,
        relax_damping=args.relax_damping,
        relax_fire=args.relax_fire,
        condensed=not args.no_condensed,
        stress=not args.no_stress_test,
        stress_eps=tuple(args.stress_eps),
        stress_inertial=tuple(args.stress_inertial),
        stress_tol=tuple(args.stress_tol),
        rel_noise=args.rel_noise,
        collapse_p=args.collapse_p,
        protocol=args.protocol,
        eps_relative=args.eps_relative,
        sweeps=not args.no_sweeps,
    )
    if study.protocol == "driven":  # its own defaults: every increment, a variation of dE
        study = dataclasses.replace(
            study,
            points=study.increments if args.points is None else study.points,
            df=DRIVEN_DF if args.df is None else study.df,
            eps_list_df=DRIVEN_DF if args.eps_list_df is None else study.eps_list_df,
        )
    return study


def read_json(path, option: str) -> dict:
    """A result file named by ``option``: a ValueError naming the option and the file when it is
    missing or not JSON (never a traceback)."""
    try:
        return json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise ValueError(f"{option}: no such file {path}") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{option}: {path} is not a readable JSON result ({exc})") from None


def fe2_count(args) -> int:
    """``--fe2-count``: the unstable-beyond-noise count along stored FE2 paths."""
    from worker.stability import fe2_unstable_count

    if not args.noise_from:
        raise ValueError("--fe2-count: needs --noise-from RESULT (a study with 2 or more seeds)")
    noise = read_json(args.noise_from, "--noise-from")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = {}
    for f in args.fe2_count:
        r = fe2_unstable_count(read_json(f, "--fe2-count"), noise, n=args.noise_n)
        rows[f] = r
        print(
            json.dumps(
                {
                    "fe2": f,
                    **{
                        k: r[k]
                        for k in ("point_steps", "raw", "beyond_noise", "first_raw_load", "first_beyond_noise_load")
                    },
                }
            )
        )
    doc = {"kind": "fe2_count", "noise_from": args.noise_from, "noise_n": args.noise_n, "counts": rows}
    (out / "fe2_count.json").write_text(json.dumps(doc, indent=1))
    return 0


def merge(args) -> int:
    """``--merge``: one study from parts run separately."""
    from worker.stability import merge_results

    res = merge_results([read_json(f, "--merge") for f in args.merge])
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "result.json").write_text(json.dumps(res, indent=1))
    plot_all(res, out)
    rows = [{k: r[k] for k in ("n", "seeds", "unstable_beyond_noise")} for r in res["summary"]["by_size_seeds"]]
    print(json.dumps({"out": str(out), "by_size_seeds": rows, "fit": res["fit"]}))
    return 0


def run(args) -> int:
    from worker import rve
    from worker.io import cached_prepare
    from worker.stability import estimate_wall_time, run_study, summarise

    t0 = time.perf_counter()
    if args.replot:
        path = Path(args.replot)
        res = read_json(path, "--replot")
        res["params"]["study"].setdefault("collapse_p", args.collapse_p)
        summarise(res)
        path.write_text(json.dumps(res, indent=1))
        plot_all(res, path.parent)
        print(json.dumps({"out": str(path.parent), "summary": res["summary"]}))
        return 0
    if args.fe2_count:
        return fe2_count(args)
    if args.merge:
        return merge(args)
    params = params_from_args(args)  # n and seed are set per case
    study = study_from_args(args)
    if args.estimate_from:
        prev = read_json(args.estimate_from, "--estimate-from")
        est = estimate_wall_time(prev, study)
        print(json.dumps({"estimate": est}))
        return 0
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    def get_sample(p):
        if args.sample_cache:
            return cached_prepare(p, args.sample_cache)
        return rve.prepare(p)

    bar = None
    progress = None
    if not args.no_progress:
        from tqdm import tqdm

        state = {"stage": None}

        def _progress(stage, i, total):
            nonlocal bar
            if state["stage"] != stage:
                if bar:
                    bar.close()
                bar = tqdm(total=total, desc=stage, unit="run")
                state["stage"] = stage
            bar.n = i
            bar.refresh()

        progress = _progress

    cache_dir = None if args.no_part_cache else Path(args.part_cache or (out / "parts"))
    result = run_study(
        study, params, get_sample=get_sample, progress=progress, cache_dir=cache_dir, reverse_points=args.reverse_points
    )
    if bar:
        bar.close()
    result["wall_time_s"] = time.perf_counter() - t0
    (out / "result.json").write_text(json.dumps(result, indent=1))
    plot_all(result, out)
    print(
        json.dumps(
            {
                "out": str(out),
                "unstable": result["summary"]["unstable_per_setting"],
                "unstable_rigid": result["summary"]["unstable_rigid_per_setting"],
                "collapsed": result["summary"]["collapsed_per_case"],
                "dem_steps": result["dem_steps"],
                "wall_time_s": result["wall_time_s"],
            }
        )
    )
    return 0


# --------------------------------------------------------------------------- plots
def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _axis(result):
    shear = result["test"] == "shear"

    def strain(E):
        E = np.asarray(E)
        return E[..., 0, 1] if shear else -E[..., 1, 1]

    def stress(S, p):
        S = np.asarray(S)
        return -S[..., 0, 1] if shear else -S[..., 1, 1]

    xl = "shear strain E_xy [-]" if shear else "axial strain -E_yy [-]"
    yl = "-sigma_xy [N/m]" if shear else "-sigma_yy [N/m] (compression positive)"
    return strain, stress, xl, yl


def _default_label(result):
    from worker.stability import setting_label

    st = result["params"]["study"]
    return setting_label(st["df"], st["eps"])


def plot_stress_strain(result, path):
    """Paper fig. 5: stress-strain curves per size, unstable points (det Q <= noise) marked."""
    plt = _plt()
    strain, stress, xl, yl = _axis(result)
    lab = _default_label(result)
    seed0 = result["params"]["study"]["seeds"][0]
    cases = [c for c in result["cases"] if c["seed"] == seed0 and c["n"] in result["params"]["study"]["sizes"]]
    fig, axes = plt.subplots(1, len(cases), figsize=(4.2 * len(cases), 3.8), squeeze=False)
    for ax, c in zip(axes[0], cases):
        E = np.array([x["E"] for x in c["curves"]])
        S = np.array([x["sigma"] for x in c["curves"]])
        ax.plot(strain(E), stress(S, None), "-", color="0.4", lw=1)
        pts = c["points"]
        xs = np.array([strain(pt["strain"]) for pt in pts])
        ys = np.array([stress(pt["stress"], None) for pt in pts])
        un = np.array([pt["settings"][lab]["detq"]["unstable_rigid"] for pt in pts], dtype=bool)
        col = np.array([pt["base"]["collapsed"] for pt in pts], dtype=bool)
        ok = ~un & ~col
        ax.plot(xs[ok], ys[ok], "o", mfc="none", color="C0", ms=4, label="stable")
        ax.plot(xs[un], ys[un], "k*", ms=9, label="det Q <= noise")
        if col.any():
            ax.plot(xs[col], ys[col], "x", color="C3", ms=7, label="base state collapsed (p ~ 0)")
        ax.set_title(f"N = {c['n']}: {int(un.sum())} / {len(pts)} unstable, {int(col.sum())} collapsed", fontsize=9)
        ax.set_xlabel(xl)
        ax.set_ylabel(yl)
        ax.legend(fontsize=7)
    fig.suptitle(f"{result['test']}: {lab} (paper fig. 5); tension positive", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def plot_size(result, path):
    """Paper fig. 6: number of unstable points against 1/sqrt(N)."""
    plt = _plt()
    rows = result["summary"]["by_size"]
    M = result["summary"]["points"]
    fig, ax = plt.subplots(figsize=(5, 4))
    x = np.array([r["inv_sqrt_n"] for r in rows])
    y = np.array([r["unstable_rigid"] for r in rows])
    ya = np.array([r["unstable"] for r in rows])
    ax.plot(x, ya, "x", color="C3", label="det Q <= noise, all (incl. collapsed)")
    ax.plot(x, y, "o", label="det Q <= noise, rigid base states")
    xs = sorted(set(x.tolist()))
    ax.plot(xs, [y[x == v].mean() for v in xs], "k-", label="mean over seeds (rigid)")
    for r in rows:
        ax.annotate(
            str(r["n"]), (r["inv_sqrt_n"], r["unstable"]), fontsize=7, xytext=(3, 3), textcoords="offset points"
        )
    ax.set_xlabel("1 / sqrt(N)")
    ax.set_ylabel(f"unstable points (of M = {M})")
    ax.set_ylim(bottom=-0.5)
    ax.set_title(f"{result['test']}, {_default_label(result)} (paper fig. 6)", fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _sweep_plot(result, path, key, rows_key, title):
    from worker.stability import setting_label

    plt = _plt()
    strain, stress, xl, yl = _axis(result)
    rows = result["summary"][rows_key]
    if not rows:  # study run without the sweeps
        return
    if "eps_rel" in rows[0]:  # the driven eps sweep: eps / (df max|dF|)
        key, title = "eps_rel", title.replace("perturbation eps", "perturbation eps / (df max|dF|)")
    ref = result["reference_case"]
    case = next(c for c in result["cases"] if c["n"] == ref["n"] and c["seed"] == ref["seed"])
    M = result["summary"]["points"]
    fig, ax = plt.subplots(1, 2, figsize=(10, 4))
    ax[0].semilogx([r[key] for r in rows], [r["unstable"] for r in rows], "x--", color="C3", label="all")
    ax[0].semilogx([r[key] for r in rows], [r["unstable_rigid"] for r in rows], "o-", label="rigid base states")
    ax[0].legend(fontsize=7)
    ax[0].set_xlabel(key)
    ax[0].set_ylabel(f"unstable points (of M = {M})")
    ax[0].set_ylim(bottom=-0.5)
    for r in rows:
        lab = r.get("label") or setting_label(r["df"], r["eps"])
        xs = [strain(pt["strain"]) for pt in case["points"]]
        ys = [pt["settings"][lab]["detq"]["relative"] for pt in case["points"]]
        ax[1].plot(xs, ys, "o-", ms=3, label=f"{key} = {r[key]:g}")
    if "condensed" in case["points"][0]:
        ys = [pt["condensed"]["detq"]["relative"] for pt in case["points"]]
        ax[1].plot([strain(pt["strain"]) for pt in case["points"]], ys, "k--", label="condensed")
    ax[1].axhline(0.0, color="r", lw=0.8)
    ax[1].set_xlabel(xl)
    ax[1].set_ylabel("min det Q / common reference (first point)")
    ax[1].set_yscale("symlog", linthresh=1e-2)
    ax[1].legend(fontsize=7)
    fig.suptitle(f"{result['test']}, N = {ref['n']}: {title}", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def plot_detq(result, path):
    """Normalised min det Q along the path for every case (default setting) and the condensed tangent."""
    plt = _plt()
    strain, _, xl, _ = _axis(result)
    lab = _default_label(result)
    fig, ax = plt.subplots(figsize=(6, 4))
    for i, c in enumerate(result["cases"]):
        xs = [strain(pt["strain"]) for pt in c["points"]]
        ax.plot(
            xs,
            [pt["settings"][lab]["detq"]["relative"] for pt in c["points"]],
            "o-",
            ms=3,
            color=f"C{i}",
            label=f"N={c['n']} seed={c['seed']}",
        )
        if "condensed" in c["points"][0]:
            ax.plot(xs, [pt["condensed"]["detq"]["relative"] for pt in c["points"]], "--", color=f"C{i}", lw=0.8)
    ax.axhline(0.0, color="r", lw=0.8)
    ax.set_yscale("symlog", linthresh=1e-2)
    ax.set_xlabel(xl)
    ax.set_ylabel("min det Q / condensed min det Q at the first point")
    ax.set_title(f"{result['test']}, {lab}; dashed: condensed (elastic) tangent", fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


_COMPONENTS = (
    ("xx", "xx", (0, 0, 0, 0)),
    ("yy", "yy", (1, 1, 1, 1)),
    ("xy", "xy", (0, 1, 0, 1)),
    ("xx", "yy", (0, 0, 1, 1)),
)


def plot_stress_test(result, path):
    """Scatter of D components and min det Q with eps, inertial number, tolerance and seed."""
    plt = _plt()
    strain = _axis(result)[0]
    ref = result["reference_case"]
    case = next(c for c in result["cases"] if c["n"] == ref["n"] and c["seed"] == ref["seed"])
    stt = case.get("stress_test")
    if not stt:
        return
    lab = _default_label(result)
    st = result["params"]["study"]
    default = {
        "eps": st["eps"],
        "eps_rel": st.get("eps_relative"),
        "inertial_tangent": st["inertial_tangent"],
        "tol": result["params"]["tol_used"],
    }
    # the driven protocol varies eps / (df max|dF|) and has no tolerance (its runs do not relax)
    driven = any(v["knob"] == "eps_rel" for vs in stt.values() for v in vs)
    knobs = ("eps_rel", "inertial_tangent", "seed") if driven else ("eps", "inertial_tangent", "tol", "seed")
    fig, axes = plt.subplots(len(stt), len(knobs), figsize=(4 * len(knobs), 3.4 * len(stt)), squeeze=False)
    for row, (k, variants) in enumerate(stt.items()):
        pt = next(p for p in case["points"] if p["k"] == int(k))
        D0 = np.array(pt["settings"][lab]["D"])
        q0 = pt["settings"][lab]["detq"]["min"]
        for col, knob in enumerate(knobs):
            ax = axes[row, col]
            if knob == "seed":
                vs = [(c["seed"], c) for c in result["cases"] if c["n"] == ref["n"]]
                xs, Ds, qs = [], [], []
                for sd, c in vs:
                    p2 = next((p for p in c["points"] if p["k"] == int(k)), None)
                    if p2 is None:
                        continue
                    xs.append(sd)
                    Ds.append(np.array(p2["settings"][lab]["D"]))
                    qs.append(p2["settings"][lab]["detq"]["min"])
                ax.set_xlabel("seed")
            else:
                vv = [v for v in variants if v["knob"] == knob]
                xs = [v["value"] for v in vv]
                Ds = [np.array(v["D"]) for v in vv]
                qs = [v["detq"]["min"] for v in vv]
                ax.set_xscale("log")
                ax.axvline(default[knob], color="0.7", lw=0.8)
                ax.set_xlabel(knob)
            for name_a, name_b, idx in _COMPONENTS:
                ax.plot(xs, [D[idx] / D0[idx] for D in Ds], "o-", ms=3, label=f"D_{name_a}{name_b}")
            ax.plot(xs, [q / q0 for q in qs], "ks--", ms=4, label="min det Q")
            ax.axhline(0.0, color="r", lw=0.6)
            ax.set_title(f"k = {k} (strain {abs(float(strain(pt['strain']))):.3g})", fontsize=8)
            if col == 0:
                ax.set_ylabel("value / default setting's")
            ax.legend(fontsize=6)
    fig.suptitle(f"stress test of the tangent, N = {ref['n']} ({lab} as reference)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def plot_all(result, out) -> None:
    out = Path(out)
    plot_stress_strain(result, out / "stress_strain.png")
    plot_size(result, out / "size.png")
    _sweep_plot(
        result,
        out / "df.png",
        "df",
        "by_df",
        f"variation step df at eps = {result['params']['study']['df_list_eps']:g} (paper fig. 7)",
    )
    _sweep_plot(
        result,
        out / "eps.png",
        "eps",
        "by_eps",
        f"perturbation eps at df = {result['params']['study']['eps_list_df']:g} (paper fig. 8)",
    )
    plot_detq(result, out / "detq.png")
    plot_stress_test(result, out / "stress_test.png")
