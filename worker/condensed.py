"""Condensed (static) tangent of a periodic DEM cell: the linearised contact network.

docs/design.md section 2, "Condensed tangent". No extra DEM runs: the contact network of the current
(relaxed) state is linearised and the disc degrees of freedom are condensed onto F.

Kinematics of a variation. Reduced coordinates s_i and reference branches are held, the cell
follows h = F h_ref, and every disc gets a periodic fluctuation u_i (current configuration) and a
rotation theta_i. A contact c between i and the image n of j (branch l = h (s_j + n - s_i), from
i to j, reference branch L = F^-1 l = h_ref (s_j + n - s_i)) varies by

    dl = dF L + u_j - u_i,                 dL = F^-1 (u_j - u_i).

Contact law linearised exactly as :func:`worker.kernels.contact_forces` integrates it (static
part; damping does not enter a static tangent). With n = l/|l|, t = (-n_y, n_x),
f^c = -f_n n + f_t t (force on i from j), f_n = k_n (r_i + r_j - |l|) and the incremental
tangential spring (scalar f_t carried by the current t):

    df_n = -k_n n.dl
    df_t = k_t (t.dl - a_i dtheta_i - a_j dtheta_j)         sticking, |f_t| < mu f_n
    df_t = s mu df_n,  s = sign(f_t)                         sliding (continued sliding, the
                                                             loading branch; non-symmetric)
    dn = t (t.dl)/|l|,  dt = -n (t.dl)/|l|                   (rotation of the contact frame)
    df^c = -df_n n + df_t t - (t.dl/|l|) (f_n t + f_t n)     (last term: geometric stiffness)

so df^c = K_c dl + R_c (a_i dtheta_i + a_j dtheta_j) with, sticking,
K_c = k_n n(x)n + k_t t(x)t - (f_n/|l|) t(x)t - (f_t/|l|) n(x)t and R_c = -k_t t; sliding,
K_c = k_n n(x)n - s mu k_n t(x)n - (f_n/|l|) t(x)t - (f_t/|l|) n(x)t and R_c = 0. Disc i gets
+df^c, disc j -df^c, both get the torque a df_t + f_t da, with the kernel's lever arms to the
contact point a_i = r_i - delta/2, a_j = r_j - delta/2 (a_i + a_j = |l|) and da = (n.dl)/2.

Stress. P = J sigma F^-T with J sigma = (1/S_ref) sum_c f^c (x) l, hence exactly

    S_ref P = sum_c f^c (x) L^c                                                     (1)

and its variation is

    S_ref dP = sum_c [ df^c (x) L^c + f^c (x) F^-1 (u_j - u_i) ].                    (2)

The "stress terms" of dP/dF are inside (1)-(2): written through sigma, dP = d(J sigma) F^-T +
J sigma d(F^-T) with d(J sigma) = (1/S_ref) sum (df (x) l + f (x) dl) and d(F^-T) = -F^-T dF^T F^-T;
the change of area is the J in J sigma = (1/S_ref) sum f (x) l, and the affine part of f (x) dl,
(1/S_ref) sum f (x) (dF L) F^-T = J sigma F^-T dF^T F^-T, cancels the d(F^-T) term, which leaves (2).
The initial-stress term (the spin identity D : W = W P at F = I for a skew W) comes from the
rotation of the contact frame, -(t.dl/|l|)(f_n t + f_t n) = W f^c for dl = W l, and from the disc
spins; the last term of (2) vanishes at equilibrium (it is -sum_i f_net,i (x) F^-1 u_i) and is kept
for consistency.

Condensation. Unknowns q = (u_i, w_i = r_i theta_i) of the retained discs, equations: the net
force and torque / r_i of each disc (rows), and the four stress components S_ref P_iJ. With
A = d(rows)/d(q, F) (numbers in N/m throughout, thanks to the scaling w = r theta), equilibrium
d(rows_q) = 0 gives dq = -A_qq^-1 A_qF dF and

    D_iJkL = dP_iJ/dF_kL = (A_FF - A_Fq A_qq^-1 A_qF)_{iJ,kL} / S_ref          [N/m],     (3)

docs/design.md's (K_FF - K_Fp K_pp^-1 K_pF)/S_ref with K = -A on the disc rows (same Schur
complement). Index order of F and P: xx, xy, yx, yy (2 k + L, as ``worker.gauss.KL_ORDER``).

Null space removed before the solve: rattlers (discs with fewer than 2 overlapping contacts,
peeled recursively: a dangling spring adds no stiffness), free spins (discs without a sticking
contact, e.g. all at mu = 0 or k_t = 0: rotation and torque equation are dropped together; at
mu = 0 the torque equation is void, for a disc whose contacts all slide its torque rate is left
unbalanced, a limitation of the static picture), rigid translation (one disc pinned; exact, because
every contact adds equal and opposite force rows). Remaining mechanisms (singular values of
A_qq below ``mech_tol`` times its largest) are counted and projected out with a bordered
system; if the load A_qF excites one, ``diagnostics['loaded_mechanism']`` says how much.
"""

from __future__ import annotations

import logging
import math
import warnings

import numpy as np
import scipy.linalg
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from numba import njit

from .state import RVEState

__all__ = ["ContactNetwork", "contact_network", "assemble", "assemble_reference", "condensed_tangent", "SLIDING_MODES"]

log = logging.getLogger(__name__)

SLIDING_MODES = ("slide", "stick")
"""Treatment of contacts at the Coulomb limit: continued sliding (loading branch) or sticking."""

_DENSE_LIMIT = 600  # unknowns up to which mechanisms are counted from a dense SVD (exact, O(m^3))


class ContactNetwork:
    """Force-carrying contacts of a state, as arrays over contacts c (all float64 unless said).

    Attributes
    ----------
    i, j : (C,) int64, discs (i < j as in the pair list).
    l : (C, 2) current branch from i to j [m]; ``L`` (C, 2) reference branch F^-1 l [m].
    dist : (C,) |l| [m]; n, t : (C, 2) unit normal (i to j) and tangent (-n_y, n_x).
    fn, ft : (C,) static normal force k_n delta and tangential force [N/m].
    sliding : (C,) bool, |f_t| at the Coulomb limit (mu f_n); all True when mu = 0.
    """

    def __init__(self, **kw):
        self.__dict__.update(kw)

    @property
    def size(self) -> int:
        return int(self.i.shape[0])


def contact_network(state: RVEState) -> ContactNetwork:
    """Overlapping contacts of ``state`` with their geometry and static forces."""
    p = state.params
    u = state.s[state.pj] + state.pn - state.s[state.pi]
    l = u @ state.h.T
    dist = np.sqrt(np.sum(l * l, axis=1))
    rs = state.radius[state.pi] + state.radius[state.pj]
    act = dist < rs
    l, dist, u = l[act], dist[act], u[act]
    n = l / dist[:, None]
    t = np.stack([-n[:, 1], n[:, 0]], axis=1)
    fn = p.kn * (rs[act] - dist)
    ft = state.pft[act].astype(np.float64)
    cap = p.mu * np.abs(fn)
    if p.mu == 0.0 or p.kt == 0.0:
        sliding = np.ones(act.sum(), dtype=bool)
        ft = np.zeros_like(ft)
    else:
        sliding = np.abs(ft) >= cap * (1.0 - 1e-12)
    L = u @ state.h_ref.T
    return ContactNetwork(
        i=state.pi[act].copy(), j=state.pj[act].copy(), l=l, L=L, dist=dist, n=n, t=t, fn=fn, ft=ft, sliding=sliding
    )


def _contact_matrices(net: ContactNetwork, kn: float, kt: float, mu: float, sliding_mode: str):
    """Per-contact K_c (C,2,2), R_c (C,2), T_c (C,2), r_c (C,): df = K dl + R wsum, df_t = T.dl + r wsum."""
    n, t = net.n, net.t
    nn = np.einsum("ca,cb->cab", n, n)
    tt = np.einsum("ca,cb->cab", t, t)
    nt = np.einsum("ca,cb->cab", n, t)
    geo = -(net.fn / net.dist)[:, None, None] * tt - (net.ft / net.dist)[:, None, None] * nt
    slide = net.sliding if sliding_mode == "slide" else np.zeros_like(net.sliding)
    if mu == 0.0 or kt == 0.0:
        slide = np.ones_like(net.sliding)  # no tangential force at all
    sgn = np.sign(net.ft)
    mu_eff = mu if (mu > 0.0 and kt > 0.0) else 0.0
    # sticking: df_t = k_t (t.dl - wsum); sliding: df_t = s mu (-k_n n.dl)
    T = np.where(slide[:, None], -(sgn * mu_eff * kn)[:, None] * n, kt * t)
    rc = np.where(slide, 0.0, -kt)
    K = kn * nn + np.einsum("ca,cb->cab", t, T) + geo
    R = rc[:, None] * t
    return K, R, T, rc


def _retained(net: ContactNetwork, nd: int, sticking: np.ndarray):
    """Discs kept (>= 2 contacts, peeled recursively), contacts kept, discs whose spin is a dof."""
    keep_c = np.ones(net.size, dtype=bool)
    while True:
        cnt = np.bincount(net.i[keep_c], minlength=nd) + np.bincount(net.j[keep_c], minlength=nd)
        disc = cnt >= 2
        new = keep_c & disc[net.i] & disc[net.j]
        if np.array_equal(new, keep_c):
            break
        keep_c = new
    st = keep_c & sticking
    spin = (np.bincount(net.i[st], minlength=nd) + np.bincount(net.j[st], minlength=nd)) > 0
    return disc, keep_c, spin & disc


def _numbering(disc: np.ndarray, spin: np.ndarray, nd: int):
    """The unknowns: u_x, u_y of every retained disc but the pinned one, then r theta of the
    spinning discs. Returns (pinned disc or -1, spinning discs, idx_u (nd, 2), idx_w (nd,), the
    count m, the disc and the kind (0 u_x, 1 u_y, 2 r theta) of every unknown); -1: no unknown."""
    kept = np.flatnonzero(disc)
    pinned = int(kept[0]) if kept.size else -1
    idx_u = -np.ones((nd, 2), dtype=np.int64)
    movable = kept[kept != pinned]
    idx_u[movable, 0] = 2 * np.arange(movable.size)
    idx_u[movable, 1] = 2 * np.arange(movable.size) + 1
    nu = 2 * movable.size
    spinning = np.flatnonzero(spin)
    idx_w = -np.ones(nd, dtype=np.int64)
    idx_w[spinning] = nu + np.arange(spinning.size)
    m = nu + spinning.size
    dof_disc = np.concatenate([np.repeat(movable, 2), spinning]).astype(np.int64)
    dof_kind = np.concatenate([np.tile([0, 1], movable.size), np.full(spinning.size, 2)]).astype(np.int64)
    return pinned, spinning, idx_u, idx_w, m, dof_disc, dof_kind


@njit(cache=True, nogil=True)
def _assemble_kernel(ci, cj, n, t, L, fn, ft, dist, ri, rj, slide, kn, kt, mu_eff, idx_u, idx_w, Finv, m):
    """Per-contact blocks of the linearised network and their assembly (the einsum chain of
    :func:`assemble_reference`, contact by contact): COO triplets of A_qq, dense A_qF (m, 4),
    A_Fq (4, m) and A_FF (4, 4). Unknowns with index -1 (pinned, rattlers, free spins) are
    skipped."""
    C = ci.shape[0]
    rows = np.empty(36 * C, dtype=np.int64)
    cols = np.empty(36 * C, dtype=np.int64)
    vals = np.empty(36 * C)
    A_qF = np.zeros((m, 4))
    A_Fq = np.zeros((4, m))
    A_FF = np.zeros((4, 4))
    Bm = np.zeros((2, 6))
    Bm[0, 0] = -1.0
    Bm[1, 1] = -1.0
    Bm[0, 2] = 1.0
    Bm[1, 3] = 1.0
    K = np.zeros((2, 2))
    T = np.zeros(2)
    dfdx = np.zeros((2, 6))
    dtdx = np.zeros(6)
    ndlx = np.zeros(6)
    G = np.zeros((2, 4))
    dfdF = np.zeros((2, 4))
    dtdF = np.zeros(4)
    ndlF = np.zeros(4)
    e = np.zeros(6)
    e2 = np.zeros(6)
    loc = np.zeros((6, 6))
    locF = np.zeros((6, 4))
    FinvB = np.zeros((2, 6))
    for a in range(2):
        for k in range(6):
            FinvB[a, k] = Finv[a, 0] * Bm[0, k] + Finv[a, 1] * Bm[1, k]
    gidx = np.zeros(6, dtype=np.int64)
    nz = 0
    for c in range(C):
        nx, ny = n[c, 0], n[c, 1]
        tx, ty = t[c, 0], t[c, 1]
        sg = 1.0 if ft[c] > 0.0 else (-1.0 if ft[c] < 0.0 else 0.0)
        if slide[c]:
            T[0] = -(sg * mu_eff * kn) * nx
            T[1] = -(sg * mu_eff * kn) * ny
            rc = 0.0
        else:
            T[0] = kt * tx
            T[1] = kt * ty
            rc = -kt
        gf = fn[c] / dist[c]
        gt = ft[c] / dist[c]
        nv = (nx, ny)
        tv = (tx, ty)
        for a in range(2):
            for b in range(2):
                K[a, b] = kn * nv[a] * nv[b] + tv[a] * T[b] - gf * tv[a] * tv[b] - gt * nv[a] * tv[b]
        half = 0.5 * (ri[c] + rj[c] - dist[c])
        for k in range(6):
            e[k] = 0.0
            e2[k] = 0.0
        e[4] = (ri[c] - half) / ri[c]
        e[5] = (rj[c] - half) / rj[c]
        e2[4] = ft[c] / (2.0 * ri[c])
        e2[5] = ft[c] / (2.0 * rj[c])
        for k in range(6):
            for a in range(2):
                dfdx[a, k] = K[a, 0] * Bm[0, k] + K[a, 1] * Bm[1, k] + rc * tv[a] * e[k]
            dtdx[k] = T[0] * Bm[0, k] + T[1] * Bm[1, k] + rc * e[k]
            ndlx[k] = nx * Bm[0, k] + ny * Bm[1, k]
        G[0, 0] = L[c, 0]
        G[0, 1] = L[c, 1]
        G[1, 2] = L[c, 0]
        G[1, 3] = L[c, 1]
        for k in range(4):
            for a in range(2):
                dfdF[a, k] = K[a, 0] * G[0, k] + K[a, 1] * G[1, k]
            dtdF[k] = T[0] * G[0, k] + T[1] * G[1, k]
            ndlF[k] = nx * G[0, k] + ny * G[1, k]
        # rows: +df on i (0, 1), -df on j (2, 3), torque / r on i, j (4, 5)
        for k in range(6):
            loc[0, k] = dfdx[0, k] + e[0] * dtdx[k] + e2[0] * ndlx[k]
            loc[1, k] = dfdx[1, k] + e[1] * dtdx[k] + e2[1] * ndlx[k]
            loc[2, k] = -dfdx[0, k] + e[2] * dtdx[k] + e2[2] * ndlx[k]
            loc[3, k] = -dfdx[1, k] + e[3] * dtdx[k] + e2[3] * ndlx[k]
            loc[4, k] = e[4] * dtdx[k] + e2[4] * ndlx[k]
            loc[5, k] = e[5] * dtdx[k] + e2[5] * ndlx[k]
        for k in range(4):
            locF[0, k] = dfdF[0, k] + e[0] * dtdF[k] + e2[0] * ndlF[k]
            locF[1, k] = dfdF[1, k] + e[1] * dtdF[k] + e2[1] * ndlF[k]
            locF[2, k] = -dfdF[0, k] + e[2] * dtdF[k] + e2[2] * ndlF[k]
            locF[3, k] = -dfdF[1, k] + e[3] * dtdF[k] + e2[3] * ndlF[k]
            locF[4, k] = e[4] * dtdF[k] + e2[4] * ndlF[k]
            locF[5, k] = e[5] * dtdF[k] + e2[5] * ndlF[k]
        i = ci[c]
        j = cj[c]
        gidx[0] = idx_u[i, 0]
        gidx[1] = idx_u[i, 1]
        gidx[2] = idx_u[j, 0]
        gidx[3] = idx_u[j, 1]
        gidx[4] = idx_w[i]
        gidx[5] = idx_w[j]
        f0 = -fn[c] * nx + ft[c] * tx
        f1 = -fn[c] * ny + ft[c] * ty
        fv = (f0, f1)
        for r in range(6):
            if gidx[r] < 0:
                continue
            for k in range(6):
                if gidx[k] >= 0:
                    rows[nz] = gidx[r]
                    cols[nz] = gidx[k]
                    vals[nz] = loc[r, k]
                    nz += 1
            for k in range(4):
                A_qF[gidx[r], k] += locF[r, k]
        # stress rows iJ = 2 i + J: df_i L_J + f_i (F^-1 (u_j - u_i))_J
        for a in range(2):
            for J in range(2):
                for k in range(6):
                    if gidx[k] >= 0:
                        A_Fq[2 * a + J, gidx[k]] += dfdx[a, k] * L[c, J] + fv[a] * FinvB[J, k]
                for k in range(4):
                    A_FF[2 * a + J, k] += dfdF[a, k] * L[c, J]
    return rows[:nz], cols[:nz], vals[:nz], A_qF, A_Fq, A_FF


def assemble(state: RVEState, *, sliding: str = "slide"):
    """Sparse Jacobian blocks of the linearised network (module docstring, eq. 2-3).

    Returns
    -------
    A_qq : scipy.sparse.csc_matrix (m, m); A_qF : (m, 4); A_Fq : (4, m); A_FF : (4, 4)
        d(net force, torque / r of retained discs; S_ref P) / d(u, r theta; F) [N/m].
    info : dict
        ``dof_disc`` (m,) disc of each unknown, ``dof_kind`` (m,) 0 u_x, 1 u_y, 2 r theta,
        counts of rattlers, free spins, contacts, sliding contacts, the network itself.
    """
    if sliding not in SLIDING_MODES:
        raise ValueError(f"sliding: must be one of {SLIDING_MODES}, got {sliding!r}")
    p = state.params
    nd = state.n
    net = contact_network(state)
    kn, kt, mu = p.kn, p.kt, p.mu
    slide_eff = (
        np.ones(net.size, dtype=bool)
        if (mu == 0.0 or kt == 0.0)
        else (net.sliding.copy() if sliding == "slide" else np.zeros(net.size, dtype=bool))
    )
    disc, keep_c, spin = _retained(net, nd, ~slide_eff)
    Finv = np.linalg.inv(state.F)

    pinned, spinning, idx_u, idx_w, m, dof_disc, dof_kind = _numbering(disc, spin, nd)

    c = np.flatnonzero(keep_c)
    i, j = net.i[c], net.j[c]
    mu_eff = mu if (mu > 0.0 and kt > 0.0) else 0.0
    ri, rj = state.radius[i], state.radius[j]
    rows, cols, vals, A_qF, A_Fq, A_FF = _assemble_kernel(
        i,
        j,
        np.ascontiguousarray(net.n[c]),
        np.ascontiguousarray(net.t[c]),
        np.ascontiguousarray(net.L[c]),
        net.fn[c],
        net.ft[c],
        net.dist[c],
        ri,
        rj,
        slide_eff[c],
        float(kn),
        float(kt),
        float(mu_eff),
        idx_u,
        idx_w,
        np.ascontiguousarray(Finv),
        int(m),
    )
    A_qq = sp.coo_matrix((vals, (rows, cols)), shape=(m, m)).tocsc()
    info = {
        "dof_disc": dof_disc,
        "dof_kind": dof_kind,
        "network": net,
        "contacts": int(net.size),
        "contacts_used": int(c.size),
        "sliding_contacts": int(np.sum(net.sliding & keep_c)) if (mu > 0.0 and kt > 0.0) else 0,
        "rattlers": int(nd - disc.sum()),
        "free_spins": int(disc.sum() - spinning.size),
        "pinned_disc": pinned,
        "unknowns": int(m),
    }
    return A_qq, A_qF, A_Fq, A_FF, info


def assemble_reference(state: RVEState, *, sliding: str = "slide"):
    """:func:`assemble` written with numpy per-contact blocks and einsum: the slow, obvious
    reference of the compiled assembly (tests compare the two).

    Returns
    -------
    A_qq : scipy.sparse.csc_matrix (m, m); A_qF : (m, 4); A_Fq : (4, m); A_FF : (4, 4)
        d(net force, torque / r of retained discs; S_ref P) / d(u, r theta; F) [N/m].
    info : dict
        ``dof_disc`` (m,) disc of each unknown, ``dof_kind`` (m,) 0 u_x, 1 u_y, 2 r theta,
        counts of rattlers, free spins, contacts, sliding contacts, the network itself.
    """
    if sliding not in SLIDING_MODES:
        raise ValueError(f"sliding: must be one of {SLIDING_MODES}, got {sliding!r}")
    p = state.params
    nd = state.n
    net = contact_network(state)
    kn, kt, mu = p.kn, p.kt, p.mu
    K, R, T, rc = _contact_matrices(net, kn, kt, mu, sliding)
    slide_eff = rc == 0.0
    disc, keep_c, spin = _retained(net, nd, ~slide_eff)
    Finv = np.linalg.inv(state.F)

    pinned, spinning, idx_u, idx_w, m, dof_disc, dof_kind = _numbering(disc, spin, nd)

    c = np.flatnonzero(keep_c)
    i, j = net.i[c], net.j[c]
    Kc, Rc, Tc, rcc, L, f = (
        K[c],
        R[c],
        T[c],
        rc[c],
        net.L[c],
        (-net.fn[c, None] * net.n[c] + net.ft[c, None] * net.t[c]),
    )
    C = c.size
    # local unknowns per contact: u_i (2), u_j (2), w_i, w_j ; local rows: f_i (2), f_j (2), m_i, m_j
    Bm = np.zeros((2, 6))
    Bm[:, 0:2] = -np.eye(2)
    Bm[:, 2:4] = np.eye(2)
    Om = np.zeros((6, 2))
    Om[0:2] = np.eye(2)
    Om[2:4] = -np.eye(2)
    # lever arms to the contact point a = r - delta/2 (as the kernel); unknowns w = r theta, torque
    # rows divided by r: wsum = (a_i/r_i) w_i + (a_j/r_j) w_j, torque_i / r_i = (a_i/r_i) f_t, and
    # d a_i = d a_j = (n . dl) / 2 adds f_t (n . dl) / (2 r) to both torque rows
    ri, rj = state.radius[i], state.radius[j]
    half = 0.5 * (ri + rj - net.dist[c])
    bw = np.zeros((C, 6))
    bw[:, 4] = (ri - half) / ri
    bw[:, 5] = (rj - half) / rj
    e = bw
    e2 = np.zeros((C, 6))
    e2[:, 4] = net.ft[c] / (2.0 * ri)
    e2[:, 5] = net.ft[c] / (2.0 * rj)
    nc_ = net.n[c]
    dfdx = np.einsum("cab,bk->cak", Kc, Bm) + Rc[:, :, None] * bw[:, None, :]  # (C,2,6)
    dtdx = np.einsum("cb,bk->ck", Tc, Bm) + rcc[:, None] * bw  # (C,6)
    ndl_x = np.einsum("ca,ak->ck", nc_, Bm)  # (C,6)
    loc_qq = (
        np.einsum("ra,cak->crk", Om, dfdx) + e[:, :, None] * dtdx[:, None, :] + e2[:, :, None] * ndl_x[:, None, :]
    )  # (C,6,6)
    # G_c: dl = G dF_vec, G[a, 2k+L] = delta_ak L_L
    G = np.zeros((C, 2, 4))
    G[:, 0, 0] = L[:, 0]
    G[:, 0, 1] = L[:, 1]
    G[:, 1, 2] = L[:, 0]
    G[:, 1, 3] = L[:, 1]
    dfdF = np.einsum("cab,cbk->cak", Kc, G)  # (C,2,4)
    dtdF = np.einsum("cb,cbk->ck", Tc, G)  # (C,4)
    ndl_F = np.einsum("ca,cak->ck", nc_, G)  # (C,4)
    loc_qF = (
        np.einsum("ra,cak->crk", Om, dfdF) + e[:, :, None] * dtdF[:, None, :] + e2[:, :, None] * ndl_F[:, None, :]
    )  # (C,6,4)
    # stress rows iJ = 2 i + J: df_i L_J + f_i (F^-1 (u_j - u_i))_J
    FinvB = Finv @ Bm  # (2,6)
    loc_Fq = (np.einsum("cik,cJ->ciJk", dfdx, L) + np.einsum("ci,Jk->ciJk", f, FinvB)).reshape(C, 4, 6)
    A_FF = np.einsum("cik,cJ->iJk", dfdF, L).reshape(4, 4)

    gidx = np.stack([idx_u[i, 0], idx_u[i, 1], idx_u[j, 0], idx_u[j, 1], idx_w[i], idx_w[j]], axis=1)  # (C,6)
    ok = gidx >= 0
    rr = np.broadcast_to(gidx[:, :, None], (C, 6, 6))
    cc = np.broadcast_to(gidx[:, None, :], (C, 6, 6))
    mk = ok[:, :, None] & ok[:, None, :]
    A_qq = sp.coo_matrix((loc_qq[mk], (rr[mk], cc[mk])), shape=(m, m)).tocsc()
    rq = np.broadcast_to(gidx[:, :, None], (C, 6, 4))
    cF = np.broadcast_to(np.arange(4)[None, None, :], (C, 6, 4))
    mq = np.broadcast_to(ok[:, :, None], (C, 6, 4))
    A_qF = sp.coo_matrix((loc_qF[mq], (rq[mq], cF[mq])), shape=(m, 4)).toarray()
    rF = np.broadcast_to(np.arange(4)[None, :, None], (C, 4, 6))
    cq = np.broadcast_to(gidx[:, None, :], (C, 4, 6))
    mF = np.broadcast_to(ok[:, None, :], (C, 4, 6))
    A_Fq = sp.coo_matrix((loc_Fq[mF], (rF[mF], cq[mF])), shape=(4, m)).toarray()

    info = {
        "dof_disc": dof_disc,
        "dof_kind": dof_kind,
        "network": net,
        "contacts": int(net.size),
        "contacts_used": int(C),
        "sliding_contacts": int(np.sum(net.sliding & keep_c)) if (mu > 0.0 and kt > 0.0) else 0,
        "rattlers": int(nd - disc.sum()),
        "free_spins": int(disc.sum() - spinning.size),
        "pinned_disc": pinned,
        "unknowns": int(m),
    }
    return A_qq, A_qF, A_Fq, A_FF, info


def _mechanisms(A_qq, mech_tol: float, scale: float, dense_limit: int):
    """Null vectors V (m, k) of A_qq (right singular vectors below mech_tol * scale) and diagnostics."""
    m = A_qq.shape[0]
    out = {"method": None, "sigma_min": None, "sigma_max": None}
    if m == 0:
        return np.zeros((0, 0)), out
    if m <= dense_limit:
        Ad = A_qq.toarray()
        _, s, vt = scipy.linalg.svd(Ad)
        small = s < mech_tol * scale
        out.update(
            method="dense-svd",
            sigma_min=float(s[-1]),
            sigma_max=float(s[0]),
            condition=float(s[0] / s[-1]) if s[-1] > 0 else math.inf,
        )
        # stiffness K = -A (A: d force / d displacement); unstable modes: negative eigenvalues of sym(K)
        ev = scipy.linalg.eigvalsh(-0.5 * (Ad + Ad.T))
        out["negative_modes"] = int(np.sum(ev < -mech_tol * scale))
        out["min_eig_sym"] = float(ev[0])
        return vt[small].T.copy(), out
    # large systems: a few singular values nearest to zero (shift-invert on A^T A would square
    # the condition number; eigs of A with a tiny negative shift is enough to see mechanisms)
    out["method"] = "sparse-eigs"
    shift = -1e-6 * scale
    k = min(8, m - 2)
    V = np.zeros((m, 0))
    try:
        # a fixed start vector: ARPACK's default is random, which made D differ between calls
        v0 = np.full(m, 1.0 / math.sqrt(m))
        vals, vecs = spla.eigs(A_qq, k=k, sigma=shift, which="LM", v0=v0)
        small = np.abs(vals) < mech_tol * scale
        out["min_abs_eig"] = float(np.min(np.abs(vals)))
        V = np.real(vecs[:, small])
        if V.size:
            V, _ = np.linalg.qr(V)
    except Exception as exc:  # noqa: BLE001 - ARPACK failures only mean "no estimate"
        log.warning("condensed tangent: mechanism search failed (%s)", exc)
        out["error"] = str(exc)
    try:
        # the k eigenvalues of sym(K) = -sym(A) nearest 0: negative ones are unstable modes (a lower
        # bound of their number; unstable modes of a packing are soft, so they sit near 0)
        ev = spla.eigsh(
            -0.5 * (A_qq + A_qq.T).tocsc(),
            k=k,
            sigma=shift,
            which="LM",
            return_eigenvectors=False,
            v0=np.full(m, 1.0 / math.sqrt(m)),
        )
        out["negative_modes"] = int(np.sum(ev < -mech_tol * scale))
        out["min_eig_sym"] = float(np.min(ev))
    except Exception as exc:  # noqa: BLE001
        log.warning("condensed tangent: unstable-mode search failed (%s)", exc)
    return V, out


# |D| beyond this many k_n means the plain solve met a (near-)mechanism: the fast path gives up
_FAST_D_BOUND = 50.0
_FAST_RESIDUAL = 1e-8
_FAST_PIVOT = 1e-9


def _fast_schur(A_qq, A_qF, A_Fq, A_FF, S_ref: float, kn: float):
    """D from one sparse LU solve, without the mechanism search (which costs 5-10 times the
    solve): None when the factorisation fails, a pivot is below _FAST_PIVOT k_n (the mechanism
    tolerance's scale), the solution is not finite, its relative residual exceeds _FAST_RESIDUAL
    or |D| exceeds _FAST_D_BOUND k_n (a floppy mode excited); the caller then takes the full path."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            lu = spla.splu(A_qq)
            X = lu.solve(A_qF)
    except (RuntimeError, Warning):
        return None
    if not np.all(np.isfinite(X)):
        return None
    # a pivot at the mechanism tolerance's scale: a (near-)floppy mode the full path projects out
    if np.min(np.abs(lu.U.diagonal())) < _FAST_PIVOT * kn:
        return None
    nb = np.linalg.norm(A_qF)
    if nb > 0 and np.linalg.norm(A_qq @ X - A_qF) > _FAST_RESIDUAL * nb:
        return None
    D = ((A_FF - A_Fq @ X) / S_ref).reshape(2, 2, 2, 2)
    if not np.all(np.isfinite(D)) or np.max(np.abs(D)) > _FAST_D_BOUND * kn:
        return None
    return D


def condensed_tangent(
    state: RVEState,
    *,
    report: bool = False,
    sliding: str = "slide",
    mech_tol: float = 1e-9,
    dense_limit: int = _DENSE_LIMIT,
):
    """Static tangent D = dP/dF of the linearised contact network, (2, 2, 2, 2) [N/m].

    D_iJkL = (A_FF - A_Fq A_qq^-1 A_qF)_{iJ,kL} / S_ref, from S_ref P = sum_c f^c (x) F^-1 l^c
    (module docstring, eq. 1-3; the change of area and of F^-T in P = J sigma F^-T are inside
    that expression). Valid in the elastic regime of the current contact network (no contact
    opens or closes); sliding contacts follow df_t = sign(f_t) mu df_n (``sliding="slide"``,
    default) or are treated as sticking (``sliding="stick"``).

    Without ``report`` the mechanism search is skipped when one sparse LU solve passes its checks
    (no pivot below 1e-9 k_n, finite, residual below 1e-8, |D| below 50 k_n: :func:`_fast_schur`);
    the search is 5-10 times the
    solve's cost. With ``report``, or when the fast solve fails, mechanisms are searched and
    projected out as described below.

    Parameters
    ----------
    state : RVEState
        A relaxed state (the tangent assumes equilibrium; R is not checked here).
    report : bool
        Also return a diagnostics dict.
    sliding : {"slide", "stick"}
    mech_tol : float
        Singular values of A_qq below ``mech_tol * k_n`` count as mechanisms.
    dense_limit : int
        Unknowns up to which mechanisms and the condition number come from a dense SVD;
        beyond it, sparse eigenvalues near 0 and a 1-norm condition estimate.

    Returns
    -------
    D : (2, 2, 2, 2) float64, D[i, J, k, L] = dP_iJ / dF_kL [N/m]
    diagnostics : dict, only with ``report=True``: ``mechanisms`` (remaining after the removals),
        ``rattlers`` (discs removed), ``free_spins`` (rotations removed), ``sliding_contacts``,
        ``contacts``, ``contacts_used``, ``unknowns``, ``condition`` (estimate of cond(A_qq)),
        ``negative_modes`` and ``min_eig_sym`` (negative eigenvalues and the smallest eigenvalue
        [N/m] of the symmetric part of the stiffness K = -A_qq: unstable modes of the network,
        e.g. the buckling of a compressed chain; all of them on the dense path, among the 8
        nearest 0 on the sparse path), ``loaded_mechanism`` (|V^T A_qF| / |A_qF|), ``solver``.
    """
    if not isinstance(state, RVEState):
        raise ValueError(f"state: must be an RVEState, got {type(state).__name__}")
    A_qq, A_qF, A_Fq, A_FF, info = assemble(state, sliding=sliding)
    p = state.params
    S_ref = float(abs(np.linalg.det(state.h_ref)))
    m = A_qq.shape[0]
    if not report and m > 0:
        D = _fast_schur(A_qq, A_qF, A_Fq, A_FF, S_ref, p.kn)
        if D is not None:
            return D
        log.debug("condensed tangent: the plain LU solve failed its checks: searching mechanisms")
    V, mech = _mechanisms(A_qq, mech_tol, p.kn, dense_limit)
    k = V.shape[1] if V.ndim == 2 else 0
    loaded = 0.0
    if m == 0:
        X = np.zeros((0, 4))
        solver = "none"
    elif k == 0:
        lu = spla.splu(A_qq)
        X = lu.solve(A_qF)
        solver = "splu"
        if report and mech.get("condition") is None:
            # 1-norm condition estimate with the LU solves
            inv = spla.LinearOperator(
                (m, m), matvec=lu.solve, rmatvec=lambda b: lu.solve(b, trans="T"), dtype=np.float64
            )
            try:
                mech["condition"] = float(spla.onenormest(inv) * spla.norm(A_qq, 1))
            except Exception:  # noqa: BLE001
                mech["condition"] = None
    else:
        # bordered system [[A, V], [V^T, 0]] [x; lam] = [b; 0]: x has no mechanism component
        Vs = sp.csc_matrix(V)
        Ab = sp.bmat([[A_qq, Vs], [Vs.T, None]], format="csc")
        rhs = np.vstack([A_qF, np.zeros((k, 4))])
        X = spla.splu(Ab).solve(rhs)[:m]
        nb = np.linalg.norm(A_qF)
        loaded = float(np.linalg.norm(V.T @ A_qF) / nb) if nb > 0 else 0.0
        solver = "bordered-splu"
        if loaded > 1e-6:
            log.warning("condensed tangent: the load excites %d mechanism(s) (relative %.3g)", k, loaded)
    schur = A_FF - A_Fq @ X
    D = (schur / S_ref).reshape(2, 2, 2, 2)
    if not report:
        return D
    diag = {
        "mechanisms": int(k),
        "rattlers": info["rattlers"],
        "free_spins": info["free_spins"],
        "sliding_contacts": info["sliding_contacts"],
        "contacts": info["contacts"],
        "contacts_used": info["contacts_used"],
        "unknowns": info["unknowns"],
        "condition": mech.get("condition"),
        "negative_modes": mech.get("negative_modes"),
        "min_eig_sym": mech.get("min_eig_sym"),
        "loaded_mechanism": loaded,
        "solver": solver,
        "mechanism_method": mech.get("method"),
        "sliding_mode": sliding,
    }
    return D, diag
