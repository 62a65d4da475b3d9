"""Prescribed displacements and linear ties, eliminated by a transformation u = T a + g(lambda).

Constraints of two kinds act on the nodal displacement dofs u (dof 2 n + i):

- prescribed: u_d = g_d(lambda), lambda in [0, 1] the load factor (symmetry lines are g = 0);
- ties (linear multipoint constraints of the two-dof kind): u_s = c u_m, e.g. periodic ties
  u(W, Y) = u(0, Y) or a tied edge (all top nodes share u_y).

Ties are merged with a weighted union-find: every dof is u_i = w_i u_r(i) for the root r(i) of its
class. A class holding a prescribed dof is prescribed as a whole (conflicting prescriptions are
refused); every other class is one independent unknown a_c. Hence

    u = T a + g(lambda),   T_ic = w_i for the free class c of dof i,

and the reduced Newton system is (T^T K T) da = -T^T R. Reactions (the forces the constraints
exert) are R = f_int - f_ext on the constrained dofs.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
import scipy.sparse as sp

__all__ = ["Constraints", "build_constraints"]

_CHECK_LAMBDAS = (0.37, 1.0)


@dataclass(frozen=True)
class Constraints:
    """Elimination of constrained dofs.

    Attributes
    ----------
    T : scipy.sparse.csr_matrix, (n_dofs, n_free)
        Map from the independent unknowns to the dofs.
    n_dofs, n_free : int
    source : (n_dofs,) int64
        Index into the prescribed-values vector driving the dof, or -1 if not prescribed.
    factor : (n_dofs,) float64
        u_i = factor_i g_source(i)(lambda) for prescribed dofs.
    constrained : (n_dofs,) bool
        True where the dof is prescribed or a tie's slave (not an independent unknown).
    values : Callable[[float], ndarray]
        lambda -> prescribed values (n_prescribed,) [m].
    """

    T: sp.csr_matrix
    n_dofs: int
    n_free: int
    source: np.ndarray
    factor: np.ndarray
    constrained: np.ndarray
    values: Callable[[float], np.ndarray]

    def g(self, lam: float) -> np.ndarray:
        """Prescribed part of the displacement at load factor lam, (n_dofs,) [m]."""
        out = np.zeros(self.n_dofs)
        m = self.source >= 0
        if m.any():
            out[m] = self.factor[m] * np.asarray(self.values(lam), dtype=np.float64)[self.source[m]]
        return out

    def expand(self, a: np.ndarray, lam: float) -> np.ndarray:
        """u = T a + g(lam), (n_dofs,) [m]."""
        return self.T @ a + self.g(lam)

    def reduce(self, r: np.ndarray) -> np.ndarray:
        """T^T r, (n_free,)."""
        return self.T.T @ r

    def project(self, K: sp.spmatrix) -> sp.csc_matrix:
        """T^T K T, (n_free, n_free)."""
        return (self.T.T @ K @ self.T).tocsc()


def build_constraints(
    n_dofs: int,
    prescribed_dofs: np.ndarray,
    values: Callable[[float], np.ndarray],
    ties: np.ndarray | None = None,
    tie_coefs: np.ndarray | None = None,
) -> Constraints:
    """Resolve prescribed dofs and ties into a transformation.

    Parameters
    ----------
    n_dofs : int
    prescribed_dofs : (n_p,) int
        Prescribed dofs; a dof may appear several times if its values agree.
    values : callable
        lambda -> (n_p,) prescribed values [m], lambda in [0, 1].
    ties : (n_t, 2) int, optional
        Pairs (slave, master): u_slave = coef u_master.
    tie_coefs : (n_t,) float, optional
        Tie coefficients, default 1.

    Returns
    -------
    Constraints

    Raises
    ------
    ValueError
        On dofs out of range, contradicting ties or contradicting prescriptions.
    """
    prescribed_dofs = np.asarray(prescribed_dofs, dtype=np.int64).ravel()
    ties = np.zeros((0, 2), dtype=np.int64) if ties is None else np.asarray(ties, dtype=np.int64).reshape(-1, 2)
    coefs = np.ones(len(ties)) if tie_coefs is None else np.asarray(tie_coefs, dtype=np.float64).ravel()
    if len(coefs) != len(ties):
        raise ValueError("tie_coefs must have one entry per tie")
    for name, arr in (("prescribed_dofs", prescribed_dofs), ("ties", ties)):
        if arr.size and (arr.min() < 0 or arr.max() >= n_dofs):
            raise ValueError(f"{name} must lie in [0, {n_dofs}), got [{arr.min()}, {arr.max()}]")
    if np.any(coefs == 0.0):
        raise ValueError("tie coefficients must be non-zero (use a prescribed dof instead)")

    parent = np.arange(n_dofs)
    w = np.ones(n_dofs)

    def find(i: int) -> tuple[int, float]:
        # u_i = W u_root; iterative with path compression
        path = []
        while parent[i] != i:
            path.append(i)
            i = parent[i]
        root, acc = i, 1.0
        for j in reversed(path):
            acc *= w[j]
            w[j] = acc
            parent[j] = root
        return root, (w[path[0]] if path else 1.0)

    for (s, m), c in zip(ties, coefs):
        rs, ws = find(int(s))
        rm, wm = find(int(m))
        if rs == rm:
            if not np.isclose(ws, c * wm, rtol=1e-12, atol=0.0):
                raise ValueError(f"tie u[{s}] = {c} u[{m}] contradicts earlier ties")
            continue
        parent[rs] = rm
        w[rs] = c * wm / ws

    roots = np.empty(n_dofs, dtype=np.int64)
    W = np.empty(n_dofs)
    for i in range(n_dofs):
        roots[i], W[i] = find(i)

    # A class is prescribed by the first prescribed dof met; the others must agree.
    root_src = {}
    samples = {lam: np.asarray(values(lam), dtype=np.float64) for lam in _CHECK_LAMBDAS}
    for n in samples.values():
        if n.shape != prescribed_dofs.shape:
            raise ValueError(f"values(lambda) must return {prescribed_dofs.size} values, got {n.shape}")
    for q, d in enumerate(prescribed_dofs):
        r = int(roots[d])
        f = 1.0 / W[d]  # u_root = g_q / W_d
        if r in root_src:
            q0, f0 = root_src[r]
            for lam, v in samples.items():
                if not np.isclose(f * v[q], f0 * v[q0], rtol=1e-12, atol=1e-15):
                    raise ValueError(
                        f"dof {d} is prescribed twice (directly or through ties) with different values "
                        f"at load factor {lam}: {f * v[q]} vs {f0 * v[q0]} [m]"
                    )
        else:
            root_src[r] = (q, f)

    source = np.full(n_dofs, -1, dtype=np.int64)
    factor = np.zeros(n_dofs)
    col_of_root = {}
    rows, cols, data = [], [], []
    for i in range(n_dofs):
        r = int(roots[i])
        if r in root_src:
            q, f = root_src[r]
            source[i] = q
            factor[i] = W[i] * f
        else:
            c = col_of_root.setdefault(r, len(col_of_root))
            rows.append(i)
            cols.append(c)
            data.append(W[i])
    n_free = len(col_of_root)
    T = sp.csr_matrix(
        (np.asarray(data, dtype=np.float64), (np.asarray(rows, dtype=np.int64), np.asarray(cols, dtype=np.int64))),
        shape=(n_dofs, n_free),
    )
    constrained = np.ones(n_dofs, dtype=bool)
    # the independent unknown of a free class is its root's value
    for r in col_of_root:
        constrained[r] = False
    return Constraints(
        T=T, n_dofs=n_dofs, n_free=n_free, source=source, factor=factor, constrained=constrained, values=values
    )
