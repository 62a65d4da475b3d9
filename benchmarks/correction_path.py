#!/usr/bin/env python3
"""Where a Newton correction's base run should start: the committed state, or the previous
iterate's base state (a continuation)?

    NUMBA_CACHE_DIR=.numba_cache python3 benchmarks/correction_path.py [--at 0 0.01 0.03]
        [--out out/correction_path.json]

Today a Gauss point's base run always drives the committed state S_n to the trial F (design:
"a trial is always driven from the state it is handed, never from a previous trial"), so every
correction of a step re-drives the whole increment: 2 400-2 500 drive steps of a 400-disc cell at
the default inertial number for a 0.1 % step. A continuation would drive the previous iterate's
state B_1 (at F_1) on to F_2 = F_1 + delta: a drive of |delta| only. This probe measures both on
one 400-disc cell of the paper-size smooth biaxial (``scenes/biaxial-smooth.toml``: its sample,
its Gauss-point options), serially, one process:

- the cell is driven along F = diag(1 + 0.4 e, 1 - e) in 0.1 % steps at the default inertial
  number to each ``--at`` strain e (the committed state S);
- a predictor F_1 = F_S + diag(4e-4, -1e-3) and three corrections F_2 = F_1 + diag(d, d / 2),
  d = 2e-5 (on along the load), -2e-5 (a partial reversal of the lateral strain), 5e-5;
- A = P(F_2; S) (today), B = P(F_2; B_1) (continued), each at the default inertial number and
  at a third of it (the "fine" pair: the rate error beside the path error).

Printed per case: the DEM steps of A, B and of the predictor; |A - B|, |A - A_fine|,
|A_fine - B_fine| and |A - P_1| (the correction's own effect), all relative to max|A|.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from macro.spec import load_scene  # noqa: E402
from services.fe2 import dem_params, gauss_options  # noqa: E402
from worker import gauss, rve  # noqa: E402

CORRECTIONS = (2e-5, -2e-5, 5e-5)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--at", type=float, nargs="+", default=[0.0, 0.01, 0.03], help="strains e of the committed states")
    ap.add_argument("--scene", default=str(ROOT / "scenes" / "biaxial-smooth.toml"))
    ap.add_argument("--out", default="out/correction_path.json")
    args = ap.parse_args(argv)

    spec = load_scene(args.scene)
    opts = gauss_options(spec)
    t0 = time.perf_counter()
    S, info = rve.prepare(dem_params(spec))
    print(f"sample: {info.dem_steps} steps, {time.perf_counter() - t0:.1f} s", flush=True)

    def base(state, F, I):
        return gauss.base_step("dem", state, F, dataclasses.replace(opts, inertial_iter=I))

    I0 = opts.inertial_iter
    If = I0 / 3
    rows = []
    Fc, e = np.eye(2), 0.0
    for target in sorted(args.at):
        while e < target - 1e-12:
            e += 1e-3
            F = np.diag([1 + 0.4 * e, 1 - e])
            S, Fc = base(S, F, I0).state, F
        F1 = Fc + np.diag([4e-4, -1e-3])
        for d in CORRECTIONS:
            F2 = F1 + np.diag([d, 0.5 * d])
            row = {"e": e, "d": d}
            P = {}
            for tag, I in (("", I0), ("_fine", If)):
                r1 = base(S, F1, I)
                rA = base(S, F2, I)
                rB = base(r1.state, F2, I)
                P["1" + tag], P["A" + tag], P["B" + tag] = r1.P, rA.P, rB.P
                row["steps" + tag] = {"predictor": r1.dem_steps, "A": rA.dem_steps, "B": rB.dem_steps}
            sc = float(np.max(np.abs(P["A"])))

            def rel(x, y, P=P, sc=sc):
                return float(np.max(np.abs(P[x] - P[y]))) / sc

            row.update(
                A_minus_B=rel("A", "B"),
                A_minus_A_fine=rel("A", "A_fine"),
                A_fine_minus_B_fine=rel("A_fine", "B_fine"),
                A_minus_P1=rel("A", "1"),
                P={k: v.tolist() for k, v in P.items()},
            )
            rows.append(row)
            s = row["steps"]
            print(
                f"e {e:.3f} d {d:+.0e}: steps A {s['A']} B {s['B']} predictor {s['predictor']};"
                f" |A-B| {row['A_minus_B']:.2e} |A-A_fine| {row['A_minus_A_fine']:.2e}"
                f" |A_fine-B_fine| {row['A_fine_minus_B_fine']:.2e} |A-P1| {row['A_minus_P1']:.2e}",
                flush=True,
            )
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"command": " ".join(sys.argv), "options": dataclasses.asdict(opts), "rows": rows}))
    print(f"written {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
