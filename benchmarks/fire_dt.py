#!/usr/bin/env python3
"""FIRE 2.0's step cap: relaxation steps and end stress against the plain and damped dynamics.

    NUMBA_CACHE_DIR=.numba_cache python3 benchmarks/fire_dt.py [--n 400] [--caps 0.1 0.15 0.2 0.3 0.5]
        [--out docs/fire_dt.md]

A prepared sample (``worker.io.cached_prepare``, default parameters) and the same sample after
2 % of isochoric compression (plastic) are driven by a further 0.1 % axial compression at two
inertial numbers (1.5e-4, the scene default, and 1.5e-3, the paper's), with Gear and with Verlet;
each driven state is then relaxed to R < 1e-5 by the plain dynamics, by local damping 0.7 and by
FIRE 2.0 with each step cap ``fire_dt_max`` (units of sqrt(m_min/k_n)). Reported: relaxation
steps (deterministic; counted at the 100-step residual checks), the time step FIRE ended with,
and |P - P_plain| / max|P_plain| (friction makes the equilibrium path dependent: this is how far
the path moves it, not an error). Wall times are indicative only. Writes a markdown table.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main() -> None:
    from worker import rve
    from worker.io import cached_prepare
    from worker.params import DemParams

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=400)
    ap.add_argument("--caps", type=float, nargs="+", default=[0.1, 0.15, 0.2, 0.3, 0.5])
    ap.add_argument("--cache", default="/tmp/rvefarm_fire_dt_samples")
    ap.add_argument("--out", default=str(ROOT / "docs" / "fire_dt.md"))
    args = ap.parse_args()

    st0, _ = cached_prepare(DemParams(n=args.n, seed=1), args.cache)
    Fp = np.diag([1 / 0.98, 0.98])
    stp = rve.drive(st0, Fp, inertial_number=1e-3).state
    rows = []
    for label, st, F0 in (("start", st0, np.eye(2)), ("plastic (2 %)", stp, Fp)):
        F = F0.copy()
        F[1, 1] -= 1e-3
        ctrl = {"xx": F[0, 0], "xy": F[0, 1], "yx": F[1, 0], "yy": F[1, 1]}
        for integ in ("gear", "verlet"):
            s = st.copy()
            s.params = s.params.replace(integrator=integ)
            for I in (1.5e-4, 1.5e-3):
                n = rve.steps_for(s, F, I)
                d, _ = rve.advance(s, ctrl, n)
                variants = [("plain", {}, {}), ("damped 0.7", {"relax_damping": 0.7}, {})]
                variants += [(f"FIRE cap {c:g}", {"relax_fire": True}, {"fire_dt_max": c}) for c in args.caps]
                ref = None
                for name, kw, pp in variants:
                    dd = d.copy()
                    dd.params = dd.params.replace(**pp)
                    t0 = time.perf_counter()
                    r, info = rve.relax(dd, **kw)
                    wall = time.perf_counter() - t0
                    P = rve.measure(r).P
                    ref = P if ref is None else ref
                    rows.append(
                        (
                            label,
                            integ,
                            I,
                            n,
                            name,
                            info.steps,
                            info.status,
                            info.dt_last / d.dt,
                            float(np.max(np.abs(P - ref)) / np.max(np.abs(ref))),
                            wall,
                        )
                    )
                    print(rows[-1], flush=True)
    lines = [
        "| state | integrator | I | drive steps | relaxation | relaxation steps | converged | last dt / dt | "
        "dP / max|P| against plain | wall [s] |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for lab, integ, I, n, name, steps, status, dtr, dp, wall in rows:
        lines.append(
            f"| {lab} | {integ} | {I:g} | {n} | {name} | {steps} | {'yes' if status == 0 else 'no'} | "
            f"{dtr:.2f} | {dp:.1e} | {wall:.3f} |"
        )
    text = "\n".join(lines) + "\n"
    Path(args.out).write_text(
        f"# FIRE 2.0 step cap\n\nCommand: `python3 benchmarks/fire_dt.py --n {args.n}`"
        f" (docstring of the script for the setup).\n\n{text}"
    )
    print(text)


if __name__ == "__main__":
    main()
