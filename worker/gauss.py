"""Gauss-point evaluation: stress and tangent of one RVE for a trial F (DESIGN.md section 2).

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

Every function is pure in (model name, states, F's, options): a trial is always driven from
the state it is handed, never from a previous trial, and variation and perturbation states are
thrown away. Each run is a separate function so that a task farm can submit them separately.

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
from worker.types import DriveResult
from worker.params import check_relax_damping, check_relax_fire

__all__ = [
    "KL_ORDER",
    "METHODS",
    "GaussOptions",
    "GaussResult",
    "RunDiagnostics",
    "base_step",
    "variation_target",
    "eps_ratio",
    "tangent_nsteps",
    "variation_run",
    "perturbation_target",
    "perturbation_run",
    "assemble_rate_tangent",
    "algorithmic_run",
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


# options added after runs were first stored, at the value that older runs meant
ABSENT_AS = {"relax_fire": False}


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
        FIRE velocity control (Bitzek et al. 2006, at the state's time step) in the same
        relaxations; False: none.
    fallback_direction : (2, 2) tuple of floats
        Loading direction used when the increment is about zero: the scene's loading direction,
        provided by the caller. Default: compression along yy, ((0, 0), (0, -1)). Stored
        normalised to max-abs norm 1; any (2, 2) array_like is accepted.
    fallback_floor : float
        Increment floor [-], > 0 (max-abs norm): when |F_{n+1} - F_n| < fallback_floor the
        increment is replaced by fallback_floor * fallback_direction.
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

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"method: must be one of {METHODS}, got {self.method!r}")
        for name in ("df", "eps", "inertial_iter", "inertial_tangent", "tol", "fallback_floor"):
            object.__setattr__(self, name, _positive(name, getattr(self, name)))
        object.__setattr__(self, "relax_damping", check_relax_damping(self.relax_damping))
        object.__setattr__(self, "relax_fire", check_relax_fire(self.relax_fire))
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
    base : DriveResult
        Base run; ``base.state`` is the trial state to commit on convergence.
    runs : tuple of RunDiagnostics
        Base first, then the tangent runs in order (variation, perturbation:xx..yy, or
        algorithmic:xx..yy).
    method : str
        Tangent method used.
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
    """

    P: np.ndarray
    D: np.ndarray | None
    base: DriveResult
    runs: tuple
    method: str
    eps_ratio: float | None
    fallback_used: bool
    F_V: np.ndarray | None = None
    nsteps: int | None = None

    @property
    def state(self):
        """Trial (base) state B at F_{n+1}."""
        return self.base.state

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


def _drive(model: str, state, F_target, nsteps, inertial_number, opts: GaussOptions) -> DriveResult:
    drive = models.get_drive(model)
    return drive(state, F_target, nsteps=nsteps, inertial_number=inertial_number, tol=opts.tol,
                 max_relax_steps=opts.max_relax_steps, relax_damping=opts.relax_damping,
                 relax_fire=opts.relax_fire)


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


# --------------------------------------------------------------------------- runs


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
    return _drive(model, committed_state, F_trial, None, opts.inertial_iter, opts)


def variation_target(F_prev, F_trial, opts: GaussOptions) -> tuple[np.ndarray, bool]:
    """Variation target F_V = F_{n+1} + df (F_{n+1} - F_n), with the zero-increment fallback.

    Returns
    -------
    F_V : (2, 2) float64
    fallback_used : bool
        True when max|F_{n+1} - F_n| < fallback_floor, in which case the increment is
        fallback_floor * fallback_direction.
    """
    opts = _check_opts(opts)
    F_prev = _check_F("F_prev", F_prev)
    F_trial = _check_F("F_trial", F_trial)
    inc = F_trial - F_prev
    fallback = bool(np.max(np.abs(inc)) < opts.fallback_floor)
    if fallback:
        inc = opts.fallback_increment
    return F_trial + opts.df * inc, fallback


def eps_ratio(F_prev, F_trial, opts: GaussOptions) -> float | None:
    """eps / (df max|F_{n+1} - F_n|); None when the fallback direction is used."""
    F_V, fallback = variation_target(F_prev, F_trial, opts)
    if fallback:
        return None
    inc = np.asarray(F_trial, dtype=np.float64) - np.asarray(F_prev, dtype=np.float64)
    return opts.eps / (opts.df * float(np.max(np.abs(inc))))


def tangent_nsteps(model: str, base_state, F_prev, F_trial, opts: GaussOptions) -> int:
    """Drive steps of the variation run, known before it runs (shared by the perturbations).

    ``steps_for(base_state, F_V, opts.inertial_tangent)`` of the model module.

    Raises
    ------
    NotImplementedError
        When the model module has no ``steps_for``.
    """
    F_V, _ = variation_target(F_prev, F_trial, opts)
    n = _steps_for(model, base_state, F_V, opts.inertial_tangent)
    if n is None:
        raise NotImplementedError(
            f"model {model!r}: its module has no steps_for(state, F_target, inertial_number); "
            "run the variation first and use its extra['nsteps']"
        )
    return n


def variation_run(model: str, base_state, F_prev, F_trial, opts: GaussOptions, nsteps: int | None = None) -> DriveResult:
    """Variation run: drive the base state B to F_V at ``opts.inertial_tangent``.

    Parameters
    ----------
    model : str
    base_state : model state
        Base state B at F_{n+1}.
    F_prev, F_trial : (2, 2) array_like
        F_n and F_{n+1} [-].
    opts : GaussOptions
    nsteps : int, optional
        Drive steps; default :func:`tangent_nsteps` when the model has ``steps_for``, else the
        model's own choice.

    Returns
    -------
    DriveResult
        ``extra["nsteps"]`` holds the steps used (the model's report, else ``nsteps``).
    """
    F_V, _ = variation_target(F_prev, F_trial, opts)
    nsteps = _check_nsteps(nsteps)
    if nsteps is None:
        nsteps = _steps_for(model, base_state, F_V, opts.inertial_tangent)
    return _with_nsteps(_drive(model, base_state, F_V, nsteps, opts.inertial_tangent, opts), nsteps)


def perturbation_target(F_V, kl, opts: GaussOptions) -> np.ndarray:
    """F_V + eps Delta^kL, (2, 2); kl in KL_ORDER or an index 0..3."""
    opts = _check_opts(opts)
    return _check_F("F_V", F_V) + opts.eps * _delta(kl)


def perturbation_run(model: str, base_state, F_V, kl, nsteps: int | None, opts: GaussOptions) -> DriveResult:
    """Perturbation run kL: drive the base state B to F_V + eps Delta^kL.

    Parameters
    ----------
    model : str
    base_state : model state
        Base state B (the same one the variation starts from).
    F_V : (2, 2) array_like
        Variation target (:func:`variation_target`).
    kl : str or int
        "xx", "xy", "yx", "yy" or 0..3.
    nsteps : int or None
        Drive steps: those of the variation run (:func:`tangent_nsteps`).
    opts : GaussOptions

    Returns
    -------
    DriveResult
    """
    target = perturbation_target(F_V, kl, opts)
    nsteps = _check_nsteps(nsteps)
    return _with_nsteps(_drive(model, base_state, target, nsteps, opts.inertial_tangent, opts), nsteps)


def assemble_rate_tangent(P_V, P_perturbed, eps: float) -> np.ndarray:
    """D_iJkL = (P_iJ(F_V + eps Delta^kL) - P_iJ(F_V)) / eps (paper eq. 2.12-2.13).

    Parameters
    ----------
    P_V : (2, 2) array_like
        Stress of the variation run [N/m].
    P_perturbed : (4, 2, 2) array_like
        Stresses of the perturbation runs in order xx, xy, yx, yy [N/m].
    eps : float
        Perturbation [-], > 0.

    Returns
    -------
    D : (2, 2, 2, 2) float64 [N/m]
    """
    return _fd_tangent(P_V, P_perturbed, eps)


def algorithmic_run(model: str, committed_state, F_trial, kl, opts: GaussOptions, nsteps: int | None = None) -> DriveResult:
    """One algorithmic run: drive S_n to F_{n+1} + eps Delta^kL at ``opts.inertial_iter``.

    ``nsteps`` defaults to the base run's count, ``steps_for(S_n, F_{n+1}, inertial_iter)``.
    """
    opts = _check_opts(opts)
    F_trial = _check_F("F_trial", F_trial)
    nsteps = _check_nsteps(nsteps)
    if nsteps is None:
        nsteps = _steps_for(model, committed_state, F_trial, opts.inertial_iter)
    target = F_trial + opts.eps * _delta(kl)
    return _with_nsteps(_drive(model, committed_state, target, nsteps, opts.inertial_iter, opts), nsteps)


def algorithmic_runs(model: str, committed_state, F_trial, opts: GaussOptions) -> list[DriveResult]:
    """The four algorithmic runs, in order xx, xy, yx, yy (see :func:`algorithmic_run`)."""
    opts = _check_opts(opts)
    F_trial = _check_F("F_trial", F_trial)
    nsteps = _steps_for(model, committed_state, F_trial, opts.inertial_iter)
    return [algorithmic_run(model, committed_state, F_trial, kl, opts, nsteps) for kl in KL_ORDER]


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


def evaluate_point(model: str, committed_state, F_prev, F_trial, opts: GaussOptions,
                   need_tangent: bool = True) -> GaussResult:
    """Base run and, when asked, the tangent of one Gauss point, all in this process.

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
    F_prev = _check_F("F_prev", F_prev)
    F_trial = _check_F("F_trial", F_trial)
    base = base_step(model, committed_state, F_trial, opts)
    runs = [RunDiagnostics.from_result("base", base)]
    D = F_V = ratio = nsteps = None
    fallback = False
    if need_tangent and opts.method == "rate":
        F_V, fallback = variation_target(F_prev, F_trial, opts)
        if fallback:
            log.debug("zero increment: variation along fallback_floor * fallback_direction")
        else:
            ratio = eps_ratio(F_prev, F_trial, opts)
        nsteps = _steps_for(model, base.state, F_V, opts.inertial_tangent)
        var = variation_run(model, base.state, F_prev, F_trial, opts, nsteps)
        nsteps = var.extra.get("nsteps", nsteps)
        perts = [perturbation_run(model, base.state, F_V, kl, nsteps, opts) for kl in KL_ORDER]
        D = assemble_rate_tangent(var.P, [r.P for r in perts], opts.eps)
        runs.append(RunDiagnostics.from_result("variation", var))
        runs += [RunDiagnostics.from_result(f"perturbation:{kl}", r) for kl, r in zip(KL_ORDER, perts)]
    elif need_tangent and opts.method == "algorithmic":
        alg = algorithmic_runs(model, committed_state, F_trial, opts)
        nsteps = alg[0].extra.get("nsteps")
        D = assemble_algorithmic_tangent(base.P, [r.P for r in alg], opts.eps)
        runs += [RunDiagnostics.from_result(f"algorithmic:{kl}", r) for kl, r in zip(KL_ORDER, alg)]
    elif need_tangent:
        D = condensed_tangent(model, base.state)
    return GaussResult(
        P=np.asarray(base.P, dtype=np.float64),
        D=D,
        base=base,
        runs=tuple(runs),
        method=opts.method,
        eps_ratio=ratio,
        fallback_used=fallback,
        F_V=F_V,
        nsteps=None if nsteps is None else int(nsteps),
    )
