"""FIRE velocity control of relaxations: same equilibrium, fewer steps, a run option only."""

import numpy as np
import pytest

from worker import gauss, rve


@pytest.mark.parametrize("integrator", ["gear", "verlet"])
def test_frictionless_relaxation_reaches_the_same_equilibrium_in_fewer_steps(compressed, integrator):
    """Without friction the equilibrium near a stable packing is a minimum of the elastic energy,
    unique nearby: FIRE and the plain dynamics must end at the same stress to within what the
    residual tolerance leaves, FIRE by a shorter path."""
    st, F = compressed(mu=0.0, integrator=integrator)
    tol = 1e-7
    r0 = rve.drive(st, F, inertial_number=1e-3, tol=tol)
    rf = rve.drive(st, F, inertial_number=1e-3, tol=tol, relax_fire=True)
    assert r0.converged and rf.converged
    assert rf.residual < tol
    np.testing.assert_allclose(rf.P, r0.P, rtol=0, atol=1e-4 * np.max(np.abs(r0.P)))
    assert rf.extra["relax_steps"] < r0.extra["relax_steps"]
    assert rf.extra["nsteps"] == r0.extra["nsteps"]  # the drive itself is untouched


def test_fire_stops_the_discs_when_they_run_uphill(compressed):
    """FIRE's rule P = f . v <= 0 -> back half a step, v = 0: one step from a state released with
    velocities pointing against the forces restarts from rest, v = dt f / m (then mixed towards
    f), where the plain dynamics keeps its kinetic energy."""
    st, _ = compressed(mu=0.0)
    f, t, *_ = rve.contact_state(st, static=True)
    kick = st.copy()
    scale = 1e-5 * np.mean(st.radius) / st.dt  # 1e-5 of a radius per step
    kick.v[:] = -scale * f / np.max(np.abs(f))  # uphill everywhere: P < 0 at the first step
    kick.w[:] = 0.0
    kick.a[:] = 0.0
    kick.b[:] = 0.0
    one = {"max_steps": 1}
    plain, _ = rve.relax(kick, **one)
    fire, info = rve.relax(kick, relax_fire=True, **one)
    assert info.dt_last == st.dt  # no growth within the first N_delay steps
    # restarted from rest half a step back: what is left is one step's dt f / m, mixed (measured:
    # 3e-5 of the kick's kinetic energy with Verlet's step)
    assert np.sum(fire.v**2) < 1e-4 * np.sum(kick.v**2)
    assert np.sum(plain.v**2) > 0.5 * np.sum(kick.v**2)


@pytest.mark.slow
def test_fire_time_step_adapts_and_returns_to_the_drives(compressed):
    """FIRE 2.0's step grows by f_inc on downhill stretches up to fire_dt_max sqrt(m_min / k_n),
    and the state keeps the integrator's dt: a drive after it runs at the drive's step. Without
    friction the equilibrium is a minimum of the elastic energy, unique nearby: the fixed-step
    relaxation finds the same one."""
    from worker import kernels as K

    st, F = compressed(mu=0.0, integrator="gear")
    driven = rve.advance(st, {"xx": F[0, 0], "xy": 0.0, "yx": 0.0, "yy": F[1, 1]}, 200)[0]
    r, info = rve.relax(driven, relax_fire=True, tol=1e-7)
    assert info.status == 0
    cap = st.params.fire_dt_max * np.sqrt(st.mass.min() / st.params.kn)
    assert st.dt < info.dt_last <= cap * (1 + 1e-12)  # gear's dt is 0.05, the cap 0.2 sqrt(m_min / k_n)
    assert info.time > info.steps * st.dt  # it integrated further than the fixed step would
    assert r.dt == st.dt and np.all(r.b == 0.0)
    plain, pinfo = rve.relax(driven, tol=1e-7)
    assert info.steps < pinfo.steps / 5  # measured: 2 400 against 75 500 at this tol
    Pr, Pp = rve.measure(r).P, rve.measure(plain).P
    assert np.max(np.abs(Pr - Pp)) < 1e-5 * np.max(np.abs(Pp))
    assert K.FIRE_N_DELAY == 20 and K.FIRE_F_INC == 1.1 and K.FIRE_F_DEC == 0.5  # the published values


def test_with_friction_the_end_state_is_close_and_false_is_the_plain_run(compressed):
    st, F = compressed(mu=0.5)
    r0 = rve.drive(st, F, inertial_number=1.5e-3)
    rf = rve.drive(st, F, inertial_number=1.5e-3, relax_fire=True)
    assert r0.converged and rf.converged
    # friction makes the equilibrium path dependent: as local damping, within 1 % of |P|
    assert np.max(np.abs(rf.P - r0.P)) < 1e-2 * np.max(np.abs(r0.P))
    off = rve.drive(st, F, inertial_number=1.5e-3, relax_fire=False)
    np.testing.assert_array_equal(off.P, r0.P)
    np.testing.assert_array_equal(off.state.s, r0.state.s)
    again = rve.drive(st, F, inertial_number=1.5e-3, relax_fire=True)  # deterministic
    np.testing.assert_array_equal(again.state.s, rf.state.s)
    assert rf.state.params == st.params  # not part of the state


def test_gauss_options_pass_it_to_every_run(compressed):
    st, F = compressed(mu=0.5)
    kw = dict(inertial_iter=1.5e-4, inertial_tangent=1.5e-5)
    damped = gauss.evaluate_point("dem", st, np.eye(2), F, gauss.GaussOptions(relax_damping=0.7, **kw))
    fire = gauss.evaluate_point("dem", st, np.eye(2), F, gauss.GaussOptions(relax_fire=True, **kw))
    relax = lambda r: [d.dem_steps - d.nsteps for d in r.runs]  # noqa: E731
    assert [d.nsteps for d in fire.runs] == [d.nsteps for d in damped.runs]
    assert sum(relax(fire)) < sum(relax(damped))
    assert all(d.converged for d in fire.runs)
    np.testing.assert_allclose(fire.P, damped.P, rtol=0, atol=1e-2 * np.max(np.abs(damped.P)))
    assert np.max(np.abs(fire.D - damped.D)) < 0.15 * np.max(np.abs(damped.D))


@pytest.mark.parametrize(
    "make",
    [
        lambda: gauss.GaussOptions(relax_fire=1),
        lambda: gauss.GaussOptions(relax_fire="yes"),
    ],
)
def test_bad_values_are_refused_naming_the_field(make):
    with pytest.raises(ValueError, match="relax_fire"):
        make()


def test_drive_refuses_a_non_boolean(compressed):
    st, F = compressed(mu=0.5)
    with pytest.raises(ValueError, match="relax_fire"):
        rve.drive(st, F, relax_fire="no")


def test_scene_key_is_strict_and_old_task_keys_are_kept():
    import tomllib
    from pathlib import Path

    from macro.spec import parse_scene
    from services import fe2
    from services.material import FarmMaterial

    d = tomllib.loads((Path(__file__).resolve().parents[2] / "scenes" / "biaxial-smooth.toml").read_text())
    assert parse_scene(d).tangent.relax_fire is True  # the spec's default (docs/fe2_front.md)
    d["tangent"]["relax_fire"] = "yes"
    with pytest.raises(ValueError, match="tangent.relax_fire"):
        parse_scene(d)
    d["tangent"]["relax_fire"] = False
    assert fe2.gauss_options(parse_scene(d)).relax_fire is False
    d["tangent"]["relax_fire"] = True
    opts = fe2.gauss_options(parse_scene(d))
    assert opts.relax_fire is True
    on = FarmMaterial(None, "memory://", "dem", ["k"], opts)
    off = FarmMaterial(None, "memory://", "dem", ["k"], gauss.GaussOptions())
    assert on.opts_kw["relax_fire"] is True
    assert "relax_fire" not in off.opts_kw  # a run without FIRE keeps the task keys it had
    assert gauss.GaussOptions(**off.opts_kw) == gauss.GaussOptions()


def test_unrelaxed_tangent_runs_end_with_their_drive_and_the_base_run_is_unchanged(compressed):
    """relax_tangent_runs = false: the variation and the four perturbations end with their drive
    (DEM steps = drive steps, no relaxation), D is the finite difference of those P's, and the
    base run, which relaxes either way, keeps its bits."""
    st, F = compressed(mu=0.5)
    F0 = np.eye(2)
    on = gauss.GaussOptions(inertial_iter=1e-3, inertial_tangent=1e-4, relax_fire=True)
    off = gauss.GaussOptions(inertial_iter=1e-3, inertial_tangent=1e-4, relax_fire=True, relax_tangent_runs=False)
    g_on = gauss.evaluate_point("dem", st, F0, F, on)
    g_off = gauss.evaluate_point("dem", st, F0, F, off)
    np.testing.assert_array_equal(g_off.P, g_on.P)
    base_on, base_off = g_on.runs[0], g_off.runs[0]
    assert base_off.dem_steps == base_on.dem_steps > base_off.nsteps  # the base run relaxed
    for r_on, r_off in zip(g_on.runs[1:], g_off.runs[1:]):
        assert r_off.dem_steps == r_off.nsteps == g_off.nsteps  # the drive alone
        assert r_on.dem_steps > r_on.nsteps  # relaxed
    # D is (P(F_V + eps) - P(F_V)) / eps of the unrelaxed runs, as the plan's runs give it
    p = gauss.plan(F0, F, off)
    base = gauss.run("dem", p.runs[0], st, off)
    P = {r.label: gauss.run("dem", r, base.state, off).P for r in p.tangent_runs}
    for i, kl in enumerate(gauss.KL_ORDER):
        np.testing.assert_array_equal(g_off.D[:, :, i // 2, i % 2], (P[f"perturbation:{kl}"] - P["variation"]) / p.eps)
    assert not np.array_equal(g_off.D, g_on.D)
    with pytest.raises(ValueError, match="relax_tangent_runs"):
        gauss.GaussOptions(relax_tangent_runs="no")
