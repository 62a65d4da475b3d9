"""Checkpoint and resume of the Newton driver: an interrupted run continues to the same bits."""

import numpy as np
import pytest

from macro.material import StepLimited
from macro.run import analytic_material, run_scene
from macro.scenes import problem_from_spec
from macro.solver import CHECKPOINT_KEYS, solve
from macro.spec import load_scene


class Stop(Exception):
    pass


def nh(spec, steps, strain=None):
    """The scene with the analytic material and a given number of steps."""
    load = {"steps": steps} if strain is None else {"steps": steps, "strain": strain}
    return spec.model_copy(
        update={
            "loading": spec.loading.model_copy(update=load),
            "material": spec.material.model_copy(update={"kind": "neo-hookean"}),
        }
    )


@pytest.mark.parametrize("scene", ["biaxial-rough", "shear-small"])
def test_resume_gives_the_same_history(scene):
    spec = nh(load_scene(f"scenes/{scene}.toml"), 8)
    full = run_scene(spec, store_fields=True)
    cps = []

    def cb(rec):
        if rec.index == 5:
            raise Stop

    with pytest.raises(Stop):
        run_scene(spec, callback=cb, checkpoint=cps.append)
    cp = cps[-1]
    assert set(CHECKPOINT_KEYS) <= set(cp)
    assert cp["n_records"] == 5
    rest = run_scene(spec, resume=cp)
    assert [r.index for r in rest.steps] == [5, 6, 7, 8]
    for a, b in zip(full.steps[5:], rest.steps):
        np.testing.assert_array_equal(a.F, b.F)
        np.testing.assert_array_equal(a.P, b.P)
        assert a.residuals == b.residuals and a.load_factor == b.load_factor


def test_resume_keeps_cutback_state():
    # a material that refuses large steps forces cut-backs; the checkpoint carries the reduced step
    spec = nh(load_scene("scenes/biaxial-smooth-small.toml"), 4, strain=0.1)
    prob = problem_from_spec(spec)
    mat = lambda: StepLimited(analytic_material(spec, prob.mesh.n_points), max_increment=0.01)  # noqa: E731
    full = solve(prob, mat(), spec.solver)
    assert full.n_cutbacks > 0
    cps = []
    solve(prob, mat(), spec.solver, checkpoint=cps.append)
    mid = cps[len(cps) // 2]
    assert mid["dlam"] < 1.0 / 4
    m2 = mat()
    m2._F_committed = full.steps[mid["n_records"] - 1].F.copy()  # the material's committed state
    rest = solve(prob, m2, spec.solver, resume=mid)
    last_full, last_rest = full.steps[-1], rest.steps[-1]
    np.testing.assert_array_equal(last_full.P, last_rest.P)
    assert last_full.index == last_rest.index
