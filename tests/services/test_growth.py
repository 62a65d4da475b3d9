"""An ensemble that grows (material.cells_max): an added cell is driven along the committed path,
the step that failed is tried again, and a resume after the growth gives the same bits."""

import json

import numpy as np
import pytest

from macro.material import MaterialResponse
from macro.spec import parse_scene
from services import fe2
from services.executor import SerialExecutor
from services.material import FarmMaterial
from services.store import RunStore
from worker import gauss, standin

from .test_farm import _interrupted_after, scene

PATH = [np.diag([1.0 + 0.4e-3 * k, 1.0 - 1e-3 * k]) for k in range(4)]


def _keys(store, frictions):
    return [store.put_state(standin.initial_state(standin.StandinParams(friction=f)).to_dict()) for f in frictions]


def _along(mat, path):
    for F in path:
        mat.evaluate(np.tile(F, (mat.n_points, 1, 1)), need_tangent=True)
        mat.commit()


def test_an_added_cell_holds_the_state_it_would_hold_had_it_been_there_from_the_start(tmp_path):
    """One stand-in cell per point (two points), committed along three steps, grows to two: the
    added cell's committed state is the one a cell of the same sample driven along the same
    path by its own material holds (equal content keys), and the next evaluation's P is the
    mean of the two cells', with their standard error."""
    store = RunStore(tmp_path / "store")
    a, b = _keys(store, (0.4, 0.6))
    grown = FarmMaterial(
        SerialExecutor(),
        store.url,
        "standin",
        [a, a],
        gauss.GaussOptions(),
        cells_max=2,
        new_samples=lambda m: [b, b],
    )
    alone_b = FarmMaterial(SerialExecutor(), store.url, "standin", [b, b], gauss.GaussOptions())
    alone_a = FarmMaterial(SerialExecutor(), store.url, "standin", [a, a], gauss.GaussOptions())
    for m in (grown, alone_a, alone_b):
        _along(m, PATH[:3])
    assert grown.cells == 1 and grown.grow()
    assert grown.cells == 2 and grown.n_slots == 4
    assert grown.committed_keys == [alone_a.committed_keys[0], alone_b.committed_keys[0]] * 2
    assert grown.grown == [{"cells": 2, "record": 2, "dem_steps": 0, "not_converged": 0}]
    assert not grown.grow()  # cells_max reached
    F = np.tile(PATH[3], (2, 1, 1))
    r, ra, rb = (m.evaluate(F, need_tangent=True) for m in (grown, alone_a, alone_b))
    np.testing.assert_array_equal(r.P, ra.P + (rb.P - ra.P) / 2)
    np.testing.assert_allclose(r.P_se, np.abs(rb.P - ra.P) / 2, rtol=1e-12, atol=1e-9)


def test_a_material_without_new_samples_or_at_its_largest_does_not_grow(tmp_path):
    store = RunStore(tmp_path / "store")
    (a,) = _keys(store, (0.5,))
    plain = FarmMaterial(SerialExecutor(), store.url, "standin", [a], gauss.GaussOptions(), cells_max=2)
    _along(plain, PATH[:2])
    assert not plain.grow() and plain.cells == 1  # no sample source
    fixed = FarmMaterial(SerialExecutor(), store.url, "standin", [a], gauss.GaussOptions(), new_samples=lambda m: [a])
    _along(fixed, PATH[:2])
    assert not fixed.grow()  # cells_max = cells
    fresh = FarmMaterial(
        SerialExecutor(), store.url, "standin", [a], gauss.GaussOptions(), cells_max=2, new_samples=lambda m: [a]
    )
    assert not fresh.grow()  # nothing committed yet: no path to drive along


class _FailsAlone:
    """A farm material whose points report no convergence from the second step on while it has
    one cell per point: the step cannot pass until the ensemble grows."""

    def __init__(self, inner):
        self.inner, self.n_points, self.calls = inner, inner.n_points, 0

    def evaluate(self, F, need_tangent):
        r = self.inner.evaluate(F, need_tangent)
        self.calls += 1
        if self.inner.cells == 1 and len(self.inner.F_path) >= 2:
            r = MaterialResponse(P=r.P, D=r.D, converged=np.zeros(self.n_points, bool), info=r.info, P_se=r.P_se)
        return r

    def commit(self):
        self.inner.commit()

    def grow(self):
        return self.inner.grow()


def test_the_solver_grows_the_ensemble_where_a_step_fails_after_its_cut_backs(tmp_path):
    """The step from record 1 fails at one cell per point through every cut-back; the solver then
    grows the ensemble and takes the step again from the nominal increment: the run finishes,
    the growth is at record 1, and every step after it reports the standard error of P."""
    from macro.solver import solve

    from .test_farm import _standin_problem

    problem, opts = _standin_problem()
    opts = opts.model_copy(update={"max_cutbacks": 2})
    store = RunStore(tmp_path / "store")
    a, b = _keys(store, (0.4, 0.6))
    n = problem.mesh.n_points
    inner = FarmMaterial(
        SerialExecutor(),
        store.url,
        "standin",
        [a] * n,
        gauss.GaussOptions(),
        cells_max=2,
        new_samples=lambda m: [b] * n,
    )
    res = solve(problem, _FailsAlone(inner), opts)
    assert res.finished and res.n_cutbacks == 3
    assert inner.cells == 2 and [g["record"] for g in inner.grown] == [1]
    assert [s.P_se is None for s in res.steps] == [True, True] + [False] * (len(res.steps) - 2)
    # the steps are the nominal ones: the one tried again after the growth too
    np.testing.assert_allclose(np.diff([s.load_factor for s in res.steps]), 1.0 / problem.steps)


def _grows(**over):
    """A tiny biaxial (40-disc cells, 4 points) whose first step cannot reach tol at one cell
    (tol far below the cell's noise, no floor, no cut-back): the ensemble grows to two cells,
    and the steps are then accepted at their measured noise."""
    return parse_scene(
        scene(
            name="grow-tiny",
            scene="biaxial",
            platen="smooth",
            loading={"strain": 0.002, "steps": 3},
            material={"cells_max": 2},
            solver={"tol": 1e-9, "floor_tol": 1e-9, "max_cutbacks": 0, "max_iter": 3, "noise_factor": 100.0},
            farm={"twin": False},
            **over,
        )
    )


@pytest.mark.slow
def test_a_run_grows_its_ensemble_records_it_and_resumes_after_it_to_the_same_bits(tmp_path):
    spec = _grows()
    ref_store = RunStore(tmp_path / "ref")
    ref = fe2.run_scene(spec, ref_store, "r", executor=SerialExecutor())
    assert ref["status"] == "finished"
    growth = ref["ensemble_growth"]
    assert [g["cells"] for g in growth] == [2] and growth[0]["record"] == 0 and growth[0]["dem_steps"] > 0
    assert ref["accepted_at_noise"] == 3  # every step after the growth, at its two cells' noise
    # the added cells' samples are prepared with the run's (seed + 1, shared samples)
    assert set(ref["samples"]) == {"1", "2"}
    # the stored cell view knows the ensemble's size from the checkpoint
    from services import export

    _, keys, cells = export.cell_checkpoint(ref_store, "r", None)
    assert cells == 2 and len(keys) == 8

    store = RunStore(tmp_path / "store")
    _interrupted_after(spec, store, 2)  # past the growth
    assert json.loads(store.run_attrs("r")["ensemble_growth"])[0]["cells"] == 2
    doc = fe2.run_scene(None, store, "r", executor=SerialExecutor(), resume=True)
    assert doc["curves"] == ref["curves"] and doc["newton"] == ref["newton"]
    assert doc["noise"] == ref["noise"] and doc["dem_steps"] == ref["dem_steps"]
    assert doc["ensemble_growth"] == growth

    # stopped right after the growth, before any checkpoint holds the added cells: the resume
    # starts from one cell, grows again at the same step, and lists the growth once
    early = RunStore(tmp_path / "early")
    with pytest.raises(fe2.Cancelled):
        fe2.run_scene(
            spec, early, "r", executor=SerialExecutor(), should_stop=lambda: "ensemble_growth" in early.run_attrs("r")
        )
    assert len(early.read_checkpoint("r")[2]["committed_keys"]) == 4  # one cell per point
    again = fe2.run_scene(None, early, "r", executor=SerialExecutor(), resume=True)
    assert again["curves"] == ref["curves"] and again["noise"] == ref["noise"]
    assert again["ensemble_growth"] == growth


def test_cells_max_at_or_below_cells_means_no_growth(tmp_path):
    assert parse_scene(scene()).material.cells_max == 2
    assert parse_scene(scene(material={"cells_max": None})).material.cells_max is None
    store = RunStore(tmp_path / "store")
    (a,) = _keys(store, (0.5,))
    for cells, cells_max in ((4, 2), (2, None), (1, 1)):
        spec = parse_scene(scene(material={"cells": cells, "cells_max": cells_max}))  # no error: no growth
        m = fe2.farm_material(spec, SerialExecutor(), store.url, [a] * (4 * cells), new_samples=lambda m: [a] * 4)
        assert m.cells_max == cells
    with pytest.raises(ValueError, match="cells_max"):
        parse_scene(scene(material={"cells_max": 0}))
