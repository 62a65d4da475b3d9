"""Scenes against the material-point closed forms; heterogeneous cases; mesh refinement."""

import logging
import time

import numpy as np
import pytest
from macro_reference import S0, point_solution, scene_dict

from macro.run import run_scene
from macro.spec import parse_scene

log = logging.getLogger(__name__)

HOMOGENEOUS = [
    ("oedometer", "smooth"),
    ("oedometer", "rough"),
    ("biaxial", "smooth"),
    ("isochoric", None),
    ("shear", None),
]


@pytest.mark.parametrize("scene,platen", HOMOGENEOUS)
@pytest.mark.parametrize("fbar", [False, True])
def test_scene_equals_material_point(scene, platen, fbar):
    strain = 0.2 if scene == "shear" else 0.1
    spec = parse_scene(scene_dict(scene, platen, nx=3, ny=4, strain=strain, steps=4, fbar=fbar))
    res = run_scene(spec)
    assert res.finished
    assert res.step0_residual < 1e-14  # P(I) = -sigma0 I balances the pressure exactly
    W, H = spec.mesh.width, spec.mesh.height
    for rec in res.steps:
        e = rec.load_factor * strain
        F_ref, s_ref = point_solution(scene, e)
        scale = np.abs(s_ref).max()
        np.testing.assert_allclose(rec.F, np.broadcast_to(F_ref, rec.F.shape), rtol=0, atol=1e-10)
        np.testing.assert_allclose(rec.sigma, s_ref, rtol=0, atol=1e-9 * scale)
        np.testing.assert_allclose(rec.E, F_ref - np.eye(2), rtol=0, atol=1e-10)
        assert rec.E_v == pytest.approx(np.linalg.det(F_ref) - 1.0, abs=1e-10)
        s1, s2 = np.linalg.eigvalsh(s_ref)[::-1]
        assert rec.p == pytest.approx(-(s1 + s2) / 2, rel=1e-9)
        assert rec.q == pytest.approx((s1 - s2) / 2, rel=1e-9, abs=1e-6)
        if scene == "shear":
            # top reaction along x = sigma_xy times the (unchanged) top length
            assert rec.displacement == pytest.approx(e * H, rel=1e-12, abs=1e-15)
            assert rec.reaction == pytest.approx(s_ref[0, 1] * W, rel=1e-9, abs=1e-6)
        else:
            assert rec.displacement == pytest.approx(-e * H, rel=1e-12, abs=1e-15)
            assert rec.reaction == pytest.approx(s_ref[1, 1] * W * F_ref[0, 0], rel=1e-9)
            assert rec.platen_stress == pytest.approx(s_ref[1, 1], rel=1e-9)
    if scene == "biaxial":
        assert res.final.sigma[0, 0] == pytest.approx(-S0, rel=1e-9)


def test_anisotropic_biaxial_not_uniform_error_reported(record_property):
    kf, phi = 5.0e7, 30.0
    d = scene_dict("biaxial", "smooth", nx=6, ny=6, strain=0.05, steps=5)
    d["material"]["neo-hookean"].update(fibre_modulus=kf, fibre_angle=phi)
    res = run_scene(parse_scene(d))
    assert res.finished
    rec = res.final
    F = rec.F
    spread = np.ptp(F.reshape(len(F), 4), axis=0).max()
    assert spread > 1e-3, "an inclined fibre under smooth platens must give a non-uniform field"
    law = dict(kf=kf, phi=np.radians(phi))
    F_ref, s_ref = point_solution("biaxial", 0.05, **law)
    err_syy = abs(rec.sigma[1, 1] - s_ref[1, 1]) / abs(s_ref[1, 1])
    err_exx = abs(rec.E[0, 0] - (F_ref[0, 0] - 1.0)) / abs(F_ref[0, 0] - 1.0)
    record_property("rel_error_sigma_yy", err_syy)
    record_property("rel_error_E_xx", err_exx)
    log.info("anisotropic biaxial: spread of F %.3e, error sigma_yy %.3e, E_xx %.3e", spread, err_syy, err_exx)
    print(
        f"\nanisotropic biaxial vs material point: F spread {spread:.3e}, rel. error sigma_yy "
        f"{err_syy:.3e}, E_xx {err_exx:.3e}"
    )
    # the lateral pressure still holds on average. The field is not homogeneous, so the single
    # material point is only an estimate: measured 1.08e-3 in sigma_yy and 1.36e-2 in E_xx on
    # this 6 x 6 mesh. The band keeps the error of a non-uniform field (above 2e-4: a field
    # that stayed uniform would agree to round-off) and catches a wrong fibre law or pressure
    # load (several per cent).
    assert 2e-4 < err_syy < 5e-3
    assert err_exx < 5e-2
    assert rec.sigma[0, 0] == pytest.approx(-S0, rel=0.05)


def test_rough_biaxial_heterogeneous_and_converges_under_refinement(record_property):
    reactions = []
    for n in (2, 4, 8, 16):
        res = run_scene(
            parse_scene(scene_dict("biaxial", "rough", nx=n, ny=n, strain=0.05, steps=2)), store_fields=(n == 4)
        )
        assert res.finished
        reactions.append(res.final.reaction)
        if n == 4:
            F = res.final.F
            assert np.ptp(F[:, 0, 0]) > 1e-2  # the rough platen restrains lateral expansion
            assert np.abs(F[:, 0, 1]).max() > 1e-3
    diffs = np.abs(np.diff(reactions))
    record_property("reactions", reactions)
    print(f"\nrough biaxial platen reaction [N/m] for n = 2, 4, 8, 16: {reactions}; differences {diffs}")
    assert np.all(diffs[1:] < 0.6 * diffs[:-1])
    # and differs from the homogeneous answer by more than the discretisation error
    _, s_ref = point_solution("biaxial", 0.05)
    F_ref = point_solution("biaxial", 0.05)[0]
    homog = s_ref[1, 1] * 0.05 * F_ref[0, 0]
    assert abs(reactions[-1] - homog) > 10 * diffs[-1]


def test_mesh_32x32_solves_in_seconds(record_property):
    spec = parse_scene(scene_dict("biaxial", "rough", nx=32, ny=32, strain=0.1, steps=20, tol=1e-8))
    t = time.perf_counter()
    res = run_scene(spec, store_fields=False)
    dt = time.perf_counter() - t
    record_property("wall_time_s", dt)
    print(f"\n32 x 32 rough biaxial, 20 steps: {dt:.2f} s, Newton iterations {res.newton()}")
    assert res.finished
    assert dt < 20.0


def test_fbar_cures_volumetric_locking():
    """Nearly incompressible (K/G = 1000) rough biaxial: plain Q4 locks on coarse meshes, F-bar does not."""

    def reaction(n, fbar):
        d = scene_dict("biaxial", "rough", nx=n, ny=n, strain=0.05, steps=2, fbar=fbar, tol=1e-9)
        d["material"]["neo-hookean"]["bulk_modulus"] = 2.0e10
        return run_scene(parse_scene(d), store_fields=False).final.reaction

    plain = reaction(2, False) / reaction(8, False)
    fbar = reaction(2, True) / reaction(8, True)
    print(f"\nreaction ratio 2x2 / 8x8, K/G = 1000: plain Q4 {plain:.3f}, F-bar {fbar:.3f}")
    assert plain > 3.0
    assert abs(fbar - 1.0) < 0.05
