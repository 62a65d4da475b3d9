"""Analytic elasto-plastic stand-in for the DEM RVE (same drive interface, closed-form tangent).

A 2D small-strain Drucker-Prager material (in 2D the Mohr-Coulomb criterion, since
q/p = sin(phi)) with linear isotropic hardening and radial return. It lets the Gauss-point
recipe of docs/design.md section 2 (paper eq. 2.12-2.13) be tested against a tangent known exactly.

Kinematics (small strain; fine for a stand-in)::

    eps = sym(F - I),     P = sigma = sigma_init + C : (eps - eps_p)

P is taken equal to the small-strain stress (no J F^-T factor), so dP/dF = dsigma/deps with
minor symmetry in (k, L). 2D elasticity, with dev(a) = a - tr(a)/2 I::

    C : e = K tr(e) I + 2 G dev(e),
    C_iJkL = K d_iJ d_kL + G (d_ik d_JL + d_iL d_Jk) - G d_iJ d_kL.

Invariants (tension positive): p = -tr(sigma)/2, s = sigma + p I, q = sqrt(s:s / 2) =
(sigma_1 - sigma_2)/2. Yield function and flow potential::

    f = q - M p - (c + H alpha),      g = q - B p,
    df/dsigma = m + (M/2) I,   dg/dsigma = m + (B/2) I,   m = s / (2 q)   (m : m = 1/2),

with ``M = friction`` (sin of the friction angle), ``B = dilatancy`` (B = M: associated flow,
the default), cohesion c, hardening modulus H and hardening variable alpha (d alpha = d lambda).

Radial return (exact for this model in one step when m is fixed)::

    f_tr > 0:  d lambda = f_tr / (G + M K B + H),
               q = q_tr - G d lambda,   p = p_tr + K B d lambda,   s parallel to s_tr,
               d eps_p = d lambda (m_tr + (B/2) I).

If q_tr - G d lambda < 0 the stress returns to the cone apex (s = 0,
d lambda = -(M p_tr + c + H alpha) / (M K B + H)); no closed-form tangent is offered there.

Continuum elasto-plastic tangent (plastic loading, ``a : d eps > 0``)::

    C_ep = C - b (x) a / (G + M K B + H),   a = 2 G m + K M I,   b = 2 G m + K B I,

non-symmetric when B != M; elastic unloading gives C. A straight path is integrated in
substeps of at most ``substep`` (max-abs increment of F); along a path that keeps the stress
deviator's principal axes fixed, radial return is exact whatever the substep, otherwise the
error is O(substep * G / q).

Drive interface (shared with the DEM RVE, ``worker.models``): ``drive(state, F_target, *,
nsteps, inertial_number, tol, max_relax_steps) -> DriveResult`` and ``steps_for(state,
F_target, inertial_number) -> int``. The model is rate-independent: the inertial number, the
tolerance and the relaxation cap are validated and ignored; residual = 0, dem_steps = 0.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, fields

import numpy as np

from worker.types import DriveResult

__all__ = [
    "StandinParams",
    "StandinState",
    "initial_state",
    "drive",
    "steps_for",
    "stress",
    "yield_function",
    "elastic_tangent",
    "elastoplastic_tangent",
    "rate_tangent",
    "condensed_tangent",
]

_I2 = np.eye(2)


def _readonly(a, name: str, shape: tuple) -> np.ndarray:
    a = np.array(a, dtype=np.float64)
    if a.shape != shape:
        raise ValueError(f"{name}: expected shape {shape}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: all entries must be finite (found NaN or inf)")
    a.flags.writeable = False
    return a


@dataclass(frozen=True, eq=False)
class StandinParams:
    """Material parameters of the stand-in (2D, forces per unit length).

    Attributes
    ----------
    bulk_modulus : float
        K [N/m], > 0: tr(sigma)/2 = K tr(eps) elastically.
    shear_modulus : float
        G [N/m], > 0.
    friction : float
        M = sin(phi) [-], in [0, 1).
    dilatancy : float or None
        B [-] in [0, 1) of the flow potential g = q - B p; None means associated (B = M).
        Stored resolved, so it is always a float after construction.
    cohesion : float
        c [N/m], >= 0.
    hardening : float
        H [N/m]; negative values (softening) allowed while G + M K B + H > 0.
    sigma_init : (2, 2) float64
        Stress at zero strain [N/m], symmetric, inside the initial yield surface.
    substep : float
        Largest max-abs increment of F per integration substep [-], > 0.
    """

    bulk_modulus: float = 5.0e7
    shear_modulus: float = 2.0e7
    friction: float = 0.5
    dilatancy: float | None = None
    cohesion: float = 0.0
    hardening: float = 2.0e6
    sigma_init: np.ndarray = None  # default -1e5 I, set in __post_init__
    substep: float = 1.0e-5

    def __post_init__(self):
        def pos(name):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"{name}: must be finite and > 0, got {v!r}")
            object.__setattr__(self, name, v)

        pos("bulk_modulus")
        pos("shear_modulus")
        pos("substep")
        for name in ("friction", "dilatancy"):
            v = getattr(self, name)
            if name == "dilatancy" and v is None:
                v = self.friction
            v = float(v)
            if not (math.isfinite(v) and 0.0 <= v < 1.0):
                raise ValueError(f"{name}: must lie in [0, 1), got {v!r}")
            object.__setattr__(self, name, v)
        c = float(self.cohesion)
        if not (math.isfinite(c) and c >= 0.0):
            raise ValueError(f"cohesion: must be finite and >= 0, got {c!r}")
        object.__setattr__(self, "cohesion", c)
        h = float(self.hardening)
        floor = -(self.shear_modulus + self.friction * self.bulk_modulus * self.dilatancy)
        if not (math.isfinite(h) and h > floor):
            raise ValueError(f"hardening: must be finite and > -(G + M K B) = {floor:.6g}, got {h!r}")
        object.__setattr__(self, "hardening", h)
        s0 = -1.0e5 * _I2 if self.sigma_init is None else self.sigma_init
        s0 = _readonly(s0, "sigma_init", (2, 2))
        if abs(s0[0, 1] - s0[1, 0]) > 1e-12 * max(1.0, float(np.max(np.abs(s0)))):
            raise ValueError("sigma_init: must be symmetric")
        object.__setattr__(self, "sigma_init", s0)
        f0 = _yield(self, s0, 0.0)
        if f0 > 0.0:
            raise ValueError(f"sigma_init: lies outside the initial yield surface (f = {f0:.6g} > 0)")

    @property
    def denominator(self) -> float:
        """G + M K B + H [N/m], the plastic modulus of the return and of C_ep."""
        return self.shear_modulus + self.friction * self.bulk_modulus * self.dilatancy + self.hardening


_PARAM_NAMES = tuple(f.name for f in fields(StandinParams))


@dataclass(frozen=True, eq=False)
class StandinState:
    """State of a stand-in material point (never mutated; arrays are read-only).

    Attributes
    ----------
    F : (2, 2) float64
        Deformation gradient [-].
    eps_p : (2, 2) float64
        Plastic strain [-], symmetric.
    alpha : float
        Hardening variable (accumulated plastic multiplier) [-], >= 0.
    params : StandinParams
        Material parameters.
    """

    F: np.ndarray
    eps_p: np.ndarray
    alpha: float
    params: StandinParams

    def __post_init__(self):
        object.__setattr__(self, "F", _readonly(self.F, "F", (2, 2)))
        object.__setattr__(self, "eps_p", _readonly(self.eps_p, "eps_p", (2, 2)))
        a = float(self.alpha)
        if not (math.isfinite(a) and a >= 0.0):
            raise ValueError(f"alpha: must be finite and >= 0, got {a!r}")
        object.__setattr__(self, "alpha", a)
        if not isinstance(self.params, StandinParams):
            raise ValueError("params: must be a StandinParams")

    @property
    def sigma(self) -> np.ndarray:
        """(2, 2) Cauchy (= first Piola-Kirchhoff, small strain) stress [N/m]."""
        return stress(self)

    def to_dict(self) -> dict[str, np.ndarray]:
        """Lossless flat dict of float64 numpy arrays (0-d for scalars)."""
        out = {"F": self.F.copy(), "eps_p": self.eps_p.copy(), "alpha": np.array(self.alpha)}
        for name in _PARAM_NAMES:
            out[name] = np.array(getattr(self.params, name), dtype=np.float64)
        return out

    @classmethod
    def from_dict(cls, d: dict) -> "StandinState":
        """Inverse of :meth:`to_dict`; unknown or missing keys raise ValueError."""
        expected = {"F", "eps_p", "alpha", *_PARAM_NAMES}
        if set(d) != expected:
            raise ValueError(
                f"state dict: keys must be {sorted(expected)}; missing {sorted(expected - set(d))}, "
                f"unknown {sorted(set(d) - expected)}"
            )
        p = {n: (np.asarray(d[n], dtype=np.float64) if n == "sigma_init" else float(d[n])) for n in _PARAM_NAMES}
        return cls(F=d["F"], eps_p=d["eps_p"], alpha=float(d["alpha"]), params=StandinParams(**p))


def initial_state(params: StandinParams | None = None) -> StandinState:
    """Unstrained state F = I, eps_p = 0, alpha = 0 (stress sigma_init)."""
    return StandinState(F=_I2, eps_p=np.zeros((2, 2)), alpha=0.0, params=params or StandinParams())


# --------------------------------------------------------------------------- kernels


def _elastic(p: StandinParams, e: np.ndarray) -> np.ndarray:
    tr = e[0, 0] + e[1, 1]
    return p.bulk_modulus * tr * _I2 + 2.0 * p.shear_modulus * (e - 0.5 * tr * _I2)


def _pq(sig: np.ndarray) -> tuple[float, np.ndarray, float]:
    pr = -0.5 * (sig[0, 0] + sig[1, 1])
    s = sig + pr * _I2
    return pr, s, math.sqrt(0.5 * float(np.sum(s * s)))


def _yield(p: StandinParams, sig: np.ndarray, alpha: float) -> float:
    pr, _, q = _pq(sig)
    return float(q - p.friction * pr - (p.cohesion + p.hardening * alpha))


def _sym(A: np.ndarray) -> np.ndarray:
    return 0.5 * (A + A.T)


def _return(p: StandinParams, eps: np.ndarray, eps_p: np.ndarray, alpha: float):
    """One radial return at total strain eps; returns (eps_p, alpha, plastic?)."""
    sig_tr = p.sigma_init + _elastic(p, eps - eps_p)
    pr, s, q = _pq(sig_tr)
    f = q - p.friction * pr - (p.cohesion + p.hardening * alpha)
    if f <= 0.0:
        return eps_p, alpha, False
    G, K, M, B, H = p.shear_modulus, p.bulk_modulus, p.friction, p.dilatancy, p.hardening
    dlam = f / p.denominator
    if q - G * dlam >= 0.0 and q > 0.0:
        deps_p = dlam * (s / (2.0 * q) + 0.5 * B * _I2)
    else:  # apex: the whole trial deviator is plastic
        dlam = -(M * pr + p.cohesion + H * alpha) / (M * K * B + H)
        deps_p = s / (2.0 * G) + 0.5 * B * dlam * _I2
    return eps_p + deps_p, alpha + dlam, True


# --------------------------------------------------------------------------- public API


def stress(state: StandinState) -> np.ndarray:
    """Stress sigma = sigma_init + C : (sym(F - I) - eps_p) [N/m], (2, 2); also P here."""
    return state.params.sigma_init + _elastic(state.params, _sym(state.F - _I2) - state.eps_p)


def yield_function(state: StandinState) -> float:
    """f = q - M p - (c + H alpha) [N/m] at the state (<= 0 admissible)."""
    return _yield(state.params, stress(state), state.alpha)


def steps_for(state: StandinState, F_target, inertial_number: float | None = None) -> int:
    """Substeps used to drive from state.F to F_target: ceil(max|F_target - F| / substep), >= 1.

    Pure function of (state, F_target); the inertial number does not enter (rate-independent
    model) but is accepted for interface parity with the DEM RVE.
    """
    F_target = _readonly(F_target, "F_target", (2, 2))
    d = float(np.max(np.abs(F_target - state.F)))
    # the relative slack keeps an increment of exactly k substeps (up to rounding) at k
    return max(1, int(math.ceil(d / state.params.substep * (1.0 - 1e-9))))


def drive(
    state: StandinState,
    F_target,
    *,
    nsteps: int | None = None,
    inertial_number: float | None = None,
    tol: float = 1e-5,
    max_relax_steps: int | None = None,
    relax_damping: float | None = None,
    relax_fire: bool = False,
) -> DriveResult:
    """Drive the stand-in from state.F to F_target along a straight line.

    Parameters
    ----------
    state : StandinState
        Start state (not modified).
    F_target : (2, 2) array_like
        Target deformation gradient [-].
    nsteps : int, optional
        Substeps (>= 1); default :func:`steps_for`.
    inertial_number : float, optional
        Accepted (> 0) and ignored: the model is rate-independent.
    tol : float
        Accepted (> 0) and ignored: the stand-in is always in equilibrium.
    max_relax_steps : int, optional
        Accepted (>= 0) and ignored.
    relax_damping : float, optional
        Accepted and ignored (no relaxation).
    relax_fire : bool
        Accepted and ignored (no relaxation).

    Returns
    -------
    DriveResult
        P = sigma (small strain), residual 0, converged True, dem_steps 0;
        extra: ``nsteps``, ``plastic_substeps``, ``yield_function`` [N/m].
    """
    t0 = time.perf_counter()
    if not isinstance(state, StandinState):
        raise ValueError("state: must be a StandinState")
    F_target = _readonly(F_target, "F_target", (2, 2))
    if nsteps is None:
        nsteps = steps_for(state, F_target)
    elif isinstance(nsteps, bool) or not isinstance(nsteps, (int, np.integer)) or nsteps < 1:
        raise ValueError(f"nsteps: must be an integer >= 1, got {nsteps!r}")
    nsteps = int(nsteps)
    if inertial_number is not None and not (math.isfinite(inertial_number) and inertial_number > 0.0):
        raise ValueError(f"inertial_number: must be finite and > 0, got {inertial_number!r}")
    if not (math.isfinite(tol) and tol > 0.0):
        raise ValueError(f"tol: must be finite and > 0, got {tol!r}")
    if max_relax_steps is not None and (
        isinstance(max_relax_steps, bool) or int(max_relax_steps) != max_relax_steps or max_relax_steps < 0
    ):
        raise ValueError(f"max_relax_steps: must be an integer >= 0, got {max_relax_steps!r}")

    p = state.params
    F0 = state.F
    dF = F_target - F0
    eps_p, alpha = state.eps_p, state.alpha
    plastic = 0
    for k in range(1, nsteps + 1):
        Fk = F_target if k == nsteps else F0 + (k / nsteps) * dF
        eps_p, alpha, pl = _return(p, _sym(Fk - _I2), eps_p, alpha)
        plastic += pl
    new = StandinState(F=F_target, eps_p=_sym(eps_p), alpha=alpha, params=p)
    sig = stress(new)
    return DriveResult(
        state=new,
        F=new.F.copy(),
        P=sig.copy(),
        sigma=sig,
        residual=0.0,
        converged=True,
        dem_steps=0,
        wall_time_s=time.perf_counter() - t0,
        extra={"nsteps": nsteps, "plastic_substeps": int(plastic), "yield_function": float(yield_function(new))},
    )


def elastic_tangent(params: StandinParams | StandinState | None = None) -> np.ndarray:
    """Elastic tangent C[i, J, k, L] = K d_iJ d_kL + G (d_ik d_JL + d_iL d_Jk - d_iJ d_kL) [N/m]."""
    if isinstance(params, StandinState):
        params = params.params
    params = params or StandinParams()
    d = _I2
    K, G = params.bulk_modulus, params.shear_modulus
    return (K - G) * np.einsum("ij,kl->ijkl", d, d) + G * (
        np.einsum("ik,jl->ijkl", d, d) + np.einsum("il,jk->ijkl", d, d)
    )


def _flow_vectors(state: StandinState):
    p = state.params
    _, s, q = _pq(stress(state))
    if q <= 0.0:
        raise ValueError("state: q = 0 (cone apex); no closed-form elasto-plastic tangent there")
    m = s / (2.0 * q)
    a = 2.0 * p.shear_modulus * m + p.bulk_modulus * p.friction * _I2
    b = 2.0 * p.shear_modulus * m + p.bulk_modulus * p.dilatancy * _I2
    return a, b


def _at_yield(state: StandinState) -> bool:
    p = state.params
    pr, _, q = _pq(stress(state))
    scale = abs(q) + abs(p.friction * pr) + p.cohesion + abs(p.hardening * state.alpha)
    return yield_function(state) >= -1e-9 * max(scale, 1.0)


def elastoplastic_tangent(state: StandinState) -> np.ndarray:
    """Continuum elasto-plastic tangent (plastic-loading branch) C - b (x) a / (G + M K B + H).

    Parameters
    ----------
    state : StandinState
        State on the yield surface (q > 0).

    Returns
    -------
    D : (2, 2, 2, 2) float64
        D[i, J, k, L] = dP_iJ/dF_kL [N/m] under continued plastic loading.
    """
    if not _at_yield(state):
        raise ValueError(f"state: not on the yield surface (f = {yield_function(state):.6g} < 0)")
    a, b = _flow_vectors(state)
    return elastic_tangent(state.params) - np.einsum("ij,kl->ijkl", b, a) / state.params.denominator


def rate_tangent(state: StandinState, direction) -> np.ndarray:
    """Rate tangent for a loading direction dF: C_ep if at yield and a : sym(dF) > 0, else C.

    Parameters
    ----------
    state : StandinState
    direction : (2, 2) array_like
        Direction of the deformation-gradient rate [-].

    Returns
    -------
    D : (2, 2, 2, 2) float64 [N/m]
    """
    direction = _readonly(direction, "direction", (2, 2))
    if _at_yield(state):
        a, _ = _flow_vectors(state)
        if float(np.sum(a * _sym(direction))) > 0.0:
            return elastoplastic_tangent(state)
    return elastic_tangent(state.params)


def condensed_tangent(state: StandinState) -> np.ndarray:
    """At-state tangent (the stand-in analogue of the DEM's condensed tangent).

    The current mechanism is assumed to persist, as the DEM condensation keeps sliding contacts
    sliding: C_ep on the yield surface, C inside it.
    """
    return elastoplastic_tangent(state) if _at_yield(state) else elastic_tangent(state.params)


# the state type of this model (worker.models: one registry)
STATE_CLASS = StandinState
