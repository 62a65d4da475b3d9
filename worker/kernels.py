"""Compiled kernels of the periodic 2D DEM (numba, ``cache=True``, float64/int64 only).

Kinematics (docs/design.md section 1). The cell matrix ``h`` (2x2, columns = cell vectors) maps
reduced coordinates to positions, x_i = h s_i. The deformation gradient of the cell is
F = h h_ref^-1. Velocities split into the affine field L x (L = dh/dt h^-1) and the fluctuation
v~_i = h ds_i/dt, which is what is integrated:

    m_i dv~_i/dt = f_i,        I_i dw_i/dt = t_i,        ds_i/dt = h^-1 v~_i,

so a change of the drive rate gives no kick to the discs. A contact between i and the image of
j shifted by the integer vector n has branch l = h (s_j + n - s_i) (from i to j) and relative
velocity of j's contact point with respect to i's

    v_rel = v~_j - v~_i + dh/dt (s_j + n - s_i) - (w_i a_i + w_j a_j) t,   t = (-n_y, n_x),

with the lever arms a = r - d/2 to the contact point (d the overlap).

Contact law (Cundall & Strack; paper section 3): overlap d = r_i + r_j - |l| > 0,
f_n = k_n d - eta_n (v_rel . n) with eta_n = 2 zeta sqrt(m_eff k_n) (optionally clipped at 0);
incremental tangential spring f_t += k_t (v_rel . t) dt, capped |f_t| <= mu max(f_n, 0) (a contact
under net tension, the dashpot pulling with the attractive option, carries no friction). The force on
i from j is f^c = -f_n n + f_t t; the torques on both discs are a f_t with the lever arms to the
contact point a_i = r_i - d/2, a_j = r_j - d/2 (a_i + a_j = |l|, as LAMMPS), which also enter the
spin part of v_rel: - (w_i a_i + w_j a_j) t.

Love stress (paper eq. 2.1): sigma_ab = (1/S) sum_c f^c_a l^c_b, each contact once, S = det h:
tension positive, so a compressed packing has negative diagonal.

Integrators: Gear's 4-value predictor-corrector for second-order equations (Allen & Tildesley,
appendix E; corrector coefficients 1/6, 5/6, 1, 1/3) and velocity Verlet. Both carry the
fluctuation velocity v, the acceleration a and (Gear) its time derivative b, so the state does
not depend on the time step. Relaxations run either with that integrator at its fixed step
(:func:`advance`, optionally with local damping) or with FIRE 2.0 and its adaptive step
(:func:`fire_relax`); both share the cell update, the neighbour-list check and the contact law.

Kernels compile with ``error_model="numpy"`` (a division by zero gives inf or NaN, caught by the
finiteness check, instead of a Python exception and its branch in every division): same bits.

Neighbour list: Verlet list of pairs (i < j, image n) closer than r_i + r_j + skin, built with
cell lists in reduced coordinates, sorted by (i, j) so the contact order is fixed; tangential
history is carried across rebuilds by key (i, j, n). Discs are wrapped into [0, 1) only at a
rebuild, and the image vectors of the old list are updated with the wrap so keys stay valid. At
a rebuild a sheared cell is reduced (Lagrange-Gauss lattice reduction, a Lees-Edwards style flip):
h' = h M with M unimodular, s' = M^-1 s, n' = M^-1 n, h_ref' = h_ref M; F is unchanged.

Control of the cell, per component c of F (order xx, xy, yx, yy): mode 0 prescribed (linear in
time from F_start to F_end over the drive), mode 1 servo-controlled to a target Cauchy stress
component (PI: e = (sigma_target - sigma_c) / sigma0, dF_c/dt = g (e + int e dt/t_I / T_i) / t_I,
capped; the integral ``sint`` is part of the state), mode 2 (xx only)
isochoric F_xx = 1 / F_yy.
"""

from __future__ import annotations

import numpy as np
from numba import njit

GEAR = 0
VERLET = 1

# Gear corrector coefficients for a second-order equation, 4 values (Allen & Tildesley, E.2).
_C0 = 1.0 / 6.0
_C1 = 5.0 / 6.0
_C3 = 1.0 / 3.0


@njit(cache=True, nogil=True)
def _perp_widths(h):
    area = abs(h[0, 0] * h[1, 1] - h[0, 1] * h[1, 0])
    l1 = np.sqrt(h[0, 0] ** 2 + h[1, 0] ** 2)
    l2 = np.sqrt(h[0, 1] ** 2 + h[1, 1] ** 2)
    # width across the planes s1 = const is area / |a2|, across s2 = const is area / |a1|
    return area / l2, area / l1


@njit(cache=True, nogil=True)
def _inv2(h, out):
    det = h[0, 0] * h[1, 1] - h[0, 1] * h[1, 0]
    out[0, 0] = h[1, 1] / det
    out[0, 1] = -h[0, 1] / det
    out[1, 0] = -h[1, 0] / det
    out[1, 1] = h[0, 0] / det
    return det


@njit(cache=True, nogil=True)
def _flip(h, h_ref, hmid, hdot, s, pn, a, b, k):
    """Elementary unimodular change of cell basis: column b -= k column a, s_a += k s_b, n_a += k n_b."""
    for r in range(2):
        h[r, b] -= k * h[r, a]
        h_ref[r, b] -= k * h_ref[r, a]
        hmid[r, b] -= k * hmid[r, a]
        hdot[r, b] -= k * hdot[r, a]
    for i in range(s.shape[0]):
        s[i, a] += k * s[i, b]
    for c in range(pn.shape[0]):
        pn[c, a] += np.int64(k) * pn[c, b]


@njit(cache=True, nogil=True)
def _servo_error(mode, sig, target, sigma0):
    """Largest |sym(sigma)_c - target_c| / sigma0 over the servo-controlled components."""
    serr = 0.0
    for c in range(4):
        if mode[c] == 1:
            r = c // 2
            q = c % 2
            e = abs(0.5 * (sig[r, q] + sig[q, r]) - target[c]) / sigma0
            if e > serr:
                serr = e
    return serr


@njit(cache=True, nogil=True)
def reduce_cell(h, h_ref, hmid, hdot, s, pn, thresh):
    """Lagrange-Gauss reduction of the cell columns when a tilt exceeds ``thresh`` (> 0.5).

    Modifies h, h_ref, hmid and hdot (mid-step cell and cell rate of the current step), s (N,2) and the image
    vectors pn (M,2) in place; returns the number of elementary flips applied.
    """
    flips = 0
    for _ in range(8):
        a1x, a1y = h[0, 0], h[1, 0]
        a2x, a2y = h[0, 1], h[1, 1]
        t21 = (a1x * a2x + a1y * a2y) / (a1x * a1x + a1y * a1y)
        t12 = (a1x * a2x + a1y * a2y) / (a2x * a2x + a2y * a2y)
        if abs(t21) > thresh:
            # a2 <- a2 - k a1 ; M = [[1,-k],[0,1]], M^-1 = [[1,k],[0,1]]
            _flip(h, h_ref, hmid, hdot, s, pn, 0, 1, np.floor(t21 + 0.5))
        elif abs(t12) > thresh:
            # a1 <- a1 - k a2 ; M = [[1,0],[-k,1]], M^-1 = [[1,0],[k,1]]
            _flip(h, h_ref, hmid, hdot, s, pn, 1, 0, np.floor(t12 + 0.5))
        else:
            break
        flips += 1
    return flips


@njit(cache=True, nogil=True)
def wrap(s, pi, pj, pn):
    """Wrap reduced coordinates into [0, 1) and update image vectors so (i, j, n) keys hold."""
    n = s.shape[0]
    w = np.zeros((n, 2), dtype=np.int64)
    for i in range(n):
        for d in range(2):
            k = np.floor(s[i, d])
            if k != 0.0:
                s[i, d] -= k
                if s[i, d] >= 1.0:  # rounding at the upper edge
                    s[i, d] -= 1.0
                    k += 1.0
                w[i, d] = np.int64(k)
    # branch s_j + n - s_i unchanged: n' = n + w_j - w_i
    for c in range(pi.shape[0]):
        i = pi[c]
        j = pj[c]
        pn[c, 0] += w[j, 0] - w[i, 0]
        pn[c, 1] += w[j, 1] - w[i, 1]


@njit(cache=True, nogil=True)
def build_pairs(s, radius, h, skin):
    """All pairs (i < j, image n) with |h (s_j + n - s_i)| < r_i + r_j + skin, sorted by (i, j, n).

    ``s`` must be wrapped into [0, 1). Uses cell lists in reduced coordinates: the bins are at
    least cut = 2 r_max + skin wide in real space (perpendicular widths), so a pair within cut
    lies in neighbouring bins. With three or more bins along both axes the neighbour bin's
    wrap gives the one image to test (a cell wider than 2 cut has at most one image of j within
    cut of i: two differ by a lattice vector, at least the smaller width long). With fewer, the
    nine images around the nearest reduced one are tested. Both ways compute the distance with
    the same arithmetic, u = (d + n) + e, so they find the same pairs.
    """
    n = s.shape[0]
    rmax = 0.0
    for i in range(n):
        if radius[i] > rmax:
            rmax = radius[i]
    cut = 2.0 * rmax + skin
    w1, w2 = _perp_widths(h)
    nb1 = max(1, int(np.floor(w1 / cut)))
    nb2 = max(1, int(np.floor(w2 / cut)))
    nbins = nb1 * nb2
    binof = np.empty(n, dtype=np.int64)
    count = np.zeros(nbins + 1, dtype=np.int64)
    for i in range(n):
        b1 = min(int(s[i, 0] * nb1), nb1 - 1)
        b2 = min(int(s[i, 1] * nb2), nb2 - 1)
        b = b1 * nb2 + b2
        binof[i] = b
        count[b + 1] += 1
    for b in range(nbins):
        count[b + 1] += count[b]
    order = np.empty(n, dtype=np.int64)
    fill = count[:nbins].copy()
    for i in range(n):
        b = binof[i]
        order[fill[b]] = i
        fill[b] += 1
    # unique neighbour offsets per axis (fewer than 3 bins would visit a bin twice)
    off1 = np.array([-1, 0, 1]) if nb1 >= 3 else (np.array([0, 1]) if nb1 == 2 else np.array([0]))
    off2 = np.array([-1, 0, 1]) if nb2 >= 3 else (np.array([0, 1]) if nb2 == 2 else np.array([0]))
    one_image = nb1 >= 3 and nb2 >= 3
    cap = 8 * n + 16
    ti = np.empty(cap, dtype=np.int64)
    tj = np.empty(cap, dtype=np.int64)
    tn = np.empty((cap, 2), dtype=np.int64)
    m = 0
    for i in range(n):
        b = binof[i]
        b1 = b // nb2
        b2 = b % nb2
        for o1 in off1:
            c1 = (b1 + o1) % nb1
            w0 = (b1 + o1 - c1) // nb1  # the image the bin's wrap gives: -1, 0 or 1
            for o2 in off2:
                c2 = (b2 + o2) % nb2
                w1 = (b2 + o2 - c2) // nb2
                cb = c1 * nb2 + c2
                for q in range(count[cb], count[cb + 1]):
                    j = order[q]
                    if j <= i:
                        continue
                    d0 = s[j, 0] - s[i, 0]
                    d1 = s[j, 1] - s[i, 1]
                    n0 = -np.floor(d0 + 0.5)
                    n1 = -np.floor(d1 + 0.5)
                    rc = radius[i] + radius[j] + skin
                    lo0, hi0, lo1, hi1 = -1, 2, -1, 2
                    if one_image:
                        lo0 = w0 - np.int64(n0)
                        lo1 = w1 - np.int64(n1)
                        hi0, hi1 = lo0 + 1, lo1 + 1
                    for e0 in range(lo0, hi0):
                        for e1 in range(lo1, hi1):
                            u0 = d0 + n0 + e0
                            u1 = d1 + n1 + e1
                            lx = h[0, 0] * u0 + h[0, 1] * u1
                            ly = h[1, 0] * u0 + h[1, 1] * u1
                            if lx * lx + ly * ly < rc * rc:
                                if m == cap:
                                    cap2 = 2 * cap
                                    ti2 = np.empty(cap2, dtype=np.int64)
                                    tj2 = np.empty(cap2, dtype=np.int64)
                                    tn2 = np.empty((cap2, 2), dtype=np.int64)
                                    ti2[:m] = ti[:m]
                                    tj2[:m] = tj[:m]
                                    tn2[:m] = tn[:m]
                                    ti, tj, tn, cap = ti2, tj2, tn2, cap2
                                ti[m] = i
                                tj[m] = j
                                tn[m, 0] = np.int64(n0) + e0
                                tn[m, 1] = np.int64(n1) + e1
                                m += 1
    # canonical order by (i, j, n)
    key = np.empty(m, dtype=np.float64)
    for c in range(m):
        key[c] = (ti[c] * np.float64(n) + tj[c]) * 64.0 + (tn[c, 0] + 3) * 8.0 + (tn[c, 1] + 3)
    perm = np.argsort(key, kind="mergesort")
    pi = np.empty(m, dtype=np.int64)
    pj = np.empty(m, dtype=np.int64)
    pn = np.empty((m, 2), dtype=np.int64)
    for c in range(m):
        p = perm[c]
        pi[c] = ti[p]
        pj[c] = tj[p]
        pn[c, 0] = tn[p, 0]
        pn[c, 1] = tn[p, 1]
    return pi, pj, pn


@njit(cache=True, nogil=True)
def _key_less(ai, aj, an0, an1, bi, bj, bn0, bn1):
    if ai != bi:
        return ai < bi
    if aj != bj:
        return aj < bj
    if an0 != bn0:
        return an0 < bn0
    return an1 < bn1


@njit(cache=True, nogil=True)
def carry_history(oi, oj, on, oft, ni, nj, nn):
    """Tangential history of the new list, copied from the old one by key (both sorted)."""
    nft = np.zeros(ni.shape[0])
    a = 0
    for b in range(ni.shape[0]):
        while a < oi.shape[0] and _key_less(oi[a], oj[a], on[a, 0], on[a, 1], ni[b], nj[b], nn[b, 0], nn[b, 1]):
            a += 1
        if a < oi.shape[0] and oi[a] == ni[b] and oj[a] == nj[b] and on[a, 0] == nn[b, 0] and on[a, 1] == nn[b, 1]:
            nft[b] = oft[a]
    return nft


@njit(cache=True, nogil=True)
def pair_damping(pi, pj, mass, eta_fac):
    """eta_n of every listed pair: eta_fac sqrt(m_i m_j / (m_i + m_j)), eta_fac = 2 zeta sqrt(k_n)."""
    peta = np.empty(pi.shape[0])
    for c in range(pi.shape[0]):
        mi = mass[pi[c]]
        mj = mass[pj[c]]
        peta[c] = eta_fac * np.sqrt(mi * mj / (mi + mj))
    return peta


@njit(cache=True, nogil=True)
def contact_forces(
    s,
    v,
    w,
    radius,
    mass,
    h,
    hdot,
    pi,
    pj,
    pn,
    pft,
    pfn,
    kn,
    kt,
    eta_fac,
    mu,
    attractive,
    dt,
    update_history,
    f,
    t,
    ncont,
    stress,
):
    """Contact forces, torques, counts and Love stress sum: see :func:`contact_forces_p`."""
    return contact_forces_p(
        s,
        v,
        w,
        radius,
        mass,
        h,
        hdot,
        pi,
        pj,
        pn,
        pft,
        pfn,
        kn,
        kt,
        eta_fac,
        mu,
        attractive,
        dt,
        update_history,
        f,
        t,
        ncont,
        stress,
        np.zeros(0),
        np.zeros(0),
    )


@njit(cache=True, nogil=True, error_model="numpy")
def contact_forces_p(
    s,
    v,
    w,
    radius,
    mass,
    h,
    hdot,
    pi,
    pj,
    pn,
    pft,
    pfn,
    kn,
    kt,
    eta_fac,
    mu,
    attractive,
    dt,
    update_history,
    f,
    t,
    ncont,
    stress,
    peta,
    acc,
):
    """Contact forces, torques, force-carrying contact counts and Love stress sum (unnormalised).

    ``pft`` (tangential force, history) is advanced by k_t v_t dt when ``update_history``;
    ``pfn`` receives the normal force of each pair (0 when not touching). ``peta`` holds the
    damping coefficient of every pair (:func:`pair_damping`); an empty array computes it here.
    ``acc``, when it has an entry, accumulates the work of sliding: at a capped contact the
    trial force's excess over the cap is a slip (|f_t trial| - cap) / k_t, done at the force cap,
    so acc[0] += cap (|f_t trial| - cap) / k_t [N m / m] (the frictional dissipation; YADE's
    plastic dissipation has the same form). An empty array skips it.
    Returns the number of sliding contacts.
    """
    n = s.shape[0]
    for i in range(n):
        f[i, 0] = 0.0
        f[i, 1] = 0.0
        t[i] = 0.0
        ncont[i] = 0
    stress[0, 0] = 0.0
    stress[0, 1] = 0.0
    stress[1, 0] = 0.0
    stress[1, 1] = 0.0
    nslide = 0
    for c in range(pi.shape[0]):
        i = pi[c]
        j = pj[c]
        u0 = s[j, 0] + pn[c, 0] - s[i, 0]
        u1 = s[j, 1] + pn[c, 1] - s[i, 1]
        lx = h[0, 0] * u0 + h[0, 1] * u1
        ly = h[1, 0] * u0 + h[1, 1] * u1
        d2 = lx * lx + ly * ly
        rs = radius[i] + radius[j]
        if d2 >= rs * rs:
            pft[c] = 0.0
            pfn[c] = 0.0
            continue
        d = np.sqrt(d2)
        nx = lx / d
        ny = ly / d
        tx = -ny
        ty = nx
        vx = v[j, 0] - v[i, 0] + hdot[0, 0] * u0 + hdot[0, 1] * u1
        vy = v[j, 1] - v[i, 1] + hdot[1, 0] * u0 + hdot[1, 1] * u1
        vn = vx * nx + vy * ny
        # lever arms to the contact point, a_i + a_j = |l| (as LAMMPS: r - delta/2), so torque
        # balance and force balance make the Love stress symmetric at equilibrium
        half = 0.5 * (rs - d)
        ai = radius[i] - half
        aj = radius[j] - half
        vt = vx * tx + vy * ty - (w[i] * ai + w[j] * aj)
        if peta.shape[0] == pi.shape[0]:
            eta = peta[c]
        else:
            eta = eta_fac * np.sqrt(mass[i] * mass[j] / (mass[i] + mass[j]))
        fn = kn * (rs - d) - eta * vn
        if not attractive and fn < 0.0:
            fn = 0.0
        ft = pft[c]
        if update_history:
            ft += kt * vt * dt
        # Coulomb cap on the compressive part: a contact under net tension (the dashpot pulling,
        # with the attractive option) carries no friction
        cap = mu * fn if fn > 0.0 else 0.0
        if ft > cap:
            if acc.shape[0] > 0 and kt > 0.0:
                acc[0] += cap * (ft - cap) / kt
            ft = cap
            nslide += 1
        elif ft < -cap:
            if acc.shape[0] > 0 and kt > 0.0:
                acc[0] += cap * (-ft - cap) / kt
            ft = -cap
            nslide += 1
        pft[c] = ft
        pfn[c] = fn
        fx = -fn * nx + ft * tx
        fy = -fn * ny + ft * ty
        f[i, 0] += fx
        f[i, 1] += fy
        f[j, 0] -= fx
        f[j, 1] -= fy
        t[i] += ai * ft
        t[j] += aj * ft
        if fn != 0.0 or ft != 0.0:
            ncont[i] += 1
            ncont[j] += 1
        stress[0, 0] += fx * lx
        stress[0, 1] += fx * ly
        stress[1, 0] += fy * lx
        stress[1, 1] += fy * ly
    return nslide


# Force scale below which the residuals are not relative to the mean contact force any more:
# RESIDUAL_FORCE_FLOOR sigma0 <r> (all discs), about 1e-6 of a contact force at the confining
# stress. An unjammed cell (its contact network lost, the stress 1e-12-1e-10 sigma0) keeps a few
# contacts whose overlaps are at the round-off of the positions; their net forces are noise of
# the size of the forces themselves, so R = noise / <|f^c|> stays at 1e-2-0.2 for ever (seen in
# an FE2 run: a FIRE relaxation ran its 2e6-step cap). Above the floor nothing changes, bit for bit.
RESIDUAL_FORCE_FLOOR = 1.0e-6


@njit(cache=True, nogil=True)
def residuals(f, t, radius, pi, pj, pfn, pft, ncont, sigma0):
    """Force and torque residuals (docs/design.md section 1), rattlers (< 2 contacts) excluded.

    R_f = sqrt(mean |f_net|^2) / f_s,  R_t = sqrt(mean t_net^2) / (f_s <r>),
    f_s = max(<|f^c|>, RESIDUAL_FORCE_FLOOR sigma0 <r>_all): relative to the mean contact force,
    unless that is below the floor (an unjammed cell). Both are 0 when there is no
    force-carrying contact.
    """
    n = f.shape[0]
    sf = 0.0
    st = 0.0
    sr = 0.0
    k = 0
    for i in range(n):
        if ncont[i] >= 2:
            sf += f[i, 0] ** 2 + f[i, 1] ** 2
            st += t[i] ** 2
            sr += radius[i]
            k += 1
    fm = 0.0
    nc = 0
    for c in range(pi.shape[0]):
        if pfn[c] != 0.0 or pft[c] != 0.0:
            fm += np.sqrt(pfn[c] ** 2 + pft[c] ** 2)
            nc += 1
    if nc == 0 or k == 0:
        return 0.0, 0.0
    fm /= nc
    ra = 0.0
    for i in range(n):
        ra += radius[i]
    floor = RESIDUAL_FORCE_FLOOR * sigma0 * ra / n
    if fm < floor:
        fm = floor
    rmean = sr / k
    return np.sqrt(sf / k) / fm, np.sqrt(st / k) / (fm * rmean)


@njit(cache=True, nogil=True)
def _stored_residuals(s, v, w, radius, mass, h, pi, pj, pn, pft, kn, kt, eta_fac, mu, attractive, dt, sigma0):
    """Residuals of the stored state (forces re-evaluated, history untouched, no cell rate)."""
    n = s.shape[0]
    f = np.zeros((n, 2))
    tq = np.zeros(n)
    nc = np.zeros(n, dtype=np.int64)
    stress = np.zeros((2, 2))
    pft2 = pft.copy()
    pfn2 = np.zeros(pft.shape[0])
    contact_forces(
        s,
        v,
        w,
        radius,
        mass,
        h,
        np.zeros((2, 2)),
        pi,
        pj,
        pn,
        pft2,
        pfn2,
        kn,
        kt,
        eta_fac,
        mu,
        attractive,
        dt,
        False,
        f,
        tq,
        nc,
        stress,
    )
    return residuals(f, tq, radius, pi, pj, pfn2, pft2, nc, sigma0)


# FIRE 2.0 (relaxation option relax_fire): Guenole et al., Comput. Mater. Sci. 175, 109584 (2020),
# algorithm 2 with the semi-implicit Euler step, their published parameters. The time step adapts
# between FIRE_DT_MIN dt0 and the cap dt_max (DemParams.fire_dt_max) and goes back to the state's
# own dt when the relaxation ends.
FIRE_N_DELAY = 20  # downhill steps before dt may grow and alpha shrink
FIRE_F_INC = 1.1  # dt growth factor
FIRE_F_DEC = 0.5  # dt cut on an uphill step
FIRE_ALPHA0 = 0.25  # alpha_start
FIRE_FALPHA = 0.99  # alpha decay
FIRE_DT_MIN = 0.02  # dt_min as a fraction of the state's dt
FIRE_N_NEG_MAX = 2000  # uphill steps in a row that end the relaxation (reported as the step cap)

# indices of the results vector returned by ``advance`` and ``fire_relax``
RES_STEPS = 0
RES_STATUS = 1  # 0 ok (drive done or relaxation converged), 1 step cap, 2 NaN, 3 cell too narrow, 4 cancelled
RES_RF = 2  # force residual
RES_RT = 3  # torque residual
RES_SERVO = 4  # max relative servo error
RES_REBUILDS = 5
RES_FLIPS = 6
RES_DT = 7  # time step of the last step [s] (FIRE: the adapted one)
RES_TIME = 8  # time integrated [s]
RES_SLIP_WORK = 9  # work of sliding at the contacts (frictional dissipation) [N m / m], contact_forces_p
RES_LEN = 10


@njit(cache=True, nogil=True)
def _current_F(h, h_ref, Fc):
    """F = h h_ref^-1 as components (xx, xy, yx, yy) into ``Fc``."""
    ref_inv = np.zeros((2, 2))
    _inv2(h_ref, ref_inv)
    for r in range(2):
        for q in range(2):
            Fc[2 * r + q] = h[r, 0] * ref_inv[0, q] + h[r, 1] * ref_inv[1, q]


@njit(cache=True, nogil=True)
def _cell_update(
    Fc, mode, F_start, F_end, target, sig, ctrl, sint, relax, step, nsteps, dt, h, h_ref, h_new, hdot, hmid, hmid_inv
):
    """The cell at t + dt: prescribed components linear in steps (held at F_end when relaxing),
    servo components by the PI law; sets h, hdot (cell rate of the step), hmid and its inverse.
    ``ctrl`` = (sigma0, t_inertial, gain, max_rate, t_integral)."""
    sigma0, t_inertial, gain, max_rate, t_integral = ctrl
    for c in range(4):
        if mode[c] == 0:
            if relax:
                Fc[c] = F_end[c]
            else:
                Fc[c] = F_start[c] + (F_end[c] - F_start[c]) * (step + 1) / nsteps
        elif mode[c] == 1:
            r = c // 2
            q = c % 2
            sc = 0.5 * (sig[r, q] + sig[q, r])
            e = (target[c] - sc) / sigma0
            # PI servo: the integral removes the lag of a pure proportional servo under a
            # steadily changing demand (dilatancy); it is part of the RVE state
            sint[c] += e * dt / t_inertial
            rate = gain * (e + sint[c] / t_integral) / t_inertial
            if rate > max_rate:
                rate = max_rate
            elif rate < -max_rate:
                rate = -max_rate
            Fc[c] += rate * dt
    if mode[0] == 2:
        Fc[0] = 1.0 / Fc[3]
    for r in range(2):
        for q in range(2):
            h_new[r, q] = Fc[2 * r] * h_ref[0, q] + Fc[2 * r + 1] * h_ref[1, q]
    for r in range(2):
        for q in range(2):
            hdot[r, q] = (h_new[r, q] - h[r, q]) / dt
            hmid[r, q] = 0.5 * (h_new[r, q] + h[r, q])
            h[r, q] = h_new[r, q]
    _inv2(hmid, hmid_inv)


@njit(cache=True, nogil=True)
def _list_update(
    s,
    radius,
    mass,
    eta_fac,
    h,
    h_ref,
    hmid,
    hmid_inv,
    hdot,
    hb_inv,
    s_build,
    h_build,
    pi,
    pj,
    pn,
    pft,
    pfn,
    peta,
    skin,
    cut,
    flip_thresh,
):
    """Neighbour-list check: 2 max fluctuation displacement + |h h_b^-1 - I| cut < skin, else a
    rebuild (with the cell reduction and the wrap). Returns (pi, pj, pn, pft, pfn, peta, rebuilt,
    flips, narrow): the (possibly new) pair arrays, 0/1, the elementary flips, the cell too narrow."""
    n = s.shape[0]
    g00 = h[0, 0] * hb_inv[0, 0] + h[0, 1] * hb_inv[1, 0] - 1.0
    g01 = h[0, 0] * hb_inv[0, 1] + h[0, 1] * hb_inv[1, 1]
    g10 = h[1, 0] * hb_inv[0, 0] + h[1, 1] * hb_inv[1, 0]
    g11 = h[1, 0] * hb_inv[0, 1] + h[1, 1] * hb_inv[1, 1] - 1.0
    gnorm = np.sqrt(g00 * g00 + g01 * g01 + g10 * g10 + g11 * g11)
    dmax2 = 0.0
    for i in range(n):
        e0 = s[i, 0] - s_build[i, 0]
        e1 = s[i, 1] - s_build[i, 1]
        x0 = h[0, 0] * e0 + h[0, 1] * e1
        x1 = h[1, 0] * e0 + h[1, 1] * e1
        dd = x0 * x0 + x1 * x1
        if dd > dmax2:
            dmax2 = dd
    if 2.0 * np.sqrt(dmax2) + gnorm * cut < skin:
        return pi, pj, pn, pft, pfn, peta, 0, 0, False
    nfl = reduce_cell(h, h_ref, hmid, hdot, s, pn, flip_thresh)
    if nfl > 0:
        _inv2(hmid, hmid_inv)
    wrap(s, pi, pj, pn)
    w1, w2 = _perp_widths(h)
    if w1 < 2.0 * cut or w2 < 2.0 * cut:
        return pi, pj, pn, pft, pfn, peta, 0, nfl, True
    ni, nj, nn = build_pairs(s, radius, h, skin)
    pft = carry_history(pi, pj, pn, pft, ni, nj, nn)
    pfn = np.zeros(ni.shape[0])
    peta = pair_damping(ni, nj, mass, eta_fac)
    for i in range(n):
        s_build[i, 0] = s[i, 0]
        s_build[i, 1] = s[i, 1]
    for r in range(2):
        for q in range(2):
            h_build[r, q] = h[r, q]
    _inv2(h_build, hb_inv)
    return ni, nj, nn, pft, pfn, peta, 1, nfl, False


@njit(cache=True, nogil=True)
def _all_finite(s, v, w):
    for i in range(s.shape[0]):
        if not (
            np.isfinite(s[i, 0])
            and np.isfinite(s[i, 1])
            and np.isfinite(v[i, 0])
            and np.isfinite(v[i, 1])
            and np.isfinite(w[i])
        ):
            return False
    return True


@njit(cache=True, nogil=True)
def _local_damping(f, tq, v, w, alpha):
    """Cundall's local non-viscous damping: f - alpha |f| sign(v), componentwise, and so the torques."""
    for i in range(f.shape[0]):
        for d in range(2):
            if v[i, d] > 0.0:
                f[i, d] -= alpha * abs(f[i, d])
            elif v[i, d] < 0.0:
                f[i, d] += alpha * abs(f[i, d])
        if w[i] > 0.0:
            tq[i] -= alpha * abs(tq[i])
        elif w[i] < 0.0:
            tq[i] += alpha * abs(tq[i])


@njit(cache=True, nogil=True)
def _sigma(stress, h, sig):
    area = abs(h[0, 0] * h[1, 1] - h[0, 1] * h[1, 0])
    for r in range(2):
        for q in range(2):
            sig[r, q] = stress[r, q] / area


@njit(cache=True, nogil=True, error_model="numpy")
def advance(discs, props, cell, pairs, law, control, run, checks):
    """Integrate the cell for up to ``nsteps`` steps at a fixed time step, in compiled code.

    Drive (``relax`` false): prescribed components of F go linearly from F_start to F_end over
    exactly ``nsteps`` steps; servo components follow their targets. Relaxation (``relax``
    true): prescribed components are held at F_end and the run stops at the first check (every
    ``check_every`` steps) where R_f < tol, R_t < tol and the servo error < servo_tol. During a
    relaxation only, ``relax_damping`` = alpha > 0 adds Cundall's local non-viscous damping: each
    component of a disc's force and torque is reduced by alpha |f| in the direction of its
    (fluctuating) velocity, f - alpha |f| sign(v). It changes the path to equilibrium, not the
    equilibrium test: the residuals are those of the undamped contact forces. (FIRE relaxations:
    :func:`fire_relax`.)

    Arguments, as tuples (numba passes them by reference; unpacked at the top, no cost):

    - ``discs`` = (s, v, a, b, w, wa, wb): positions (scaled), velocities and the integrator's
      derivatives, (N,2) and (N,), updated in place;
    - ``props`` = (radius, mass, inertia), (N,);
    - ``cell`` = (h, h_ref, s_build, h_build): the cell (2,2), its reference, the positions and
      cell at the last list build, updated in place;
    - ``pairs`` = (pi, pj, pn, pft, pfn): the pair list and its history;
    - ``law`` = (kn, kt, eta_fac, mu, attractive): the contact law;
    - ``control`` = (mode, F_start, F_end, target, ctrl, sint, hdot_out): per component of F
      prescribed or servoed, its values, the servo (``ctrl`` = (sigma0, t_inertial, gain,
      max_rate, t_integral)) and its integral (4,) updated in place; ``hdot_out`` (2,2) receives
      the cell rate of the last step (the affine velocity field enters the dashpots of the
      stored state);
    - ``run`` = (dt, skin, integrator, nsteps, relax, tol);
    - ``checks`` = (servo_tol, check_every, flip_thresh, relax_damping, cancel): the tolerances,
      the check interval, the cell-flip threshold, the local damping and the cancellation flag.

    The pair list may be rebuilt, so the (possibly new) arrays pi, pj, pn, pft, pfn are returned
    with a results vector (see RES_*).
    """
    s, v, a, b, w, wa, wb = discs
    radius, mass, inertia = props
    h, h_ref, s_build, h_build = cell
    servo_tol, check_every, flip_thresh, relax_damping, cancel = checks
    mode, F_start, F_end, target, ctrl, sint, hdot_out = control
    dt, skin, integrator, nsteps, relax, tol = run
    pi, pj, pn, pft, pfn = pairs
    kn, kt, eta_fac, mu, attractive = law
    sigma0 = ctrl[0]
    n = s.shape[0]
    f = np.zeros((n, 2))
    tq = np.zeros(n)
    ncont = np.zeros(n, dtype=np.int64)
    stress = np.zeros((2, 2))
    hmid = np.zeros((2, 2))
    hmid_inv = np.zeros((2, 2))
    hdot = np.zeros((2, 2))
    h_new = np.zeros((2, 2))
    hb_inv = np.zeros((2, 2))
    Fc = np.zeros(4)
    du = np.zeros((n, 2))
    res = np.zeros(RES_LEN)
    slip_work = np.zeros(1)  # the sliding work of the steps taken
    rmax = 0.0
    for i in range(n):
        if radius[i] > rmax:
            rmax = radius[i]
    cut = 2.0 * rmax + skin
    _inv2(h_build, hb_inv)
    _current_F(h, h_ref, Fc)

    # stress at the current state (servo needs it before the first step)
    sig = np.zeros((2, 2))
    peta = pair_damping(pi, pj, mass, eta_fac)
    contact_forces_p(
        s,
        v,
        w,
        radius,
        mass,
        h,
        hdot,
        pi,
        pj,
        pn,
        pft.copy(),
        pfn,
        kn,
        kt,
        eta_fac,
        mu,
        attractive,
        dt,
        False,
        f,
        tq,
        ncont,
        stress,
        peta,
        np.zeros(0),
    )
    _sigma(stress, h, sig)

    step = 0
    status = 1
    rf = 0.0
    rt = 0.0
    serr = 0.0
    rebuilds = 0
    flips = 0
    while step < nsteps:
        _cell_update(
            Fc,
            mode,
            F_start,
            F_end,
            target,
            sig,
            ctrl,
            sint,
            relax,
            step,
            nsteps,
            dt,
            h,
            h_ref,
            h_new,
            hdot,
            hmid,
            hmid_inv,
        )

        # ---- predict / first half kick, and move
        if integrator == GEAR:
            for i in range(n):
                for d in range(2):
                    du[i, d] = dt * v[i, d] + 0.5 * dt * dt * a[i, d] + dt * dt * dt * b[i, d] / 6.0
                    v[i, d] += dt * a[i, d] + 0.5 * dt * dt * b[i, d]
                    a[i, d] += dt * b[i, d]
                w[i] += dt * wa[i] + 0.5 * dt * dt * wb[i]
                wa[i] += dt * wb[i]
        else:
            for i in range(n):
                for d in range(2):
                    v[i, d] += 0.5 * dt * a[i, d]
                    du[i, d] = dt * v[i, d]
                w[i] += 0.5 * dt * wa[i]
        for i in range(n):
            s[i, 0] += hmid_inv[0, 0] * du[i, 0] + hmid_inv[0, 1] * du[i, 1]
            s[i, 1] += hmid_inv[1, 0] * du[i, 0] + hmid_inv[1, 1] * du[i, 1]

        pi, pj, pn, pft, pfn, peta, rb, nfl, narrow = _list_update(
            s,
            radius,
            mass,
            eta_fac,
            h,
            h_ref,
            hmid,
            hmid_inv,
            hdot,
            hb_inv,
            s_build,
            h_build,
            pi,
            pj,
            pn,
            pft,
            pfn,
            peta,
            skin,
            cut,
            flip_thresh,
        )
        flips += nfl
        rebuilds += rb
        if narrow:
            status = 3
            break

        # ---- forces at the new (predicted) state
        contact_forces_p(
            s,
            v,
            w,
            radius,
            mass,
            h,
            hdot,
            pi,
            pj,
            pn,
            pft,
            pfn,
            kn,
            kt,
            eta_fac,
            mu,
            attractive,
            dt,
            True,
            f,
            tq,
            ncont,
            stress,
            peta,
            slip_work,
        )
        _sigma(stress, h, sig)
        if relax and relax_damping > 0.0:
            _local_damping(f, tq, v, w, relax_damping)

        # ---- correct / second half kick
        if integrator == GEAR:
            for i in range(n):
                for d in range(2):
                    anew = f[i, d] / mass[i]
                    corr = 0.5 * dt * dt * (anew - a[i, d])
                    du[i, d] = _C0 * corr
                    v[i, d] += _C1 * corr / dt
                    b[i, d] += _C3 * 3.0 * (anew - a[i, d]) / dt
                    a[i, d] = anew
                anew = tq[i] / inertia[i]
                corr = 0.5 * dt * dt * (anew - wa[i])
                w[i] += _C1 * corr / dt
                wb[i] += _C3 * 3.0 * (anew - wa[i]) / dt
                wa[i] = anew
            for i in range(n):
                s[i, 0] += hmid_inv[0, 0] * du[i, 0] + hmid_inv[0, 1] * du[i, 1]
                s[i, 1] += hmid_inv[1, 0] * du[i, 0] + hmid_inv[1, 1] * du[i, 1]
        else:
            for i in range(n):
                for d in range(2):
                    a[i, d] = f[i, d] / mass[i]
                    v[i, d] += 0.5 * dt * a[i, d]
                wa[i] = tq[i] / inertia[i]
                w[i] += 0.5 * dt * wa[i]

        step += 1
        if (step % check_every == 0) or step == nsteps:
            if not _all_finite(s, v, w):
                status = 2
                break
            if cancel[0] != 0:  # set from another thread: the task was cancelled
                status = 4
                break
            if relax:
                # residual of the stored (corrected) state, not of the predicted one
                rf, rt = _stored_residuals(
                    s, v, w, radius, mass, h, pi, pj, pn, pft, kn, kt, eta_fac, mu, attractive, dt, sigma0
                )
                serr = _servo_error(mode, sig, target, sigma0)
                if rf < tol and rt < tol and serr < servo_tol:
                    status = 0
                    break
    if not relax and status == 1 and step == nsteps:
        status = 0
    # a relaxation checked its last step already; a drive reports the residual it ends with
    if not relax and status != 3 and status != 2 and status != 4:
        rf, rt = _stored_residuals(
            s, v, w, radius, mass, h, pi, pj, pn, pft, kn, kt, eta_fac, mu, attractive, dt, sigma0
        )
        serr = _servo_error(mode, sig, target, sigma0)
    for r in range(2):
        for q in range(2):
            hdot_out[r, q] = hdot[r, q] if step > 0 else hdot_out[r, q]
    res[RES_STEPS] = step
    res[RES_STATUS] = status
    res[RES_RF] = rf
    res[RES_RT] = rt
    res[RES_SERVO] = serr
    res[RES_REBUILDS] = rebuilds
    res[RES_FLIPS] = flips
    res[RES_DT] = dt
    res[RES_TIME] = step * dt
    res[RES_SLIP_WORK] = slip_work[0]
    return pi, pj, pn, pft, pfn, res


@njit(cache=True, nogil=True, error_model="numpy")
def fire_relax(discs, props, cell, pairs, law, control, run, checks):
    """FIRE 2.0 relaxation (Guenole et al. 2020, algorithm 2, semi-implicit Euler) at fixed
    prescribed F (servo components active), up to ``nsteps`` steps, entirely in compiled code.

    Each step, with the power P = sum f . v + t w of the (undamped) forces at the current state:
    P > 0 for more than FIRE_N_DELAY steps in a row grows dt by FIRE_F_INC up to ``dt_max`` and
    shrinks alpha by FIRE_FALPHA; P <= 0 halves dt (not below FIRE_DT_MIN dt0; not within the
    first FIRE_N_DELAY steps), resets alpha to FIRE_ALPHA0, moves the discs back half a step and
    stops them (v = w = 0), and takes the forces there at rest (the dashpots' part of the old ones
    belonged to the velocities removed; one extra force evaluation per uphill step). P = 0 at rest
    (no force or no velocity: a start, or a cell without contacts while a servo moves it) changes
    nothing, so a servo is not starved of time by a step shrunk for nothing. Then the
    semi-implicit Euler step with the mixing,

        v += dt f / m,   v <- (1 - alpha) v + alpha |v| f / |f|   (and so w with the torques),
        s += h^-1 dt v,

    and the forces at the new positions (the contact law is the drive's, dashpots included: the
    tangential springs advance by k_t v_t dt with the adapted dt). The relaxation stops at the first check (every
    ``check_every`` steps) where R_f < tol, R_t < tol and the servo error < servo_tol, or after
    FIRE_N_NEG_MAX uphill steps in a row (status 1, as the step cap). At the end a = f / m and
    wa = t / I at the final state, b = wb = 0, so a drive goes on from it at its own dt. Arguments as :func:`advance`, with ``control``
    = (mode, F_end, target, ctrl, sint, hdot_out) and ``run`` = (dt0, dt_max, skin, nsteps, tol);
    ``relax_damping`` (local damping) acts on the forces
    of the velocity update, after the power is taken.
    """
    s, v, a, b, w, wa, wb = discs
    radius, mass, inertia = props
    h, h_ref, s_build, h_build = cell
    servo_tol, check_every, flip_thresh, relax_damping, cancel = checks
    mode, F_end, target, ctrl, sint, hdot_out = control
    dt0, dt_max, skin, nsteps, tol = run
    pi, pj, pn, pft, pfn = pairs
    kn, kt, eta_fac, mu, attractive = law
    sigma0 = ctrl[0]
    n = s.shape[0]
    f = np.zeros((n, 2))
    tq = np.zeros(n)
    ncont = np.zeros(n, dtype=np.int64)
    stress = np.zeros((2, 2))
    hmid = np.zeros((2, 2))
    hmid_inv = np.zeros((2, 2))
    hdot = np.zeros((2, 2))
    h_new = np.zeros((2, 2))
    hb_inv = np.zeros((2, 2))
    Fc = np.zeros(4)
    res = np.zeros(RES_LEN)
    slip_work = np.zeros(1)  # the sliding work of the steps taken
    rmax = 0.0
    for i in range(n):
        if radius[i] > rmax:
            rmax = radius[i]
    cut = 2.0 * rmax + skin
    _inv2(h_build, hb_inv)
    _current_F(h, h_ref, Fc)
    sig = np.zeros((2, 2))
    peta = pair_damping(pi, pj, mass, eta_fac)
    # forces at the starting state without a cell rate (as advance: the cell is held or servoed
    # from here), history untouched (the step that led here updated it)
    contact_forces_p(
        s,
        v,
        w,
        radius,
        mass,
        h,
        hdot,
        pi,
        pj,
        pn,
        pft.copy(),
        pfn,
        kn,
        kt,
        eta_fac,
        mu,
        attractive,
        dt0,
        False,
        f,
        tq,
        ncont,
        stress,
        peta,
        np.zeros(0),
    )
    _sigma(stress, h, sig)

    dt = dt0
    dt_min = FIRE_DT_MIN * dt0
    alpha = FIRE_ALPHA0
    n_pos = 0
    n_neg = 0
    step = 0
    status = 1
    rf = 0.0
    rt = 0.0
    serr = 0.0
    rebuilds = 0
    flips = 0
    time_ = 0.0
    while step < nsteps:
        pw = 0.0
        for i in range(n):
            pw += f[i, 0] * v[i, 0] + f[i, 1] * v[i, 1] + tq[i] * w[i]
        if pw > 0.0:
            n_pos += 1
            n_neg = 0
            if n_pos > FIRE_N_DELAY:
                dt = min(dt * FIRE_F_INC, dt_max)
                alpha *= FIRE_FALPHA
        elif pw < 0.0 or n_pos > 0:
            n_pos = 0
            n_neg += 1
            if n_neg > FIRE_N_NEG_MAX:
                break
            if step >= FIRE_N_DELAY:
                if dt * FIRE_F_DEC >= dt_min:
                    dt *= FIRE_F_DEC
                alpha = FIRE_ALPHA0
            # half a step back, then stop; the forces there again, at rest: the dashpots' part of
            # the old ones belonged to the velocities just removed (history untouched)
            _inv2(h, hmid_inv)
            for i in range(n):
                x0 = 0.5 * dt * v[i, 0]
                x1 = 0.5 * dt * v[i, 1]
                s[i, 0] -= hmid_inv[0, 0] * x0 + hmid_inv[0, 1] * x1
                s[i, 1] -= hmid_inv[1, 0] * x0 + hmid_inv[1, 1] * x1
                v[i, 0] = 0.0
                v[i, 1] = 0.0
                w[i] = 0.0
            contact_forces_p(
                s,
                v,
                w,
                radius,
                mass,
                h,
                hdot,
                pi,
                pj,
                pn,
                pft.copy(),
                pfn,
                kn,
                kt,
                eta_fac,
                mu,
                attractive,
                dt,
                False,
                f,
                tq,
                ncont,
                stress,
                peta,
                np.zeros(0),
            )

        # ---- the cell at t + dt (servo components only move it)
        _cell_update(
            Fc,
            mode,
            F_end,
            F_end,
            target,
            sig,
            ctrl,
            sint,
            True,
            step,
            nsteps,
            dt,
            h,
            h_ref,
            h_new,
            hdot,
            hmid,
            hmid_inv,
        )
        if relax_damping > 0.0:
            _local_damping(f, tq, v, w, relax_damping)

        # ---- semi-implicit Euler with the FIRE mixing
        vv = 0.0
        ff = 0.0
        ww = 0.0
        tt = 0.0
        for i in range(n):
            for d in range(2):
                v[i, d] += dt * f[i, d] / mass[i]
                vv += v[i, d] * v[i, d]
                ff += f[i, d] * f[i, d]
            w[i] += dt * tq[i] / inertia[i]
            ww += w[i] * w[i]
            tt += tq[i] * tq[i]
        cv = alpha * np.sqrt(vv / ff) if ff > 0.0 else 0.0
        cw = alpha * np.sqrt(ww / tt) if tt > 0.0 else 0.0
        for i in range(n):
            for d in range(2):
                v[i, d] = (1.0 - alpha) * v[i, d] + cv * f[i, d]
            w[i] = (1.0 - alpha) * w[i] + cw * tq[i]
            x0 = dt * v[i, 0]
            x1 = dt * v[i, 1]
            s[i, 0] += hmid_inv[0, 0] * x0 + hmid_inv[0, 1] * x1
            s[i, 1] += hmid_inv[1, 0] * x0 + hmid_inv[1, 1] * x1
        time_ += dt

        pi, pj, pn, pft, pfn, peta, rb, nfl, narrow = _list_update(
            s,
            radius,
            mass,
            eta_fac,
            h,
            h_ref,
            hmid,
            hmid_inv,
            hdot,
            hb_inv,
            s_build,
            h_build,
            pi,
            pj,
            pn,
            pft,
            pfn,
            peta,
            skin,
            cut,
            flip_thresh,
        )
        flips += nfl
        rebuilds += rb
        if narrow:
            status = 3
            break
        contact_forces_p(
            s,
            v,
            w,
            radius,
            mass,
            h,
            hdot,
            pi,
            pj,
            pn,
            pft,
            pfn,
            kn,
            kt,
            eta_fac,
            mu,
            attractive,
            dt,
            True,
            f,
            tq,
            ncont,
            stress,
            peta,
            slip_work,
        )
        _sigma(stress, h, sig)

        step += 1
        if (step % check_every == 0) or step == nsteps:
            if not _all_finite(s, v, w):
                status = 2
                break
            if cancel[0] != 0:  # set from another thread: the task was cancelled
                status = 4
                break
            rf, rt = _stored_residuals(
                s, v, w, radius, mass, h, pi, pj, pn, pft, kn, kt, eta_fac, mu, attractive, dt, sigma0
            )
            serr = _servo_error(mode, sig, target, sigma0)
            if rf < tol and rt < tol and serr < servo_tol:
                status = 0
                break
    if status == 1 or status == 0:
        # the stored state's accelerations, for the drive that follows
        contact_forces_p(
            s,
            v,
            w,
            radius,
            mass,
            h,
            hdot,
            pi,
            pj,
            pn,
            pft.copy(),
            pfn,
            kn,
            kt,
            eta_fac,
            mu,
            attractive,
            dt0,
            False,
            f,
            tq,
            ncont,
            stress,
            peta,
            np.zeros(0),
        )
        for i in range(n):
            for d in range(2):
                a[i, d] = f[i, d] / mass[i]
                b[i, d] = 0.0
            wa[i] = tq[i] / inertia[i]
            wb[i] = 0.0
    for r in range(2):
        for q in range(2):
            hdot_out[r, q] = hdot[r, q] if step > 0 else hdot_out[r, q]
    res[RES_STEPS] = step
    res[RES_STATUS] = status
    res[RES_RF] = rf
    res[RES_RT] = rt
    res[RES_SERVO] = serr
    res[RES_REBUILDS] = rebuilds
    res[RES_FLIPS] = flips
    res[RES_DT] = dt
    res[RES_TIME] = time_
    res[RES_SLIP_WORK] = slip_work[0]
    return pi, pj, pn, pft, pfn, res
