"""A stored run resumed with changed solver options (``services.fe2.change_solver``, ``rvefarm
run --resume ID --set solver.KEY=VALUE``).

The scene: a neo-Hookean biaxial (no DEM: under a second) whose last step needs 5 Newton
iterations where the others need 4 (predictor off, tol 1e-9, measured below). With max_iter = 4
and no cut-back it fails at that step; resumed with max_iter = 20 it must finish, with every
history equal, bit for bit, to a run with max_iter = 20 from the start: the options change only
the failed step, and the committed steps before it are kept as they were.
"""

import json
import logging

import numpy as np
import pytest

from macro.spec import RESUME_SOLVER_KEYS, parse_scene
from services import fe2
from services.executor import SerialExecutor
from services.store import RunStore

pytestmark = pytest.mark.slow  # FE2 runs with DEM cells (docs/testing.md)

HIST = ("F", "P", "sigma", "E", "load", "newton_iter", "residual", "cutbacks")


def scene(**solver):
    return {
        "name": "nh-resume",
        "scene": "biaxial",
        "sigma0": 1.0e5,
        "mesh": {"nx": 2, "ny": 2},
        "loading": {"strain": 0.6, "steps": 6},
        "material": {"kind": "neo-hookean"},
        "solver": {"tol": 1e-9, "floor_tol": 1e-9, "max_cutbacks": 0, "predictor": "none", **solver},
    }


def run(tmp_path, name, **solver):
    store = RunStore(tmp_path / name)
    doc = fe2.run_scene(parse_scene(scene(**solver)), store, "r", executor=SerialExecutor())
    return store, doc


@pytest.fixture
def failed(tmp_path):
    logging.getLogger("macro").setLevel(logging.ERROR)
    store, doc = run(tmp_path, "failed", max_iter=4)
    return store, doc


@pytest.fixture
def stored(tmp_path):
    """A run in the store, not run (what the refusals need)."""
    store = RunStore(tmp_path / "stored")
    spec = parse_scene(scene(max_iter=4))
    store.create_run("r", spec.model_dump(mode="json", by_alias=True), {"name": spec.name, "scene": spec.scene})
    return store


def test_the_scene_fails_at_its_last_step_only(tmp_path, failed):
    _, ref = run(tmp_path, "ref", max_iter=20)
    assert ref["status"] == "finished" and ref["newton"] == [0, 4, 4, 4, 4, 4, 5]
    store, doc = failed
    assert doc["status"] == "failed" and "no convergence in 4 iterations" in doc["message"]
    assert doc["newton"] == [0, 4, 4, 4, 4, 4] and store.run_attrs("r")["checkpoint"] == 5


def test_resumed_with_a_changed_option_equals_a_run_with_it_from_the_start(tmp_path, failed):
    ref_store, ref = run(tmp_path, "ref", max_iter=20)
    store, _ = failed
    before = {k: store.history("r", k).copy() for k in HIST}
    spec = fe2.change_solver(store, "r", {"max_iter": 20})
    assert spec.solver.max_iter == 20 and store.spec("r")["solver"]["max_iter"] == 20
    doc = fe2.run_scene(None, store, "r", executor=SerialExecutor(), resume=True)
    assert doc["status"] == "finished" and doc["newton"] == ref["newton"]
    for k in HIST:
        np.testing.assert_array_equal(store.history("r", k), ref_store.history("r", k), err_msg=k)
        np.testing.assert_array_equal(store.history("r", k)[:6], before[k], err_msg=k)  # the kept records
    assert doc["curves"] == ref["curves"]
    (change,) = doc["solver_changes"]
    assert change["after_record"] == 5 and change["solver"] == {"max_iter": 20} and change["before"] == {"max_iter": 4}
    assert doc["params"]["scene"]["solver"]["max_iter"] == 20 and ref["solver_changes"] == []


def test_more_cut_backs_take_the_failed_step_in_halves(failed):
    store, _ = failed
    fe2.change_solver(store, "r", {"max_cutbacks": 2})
    doc = fe2.run_scene(None, store, "r", executor=SerialExecutor(), resume=True)
    assert doc["status"] == "finished"
    load = store.history("r", "load_factor")
    assert load[-1] == 1.0 and len(load) > 7  # the last nominal step was split
    assert store.history("r", "cutbacks")[6] >= 1 and max(doc["newton"]) <= 4
    assert [c["solver"] for c in doc["solver_changes"]] == [{"max_cutbacks": 2}]


def test_changes_accumulate_in_order(stored):
    store = stored
    fe2.change_solver(store, "r", {"max_cutbacks": 1})
    fe2.change_solver(store, "r", {"max_iter": 6, "accept_tol": 0.05})
    ch = store.run_attrs("r")["solver_changes"]
    assert [c["after_record"] for c in ch] == [-1, -1]  # no checkpoint yet: from the start
    assert [c["solver"] for c in ch] == [{"max_cutbacks": 1}, {"max_iter": 6, "accept_tol": 0.05}]
    assert ch[1]["before"] == {"max_iter": 4, "accept_tol": None}
    s = store.spec("r")["solver"]
    assert (s["max_cutbacks"], s["max_iter"], s["accept_tol"]) == (1, 6, 0.05)


@pytest.mark.parametrize(
    "changes, words",
    [
        ({"fbar": True}, "solver.fbar: the element formulation"),
        ({"frobnicate": 1}, "solver.frobnicate: not a solver option"),
        ({"max_cutbacks": 100}, "solver.max_cutbacks"),
        ({"max_cutbacks": "4"}, "solver.max_cutbacks"),  # strict: a string is no integer
        ({"tol": True}, "solver.tol"),
        ({"accept_tol": 1e-12}, "accept_tol"),  # below floor_tol: the cross-field rule
        ({}, "at least one solver option"),
    ],
)
def test_bad_changes_are_refused_naming_the_field_and_change_nothing(stored, changes, words):
    store = stored
    spec_before = store.run_attrs("r")["spec"]
    with pytest.raises(ValueError, match=words.replace(".", r"\.")):
        fe2.change_solver(store, "r", changes)
    a = store.run_attrs("r")
    assert a["spec"] == spec_before and "solver_changes" not in a


def test_every_solver_option_but_fbar_may_change():
    from macro.spec import SolverSpec

    assert set(RESUME_SOLVER_KEYS) == set(SolverSpec.model_fields) - {"fbar"}


def test_cli_resume_with_set(tmp_path, failed, capsys):
    from api.cli import main

    store, _ = failed
    url = store.url
    rc = main(
        [
            "run",
            "--resume",
            "r",
            "--store",
            str(url),
            "--serial",
            "--no-progress",
            "--set",
            "solver.max_iter=20",
            "--out",
            str(tmp_path / "out"),
        ]
    )
    assert rc == 0
    doc = json.loads((tmp_path / "out" / "result.json").read_text())
    assert doc["status"] == "finished" and doc["newton"][-1] == 5
    assert doc["solver_changes"][0]["solver"] == {"max_iter": 20}


@pytest.mark.parametrize(
    "argv, words",
    [
        (["--set", "solver.max_iter=20"], "use it with --resume"),
        (["--resume", "r", "--set", "tangent.method=1"], "only solver options"),
        (["--resume", "r", "--set", "solver.max_iter"], "expected solver.KEY=VALUE"),
        (["--resume", "r", "--set", "solver.max_iter=twenty"], "not a TOML value"),
        (["--resume", "r", "--set", "solver.fbar=true"], "solver.fbar"),
    ],
)
def test_cli_bad_set_is_a_clear_error(stored, argv, words, capsys):
    from api.cli import main

    store = stored
    args = ["run", *argv, "--store", str(store.url), "--serial", "--no-progress"]
    if "--resume" not in argv:
        args.insert(1, "scenes/oedometer-small.toml")
    assert main(args) != 0
    assert words in capsys.readouterr().err
    assert "solver_changes" not in store.run_attrs("r")
