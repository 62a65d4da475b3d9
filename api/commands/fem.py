"""``rvefarm fem SCENE.toml``: run a scene on the FEM alone, with the analytic material.

Writes ``OUT/result.json`` (docs/design.md section 5: ``kind = "fem"``, ``test``, ``params`` with
units, ``curves``, ``newton``, ``dem_steps = 0``, ``wall_time_s``, plus ``status``,
``step0_residual``, ``residuals`` and, unless ``--no-fields``, per-step Gauss-point F, P, D) and
``OUT/curves.png``, and prints a one-line JSON summary.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

MATERIALS = ("neo-hookean",)


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "fem",
        help="run a scene with the analytic material (FEM only, no DEM)",
        description="Run a macro element test (oedometer, biaxial, isochoric, shear) with the analytic "
        "neo-Hookean stand-in for the DEM; the scene's material kind is overridden.",
    )
    p.add_argument("scene", help="scene file (TOML, see scenes/)")
    p.add_argument(
        "--material",
        choices=MATERIALS,
        default="neo-hookean",
        help="analytic material replacing the scene's (default: neo-hookean)",
    )
    p.add_argument("--out", required=True, help="output directory (created)")
    p.add_argument("--strain", type=float, default=None, help="override loading.strain (magnitude)")
    p.add_argument("--steps", type=int, default=None, help="override loading.steps")
    p.add_argument("--no-fields", action="store_true", help="leave per-Gauss-point F, P, D out of result.json")
    p.set_defaults(func=run)


def _plot(result, scene: str, path: Path) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    c = result.curves()
    E = [e for e in c["E"]]
    sig = c["sigma"]
    if scene == "shear":
        x, xlabel = [e[0][1] for e in E], "E_xy = gamma (nominal shear strain)"
        y, ylabel = [s[0][1] for s in sig], "sigma_xy [N/m]"
    else:
        x, xlabel = [e[1][1] for e in E], "E_yy (nominal, tension +)"
        y, ylabel = [s[1][1] for s in sig], "sigma_yy [N/m] (tension +)"
    fig = Figure(figsize=(13, 4), layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.subplots(1, 3)
    ax[0].plot(x, y, ".-")
    ax[0].set(xlabel=xlabel, ylabel=ylabel, title="mean stress vs nominal strain")
    ax[1].plot(x, c["E_v"], ".-")
    ax[1].set(xlabel=xlabel, ylabel="E_v = det F - 1 (dilation +)", title="volumetric strain")
    ax[2].plot(c["p"], c["q"], ".-")
    ax[2].set(
        xlabel="p = -(s1 + s2)/2 [N/m] (compression +)",
        ylabel="q = (s1 - s2)/2 [N/m]",
        title="stress path (q is half the geotechnical q)",
    )
    for a in ax:
        a.grid(True, alpha=0.3)
    fig.suptitle(f"rvefarm fem: {scene} ({result.status}); continuum sign convention, tension positive")
    fig.savefig(path, dpi=110)


def run(args: argparse.Namespace) -> int:
    from macro.run import run_scene
    from macro.spec import load_scene, parse_scene, units

    spec = load_scene(args.scene)
    data = spec.model_dump(mode="json", by_alias=True)
    data["material"]["kind"] = args.material
    if args.strain is not None:
        data["loading"]["strain"] = args.strain
    if args.steps is not None:
        data["loading"]["steps"] = args.steps
    spec = parse_scene(data, source=f"{args.scene} (with command-line overrides)")

    t0 = time.perf_counter()
    result = run_scene(spec, store_fields=not args.no_fields)
    wall = time.perf_counter() - t0

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    params = spec.model_dump(mode="json", by_alias=True)
    params["platen"] = spec.platen_used
    params["units"] = units()
    doc = {
        "kind": "fem",
        "test": spec.scene,
        "name": spec.name,
        "params": params,
        "status": result.status,
        "message": result.message,
        "curves": result.curves(),
        "newton": result.newton(),
        "residuals": [[float(r) for r in s.residuals] for s in result.steps],
        "step0_residual": result.step0_residual,
        "dem_steps": 0,
        "wall_time_s": wall,
        "gauss_points": 4 * spec.mesh.nx * spec.mesh.ny,
    }
    if not args.no_fields:
        doc["fields"] = [
            {"F": s.F.tolist(), "P": s.P.tolist(), "D": None if s.D is None else s.D.tolist()} for s in result.steps
        ]
    (out / "result.json").write_text(json.dumps(doc, indent=1))
    _plot(result, spec.scene, out / "curves.png")
    final = result.final
    print(
        json.dumps(
            {
                "out": str(out),
                "test": spec.scene,
                "status": result.status,
                "steps": len(result.steps) - 1,
                "newton_total": int(sum(result.newton())),
                "sigma": final.sigma.tolist(),
                "E": final.E.tolist(),
                "wall_time_s": round(wall, 3),
            }
        )
    )
    return 0 if result.finished else 1
