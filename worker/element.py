"""Direct DEM element tests of one periodic cell under mixed control (docs/design.md section 1).

Components not listed are prescribed as zero (no rotation):

| test      | control                                                                  |
| --------- | ------------------------------------------------------------------------ |
| oedometer | F_xx = 1, F_yy = 1 - e imposed                                            |
| biaxial   | sigma_xx = -sigma0 (servo), F_yy = 1 - e imposed                          |
| isochoric | F_xx F_yy = 1, F_yy = 1 - e imposed                                       |
| shear     | F_xy = gamma imposed, F_xx = 1, F_yx = 0, sigma_yy = -sigma0 (servo)      |

The test is a continuous quasi-static drive at the inertial number I (no relaxation between
output points); every output point records the full stress and the micro-structure.
"""

from __future__ import annotations

import math
import time

import numpy as np

from . import rve
from .catalog import TESTS  # noqa: E402,F401 - the element tests' one list (worker.catalog)
from .state import RVEState


def control_for(test: str, e: float, sigma0: float) -> dict:
    """Control dict of ``test`` at loading parameter ``e`` (axial strain or shear strain)."""
    if test == "oedometer":
        return {"xx": 1.0, "xy": 0.0, "yx": 0.0, "yy": 1.0 - e}
    if test == "biaxial":
        return {"xx": ("stress", -sigma0), "xy": 0.0, "yx": 0.0, "yy": 1.0 - e}
    if test == "isochoric":
        return {"xx": "isochoric", "xy": 0.0, "yx": 0.0, "yy": 1.0 - e}
    if test == "shear":
        return {"xx": 1.0, "xy": e, "yx": 0.0, "yy": ("stress", -sigma0)}
    raise ValueError(f"test must be one of {TESTS}, got {test!r}")


def curve_point(state: RVEState, info: rve.AdvanceInfo | None = None) -> dict:
    ms = rve.measure(state)
    F = ms.F
    E = F - np.eye(2)
    return {
        "E": E.tolist(),
        "sigma": ms.sigma.tolist(),
        "p": ms.p,
        "q": ms.q,
        "q_over_p": ms.q / ms.p if ms.p > 0 else float("nan"),
        "E_v": float(np.linalg.det(F) - 1.0),
        "phi": ms.phi,
        "z": ms.z,
        "z_nr": ms.z_nr,
        "rattlers": ms.rattlers,
        "sliding_fraction": ms.sliding_fraction,
        "skew": ms.skew,
        "kinetic_energy": ms.kinetic_energy,
        "servo_error": None if info is None else info.servo_error,
    }


def columns(points: list[dict]) -> dict[str, list]:
    """Curves as docs/design.md section 5 has them: one list per quantity, one entry per output point."""
    return {k: [pt[k] for pt in points] for k in points[0]} if points else {}


def run_test(
    state: RVEState, test: str, strain: float, *, points: int = 50, inertial_number: float | None = None, progress=None
) -> dict:
    """Run a direct element test from a prepared state to ``strain``; returns curves and costs."""
    if test not in TESTS:
        raise ValueError(f"test must be one of {TESTS}, got {test!r}")
    if not 0.0 < strain < 0.9:
        raise ValueError(f"strain must be in (0, 0.9), got {strain}")
    if points < 1:
        raise ValueError(f"points must be >= 1, got {points}")
    t0 = time.perf_counter()
    p = state.params
    I = p.inertial_number if inertial_number is None else inertial_number
    if not I > 0.0:
        raise ValueError(f"inertial_number must be > 0, got {I}")
    de = strain / points
    n = max(1, int(math.ceil(de / rve.strain_per_step(state, I))))
    curves = [curve_point(state)]
    steps = 0
    st = state
    for k in range(1, points + 1):
        st, info = rve.advance(st, control_for(test, k * de, p.sigma0), n)
        steps += info.steps
        curves.append(curve_point(st, info))
        if progress:
            progress(k, points)
    return {
        "curves": curves,
        "dem_steps": steps,
        "wall_time_s": time.perf_counter() - t0,
        "steps_per_point": n,
        "state": st,
    }
