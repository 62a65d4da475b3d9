"""A run read as an xarray Dataset and exported for ParaView (VTU, XDMF) and netCDF; one Gauss
point's DEM cell. Everything read back (meshio, xarray) is checked against the store's own
arrays and against relations the fields must satisfy: the platen displacement is the mean of
its nodes' displacements, the specimen stress is the volume average of the Gauss points'
stresses, every contact line is shorter than its two radii."""

from __future__ import annotations

import sys
import xml.etree.ElementTree as ET

import numpy as np
import pytest

pytest.importorskip("xarray")
meshio = pytest.importorskip("meshio")

from services import export, fe2  # noqa: E402
from services.dataset import run_dataset  # noqa: E402
from services.executor import SerialExecutor  # noqa: E402
from services.store import RunStore  # noqa: E402

from .test_farm import scene  # noqa: E402

STEPS = 3


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A small DEM FE2 run (2 elements, 8 Gauss points, one shared 30-disc sample, every step
    checkpointed) in a store of its own: (store, run id)."""
    spec = scene(
        name="export-tiny",
        mesh={"width": 0.1, "height": 0.05, "nx": 2, "ny": 1},
        loading={"strain": 0.003, "steps": STEPS},
        material={"dem": {"n": 30, "seed": 1}},
        farm={"twin": False, "checkpoint_every": 1},
    )
    store = RunStore(tmp_path_factory.mktemp("export") / "store")
    fe2.run_scene(spec, store, "export-tiny", executor=SerialExecutor())
    return store, "export-tiny"


def test_the_dataset_holds_every_history_of_the_store_with_named_dimensions(run):
    store, rid = run
    ds = run_dataset(store, rid)
    hist = store.histories(rid)
    n = STEPS + 1
    assert ds.sizes["step"] == n and ds.sizes["gauss_point"] == 8 and ds.sizes["node"] == 6
    for name, arr in hist.items():
        if name in ("load", "load_factor"):
            continue
        np.testing.assert_array_equal(ds[name].values, arr, err_msg=name)
    np.testing.assert_array_equal(ds["load_factor"].values, hist["load_factor"])
    np.testing.assert_array_equal(ds["strain"].values, hist["load"])
    assert ds["P"].dims == ("step", "gauss_point", "i", "J") and ds["P"].attrs["units"] == "N/m"
    assert ds["D"].dims == ("step", "gauss_point", "i", "J", "k", "L")
    assert ds["u"].dims == ("step", "node", "axis") and ds["u"].attrs["units"] == "m"
    assert ds.attrs["run_id"] == rid and ds.attrs["status"] == "finished"
    # the strain coordinate is the load path's: load_factor * loading.strain
    np.testing.assert_allclose(ds["strain"].values, ds["load_factor"].values * 0.003, rtol=1e-12)


def test_nodal_displacements_and_gauss_point_fields_agree_with_the_specimen_measures(run):
    store, rid = run
    ds = run_dataset(store, rid)
    u = ds["u"].values
    # the platen (top) nodes: their mean vertical displacement is the stored platen displacement
    X = ds["X"].values
    top = np.isclose(X[:, 1], X[:, 1].max())
    np.testing.assert_allclose(u[:, top, 1].mean(axis=1), ds["displacement"].values, rtol=1e-12, atol=1e-18)
    assert np.all(u[0] == 0.0)
    f = export.gauss_point_fields(ds)
    # equal reference weights on this mesh: the specimen's Cauchy stress is the J-weighted mean
    J = np.linalg.det(ds["F"].values)
    for comp, (i, j) in (("sigma_xx", (0, 0)), ("sigma_yy", (1, 1))):
        mean = (f[comp] * J).sum(axis=1) / J.sum(axis=1)
        np.testing.assert_allclose(mean, ds["sigma"].values[:, i, j], rtol=1e-10)
    np.testing.assert_allclose(f["E_v"], J - 1.0)
    assert np.all(f["p"][1:] > 0) and np.all(f["q"] >= 0)  # compressed throughout
    d0 = f["detq_normalised"][0]
    np.testing.assert_allclose(d0[np.isfinite(d0)], 1.0)  # normalised by the first step's


def test_vtu_series_reads_back_with_the_stores_values(run, tmp_path):
    store, rid = run
    ds = run_dataset(store, rid)
    paths = export.write_vtu(ds, tmp_path)
    assert len(paths) == 2 + 2 * (STEPS + 1)
    f = export.gauss_point_fields(ds)
    for s in range(STEPS + 1):
        m = meshio.read(tmp_path / f"{rid}_mesh_{s:04d}.vtu")
        np.testing.assert_array_equal(m.points[:, :2], ds["X"].values)
        np.testing.assert_array_equal(m.cells_dict["quad"], ds["connectivity"].values)
        np.testing.assert_array_equal(m.point_data["displacement"][:, :2], ds["u"].values[s])
        np.testing.assert_allclose(m.cell_data["sigma_yy"][0], f["sigma_yy"][s].reshape(2, 4).mean(axis=1))
        g = meshio.read(tmp_path / f"{rid}_gauss_{s:04d}.vtu")
        np.testing.assert_array_equal(g.point_data["detq_normalised"], f["detq_normalised"][s])
        if s == 0:  # undeformed: the Gauss points at their reference places
            np.testing.assert_allclose(g.points[:, :2], ds["X_gp"].values)
    pvd = ET.parse(tmp_path / f"{rid}_mesh.pvd").getroot()
    times = [float(e.get("timestep")) for e in pvd.iter("DataSet")]
    np.testing.assert_array_equal(times, ds["strain"].values)


def test_xdmf_time_series_reads_back(run, tmp_path):
    store, rid = run
    ds = run_dataset(store, rid)
    (path,) = export.write_xdmf(ds, tmp_path, steps=[0, STEPS])
    with meshio.xdmf.TimeSeriesReader(path) as r:
        points, cells = r.read_points_cells()
        np.testing.assert_array_equal(points[:, :2], ds["X"].values)
        assert r.num_steps == 2
        for k, s in enumerate((0, STEPS)):
            t, point_data, cell_data = r.read_data(k)
            assert t == pytest.approx(float(ds["strain"].values[s]))
            np.testing.assert_array_equal(point_data["displacement"][:, :2], ds["u"].values[s])


def test_netcdf_reads_back_with_the_stores_values(run, tmp_path):
    import xarray as xr

    store, rid = run
    ds = run_dataset(store, rid)
    (path,) = export.write_netcdf(ds, tmp_path)
    with xr.open_dataset(path) as back:
        for name in ("P", "F", "D", "u", "detq_min", "sigma", "residual"):
            np.testing.assert_array_equal(back[name].values, ds[name].values, err_msg=name)
        np.testing.assert_array_equal(back["forced"].values.astype(bool), ds["forced"].values)
        assert back["P"].attrs["units"] == "N/m" and back.attrs["run_id"] == rid


def test_a_gauss_points_dem_cell_is_written_with_its_discs_and_contact_forces(run, tmp_path):
    from worker import rve
    from worker.state import RVEState

    store, rid = run
    step, keys, cells = export.cell_checkpoint(store, rid, None)
    assert step == STEPS and cells == 1 and len(keys) == 8
    discs_p, contacts_p, box_p = export.write_cell(store, rid, 5, tmp_path)
    st = RVEState.from_dict(store.get_state(keys[5]))
    discs = meshio.read(discs_p)
    np.testing.assert_array_equal(discs.point_data["radius"], st.radius)
    np.testing.assert_allclose(discs.points[:, :2], st.s @ st.h.T)
    contacts = meshio.read(contacts_p)
    fn = contacts.cell_data["fn"][0]
    _, _, _, _, pfn, _ = rve.contact_state(st)
    assert fn.size == int(np.sum(pfn > 0)) > 0 and np.all(fn > 0)
    np.testing.assert_allclose(np.sort(fn), np.sort(pfn[pfn > 0]))
    # every contact line joins two touching discs: shorter than the sum of their radii
    lines = contacts.cells_dict["line"]
    length = np.linalg.norm(contacts.points[lines[:, 1]] - contacts.points[lines[:, 0]], axis=1)
    ci, cj = st.pi[pfn > 0], st.pj[pfn > 0]
    assert np.all(length < st.radius[ci] + st.radius[cj]) and np.all(length > 0.5 * (st.radius[ci] + st.radius[cj]))
    box = meshio.read(box_p)
    corners = box.points[:, :2]
    d1, d2 = corners[2] - corners[0], corners[3] - corners[1]
    area = 0.5 * abs(d1[0] * d2[1] - d1[1] * d2[0])
    assert area == pytest.approx(abs(np.linalg.det(st.h)))


def test_export_command_and_its_errors(run, tmp_path, capsys):
    from api.cli import main

    store, rid = run
    assert main(["export", rid, "--store", store.url, "--format", "netcdf", "--out", str(tmp_path)]) == 0
    assert (tmp_path / f"{rid}.nc").exists()
    assert main(["export", rid, "--store", store.url, "--steps", "0,99", "--out", str(tmp_path)]) == 2
    assert "outside the run's committed steps 0..3" in capsys.readouterr().err
    assert main(["export", rid, "--store", store.url, "--gauss-point", "1", "--step", "99"]) == 2
    assert "checkpointed steps only" in capsys.readouterr().err
    assert main(["export", "no-such-run", "--store", store.url]) == 2
    assert "no run 'no-such-run'" in capsys.readouterr().err


def test_the_cell_at_or_before_a_step_and_the_specimen_pictures(run, tmp_path):
    import matplotlib.image as mpimg

    from api.plots import plot_specimen

    store, rid = run
    c = export.cell_data(store, rid, 2, step=2, at_or_before=True)
    assert c["step"] == 2 and c["fn"].size == c["a"].shape[0] == c["b"].shape[0] > 0
    with pytest.raises(ValueError, match="gauss_point: 8 is outside the run's points 0..7"):
        export.cell_data(store, rid, 8)
    paths = plot_specimen(store, rid, tmp_path)
    assert [p.name for p in paths] == ["specimen.png", "specimen_strip.png"]
    for p in paths:
        img = mpimg.imread(p)
        assert img.ndim == 3 and img.shape[0] > 100 and img.std() > 0  # a picture, not a blank


def test_without_the_extras_the_commands_say_which_to_install(run, tmp_path, monkeypatch, capsys):
    from api.cli import main
    from services.cluster import load_cluster_spec, start_cluster

    store, rid = run
    for name in ("meshio", "xarray", "dask_jobqueue"):
        monkeypatch.setitem(sys.modules, name, None)  # import of it raises ModuleNotFoundError
    assert main(["export", rid, "--store", store.url, "--out", str(tmp_path)]) == 2
    assert "pip install -e '.[export]'" in capsys.readouterr().err
    spec = load_cluster_spec({"cluster": {"kind": "slurm", "memory": "4GiB", "walltime": "01:00:00"}})
    with pytest.raises(ModuleNotFoundError, match=r"pip install -e '\.\[hpc\]'"):
        start_cluster(spec)


def test_dem_steps_are_recorded_per_gauss_point(run):
    store, rid = run
    per_point = store.history(rid, "dem_steps_gp")
    total = store.history(rid, "dem_steps")
    assert per_point.shape == (STEPS + 1, 8) and per_point.dtype.kind == "i"
    # each committed step's work is some point's; a task shared by points (equal F here: one
    # sample, a uniform oedometer) counts for each of them, so the points' sum is at least the
    # step's total and no point has more than the total
    assert np.all(per_point[1:] > 0)
    assert np.all(per_point.sum(axis=1) >= total) and np.all(per_point.max(axis=1) <= total)
    ds = run_dataset(store, rid)
    np.testing.assert_array_equal(export.gauss_point_fields(ds)["dem_steps"], per_point)
