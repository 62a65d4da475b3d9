"""Gauss-point evaluation: stress and tangent of one RVE for a trial F (docs/design.md section 2).

Given the committed state S_n at F_n and a trial F_{n+1}:

1. base run: drive S_n to F_{n+1} at the iteration inertial number and relax; gives
   P(F_{n+1}; S_n) and the trial (base) state B.
2. rate tangent (paper eq. 2.12-2.13, ``method = "rate"``): five runs from B, independent of
   each other,

       F_V = F_{n+1} + df (F_{n+1} - F_n)                                  (variation)
       F_V + eps Delta^kL,   kL in (xx, xy, yx, yy)                       (perturbations)

   all at the tangent inertial number and over the same number of drive steps, and

       D_iJkL = (P_iJ(F_V + eps Delta^kL) - P_iJ(F_V)) / eps.

   (The paper's printed denominator "delta f eps Delta^kl" is garbled; this is its meaning.)
   The ratio ``eps_ratio = eps / |df (F_{n+1} - F_n)|`` (max-abs norm) says whether the
   perturbation dominates the variation step, in which case the loading direction is lost
   (paper figs. 7-8). When ``|F_{n+1} - F_n| < fallback_floor`` (first step, zero increment)
   the variation uses ``F_{n+1} - F_n := fallback_floor * fallback_direction`` instead and
   ``eps_ratio`` is None.
3. ``method = "algorithmic"``: four runs from S_n to F_{n+1} + eps Delta^kL (same step count
   as the base run) and D = (P(F_{n+1} + eps Delta^kL; S_n) - P(F_{n+1}; S_n)) / eps, the
   Jacobian of the macro residual.
   ``method = "condensed"``: no extra runs; the model module's ``condensed_tangent(B)``.

One recipe. :func:`plan` says which runs a method needs (:class:`RunSpec`: its label, whether it
starts from S_n or from B, its target F, its inertial number and the F that sets its step
count), :func:`run` executes one of them, and :func:`combine` makes P, D and the diagnostics
from their results. :func:`evaluate_point` (serial), the stability study and the farm
(``services.material``) all use these three, so a method is defined in one place.

Perturbation size. ``eps`` is absolute (the paper's 2e-5), or, with ``eps_relative = r``,
eps = r df max|F_{n+1} - F_n| clipped to [eps_floor, eps_cap]: a cut-back that shrinks the
increment shrinks the perturbation with it, so eps / |df (F_{n+1} - F_n)| stays r.

Every function is pure in (model name, states, F's, options): a trial is always driven from
the state it is handed, never from a previous trial, and variation and perturbation states are
thrown away. Each run is a separate task on a farm.

Step counts of the tangent runs: the model module exposes ``steps_for(state, F_target,
inertial_number) -> int``, a pure function giving the drive steps ``drive`` would take. The
count of the variation run, :func:`tangent_nsteps`, is therefore known before any tangent run
starts, and the variation and the four perturbation runs are all driven with that same
``nsteps`` (so they can run in parallel). A model without ``steps_for`` still works in
:func:`evaluate_point`: the perturbations then reuse ``extra["nsteps"]`` of the variation run.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass

import numpy as np

from worker import models
from worker.params import check_relax_damping, check_relax_fire
from worker.types import DriveResult

__all__ = [
    "KL_ORDER",
    "METHODS",
    "GaussOptions",
    "GaussResult",
    "RunDiagnostics",
    "RunSpec",
    "Plan",
    "plan",
    "run",
    "run_nsteps",
    "summary",
    "combine",
    "increment",
    "perturbation_size",
    "base_step",
    "variation_target",
    "eps_ratio",
    "tangent_nsteps",
    "variation_run",
    "perturbation_target",
    "perturbation_run",
    "assemble_rate_tangent",
    "algorithmic_runs",
    "assemble_algorithmic_tangent",
    "condensed_tangent",
    "evaluate_point",
]

log = logging.getLogger(__name__)

KL_ORDER = ("xx", "xy", "yx", "yy")
"""Order of the perturbation directions Delta^kL; index = 2 k + L."""
METHODS = ("rate", "algorithmic", "condensed")


# --------------------------------------------------------------------------- options


def _positive(name: str, value) -> float:
    if isinstance(value, bool):
        raise ValueError(f"{name}: must be a finite number > 0, got {value!r}")
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: must be a finite number > 0, got {value!r}") from None
    if not (math.isfinite(v) and v > 0.0):
        raise ValueError(f"{name}: must be a finite number > 0, got {value!r}")
    return v


# The paper's Gauss-point settings: GaussOptions' own defaults (the API, the stability study).
# The FE2 scenes' defaults differ where the time / error front moved them (macro.spec.TangentSpec:
# inertial numbers 1.5e-4 / 1.5e-5, FIRE 2.0 relaxations, tangent runs unrelaxed).
PAPER_SETTINGS = {
    "method": "rate",
    "df": 0.01,
    "eps": 2.0e-5,
    "inertial_iter": 1.5e-3,
    "inertial_tangent": 1.5e-4,
    "tol": 1.0e-5,
    "relax_damping": 0.0,
    "relax_fire": False,
}

# options added after runs were first stored, at the value that older runs meant
ABSENT_AS = {
    "relax_fire": False,
    "eps_relative": None,
    "eps_floor": 2.0e-7,
    "eps_cap": 2.0e-5,
    "relax_tangent_runs": True,
}


@dataclass(frozen=True)
class GaussOptions:
    """Options of the Gauss-point evaluation (frozen, hashable; validated on construction).

    Attributes
    ----------
    method : {"rate", "algorithmic", "condensed"}
        Tangent recipe (module docstring).
    df : float
        Variation factor [-], > 0: F_V = F_{n+1} + df (F_{n+1} - F_n).
    eps : float
        Absolute perturbation of one component of F [-], > 0.
    inertial_iter : float
        Inertial number of the base (and algorithmic) runs [-], > 0.
    inertial_tangent : float
        Inertial number of the variation and perturbation runs [-], > 0.
    tol : float
        Equilibrium residual tolerance passed to every drive [-], > 0.
    max_relax_steps : int or None
        Relaxation step cap passed to every drive (>= 0); None: the model's default.
    relax_damping : float
        Local (Cundall) damping alpha in [0, 1) of the relaxation that ends every run (base and
        tangent runs alike; drives are never damped); 0: none.
    relax_fire : bool
        FIRE 2.0 in the same relaxations (Guenole et al. 2020: velocity mixing with an adaptive
        time step up to dt_max, back to the drive's step after it; worker.kernels.fire_relax);
        False: none.
    fallback_direction : (2, 2) tuple of floats
        Loading direction used when the increment is about zero: the scene's loading direction,
        provided by the caller. Default: compression along yy, ((0, 0), (0, -1)). Stored
        normalised to max-abs norm 1; any (2, 2) array_like is accepted.
    fallback_floor : float
        Increment floor [-], > 0 (max-abs norm): when |F_{n+1} - F_n| < fallback_floor the
        increment is replaced by fallback_floor * fallback_direction.
    eps_relative : float or None
        When set (> 0): eps = eps_relative df max|F_{n+1} - F_n| (the fallback increment on a
        zero increment), clipped to [eps_floor, eps_cap], instead of the absolute ``eps``.
    eps_floor, eps_cap : float
        Bounds of the relative eps [-], 0 < eps_floor <= eps_cap.
    relax_tangent_runs : bool
        False: the runs from the base state (variation and perturbations) end with their drive,
        unrelaxed, and D compares their P there; the base (and algorithmic) runs still relax.
    """

    method: str = "rate"
    df: float = 0.01
    eps: float = 2.0e-5
    inertial_iter: float = 1.5e-3
    inertial_tangent: float = 1.5e-4
    tol: float = 1.0e-5
    max_relax_steps: int | None = None
    relax_damping: float = 0.0
    relax_fire: bool = False
    fallback_direction: tuple = ((0.0, 0.0), (0.0, -1.0))
    fallback_floor: float = 1.0e-4
    eps_relative: float | None = None
    eps_floor: float = 2.0e-7
    eps_cap: float = 2.0e-5
    relax_tangent_runs: bool = True

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"method: must be one of {METHODS}, got {self.method!r}")
        for name in ("df", "eps", "inertial_iter", "inertial_tangent", "tol", "fallback_floor", "eps_floor", "eps_cap"):
            object.__setattr__(self, name, _positive(name, getattr(self, name)))
        if self.eps_relative is not None:
            object.__setattr__(self, "eps_relative", _positive("eps_relative", self.eps_relative))
        if self.eps_floor > self.eps_cap:
            raise ValueError(f"eps_floor: must be <= eps_cap ({self.eps_cap}), got {self.eps_floor}")
        object.__setattr__(self, "relax_damping", check_relax_damping(self.relax_damping))
        object.__setattr__(self, "relax_fire", check_relax_fire(self.relax_fire))
        object.__setattr__(self, "relax_tangent_runs", check_relax_fire(self.relax_tangent_runs, "relax_tangent_runs"))
        m = self.max_relax_steps
        if m is not None:
            if isinstance(m, bool) or not isinstance(m, (int, np.integer)) or m < 0:
                raise ValueError(f"max_relax_steps: must be None or an integer >= 0, got {m!r}")
            object.__setattr__(self, "max_relax_steps", int(m))
        try:
            d = np.asarray(self.fallback_direction, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError("fallback_direction: must be a (2, 2) array of numbers") from None
        if d.shape != (2, 2):
            raise ValueError(f"fallback_direction: expected shape (2, 2), got {d.shape}")
        if not np.all(np.isfinite(d)):
            raise ValueError("fallback_direction: all entries must be finite")
        norm = float(np.max(np.abs(d)))
        if norm == 0.0:
            raise ValueError("fallback_direction: must be non-zero (max-abs norm > 0)")
        d = d / norm
        object.__setattr__(self, "fallback_direction", tuple(tuple(float(x) for x in row) for row in d))

    @property
    def fallback_increment(self) -> np.ndarray:
        """(2, 2) increment fallback_floor * fallback_direction used for a zero increment."""
        return self.fallback_floor * np.array(self.fallback_direction)


# --------------------------------------------------------------------------- results


@dataclass(frozen=True)
class RunDiagnostics:
    """Diagnostics of one drive (label: base, variation, perturbation:kl, algorithmic:kl)."""

    label: str
    dem_steps: int
    residual: float
    converged: bool
    contacts_gained: int
    contacts_lost: int
    sliding_fraction: float
    wall_time_s: float
    nsteps: int | None = None

    @classmethod
    def from_summary(cls, label: str, d: dict) -> "RunDiagnostics":
        """From a run's :func:`summary` (or a farm task's result, the same keys)."""
        n = d.get("nsteps")
        return cls(
            label=label,
            dem_steps=int(d.get("dem_steps", 0)),
            residual=float(d.get("residual", 0.0)),
            converged=bool(d.get("converged", True)),
            contacts_gained=int(d.get("contacts_gained", 0)),
            contacts_lost=int(d.get("contacts_lost", 0)),
            sliding_fraction=float(d.get("sliding_fraction", 0.0)),
            wall_time_s=float(d.get("wall_time_s", 0.0)),
            nsteps=None if n is None else int(n),
        )

    @classmethod
    def from_result(cls, label: str, r: DriveResult) -> "RunDiagnostics":
        n = r.extra.get("nsteps")
        return cls(
            label=label,
            dem_steps=int(r.dem_steps),
            residual=float(r.residual),
            converged=bool(r.converged),
            contacts_gained=int(r.contacts_gained),
            contacts_lost=int(r.contacts_lost),
            sliding_fraction=float(r.sliding_fraction),
            wall_time_s=float(r.wall_time_s),
            nsteps=None if n is None else int(n),
        )


@dataclass(frozen=True, eq=False)
class GaussResult:
    """Stress and tangent of one Gauss point for one trial F.

    Attributes
    ----------
    P : (2, 2) float64
        First Piola-Kirchhoff stress of the base run [N/m] (enters the macro residual).
    D : (2, 2, 2, 2) float64 or None
        Tangent D[i, J, k, L] = dP_iJ/dF_kL [N/m]; None when not requested.
    base : DriveResult or None
        Base run; ``base.state`` is the trial state to commit on convergence (None when
        combined from a farm's summaries).
    runs : tuple of RunDiagnostics
        Base first, then the tangent runs in order (variation, perturbation:xx..yy, or
        algorithmic:xx..yy).
    method : str or None
        Tangent method used (None without tangent).
    eps_ratio : float or None
        eps / (df max|F_{n+1} - F_n|) for the rate method; None when the fallback direction
        was used, for other methods, or without tangent.
    fallback_used : bool
        True when the variation used fallback_floor * fallback_direction.
    F_V : (2, 2) float64 or None
        Variation target (rate method).
    nsteps : int or None
        Drive steps of every variation / perturbation run (rate method), or of every
        algorithmic run.
    eps : float or None
        Perturbation used (rate and algorithmic methods).
    """

    P: np.ndarray
    D: np.ndarray | None
    base: DriveResult | None
    runs: tuple
    method: str | None
    eps_ratio: float | None
    fallback_used: bool
    F_V: np.ndarray | None = None
    nsteps: int | None = None
    eps: float | None = None

    @property
    def state(self):
        """Trial (base) state B at F_{n+1} (None on the farm, where B stays on a worker)."""
        return None if self.base is None else self.base.state

    @property
    def converged(self) -> bool:
        """True when every run reached its equilibrium tolerance."""
        return all(r.converged for r in self.runs)

    @property
    def dem_steps(self) -> int:
        """DEM steps of all runs together."""
        return sum(r.dem_steps for r in self.runs)

    @property
    def wall_time_s(self) -> float:
        """Wall time of all runs together [s]."""
        return sum(r.wall_time_s for r in self.runs)


# --------------------------------------------------------------------------- helpers


def _check_F(name: str, F, positive_det: bool = True) -> np.ndarray:
    F = np.asarray(F, dtype=np.float64)
    if F.shape != (2, 2):
        raise ValueError(f"{name}: expected shape (2, 2), got {F.shape}")
    if not np.all(np.isfinite(F)):
        raise ValueError(f"{name}: all entries must be finite (found NaN or inf)")
    if positive_det and not np.linalg.det(F) > 0.0:
        raise ValueError(f"{name}: det must be > 0, got {np.linalg.det(F):.6g}")
    return F


def _check_opts(opts) -> GaussOptions:
    if not isinstance(opts, GaussOptions):
        raise ValueError(f"opts: must be a GaussOptions, got {type(opts).__name__}")
    return opts


def _kl_index(kl) -> int:
    if isinstance(kl, str) and kl in KL_ORDER:
        return KL_ORDER.index(kl)
    if not isinstance(kl, bool) and isinstance(kl, (int, np.integer)) and 0 <= kl < 4:
        return int(kl)
    raise ValueError(f"kl: must be one of {KL_ORDER} or an index 0..3, got {kl!r}")


def _delta(kl) -> np.ndarray:
    d = np.zeros((2, 2))
    i = _kl_index(kl)
    d[i // 2, i % 2] = 1.0
    return d


def _check_nsteps(nsteps) -> int | None:
    if nsteps is None:
        return None
    if isinstance(nsteps, bool) or not isinstance(nsteps, (int, np.integer)) or nsteps < 1:
        raise ValueError(f"nsteps: must be None or an integer >= 1, got {nsteps!r}")
    return int(nsteps)


def _tup(F) -> tuple:
    return tuple(tuple(float(x) for x in row) for row in np.asarray(F, dtype=np.float64))


def _steps_for(model: str, state, F_target, inertial_number) -> int | None:
    fn = models.get_attr(model, "steps_for")
    return None if fn is None else int(fn(state, F_target, inertial_number))


def _with_nsteps(r: DriveResult, nsteps: int | None) -> DriveResult:
    if "nsteps" in r.extra or nsteps is None:
        return r
    return dataclasses.replace(r, extra={**r.extra, "nsteps": int(nsteps)})


def _fd_tangent(P_ref, P_perturbed, eps) -> np.ndarray:
    P_ref = np.asarray(P_ref, dtype=np.float64)
    P_perturbed = np.asarray(P_perturbed, dtype=np.float64)
    if P_ref.shape != (2, 2):
        raise ValueError(f"P_ref: expected shape (2, 2), got {P_ref.shape}")
    if P_perturbed.shape != (4, 2, 2):
        raise ValueError(f"P_perturbed: expected shape (4, 2, 2) in order {KL_ORDER}, got {P_perturbed.shape}")
    eps = _positive("eps", eps)
    D = np.empty((2, 2, 2, 2))
    for idx in range(4):
        D[:, :, idx // 2, idx % 2] = (P_perturbed[idx] - P_ref) / eps
    return D


# --------------------------------------------------------------------------- the recipe


@dataclass(frozen=True)
class RunSpec:
    """One run of a Gauss-point evaluation, as :func:`plan` lays it out.

    Attributes
    ----------
    label : str
        "base", "variation", "perturbation:kl", "algorithmic:kl" or "condensed".
    start : {"committed", "base"}
        The state it starts from: S_n, or the base run's state B.
    target : (2, 2) tuple or None
        The F it drives to; None for "condensed" (a linearisation of B, no run).
    inertial : float or None
        Inertial number of its drive.
    steps_to : (2, 2) tuple or None
        Its drive step count is the model's ``steps_for(start, steps_to, inertial)``: the
        variation's target for all five rate runs (one count, so they run in parallel), F_{n+1}
        for the base and algorithmic runs.
    """

    label: str
    start: str
    target: tuple | None
    inertial: float | None = None
    steps_to: tuple | None = None

    @property
    def drives(self) -> bool:
        return self.target is not None


@dataclass(frozen=True)
class Plan:
    """The runs of one Gauss-point evaluation and what :func:`combine` needs to use them.

    ``runs`` start with the base run; ``eps`` is the perturbation used (absolute, or relative to
    the increment: :class:`GaussOptions`); ``eps_ratio`` = eps / (df max|F_{n+1} - F_n|), None
    when the fallback direction replaced a zero increment or without a rate tangent.
    """

    method: str | None
    F_prev: tuple
    F_trial: tuple
    runs: tuple
    eps: float | None = None
    eps_ratio: float | None = None
    fallback_used: bool = False
    F_V: tuple | None = None

    def run_spec(self, label: str) -> RunSpec:
        for r in self.runs:
            if r.label == label:
                return r
        raise ValueError(f"label: no run {label!r} in this plan (runs: {[r.label for r in self.runs]})")

    @property
    def tangent_runs(self) -> tuple:
        return self.runs[1:]


def increment(F_prev, F_trial, opts: GaussOptions) -> tuple[np.ndarray, bool]:
    """The increment the tangent follows: F_{n+1} - F_n, or fallback_floor * fallback_direction
    when max|F_{n+1} - F_n| < fallback_floor (returned flag True)."""
    inc = np.asarray(F_trial, dtype=np.float64) - np.asarray(F_prev, dtype=np.float64)
    if np.max(np.abs(inc)) < opts.fallback_floor:
        return opts.fallback_increment, True
    return inc, False


def perturbation_size(F_prev, F_trial, opts: GaussOptions) -> float:
    """eps of the rate and algorithmic tangents: ``opts.eps``, or with ``eps_relative`` = r,
    r df max|increment| clipped to [eps_floor, eps_cap]."""
    if opts.eps_relative is None:
        return opts.eps
    inc, _ = increment(F_prev, F_trial, opts)
    e = opts.eps_relative * opts.df * float(np.max(np.abs(inc)))
    return float(min(max(e, opts.eps_floor), opts.eps_cap))


def plan(F_prev, F_trial, opts: GaussOptions, need_tangent: bool = True, method: str | None = None) -> Plan:
    """The runs of one evaluation (module docstring), in order, base first.

    Parameters
    ----------
    F_prev, F_trial : (2, 2) array_like
        F_n (committed) and F_{n+1} (trial) [-].
    opts : GaussOptions
    need_tangent : bool
        False: the base run only.
    method : str, optional
        Tangent method; default ``opts.method``.
    """
    opts = _check_opts(opts)
    Fp = _check_F("F_prev", F_prev)
    Ft = _check_F("F_trial", F_trial)
    method = opts.method if method is None else method
    if method not in METHODS:
        raise ValueError(f"method: must be one of {METHODS}, got {method!r}")
    base = RunSpec("base", "committed", _tup(Ft), opts.inertial_iter, _tup(Ft))
    if not need_tangent:
        return Plan(None, _tup(Fp), _tup(Ft), (base,))
    if method == "condensed":
        return Plan(method, _tup(Fp), _tup(Ft), (base, RunSpec("condensed", "base", None)))
    eps = perturbation_size(Fp, Ft, opts)
    if method == "algorithmic":
        runs = [base] + [
            RunSpec(f"algorithmic:{kl}", "committed", _tup(Ft + eps * _delta(kl)), opts.inertial_iter, _tup(Ft))
            for kl in KL_ORDER
        ]
        return Plan(method, _tup(Fp), _tup(Ft), tuple(runs), eps=eps)
    inc, fallback = increment(Fp, Ft, opts)
    F_V = Ft + opts.df * inc
    ratio = None if fallback else eps / (opts.df * float(np.max(np.abs(inc))))
    runs = [base, RunSpec("variation", "base", _tup(F_V), opts.inertial_tangent, _tup(F_V))]
    runs += [
        RunSpec(f"perturbation:{kl}", "base", _tup(F_V + eps * _delta(kl)), opts.inertial_tangent, _tup(F_V))
        for kl in KL_ORDER
    ]
    return Plan(
        method, _tup(Fp), _tup(Ft), tuple(runs), eps=eps, eps_ratio=ratio, fallback_used=fallback, F_V=_tup(F_V)
    )


def run_nsteps(model: str, spec: RunSpec, start_state) -> int | None:
    """Drive steps of ``spec`` from ``start_state``: the model's ``steps_for(start, steps_to,
    inertial)``; None when the model has none (its drive then chooses)."""
    return _steps_for(model, start_state, np.array(spec.steps_to), spec.inertial)


def run(model: str, spec: RunSpec, start_state, opts: GaussOptions, nsteps: int | None = None):
    """Execute one run of a plan from its start state (S_n or B): a DriveResult (``extra
    ["nsteps"]``: its drive steps), or for "condensed" the tangent (2, 2, 2, 2) of the state.

    ``nsteps`` overrides :func:`run_nsteps` (a model without ``steps_for``: the perturbations take
    the variation's reported count)."""
    opts = _check_opts(opts)
    if not spec.drives:
        return condensed_tangent(model, start_state)
    nsteps = _check_nsteps(nsteps)
    if nsteps is None:
        nsteps = run_nsteps(model, spec, start_state)
    drive = models.get_drive(model)
    # the runs from the base state end unrelaxed when relax_tangent_runs is off
    relax_cap = 0 if (spec.start == "base" and not opts.relax_tangent_runs) else opts.max_relax_steps
    r = drive(
        start_state,
        np.array(spec.target),
        nsteps=nsteps,
        inertial_number=spec.inertial,
        tol=opts.tol,
        max_relax_steps=relax_cap,
        relax_damping=opts.relax_damping,
        relax_fire=opts.relax_fire,
    )
    return _with_nsteps(r, nsteps)


def summary(result) -> dict:
    """The small part of a run's result that :func:`combine` needs (and a farm task returns):
    ``P`` (or ``D`` for a condensed tangent) and the run's diagnostics, plain values."""
    if not isinstance(result, DriveResult):
        return {
            "D": np.asarray(result, dtype=np.float64),
            "dem_steps": 0,
            "residual": 0.0,
            "converged": True,
            "wall_time_s": 0.0,
            "contacts_gained": 0,
            "contacts_lost": 0,
            "sliding_fraction": 0.0,
        }
    n = result.extra.get("nsteps")
    return {
        "P": np.asarray(result.P, dtype=np.float64),
        "dem_steps": int(result.dem_steps),
        "residual": float(result.residual),
        "converged": bool(result.converged),
        "wall_time_s": float(result.wall_time_s),
        "contacts_gained": int(result.contacts_gained),
        "contacts_lost": int(result.contacts_lost),
        "sliding_fraction": float(result.sliding_fraction),
        "nsteps": None if n is None else int(n),
    }


def combine(p: Plan, results: dict, base: DriveResult | None = None) -> "GaussResult":
    """P, D and the diagnostics of a planned evaluation from its runs' results.

    Parameters
    ----------
    p : Plan
    results : dict
        label -> :func:`summary` of the run (or the DriveResult / tangent itself).
    base : DriveResult, optional
        The base run itself, kept in the result (its state B); the farm passes None.
    """
    res = {k: (v if isinstance(v, dict) else summary(v)) for k, v in results.items()}
    missing = [r.label for r in p.runs if r.label not in res]
    if missing:
        raise ValueError(f"results: missing runs {missing}")
    P = np.asarray(res["base"]["P"], dtype=np.float64)
    D = None
    if p.method == "rate":
        D = _fd_tangent(res["variation"]["P"], [res[f"perturbation:{kl}"]["P"] for kl in KL_ORDER], p.eps)
    elif p.method == "algorithmic":
        D = _fd_tangent(P, [res[f"algorithmic:{kl}"]["P"] for kl in KL_ORDER], p.eps)
    elif p.method == "condensed":
        D = np.asarray(res["condensed"]["D"], dtype=np.float64)
        if D.shape != (2, 2, 2, 2):
            raise ValueError(f"condensed_tangent: returned shape {D.shape}, expected (2, 2, 2, 2)")
    runs = tuple(RunDiagnostics.from_summary(r.label, res[r.label]) for r in p.runs if r.drives)
    nsteps = None
    if p.method in ("rate", "algorithmic"):
        nsteps = res[p.tangent_runs[0].label].get("nsteps")
    return GaussResult(
        P=P,
        D=D,
        base=base,
        runs=runs,
        method=p.method,
        eps_ratio=p.eps_ratio,
        fallback_used=p.fallback_used,
        F_V=None if p.F_V is None else np.array(p.F_V),
        nsteps=None if nsteps is None else int(nsteps),
        eps=p.eps,
    )


# --------------------------------------------------------------------------- single runs


def base_step(model: str, committed_state, F_trial, opts: GaussOptions) -> DriveResult:
    """Base run: drive the committed state S_n to F_{n+1} at ``opts.inertial_iter``.

    Parameters
    ----------
    model : str
        Registered model name (``worker.models.MODELS``).
    committed_state : model state
        Committed state S_n (with ``.F`` = F_n); never modified.
    F_trial : (2, 2) array_like
        Trial deformation gradient F_{n+1} [-], det > 0.
    opts : GaussOptions

    Returns
    -------
    DriveResult
        P(F_{n+1}; S_n) and the trial state B.
    """
    opts = _check_opts(opts)
    F_trial = _check_F("F_trial", F_trial)
    spec = plan(F_trial, F_trial, opts, need_tangent=False).runs[0]
    drive = models.get_drive(model)
    return drive(
        committed_state,
        F_trial,
        nsteps=None,
        inertial_number=spec.inertial,
        tol=opts.tol,
        max_relax_steps=opts.max_relax_steps,
        relax_damping=opts.relax_damping,
        relax_fire=opts.relax_fire,
    )


def variation_target(F_prev, F_trial, opts: GaussOptions) -> tuple[np.ndarray, bool]:
    """Variation target F_V = F_{n+1} + df (F_{n+1} - F_n), with the zero-increment fallback.

    Returns
    -------
    F_V : (2, 2) float64
    fallback_used : bool
        True when max|F_{n+1} - F_n| < fallback_floor, in which case the increment is
        fallback_floor * fallback_direction.
    """
    p = plan(F_prev, F_trial, opts, method="rate")
    return np.array(p.F_V), p.fallback_used


def eps_ratio(F_prev, F_trial, opts: GaussOptions) -> float | None:
    """eps / (df max|F_{n+1} - F_n|); None when the fallback direction is used."""
    return plan(F_prev, F_trial, opts, method="rate").eps_ratio


def tangent_nsteps(model: str, base_state, F_prev, F_trial, opts: GaussOptions) -> int:
    """Drive steps of the variation run, known before it runs (shared by the perturbations).

    Raises
    ------
    NotImplementedError
        When the model module has no ``steps_for``.
    """
    n = run_nsteps(model, plan(F_prev, F_trial, opts, method="rate").run_spec("variation"), base_state)
    if n is None:
        raise NotImplementedError(
            f"model {model!r}: its module has no steps_for(state, F_target, inertial_number); "
            "run the variation first and use its extra['nsteps']"
        )
    return n


def variation_run(
    model: str, base_state, F_prev, F_trial, opts: GaussOptions, nsteps: int | None = None
) -> DriveResult:
    """Variation run of the plan: drive the base state B to F_V at ``opts.inertial_tangent``."""
    return run(model, plan(F_prev, F_trial, opts, method="rate").run_spec("variation"), base_state, opts, nsteps)


def perturbation_target(F_V, kl, opts: GaussOptions, eps: float | None = None) -> np.ndarray:
    """F_V + eps Delta^kL, (2, 2); kl in KL_ORDER or an index 0..3; ``eps`` default ``opts.eps``."""
    opts = _check_opts(opts)
    return _check_F("F_V", F_V) + (opts.eps if eps is None else eps) * _delta(kl)


def perturbation_run(
    model: str, base_state, F_prev, F_trial, kl, opts: GaussOptions, nsteps: int | None = None
) -> DriveResult:
    """Perturbation run kL of the plan: drive B to F_V + eps Delta^kL over the variation's steps."""
    label = f"perturbation:{KL_ORDER[_kl_index(kl)]}"
    return run(model, plan(F_prev, F_trial, opts, method="rate").run_spec(label), base_state, opts, nsteps)


def assemble_rate_tangent(P_V, P_perturbed, eps: float) -> np.ndarray:
    """D_iJkL = (P_iJ(F_V + eps Delta^kL) - P_iJ(F_V)) / eps (paper eq. 2.12-2.13), (2, 2, 2, 2)."""
    return _fd_tangent(P_V, P_perturbed, eps)


def algorithmic_runs(model: str, committed_state, F_trial, opts: GaussOptions, F_prev=None) -> list[DriveResult]:
    """The four algorithmic runs of the plan, in order xx, xy, yx, yy (S_n to F_{n+1} + eps Delta^kL
    over the base run's steps); ``F_prev`` sets a relative eps (default F_{n+1})."""
    p = plan(F_trial if F_prev is None else F_prev, F_trial, opts, method="algorithmic")
    return [run(model, r, committed_state, opts) for r in p.tangent_runs]


def assemble_algorithmic_tangent(P_base, P_perturbed, eps: float) -> np.ndarray:
    """D_iJkL = (P_iJ(F_{n+1} + eps Delta^kL; S_n) - P_iJ(F_{n+1}; S_n)) / eps, (2, 2, 2, 2)."""
    return _fd_tangent(P_base, P_perturbed, eps)


def condensed_tangent(model: str, state) -> np.ndarray:
    """The model module's ``condensed_tangent(state)``, (2, 2, 2, 2) [N/m].

    Raises
    ------
    NotImplementedError
        When the model module provides none.
    """
    fn = models.get_attr(model, "condensed_tangent")
    if fn is None:
        raise NotImplementedError(
            f"model {model!r}: its module has no condensed_tangent(state); use method 'rate' or 'algorithmic'"
        )
    D = np.asarray(fn(state), dtype=np.float64)
    if D.shape != (2, 2, 2, 2):
        raise ValueError(f"condensed_tangent: model {model!r} returned shape {D.shape}, expected (2, 2, 2, 2)")
    return D


def evaluate_point(
    model: str, committed_state, F_prev, F_trial, opts: GaussOptions, need_tangent: bool = True
) -> GaussResult:
    """Base run and, when asked, the tangent of one Gauss point, all in this process: the runs
    of :func:`plan`, executed by :func:`run` in order, then :func:`combine`.

    Parameters
    ----------
    model : str
        Registered model name.
    committed_state : model state
        Committed state S_n at F_n (``committed_state.F``).
    F_prev : (2, 2) array_like
        F_n, the committed deformation gradient (sets the loading direction) [-].
    F_trial : (2, 2) array_like
        Trial F_{n+1} [-], det > 0.
    opts : GaussOptions
    need_tangent : bool
        Compute D (by ``opts.method``).

    Returns
    -------
    GaussResult
    """
    opts = _check_opts(opts)
    models.get_module(model)  # an unknown model is named before any work
    p = plan(F_prev, F_trial, opts, need_tangent)
    if p.fallback_used:
        log.debug("zero increment: variation along fallback_floor * fallback_direction")
    results = {}
    base = run(model, p.runs[0], committed_state, opts)
    results["base"] = base
    shared = None  # a model without steps_for: the perturbations take the variation's count
    for r in p.tangent_runs:
        start = committed_state if r.start == "committed" else base.state
        n = shared if r.label.startswith("perturbation") else None
        out = run(model, r, start, opts, n)
        if r.label == "variation" and run_nsteps(model, r, start) is None:
            shared = out.extra.get("nsteps")
        results[r.label] = out
    return combine(p, results, base=base)
