"""``rvefarm prepare``: an isotropic sample at sigma0, printed as one JSON object."""

from __future__ import annotations

import json

from ._dem_options import add_dem_options, params_from_args


def register(sub) -> None:
    p = sub.add_parser("prepare", help="prepare an isotropic RVE sample at sigma0")
    add_dem_options(p)
    p.add_argument("--out", default=None, help="write the prepared state here (.npz, no pickle)")
    p.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    p.set_defaults(func=run)


def progress_printer(sigma0: float, every_s: float = 2.0, stream=None):
    """``progress(stage, measures, steps)`` for :func:`worker.rve.prepare`: a line on stderr at
    most every ``every_s`` seconds (stage, DEM steps, p / sigma0, residual R)."""
    import sys
    import time

    stream = stream or sys.stderr
    t0 = time.perf_counter()
    last = [-every_s]

    def progress(stage, ms, steps):
        t = time.perf_counter() - t0
        if t - last[0] >= every_s:
            last[0] = t
            print(
                f"prepare: {stage:10s} {steps:>10d} DEM steps  p/sigma0 {ms.p / sigma0:8.4f}  "
                f"R {max(ms.residual_force, ms.residual_torque):.2e}  {t:6.1f} s",
                file=stream,
                flush=True,
            )

    return progress


def run(args) -> int:
    from worker import rve
    from worker.io import save_state

    params = params_from_args(args)
    state, info = rve.prepare(params, progress=None if args.quiet else progress_printer(params.sigma0))
    ms = rve.measure(state)
    if args.out:
        save_state(args.out, state)
    print(
        json.dumps(
            {
                "n": state.n,
                "phi": ms.phi,
                "z": ms.z,
                "z_nr": ms.z_nr,
                "rattlers": ms.rattlers,
                "p_over_sigma0": ms.p / params.sigma0,
                "sigma": ms.sigma.tolist(),
                "residual": info.residual,
                "servo_error": info.servo_error,
                "converged": info.converged,
                "dem_steps": info.dem_steps,
                "wall_time_s": info.wall_time_s,
            }
        )
    )
    return 0 if info.converged else 1
