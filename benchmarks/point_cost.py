#!/usr/bin/env python3
"""What one Gauss-point evaluation costs, serially: DEM steps and wall time of its base run and
tangent runs, at a scene's Gauss-point options (default: the paper-size smooth biaxial's).

    NUMBA_CACHE_DIR=.numba_cache python3 benchmarks/point_cost.py [--scene scenes/biaxial-smooth.toml]
        [--steps 4] [--repeats 3] [--set tangent.relax_tangent_runs=true]

One 400-disc cell of the scene's sample, in this process: ``--steps`` compression steps of 0.1 %
along F = diag(1 + 0.4 e, 1 - e), each evaluated twice (the predictor's trial and a correction
2e-5 off it, both from the committed state, as the solver does), each evaluation
``worker.gauss.evaluate_point`` with the tangent. Prints per evaluation the DEM steps of the base
run (drive + relaxation) and of the five tangent runs, and the wall time; at the end the median
wall time per evaluation over ``--repeats`` repeats of the whole sequence (the DEM steps are the
same in every repeat).

    ... point_cost.py --from-run RUN_ID --store DIR [--slot S] [--steps 4]

starts instead from a stored run's last checkpoint: the committed state of slot S (point g, cell
c at g cells + c) and its committed F, at the run's own Gauss-point options, and goes on along
the run's last increment (F_c + k (F_c - F_prev), k = 1..steps), each step evaluated twice as
above. Past the peak this gives what an evaluation costs where the run spends its time.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import sys
import time
import tomllib
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.paper_figures import set_option  # noqa: E402
from macro.spec import parse_scene  # noqa: E402
from services.fe2 import dem_params, gauss_options  # noqa: E402
from worker import gauss, rve  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scene", default=str(ROOT / "scenes" / "biaxial-smooth.toml"))
    ap.add_argument("--steps", type=int, default=4)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="a scene key, TOML value")
    ap.add_argument("--from-run", metavar="RUN_ID", help="start from this stored run's last checkpoint")
    ap.add_argument("--store", help="the run store of --from-run")
    ap.add_argument("--slot", type=int, default=0, help="with --from-run: the slot (point g, cell c: g cells + c)")
    args = ap.parse_args(argv)
    if args.from_run:
        if not args.store:
            ap.error("--from-run needs --store")
        if args.set:
            ap.error("--from-run takes the run's own options: no --set")
        spec, S0, F0, dF = _from_run(args.store, args.from_run, args.slot)
    else:
        d = tomllib.loads(Path(args.scene).read_text())
        for kv in args.set:
            set_option(d, kv)
        spec = parse_scene(d, source=args.scene)
        S0, _ = rve.prepare(dem_params(spec))
        F0, dF = np.eye(2), np.diag([0.4e-3, -1e-3])
    opts = gauss_options(spec)
    walls, rows = [], []
    for rep in range(args.repeats):
        S, Fc = S0, F0
        for step in range(1, args.steps + 1):
            F1 = F0 + step * dF
            for k, F in enumerate((F1, F1 + np.diag([2e-5, 1e-5]))):
                t0 = time.perf_counter()
                g = gauss.evaluate_point("dem", S, Fc, F, opts)
                w = time.perf_counter() - t0
                walls.append(w)
                if rep == 0:
                    base, tang = g.runs[0], g.runs[1:]
                    rows.append(
                        {
                            "step": step,
                            "evaluation": k,
                            "base_steps": base.dem_steps,
                            "base_drive_steps": base.nsteps,
                            "tangent_steps": sum(r.dem_steps for r in tang),
                            "dem_steps": g.dem_steps,
                            "wall_s": round(w, 4),
                        }
                    )
                    print(json.dumps(rows[-1]), flush=True)
            S, Fc = g.state, F  # commit the correction
    out = {
        "scene": args.from_run or args.scene,
        "slot": args.slot if args.from_run else None,
        "set": args.set,
        "options": dataclasses.asdict(opts),
        "evaluations": len(rows),
        "dem_steps_per_evaluation": statistics.mean(r["dem_steps"] for r in rows),
        "wall_s_per_evaluation_median": statistics.median(walls),
        "wall_s_per_evaluation_min_max": [min(walls), max(walls)],
        "repeats": args.repeats,
    }
    print(json.dumps(out, indent=1))
    return 0


def _from_run(store_url: str, run_id: str, slot: int):
    """(spec, committed state of ``slot``, its committed F, the run's last increment of F)."""
    from services.store import RunStore
    from worker.state import RVEState

    store = RunStore(store_url)
    spec = parse_scene(store.spec(run_id), source=run_id)  # the stored run's meaning of absent keys
    got = store.read_checkpoint(run_id)
    if got is None:
        raise SystemExit(f"--from-run: {run_id} has no checkpoint in {store_url}")
    step, arrays, attrs = got
    keys = attrs["committed_keys"]
    if not 0 <= slot < len(keys):
        raise SystemExit(f"--slot: must be in [0, {len(keys) - 1}] for {run_id}, got {slot}")
    g = slot // spec.material.cells
    Fc, Fp = np.asarray(arrays["mat_F_committed"][g]), np.asarray(arrays["mat_F_prev"][g])
    print(json.dumps({"run": run_id, "checkpoint_record": step, "slot": slot, "F_committed": Fc.tolist()}))
    return spec, RVEState.from_dict(store.get_state(keys[slot])), Fc, Fc - Fp


if __name__ == "__main__":
    raise SystemExit(main())
