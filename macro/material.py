"""The material interface of the FEM, and analytic materials that stand in for the DEM.

Interface (:class:`Material`). A material serves a fixed batch of ``n_points`` Gauss points,
numbered element-major (point 4 e + g, see :mod:`macro.element`). ``evaluate(F, need_tangent)``
receives the trial deformation gradients of all points, (n_points, 2, 2), always *relative to the
committed state* (a path-dependent material drives each point from its committed state to the
trial F; a trial never becomes the start of the next trial). It returns a
:class:`MaterialResponse`: first Piola-Kirchhoff stresses P (n_points, 2, 2) [N/m], when asked the
tangent D_iJkL = dP_iJ/dF_kL (n_points, 2, 2, 2, 2) [N/m] (full array, not symmetrised: it holds
the initial-stress term), a per-point ``converged`` flag and free diagnostics. ``commit()`` makes
the trial states of the last ``evaluate`` call the committed ones; the FEM calls it only after a
converged load step, so a failed iteration commits nothing.

Analytic material (:class:`NeoHookean`), plane, per unit thickness. Strain energy [N/m]

    W(F) = G/2 (I1/J - 2) + K/2 (ln J)^2 - sigma0 (J - 1) + k_f/8 (I4 - 1)^2,

with I1 = tr(F^T F), J = det F, I4 = a . F^T F a for the fibre direction a = (cos phi, sin phi).
In 2D the isochoric invariant is I1/J, so G is the small-strain shear modulus and K the 2D bulk
modulus (mean stress = K tr eps); k_f adds a small-strain stiffness along a. Stress

    P = G (F/J - I1/(2J) F^-T) + (K ln J - sigma0 J) F^-T + k_f/2 (I4 - 1) (F a) (x) a.

Choice for the prestress: the term -sigma0 (J - 1) gives P0 = -sigma0 J F^-T, i.e. a Cauchy
prestress -sigma0 I carried unchanged by the deformation: the Cauchy stress is
sigma = sigma_hyper(F) - sigma0 I. Hence P(I) = -sigma0 I, a follower boundary pressure sigma0
balances it exactly, and the law remains hyperelastic (D has major symmetry
D_iJkL = D_kLiJ), so homogeneous closed forms follow from sigma(F) alone. The exact tangent is

    D_iJkL = G/J [d_ik d_JL - F_iJ F^-T_kL - F^-T_iJ F_kL + I1/2 (F^-T_iJ F^-T_kL + F^-T_iL F^-T_kJ)]
             + (K - sigma0 J) F^-T_iJ F^-T_kL - (K ln J - sigma0 J) F^-T_iL F^-T_kJ
             + k_f/2 [(I4 - 1) d_ik a_J a_L + 2 (F a)_i a_J (F a)_k a_L].

Wrappers for tests: :class:`PerturbedTangent` (scaled D: Newton converges linearly with rate
about |1 - 1/factor|), :class:`StepLimited` (reports non-convergence when a trial F is too far
from the committed one, like a DEM relaxation hitting its step cap) and :class:`Noisy` (adds a
deterministic stress noise, which gives the Newton residual a floor).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

__all__ = [
    "MaterialResponse",
    "Material",
    "NeoHookean",
    "neo_hookean_stress",
    "neo_hookean_tangent",
    "PerturbedTangent",
    "StepLimited",
    "Noisy",
]


@dataclass(frozen=True)
class MaterialResponse:
    """Stresses (and tangents) of a batch of Gauss points for one trial.

    Attributes
    ----------
    P : (n_points, 2, 2) float64
        First Piola-Kirchhoff stress [N/m], P[i, J].
    D : (n_points, 2, 2, 2, 2) float64 or None
        Tangent dP_iJ/dF_kL [N/m], D[i, J, k, L]; None when not requested or not available.
    converged : (n_points,) bool
        False where the point did not reach equilibrium (the FEM then cuts its step back).
    info : dict
        Free diagnostics (plain numbers), e.g. ``dem_steps``.
    P_se : (n_points, 2, 2) float64 or None
        Standard error of P where a point averages several cells (an ensemble); None otherwise.
        The solver turns it into the residual that this noise alone produces.
    """

    P: np.ndarray
    D: np.ndarray | None
    converged: np.ndarray
    info: dict = field(default_factory=dict)
    P_se: np.ndarray | None = None


@runtime_checkable
class Material(Protocol):
    """What the FEM needs from a material (a DEM farm, an analytic law)."""

    n_points: int

    def evaluate(self, F: np.ndarray, need_tangent: bool) -> MaterialResponse:
        """Trial response at F (n_points, 2, 2), driven from the committed state."""
        ...

    def commit(self) -> None:
        """Make the trial states of the last ``evaluate`` the committed ones."""
        ...

    # Optional: ``recorded_tangent(index) -> (n_points, 2, 2, 2, 2) or None``, the tangent to record
    # (det Q) at committed step ``index`` when it is not the Newton operator's (macro.solver).
    # Optional: ``grow() -> bool``, a larger ensemble of cells per point, its states at the
    # committed ones; called when a step fails after its cut-backs (macro.solver).


def _check_F(F: np.ndarray, n_points: int) -> np.ndarray:
    F = np.asarray(F, dtype=np.float64)
    if F.shape != (n_points, 2, 2):
        raise ValueError(f"F must have shape ({n_points}, 2, 2), got {F.shape}")
    return F


def _kinematics(F: np.ndarray):
    J = F[:, 0, 0] * F[:, 1, 1] - F[:, 0, 1] * F[:, 1, 0]
    ok = J > 0.0
    Js = np.where(ok, J, 1.0)
    Ft = np.empty_like(F)  # F^-T
    Ft[:, 0, 0] = F[:, 1, 1] / Js
    Ft[:, 1, 1] = F[:, 0, 0] / Js
    Ft[:, 0, 1] = -F[:, 1, 0] / Js
    Ft[:, 1, 0] = -F[:, 0, 1] / Js
    I1 = np.einsum("piJ,piJ->p", F, F)
    return Js, ok, Ft, I1


def neo_hookean_stress(
    F: np.ndarray,
    shear_modulus: float,
    bulk_modulus: float,
    sigma0: float = 0.0,
    fibre_modulus: float = 0.0,
    fibre_angle: float = 0.0,
) -> np.ndarray:
    """First Piola-Kirchhoff stress of the (fibre-reinforced) neo-Hookean law.

    Parameters
    ----------
    F : (m, 2, 2) float64
        Deformation gradients, det F > 0.
    shear_modulus, bulk_modulus : float
        G and the 2D bulk modulus K [N/m].
    sigma0 : float
        Cauchy prestress magnitude [N/m] (prestress is -sigma0 I).
    fibre_modulus : float
        k_f [N/m].
    fibre_angle : float
        Fibre direction angle phi to the x axis [rad].

    Returns
    -------
    (m, 2, 2) float64
        P [N/m]; NaN where det F <= 0.
    """
    G, K = shear_modulus, bulk_modulus
    J, ok, Ft, I1 = _kinematics(F)
    lnJ = np.log(J)
    P = G * (F / J[:, None, None] - (0.5 * I1 / J)[:, None, None] * Ft) + (K * lnJ - sigma0 * J)[:, None, None] * Ft
    if fibre_modulus != 0.0:
        a = np.array([np.cos(fibre_angle), np.sin(fibre_angle)])
        Fa = F @ a
        I4 = np.einsum("pi,pi->p", Fa, Fa)
        P = P + 0.5 * fibre_modulus * (I4 - 1.0)[:, None, None] * np.einsum("pi,J->piJ", Fa, a)
    P[~ok] = np.nan
    return P


def neo_hookean_tangent(
    F: np.ndarray,
    shear_modulus: float,
    bulk_modulus: float,
    sigma0: float = 0.0,
    fibre_modulus: float = 0.0,
    fibre_angle: float = 0.0,
) -> np.ndarray:
    """Exact tangent D_iJkL = dP_iJ/dF_kL of :func:`neo_hookean_stress`.

    Parameters are those of :func:`neo_hookean_stress`.

    Returns
    -------
    (m, 2, 2, 2, 2) float64
        D [N/m]; NaN where det F <= 0.
    """
    G, K = shear_modulus, bulk_modulus
    J, ok, Ft, I1 = _kinematics(F)
    lnJ = np.log(J)
    eye = np.eye(2)
    gJ = (G / J)[:, None, None, None, None]
    D = gJ * (
        np.einsum("ik,JL->iJkL", eye, eye)[None]
        - np.einsum("piJ,pkL->piJkL", F, Ft)
        - np.einsum("piJ,pkL->piJkL", Ft, F)
        + 0.5
        * I1[:, None, None, None, None]
        * (np.einsum("piJ,pkL->piJkL", Ft, Ft) + np.einsum("piL,pkJ->piJkL", Ft, Ft))
    )
    D += (K - sigma0 * J)[:, None, None, None, None] * np.einsum("piJ,pkL->piJkL", Ft, Ft)
    D -= (K * lnJ - sigma0 * J)[:, None, None, None, None] * np.einsum("piL,pkJ->piJkL", Ft, Ft)
    if fibre_modulus != 0.0:
        a = np.array([np.cos(fibre_angle), np.sin(fibre_angle)])
        Fa = F @ a
        I4 = np.einsum("pi,pi->p", Fa, Fa)
        aa = np.outer(a, a)
        D += (
            0.5
            * fibre_modulus
            * (
                (I4 - 1.0)[:, None, None, None, None] * np.einsum("ik,JL->iJkL", eye, aa)[None]
                + 2.0 * np.einsum("pi,J,pk,L->piJkL", Fa, a, Fa, a)
            )
        )
    D[~ok] = np.nan
    return D


class NeoHookean:
    """Compressible neo-Hookean material with Cauchy prestress and an optional fibre.

    Path independent: ``commit`` only counts. See the module docstring for W, P and D.

    Parameters
    ----------
    n_points : int
        Gauss points served.
    shear_modulus, bulk_modulus : float
        G > 0 and 2D bulk modulus K > 0 [N/m].
    sigma0 : float
        Prestress: P(I) = -sigma0 I [N/m].
    fibre_modulus : float
        Fibre stiffness k_f >= 0 [N/m]; 0 gives the isotropic law.
    fibre_angle : float
        Fibre angle to the x axis [rad].
    """

    def __init__(
        self,
        n_points: int,
        shear_modulus: float,
        bulk_modulus: float,
        sigma0: float = 0.0,
        fibre_modulus: float = 0.0,
        fibre_angle: float = 0.0,
    ):
        if int(n_points) != n_points or n_points < 1:
            raise ValueError(f"n_points must be an integer >= 1, got {n_points!r}")
        if not shear_modulus > 0.0:
            raise ValueError(f"shear_modulus must be > 0 [N/m], got {shear_modulus!r}")
        if not bulk_modulus > 0.0:
            raise ValueError(f"bulk_modulus must be > 0 [N/m], got {bulk_modulus!r}")
        if not fibre_modulus >= 0.0:
            raise ValueError(f"fibre_modulus must be >= 0 [N/m], got {fibre_modulus!r}")
        self.n_points = int(n_points)
        self.params = dict(
            shear_modulus=float(shear_modulus),
            bulk_modulus=float(bulk_modulus),
            sigma0=float(sigma0),
            fibre_modulus=float(fibre_modulus),
            fibre_angle=float(fibre_angle),
        )
        self.n_evaluations = 0
        self.n_tangents = 0
        self.n_commits = 0

    def stress(self, F: np.ndarray) -> np.ndarray:
        """P at F (m, 2, 2), any m [N/m]."""
        return neo_hookean_stress(np.asarray(F, dtype=np.float64).reshape(-1, 2, 2), **self.params)

    def tangent(self, F: np.ndarray) -> np.ndarray:
        """D at F (m, 2, 2), any m [N/m]."""
        return neo_hookean_tangent(np.asarray(F, dtype=np.float64).reshape(-1, 2, 2), **self.params)

    def evaluate(self, F: np.ndarray, need_tangent: bool) -> MaterialResponse:
        F = _check_F(F, self.n_points)
        self.n_evaluations += 1
        P = self.stress(F)
        D = None
        if need_tangent:
            self.n_tangents += 1
            D = self.tangent(F)
        converged = np.isfinite(P).all(axis=(1, 2))
        return MaterialResponse(P=P, D=D, converged=converged, info={"dem_steps": 0})

    def commit(self) -> None:
        self.n_commits += 1


class PerturbedTangent:
    """Wrap a material and return a wrong tangent, D' = factor D.

    With D' in place of D a Newton iteration contracts the error by about |1 - 1/factor| per
    iteration (linear convergence) instead of squaring it.

    Parameters
    ----------
    material : Material
    factor : float
        Scale of the returned tangent (> 0.5 for a contraction).
    """

    def __init__(self, material: Material, factor: float = 1.5):
        if not factor > 0.5:
            raise ValueError(f"factor must be > 0.5 for Newton to converge, got {factor!r}")
        self.inner = material
        self.factor = float(factor)
        self.n_points = material.n_points

    def evaluate(self, F: np.ndarray, need_tangent: bool) -> MaterialResponse:
        r = self.inner.evaluate(F, need_tangent)
        D = None if r.D is None else self.factor * r.D
        return MaterialResponse(P=r.P, D=D, converged=r.converged, info=r.info)

    def commit(self) -> None:
        self.inner.commit()


class StepLimited:
    """Wrap a material and refuse trial steps that are too large.

    A point reports ``converged = False`` when max_iJ |F_trial - F_committed| exceeds
    ``max_increment``, the way a DEM relaxation reports hitting its step cap. The committed F is
    the trial F of the last ``evaluate`` before ``commit``.

    Parameters
    ----------
    material : Material
    max_increment : float
        Largest accepted component of F_trial - F_committed (dimensionless), > 0.
    """

    def __init__(self, material: Material, max_increment: float):
        if not max_increment > 0.0:
            raise ValueError(f"max_increment must be > 0, got {max_increment!r}")
        self.inner = material
        self.max_increment = float(max_increment)
        self.n_points = material.n_points
        self._F_committed = np.tile(np.eye(2), (self.n_points, 1, 1))
        self._F_trial = self._F_committed.copy()
        self.n_refused = 0

    def evaluate(self, F: np.ndarray, need_tangent: bool) -> MaterialResponse:
        F = _check_F(F, self.n_points)
        r = self.inner.evaluate(F, need_tangent)
        jump = np.abs(F - self._F_committed).max(axis=(1, 2))
        ok = jump <= self.max_increment
        self.n_refused += int((~ok).sum())
        self._F_trial = F.copy()
        info = dict(r.info, max_increment=float(jump.max()))
        return MaterialResponse(P=r.P, D=r.D, converged=r.converged & ok, info=info)

    def commit(self) -> None:
        self._F_committed = self._F_trial.copy()
        self.inner.commit()


class Noisy:
    """Wrap a material and add a deterministic relative noise to P.

    P' = P + amplitude |P|_F xi with xi standard normal per component, drawn from a generator
    seeded by ``seed`` and the call count, so a run is reproducible. Models the stress noise of a
    DEM relaxation: the macro residual then has a floor of about ``amplitude``.

    Parameters
    ----------
    material : Material
    amplitude : float
        Relative noise level, >= 0.
    seed : int
    report_se : bool
        Also report the noise's standard deviation as the standard error of P (``P_se``), as an
        ensemble of cells measures it.
    """

    def __init__(self, material: Material, amplitude: float, seed: int = 0, report_se: bool = False):
        if not amplitude >= 0.0:
            raise ValueError(f"amplitude must be >= 0, got {amplitude!r}")
        self.inner = material
        self.amplitude = float(amplitude)
        self.seed = int(seed)
        self.report_se = bool(report_se)
        self.n_points = material.n_points
        self._calls = 0

    def evaluate(self, F: np.ndarray, need_tangent: bool) -> MaterialResponse:
        r = self.inner.evaluate(F, need_tangent)
        rng = np.random.default_rng([self.seed, self._calls])
        self._calls += 1
        scale = np.linalg.norm(r.P, axis=(1, 2))[:, None, None]
        P = r.P + self.amplitude * scale * rng.standard_normal(r.P.shape)
        se = np.broadcast_to(self.amplitude * scale, r.P.shape).copy() if self.report_se else None
        return MaterialResponse(P=P, D=r.D, converged=r.converged, info=r.info, P_se=se)

    def commit(self) -> None:
        self.inner.commit()
