"""Total-Lagrangian kinematics, internal forces and consistent stiffness, all elements at once.

Per element e, Gauss point g, node a (docs/design.md section 3):

    F_iJ = d_iJ + sum_a u_ai dN_a/dX_J
    f_ai = sum_g P_iJ dN_a/dX_J w det J0
    K_aibk = sum_g dN_a/dX_J D_iJkL dN_b/dX_L w det J0,      D = dP/dF from the material.

D already contains the initial-stress term (for P = J sigma F^-T the "geometric stiffness" is
part of dP/dF), so no separate geometric stiffness is added.

F-bar (optional, against volumetric locking; de Souza Neto et al. 1996, total-Lagrangian form).
The material is evaluated at F_bar = alpha F with alpha = (J_c / J)^(1/2), J_c = det F at the
element centre, so that the volume change is constant over the element. The internal virtual
work int sigma(F_bar) : grad_x du dv gives the work-conjugate stress P_w = P(F_bar) / alpha and

    f_ai = sum_g (P_w)_iJ dN_a/dX_J w det J0,
    K_aibk = sum_g dN_a/dX_J [(D_iJkL - A_iJ F^-T_kL) dN_b/dX_L + A_iJ F_c^-T_kL dN^c_b/dX_L] w det J0,
    A = (D : F - P(F_bar) / alpha) / 2,

with D evaluated at F_bar. The F-bar stiffness is not symmetric. For a homogeneous F, F_bar = F.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from .element import Geometry

__all__ = ["Kinematics", "kinematics", "internal_force", "stiffness", "det2", "inv_T"]


def det2(A: np.ndarray) -> np.ndarray:
    """Determinants of a stack of 2 x 2 matrices, (..., 2, 2) -> (...)."""
    return A[..., 0, 0] * A[..., 1, 1] - A[..., 0, 1] * A[..., 1, 0]


def inv_T(A: np.ndarray) -> np.ndarray:
    """Inverse transposes A^-T of a stack of 2 x 2 matrices (..., 2, 2)."""
    d = det2(A)
    out = np.empty_like(A)
    out[..., 0, 0] = A[..., 1, 1] / d
    out[..., 1, 1] = A[..., 0, 0] / d
    out[..., 0, 1] = -A[..., 1, 0] / d
    out[..., 1, 0] = -A[..., 0, 1] / d
    return out


@dataclass(frozen=True)
class Kinematics:
    """Deformation of every Gauss point.

    Attributes
    ----------
    F : (n_el, 4, 2, 2) float64
        Compatible deformation gradient.
    F_mat : (n_el, 4, 2, 2) float64
        What the material sees: F_bar with the F-bar option, else F.
    alpha : (n_el, 4) float64 or None
        F-bar factor (J_c / J)^(1/2); None without F-bar.
    Fc : (n_el, 2, 2) float64 or None
        Deformation gradient at the element centre (F-bar only).
    """

    F: np.ndarray
    F_mat: np.ndarray
    alpha: np.ndarray | None = None
    Fc: np.ndarray | None = None


def kinematics(geom: Geometry, u: np.ndarray, fbar: bool = False) -> Kinematics:
    """Deformation gradients from nodal displacements.

    Parameters
    ----------
    geom : Geometry
    u : (n_dofs,) float64
        Nodal displacements [m], dof 2 n + i.
    fbar : bool
        Apply the F-bar modification.

    Returns
    -------
    Kinematics
    """
    ue = u[geom.dofs].reshape(-1, 4, 2)  # (ne, a, i)
    F = np.einsum("eai,egaJ->egiJ", ue, geom.dNdX) + np.eye(2)
    if not fbar:
        return Kinematics(F=F, F_mat=F)
    Fc = np.einsum("eai,eaJ->eiJ", ue, geom.dNdX_c) + np.eye(2)
    J = det2(F)
    Jc = det2(Fc)
    with np.errstate(invalid="ignore", divide="ignore"):
        alpha = np.sqrt(Jc[:, None] / J)
    return Kinematics(F=F, F_mat=alpha[..., None, None] * F, alpha=alpha, Fc=Fc)


def _scatter(geom: Geometry, fe: np.ndarray, n_dofs: int) -> np.ndarray:
    return np.bincount(geom.dofs.ravel(), weights=fe.reshape(-1), minlength=n_dofs)


def internal_force(geom: Geometry, kin: Kinematics, P: np.ndarray, n_dofs: int) -> np.ndarray:
    """Internal nodal forces f_ai = sum_g P_iJ dN_a/dX_J w det J0.

    Parameters
    ----------
    geom : Geometry
    kin : Kinematics
    P : (n_el, 4, 2, 2) float64
        First Piola-Kirchhoff stress at F_mat [N/m].
    n_dofs : int

    Returns
    -------
    (n_dofs,) float64
        Internal forces per unit thickness [N/m].
    """
    Pw = P if kin.alpha is None else P / kin.alpha[..., None, None]
    fe = np.einsum("egiJ,egaJ,eg->eai", Pw, geom.dNdX, geom.dV)
    return _scatter(geom, fe, n_dofs)


def stiffness(geom: Geometry, kin: Kinematics, P: np.ndarray, D: np.ndarray, n_dofs: int) -> sp.csr_matrix:
    """Consistent material stiffness K_aibk = sum_g dN_a/dX_J D_iJkL dN_b/dX_L w det J0.

    Parameters
    ----------
    geom : Geometry
    kin : Kinematics
    P : (n_el, 4, 2, 2) float64
        Stress at F_mat [N/m] (used by the F-bar terms only).
    D : (n_el, 4, 2, 2, 2, 2) float64
        Tangent dP/dF at F_mat [N/m], not symmetrised.
    n_dofs : int

    Returns
    -------
    scipy.sparse.csr_matrix, (n_dofs, n_dofs)
        Stiffness per unit thickness [N/m^2]; not symmetric in general.
    """
    dN, dV = geom.dNdX, geom.dV
    if kin.alpha is None:
        BD = np.einsum("egaJ,egiJkL,eg->egaikL", dN, D, dV, optimize=True)
        Ke = np.einsum("egaikL,egbL->eaibk", BD, dN, optimize=True)
    else:
        A = 0.5 * (np.einsum("egiJkL,egkL->egiJ", D, kin.F) - P / kin.alpha[..., None, None])
        Ft = inv_T(kin.F)
        Deff = D - np.einsum("egiJ,egkL->egiJkL", A, Ft)
        BD = np.einsum("egaJ,egiJkL,eg->egaikL", dN, Deff, dV, optimize=True)
        Ke = np.einsum("egaikL,egbL->eaibk", BD, dN, optimize=True)
        left = np.einsum("egaJ,egiJ,eg->eai", dN, A, dV)
        right = np.einsum("ekL,ebL->ebk", inv_T(kin.Fc), geom.dNdX_c)
        Ke = Ke + np.einsum("eai,ebk->eaibk", left, right)
    ne = Ke.shape[0]
    Ke = Ke.reshape(ne, 8, 8)
    rows = np.broadcast_to(geom.dofs[:, :, None], Ke.shape).ravel()
    cols = np.broadcast_to(geom.dofs[:, None, :], Ke.shape).ravel()
    return sp.csr_matrix((Ke.ravel(), (rows, cols)), shape=(n_dofs, n_dofs))
