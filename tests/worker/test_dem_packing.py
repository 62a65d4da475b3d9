"""Dense packings: preparation, symmetry of the periodic cell, determinism, state round trips."""

import numpy as np
import pytest

from worker import kernels as K
from worker import rve
from worker.io import load_state, save_state
from worker.params import DemParams
from worker.state import RVEState


def test_preparation_is_isotropic_and_in_equilibrium(prepared):
    st = prepared(100)
    p = st.params
    ms = rve.measure(st)
    sym = 0.5 * (ms.sigma + ms.sigma.T)
    np.testing.assert_allclose(sym / p.sigma0, -np.eye(2), atol=p.servo_tol)
    assert max(ms.residual_force, ms.residual_torque) < 1.5 * p.tol
    np.testing.assert_allclose(st.F, np.eye(2), atol=1e-15)
    # frictionless compaction: dense. Measured at N = 100: phi 0.851, 0.844, 0.854, 0.849, 0.852
    # for seeds 1-5; LAMMPS, same model: 0.848-0.850 at N = 400. The band is the seeds' range
    # widened by their spread.
    assert 0.84 < ms.phi < 0.86
    assert ms.z_nr > 3.9  # isostatic frictionless packings have z close to 4


@pytest.mark.slow
def test_relaxed_packing_gains_no_kinetic_energy(prepared):
    st = prepared(400)
    ke0 = rve.measure(st).kinetic_energy
    st2, info = rve.advance(st, {"xx": 1.0, "xy": 0.0, "yx": 0.0, "yy": 1.0}, 20000)
    ke1 = rve.measure(st2).kinetic_energy
    assert info.status == 0
    # elastic energy per disc scale: sigma0 * mean overlap * diameter; KE stays far below it and does not grow
    assert ke1 <= max(ke0, 1e-30) * 1.0 + 1e-12 * st.params.sigma0 * st.area


def _forces(st):
    f, t, nc, sigma, pfn, pft = rve.contact_state(st)
    return f, t, sigma


def _fscale(st):
    """Mean contact force: net forces of an equilibrated packing are cancellations of these."""
    pfn = rve.contact_state(st)[4]
    return np.abs(pfn[pfn != 0]).mean()


def test_shift_by_cell_vector_and_relabel_change_no_force(prepared):
    st = prepared(100)
    f0, t0, s0 = _forces(st)
    # shift every disc by a cell vector: the pair list is rebuilt from scratch, history by key
    sh = st.copy()
    sh.s = sh.s + np.array([1.0, 0.0])
    K.wrap(sh.s, sh.pi, sh.pj, sh.pn)
    f1, t1, s1 = _forces(sh)
    np.testing.assert_allclose(f1, f0, rtol=0, atol=1e-11 * _fscale(st))
    np.testing.assert_allclose(s1, s0, rtol=0, atol=1e-12 * st.params.sigma0)
    # relabel discs with a permutation
    rng = np.random.default_rng(0)
    perm = rng.permutation(st.n)
    inv = np.argsort(perm)
    rl = st.copy()
    for name in ("s", "v", "a", "b", "w", "wa", "wb", "radius", "s_build"):
        setattr(rl, name, getattr(st, name)[perm].copy())
    pi, pj = inv[st.pi], inv[st.pj]
    sw = pi > pj
    pn = st.pn.copy()
    pn[sw] = -pn[sw]
    pft = st.pft.copy()  # f_t acts on i along t(i->j); swapping i and j keeps the sign (t flips with n)
    a, b = np.where(sw, pj, pi), np.where(sw, pi, pj)
    order = np.lexsort((pn[:, 1], pn[:, 0], b, a))
    rl.pi, rl.pj, rl.pn, rl.pft, rl.pfn = a[order], b[order], pn[order], pft[order], st.pfn[order]
    f2, t2, s2 = _forces(rl)
    np.testing.assert_allclose(f2, f0[perm], rtol=0, atol=1e-11 * _fscale(st))
    np.testing.assert_allclose(t2, t0[perm], rtol=0, atol=1e-11 * _fscale(st) * st.params.r_max)
    np.testing.assert_allclose(s2, s0, rtol=0, atol=1e-12 * st.params.sigma0)


def test_rigid_rotation_rotates_stress(prepared):
    st = prepared(100)
    _, _, s0 = _forces(st)
    th = 0.37
    R = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    ro = st.copy()
    ro.h = R @ st.h
    ro.v = st.v @ R.T
    ro.hdot = R @ st.hdot
    _, _, s1 = _forces(ro)
    np.testing.assert_allclose(s1, R @ s0 @ R.T, rtol=0, atol=1e-10 * np.abs(s0).max())


def _pairs_brute(s, radius, h, skin):
    """Every (i < j, image n in [-2, 2]^2) within r_i + r_j + skin, by brute force, sorted."""
    out = []
    for i in range(len(s)):
        for j in range(i + 1, len(s)):
            rc = radius[i] + radius[j] + skin
            for n0 in range(-2, 3):
                for n1 in range(-2, 3):
                    d = h @ (s[j] + (n0, n1) - s[i])
                    if d @ d < rc * rc:
                        out.append((i, j, n0, n1))
    return sorted(out)


@pytest.mark.parametrize(
    "n, tilt, aspect",
    [(60, 0.0, 1.0), (150, 0.45, 1.3), (150, -0.55, 0.7), (12, 0.3, 1.0), (40, 0.5, 2.5)],
)
def test_pair_list_is_every_pair_within_the_cutoff(n, tilt, aspect):
    """build_pairs against brute force over 25 images, on sheared and stretched cells: three or
    more bins per axis (one image per neighbour bin) and fewer (nine images per candidate; the
    12-disc cell and the long thin one have 2 bins along an axis)."""
    rng = np.random.default_rng(n)
    L = 2.0 * np.sqrt(n)
    h = np.array([[L / aspect, tilt * L], [0.05 * L / aspect, aspect * L]])  # area about L^2
    radius = rng.uniform(0.6, 1.2, n)
    s = rng.random((n, 2))
    skin = 0.3
    w1, w2 = K._perp_widths(h)
    cut = 2 * radius.max() + skin
    nbins = (int(w1 // cut), int(w2 // cut))
    pi, pj, pn = K.build_pairs(s, radius, h, skin)
    got = [(int(a), int(b), int(c), int(d)) for a, b, (c, d) in zip(pi, pj, pn)]
    assert got == _pairs_brute(s, radius, h, skin)
    assert len(got) > n  # a dense enough cloud that the lists are not trivially empty
    if n == 12 or aspect > 2:
        assert min(nbins) < 3
    else:
        assert min(nbins) >= 3


def test_cell_reduction_changes_no_force(prepared):
    # a sheared cell (tilt 0.8) and its Lees-Edwards reduced twin carry the same forces
    st = prepared(100)
    sh = st.copy()
    sh.h = sh.h @ np.array([[1.0, 0.8], [0.0, 1.0]])
    ni, nj, nn = K.build_pairs(np.mod(sh.s, 1.0), sh.radius, sh.h, sh.params.skin)
    sh.s = np.mod(sh.s, 1.0)
    sh.pi, sh.pj, sh.pn, sh.pft, sh.pfn = ni, nj, nn, np.zeros(len(ni)), np.zeros(len(ni))
    f0, t0, s0 = _forces(sh)
    red = sh.copy()
    flips = K.reduce_cell(red.h, red.h_ref, red.h.copy(), red.hdot, red.s, red.pn, 0.6)
    assert flips == 1
    K.wrap(red.s, red.pi, red.pj, red.pn)
    f1, t1, s1 = _forces(red)
    np.testing.assert_allclose(red.F, sh.F, atol=1e-14)
    np.testing.assert_allclose(f1, f0, rtol=0, atol=1e-11 * _fscale(st))
    np.testing.assert_allclose(s1, s0, rtol=0, atol=1e-12 * st.params.sigma0)


def test_drive_is_deterministic_and_reports(prepared):
    st = prepared(100)
    F = np.array([[1.0, 0.0], [0.0, 0.999]])
    a = rve.drive(st, F)
    b = rve.drive(st, F)
    assert a.state.content_hash() == b.state.content_hash()
    np.testing.assert_array_equal(a.P, b.P)
    assert a.converged and a.residual < st.params.tol
    np.testing.assert_allclose(a.F, F, atol=1e-14)
    J = np.linalg.det(F)
    np.testing.assert_allclose(a.P, J * a.sigma @ np.linalg.inv(F).T, rtol=1e-14)
    assert a.dem_steps == a.extra["nsteps"] + a.extra["relax_steps"]
    # the input state is untouched
    assert st.content_hash() == prepared(100).content_hash()


def test_preparation_is_deterministic():
    p = DemParams(n=40, seed=7)
    a, _ = rve.prepare(p)
    b, _ = rve.prepare(p)
    assert a.content_hash() == b.content_hash()


def test_state_round_trip_lossless(prepared, tmp_path):
    st = prepared(100)
    d = st.to_dict()
    assert all(isinstance(v, np.ndarray) and v.dtype != object for v in d.values())
    back = RVEState.from_dict(d)
    assert back.content_hash() == st.content_hash()
    save_state(tmp_path / "s.npz", st)
    assert load_state(tmp_path / "s.npz").content_hash() == st.content_hash()
    bad = dict(d)
    bad["s"] = d["s"][:5]
    with pytest.raises(ValueError, match="array s"):
        RVEState.from_dict(bad)
    # an object array (pickle) is refused on load
    np.savez(tmp_path / "evil.npz", **{**d, "s": np.array([object()], dtype=object)})
    with pytest.raises(ValueError):
        load_state(tmp_path / "evil.npz")


@pytest.mark.slow
def test_simple_shear_through_flips(prepared):
    # simple shear beyond tilt 0.6 reduces the cell; F keeps growing continuously
    from worker import element

    st = prepared(100)
    res = element.run_test(st, "shear", 0.8, points=8)
    gam = [c["E"][0][1] for c in res["curves"]]
    np.testing.assert_allclose(gam, np.linspace(0, 0.8, 9), atol=1e-12)
    qp = np.mean([c["q_over_p"] for c in res["curves"][3:]])
    # steady shear: q/p >= mu* = |sigma_xy|/p, which LAMMPS gives as 0.29 for N = 400 at I = 1e-3.
    # Measured here at N = 100 from gamma 0.3 on: 0.279, 0.287, 0.345, 0.322, 0.294 for seeds 1-5
    # (100 discs are noisy); the band is that range widened by 0.03.
    assert 0.25 < qp < 0.375
    assert abs(res["state"].h_ref[0, 1]) > 0  # the reference cell was reduced along the way


def test_love_stress_symmetric_at_equilibrium(prepared):
    # torque balance with the lever arms to the contact point makes the skew part vanish with R
    st = prepared(100)
    r = rve.drive(st, np.array([[1.0, 0.0], [0.0, 0.998]]), tol=1e-9)
    ms = rve.measure(r.state)
    assert r.converged
    assert np.any(r.state.pft != 0.0)  # tangential forces are present
    assert abs(ms.skew) < 1e-7 * st.params.sigma0
