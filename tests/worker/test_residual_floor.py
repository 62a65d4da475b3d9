"""The relaxation residual of an unjammed cell: relative to a force floor set by sigma0, not to
contact forces at the round-off of the positions (worker.kernels.RESIDUAL_FORCE_FLOOR)."""

from pathlib import Path

import numpy as np

from worker import kernels as K
from worker import rve
from worker.io import load_state

DATA = Path(__file__).resolve().parents[1] / "data"


def _arrays(scale):
    """Three discs in a chain 0-1-2 and a closing contact 2-0: every disc has two contacts."""
    radius = np.array([1.0e-3, 1.5e-3, 2.0e-3])
    pi = np.array([0, 1, 2])
    pj = np.array([1, 2, 0])
    pfn = scale * np.array([30.0, 40.0, 0.0])  # contact 2-0 carries only a tangential force
    pft = scale * np.array([0.0, 0.0, -50.0])
    f = scale * np.array([[3.0, -4.0], [0.0, 12.0], [5.0, 0.0]])
    t = scale * np.array([1e-3, -2e-3, 2e-3])
    nc = np.array([2, 2, 2])
    return f, t, radius, pi, pj, pfn, pft, nc


def test_residuals_closed_form_above_and_below_the_floor():
    sigma0 = 1.0e5
    f, t, radius, pi, pj, pfn, pft, nc = _arrays(1.0)
    rms_f = np.sqrt((25.0 + 144.0 + 25.0) / 3.0)
    rms_t = np.sqrt((1e-6 + 4e-6 + 4e-6) / 3.0)
    fm = (30.0 + 40.0 + 50.0) / 3.0  # 40 N, far above 1e-6 sigma0 <r> = 1.5e-4 N
    rf, rt = K.residuals(f, t, radius, pi, pj, pfn, pft, nc, sigma0)
    assert rf == rms_f / fm  # the design's definition, exactly
    np.testing.assert_allclose(rt, rms_t / (fm * radius.mean()), rtol=1e-14)
    # every force 1e-12 times smaller: the relative measure would not change; below the floor the
    # residual is the net force against the floor
    s = 1.0e-12
    f, t, radius, pi, pj, pfn, pft, nc = _arrays(s)
    floor = K.RESIDUAL_FORCE_FLOOR * sigma0 * radius.mean()
    assert fm * s < floor
    rf, rt = K.residuals(f, t, radius, pi, pj, pfn, pft, nc, sigma0)
    np.testing.assert_allclose(rf, s * rms_f / floor, rtol=1e-14)
    np.testing.assert_allclose(rt, s * rms_t / (floor * radius.mean()), rtol=1e-14)
    # no force-carrying contact: 0, as before
    z = np.zeros(3)
    assert K.residuals(f, t, radius, pi, pj, z, z, nc, sigma0) == (0.0, 0.0)


def test_an_unjammed_cell_is_in_equilibrium_and_its_relaxation_ends_at_once():
    """A 400-disc cell of a paper-size FE2 run (smooth biaxial, Gauss point 7 at 7.3 % axial
    strain) that lost its contact network: its stress is 1e-10 sigma0 and the few contacts left
    have overlaps at the round-off of the positions. Against their mean force the net forces
    stay at 1e-2-0.2 (a FIRE relaxation ran its 2e6-step cap there and failed the FE2 step);
    against the floor they are far below the tolerance, and a FIRE relaxation from the state ends
    within its first checks (measured: 200 steps, the second check)."""
    st = load_state(DATA / "unjammed-400.npz")
    p = st.params
    ms = rve.measure(st)
    assert ms.residual_force < p.tol and ms.residual_torque < p.tol
    end, info = rve.relax(st, relax_fire=True)
    assert info.status == 0 and info.steps <= 3 * p.check_every
    # why: the stress and the contact forces left, against the floor
    f, t, nc, sigma, pfn, pft = rve.contact_state(st)
    active = (pfn != 0.0) | (pft != 0.0)
    assert active.sum() > 0
    assert np.max(np.abs(sigma)) < 1e-9 * p.sigma0
    fm = np.mean(np.hypot(pfn[active], pft[active]))
    floor = K.RESIDUAL_FORCE_FLOOR * p.sigma0 * st.radius.mean()
    assert fm < 1e-3 * floor
    nr = nc >= 2
    relative = np.sqrt(np.mean(np.sum(f[nr] ** 2, axis=1))) / fm
    assert relative > 1e-3  # the measure without the floor: far above tol
