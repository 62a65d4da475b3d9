"""Four-node quadrilateral (Q4) with a 2 x 2 Gauss rule.

Reference square (xi, eta) in [-1, 1]^2, nodes a = 0..3 at (-1,-1), (1,-1), (1,1), (-1,1):

    N_a(xi, eta) = (1 + xi_a xi)(1 + eta_a eta) / 4.

Gauss points g = 0..3 at (xi, eta) = (-c,-c), (c,-c), (c,c), (-c,c) with c = 1/sqrt(3) and unit
weights (exact for the bilinear Jacobian). Over the mesh the Gauss points are numbered
element-major: point index = 4 e + g.

Reference geometry per element and Gauss point (total Lagrangian, computed once):

    J0 = dX/dxi = sum_a X_a (x) dN_a/dxi,   dN_a/dX = J0^-T dN_a/dxi,   dV = w det J0.

The element centre (xi = eta = 0) gradients are kept as well for the F-bar option.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .mesh import Mesh

__all__ = ["GAUSS_XI", "GAUSS_W", "shape", "shape_grad", "Geometry", "geometry"]

_C = 1.0 / np.sqrt(3.0)
#: (4, 2) natural coordinates of the Gauss points, counter-clockwise from (-c, -c).
GAUSS_XI = np.array([[-_C, -_C], [_C, -_C], [_C, _C], [-_C, _C]], dtype=np.float64)
#: (4,) Gauss weights.
GAUSS_W = np.ones(4, dtype=np.float64)
_NODE_XI = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])


def shape(xi: np.ndarray) -> np.ndarray:
    """Shape functions N_a at natural points.

    Parameters
    ----------
    xi : (m, 2) float64

    Returns
    -------
    (m, 4) float64
    """
    xi = np.atleast_2d(xi)
    return 0.25 * (1.0 + xi[:, None, 0] * _NODE_XI[None, :, 0]) * (1.0 + xi[:, None, 1] * _NODE_XI[None, :, 1])


def shape_grad(xi: np.ndarray) -> np.ndarray:
    """Natural gradients dN_a/dxi_J.

    Parameters
    ----------
    xi : (m, 2) float64

    Returns
    -------
    (m, 4, 2) float64
    """
    xi = np.atleast_2d(xi)
    a = _NODE_XI[None, :, :]
    d_xi = 0.25 * a[..., 0] * (1.0 + xi[:, None, 1] * a[..., 1])
    d_eta = 0.25 * a[..., 1] * (1.0 + xi[:, None, 0] * a[..., 0])
    return np.stack([d_xi, d_eta], axis=-1)


@dataclass(frozen=True)
class Geometry:
    """Reference-configuration quantities of every element and Gauss point.

    Attributes
    ----------
    dNdX : (n_el, 4, 4, 2) float64
        dN_a/dX_J [1/m], indexed [element, gauss point, node, J].
    dV : (n_el, 4) float64
        Integration weight w det J0 [m^2].
    dNdX_c : (n_el, 4, 2) float64
        dN_a/dX_J at the element centre [1/m] (F-bar).
    dofs : (n_el, 8) int64
        Global dof indices of each element, ordered (node a, component i) -> 2 a + i.
    """

    dNdX: np.ndarray
    dV: np.ndarray
    dNdX_c: np.ndarray
    dofs: np.ndarray


def _grad_at(Xe: np.ndarray, dNdxi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    # Xe (ne, 4, 2); dNdxi (m, 4, 2) -> dNdX (ne, m, 4, 2), detJ (ne, m)
    J0 = np.einsum("eaI,gaJ->egIJ", Xe, dNdxi)  # J0_IJ = dX_I/dxi_J
    det = J0[..., 0, 0] * J0[..., 1, 1] - J0[..., 0, 1] * J0[..., 1, 0]
    if np.any(det <= 0.0):
        bad = int(np.argmin(det.min(axis=1)))
        raise ValueError(f"mesh element {bad} is inverted or degenerate (det J0 <= 0)")
    inv = np.empty_like(J0)
    inv[..., 0, 0] = J0[..., 1, 1] / det
    inv[..., 1, 1] = J0[..., 0, 0] / det
    inv[..., 0, 1] = -J0[..., 0, 1] / det
    inv[..., 1, 0] = -J0[..., 1, 0] / det
    # dN/dX_I = dN/dxi_J (J0^-1)_JI
    dNdX = np.einsum("gaJ,egJI->egaI", dNdxi, inv)
    return dNdX, det


def geometry(mesh: Mesh) -> Geometry:
    """Shape-function gradients and integration weights of a mesh.

    Parameters
    ----------
    mesh : Mesh

    Returns
    -------
    Geometry
    """
    Xe = mesh.X[mesh.elements]  # (ne, 4, 2)
    dNdX, det = _grad_at(Xe, shape_grad(GAUSS_XI))
    dNdX_c, _ = _grad_at(Xe, shape_grad(np.zeros((1, 2))))
    dofs = (2 * mesh.elements[:, :, None] + np.arange(2)[None, None, :]).reshape(-1, 8)
    return Geometry(dNdX=dNdX, dV=det * GAUSS_W[None, :], dNdX_c=dNdX_c[:, 0], dofs=dofs.astype(np.int64))
