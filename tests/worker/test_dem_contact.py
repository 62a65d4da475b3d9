"""Contact law and integrators on hand-made configurations (closed forms, conservation laws)."""

import math

import numpy as np
import pytest

from worker import kernels as K
from worker import rve
from worker.params import DemParams

L = 0.05  # cell side [m], wide enough for 2 (2 r_max + skin)


def two_discs(params, gap=1e-4, v0=0.1, r=3e-3):
    x = np.array([[0.02, 0.025], [0.02 + 2 * r + gap, 0.025]])
    v = np.array([[v0 / 2, 0.0], [-v0 / 2, 0.0]])
    return rve.make_state(x, np.array([r, r]), np.eye(2) * L, params, v=v)


def dragged_pair(mu=0.4, d=1e-5, vt=0.01, r=3e-3):
    """Disc j pressed on disc i with overlap d, moving along t = (0, 1) at vt: (params, state, v)."""
    p = DemParams(n=2, mu=mu, damping=0.5)
    x = np.array([[0.02, 0.025], [0.02 + 2 * r - d, 0.025]])
    st = rve.make_state(x, np.array([r, r]), np.eye(2) * L, p)
    return p, st, np.array([[0.0, 0.0], [0.0, vt]])


def hold(state, nsteps, **kw):
    """Advance at fixed cell (no drive)."""
    F = state.F
    return rve.advance(state, {"xx": F[0, 0], "xy": F[0, 1], "yx": F[1, 0], "yy": F[1, 1]}, nsteps, **kw)


@pytest.mark.slow
@pytest.mark.parametrize("integrator,dtf", [("gear", 0.01), ("verlet", 0.01)])
def test_restitution_matches_damped_oscillator(integrator, dtf):
    # linear spring-dashpot with the viscous pull allowed: e = exp(-zeta pi / sqrt(1 - zeta^2))
    zeta = 0.3
    p = DemParams(n=2, damping=zeta, mu=0.0, integrator=integrator, dt_factor=dtf, attractive=True)
    st = two_discs(p)
    v_in = st.v[1, 0] - st.v[0, 0]
    st, _ = hold(st, 8000)
    v_out = st.v[1, 0] - st.v[0, 0]
    e = abs(v_out / v_in)
    e_exact = math.exp(-zeta * math.pi / math.sqrt(1 - zeta**2))
    assert v_out > 0  # separating
    # measured: gear -0.11 %, verlet +0.13 % at dt = 0.01 t_c (the force jumps at separation)
    assert e == pytest.approx(e_exact, rel=2e-3)


def test_no_attraction_option_clips_pull():
    # with clipping the discs leave earlier, with a larger restitution than the closed form
    zeta = 0.3
    p = DemParams(n=2, damping=zeta, mu=0.0, dt_factor=0.02, attractive=False)
    st = two_discs(p)
    v_in = st.v[1, 0] - st.v[0, 0]
    st, _ = hold(st, 4000)
    e = abs((st.v[1, 0] - st.v[0, 0]) / v_in)
    assert e > math.exp(-zeta * math.pi / math.sqrt(1 - zeta**2)) * 1.01


@pytest.mark.parametrize("integrator", ["gear", "verlet"])
def test_energy_conserved_without_damping(integrator):
    # 20 frictionless discs in a gas with many collisions, zeta = 0: total energy is conserved
    p = DemParams(n=20, damping=0.0, mu=0.0, integrator=integrator)
    rng = np.random.default_rng(3)
    side = 5
    x = (np.stack(np.meshgrid(np.arange(side), np.arange(4)), -1).reshape(-1, 2) + 0.5) * 0.012
    h = np.diag([side * 0.012, 4 * 0.012])
    radius = rng.uniform(4.0e-3, 5.0e-3, 20)
    v = rng.normal(0.0, 0.3, (20, 2))
    st = rve.make_state(x, radius, h, p, v=v)
    e0 = rve.energy(st)["total"]
    mass = np.pi * p.rho * radius**2
    p0 = (mass[:, None] * st.v).sum(axis=0)
    # No force acts on a disc but a contact's, so a disc whose velocity changed over a chunk of
    # steps collided in it: count those (free flight would leave every velocity's bits alone).
    collisions = 0
    for _ in range(200):
        v_before = st.v.copy()
        st, _ = hold(st, 200)
        collisions += int(np.count_nonzero(np.any(st.v != v_before, axis=1)))
    e1 = rve.energy(st)["total"]
    assert st.dem_steps == 40000
    # measured 284 disc-chunks for gear (its step is a third of Verlet's), 739 for verlet
    assert collisions >= 100, collisions
    # measured drift over 40000 steps at the default dt: gear 1e-4 .. 1e-3, verlet 3e-3
    assert abs(e1 - e0) / e0 < 5e-3
    # pair forces are equal and opposite: momentum is conserved to round-off
    p1 = (mass[:, None] * st.v).sum(axis=0)
    scale = (mass[:, None] * np.abs(st.v)).sum()
    assert np.abs(p1 - p0).max() < 1e-12 * scale


@pytest.mark.slow
def test_coulomb_limit_exact():
    # disc j pressed on disc i with overlap d and dragged sideways: f_t grows by k_t v_t dt per
    # step until it sits exactly at mu f_n
    r, d, vt = 3e-3, 1e-5, 0.01
    p, st, v = dragged_pair(d=d, vt=vt, r=r)
    f = np.zeros((2, 2))
    t = np.zeros(2)
    nc = np.zeros(2, dtype=np.int64)
    stress = np.zeros((2, 2))
    pft = np.zeros(st.pi.shape[0])
    pfn = np.zeros_like(pft)
    dt = st.dt
    ft_hist = []
    fn = p.kn * d  # no normal relative velocity: no dashpot
    for _ in range(int(p.mu * fn / (p.kt * vt * dt)) + 20):
        K.contact_forces(
            st.s,
            v,
            st.w,
            st.radius,
            st.mass,
            st.h,
            np.zeros((2, 2)),
            st.pi,
            st.pj,
            st.pn,
            pft,
            pfn,
            p.kn,
            p.kt,
            2 * p.damping * math.sqrt(p.kn),
            p.mu,
            True,
            dt,
            True,
            f,
            t,
            nc,
            stress,
        )
        ft_hist.append(pft[0])
    assert pfn[0] == pytest.approx(fn, rel=1e-12)
    assert ft_hist[0] == pytest.approx(p.kt * vt * dt, rel=1e-12)
    assert ft_hist[-1] == pytest.approx(p.mu * pfn[0], rel=1e-14)
    # force on i points along the motion of j (+y)
    assert f[0, 1] == pytest.approx(p.mu * fn, rel=1e-12) and f[1, 1] == pytest.approx(-p.mu * fn, rel=1e-12)
    # torques a f_t on both discs, a = r - d/2 the lever arm to the contact point
    a = r - 0.5 * d
    assert t[0] == pytest.approx(a * p.mu * pfn[0], rel=1e-9) and t[1] == pytest.approx(a * p.mu * pfn[0], rel=1e-9)


def test_sliding_disc_under_integration_slides_at_mu_fn():
    # integrated: two overlapping discs spinning the same way, so their surfaces slide against each
    # other while the overlap pushes them apart. The tangential force saturates at mu f_n while the
    # contact is compressed; once the dashpot pulls (net tension, the attractive option) the contact
    # carries no friction at all: the Coulomb cap is mu max(f_n, 0)
    p = DemParams(n=2, mu=0.3, damping=0.9, rho=2600.0)
    r = 3e-3
    d = 2e-5
    x = np.array([[0.02, 0.025], [0.02 + 2 * r - d, 0.025]])
    st = rve.make_state(x, np.array([r, r]), np.eye(2) * L, p)
    st.w[:] = [50.0, 50.0]  # both spin the same way: their surfaces slide against each other
    st.pft[:] = 0.0
    seen = {"slide": 0, "tension": 0}
    for k in range(1, 40):
        st2, _ = hold(st, k)
        _, _, _, _, pfn2, pft2 = rve.contact_state(st2)
        fn, ft = pfn2[0], pft2[0]
        assert abs(ft) <= p.mu * max(fn, 0.0) * (1 + 1e-12)
        if fn > 0 and abs(ft) == pytest.approx(p.mu * fn, rel=1e-9):
            seen["slide"] += 1
        if fn < 0:
            assert ft == 0.0
            seen["tension"] += 1
    # both regimes were crossed (measured with Verlet, the default: 2 steps at the sliding limit,
    # then 20 under tension)
    assert seen["slide"] >= 2 and seen["tension"] >= 3


def test_no_friction_under_net_tension_hand_case():
    # one pair, overlap 1e-5, separating at 1 m/s with tangential history 10 N/m: the dashpot
    # term exceeds the spring, f_n = k_n delta - eta v_n < 0, so the cap mu max(f_n, 0) is 0
    p = DemParams(n=2, mu=0.5, damping=0.9, attractive=True)
    r = 3e-3
    delta = 1e-5
    x = np.array([[0.02, 0.025], [0.02 + 2 * r - delta, 0.025]])
    st = rve.make_state(x, np.array([r, r]), np.eye(2) * L, p)
    st.v[:] = [[-0.5, 0.0], [0.5, 0.0]]
    st.pft[:] = 10.0
    f, t, nc, sigma, pfn, pft = rve.contact_state(st)
    m = st.mass
    eta = 2 * p.damping * math.sqrt(p.kn * m[0] * m[1] / (m[0] + m[1]))
    fn = p.kn * delta - eta * 1.0
    assert fn < 0
    assert pfn[0] == pytest.approx(fn, rel=1e-12)
    assert pft[0] == 0.0 and t[0] == 0.0 and t[1] == 0.0
    assert f[0, 1] == 0.0 and f[0, 0] == pytest.approx(-fn, rel=1e-12)  # f on i = -f_n n: pulled towards j (+x)
    # the same pair approaching: compressive, friction capped at mu f_n = 0.5 (k_n delta + eta)
    st.v[:] = -st.v
    _, _, _, _, pfn, pft = rve.contact_state(st)
    assert pfn[0] == pytest.approx(p.kn * delta + eta, rel=1e-12)
    assert pft[0] == pytest.approx(min(10.0, p.mu * pfn[0]), rel=1e-12)


def test_love_stress_hand_computed():
    # three discs, two contacts with chosen overlaps and tangential history
    p = DemParams(n=3, mu=0.5, damping=0.5)
    r = np.array([3e-3, 4e-3, 3.5e-3])
    d01, d02 = 1e-5, 2e-5
    x0 = np.array([0.02, 0.02])
    x1 = x0 + np.array([r[0] + r[1] - d01, 0.0])
    ang = math.radians(120.0)
    x2 = x0 + (r[0] + r[2] - d02) * np.array([math.cos(ang), math.sin(ang)])
    st = rve.make_state(np.array([x0, x1, x2]), r, np.eye(2) * L, p)
    keys = list(zip(st.pi.tolist(), st.pj.tolist()))
    ft = {(0, 1): 0.2 * p.kn * d01, (0, 2): -0.3 * p.kn * d02}
    for c, k in enumerate(keys):
        st.pft[c] = ft.get(k, 0.0)
    _, _, _, sigma, _, _ = rve.contact_state(st)
    expect = np.zeros((2, 2))
    for j, dd, a in ((1, d01, 0.0), (2, d02, ang)):
        n = np.array([math.cos(a), math.sin(a)])
        t = np.array([-n[1], n[0]])
        l = (r[0] + r[j] - dd) * n
        fc = -p.kn * dd * n + ft[(0, j)] * t  # force on disc 0 from disc j
        expect += np.outer(fc, l)
    expect /= L * L
    np.testing.assert_allclose(sigma, expect, rtol=1e-12, atol=0)
    assert sigma[0, 0] < 0 and sigma[1, 1] < 0  # compression is negative
    assert abs(sigma[0, 1] - sigma[1, 0]) > 0  # skew part present away from equilibrium


def test_affine_drive_gives_no_kick():
    # a gas of separated discs: changing the drive rate or direction leaves v~ unchanged, bitwise
    p = DemParams(n=4)
    x = np.array([[0.01, 0.01], [0.035, 0.01], [0.01, 0.035], [0.035, 0.035]])
    v = np.array([[0.01, 0.0], [0.0, 0.02], [-0.01, 0.01], [0.0, -0.01]])
    st = rve.make_state(x, np.full(4, 3e-3), np.eye(2) * L, p, v=v)
    a, _ = rve.advance(st, {"xx": 1.01, "yy": 0.99, "xy": 0.0, "yx": 0.0}, 50)
    b, _ = rve.advance(a, {"xx": 0.99, "yy": 1.0, "xy": 0.02, "yx": 0.0}, 10)
    np.testing.assert_array_equal(a.v, v)
    np.testing.assert_array_equal(b.v, v)
    # positions follow x = h s with s advanced by h^-1 v~ dt: the fluctuation displacement is v~ t
    # s advances by h_mid^-1 v~ dt, h_mid the mid-step cell of each step
    dt = st.dt
    F1 = np.array([[1.01, 0.0], [0.0, 0.99]])
    ds = np.zeros((4, 2))
    for k in range(50):
        hm = 0.5 * ((np.eye(2) + (F1 - np.eye(2)) * k / 50) + (np.eye(2) + (F1 - np.eye(2)) * (k + 1) / 50)) @ st.h_ref
        ds += v @ np.linalg.inv(hm).T * dt
    d_s = a.s - st.s
    d_s -= np.round(d_s)
    np.testing.assert_allclose(d_s, ds, rtol=1e-9, atol=1e-15)


@pytest.mark.parametrize(
    "kw,field",
    [
        (dict(n=1), "n"),
        (dict(r_min=-1e-3), "r_min"),
        (dict(r_min=3e-3, r_max=2e-3), "r_max"),
        (dict(mu=-0.1), "mu"),
        (dict(kappa=0.0), "kappa"),
        (dict(integrator="gear", dt_factor=0.1), "dt_factor"),
        (dict(integrator="verlet", dt_factor=0.3), "dt_factor"),
        (dict(kappa=float("nan")), "kappa"),
        (dict(integrator="euler"), "integrator"),
        (dict(damping=1.0), "damping"),
    ],
)
def test_bad_parameters_are_refused(kw, field):
    with pytest.raises(ValueError, match=field):
        DemParams(**kw)


def test_bad_drives_are_refused():
    p = DemParams(n=2)
    st = two_discs(p)
    with pytest.raises(ValueError, match="invert"):
        rve.drive(st, np.array([[1.0, 0.0], [0.0, -0.1]]))
    with pytest.raises(ValueError, match="F_target"):
        rve.drive(st, np.array([[np.nan, 0.0], [0.0, 1.0]]))
    with pytest.raises(ValueError, match="narrow"):
        rve.make_state(np.zeros((2, 2)), np.array([3e-3, 3e-3]), np.eye(2) * 0.012, p)
    bad = st.copy()
    bad.s[0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        rve.drive(bad, np.eye(2))


def test_frictional_dissipation_of_a_dragged_contact_in_closed_form():
    """One contact pressed (f_n = k_n d, no normal motion) and dragged sideways at v_t for N
    steps: the spring takes k_t v_t dt per step until it sits at the cap mu f_n, and every step
    after that slips. The sliding work is the cap times the slip, mu f_n (v_t dt N - mu f_n / k_t);
    the plain contact_forces (no accumulator) gives the same forces."""
    d, vt = 1e-5, 0.01
    p, st, v = dragged_pair(d=d, vt=vt)
    dt = st.dt
    fn = p.kn * d
    cap = p.mu * fn
    N = int(cap / (p.kt * vt * dt)) + 50
    out = {}
    for with_acc in (False, True):
        f, t, nc, stress = np.zeros((2, 2)), np.zeros(2), np.zeros(2, dtype=np.int64), np.zeros((2, 2))
        pft, pfn = np.zeros(st.pi.shape[0]), np.zeros(st.pi.shape[0])
        acc = np.zeros(1 if with_acc else 0)
        for _ in range(N):
            K.contact_forces_p(
                st.s, v, st.w, st.radius, st.mass, st.h, np.zeros((2, 2)), st.pi, st.pj, st.pn, pft, pfn,
                p.kn, p.kt, 2 * p.damping * math.sqrt(p.kn), p.mu, True, dt, True, f, t, nc, stress,
                np.zeros(0), acc,
            )  # fmt: skip
        out[with_acc] = (f.copy(), pft.copy(), acc.copy())
    np.testing.assert_array_equal(out[True][0], out[False][0])
    np.testing.assert_array_equal(out[True][1], out[False][1])
    assert out[True][2][0] == pytest.approx(cap * (vt * dt * N - cap / p.kt), rel=1e-9)
    assert out[False][2].size == 0


def test_a_drive_reports_its_sliding_work():
    """The drive's sliding work is >= 0, 0 without friction, and the relaxation adds to it."""
    p = DemParams(n=40, seed=1)
    st, _ = rve.prepare(p)
    F = np.eye(2)
    F[1, 1] = 1.0 - 2e-3
    r = rve.drive(st, F, inertial_number=1e-3)
    assert 0.0 < r.extra["slip_work_drive"] <= r.extra["slip_work"]
    st0 = st.copy()
    st0.params = st0.params.replace(mu=0.0)
    r0 = rve.drive(st0, F, inertial_number=1e-3)
    assert r0.extra["slip_work_drive"] == 0.0 == r0.extra["slip_work"]
