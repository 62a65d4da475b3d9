"""``rvefarm dem TEST``: a direct DEM element test of one periodic cell (mixed control)."""

from __future__ import annotations

import json
import time
from pathlib import Path

from worker.catalog import TESTS  # noqa: E402 - the element tests' one list

from ._dem_options import add_dem_options, params_from_args


def register(sub) -> None:
    p = sub.add_parser("dem", help="direct DEM element test: oedometer | biaxial | isochoric | shear")
    p.add_argument("test", choices=TESTS)
    add_dem_options(p)
    p.add_argument(
        "--strain",
        type=float,
        default=0.1,
        help="final nominal axial strain (shear strain for shear), magnitude (default 0.1)",
    )
    p.add_argument("--points", type=int, default=50, help="output points along the path (default 50)")
    p.add_argument("--sample", default=None, help="start from this prepared state (.npz) instead of preparing")
    p.add_argument("--out", default="out/dem", help="output directory (result.json, curves.png)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args) -> int:
    from tqdm import tqdm

    from worker import element, rve
    from worker.io import load_state

    t0 = time.perf_counter()
    params = params_from_args(args)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.sample:
        state = load_state(args.sample)
        given = {k: v for k, v in vars(params).items() if getattr(args, k, None) is not None}
        state.params = state.params.replace(**given)
        prep_steps = 0
    else:
        state, info = rve.prepare(params)
        prep_steps = info.dem_steps
        if not info.converged:
            print(f"warning: preparation did not reach R < tol (R = {info.residual:.3g})")
    bar = None if args.no_progress else tqdm(total=args.points, desc=f"dem {args.test}", unit="pt")
    res = element.run_test(
        state, args.test, args.strain, points=args.points, progress=(lambda k, n: bar.update(1)) if bar else None
    )
    if bar:
        bar.close()
    p = state.params
    result = {
        "kind": "dem",
        "test": args.test,
        "params": {
            **p.describe(),
            "strain": args.strain,
            "points": args.points,
            "steps_per_point": res["steps_per_point"],
            "sample": args.sample,
        },
        "curves": element.columns(res["curves"]),
        "dem_steps": res["dem_steps"] + prep_steps,
        "wall_time_s": time.perf_counter() - t0,
    }
    (out / "result.json").write_text(json.dumps(result, indent=1))
    from api.plots import plot_element_curves

    plot_element_curves(result, out / "curves.png")
    last = res["curves"][-1]  # list of points
    print(
        json.dumps(
            {
                "out": str(out),
                "dem_steps": result["dem_steps"],
                "wall_time_s": result["wall_time_s"],
                "final": {"q_over_p": last["q_over_p"], "E_v": last["E_v"], "phi": last["phi"], "z_nr": last["z_nr"]},
            }
        )
    )
    return 0
