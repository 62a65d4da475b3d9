"""Local (Cundall) damping of relaxations: same equilibrium, fewer steps, never part of a state."""

import json

import numpy as np
import pytest

from worker import gauss, rve
from worker.params import DemParams


def test_frictionless_relaxation_reaches_the_same_equilibrium_in_fewer_steps(compressed):
    """Without friction the equilibrium near a stable packing is unique (a minimum of the elastic
    energy), so the damped and the undamped relaxation must end at the same stress, to within
    what the residual tolerance leaves; damping only shortens the path."""
    st, F = compressed(mu=0.0)
    tol = 1e-7
    r0 = rve.drive(st, F, inertial_number=1e-3, tol=tol)
    r7 = rve.drive(st, F, inertial_number=1e-3, tol=tol, relax_damping=0.7)
    assert r0.converged and r7.converged
    assert r7.residual < tol
    # residual R = |sum f| / (N <f>) < 1e-7 on both ends: stress agrees far below 1e-4 of P
    np.testing.assert_allclose(r7.P, r0.P, rtol=0, atol=1e-4 * np.max(np.abs(r0.P)))
    assert r7.extra["relax_steps"] < r0.extra["relax_steps"]
    assert r7.extra["nsteps"] == r0.extra["nsteps"]  # the drive itself is never damped


def test_with_friction_the_end_state_is_close_and_the_drive_unchanged(compressed):
    st, F = compressed(mu=0.5)
    r0 = rve.drive(st, F, inertial_number=1.5e-3)
    r7 = rve.drive(st, F, inertial_number=1.5e-3, relax_damping=0.7)
    assert r0.converged and r7.converged
    # friction makes the equilibrium path dependent: measured 1-3e-3 of |P| at N = 400
    assert np.max(np.abs(r7.P - r0.P)) < 1e-2 * np.max(np.abs(r0.P))
    # zero damping is bit for bit the undamped run
    rz = rve.drive(st, F, inertial_number=1.5e-3, relax_damping=0.0)
    np.testing.assert_array_equal(rz.P, r0.P)


def test_damping_is_a_run_option_not_part_of_the_state(compressed):
    st, F = compressed(mu=0.5)
    r = rve.drive(st, F, inertial_number=1.5e-3, relax_damping=0.7)
    assert r.state.params == st.params
    assert r.state.params.relax_damping == 0.0


def test_gauss_options_pass_it_to_every_run(compressed):
    st, F = compressed(mu=0.5)
    plain = gauss.evaluate_point("dem", st, np.eye(2), F, gauss.GaussOptions())
    damped = gauss.evaluate_point("dem", st, np.eye(2), F, gauss.GaussOptions(relax_damping=0.7))
    assert damped.base.dem_steps < plain.base.dem_steps
    assert sum(r.dem_steps for r in damped.runs) < sum(r.dem_steps for r in plain.runs)
    # the tangent moves: measured 9 % of max|D| here (N = 100, start), 7 % at N = 400 and
    # 1.5-2 % in the plastic regime, about twice its change from eps 2e-5 -> 1e-5 (docs/fem.md)
    assert np.max(np.abs(damped.D - plain.D)) < 0.15 * np.max(np.abs(plain.D))
    np.testing.assert_allclose(damped.P, plain.P, rtol=0, atol=1e-2 * np.max(np.abs(plain.P)))


@pytest.mark.parametrize(
    "make",
    [
        lambda: DemParams(relax_damping=1.0),
        lambda: DemParams(relax_damping=-0.1),
        lambda: gauss.GaussOptions(relax_damping=1.0),
        lambda: gauss.GaussOptions(relax_damping="x"),
    ],
)
def test_bad_values_are_refused_naming_the_field(make):
    with pytest.raises(ValueError, match="relax_damping"):
        make()


def test_json_without_the_field_means_no_damping_and_keeps_old_hashes():
    p = DemParams()
    assert "relax_damping" not in json.loads(p.to_json())  # states stored before it existed
    assert DemParams.from_json(p.to_json()).relax_damping == 0.0
    q = DemParams(relax_damping=0.5)
    assert DemParams.from_json(q.to_json()) == q
