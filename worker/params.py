"""DEM parameters: one frozen, validated dataclass (SI units, 2D: forces per unit thickness).

Option names follow docs/design.md section 5 (``--n``, ``--seed``, ``--mu``, ``--mu-prep``,
``--kappa``, ``--kt-ratio``, ``--damping``, ``--rho``, ``--inertial-number``, ``--tol``,
``--integrator``, ``--dt-factor``); the dataclass fields are the same names with underscores.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass

import numpy as np

INTEGRATORS = ("gear", "verlet")

# Stable time-step fractions of t_c = sqrt(m_min / k_n) with near-critical normal damping
# (zeta = 0.98), measured with ``benchmarks/dt_stability.py`` on a patch of the smallest discs
# (largest stable / smallest unstable: gear 0.064 / 0.066, verlet 0.217 / 0.218; docs/benchmarks.md;
# docs/design.md section 6 quoted 0.065 and 0.22): Gear's
# predictor-corrector evaluates the dashpot at predicted velocities and is stable only far
# below velocity Verlet. Defaults sit below the limits with a margin.
DT_DEFAULT = {"gear": 0.05, "verlet": 0.15}
DT_LIMIT = {"gear": 0.064, "verlet": 0.215}
# FIRE's adaptive step is capped by fire_dt_max; past this bound even an undamped linear chain is
# unstable under the semi-implicit Euler step (2 / omega_max = 1 sqrt(m/k_n))
FIRE_DT_MAX_LIMIT = 1.0


def _check_type(name: str, annotation: str, val) -> None:
    """Strict types: an integer field takes an integer (not a bool, a float or a string), a float
    field an integer or a float (not a bool or a string), a bool field a bool, a string field a
    string; ``float | None`` also None."""
    ann = str(annotation)
    if val is None and "None" in ann:
        return
    if ann.startswith("int"):
        ok = isinstance(val, (int, np.integer)) and not isinstance(val, (bool, np.bool_))
        want = "an integer"
    elif ann.startswith("float"):
        ok = isinstance(val, (int, float, np.integer, np.floating)) and not isinstance(val, (bool, np.bool_))
        want = "a number"
    elif ann.startswith("bool"):
        ok = isinstance(val, (bool, np.bool_))
        want = "true or false"
    elif ann.startswith("str"):
        ok = isinstance(val, str)
        want = "a string"
    else:  # pragma: no cover - every field is one of the above
        return
    if not ok:
        raise ValueError(f"DEM parameter {name} must be {want}, got {val!r} ({type(val).__name__})")


@dataclass(frozen=True)
class DemParams:
    """Parameters of one periodic DEM cell.

    Attributes (units)
    ------------------
    n : number of discs (>= 2).
    seed : random seed of the sample (radii and initial gas).
    r_min, r_max : disc radii range [m], radii uniform in [r_min, r_max].
    rho : grain density [kg/m^3]; mass per unit thickness m = rho pi r^2 [kg/m].
    sigma0 : confining stress [N/m]; also the stress scale of servo errors and of k_n.
    kappa : stiffness number k_n / sigma0 (dimensionless); k_n [N/m^2 per m thickness].
    kt_ratio : k_t / k_n.
    mu : contact friction coefficient during tests.
    mu_prep : friction coefficient during compaction (0 gives dense samples).
    damping : zeta, normal viscous damping as a fraction of critical per pair.
    attractive : allow the total normal force to turn attractive (LAMMPS default, True) or
        clip it at 0 (False).
    integrator : "verlet" (velocity Verlet, default: its stable step is three times Gear's, so it
        costs a third per unit strain, with the same physics on the LAMMPS checks) or "gear"
        (the paper's third-order predictor-corrector).
    dt_factor : time step as a fraction of sqrt(m_min / k_n); None takes the integrator default.
    skin : Verlet-list skin [m].
    inertial_number : I = strain_rate sqrt(<m> / sigma0) of drives (iterations).
    prep_inertial_number : I of the kinematic compaction stage of the preparation.
    tol : equilibrium residual tolerance R (force and torque).
    servo_tol : tolerated relative servo error |sigma - target| / sigma0.
    servo_gain : dimensionless servo gain g at kappa <= 1000: dF/dt = g (target - sigma) / (sigma0 t_I);
        stiffer contacts use g 1000 / kappa (:attr:`servo_gain_eff`), so the servo's time constant
        t_I / (g kappa) stays above the time a stress takes to cross the cell.
    servo_ti : integral time of the PI servo, in units of t_I.
    servo_max_i : cap of servo strain rates, as an inertial number.
    max_relax_steps : step cap of one relaxation.
    max_prep_steps : step cap of the whole preparation.
    check_every : steps between residual checks during a relaxation.
    flip_tilt : tilt |a1.a2|/|a|^2 beyond which the cell is reduced (Lees-Edwards flip), > 0.5.
    relax_damping : Cundall's local non-viscous damping alpha in [0, 1) during relaxations only
        (0: none; drives are never damped). Absent from ``to_json`` when 0, so states and keys
        made before it existed keep their hashes.
    fire_dt_max : cap of FIRE's adaptive time step in relaxations, in units of
        sqrt(m_min / k_n); the step starts from the integrator's dt and returns to it after the
        relaxation. Absent from ``to_json`` at its default.
    """

    n: int = 400
    seed: int = 1
    r_min: float = 2.0e-3
    r_max: float = 5.0e-3
    rho: float = 2600.0
    sigma0: float = 1.0e5
    kappa: float = 1000.0
    kt_ratio: float = 1.0
    mu: float = 0.5
    mu_prep: float = 0.0
    damping: float = 0.98
    attractive: bool = True
    integrator: str = "verlet"
    dt_factor: float | None = None
    skin: float = 5.0e-4
    inertial_number: float = 1.0e-3
    prep_inertial_number: float = 1.0e-2
    tol: float = 1.0e-5
    servo_tol: float = 1.0e-3
    servo_gain: float = 1.0e-2
    servo_ti: float = 0.3
    servo_max_i: float = 1.0e-2
    max_relax_steps: int = 2_000_000
    max_prep_steps: int = 20_000_000
    check_every: int = 100
    flip_tilt: float = 0.6
    relax_damping: float = 0.0
    fire_dt_max: float = 0.2

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            val = getattr(self, f.name)
            _check_type(f.name, f.type, val)
            if isinstance(val, float) and not math.isfinite(val):
                raise ValueError(f"DEM parameter {f.name} must be finite, got {val}")
        if not isinstance(self.n, int) or self.n < 2:
            raise ValueError(f"DEM parameter n must be an integer >= 2, got {self.n!r}")
        if self.seed < 0:  # its type is checked above
            raise ValueError(f"DEM parameter seed must be an integer >= 0, got {self.seed!r}")
        if self.r_min <= 0.0:
            raise ValueError(f"DEM parameter r_min must be > 0, got {self.r_min}")
        if self.r_max < self.r_min:
            raise ValueError(f"DEM parameter r_max must be >= r_min = {self.r_min}, got {self.r_max}")
        _positive(
            self,
            "rho",
            "sigma0",
            "kappa",
            "kt_ratio",
            "inertial_number",
            "prep_inertial_number",
            "tol",
            "servo_tol",
            "servo_gain",
            "servo_ti",
            "servo_max_i",
            "skin",
        )
        if not (math.isfinite(self.kn) and math.isfinite(self.kt)):
            raise ValueError(
                f"DEM parameters kappa = {self.kappa} and sigma0 = {self.sigma0} give a contact stiffness "
                f"k_n = kappa sigma0 = {self.kn} that is not finite"
            )
        if self.mu < 0.0:
            raise ValueError(f"DEM parameter mu must be >= 0, got {self.mu}")
        if self.mu_prep < 0.0:
            raise ValueError(f"DEM parameter mu_prep must be >= 0, got {self.mu_prep}")
        if not 0.0 <= self.damping < 1.0:
            raise ValueError(f"DEM parameter damping (zeta) must be in [0, 1), got {self.damping}")
        if self.integrator not in INTEGRATORS:
            raise ValueError(f"DEM parameter integrator must be one of {INTEGRATORS}, got {self.integrator!r}")
        if self.dt_factor is not None:
            lim = DT_LIMIT[self.integrator]
            if not 0.0 < self.dt_factor <= lim:
                raise ValueError(
                    f"DEM parameter dt_factor must be in (0, {lim}] for integrator {self.integrator} "
                    f"(measured stability limit with near-critical damping), got {self.dt_factor}"
                )
        if self.inertial_number > 0.5:
            raise ValueError(f"DEM parameter inertial_number must be <= 0.5 (quasi-static), got {self.inertial_number}")
        check_relax_damping(self.relax_damping, "DEM parameter relax_damping")
        if not 0.0 < self.fire_dt_max <= FIRE_DT_MAX_LIMIT:
            raise ValueError(
                f"DEM parameter fire_dt_max must be in (0, {FIRE_DT_MAX_LIMIT}] (units of "
                f"sqrt(m/k_n)), got {self.fire_dt_max}"
            )
        if not self.flip_tilt > 0.5:
            raise ValueError(f"DEM parameter flip_tilt must be > 0.5, got {self.flip_tilt}")
        for name in ("max_relax_steps", "max_prep_steps", "check_every"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"DEM parameter {name} must be >= 1, got {getattr(self, name)}")

    # ---- derived quantities
    @property
    def dt_frac(self) -> float:
        return DT_DEFAULT[self.integrator] if self.dt_factor is None else self.dt_factor

    @property
    def kn(self) -> float:
        """Normal contact stiffness k_n = kappa sigma0 [N/m per unit thickness]."""
        return self.kappa * self.sigma0

    @property
    def servo_gain_eff(self) -> float:
        """The servo gain in use: ``servo_gain`` scaled by min(1, 1000 / kappa). The stress answers
        a strain with the contact stiffness kappa sigma0, so at a fixed gain the servo's time
        constant t_I / (g kappa) shrinks as 1/kappa while the time for a stress to cross the cell
        shrinks only as 1/sqrt(kappa): at kappa = 1e4 a 1000-disc frictionless preparation's
        servo oscillated (pressure between -0.3 and 2.5 sigma0 for 9e5 steps) and never converged."""
        return self.servo_gain * min(1.0, 1000.0 / self.kappa)

    @property
    def kt(self) -> float:
        return self.kt_ratio * self.kn

    def replace(self, **changes) -> "DemParams":
        return dataclasses.replace(self, **changes)

    def to_json(self) -> str:
        return json.dumps(omit_absent(dataclasses.asdict(self)), sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> "DemParams":
        d = json.loads(text)
        for k, absent in _ABSENT_AS.items():
            d.setdefault(k, absent)
        return cls(**d)

    @classmethod
    def from_options(cls, options: dict) -> "DemParams":
        """Build from a dict keyed by option names (dashes or underscores); unknown keys refused."""
        names = {f.name for f in dataclasses.fields(cls)}
        kw = {}
        for key, val in options.items():
            k = key.replace("-", "_")
            if k == "zeta":
                k = "damping"
            if k not in names:
                raise ValueError(f"unknown DEM parameter {key!r}; known: {sorted(names)}")
            kw[k] = val
        return cls(**kw)

    def describe(self) -> dict:
        """Every setting with its unit (for ``result.json`` ``params``)."""
        units = {
            "r_min": "m",
            "r_max": "m",
            "rho": "kg/m^3",
            "sigma0": "N/m",
            "skin": "m",
            "kappa": "1",
            "kt_ratio": "1",
            "mu": "1",
            "mu_prep": "1",
            "damping": "1 (zeta)",
            "dt_factor": "sqrt(m_min/k_n)",
            "inertial_number": "1",
            "prep_inertial_number": "1",
            "tol": "1",
            "servo_tol": "sigma0",
            "servo_gain": "1",
            "servo_ti": "t_I",
            "servo_max_i": "1",
            "fire_dt_max": "sqrt(m/k_n)",
        }
        out = {}
        for k, v in dataclasses.asdict(self).items():
            if k == "dt_factor":
                v = self.dt_frac
            out[k] = {"value": v, "unit": units[k]} if k in units else v
        return out


# fields added after states were first stored: the value an older JSON without them meant
_ABSENT_AS = {"relax_damping": 0.0, "fire_dt_max": 0.2}


def omit_absent(d: dict, absent: dict | None = None) -> dict:
    """``d`` (keyed by field name) without the fields added later that hold the value an older
    record without them meant: what names a stored state, a finished study piece or a task
    stays the same as before those fields existed. ``absent``: those fields and values (default:
    the DEM parameters'). Values may be plain or ``describe()``'s ``{"value": ...}``."""
    absent = _ABSENT_AS if absent is None else absent

    def plain(v):
        return v["value"] if isinstance(v, dict) and "value" in v else v

    return {k: v for k, v in d.items() if not (k in absent and plain(v) == absent[k])}


def check_relax_damping(value, name: str = "relax_damping") -> float:
    """The local damping alpha as a float in [0, 1); a ValueError naming ``name`` otherwise."""
    if isinstance(value, bool):
        raise ValueError(f"{name}: must be a number in [0, 1), got {value!r}")
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: must be a number in [0, 1), got {value!r}") from None
    if not 0.0 <= v < 1.0:
        raise ValueError(f"{name}: must be in [0, 1), got {v}")
    return v


def check_relax_fire(value, name: str = "relax_fire") -> bool:
    """The FIRE switch as a bool; a ValueError naming ``name`` for anything but true or false."""
    if not isinstance(value, (bool, np.bool_)):
        raise ValueError(f"{name}: must be true or false, got {value!r}")
    return bool(value)


def _positive(p: DemParams, *names: str) -> None:
    for name in names:
        val = getattr(p, name)
        if not val > 0.0:
            raise ValueError(f"DEM parameter {name} must be > 0, got {val}")
