"""Gauss-point recipe (docs/design.md section 2) on the analytic stand-in, whose tangent is known.

Tolerances. The stand-in is piecewise linear in the strain increment as long as the deviator's
principal axes stay fixed (coaxial paths): then radial return is exact and the finite
difference of two plastic (or two elastic) straight paths is exactly C_ep : Delta (or C : Delta),
up to rounding (checked to 1e-9 relative). The xx and yy perturbations of an isochoric
diag(1, -1) loading are coaxial. The xy and yx perturbations rotate the deviator: along a path
of max-abs length h the flow direction m turns by O(G h / q), so the finite difference differs
from the tangent at the start by a relative O(G h / q); the tests allow G h / q with
h = (variation or base increment) + eps.
"""

import sys
import types

import numpy as np
import pytest

from worker import gauss, models, standin
from worker.acoustic import min_detq
from worker.gauss import GaussOptions, evaluate_point

G0 = np.diag([1.0, -1.0])  # isochoric loading direction, coaxial with the deviator
I2 = np.eye(2)
PARAMS = standin.StandinParams(bulk_modulus=5.0e6, shear_modulus=3.0e6, friction=0.5, hardening=2.0e5)
A_YIELD = 0.5 * 1.0e5 / (2 * 3.0e6)  # q = 2 G a reaches M p0 = 0.5e5
DF_INC = 1.0e-3  # macro increment |F_{n+1} - F_n|


def committed(params=PARAMS):
    """Plastic committed state at F_n = I + 2 a_y G0, reached by loading along G0."""
    return standin.drive(standin.initial_state(params), I2 + 2 * A_YIELD * G0).state


@pytest.fixture(scope="module")
def plastic():
    return committed()


def q_of(state):
    return standin._pq(state.sigma)[2]


def check_tangent(D, ref, shear_tol):
    """Coaxial columns (xx, yy) to rounding, shear columns (xy, yx) to shear_tol, relative."""
    scale = np.max(np.abs(ref))
    err = np.abs(D - ref) / scale
    assert err[:, :, 0, 0].max() < 1e-9 and err[:, :, 1, 1].max() < 1e-9
    assert err[:, :, 0, 1].max() < shear_tol and err[:, :, 1, 0].max() < shear_tol


# --------------------------------------------------------------------------- stand-in model


def test_elastic_response_is_closed_form():
    s0 = standin.initial_state(PARAMS)
    F = I2 + np.array([[1e-4, 3e-4], [-1e-4, -2e-4]])
    r = standin.drive(s0, F)
    e = 0.5 * ((F - I2) + (F - I2).T)
    expected = PARAMS.sigma_init + np.einsum("ijkl,kl->ij", standin.elastic_tangent(PARAMS), e)
    np.testing.assert_allclose(r.P, expected, rtol=1e-12)
    np.testing.assert_array_equal(r.P, r.sigma)
    assert (r.residual, r.converged, r.dem_steps) == (0.0, True, 0)
    assert r.extra["nsteps"] == standin.steps_for(s0, F) == 30
    assert r.state is not s0 and np.array_equal(s0.F, I2)


@pytest.mark.parametrize("nsteps", [None, 1, 7])
def test_isochoric_plastic_path_is_closed_form_for_any_substep(nsteps):
    G, K, M, H = 3.0e6, 5.0e6, 0.5, 2.0e5
    den = G + M * K * M + H
    a = 3 * A_YIELD
    r = standin.drive(standin.initial_state(PARAMS), I2 + a * G0, nsteps=nsteps)
    q = 2 * G * A_YIELD + 2 * G * (1 - G / den) * (a - A_YIELD)
    p = 1.0e5 + 2 * G * K * M / den * (a - A_YIELD)
    np.testing.assert_allclose(r.sigma, -p * I2 + q * G0, rtol=1e-12)
    assert r.state.alpha == pytest.approx(2 * G / den * (a - A_YIELD), rel=1e-12)
    assert abs(r.extra["yield_function"]) < 1e-9 * q


def test_state_dict_roundtrip_is_lossless(plastic):
    d = plastic.to_dict()
    assert all(isinstance(v, np.ndarray) and v.dtype == np.float64 for v in d.values())
    back = standin.StandinState.from_dict(d)
    for k, v in back.to_dict().items():
        assert v.tobytes() == d[k].tobytes(), k
    F = plastic.F + 1e-4 * G0
    assert standin.drive(back, F).P.tobytes() == standin.drive(plastic, F).P.tobytes()
    with pytest.raises(ValueError, match="unknown"):
        standin.StandinState.from_dict({**d, "bogus": np.zeros(1)})


def test_state_is_immutable(plastic):
    with pytest.raises(ValueError):
        plastic.eps_p[0, 0] = 1.0


@pytest.mark.parametrize(
    "field,value,match",
    [
        ("bulk_modulus", -1.0, "bulk_modulus"),
        ("shear_modulus", 0.0, "shear_modulus"),
        ("friction", 1.0, "friction"),
        ("dilatancy", -0.1, "dilatancy"),
        ("cohesion", -1.0, "cohesion"),
        ("hardening", -1.0e9, "hardening"),
        ("substep", 0.0, "substep"),
        ("sigma_init", np.array([[1e5, 0.0], [0.0, 1e5]]), "sigma_init"),
    ],
)
def test_params_validation(field, value, match):
    with pytest.raises(ValueError, match=match):
        standin.StandinParams(**{field: value})


def test_drive_validation(plastic):
    with pytest.raises(ValueError, match="nsteps"):
        standin.drive(plastic, plastic.F, nsteps=0)
    with pytest.raises(ValueError, match="F_target"):
        standin.drive(plastic, np.eye(3))
    with pytest.raises(ValueError, match="inertial_number"):
        standin.drive(plastic, plastic.F, inertial_number=-1.0)


def test_registry():
    assert models.MODELS == {"dem": "worker.rve:drive", "standin": "worker.standin:drive"}
    assert models.get_drive("standin") is standin.drive
    with pytest.raises(ValueError, match="model: unknown"):
        models.get_drive("nope")


# --------------------------------------------------------------------------- rate tangent


@pytest.mark.parametrize("dilatancy", [None, 0.1])
def test_rate_tangent_is_elastoplastic_under_plastic_loading(dilatancy):
    params = standin.StandinParams(
        bulk_modulus=5.0e6, shear_modulus=3.0e6, friction=0.5, dilatancy=dilatancy, hardening=2.0e5
    )
    Sn = committed(params)
    opts = GaussOptions()
    res = evaluate_point("standin", Sn, Sn.F, Sn.F + DF_INC * G0, opts)
    Cep = standin.elastoplastic_tangent(res.state)
    h = opts.df * DF_INC + opts.eps
    check_tangent(res.D, Cep, params.shear_modulus * h / q_of(res.state))
    C = standin.elastic_tangent(params)
    assert np.max(np.abs(res.D - C)) > 0.3 * np.max(np.abs(C))  # not the elastic tangent
    if dilatancy is not None:  # non-associated: D has no major symmetry, and none is imposed
        assert np.max(np.abs(res.D - res.D.transpose(2, 3, 0, 1))) > 0.05 * np.max(np.abs(C))
    assert min_detq(res.D).min == pytest.approx(min_detq(Cep).min, rel=1e-2)
    assert res.converged and res.method == "rate" and not res.fallback_used
    assert [r.label for r in res.runs] == ["base", "variation"] + [f"perturbation:{k}" for k in gauss.KL_ORDER]
    assert len({r.nsteps for r in res.runs[1:]}) == 1 and res.nsteps == res.runs[1].nsteps


def test_rate_tangent_is_elastic_on_unloading(plastic):
    res = evaluate_point("standin", plastic, plastic.F, plastic.F - DF_INC * G0, GaussOptions())
    assert standin.yield_function(res.state) < 0
    np.testing.assert_allclose(res.D, standin.elastic_tangent(PARAMS), rtol=0, atol=1e-9 * PARAMS.bulk_modulus)


def test_eps_ratio():
    Sn = standin.initial_state(PARAMS)
    F_trial = I2 + np.array([[2e-4, -5e-4], [1e-4, 3e-4]])
    opts = GaussOptions(df=0.02, eps=1e-6)
    expected = 1e-6 / (0.02 * 5e-4)
    assert gauss.eps_ratio(I2, F_trial, opts) == pytest.approx(expected, rel=1e-12)
    res = evaluate_point("standin", Sn, I2, F_trial, opts)
    assert res.eps_ratio == pytest.approx(expected, rel=1e-12)
    np.testing.assert_allclose(res.F_V, F_trial + 0.02 * (F_trial - I2))
    for method in ("algorithmic", "condensed"):
        assert evaluate_point("standin", Sn, I2, F_trial, GaussOptions(method=method)).eps_ratio is None


def test_large_eps_ratio_loses_the_loading_direction(plastic):
    """eps >> df |dF|: the yy perturbation unloads while the variation loads plastically.

    Both paths are coaxial, so with h = df |dF| the column is exactly
    (C : (h G0 + eps D^yy) - C_ep : h G0) / eps = C : D^yy + (h / eps) (C - C_ep) : G0.
    """
    opts = GaussOptions(eps=1e-3)
    res = evaluate_point("standin", plastic, plastic.F, plastic.F + DF_INC * G0, opts)
    assert res.eps_ratio == pytest.approx(100.0)
    C, Cep = standin.elastic_tangent(PARAMS), standin.elastoplastic_tangent(res.state)
    h = opts.df * DF_INC
    expected = C[:, :, 1, 1] + h / opts.eps * np.einsum("ijkl,kl->ij", C - Cep, G0)
    np.testing.assert_allclose(res.D[:, :, 1, 1], expected, rtol=0, atol=1e-9 * PARAMS.bulk_modulus)
    col = res.D[:, :, 1, 1]
    # and so the "tangent" is the elastic one, not the elasto-plastic: with h / eps = 1e-2 the
    # column's distance to C is 0.136 times its distance to C_ep here (the closed form above)
    assert np.max(np.abs(col - C[:, :, 1, 1])) < 0.2 * np.max(np.abs(col - Cep[:, :, 1, 1]))


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_fallback_direction_on_zero_increment(plastic, sign):
    # eps well below the variation step df * floor = 1e-5, so no perturbation reverses the branch
    opts = GaussOptions(fallback_direction=sign * 2.0 * G0, fallback_floor=1e-3, eps=1e-6)
    res = evaluate_point("standin", plastic, plastic.F, plastic.F, opts)
    assert res.fallback_used and res.eps_ratio is None
    np.testing.assert_allclose(res.F_V, plastic.F + opts.df * 1e-3 * sign * G0, rtol=0, atol=1e-15)
    if sign > 0:  # the scene's loading direction continues plastic loading
        h = opts.df * opts.fallback_floor + opts.eps
        check_tangent(res.D, standin.elastoplastic_tangent(res.state), PARAMS.shear_modulus * h / q_of(res.state))
    else:  # a reversed scene direction unloads
        np.testing.assert_allclose(res.D, standin.elastic_tangent(PARAMS), rtol=0, atol=1e-9 * PARAMS.bulk_modulus)
    assert not evaluate_point("standin", plastic, plastic.F, plastic.F + DF_INC * G0, opts).fallback_used


# --------------------------------------------------------------------------- other methods


def test_algorithmic_tangent(plastic):
    opts = GaussOptions(method="algorithmic")
    res = evaluate_point("standin", plastic, plastic.F, plastic.F + DF_INC * G0, opts)
    Cep = standin.elastoplastic_tangent(plastic)
    check_tangent(res.D, Cep, PARAMS.shear_modulus * (DF_INC + opts.eps) / q_of(plastic))
    assert [r.label for r in res.runs] == ["base"] + [f"algorithmic:{k}" for k in gauss.KL_ORDER]
    assert res.nsteps == res.runs[0].nsteps  # same step count as the base run
    unl = evaluate_point("standin", plastic, plastic.F, plastic.F - DF_INC * G0, opts)
    np.testing.assert_allclose(unl.D, standin.elastic_tangent(PARAMS), rtol=0, atol=1e-9 * PARAMS.bulk_modulus)


def test_condensed_tangent(plastic, monkeypatch):
    res = evaluate_point("standin", plastic, plastic.F, plastic.F + DF_INC * G0, GaussOptions(method="condensed"))
    np.testing.assert_array_equal(res.D, standin.condensed_tangent(res.state))
    assert len(res.runs) == 1
    fake = types.ModuleType("_fake_rve_model")
    fake.drive = standin.drive  # no steps_for, no condensed_tangent
    monkeypatch.setitem(sys.modules, "_fake_rve_model", fake)
    monkeypatch.setitem(models.MODELS, "fake", "_fake_rve_model:drive")
    with pytest.raises(NotImplementedError, match="condensed_tangent"):
        evaluate_point("fake", plastic, plastic.F, plastic.F + DF_INC * G0, GaussOptions(method="condensed"))
    with pytest.raises(NotImplementedError, match="steps_for"):
        gauss.tangent_nsteps("fake", plastic, plastic.F, plastic.F + DF_INC * G0, GaussOptions())
    # without steps_for the perturbations reuse the variation's reported step count
    r_fake = evaluate_point("fake", plastic, plastic.F, plastic.F + DF_INC * G0, GaussOptions())
    r_real = evaluate_point("standin", plastic, plastic.F, plastic.F + DF_INC * G0, GaussOptions())
    assert r_fake.D.tobytes() == r_real.D.tobytes()


# --------------------------------------------------------------------------- purity and farm


def test_result_depends_only_on_committed_state_and_F(plastic):
    before = plastic.to_dict()
    opts = GaussOptions()
    F_trial = plastic.F + DF_INC * G0
    a = evaluate_point("standin", plastic, plastic.F, F_trial, opts)
    evaluate_point("standin", plastic, plastic.F, plastic.F - 3 * DF_INC * G0 + 1e-3, opts)  # another trial
    b = evaluate_point("standin", plastic, plastic.F, F_trial, opts)
    assert a.P.tobytes() == b.P.tobytes() and a.D.tobytes() == b.D.tobytes()
    for k, v in plastic.to_dict().items():
        assert v.tobytes() == before[k].tobytes(), k


def test_farm_decomposition_matches_evaluate_point(plastic):
    """The plan's runs executed separately, tangent runs in any order, and combined from their
    summaries (what a farm task returns) give evaluate_point's bits, for every method."""
    F_n, F_trial = plastic.F, plastic.F + DF_INC * G0
    for method in ("rate", "algorithmic", "condensed"):
        opts = GaussOptions(method=method)
        p = gauss.plan(F_n, F_trial, opts)
        base = gauss.run("standin", p.runs[0], plastic, opts)
        results = {"base": gauss.summary(base)}
        for r in reversed(p.tangent_runs):
            start = plastic if r.start == "committed" else base.state
            results[r.label] = gauss.summary(gauss.run("standin", r, start, opts))
        got = gauss.combine(p, results)
        ref = evaluate_point("standin", plastic, F_n, F_trial, opts)
        assert got.D.tobytes() == ref.D.tobytes() and got.P.tobytes() == ref.P.tobytes(), method
        assert [r.label for r in got.runs] == [r.label for r in ref.runs]
    # the single-run helpers are the plan's runs
    opts = GaussOptions()
    base = gauss.base_step("standin", plastic, F_trial, opts)
    nsteps = gauss.tangent_nsteps("standin", base.state, F_n, F_trial, opts)
    perts = {
        kl: gauss.perturbation_run("standin", base.state, F_n, F_trial, kl, opts) for kl in reversed(gauss.KL_ORDER)
    }
    var = gauss.variation_run("standin", base.state, F_n, F_trial, opts)
    assert var.extra["nsteps"] == nsteps and all(r.extra["nsteps"] == nsteps for r in perts.values())
    D = gauss.assemble_rate_tangent(var.P, [perts[kl].P for kl in gauss.KL_ORDER], opts.eps)
    assert D.tobytes() == evaluate_point("standin", plastic, F_n, F_trial, opts).D.tobytes()


def test_relative_eps_follows_the_increment(plastic):
    """eps_relative = r: eps = r df max|dF| within [eps_floor, eps_cap]; the tangent is that of
    the plastic branch at any increment (a cut-back does not make eps dominate the variation)."""
    Cep = standin.elastoplastic_tangent(plastic)
    for inc in (DF_INC, DF_INC / 64):
        opts = GaussOptions(eps_relative=0.1, eps_floor=1e-12, eps_cap=1e-3, fallback_floor=1e-8)
        res = evaluate_point("standin", plastic, plastic.F, plastic.F + inc * G0, opts)
        assert res.eps == pytest.approx(0.1 * opts.df * inc, rel=1e-12)
        assert res.eps_ratio == pytest.approx(0.1, rel=1e-12)
        # coaxial columns to the rounding of P over eps (eps = 1.6e-9 at the small increment)
        err = np.abs(res.D - Cep) / np.max(np.abs(Cep))
        assert err[:, :, 0, 0].max() < 1e-7 and err[:, :, 1, 1].max() < 1e-7
        shear = PARAMS.shear_modulus * 1.1 * opts.df * inc / q_of(res.state)
        assert err[:, :, 0, 1].max() < shear and err[:, :, 1, 0].max() < shear
        absolute = evaluate_point(
            "standin", plastic, plastic.F, plastic.F + inc * G0, GaussOptions(fallback_floor=1e-8)
        )
        assert absolute.eps_ratio == pytest.approx(2e-5 / (opts.df * inc))  # 2 at DF_INC, 128 at 1/64
    # floor and cap
    lo = GaussOptions(eps_relative=1e-3, eps_floor=1e-7)
    assert gauss.perturbation_size(I2, I2 + 1e-4 * G0, lo) == 1e-7
    hi = GaussOptions(eps_relative=1e3, eps_cap=3e-5)
    assert gauss.perturbation_size(I2, I2 + 1e-2 * G0, hi) == 3e-5
    # a zero increment: relative to the fallback increment
    fb = GaussOptions(eps_relative=0.5, eps_floor=1e-12, fallback_floor=1e-3)
    assert gauss.perturbation_size(I2, I2, fb) == pytest.approx(0.5 * fb.df * 1e-3)
    with pytest.raises(ValueError, match="eps_floor"):
        GaussOptions(eps_floor=1e-4, eps_cap=1e-5)
    with pytest.raises(ValueError, match="eps_relative"):
        GaussOptions(eps_relative=0.0)


def test_no_tangent():
    res = evaluate_point(
        "standin", standin.initial_state(PARAMS), I2, I2 + 1e-4 * G0, GaussOptions(), need_tangent=False
    )
    assert res.D is None and len(res.runs) == 1 and res.eps_ratio is None


@pytest.mark.parametrize(
    "field,value",
    [
        ("method", "secant"),
        ("df", 0.0),
        ("eps", -1e-5),
        ("inertial_iter", float("nan")),
        ("inertial_tangent", 0.0),
        ("tol", -1.0),
        ("max_relax_steps", -1),
        ("max_relax_steps", 2.5),
        ("fallback_direction", np.zeros((2, 2))),
        ("fallback_direction", np.ones(3)),
        ("fallback_floor", 0.0),
    ],
)
def test_bad_options_raise_naming_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        GaussOptions(**{field: value})


def test_bad_arguments_raise_naming_the_field(plastic):
    opts = GaussOptions()
    with pytest.raises(ValueError, match="kl"):
        gauss.perturbation_run("standin", plastic, plastic.F, plastic.F, "zz", opts)
    with pytest.raises(ValueError, match="F_trial"):
        evaluate_point("standin", plastic, plastic.F, np.diag([1.0, -1.0]), opts)
    with pytest.raises(ValueError, match="F_prev"):
        evaluate_point("standin", plastic, np.full((2, 2), np.nan), plastic.F, opts)
    with pytest.raises(ValueError, match="model"):
        evaluate_point("nope", plastic, plastic.F, plastic.F, opts)
    with pytest.raises(ValueError, match="P_perturbed"):
        gauss.assemble_rate_tangent(np.zeros((2, 2)), np.zeros((3, 2, 2)), 1e-5)


def test_options_are_hashable_and_normalised():
    o = GaussOptions(fallback_direction=np.array([[0.0, 0.0], [0.0, -4.0]]))
    assert o == GaussOptions() and hash(o) == hash(GaussOptions())
    np.testing.assert_array_equal(o.fallback_increment, np.array([[0.0, 0.0], [0.0, -1e-4]]))
