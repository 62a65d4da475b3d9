"""Bounds on the work a scene may ask for: the one table the service, the run manager and
``services.fe2.validate`` check a scene against.

Each bound is a setting (``RVEFARM_<NAME>`` for ``rvefarm serve``, docs/service.md) with one
default, and bounds one or more scene fields (each with its location in a REST body) from above
(``max``: value <= bound) or below (``min``: value >= bound). Values are read from the parsed
scene with the DEM layer's defaults filled in, so a scene that leaves a field out is checked on
the value it will run with; the bounds marked ``dem`` apply to DEM scenes only.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

__all__ = ["Bound", "Checked", "BOUNDS", "DEFAULTS", "Violation", "violations", "check"]


@dataclass(frozen=True)
class Checked:
    """A scene field a bound checks."""

    loc: tuple[str, ...]  # its location in a scene / REST body
    what: str  # the field in words, for the message
    value: Callable[[Any, Any], Any]  # (spec, DEM parameters) -> the value checked, or None


@dataclass(frozen=True)
class Bound:
    name: str  # the setting: Settings.<name>, RVEFARM_<NAME>
    default: float
    kind: str  # "max": value <= bound; "min": value >= bound
    description: str
    fields: tuple[Checked, ...]
    dem: bool = True  # checked on DEM scenes only


def _dem(field: str):
    return lambda spec, p: getattr(p, field)


BOUNDS: tuple[Bound, ...] = (
    Bound(
        "max_discs",
        5000,
        "max",
        "bound on material.dem.n (discs per RVE)",
        (Checked(("material", "dem", "n"), "material.dem.n (discs per RVE)", _dem("n")),),
    ),
    Bound(
        "max_elements",
        4096,
        "max",
        "bound on mesh.nx * mesh.ny",
        (Checked(("mesh", "nx"), "mesh.nx * mesh.ny (elements)", lambda s, p: s.mesh.nx * s.mesh.ny),),
        dem=False,
    ),
    Bound(
        "max_steps",
        10000,
        "max",
        "bound on loading.steps",
        (Checked(("loading", "steps"), "loading.steps", lambda s, p: s.loading.steps),),
        dem=False,
    ),
    Bound(
        "max_cells",
        16,
        "max",
        "bound on material.cells",
        (
            Checked(("material", "cells"), "material.cells (DEM cells per Gauss point)", lambda s, p: s.material.cells),
            Checked(
                ("material", "cells_max"),
                "material.cells_max (the cells an ensemble may grow to)",
                lambda s, p: s.material.cells_max,
            ),
        ),
    ),
    Bound(
        "max_prep_steps",
        50_000_000,
        "max",
        "bound on material.dem.max_prep_steps",
        (
            Checked(
                ("material", "dem", "max_prep_steps"),
                "material.dem.max_prep_steps (DEM steps of one preparation)",
                _dem("max_prep_steps"),
            ),
        ),
    ),
    Bound(
        "max_relax_steps",
        10_000_000,
        "max",
        "bound on material.dem.max_relax_steps and tangent.max_relax_steps",
        (
            Checked(
                ("material", "dem", "max_relax_steps"),
                "material.dem.max_relax_steps (DEM steps of one relaxation)",
                _dem("max_relax_steps"),
            ),
            Checked(
                ("tangent", "max_relax_steps"),
                "tangent.max_relax_steps (DEM steps of one relaxation)",
                lambda s, p: s.tangent.max_relax_steps,
            ),
        ),
    ),
    Bound(
        "min_dem_tol",
        1e-10,
        "min",
        "lower bound on material.dem.tol and tangent.tol (smaller tolerances cost unbounded work)",
        (
            Checked(
                ("material", "dem", "tol"), "material.dem.tol (equilibrium residual of the preparation)", _dem("tol")
            ),
            Checked(
                ("tangent", "tol"), "tangent.tol (equilibrium residual of every relaxation)", lambda s, p: s.tangent.tol
            ),
        ),
    ),
    Bound(
        "min_inertial_number",
        1e-7,
        "min",
        "lower bound on the inertial numbers of the Gauss-point runs (drive steps grow as 1/I)",
        (
            Checked(("tangent", "inertial_iter"), "tangent.inertial_iter", lambda s, p: s.tangent.inertial_iter),
            Checked(
                ("tangent", "inertial_tangent"), "tangent.inertial_tangent", lambda s, p: s.tangent.inertial_tangent
            ),
        ),
    ),
    Bound(
        "max_newton_iter",
        100,
        "max",
        "bound on solver.max_iter",
        (
            Checked(
                ("solver", "max_iter"), "solver.max_iter (Newton iterations per step)", lambda s, p: s.solver.max_iter
            ),
        ),
        dem=False,
    ),
    Bound(
        "max_cutbacks",
        30,
        "max",
        "bound on solver.max_cutbacks",
        (Checked(("solver", "max_cutbacks"), "solver.max_cutbacks", lambda s, p: s.solver.max_cutbacks),),
        dem=False,
    ),
)

DEFAULTS: dict[str, float] = {b.name: b.default for b in BOUNDS}


@dataclass(frozen=True)
class Violation:
    bound: Bound
    field: Checked
    value: Any
    limit: float

    @property
    def loc(self) -> tuple[str, ...]:
        return self.field.loc

    @property
    def message(self) -> str:
        rel = "exceeds" if self.bound.kind == "max" else "lies below"
        return f"{self.field.what} = {self.value} {rel} the bound {self.bound.name} = {self.limit}"


def violations(spec, limits: dict | None = None, dem_params=None) -> list[Violation]:
    """Every bound the parsed scene ``spec`` breaks, under ``limits`` (setting name -> value;
    missing settings take :data:`DEFAULTS`). ``dem_params`` are the scene's DEM parameters
    (:func:`services.fe2.dem_params`, for a DEM scene; None otherwise: the DEM bounds are then
    not checked)."""
    lim = {**DEFAULTS, **(limits or {})}
    out = []
    for b in BOUNDS:
        if lim.get(b.name) is None or (b.dem and dem_params is None):
            continue
        for f in b.fields:
            v = f.value(spec, dem_params)
            if v is None:
                continue
            if (v > lim[b.name]) if b.kind == "max" else (v < lim[b.name]):
                out.append(Violation(b, f, v, lim[b.name]))
    return out


def check(spec, limits: dict | None = None, dem_params=None) -> None:
    """Raise ValueError naming the first bound the scene breaks (see :func:`violations`)."""
    v = violations(spec, limits, dem_params)
    if v:
        raise ValueError(v[0].message)
