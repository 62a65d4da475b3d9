"""Tangent D = dP/dF of the DEM cell: the condensed (linearised network) tangent against closed
forms, finite differences of the kernel and the perturbation tangent; the identities of dP/dF.

dP/dF has no minor symmetries. At F = I, with S = P = sigma (the initial stress):
- major symmetry D_iJkL = D_kLiJ holds for a network of sticking contacts with f_t = 0 (a
  prepared sample), and to about sigma0 / k_n relative once f_t != 0;
- C = D - delta_ik S_JL has both minor symmetries (the first from sigma = sigma^T at equilibrium,
  the second from the spin identity);
- spin identity: a rigid rotation W (skew) gives dP = W sigma, D_iJkL W_kL = W_ik sigma_kJ.
Away from F = I: D : (W F) = W P, and d(P F^T) is symmetric.

The kernel's tangential law uses the lever arms to the contact point a = r - delta/2 (as LAMMPS),
so torque and force balance make the Love stress symmetric at equilibrium and the spin identity
holds to the solver's precision for the condensed tangent (with the radii as lever arms it was
off by about 1 % of |W sigma| with friction).
"""

import numpy as np
import pytest

from worker import element, gauss, rve
from worker import kernels as K
from worker.condensed import _contact_matrices, condensed_tangent, contact_network
from worker.params import DemParams

W = np.array([[0.0, -1.0], [1.0, 0.0]])


def _chain(mu, radii=(4e-3, 5e-3, 3e-3), delta=1e-5):
    """Three discs on a line along x, each touching the next (the third the first's image)."""
    p = DemParams(n=3, mu=mu)
    r = np.array(radii)
    L = np.array([r[0] + r[1] - delta, r[1] + r[2] - delta, r[2] + r[0] - delta])
    wx, wy = L.sum(), 0.03
    x = np.array([[1e-3, 1e-2], [1e-3 + L[0], 1e-2], [1e-3 + L[0] + L[1], 1e-2]])
    st = rve.make_state(x, r, np.diag([wx, wy]), p)
    return st, L, wx * wy, p.kn * delta


@pytest.mark.parametrize("mu", [0.5, 0.0])
def test_three_disc_chain_closed_form(mu):
    # equal forces f_n in series: D_xxxx = k_n w_x^2 / (3 S) (softer than the affine k_n sum L^2 / S:
    # the fluctuations relax); the shear of the chain is resisted only by the stress: D_yxyx = sigma_xx
    # = -f_n w_x / S (with friction the spins unload the tangential springs); all else 0.
    st, L, S, fn = _chain(mu)
    kn = st.params.kn
    D, diag = condensed_tangent(st, report=True)
    ref = np.zeros((2, 2, 2, 2))
    ref[0, 0, 0, 0] = kn * L.sum() ** 2 / (3 * S)
    ref[1, 0, 1, 0] = -fn * L.sum() / S
    np.testing.assert_allclose(D, ref, rtol=0, atol=1e-12 * kn)
    np.testing.assert_allclose(rve.measure(st).sigma[0, 0], ref[1, 0, 1, 0], rtol=1e-12)
    assert D[0, 0, 0, 0] < (1 - 1e-3) * kn * np.sum(L**2) / S
    assert diag["mechanisms"] == 0 and diag["rattlers"] == 0
    assert diag["free_spins"] == (3 if mu == 0.0 else 0)
    # the compressed chain buckles: its two transverse modes have negative stiffness
    assert diag["negative_modes"] == 2


@pytest.mark.parametrize("sliding", [False, True])
def test_contact_linearisation_matches_kernel(sliding):
    """K_c, R_c, T_c against finite differences of ``kernels.contact_forces`` (one pair, no damping)."""
    p = DemParams(n=2, damping=0.0)
    r = np.array([4e-3, 3e-3])
    h = np.eye(2) * 0.04
    d = r.sum() - 2e-5
    ang = 0.3
    x = np.array([[0.02, 0.02], [0.02 + d * np.cos(ang), 0.02 + d * np.sin(ang)]])
    st = rve.make_state(x, r, h, p)
    fn0 = p.kn * 2e-5
    st.pft[:] = p.mu * fn0 if sliding else 0.3 * p.mu * fn0
    net = contact_network(st)
    assert net.size == 1 and bool(net.sliding[0]) == sliding
    Kc, Rc, Tc, rc = _contact_matrices(net, p.kn, p.kt, p.mu, "slide")
    n, t = net.n[0], net.t[0]

    def force(dl, wsum):
        # move j by dl (i fixed), spin i and j so that a_i dth_i + a_j dth_j = wsum, over one step dt,
        # a = r - delta/2 the kernel's lever arms to the contact point
        dt = 1.0
        s = st.s.copy()
        s[1] += np.linalg.solve(h, dl)
        v = np.zeros((2, 2))
        v[1] = dl / dt
        a = r - 0.5 * 2e-5
        w = np.array([0.5 * wsum / a[0], 0.5 * wsum / a[1]]) / dt
        f = np.zeros((2, 2))
        tq = np.zeros(2)
        pft = st.pft.copy()
        pfn = np.zeros(pft.shape[0])
        K.contact_forces(
            s,
            v,
            w,
            r,
            st.mass,
            h,
            np.zeros((2, 2)),
            st.pi,
            st.pj,
            st.pn,
            pft,
            pfn,
            p.kn,
            p.kt,
            0.0,
            p.mu,
            True,
            dt,
            True,
            f,
            tq,
            np.zeros(2, dtype=np.int64),
            np.zeros((2, 2)),
        )
        return f[0], pft[0]

    f0, ft0 = force(np.zeros(2), 0.0)
    h_ = 1e-10
    # a sliding contact (f_t = +mu f_n) keeps sliding only if the trial f_t grows faster than the cap
    moves = [(h_ * t, 0.0), (-0.3 * h_ * n + h_ * t, 0.0), (np.zeros(2), -h_), (0.2 * h_ * n + h_ * t, 0.0)]
    if not sliding:
        moves += [(-h_ * n, 0.0), (h_ * n, 0.0), (-h_ * t, 0.0), (np.zeros(2), h_)]
    for dl, ws in moves:
        f1, ft1 = force(dl, ws)
        pred_f = Kc[0] @ dl + Rc[0] * ws
        pred_t = Tc[0] @ dl + rc[0] * ws
        scale = h_ * p.kn
        np.testing.assert_allclose(f1 - f0, pred_f, rtol=0, atol=2e-5 * scale)
        np.testing.assert_allclose(ft1 - ft0, pred_t, rtol=0, atol=2e-5 * scale)


@pytest.fixture(scope="module")
def elastic400(prepared):
    """Perturbation (rate) tangent of a 400-disc sample at F = I in its elastic regime, and B."""
    st = prepared(400)
    # eps far below the strain at which the weakest contacts open or slide (f_min / (k_n <l>),
    # about 2e-6 here) and relaxation far below the stress noise that eps can resolve. The tangent
    # runs are driven over 75 steps (inertial_tangent 1.5e-6): applied in one step (at the default
    # 1.5e-4), the affine kick makes the dashpots of the weakest contacts pull (net tension), and
    # such a contact carries no friction, so it loses its tangential spring: measured err 4e-4
    # and a major-symmetry defect of 0.37 sigma0 then, 2.7e-6 and 2.7e-3 sigma0 with the drive.
    # The relaxations are damped (0.7): undamped, the base run's relaxation to 1e-9 opens two weak
    # contacts of the prepared sample and every tangent run's oscillation closes them again
    # (err 6.6e-5); damped, the tangent runs keep B's network (err 1.7e-6)
    opts = gauss.GaussOptions(eps=2e-7, tol=1e-9, fallback_floor=1e-5, inertial_tangent=1.5e-6, relax_damping=0.7)
    res = gauss.evaluate_point("dem", st, np.eye(2), np.eye(2), opts)
    assert res.converged and res.fallback_used
    assert all(r.contacts_gained == 0 and r.contacts_lost == 0 for r in res.runs[1:])
    return res


def test_condensed_matches_perturbation_tangent_400(elastic400):
    res = elastic400
    D, diag = condensed_tangent(res.state, report=True)
    assert diag["mechanisms"] == 0 and diag["sliding_contacts"] == 0 and diag["negative_modes"] == 0
    assert diag["rattlers"] >= round(rve.measure(res.state).rattlers * 400)
    # reached: 3e-6 of max|D| (5e-3 sigma0). The error is the relaxation noise (R < 1e-9) over eps
    # plus the forward-difference curvature over eps = 2e-7; at eps = 2e-6 weak contacts open or
    # slide and the error grows to 1e-3, at tol = 1e-8 it is 5e-5 (docs/stability.md).
    err = np.abs(res.D - D).max() / np.abs(D).max()
    assert err < 2e-5, err


def test_condensed_matches_static_central_differences(prepared):
    """(P(F + eps) - P(F - eps)) / (2 eps), each affine + relaxed at a slow rate, on 100 discs."""
    st = rve.relax(prepared(100), tol=1e-9)[0]
    eps = 1e-7
    Dfd = np.zeros((2, 2, 2, 2))
    for kl in range(4):
        Ps = []
        for sgn in (1.0, -1.0):
            F = np.eye(2)
            F.reshape(4)[kl] += sgn * eps
            r = rve.drive(st, F, inertial_number=1.5e-4, tol=1e-9)
            assert r.converged and r.contacts_gained == 0 and r.contacts_lost == 0
            Ps.append(r.P)
        Dfd[:, :, kl // 2, kl % 2] = (Ps[0] - Ps[1]) / (2 * eps)
    D = condensed_tangent(st)
    assert np.abs(D - Dfd).max() < 1e-4 * np.abs(D).max()


def _identities_at_identity(D, sigma):
    s0 = 1.0e5
    Dm = D.reshape(4, 4)
    C = D - np.einsum("ik,JL->iJkL", np.eye(2), sigma)
    return {
        "major": np.abs(Dm - Dm.T).max() / s0,
        "minor_first": np.abs(C - C.transpose(1, 0, 2, 3)).max() / s0,
        "minor_second": np.abs(C - C.transpose(0, 1, 3, 2)).max() / s0,
        "spin": np.abs(np.einsum("iJkL,kL->iJ", D, W) - W @ sigma).max() / s0,
        "D_minor": np.abs(D - D.transpose(0, 1, 3, 2)).max() / s0,
    }


@pytest.mark.parametrize("which", ["perturbation", "condensed"])
def test_symmetries_at_identity(elastic400, which):
    res = elastic400
    sigma = res.base.sigma
    D = res.D if which == "perturbation" else condensed_tangent(res.state)
    m = _identities_at_identity(D, sigma)
    # D itself has no minor symmetry: its defect is the initial stress, about sigma0
    assert m["D_minor"] > 0.5
    # in units of sigma0 (|W sigma| = sigma0, max|D| = 0.9 k_n = 900 sigma0). Reached with the
    # contact-point lever arms a = r - delta/2: major 3e-7 (condensed) / 1e-3 (perturbation: its
    # relaxation noise over eps, about sigma0/k_n); minor and spin 1e-10 (condensed) / 5e-5
    # (perturbation).
    assert m["major"] < 0.02
    tol = 1e-8 if which == "condensed" else 1e-3
    assert m["minor_first"] < tol
    assert m["minor_second"] < tol
    assert m["spin"] < tol


def test_spin_identity_exact_without_friction(elastic400):
    st = elastic400.state.copy()
    st.params = st.params.replace(mu=0.0)
    D, diag = condensed_tangent(st, report=True)
    assert diag["free_spins"] == 400 - diag["rattlers"]
    m = _identities_at_identity(D, rve.measure(st).sigma)
    assert m["spin"] < 1e-4 and m["minor_first"] < 1e-4 and m["minor_second"] < 1e-4
    assert m["major"] < 1e-3


def test_identities_away_from_identity(prepared):
    # a relaxed state after 1 % of drained biaxial compression: f_t != 0, F != I
    st = prepared(100)
    res = element.run_test(st, "biaxial", 0.01, points=1)
    s = rve.relax(res["state"], control=element.control_for("biaxial", 0.01, st.params.sigma0), tol=1e-8)[0]
    D, diag = condensed_tangent(s, report=True)
    ms = rve.measure(s)
    F, P = s.F, ms.P
    s0 = st.params.sigma0
    spin = np.abs(np.einsum("iJkL,kL->iJ", D, W @ F) - W @ P).max() / s0
    A = np.einsum("iJkL,mJ->imkL", D, F) + np.einsum("iL,mk->imkL", P, np.eye(2))
    ang = np.abs(A - A.transpose(1, 0, 2, 3)).max() / s0
    major = np.abs(D.reshape(4, 4) - D.reshape(4, 4).T).max()
    assert spin < 0.2 and ang < 0.2
    assert major < st.params.sigma0 / st.params.kn * np.abs(D).max()


def test_stress_depends_only_on_committed_state_and_F(prepared):
    st = prepared(100)
    h0 = st.content_hash()
    opts = gauss.GaussOptions(fallback_direction=((0, 0), (0, -1)))
    F1 = np.array([[1.0, 0.0], [0.0, 1.0 - 1e-3]])
    F2 = np.array([[1.0 + 2e-4, 5e-4], [0.0, 1.0 - 2e-3]])
    a = gauss.evaluate_point("dem", st, np.eye(2), F1, opts)
    gauss.evaluate_point("dem", st, np.eye(2), F2, opts)  # another trial in between
    b = gauss.evaluate_point("dem", st, np.eye(2), F1, opts)
    assert st.content_hash() == h0
    assert a.P.tobytes() == b.P.tobytes()
    assert a.D.tobytes() == b.D.tobytes()
    assert a.state.content_hash() == b.state.content_hash()
    # the same holds for a base run driven twice from one state
    r1 = rve.drive(st, F2)
    r2 = rve.drive(st, F2)
    assert r1.P.tobytes() == r2.P.tobytes()


def test_condensed_method_through_gauss(elastic400, prepared):
    st = prepared(100)
    opts = gauss.GaussOptions(method="condensed")
    r = gauss.evaluate_point("dem", st, np.eye(2), np.eye(2) + np.diag([0.0, -1e-4]), opts)
    np.testing.assert_array_equal(r.D, condensed_tangent(r.state))
    assert len(r.runs) == 1


def test_bad_input_is_refused(prepared):
    st = prepared(100)
    with pytest.raises(ValueError, match="sliding"):
        condensed_tangent(st, sliding="maybe")
    with pytest.raises(ValueError, match="state"):
        condensed_tangent(np.eye(2))


def test_condensed_fast_path_gives_the_full_paths_bits_and_the_full_path_is_deterministic(elastic400):
    """Without ``report`` the mechanism search is skipped when one LU solve passes its checks: on a
    jammed cell (no mechanism) that is the same D as with the search, bit for bit. On a cell that
    lost its network (8 mechanisms) the fast path falls back to the search, whose sparse eigen
    solver starts from a fixed vector: two calls give the same bits."""
    from worker.io import load_state

    D_fast = condensed_tangent(elastic400.state)
    D_full, diag = condensed_tangent(elastic400.state, report=True)
    assert diag["mechanisms"] == 0 and diag["solver"] == "splu"
    assert D_fast.tobytes() == D_full.tobytes()
    unjammed = load_state(__import__("pathlib").Path(__file__).parents[1] / "data" / "unjammed-400.npz")
    a = condensed_tangent(unjammed)
    b, diag = condensed_tangent(unjammed, report=True)
    assert diag["mechanisms"] > 0
    assert a.tobytes() == b.tobytes() == condensed_tangent(unjammed).tobytes()


@pytest.mark.parametrize("sliding", ["slide", "stick"])
def test_compiled_assembly_equals_the_numpy_reference(prepared, sliding):
    """The compiled per-contact assembly (condensed._assemble_kernel) against the einsum reference,
    on a state driven 1 % in biaxial compression without relaxation (sliding contacts present)."""
    from worker import condensed

    st = prepared(100)
    F = np.diag([1.0 / 0.99, 0.99])
    driven, _ = rve.advance(st, {"xx": F[0, 0], "xy": 0.0, "yx": 0.0, "yy": F[1, 1]}, 2000)
    a = condensed.assemble(driven, sliding=sliding)
    b = condensed.assemble_reference(driven, sliding=sliding)
    if sliding == "slide":
        assert a[4]["sliding_contacts"] > 0
    for x, y in zip(a[:4], b[:4]):
        x = x.toarray() if hasattr(x, "toarray") else x
        y = y.toarray() if hasattr(y, "toarray") else y
        assert np.max(np.abs(x - y)) <= 1e-14 * np.max(np.abs(y))
    assert {k: v for k, v in a[4].items() if k != "network"}.keys() == {k for k in b[4] if k != "network"}
