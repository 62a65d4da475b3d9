"""Analytic materials: tangent against finite differences, closed-form stress, wrappers."""

import numpy as np
import pytest
from macro_reference import S0, G, K, cauchy

from macro.material import (
    Material,
    MaterialResponse,
    NeoHookean,
    Noisy,
    PerturbedTangent,
    StepLimited,
    neo_hookean_stress,
)

LAWS = [dict(), dict(fibre_modulus=3.0e7, fibre_angle=0.6)]


def _random_F(n, seed=0, amp=0.25):
    rng = np.random.default_rng(seed)
    F = np.eye(2) + amp * rng.standard_normal((n, 2, 2))
    return F[np.linalg.det(F) > 0.3]


@pytest.mark.parametrize("law", LAWS)
def test_tangent_matches_finite_differences_of_P(law):
    F = _random_F(20)
    m = NeoHookean(len(F), G, K, sigma0=S0, **law)
    D = m.evaluate(F, True).D
    h = 1e-6
    Dfd = np.empty_like(D)
    for k in range(2):
        for L in range(2):
            dF = np.zeros((2, 2))
            dF[k, L] = h
            Dfd[..., k, L] = (m.stress(F + dF) - m.stress(F - dF)) / (2 * h)
    err = np.abs(D - Dfd).max() / np.abs(D).max()
    assert err < 1e-8
    # hyperelastic (the prestress derives from -sigma0 (J - 1)): major symmetry, no minor symmetry
    np.testing.assert_allclose(D, D.transpose(0, 3, 4, 1, 2), atol=1e-9 * np.abs(D).max())
    assert np.abs(D - D.transpose(0, 2, 1, 3, 4)).max() > 1e-3 * np.abs(D).max()


@pytest.mark.parametrize("law", LAWS)
def test_stress_is_the_closed_form_cauchy_pulled_back(law):
    F = _random_F(10, seed=1)
    P = neo_hookean_stress(F, G, K, S0, **law)
    ref = dict(kf=law.get("fibre_modulus", 0.0), phi=law.get("fibre_angle", 0.0))
    for Fi, Pi in zip(F, P):
        s = cauchy(Fi, **ref)
        np.testing.assert_allclose(Pi, np.linalg.det(Fi) * s @ np.linalg.inv(Fi).T, rtol=1e-10, atol=1e-6)


def test_prestress_and_small_strain_moduli():
    m = NeoHookean(1, G, K, sigma0=S0)
    I = np.eye(2)[None]
    np.testing.assert_allclose(m.stress(I)[0], -S0 * np.eye(2), atol=1e-9)
    # small strain, from the material itself (Cauchy stress sigma = P F^T / J): the mean stress
    # grows by K tr(eps) from the prestress and the shear stress is G gamma
    e = 1e-7

    def sigma(F):
        return m.stress(F[None])[0] @ F.T / np.linalg.det(F)

    s = sigma(np.diag([1 + e, 1 + e]))
    assert (s[0, 0] + S0) / (2 * e) == pytest.approx(K, rel=1e-5)
    assert s[0, 1] == 0.0
    s = sigma(np.array([[1.0, e], [0.0, 1.0]]))
    assert s[0, 1] / e == pytest.approx(G, rel=1e-5)


def test_response_contract_and_inverted_points():
    m = NeoHookean(3, G, K, sigma0=S0)
    assert isinstance(m, Material)
    F = np.stack([np.eye(2), np.diag([1.0, -1.0]), np.eye(2) * 1.1])
    r = m.evaluate(F, False)
    assert isinstance(r, MaterialResponse) and r.D is None
    assert r.P.shape == (3, 2, 2) and r.P.dtype == np.float64
    assert r.converged.tolist() == [True, False, True]
    with pytest.raises(ValueError, match="shape"):
        m.evaluate(np.eye(2)[None], False)
    with pytest.raises(ValueError, match="shear_modulus"):
        NeoHookean(1, -1.0, K)


def test_wrappers():
    base = NeoHookean(2, G, K, sigma0=S0)
    F = np.stack([np.eye(2), np.diag([1.0, 0.9])])
    r0 = base.evaluate(F, True)
    r = PerturbedTangent(base, 1.5).evaluate(F, True)
    np.testing.assert_allclose(r.D, 1.5 * r0.D)
    np.testing.assert_array_equal(r.P, r0.P)
    lim = StepLimited(base, 0.05)
    assert lim.evaluate(F, False).converged.tolist() == [True, False]
    lim.commit()  # the committed state moves to the last trial
    assert lim.evaluate(F, False).converged.all()
    n1 = Noisy(base, 1e-3, seed=1).evaluate(F, False).P
    n2 = Noisy(base, 1e-3, seed=1).evaluate(F, False).P
    np.testing.assert_array_equal(n1, n2)
    assert 0 < np.abs(n1 - r0.P).max() < 1e-2 * np.abs(r0.P).max()
