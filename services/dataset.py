"""A run's histories as an ``xarray.Dataset``, straight from the zarr store.

Every history array of the run (``runs/<id>/history/*``, one row per committed step) becomes a
variable with named dimensions:

- ``step``: the committed steps (0 is the prestressed initial state), with the coordinates
  ``load_factor`` (lambda in [0, 1]) and ``strain`` (the macro strain of the load path,
  ``load_factor * loading.strain``);
- ``gauss_point`` (element-major: element ``gauss_point // 4``, its point ``gauss_point % 4``),
  with ``element`` and the reference coordinates ``X_gp`` (``gauss_point, axis``);
- ``node``, with the reference coordinates ``X`` (``node, axis``); ``element`` with
  ``connectivity`` (``element, corner``);
- tensor indices ``i, J`` (F and P: the first index current, the second reference), ``i, j``
  (the mean strain and Cauchy stress), and ``i, J, k, L`` for the tangent D = dP/dF.

Units and a description are in each variable's attributes (2D: stresses are forces per unit
thickness, N/m). The run's name, scene, status and id are the dataset's attributes. Rows
without a value hold NaN (``D`` and the det Q fields where no tangent was recorded: see
``has_D``; ``store_bytes`` between checkpoints).

Needs the ``export`` extra (``pip install -e ".[export]"``): xarray is not a core dependency.
"""

from __future__ import annotations

import json

import numpy as np

# name: (dimensions after "step", unit, description). A history not listed here gets dimensions
# of its own name (name_0, name_1, ...) and no unit.
VARIABLES: dict[str, tuple[tuple[str, ...], str, str]] = {
    "load": ((), "1", "macro strain of the load path (load_factor * loading.strain)"),
    "load_factor": ((), "1", "load factor lambda"),
    "F": (("gauss_point", "i", "J"), "1", "deformation gradient seen by the material"),
    "P": (("gauss_point", "i", "J"), "N/m", "first Piola-Kirchhoff stress (per unit thickness)"),
    "P_se": (("gauss_point", "i", "J"), "N/m", "standard error of P over the point's cells"),
    "D": (("gauss_point", "i", "J", "k", "L"), "N/m", "tangent dP/dF (NaN where not recorded)"),
    "E": (("i", "j"), "1", "specimen mean nominal strain"),
    "sigma": (("i", "j"), "N/m", "specimen mean Cauchy stress, tension positive"),
    "p": ((), "N/m", "mean pressure, compression positive"),
    "q": ((), "N/m", "deviator stress (s1 - s2) / 2 of the principal stresses"),
    "E_v": ((), "1", "volumetric strain, tension positive"),
    "reaction": ((), "N/m", "platen reaction along the platen component"),
    "displacement": ((), "m", "platen displacement along the platen component"),
    "platen_stress": ((), "N/m", "platen reaction over the current platen length"),
    "u": (("node", "axis"), "m", "nodal displacement"),
    "detq_min": (("gauss_point",), "(N/m)^2", "min over the normal angle of det Q (NaN where not recorded)"),
    "detq_angle": (("gauss_point",), "rad", "reference normal angle of the minimum of det Q"),
    "unstable": (("gauss_point",), "1", "det Q <= 0 beyond the noise band"),
    "noise_band": (("gauss_point",), "(N/m)^2", "det Q noise band of the point"),
    "eps": (("gauss_point",), "1", "perturbation of F used for the rate tangent"),
    "eps_ratio": (("gauss_point",), "1", "eps / |df dF|"),
    "newton_iter": ((), "1", "Newton corrections of the step"),
    "cutbacks": ((), "1", "failed attempts of the step before the accepted one"),
    "forced": ((), "1", "accepted at solver.accept_tol (not in equilibrium to floor_tol)"),
    "accepted_at_noise": ((), "1", "accepted within solver.noise_factor of the measured noise"),
    "residual": (("iteration",), "1", "relative residual after each material evaluation (NaN-padded)"),
    "noise_residual": ((), "1", "relative residual the standard error of P produces"),
    "has_D": ((), "1", "a tangent was recorded at this step"),
    "dem_steps": ((), "1", "DEM time steps spent on the step, all points"),
    "dem_steps_gp": (
        ("gauss_point",),
        "1",
        "DEM time steps of the point's tasks in the step (a shared task counts for each point)",
    ),
    "task_time_s": ((), "s", "Gauss-point task time of the step"),
    "task_total_s": ((), "s", "task time including the tasks' overheads"),
    "farm_call_s": ((), "s", "wall time the driver waited for the farm"),
    "driver_epoch": ((), "1", "lock epoch of the drive that committed the step"),
    "store_bytes": ((), "B", "store size at the step's checkpoint (0 between checkpoints)"),
}


def history_dims(name: str, ndim: int) -> tuple[tuple[str, ...], str, str]:
    """(dimensions after "step", unit, description) of a history of ``ndim`` dimensions (step
    included): from :data:`VARIABLES`, or generic ``name_0, name_1, ...`` for a history it does
    not list or whose layout differs."""
    dims, unit, desc = VARIABLES.get(name, ((), "", ""))
    if len(dims) != ndim - 1:
        return tuple(f"{name}_{k}" for k in range(ndim - 1)), unit, desc
    return dims, unit, desc


def _xarray():
    try:
        import xarray
    except ModuleNotFoundError:
        raise ModuleNotFoundError(
            "reading a run as an xarray Dataset needs xarray: pip install -e '.[export]'"
        ) from None
    return xarray


def gauss_point_places(X: np.ndarray, elements: np.ndarray) -> np.ndarray:
    """(..., n_elements * 4, 2) places of the Gauss points, element-major, for node coordinates
    ``X`` (..., n_nodes, 2): the reference ones, or current ones (X + u) of one or many steps."""
    from macro.element import GAUSS_XI, shape

    N = shape(GAUSS_XI)  # (4 points, 4 corners)
    places = np.einsum("gc,...ecd->...egd", N, X[..., elements, :])
    return places.reshape(*places.shape[:-3], -1, 2)


def gauss_point_coordinates(mesh) -> np.ndarray:
    """(n_elements * 4, 2) reference coordinates of the Gauss points, element-major."""
    return gauss_point_places(mesh.X, mesh.elements)


def run_dataset(store, run_id: str):
    """The run ``run_id`` of ``store`` (a :class:`services.store.RunStore` or its URL) as an
    ``xarray.Dataset`` (module docstring). KeyError for no such run."""
    xr = _xarray()
    from macro.scenes import problem_from_spec
    from macro.spec import parse_scene

    from .store import RunStore

    rs = store if isinstance(store, RunStore) else RunStore(str(store))
    attrs = rs.run_attrs(run_id)
    raw_spec = rs.spec(run_id)
    spec = parse_scene(raw_spec)
    mesh = problem_from_spec(spec).mesh
    hist = rs.histories(run_id)
    n = min((v.shape[0] for v in hist.values()), default=0)
    data = {}
    for name, v in hist.items():
        if name in ("load", "load_factor"):
            continue  # coordinates
        dims, unit, desc = history_dims(name, v.ndim)
        data[name] = (("step", *dims), v[:n], {"units": unit, "description": desc})
    coords = {
        "step": np.arange(n),
        "load_factor": ("step", hist["load_factor"][:n] if "load_factor" in hist else np.full(n, np.nan)),
        "strain": ("step", hist["load"][:n] if "load" in hist else np.full(n, np.nan)),
        "X": (("node", "axis"), mesh.X, {"units": "m", "description": "reference node coordinates"}),
        "connectivity": (("element", "corner"), mesh.elements, {"description": "node indices, counter-clockwise"}),
        "X_gp": (("gauss_point", "axis"), gauss_point_coordinates(mesh), {"units": "m"}),
        "element_of_gp": ("gauss_point", np.repeat(np.arange(mesh.elements.shape[0]), 4)),
        "axis": ["x", "y"],
    }
    ds = xr.Dataset(dict(sorted(data.items())), coords=coords)
    ds["strain"].attrs.update(units="1", description=VARIABLES["load"][2])
    ds["load_factor"].attrs.update(units="1", description=VARIABLES["load_factor"][2])
    ds.attrs.update(
        run_id=run_id,
        name=str(attrs.get("name", "")),
        scene=str(attrs.get("scene", "")),
        status=str(attrs.get("status", "")),
        loading_strain=float(spec.loading.strain),
        spec=json.dumps(raw_spec),
    )
    return ds


# the per-Gauss-point histories a field snapshot carries (those the run has)
FIELD_NAMES = ("F", "P", "detq_min", "detq_angle", "unstable", "P_se", "dem_steps_gp")


def fields_at(store, run_id: str, step: int | None = None) -> dict:
    """One committed step's fields on the mesh, as plain lists (the REST route and the Python
    client; no xarray needed): ``step`` (default the last), ``steps`` (committed so far),
    ``load_factor``, ``strain``, the mesh (``X``, ``connectivity``), the nodal displacements
    ``u`` (None for runs made before they were recorded) and per Gauss point ``gauss``: ``X``
    (reference places) and the histories of :data:`FIELD_NAMES` the run has, with
    ``detq_normalised`` (det Q over its value at step 0). ValueError for a step outside the
    committed ones; KeyError for no such run."""
    from macro.scenes import problem_from_spec
    from macro.spec import parse_scene

    from .store import RunStore

    rs = store if isinstance(store, RunStore) else RunStore(str(store))
    names = ("load_factor", "load", "u", *FIELD_NAMES)
    n = rs.history_length(run_id, "load_factor")
    if n == 0:
        raise ValueError(f"run {run_id}: no committed step yet")
    if step is None:
        step = n - 1
    if not 0 <= step < n:
        raise ValueError(f"step: {step} is outside the run's committed steps 0..{n - 1}")
    rows = rs.history_rows(run_id, names, step)
    mesh = problem_from_spec(parse_scene(rs.spec(run_id))).mesh
    gauss = {"X": gauss_point_coordinates(mesh).tolist()}
    for name in FIELD_NAMES:
        if name in rows:
            gauss[name] = rows[name].tolist()
    if "detq_min" in rows:
        ref = rs.history_rows(run_id, ("detq_min",), 0)["detq_min"]
        with np.errstate(divide="ignore", invalid="ignore"):
            gauss["detq_normalised"] = np.where(ref != 0, rows["detq_min"] / ref, np.nan).tolist()
    return {
        "step": int(step),
        "steps": int(n),
        "load_factor": float(rows["load_factor"]),
        "strain": float(rows["load"]) if "load" in rows else float("nan"),
        "X": mesh.X.tolist(),
        "connectivity": mesh.elements.tolist(),
        "u": rows["u"].tolist() if "u" in rows else None,
        "gauss": gauss,
    }
