"""Newton-Raphson: convergence rates, tangent reuse, noise floor, cut-back and regrowth."""

import numpy as np
import pytest
from macro_reference import point_solution, scene_dict

from macro.material import Noisy, PerturbedTangent, StepLimited
from macro.run import analytic_material
from macro.scenes import problem_from_spec
from macro.solver import solve
from macro.spec import parse_scene


def _setup(scene="biaxial", platen="rough", n=4, strain=0.05, steps=1, **solver):
    spec = parse_scene(scene_dict(scene, platen, nx=n, ny=n, strain=strain, steps=steps, **solver))
    problem = problem_from_spec(spec)
    return spec, problem, analytic_material(spec, problem.mesh.n_points)


def test_quadratic_convergence_with_exact_tangent():
    # one large step of the (heterogeneous) rough biaxial, no predictor: a long Newton sequence
    spec, problem, mat = _setup(tol=1e-13, predictor="none")
    res = solve(problem, mat, spec.solver)
    r = np.array(res.final.residuals)
    print("\nexact tangent, relative residuals:", " ".join(f"{x:.2e}" for x in r))
    assert res.finished and res.final.accepted_by == "tol"
    # asymptotic range: r_{k+1} = C r_k^2 with one constant C
    pairs = [(a, b) for a, b in zip(r[:-1], r[1:]) if a < 0.1 and b > 1e-14]
    assert len(pairs) >= 2
    C = np.array([b / a**2 for a, b in pairs])
    assert C.max() / C.min() < 10.0
    orders = [np.log(b) / np.log(a) for a, b in pairs]
    assert min(orders) > 1.8


def test_linear_convergence_with_perturbed_tangent():
    spec, problem, mat = _setup(tol=1e-10, max_iter=60, predictor="none")
    factor = 1.5
    res = solve(problem, PerturbedTangent(mat, factor), spec.solver)
    r = np.array(res.final.residuals)
    ratios = r[1:] / r[:-1]
    print("\nperturbed tangent (D x 1.5), ratios r_k+1/r_k:", " ".join(f"{x:.3f}" for x in ratios))
    assert res.finished and res.final.accepted_by == "tol"
    # error contraction 1 - 1/factor = 1/3 per iteration: linear, not quadratic
    np.testing.assert_allclose(ratios[-5:], 1.0 - 1.0 / factor, atol=0.02)
    exact = solve(problem, analytic_material(spec, problem.mesh.n_points), spec.solver)
    assert res.final.iterations > 3 * exact.final.iterations
    np.testing.assert_allclose(res.final.sigma, exact.final.sigma, rtol=1e-8)


def test_tangent_reuse_asks_for_fewer_tangents_same_answer():
    spec, problem, _ = _setup(steps=5, tol=1e-11)
    full = solve(problem, analytic_material(spec, problem.mesh.n_points), spec.solver)
    opts = spec.solver.model_copy(update={"tangent_reuse": 4})
    reuse = solve(problem, analytic_material(spec, problem.mesh.n_points), opts)
    assert full.finished and reuse.finished
    assert full.n_tangents == full.n_evaluations
    assert reuse.n_tangents < full.n_tangents / 2
    for a, b in zip(full.steps, reuse.steps):
        np.testing.assert_allclose(a.sigma, b.sigma, rtol=1e-8, atol=1e-3)


def test_noise_floor_is_detected_and_accepted():
    spec, problem, mat = _setup(steps=3, tol=1e-12, floor_tol=1e-5)
    res = solve(problem, Noisy(mat, 1e-7, seed=3), spec.solver)
    assert res.finished
    for rec in res.steps[1:]:
        assert rec.accepted_by == "floor"
        assert rec.iterations < spec.solver.max_iter  # stopped by stagnation, not by the cap
        assert rec.residuals[-1] < 1e-5


def test_noise_floor_above_floor_tol_cuts_back_then_fails():
    spec, problem, mat = _setup(steps=1, tol=1e-12, floor_tol=1e-9, max_cutbacks=2)
    res = solve(problem, Noisy(mat, 1e-7, seed=3), spec.solver)
    assert res.status == "failed"
    assert res.n_cutbacks == 3
    assert "stagnated" in res.message
    assert "measures no noise" in res.message and "material.cells >= 2" in res.message
    assert len(res.steps) == 1  # only the initial state was accepted


def test_the_noise_residual_is_the_expected_residual_of_independent_stress_errors():
    """rho_noise = sqrt(sum se^2 |T^T b|^2) / |f_int|: the root mean square of the reduced residual
    that independent errors of standard deviation se per point and component give. Checked
    against 4000 random draws (the mean square within 5 %, its sampling error about 2 %)."""
    from macro.assembly import internal_force
    from macro.solver import _Newton

    spec, problem, mat = _setup(n=2, steps=1)
    nw = _Newton(problem, mat, spec.solver)
    st, _, _ = nw.evaluate(np.zeros(nw.cons.n_free), 0.0, False)
    rng = np.random.default_rng(7)
    se = rng.uniform(0.5, 2.0, st.resp.P.shape) * 1e2
    st.resp = st.resp.__class__(P=st.resp.P, D=None, converged=st.resp.converged, P_se=se)
    rho = nw.noise_residual(st)
    ms = 0.0
    draws = 4000
    for _ in range(draws):
        dP = se * rng.standard_normal(se.shape)
        f = internal_force(nw.geom, st.kin, dP.reshape(nw.ne, 4, 2, 2), nw.n_dofs)
        ms += float(np.sum(nw.cons.reduce(f) ** 2))
    expected = np.sqrt(ms / draws) / np.linalg.norm(st.f_int)
    assert rho == pytest.approx(expected, rel=0.05)


def test_steps_within_the_measured_noise_are_accepted_at_the_noise():
    """A material whose stress noise (1e-7 relative) is measured and reported, as an ensemble of
    cells reports the standard error of P: with tolerances below the noise and no floor the run
    stops at a stagnated step (noise_factor 0); with noise_factor 2 every step is accepted once
    its residual is within twice the residual the noise produces, recorded as such."""
    spec, problem, mat = _setup(steps=3, tol=1e-12, floor_tol=1e-12, max_cutbacks=1, noise_factor=0.0)
    off = solve(problem, Noisy(mat, 1e-7, seed=3, report_se=True), spec.solver)
    assert off.status == "failed" and "stagnated" in off.message
    assert "acceptance at the noise off (noise_factor 0)" in off.message
    small = spec.solver.model_copy(update={"noise_factor": 0.01})
    under = solve(problem, Noisy(analytic_material(spec, problem.mesh.n_points), 1e-7, seed=3, report_se=True), small)
    assert under.status == "failed" and "above noise_factor 0.01 x the noise residual" in under.message
    opts = spec.solver.model_copy(update={"noise_factor": 2.0})
    on = solve(problem, Noisy(analytic_material(spec, problem.mesh.n_points), 1e-7, seed=3, report_se=True), opts)
    assert on.finished
    for rec in on.steps[1:]:
        assert rec.accepted_by == "noise"
        assert rec.noise_residual > 0 and rec.residuals[-1] <= 2.0 * rec.noise_residual
        assert rec.P_se is not None
    exact = solve(
        problem, analytic_material(spec, problem.mesh.n_points), spec.solver.model_copy(update={"tol": 1e-10})
    )
    np.testing.assert_allclose(on.final.sigma, exact.final.sigma, rtol=1e-5)


def test_a_failed_step_is_accepted_at_its_best_iterate_within_floor_tol():
    """A material whose stress at one point jumps by +-60 % from the fourth new trial F of a step on (a 400-disc
    cell past the peak does so) and that answers a repeated F as before (the farm's tasks do): the
    residual dips below floor_tol at the third iterate, then rises and stagnates above it. The step
    is accepted at that best iterate (evaluated again, same answer) instead of being cut back."""
    from macro.material import MaterialResponse

    class Jumpy:
        def __init__(self, inner):
            self.inner, self.n_points = inner, inner.n_points
            self.memo, self.new = {}, 0

        def evaluate(self, F, need_tangent):
            key = np.asarray(F).tobytes()
            if key not in self.memo:
                self.new += 1
                r = self.inner.evaluate(F, True)
                P = r.P.copy()
                if self.new >= 4:  # one point's stress jumps by 60 %, either way
                    P[0] *= 1.0 + 0.6 * (-1.0) ** self.new
                self.memo[key] = MaterialResponse(P=P, D=r.D, converged=r.converged)
            return self.memo[key]

        def commit(self):
            self.inner.commit()
            self.memo, self.new = {}, 0

    spec, problem, mat = _setup(steps=1, tol=1e-12, floor_tol=3e-2, max_cutbacks=0, predictor="none")
    res = solve(problem, Jumpy(mat), spec.solver)
    assert res.finished and res.n_cutbacks == 0
    rec = res.final
    assert rec.accepted_by == "floor"
    r = rec.residuals
    assert min(r[:-1]) <= 3e-2 and r[-2] > 3e-2  # the last iterate had risen above the floor
    assert r[-1] == min(r[:-1])  # accepted at the best one, the same answer
    # without the rule (the material jumps from the start) the same step has no such iterate: it fails
    spec, problem, mat = _setup(steps=1, tol=1e-12, floor_tol=1e-4, max_cutbacks=0, predictor="none")
    assert solve(problem, Jumpy(mat), spec.solver).status == "failed"


def test_material_non_convergence_triggers_cutback_and_run_finishes():
    strain, steps, limit = 0.1, 2, 0.012
    spec, problem, mat = _setup("oedometer", "smooth", n=2, strain=strain, steps=steps)
    limited = StepLimited(mat, max_increment=limit)
    res = solve(problem, limited, spec.solver)
    assert res.finished
    assert res.n_cutbacks > 0 and limited.n_refused > 0
    incs = np.array([r.increment for r in res.steps[1:]])
    assert np.all(incs * strain <= limit + 1e-12)
    assert res.final.load_factor == 1.0
    F_ref, s_ref = point_solution("oedometer", strain)
    np.testing.assert_allclose(res.final.sigma, s_ref, rtol=1e-9, atol=1e-6)
    assert any(r.cutbacks > 0 for r in res.steps)


def test_step_regrows_after_easy_steps():
    class EarlyLimited(StepLimited):
        """Refuses large steps only while the committed axial strain is below 0.03."""

        def evaluate(self, F, need_tangent):
            r = super().evaluate(F, need_tangent)
            if 1.0 - self._F_committed[0, 1, 1] >= 0.03:
                return type(r)(P=r.P, D=r.D, converged=np.ones(self.n_points, bool), info=r.info)
            return r

    spec, problem, mat = _setup("oedometer", "smooth", n=2, strain=0.1, steps=4)
    res = solve(problem, EarlyLimited(mat, max_increment=0.012), spec.solver)
    assert res.finished and res.n_cutbacks >= 2
    incs = [r.increment for r in res.steps[1:]]
    assert incs[0] < 0.25
    assert max(incs) == pytest.approx(0.25)
    assert max(incs) >= 4 * min(incs)  # cut back twice, then grown back to the nominal step


def test_cutbacks_exhausted_reports_failure_and_keeps_outputs():
    spec, problem, mat = _setup("oedometer", "smooth", n=2, strain=0.1, steps=2, max_cutbacks=2)
    res = solve(problem, StepLimited(mat, max_increment=0.001), spec.solver)
    assert res.status == "failed"
    assert "material did not converge" in res.message
    assert len(res.steps) == 1 and res.steps[0].load_factor == 0.0


def test_nothing_committed_on_failed_attempts():
    class Counting:
        def __init__(self, inner):
            self.inner, self.n_points, self.commits, self.evals = inner, inner.n_points, 0, 0

        def evaluate(self, F, need_tangent):
            self.evals += 1
            return self.inner.evaluate(F, need_tangent)

        def commit(self):
            self.commits += 1
            self.inner.commit()

    spec, problem, mat = _setup("oedometer", "smooth", n=2, strain=0.1, steps=2)
    c = Counting(StepLimited(mat, max_increment=0.02))
    res = solve(problem, c, spec.solver)
    assert res.finished
    assert c.commits == len(res.steps)  # step 0 and each accepted step, never a failed attempt
    assert c.evals > c.commits


def test_no_free_dofs_single_element_rough_oedometer():
    spec, problem, mat = _setup("oedometer", "rough", n=1, strain=0.05, steps=2)
    res = solve(problem, mat, spec.solver)
    assert res.finished
    np.testing.assert_allclose(res.final.sigma, point_solution("oedometer", 0.05)[1], rtol=1e-12, atol=1e-6)


def test_material_must_match_mesh():
    spec, problem, mat = _setup(n=2)
    with pytest.raises(ValueError, match="n_points"):
        solve(problem, analytic_material(spec, 4), spec.solver)


def test_detq_hook_and_callback_receive_every_output_point():
    spec, problem, mat = _setup(n=2, steps=3)
    seen, calls = [], []

    def detq_fn(D):
        seen.append(D.shape)
        Q = np.einsum("J,piJkL,L->pik", [1.0, 0.0], D, [1.0, 0.0])
        return {"min": float(np.linalg.det(Q).min())}

    res = solve(problem, mat, spec.solver, detq_fn=detq_fn, callback=calls.append)
    assert seen == [(16, 2, 2, 2, 2)] * 4
    assert [c.index for c in calls] == [0, 1, 2, 3]
    assert all(r.detq["min"] > 0 for r in res.steps)
    d = res.to_dict()
    assert len(d["steps"][1]["D"]) == 16 and d["newton"][0] == 0


def test_prestress_imbalance_is_reported_and_corrected():
    # the material's P(I) = -1.02 sigma0 I (a DEM sample is never exactly at sigma0)
    spec, problem, _ = _setup("biaxial", "smooth", n=2, steps=2)
    from macro_reference import S0, G, K

    from macro.material import NeoHookean

    mat = NeoHookean(problem.mesh.n_points, G, K, sigma0=1.02 * S0)
    res = solve(problem, mat, spec.solver)
    assert res.finished
    assert 1e-3 < res.step0_residual < 0.1
    assert res.steps[1].residuals[-1] <= spec.solver.tol
    # after the first step the lateral stress is the boundary pressure again
    assert res.final.sigma[0, 0] == pytest.approx(-S0, rel=1e-9)


def test_adaptive_steps_grow_past_nominal_where_easy_same_answer():
    """max_growth > 1: a smooth (hyperelastic) response is crossed in fewer, larger steps; the
    response is path independent, so the end state equals the fixed-step run's to the Newton tolerance."""
    spec, problem, _ = _setup("biaxial", "smooth", n=2, strain=0.05, steps=16, tol=1e-11)
    fixed = solve(problem, analytic_material(spec, problem.mesh.n_points), spec.solver)
    opts = spec.solver.model_copy(update={"max_growth": 4.0})
    adapt = solve(problem, analytic_material(spec, problem.mesh.n_points), opts)
    assert fixed.finished and adapt.finished
    incs = [r.increment for r in adapt.steps[1:]]
    assert len(fixed.steps) - 1 == 16 and len(incs) < 10
    assert max(incs) == pytest.approx(4.0 / 16) and min(incs) == pytest.approx(1.0 / 16)
    assert adapt.n_evaluations < fixed.n_evaluations
    np.testing.assert_allclose(adapt.final.sigma, fixed.final.sigma, rtol=1e-8, atol=1e-3)
    assert adapt.final.load_factor == 1.0


def test_hard_steps_shrink_the_next_increment_down_to_min_fraction():
    """hard_iterations: a step that needs many corrections (here a tangent 1.5x too stiff: linear
    convergence, about 20 corrections at tol 1e-10) halves the next one, not below min_fraction."""
    spec, problem, mat = _setup(
        "biaxial", "rough", n=2, strain=0.05, steps=4, tol=1e-10, max_iter=60, hard_iterations=10, min_fraction=0.25
    )
    res = solve(problem, PerturbedTangent(mat, 1.5), spec.solver)
    assert res.finished and res.n_cutbacks == 0
    incs = [r.increment for r in res.steps[1:]]
    assert all(r.iterations > 10 for r in res.steps[1:])
    np.testing.assert_allclose(incs[:3], [0.25, 0.125, 0.0625])
    assert min(incs[:-1]) == pytest.approx(0.0625) and sum(incs) == pytest.approx(1.0)
    exact = solve(problem, analytic_material(spec, problem.mesh.n_points), spec.solver)
    np.testing.assert_allclose(res.final.sigma, exact.final.sigma, rtol=1e-7)


@pytest.mark.parametrize(
    "field,value,msg",
    [
        ("max_growth", 0.5, "max_growth"),
        ("min_fraction", 0.0, "min_fraction"),
        ("hard_iterations", 0, "hard_iterations"),
    ],
)
def test_adaptive_step_options_checked(field, value, msg):
    with pytest.raises(Exception, match=msg):
        parse_scene(scene_dict("oedometer", "smooth", nx=1, ny=1, strain=0.01, steps=2, **{field: value}))


class Jumpy:
    """A material whose stress jumps with the trial F: P + amplitude |P| xi(F), xi drawn from a
    generator seeded by the bits of F. Deterministic (the same F gives the same P, as a DEM cell
    does), but discontinuous, so no step size brings the residual below about ``amplitude``."""

    def __init__(self, material, amplitude):
        self.inner, self.amplitude, self.n_points = material, float(amplitude), material.n_points

    def evaluate(self, F, need_tangent):
        import hashlib

        from macro.material import MaterialResponse

        r = self.inner.evaluate(F, need_tangent)
        seed = int.from_bytes(hashlib.sha256(np.ascontiguousarray(F).tobytes()).digest()[:8], "little")
        xi = np.random.default_rng(seed).standard_normal(r.P.shape)
        P = r.P + self.amplitude * np.linalg.norm(r.P, axis=(1, 2))[:, None, None] * xi
        return MaterialResponse(P=P, D=r.D, converged=r.converged, info=r.info)

    def commit(self):
        self.inner.commit()


def test_accept_tol_carries_a_jumpy_material_past_its_floor():
    """Below the jump, every step stagnates above floor_tol: without accept_tol the run stops at
    the first step; with it, each such step is committed at its best iterate (residual within
    accept_tol, recorded as forced), the path reaches the end, and the answer is off the exact
    homogeneous solution by about the jump, not more."""
    strain, steps = 0.02, 4
    spec, problem, mat = _setup(
        "oedometer", "smooth", n=2, strain=strain, steps=steps, tol=1e-12, floor_tol=1e-6, max_cutbacks=2
    )
    stop = solve(problem, Jumpy(mat, 1e-4), spec.solver)
    assert stop.status == "failed" and "stagnated" in stop.message and stop.n_forced == 0
    assert len(stop.steps) == 1

    opts = spec.solver.model_copy(update={"accept_tol": 1e-2})
    _, problem2, mat2 = _setup(
        "oedometer", "smooth", n=2, strain=strain, steps=steps, tol=1e-12, floor_tol=1e-6, max_cutbacks=2
    )
    res = solve(problem2, Jumpy(mat2, 1e-4), opts)
    assert res.finished and res.final.load_factor == 1.0
    forced = [r for r in res.steps if r.accepted_by == "forced"]
    assert len(forced) == res.n_forced >= 1
    assert res.to_dict(False)["forced_steps"] == [i for i, r in enumerate(res.steps) if r.accepted_by == "forced"]
    for r in forced:
        assert 1e-6 < r.residuals[-1] <= 1e-2
        assert r.increment == pytest.approx(1.0 / steps)  # the furthest attempt, the nominal step
    _, s_ref = point_solution("oedometer", strain)
    err = np.max(np.abs(res.final.sigma - s_ref)) / np.max(np.abs(s_ref))
    assert 1e-6 < err < 2e-3


def test_accept_tol_below_the_jump_still_stops_with_the_best_residual():
    spec, problem, mat = _setup(
        "oedometer", "smooth", n=2, strain=0.02, steps=2, tol=1e-12, floor_tol=1e-7, max_cutbacks=1, accept_tol=1e-6
    )
    res = solve(problem, Jumpy(mat, 1e-3), spec.solver)
    assert res.status == "failed" and res.n_forced == 0
    assert "best residual" in res.message and "accept_tol 1e-06" in res.message


def test_accept_tol_below_floor_tol_refused_by_name():
    with pytest.raises(Exception, match=r"solver.accept_tol \(0.0001\) must be >= solver.floor_tol"):
        parse_scene(
            scene_dict("oedometer", "smooth", nx=1, ny=1, strain=0.01, steps=2, floor_tol=1e-3, accept_tol=1e-4)
        )


def test_forced_steps_resume_from_a_checkpoint_with_the_same_bits():
    """A checkpoint written after a forced step resumes to the same path and count; a checkpoint
    from before the option existed (no n_forced key) resumes too."""
    kw = dict(strain=0.02, steps=4, tol=1e-12, floor_tol=1e-6, max_cutbacks=2, accept_tol=1e-2)
    spec, problem, mat = _setup("oedometer", "smooth", n=2, **kw)
    cps = []
    full = solve(problem, Jumpy(mat, 1e-4), spec.solver, checkpoint=lambda d: cps.append(d))
    assert full.finished and full.n_forced >= 2
    k = next(i for i, d in enumerate(cps) if d["n_forced"] >= 1 and d["lam"] < 1.0)
    old = {key: v for key, v in cps[k].items() if key != "n_forced"}
    for cp, counted_before in ((cps[k], cps[k]["n_forced"]), (old, 0)):
        _, problem_r, mat_r = _setup("oedometer", "smooth", n=2, **kw)  # neo-Hookean: no history
        rest = solve(problem_r, Jumpy(mat_r, 1e-4), spec.solver, resume=dict(cp))
        assert rest.finished
        tail = full.steps[cp["n_records"] :]
        assert len(rest.steps) == len(tail) >= 1
        assert [r.accepted_by for r in rest.steps] == [r.accepted_by for r in tail]
        for a, b in zip(tail, rest.steps):
            np.testing.assert_array_equal(a.sigma, b.sigma)
        assert rest.n_forced == full.n_forced - cps[k]["n_forced"] + counted_before


class _SpreadReported:
    """A smooth material that reports a large standard error of P (5 % of |P|), as an ensemble
    of different cells does through their sample-to-sample spread, without any noise."""

    def __init__(self, material):
        self.inner, self.n_points = material, material.n_points

    def evaluate(self, F, need_tangent):
        r = self.inner.evaluate(F, need_tangent)
        se = 0.05 * np.abs(r.P).max() * np.ones_like(r.P)
        return r.__class__(P=r.P, D=r.D, converged=r.converged, P_se=se)

    def commit(self):
        self.inner.commit()


def test_a_reported_spread_that_newton_can_balance_is_not_accepted_as_noise():
    """On the paper-size biaxial, two cells per point reported a standard error whose residual
    (1.5e-2-4.7e-2) swallowed every step's predictor: 27 steps were accepted at the noise without
    a Newton iteration and the imbalance grew until an iterate inverted an element. Acceptance at
    the noise now needs Newton to stagnate: a smooth material converges to tol whatever spread it
    reports."""
    spec, problem, mat = _setup(steps=3, tol=1e-8, floor_tol=1e-8, noise_factor=2.0)
    res = solve(problem, _SpreadReported(mat), spec.solver)
    assert res.finished
    for rec in res.steps[1:]:
        assert rec.accepted_by == "tol" and rec.iterations >= 1, (rec.accepted_by, rec.iterations)
        assert rec.noise_residual > 1e-3  # the spread's residual, far above tol
