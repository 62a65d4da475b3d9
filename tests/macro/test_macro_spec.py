"""The scene spec: example files validate and run, invalid scenes are refused clearly."""

import copy
from pathlib import Path

import numpy as np
import pydantic
import pytest
from macro_reference import point_solution, scene_dict

from macro.run import run_scene
from macro.spec import SceneSpec, load_scene, parse_scene, units

SCENES = Path(__file__).resolve().parents[2] / "scenes"
CONTRACT = """
name = "biaxial-smooth-small"
scene = "biaxial"
platen = "smooth"
sigma0 = 1.0e5
[mesh]
width = 0.05
height = 0.10
nx = 2
ny = 2
[loading]
strain = 0.10
steps = 100
[material]
kind = "dem"
samples = "shared"
[material.dem]
n = 400
seed = 1
[material.neo-hookean]
shear_modulus = 2.0e7
bulk_modulus = 5.0e7
[tangent]
method = "rate"
df = 0.01
eps = 2.0e-5
"""


def test_contract_example_and_defaults(tmp_path):
    f = tmp_path / "s.toml"
    f.write_text(CONTRACT)
    s = load_scene(f)
    assert s.scene == "biaxial" and s.platen_used == "smooth" and s.material.dem == {"n": 400, "seed": 1}
    assert s.material.neo_hookean.shear_modulus == 2.0e7
    d = SceneSpec.model_validate({"name": "x", "scene": "shear", "sigma0": 1e5})
    assert (d.mesh.nx, d.mesh.ny, d.mesh.width, d.mesh.height) == (2, 2, 0.05, 0.10)  # the paper's mesh
    assert d.platen_used is None and d.solver.tangent_reuse == 0
    with pytest.raises(pydantic.ValidationError, match="frozen"):
        d.sigma0 = 2.0  # frozen
    u = units()
    assert u["sigma0"] == "N/m" and u["mesh.width"] == "m" and u["material.neo-hookean.bulk_modulus"] == "N/m"


PAPER_SCENES = ("oedometer", "biaxial-smooth", "biaxial-rough", "isochoric", "shear")


def test_example_scene_files_validate():
    files = sorted(SCENES.glob("*.toml"))
    names = {f.stem for f in files}
    for base in ("oedometer", "biaxial-smooth", "isochoric", "shear"):
        assert base in names and f"{base}-small" in names
    assert "biaxial-rough" in names
    for f in files:
        s = load_scene(f)
        assert s.name == f.stem
        if f.stem in PAPER_SCENES:  # the paper's size: 2 x 2 elements, 400-disc cells
            assert (s.mesh.nx, s.mesh.ny) == (2, 2) and s.material.dem["n"] == 400
        if f.stem.endswith("-small"):
            assert (s.mesh.nx, s.mesh.ny) == (1, 1) and s.material.dem["n"] == 64


@pytest.mark.parametrize("stem", ["oedometer-small", "biaxial-smooth-small", "isochoric-small", "shear-small"])
def test_small_scene_files_run_with_the_analytic_material(stem):
    data = load_scene(SCENES / f"{stem}.toml").model_dump(by_alias=True)
    data["material"]["kind"] = "neo-hookean"
    # the files' tolerance sits above DEM noise; the analytic material can be solved tightly
    data["solver"].update(tol=1e-9, floor_tol=1e-6)
    spec = parse_scene(data)
    res = run_scene(spec)
    assert res.finished
    _, s_ref = point_solution(spec.scene, spec.loading.strain)
    np.testing.assert_allclose(res.final.sigma, s_ref, rtol=1e-5, atol=1e-5 * np.abs(s_ref).max())


def test_dem_kind_needs_a_material_object():
    spec = parse_scene({"name": "x", "scene": "oedometer", "sigma0": 1e5})
    with pytest.raises(ValueError, match="needs a material object"):
        run_scene(spec)


BAD = [
    (("mesh", "width"), -0.05, "mesh.width': Input should be greater than 0"),
    (("mesh", "nx"), 0, "mesh.nx': Input should be greater than or equal to 1"),
    (("mesh", "ny"), 2.5, "mesh.ny'"),
    (("loading", "steps"), 0, "loading.steps': Input should be greater than or equal to 1"),
    (("loading", "strain"), -0.1, "loading.strain'"),
    (("loading", "strain"), 1.2, "loading.strain must be < 1"),
    (("sigma0",), 0.0, "sigma0': Input should be greater than 0"),
    (("scene",), "triaxial", "field 'scene'"),
    (("platen",), "sticky", "field 'platen'"),
    (("material", "kind"), "elastic", "material.kind"),
    (("tangent", "eps"), -1.0, "tangent.eps"),
    (("solver", "floor_tol"), 1e-12, "floor_tol"),
    (("mesh", "depth"), 1.0, "mesh.depth': unknown key"),
    (("colour",), "red", "colour': unknown key"),
    (("material", "neo-hookean", "poisson"), 0.3, "poisson': unknown key"),
    (("mesh", "width"), float("inf"), "mesh.width"),
]


@pytest.mark.parametrize("path,value,message", BAD)
def test_invalid_scenes_refused(path, value, message):
    d = copy.deepcopy(scene_dict("biaxial", "smooth"))
    node = d
    for k in path[:-1]:
        node = node.setdefault(k, {})
    node[path[-1]] = value
    with pytest.raises(ValueError, match="invalid scene") as exc:
        parse_scene(d)
    assert message in str(exc.value)


@pytest.mark.parametrize("missing", ["name", "scene", "sigma0"])
def test_missing_fields_refused(missing):
    d = scene_dict("shear")
    del d[missing]
    with pytest.raises(ValueError, match=f"field '{missing}': required field is missing"):
        parse_scene(d)


def test_platen_only_for_platen_scenes():
    with pytest.raises(ValueError, match="platen is only defined for the oedometer and biaxial"):
        parse_scene(scene_dict("shear", "smooth"))
    assert parse_scene(scene_dict("oedometer")).platen_used == "smooth"


def test_file_errors(tmp_path):
    with pytest.raises(ValueError, match="cannot read"):
        load_scene(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("name = \n")
    with pytest.raises(ValueError, match="not valid TOML"):
        load_scene(bad)
    neg = tmp_path / "neg.toml"
    neg.write_text(CONTRACT.replace("width = 0.05", "width = -0.05"))
    with pytest.raises(ValueError, match=r"neg.toml: invalid scene: field 'mesh.width'"):
        load_scene(neg)


def test_the_scene_reference_in_docs_is_current():
    """docs/scene.md is generated from the models (macro.spec.reference_markdown): a field added,
    removed or changed without regenerating it fails here."""
    from pathlib import Path

    from macro.spec import reference_markdown

    doc = Path(__file__).resolve().parents[2] / "docs" / "scene.md"
    assert doc.read_text() == reference_markdown(), "regenerate docs/scene.md (command at its top)"


def test_the_scene_names_are_the_element_tests():
    """macro may not import worker (the layers), so the spec spells the scene names itself: they
    must stay the element tests of worker.catalog, the one list the DEM layer, the farm (the
    twins, the loading directions) and the command line take."""
    import typing

    from macro.spec import SceneName
    from worker.catalog import LOADING_DIRECTION, TESTS

    assert typing.get_args(SceneName) == TESTS
    assert tuple(LOADING_DIRECTION) == TESTS


def test_the_two_named_sets_of_gauss_point_defaults():
    """GaussOptions' own defaults are the paper's settings (worker.gauss.PAPER_SETTINGS); the
    scene spec's defaults (macro.spec.TangentSpec) differ exactly where the FE2 front moved them:
    inertial numbers ten times lower and FIRE 2.0 relaxations (docs/fe2_front.md)."""
    from macro.spec import TangentSpec
    from worker.gauss import PAPER_SETTINGS, GaussOptions

    paper = GaussOptions()
    assert {k: getattr(paper, k) for k in PAPER_SETTINGS} == PAPER_SETTINGS
    scene = TangentSpec()
    moved = {k for k in PAPER_SETTINGS if getattr(scene, k) != PAPER_SETTINGS[k]}
    assert moved == {"inertial_iter", "inertial_tangent", "relax_fire"}
    assert (scene.inertial_iter, scene.inertial_tangent, scene.relax_fire) == (1.5e-4, 1.5e-5, True)
    # and the tangent runs end unrelaxed in scenes (the FE2 front and the 3 x 6 per-point biaxial),
    # relaxed with the paper's settings
    assert paper.relax_tangent_runs is True and scene.relax_tangent_runs is False


def test_a_stored_run_created_before_a_key_existed_resumes_with_that_keys_old_meaning(tmp_path):
    """A stored scene is the whole spec, every key written: a key it lacks is newer than the run,
    and the run resumes with the behaviour it began with (tangent runs relaxed), not the new default."""
    from macro.spec import STORED_ABSENT_AS, parse_scene, stored_scene
    from services.store import RunStore

    new = parse_scene({"name": "a", "scene": "biaxial", "sigma0": 1e5, "material": {"kind": "neo-hookean"}})
    d = new.model_dump(mode="json", by_alias=True)
    assert d["tangent"]["relax_tangent_runs"] is False  # a new run stores the default it runs with
    old = {**d, "tangent": {k: v for k, v in d["tangent"].items() if k != "relax_tangent_runs"}}
    store = RunStore(str(tmp_path / "store"))
    store.create_run("old", old)
    store.create_run("new", d)
    assert parse_scene(store.spec("old")).tangent.relax_tangent_runs is True
    assert parse_scene(store.spec("new")).tangent.relax_tangent_runs is False
    assert stored_scene(d) == d  # nothing filled in a scene that has every key
    assert ("tangent", "relax_tangent_runs") in STORED_ABSENT_AS
