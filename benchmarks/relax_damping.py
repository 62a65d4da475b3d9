"""Damped relaxation (Gauss-point option relax_damping): DEM steps saved against the change of P, D, det Q.

    NUMBA_CACHE_DIR=.numba_cache python3 benchmarks/relax_damping.py [--n 400 1024] [--alphas 0 0.3 0.5 0.7 0.8]

One Gauss-point evaluation (base run + the five rate-tangent runs, default GaussOptions) of a
0.1 % axial compression increment, from two states of a prepared sample: the start (isotropic,
sigma0) and after 2 % isochoric compression (plastic). For each damping alpha: DEM steps of the
base run and of the tangent runs (deterministic), wall time (indicative only: shared machine),
and the change against alpha = 0 of P, of D (max-abs, relative to max|D|) and of min det Q. For
scale, the same changes for eps 1e-5 instead of 2e-5 and for the inertial numbers x0.8. Every
row is also compared with a quasi-static reference: inertial numbers 30x below the paper's
(5e-5, 5e-6), damped 0.7 (at these numbers damping moves P by 3-6e-5). Rows at 1/3 and 1/10 of
the paper's inertial numbers show the front; the FIRE rows (``relax_fire``, alone and with
alpha 0.7; ``--no-fire`` leaves them out) are measured the same way. Writes docs/relax_damping.json and prints a
markdown table.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    from worker import acoustic, gauss, rve
    from worker.io import cached_prepare
    from worker.params import DemParams

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, nargs="+", default=[400, 1024])
    ap.add_argument("--alphas", type=float, nargs="+", default=[0.0, 0.3, 0.5, 0.7, 0.8])
    ap.add_argument("--cache", default="/tmp/rvefarm_relax_damping_samples")
    ap.add_argument("--json", default=str(ROOT / "docs" / "relax_damping.json"))
    ap.add_argument("--no-fire", action="store_true", help="leave out the FIRE rows (tangent.relax_fire)")
    args = ap.parse_args()

    rows = []
    for n in args.n:
        st0, _ = cached_prepare(DemParams(n=n, seed=1), args.cache)
        Fp = np.diag([1 / 0.98, 0.98])
        stp = rve.drive(st0, Fp, inertial_number=1e-3).state
        for name, st, F0 in (("start", st0, np.eye(2)), ("plastic (2 %)", stp, Fp)):
            F = F0.copy()
            F[1, 1] -= 1e-3
            variants = [(f"alpha {a:g}", gauss.GaussOptions(relax_damping=a)) for a in args.alphas]
            variants += [
                ("eps 1e-5 (alpha 0)", gauss.GaussOptions(eps=1e-5)),
                ("I x0.8 (alpha 0)", gauss.GaussOptions(inertial_iter=1.2e-3, inertial_tangent=1.2e-4)),
                ("I / 3, alpha 0", gauss.GaussOptions(inertial_iter=5e-4, inertial_tangent=5e-5)),
                ("I / 3, alpha 0.7", gauss.GaussOptions(inertial_iter=5e-4, inertial_tangent=5e-5, relax_damping=0.7)),
                ("I / 10, alpha 0", gauss.GaussOptions(inertial_iter=1.5e-4, inertial_tangent=1.5e-5)),
                (
                    "I / 10, alpha 0.7 (scene default)",
                    gauss.GaussOptions(inertial_iter=1.5e-4, inertial_tangent=1.5e-5, relax_damping=0.7),
                ),
                ("I / 30, alpha 0", gauss.GaussOptions(inertial_iter=5e-5, inertial_tangent=5e-6)),
            ]
            if not args.no_fire:  # FIRE velocity control (tangent.relax_fire), alone and with damping
                variants += [
                    ("I / 3, FIRE", gauss.GaussOptions(inertial_iter=5e-4, inertial_tangent=5e-5, relax_fire=True)),
                    (
                        "I / 10, FIRE",
                        gauss.GaussOptions(inertial_iter=1.5e-4, inertial_tangent=1.5e-5, relax_fire=True),
                    ),
                    (
                        "I / 10, FIRE + alpha 0.7",
                        gauss.GaussOptions(
                            inertial_iter=1.5e-4, inertial_tangent=1.5e-5, relax_damping=0.7, relax_fire=True
                        ),
                    ),
                    ("I / 30, FIRE", gauss.GaussOptions(inertial_iter=5e-5, inertial_tangent=5e-6, relax_fire=True)),
                ]
            qs = gauss.evaluate_point(
                "dem", st, F0, F, gauss.GaussOptions(inertial_iter=5e-5, inertial_tangent=5e-6, relax_damping=0.7)
            )
            dq_qs = acoustic.min_detq(qs.D, F, qs.base.sigma).min
            ref = None
            for label, opts in variants:
                t0 = time.perf_counter()
                r = gauss.evaluate_point("dem", st, F0, F, opts)
                wall = time.perf_counter() - t0
                dq = acoustic.min_detq(r.D, F, r.base.sigma).min
                if ref is None:
                    ref = (r, dq)
                r0, dq0 = ref
                row = {
                    "n": n,
                    "state": name,
                    "variant": label,
                    "base_steps": r.base.dem_steps,
                    "tangent_steps": sum(x.dem_steps for x in r.runs[1:]),
                    "wall_s": wall,
                    "dP": float(np.max(np.abs(r.P - r0.P)) / np.max(np.abs(r0.P))),
                    "dD": float(np.max(np.abs(r.D - r0.D)) / np.max(np.abs(r0.D))),
                    "detq_ratio": float(dq / dq0),
                    "converged": all(x.converged for x in r.runs),
                    "dP_qs": float(np.max(np.abs(r.P - qs.P)) / np.max(np.abs(qs.P))),
                    "dD_qs": float(np.max(np.abs(r.D - qs.D)) / np.max(np.abs(qs.D))),
                    "detq_ratio_qs": float(dq / dq_qs),
                }
                rows.append(row)
                print(json.dumps(row), flush=True)
    Path(args.json).write_text(json.dumps({"rows": rows}, indent=1))
    ref_steps = {}
    print(
        "\n| N | state | setting | base steps | tangent steps | x fewer steps | wall [s] | against alpha 0: dP "
        "| dD | det Q ratio | against quasi-static: dP | dD | det Q ratio |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        tot = r["base_steps"] + r["tangent_steps"]
        key = (r["n"], r["state"])
        ref_steps.setdefault(key, tot)
        print(
            f"| {r['n']} | {r['state']} | {r['variant']} | {r['base_steps']} | {r['tangent_steps']} "
            f"| {ref_steps[key] / tot:.2f} | {r['wall_s']:.2f} | {r['dP']:.1e} | {r['dD']:.3f} "
            f"| {r['detq_ratio']:.3f} | {r['dP_qs']:.1e} | {r['dD_qs']:.3f} | {r['detq_ratio_qs']:.3f} |"
        )


if __name__ == "__main__":
    main()
