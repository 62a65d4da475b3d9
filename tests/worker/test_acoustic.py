"""Acoustic tensor of a dP/dF tangent: closed forms, brute-force references, validation."""

import math

import numpy as np
import pytest

from worker import acoustic
from worker.acoustic import acoustic_tensor, detq, detq_coefficients, min_detq

LAM, MU = 3.0e7, 2.0e7  # Lame constants [N/m]
D2 = np.eye(2)
THETAS = np.linspace(0.0, math.pi, 2001)


def isotropic(lam=LAM, mu=MU):
    """D_iJkL = lam d_iJ d_kL + mu (d_ik d_JL + d_iL d_Jk)."""
    return lam * np.einsum("ij,kl->ijkl", D2, D2) + mu * (
        np.einsum("ik,jl->ijkl", D2, D2) + np.einsum("il,jk->ijkl", D2, D2)
    )


def normal(t):
    return np.array([math.cos(t), math.sin(t)])


def softened(theta0, beta):
    """Isotropic D minus beta g (x) N0 (x) g (x) N0, g the unit vector perpendicular to N0.

    Q(N) = Q_iso(N) - beta (N0.N)^2 g g^T; for beta = mu,
    det Q(phi) = mu (lam + 2 mu) sin^2 phi (1 + (1 - mu / (lam + 2 mu)) cos^2 phi),
    phi = theta - theta0: zero at N0 only, positive elsewhere.
    """
    N0 = normal(theta0)
    g = np.array([-N0[1], N0[0]])
    return isotropic() - beta * np.einsum("i,j,k,l->ijkl", g, N0, g, N0)


def brute_min(D, n=20001):
    t = np.linspace(0.0, math.pi, n)
    f = detq(D, t)
    return float(f.min()), float(t[np.argmin(f)])


def test_isotropic_detq_is_closed_form_at_every_angle():
    expected = (LAM + 2 * MU) * MU
    np.testing.assert_allclose(detq(isotropic(), THETAS), expected, rtol=1e-13)
    Q = acoustic_tensor(isotropic(), THETAS)
    assert Q.shape == (THETAS.size, 2, 2)
    # Q = mu I + (lam + mu) N N: eigenvalues mu and lam + 2 mu
    np.testing.assert_allclose(np.linalg.eigvalsh(Q), np.broadcast_to([MU, LAM + 2 * MU], (THETAS.size, 2)), rtol=1e-13)
    # the quartic is expected * (c^2 + s^2)^2
    np.testing.assert_allclose(detq_coefficients(isotropic()), expected * np.array([1, 0, 2, 0, 1]), rtol=1e-14, atol=0)
    r = min_detq(isotropic())
    assert r.min == pytest.approx(expected, rel=1e-13)
    assert not r.unstable
    assert 0.0 <= r.theta < math.pi


@pytest.mark.parametrize("theta0", [0.0, 0.3, 0.7, math.pi / 2, 2.2, 3.0])
def test_loss_of_ellipticity_at_known_angle(theta0):
    D = softened(theta0, MU)
    phi = THETAS - theta0
    ratio = 1.0 - MU / (LAM + 2 * MU)
    expected = MU * (LAM + 2 * MU) * np.sin(phi) ** 2 * (1 + ratio * np.cos(phi) ** 2)
    np.testing.assert_allclose(detq(D, THETAS), expected, rtol=0, atol=1e-9 * MU * LAM)
    r = min_detq(D)
    assert r.unstable
    assert abs(r.min) <= 1e-9 * MU * LAM
    # f ~ K phi^2 near the minimum: rounding of f by 1e-16 K moves theta by ~1e-8
    assert abs(math.remainder(r.theta - theta0, math.pi)) < 1e-6
    np.testing.assert_allclose(r.N, normal(r.theta))
    np.testing.assert_allclose(r.n, r.N)


def test_stable_and_unstable_sides_of_the_critical_softening():
    theta0 = 1.1
    stable = min_detq(softened(theta0, 0.99 * MU))
    assert not stable.unstable and stable.min > stable.noise_band
    unstable = min_detq(softened(theta0, 1.01 * MU))
    # det Q(N0) = (lam + 2 mu)(mu - beta): the minimum is at most that
    assert unstable.unstable
    assert unstable.min <= (LAM + 2 * MU) * (MU - 1.01 * MU) * (1 - 1e-12)


def test_noise_band_default_and_explicit():
    D = softened(0.4, MU)
    r = min_detq(D)
    assert r.noise_band == pytest.approx(acoustic.DEFAULT_REL_NOISE * np.max(np.abs(D)) ** 2)
    assert min_detq(D, rel_noise=0.0).noise_band == 0.0
    # a tiny positive margin above a noise band of 0 is stable, inside a band it is flagged
    Dp = softened(0.4, MU * (1 - 1e-9))
    assert not min_detq(Dp, noise_band=0.0).unstable
    assert min_detq(Dp, noise_band=1e-3 * MU * LAM).unstable


@pytest.mark.parametrize("seed", range(60))
def test_min_matches_dense_sampling_for_random_nonsymmetric_D(seed):
    rng = np.random.default_rng(seed)
    D = rng.normal(size=(2, 2, 2, 2))
    if seed % 2:
        D += 2.0 * isotropic(1.0, 1.0)  # mostly elliptic cases too
    r = min_detq(D)
    fmin, tmin = brute_min(D)
    scale = np.max(np.abs(D)) ** 2
    # the exact minimum is below every sample and within the sampling error (f'' h^2 / 8)
    assert r.min <= fmin + 1e-13 * scale
    assert r.min >= fmin - 1e-7 * scale
    assert r.min == pytest.approx(detq(D, r.theta), abs=1e-13 * scale)
    # the coefficient form reproduces det Q exactly (up to rounding) everywhere
    a = detq_coefficients(D)
    c, s = np.cos(THETAS), np.sin(THETAS)
    quartic = sum(a[m] * c ** (4 - m) * s**m for m in range(5))
    np.testing.assert_allclose(quartic, detq(D, THETAS), rtol=0, atol=1e-13 * scale)


def test_initial_stress_term_shifts_detq():
    S = np.array([[-3.0e6, 1.0e6], [1.0e6, -1.0e6]])  # symmetric stress-like term [N/m]
    D = isotropic() + np.einsum("ik,jl->ijkl", D2, S)
    sN = np.einsum(
        "tj,jl,tl->t", np.stack([np.cos(THETAS), np.sin(THETAS)], 1), S, np.stack([np.cos(THETAS), np.sin(THETAS)], 1)
    )
    # Q = Q_iso + (N.S.N) I
    np.testing.assert_allclose(detq(D, THETAS), (MU + sN) * (LAM + 2 * MU + sN), rtol=1e-12)
    w, v = np.linalg.eigh(S)
    r = min_detq(D)
    assert r.min == pytest.approx((MU + w[0]) * (LAM + 2 * MU + w[0]), rel=1e-12)
    assert abs(abs(r.N @ v[:, 0]) - 1.0) < 1e-12


def test_band_normal_and_angle_to_major():
    theta0 = 0.5
    D = softened(theta0, MU)
    F = np.array([[1.05, 0.2], [0.0, 0.9]])
    r = min_detq(D, F=F)
    t0 = np.array([-math.sin(r.theta), math.cos(r.theta)])  # reference band line
    assert abs(r.n @ (F @ t0)) < 1e-12  # the current normal is normal to the current band line
    assert np.linalg.norm(r.n) == pytest.approx(1.0)
    sigma = np.diag([-1.0e5, -2.0e5])  # yy most compressive: the major direction is y
    r = min_detq(D, sigma=sigma)
    assert r.angle_to_major == pytest.approx(math.pi / 2 - theta0, abs=1e-6)
    assert min_detq(D).angle_to_major is None
    assert math.isnan(min_detq(D, sigma=-1e5 * D2).angle_to_major)


def test_normalised_by_reference():
    ref = min_detq(isotropic()).min
    r = min_detq(softened(0.3, 0.5 * MU), reference=ref)
    assert r.normalised == pytest.approx(r.min / ref)
    assert min_detq(isotropic()).normalised is None


def test_sampling_fallback_when_roots_fail(monkeypatch):
    D = np.random.default_rng(7).normal(size=(2, 2, 2, 2))
    good = min_detq(D)
    monkeypatch.setattr(acoustic, "_critical_candidates", lambda a: np.array([0.0]))
    r = min_detq(D)
    assert r.method == "sampling"
    assert r.min == pytest.approx(good.min, abs=1e-12 * np.max(np.abs(D)) ** 2)


def test_validation_names_the_field():
    with pytest.raises(ValueError, match="D: expected shape"):
        min_detq(np.zeros((2, 2, 2)))
    bad = isotropic()
    bad[0, 1, 0, 1] = np.nan
    with pytest.raises(ValueError, match="D: .*finite"):
        min_detq(bad)
    with pytest.raises(ValueError, match="D: .*finite"):
        detq(bad, 0.0)
    with pytest.raises(ValueError, match="theta"):
        detq(isotropic(), np.nan)
    with pytest.raises(ValueError, match="F: det F must be > 0"):
        min_detq(isotropic(), F=np.diag([1.0, -1.0]))
    with pytest.raises(ValueError, match="sigma: expected shape"):
        min_detq(isotropic(), sigma=np.zeros(3))
    with pytest.raises(ValueError, match="reference"):
        min_detq(isotropic(), reference=0.0)
    with pytest.raises(ValueError, match="noise_band"):
        min_detq(isotropic(), noise_band=-1.0)
