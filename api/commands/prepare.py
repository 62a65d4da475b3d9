"""``rvefarm prepare``: an isotropic sample at sigma0, printed as one JSON object."""
from __future__ import annotations

import json

from ._dem_options import add_dem_options, params_from_args


def register(sub) -> None:
    p = sub.add_parser("prepare", help="prepare an isotropic RVE sample at sigma0")
    add_dem_options(p)
    p.add_argument("--out", default=None, help="write the prepared state here (.npz, no pickle)")
    p.set_defaults(func=run)


def run(args) -> int:
    from worker import rve
    from worker.io import save_state

    params = params_from_args(args)
    state, info = rve.prepare(params)
    ms = rve.measure(state)
    if args.out:
        save_state(args.out, state)
    print(json.dumps({
        "n": state.n, "phi": ms.phi, "z": ms.z, "z_nr": ms.z_nr, "rattlers": ms.rattlers,
        "p_over_sigma0": ms.p / params.sigma0, "sigma": ms.sigma.tolist(),
        "residual": info.residual, "servo_error": info.servo_error, "converged": info.converged,
        "dem_steps": info.dem_steps, "wall_time_s": info.wall_time_s,
    }))
    return 0 if info.converged else 1
