"""Small result types shared by the RVE models and the Gauss-point layer."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass(frozen=True)
class DriveResult:
    """Outcome of one drive of an RVE from its state to a target deformation gradient.

    Attributes
    ----------
    state : model state after the drive and relaxation (never the input object).
    F : (2, 2) float64, deformation gradient reached (relative to the reference cell).
    P : (2, 2) float64, first Piola-Kirchhoff stress [N/m], P = J sigma F^-T.
    sigma : (2, 2) float64, Cauchy stress [N/m], tension positive (full, possibly slightly skew).
    residual : equilibrium residual R reached (dimensionless, docs/design.md section 1).
    converged : True when residual < tol within the step cap.
    dem_steps : time steps integrated (drive plus relaxation); 0 for analytic models.
    wall_time_s : wall-clock time of the drive [s].
    contacts_gained, contacts_lost : contact-network changes between start and end.
    sliding_fraction : fraction of force-carrying contacts at the Coulomb limit at the end.
    extra : model-specific diagnostics (plain floats / ints only).
    """

    state: Any
    F: np.ndarray
    P: np.ndarray
    sigma: np.ndarray
    residual: float
    converged: bool
    dem_steps: int = 0
    wall_time_s: float = 0.0
    contacts_gained: int = 0
    contacts_lost: int = 0
    sliding_fraction: float = 0.0
    extra: dict = field(default_factory=dict)
