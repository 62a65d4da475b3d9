"""A run's fields for ParaView and for xarray users: VTU or XDMF time series, netCDF; one Gauss
point's DEM cell.

- :func:`gauss_point_fields`: the fields per Gauss point and committed step (det Q normalised
  by its initial value, the unstable flag, the band normal, volumetric strain, p, q, q/p,
  sigma_yy, the standard error of P), computed from the stored histories;
- :func:`write_vtu`: per committed step the mesh (``*_mesh_NNNN.vtu``: nodal displacements,
  the element means of the Gauss-point fields) and the Gauss points as vertices at their current
  places (``*_gauss_NNNN.vtu``), and a ``.pvd`` collection of each, its time the macro strain;
- :func:`write_xdmf`: the mesh once and the fields per step in one XDMF file (XML data);
- :func:`write_netcdf`: the run's dataset (:func:`services.dataset.run_dataset`) with these
  fields added;
- :func:`write_cell`: the DEM cell of one Gauss point at a checkpointed step: the discs (radius,
  velocity, spin) as vertices, the contacts as lines between the centres (normal and
  tangential force), the periodic cell as a polygon.

Stresses are tension positive, as stored; ``p`` is compression positive (docs/design.md).
Needs the ``export`` extra (meshio, xarray).
"""

from __future__ import annotations

import os
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from .dataset import gauss_point_places

FORMATS = ("vtu", "xdmf", "netcdf")


def _meshio():
    try:
        import meshio
    except ModuleNotFoundError:
        raise ModuleNotFoundError("exporting for ParaView needs meshio: pip install -e '.[export]'") from None
    return meshio


def gauss_point_fields(ds) -> dict[str, np.ndarray]:
    """Fields per (step, gauss_point) from a run's dataset; vectors (step, gauss_point, 3)."""
    F = ds["F"].values
    P = ds["P"].values
    J = np.linalg.det(F)
    from macro.results import p_q

    sigma = np.einsum("sgiJ,sgkJ->sgik", P, F) / J[..., None, None]  # P F^T / det F
    pq = np.array([[p_q(sg) for sg in row] for row in sigma]).reshape(*J.shape, 2)
    p, q = pq[..., 0], pq[..., 1]  # as the specimen's: from the principal stresses, p > 0 in compression
    out = {
        "E_v": J - 1.0,
        "p": p,
        "q": q,
        "q_over_p": np.where(p != 0, q / np.where(p != 0, p, 1.0), np.nan),
        "sigma_xx": sigma[..., 0, 0],
        "sigma_yy": sigma[..., 1, 1],
        "sigma_xy": sigma[..., 0, 1],
    }
    if "detq_min" in ds:
        d = ds["detq_min"].values
        ref = d[0]
        out["detq_normalised"] = d / np.where(ref != 0, ref, np.nan)[None, :]
        out["unstable"] = ds["unstable"].values.astype(np.float64) if "unstable" in ds else np.isnan(d) * 0.0
        th = ds["detq_angle"].values
        out["band_normal"] = np.stack([np.cos(th), np.sin(th), np.zeros_like(th)], axis=-1)
    if "P_se" in ds:
        se = ds["P_se"].values
        out["P_se_max"] = np.max(np.abs(se.reshape(*se.shape[:2], -1)), axis=-1)
    if "dem_steps_gp" in ds:
        out["dem_steps"] = ds["dem_steps_gp"].values.astype(np.float64)
    return out


def _padded(u: np.ndarray) -> np.ndarray:
    return np.concatenate([u, np.zeros((*u.shape[:-1], 1))], axis=-1)


def committed_steps(ds, steps) -> list[int]:
    """The committed steps of ``ds`` asked for (None: all); ValueError for one outside them."""
    n = ds.sizes["step"]
    if steps is None:
        return list(range(n))
    bad = [s for s in steps if not 0 <= s < n]
    if bad:
        raise ValueError(f"--steps: {bad} outside the run's committed steps 0..{n - 1}")
    return list(steps)


def _element_means(field: np.ndarray, n_elements: int) -> np.ndarray:
    return field.reshape(n_elements, 4, *field.shape[1:]).mean(axis=1)


def _displacements(ds) -> np.ndarray:
    if "u" not in ds:
        raise ValueError(
            "the run has no nodal displacements (history 'u'): it was run before they were recorded; "
            "its Gauss-point fields are exported with --format netcdf"
        )
    return ds["u"].values


def _write_pvd(path: Path, files: list[tuple[float, str]]) -> None:
    root = ET.Element("VTKFile", type="Collection", version="0.1")
    coll = ET.SubElement(root, "Collection")
    for t, f in files:
        ET.SubElement(coll, "DataSet", timestep=repr(float(t)), part="0", file=f)
    ET.ElementTree(root).write(path, xml_declaration=True, encoding="utf-8")


def write_vtu(ds, out: str | os.PathLike, steps=None) -> list[Path]:
    """The VTU series and their .pvd collections in ``out`` (module docstring); the files written."""
    meshio = _meshio()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rid = ds.attrs["run_id"]
    u = _displacements(ds)
    gp = gauss_point_fields(ds)
    X = _padded(ds["X"].values)
    conn = ds["connectivity"].values
    n_el = conn.shape[0]
    xg = gauss_point_places(ds["X"].values[None] + u, conn)  # (step, gauss_point, 2), current
    strain = ds["strain"].values
    mesh_files, gp_files, written = [], [], []
    for s in committed_steps(ds, steps):
        cell_data = {k: [_element_means(v[s], n_el)] for k, v in gp.items()}
        m = meshio.Mesh(X, [("quad", conn)], point_data={"displacement": _padded(u[s])}, cell_data=cell_data)
        name = f"{rid}_mesh_{s:04d}.vtu"
        meshio.write(out / name, m)
        mesh_files.append((strain[s], name))
        n_gp = xg.shape[1]
        g = meshio.Mesh(
            _padded(xg[s]),
            [("vertex", np.arange(n_gp).reshape(-1, 1))],
            point_data={k: v[s] for k, v in gp.items()},
        )
        gname = f"{rid}_gauss_{s:04d}.vtu"
        meshio.write(out / gname, g)
        gp_files.append((strain[s], gname))
        written += [out / name, out / gname]
    _write_pvd(out / f"{rid}_mesh.pvd", mesh_files)
    _write_pvd(out / f"{rid}_gauss.pvd", gp_files)
    return [out / f"{rid}_mesh.pvd", out / f"{rid}_gauss.pvd", *written]


def write_xdmf(ds, out: str | os.PathLike, steps=None) -> list[Path]:
    """One XDMF time series (XML data: no HDF5 needed) of the mesh with the nodal displacements
    and the element means of the Gauss-point fields; its time the macro strain."""
    meshio = _meshio()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"{ds.attrs['run_id']}.xdmf"
    u = _displacements(ds)
    gp = gauss_point_fields(ds)
    conn = ds["connectivity"].values
    n_el = conn.shape[0]
    strain = ds["strain"].values
    with meshio.xdmf.TimeSeriesWriter(path, data_format="XML") as w:
        w.write_points_cells(_padded(ds["X"].values), [("quad", conn)])
        for s in committed_steps(ds, steps):
            w.write_data(
                float(strain[s]),
                point_data={"displacement": _padded(u[s])},
                cell_data={k: [_element_means(v[s], n_el)] for k, v in gp.items()},
            )
    return [path]


def write_netcdf(ds, out: str | os.PathLike) -> list[Path]:
    """The run's dataset with the Gauss-point fields added, as netCDF (through xarray: the
    netCDF4 or h5netcdf engine if installed, else scipy's netCDF3, with booleans as int8 and
    64-bit integers as int32)."""
    import importlib.util

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    ds = ds.copy()
    for k, v in gauss_point_fields(ds).items():
        ds[k] = (("step", "gauss_point", "xyz")[: v.ndim], v)
    engine = next((e for e in ("netCDF4", "h5netcdf") if importlib.util.find_spec(e)), "scipy")
    if engine == "scipy":
        for k in list(ds.variables):
            v = ds[k]
            if v.dtype == bool:
                ds[k] = v.astype(np.int8)
            elif v.dtype.kind in "iu" and v.dtype.itemsize > 4:
                if v.size and np.abs(v.values).max() > np.iinfo(np.int32).max:
                    raise ValueError(f"{k}: values beyond int32, which netCDF3 cannot hold: install netCDF4")
                ds[k] = v.astype(np.int32)
            elif v.dtype.kind == "U":
                ds[k] = v.astype("S")
    path = out / f"{ds.attrs['run_id']}.nc"
    ds.to_netcdf(path, engine=engine)
    return [path]


def cell_checkpoint(store, run_id: str, step: int | None) -> tuple[int, list[str], int]:
    """(step, committed state keys, cells per point) of the checkpoint at ``step`` (None: the
    last). The cells' states are stored at checkpoints only (``farm.checkpoint_every``)."""
    import json

    steps = sorted(store.checkpoint_steps(run_id))
    if not steps:
        raise ValueError(f"run {run_id}: no checkpoint, so no stored cell state")
    if step is None:
        step = steps[-1]
    if step not in steps:
        raise ValueError(
            f"--step {step}: the cells' states are stored at the checkpointed steps only: {steps} "
            "(farm.checkpoint_every)"
        )
    _, arrays, cattrs = store.read_checkpoint(run_id, step)
    keys = cattrs.get("committed_keys")
    if not keys:
        raise ValueError(f"run {run_id}: its material has no DEM cells")
    if "mat_F_committed" in arrays:  # one committed F per point: an ensemble that grew has more cells
        cells = len(keys) // int(arrays["mat_F_committed"].shape[0])
    else:
        cells = int(json.loads(store.run_attrs(run_id)["spec"])["material"].get("cells", 1))
    return step, list(keys), cells


def cell_data(store, run_id: str, gauss_point: int, step: int | None = None, cell: int = 0, at_or_before=False) -> dict:
    """The DEM cell of ``gauss_point`` (its ``cell``-th of an ensemble) at a checkpointed step
    (``at_or_before``: the latest checkpoint at or before ``step``), as arrays: ``step``,
    ``x`` (disc centres), ``radius``, ``v``, ``w``, ``h`` (the cell, columns the cell vectors),
    and the touching contacts: ``a``, ``b`` (the centre of a disc and of the periodic image of
    its partner), ``fn``, ``ft`` (normal and tangential force, N/m)."""
    from worker import rve
    from worker.state import RVEState

    if at_or_before and step is not None:
        earlier = [s for s in store.checkpoint_steps(run_id) if s <= step]
        if not earlier:
            raise ValueError(f"step: no checkpoint at or before step {step}, so no stored cell state")
        step = max(earlier)
    step, keys, cells = cell_checkpoint(store, run_id, step)
    n_points = len(keys) // cells
    if not 0 <= gauss_point < n_points:
        raise ValueError(f"gauss_point: {gauss_point} is outside the run's points 0..{n_points - 1}")
    if not 0 <= cell < cells:
        raise ValueError(f"cell: {cell} is outside the run's cells 0..{cells - 1} per point")
    st = RVEState.from_dict(store.get_state(keys[gauss_point * cells + cell]))
    _, _, _, _, pfn, pft = rve.contact_state(st)
    x = st.s @ st.h.T
    touching = pfn > 0
    ci, cj, cn = st.pi[touching], st.pj[touching], st.pn[touching]
    branch = (st.s[cj] + cn - st.s[ci]) @ st.h.T  # to the image of j that touches i
    return {
        "step": int(step),
        "gauss_point": int(gauss_point),
        "cell": int(cell),
        "x": x,
        "radius": st.radius,
        "v": st.v,
        "w": st.w,
        "h": st.h,
        "a": x[ci],
        "b": x[ci] + branch,
        "i": ci,
        "j": cj,
        "fn": pfn[touching],
        "ft": pft[touching],
    }


def write_cell(store, run_id: str, gauss_point: int, out: str | os.PathLike, step=None, cell: int = 0) -> list[Path]:
    """The DEM cell of ``gauss_point`` (its ``cell``-th of an ensemble) at a checkpointed step
    (:func:`cell_data`): ``*_discs.vtu`` (vertices: radius, velocity, spin), ``*_contacts.vtu``
    (lines between the centres of touching discs, the periodic image taken: normal force
    ``fn`` and tangential force ``ft``, N/m) and ``*_box.vtu`` (the periodic cell)."""
    meshio = _meshio()
    c = cell_data(store, run_id, gauss_point, step, cell)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    stem = f"{run_id}_gp{gauss_point:03d}_cell{cell}_step{c['step']:04d}"
    n = c["x"].shape[0]
    discs = meshio.Mesh(
        _padded(c["x"]),
        [("vertex", np.arange(n).reshape(-1, 1))],
        point_data={"radius": c["radius"], "velocity": _padded(c["v"]), "spin": c["w"]},
    )
    m = c["fn"].size
    pts = np.concatenate([c["a"], c["b"]])
    lines = np.stack([np.arange(m), np.arange(m) + m], axis=1)
    contacts = meshio.Mesh(
        _padded(pts) if m else np.zeros((0, 3)),
        [("line", lines)],
        cell_data={"fn": [c["fn"]], "ft": [c["ft"]]},
    )
    corners = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]]) @ c["h"].T
    box = meshio.Mesh(_padded(corners), [("quad", np.array([[0, 1, 2, 3]]))])
    paths = [out / f"{stem}_discs.vtu", out / f"{stem}_contacts.vtu", out / f"{stem}_box.vtu"]
    for p, mesh in zip(paths, (discs, contacts, box)):
        meshio.write(p, mesh)
    return paths
