"""Follower pressure on boundary edges and its load stiffness.

A pressure p [N/m] acts on a boundary segment as the Cauchy traction t = -p n in the current
configuration (n the current outward normal). For a two-node segment from x_a to x_b, oriented
counter-clockwise around the domain (see :mod:`macro.mesh`), the current length times the
normal is l n = R (x_b - x_a) with R = [[0, 1], [-1, 0]], and the consistent nodal forces with
linear shape functions are exact:

    f_a = f_b = -(p / 2) R (x_b - x_a).

The load depends on the displacement; its stiffness (the derivative of the external force) is

    d f_a / d x_a = d f_b / d x_a = (p / 2) R,    d f_a / d x_b = d f_b / d x_b = -(p / 2) R,

which is not symmetric (R is skew). The Newton matrix is K_int - K_load.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

__all__ = ["pressure_force", "pressure_stiffness"]

_R = np.array([[0.0, 1.0], [-1.0, 0.0]])


def pressure_force(x: np.ndarray, segments: np.ndarray, pressure: float) -> np.ndarray:
    """External nodal forces of a follower pressure.

    Parameters
    ----------
    x : (n_nodes, 2) float64
        Current node positions [m].
    segments : (n_seg, 2) int64
        Loaded segments (a, b), counter-clockwise.
    pressure : float
        p [N/m], positive in compression.

    Returns
    -------
    (2 n_nodes,) float64
        Forces per unit thickness [N/m], dof 2 n + i.
    """
    n_dofs = 2 * x.shape[0]
    if segments.size == 0 or pressure == 0.0:
        return np.zeros(n_dofs)
    d = x[segments[:, 1]] - x[segments[:, 0]]
    fs = -0.5 * pressure * d @ _R.T  # (n_seg, 2), same on both nodes
    dofs = 2 * segments[:, :, None] + np.arange(2)[None, None, :]  # (n_seg, 2 nodes, 2)
    w = np.broadcast_to(fs[:, None, :], dofs.shape)
    return np.bincount(dofs.ravel(), weights=w.ravel(), minlength=n_dofs)


def pressure_stiffness(n_nodes: int, segments: np.ndarray, pressure: float) -> sp.csr_matrix:
    """Load stiffness d f_ext / d u of a follower pressure (independent of u for straight segments).

    Parameters
    ----------
    n_nodes : int
    segments : (n_seg, 2) int64
    pressure : float
        p [N/m].

    Returns
    -------
    scipy.sparse.csr_matrix, (2 n_nodes, 2 n_nodes)
        [N/m^2], non-symmetric.
    """
    n_dofs = 2 * n_nodes
    if segments.size == 0 or pressure == 0.0:
        return sp.csr_matrix((n_dofs, n_dofs))
    blk = 0.5 * pressure * _R
    # block[row node r in (a, b), col node c in (a, b)] = +blk for c = a, -blk for c = b
    sign = np.array([1.0, -1.0])
    Ke = np.einsum("c,ik->cik", sign, blk)  # (c, i, k)
    Ke = np.broadcast_to(Ke[None, None], (segments.shape[0], 2, 2, 2, 2))  # (s, r, c, i, k)
    nodes_r = np.broadcast_to(segments[:, :, None, None, None], Ke.shape)
    nodes_c = np.broadcast_to(segments[:, None, :, None, None], Ke.shape)
    ii = np.broadcast_to(np.arange(2)[None, None, None, :, None], Ke.shape)
    kk = np.broadcast_to(np.arange(2)[None, None, None, None, :], Ke.shape)
    rows = (2 * nodes_r + ii).ravel()
    cols = (2 * nodes_c + kk).ravel()
    return sp.csr_matrix((Ke.ravel(), (rows, cols)), shape=(n_dofs, n_dofs))
