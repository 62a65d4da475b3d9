"""Bounds on the work a scene may ask for: the one table the service, the run manager and
``services.fe2.validate`` check a scene against.

Each bound names a setting (``RVEFARM_<NAME>`` for ``rvefarm serve``, docs/service.md), the scene
field it bounds (its location in a REST body), and whether the field's value must stay at or
below it (``max``) or at or above it (``min``). Values are read from the parsed scene with the
DEM layer's defaults filled in, so a scene that leaves a field out is checked on the value it
will run with.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

__all__ = ["Bound", "BOUNDS", "DEFAULTS", "Violation", "violations", "check"]


@dataclass(frozen=True)
class Bound:
    name: str  # the setting: Settings.<name>, RVEFARM_<NAME>
    loc: tuple[str, ...]  # the field's location in a scene / REST body
    what: str  # the field in words, for the message
    default: float
    kind: str  # "max": value <= bound; "min": value >= bound
    value: Callable[[Any, Any], Any]  # (spec, dem params or None) -> the value checked, or None
    description: str


def _dem(field: str):
    return lambda spec, p: None if p is None else getattr(p, field)


BOUNDS: tuple[Bound, ...] = (
    Bound(
        "max_discs",
        ("material", "dem", "n"),
        "material.dem.n (discs per RVE)",
        5000,
        "max",
        _dem("n"),
        "bound on material.dem.n (discs per RVE)",
    ),
    Bound(
        "max_elements",
        ("mesh", "nx"),
        "mesh.nx * mesh.ny (elements)",
        4096,
        "max",
        lambda s, p: s.mesh.nx * s.mesh.ny,
        "bound on mesh.nx * mesh.ny",
    ),
    Bound(
        "max_steps",
        ("loading", "steps"),
        "loading.steps",
        10000,
        "max",
        lambda s, p: s.loading.steps,
        "bound on loading.steps",
    ),
    Bound(
        "max_cells",
        ("material", "cells"),
        "material.cells (DEM cells per Gauss point)",
        16,
        "max",
        lambda s, p: s.material.cells if p is not None else None,
        "bound on material.cells",
    ),
    Bound(
        "max_prep_steps",
        ("material", "dem", "max_prep_steps"),
        "material.dem.max_prep_steps (DEM steps of one preparation)",
        50_000_000,
        "max",
        _dem("max_prep_steps"),
        "bound on material.dem.max_prep_steps",
    ),
    Bound(
        "max_relax_steps",
        ("material", "dem", "max_relax_steps"),
        "material.dem.max_relax_steps (DEM steps of one relaxation)",
        10_000_000,
        "max",
        _dem("max_relax_steps"),
        "bound on material.dem.max_relax_steps and tangent.max_relax_steps",
    ),
    Bound(
        "max_relax_steps",
        ("tangent", "max_relax_steps"),
        "tangent.max_relax_steps (DEM steps of one relaxation)",
        10_000_000,
        "max",
        lambda s, p: s.tangent.max_relax_steps if p is not None else None,
        "bound on material.dem.max_relax_steps and tangent.max_relax_steps",
    ),
    Bound(
        "min_dem_tol",
        ("material", "dem", "tol"),
        "material.dem.tol (equilibrium residual of the preparation)",
        1e-10,
        "min",
        _dem("tol"),
        "lower bound on material.dem.tol and tangent.tol (smaller tolerances cost unbounded work)",
    ),
    Bound(
        "min_dem_tol",
        ("tangent", "tol"),
        "tangent.tol (equilibrium residual of every relaxation)",
        1e-10,
        "min",
        lambda s, p: s.tangent.tol if p is not None else None,
        "lower bound on material.dem.tol and tangent.tol (smaller tolerances cost unbounded work)",
    ),
    Bound(
        "min_inertial_number",
        ("tangent", "inertial_iter"),
        "tangent.inertial_iter",
        1e-7,
        "min",
        lambda s, p: s.tangent.inertial_iter if p is not None else None,
        "lower bound on the inertial numbers of the Gauss-point runs (drive steps grow as 1/I)",
    ),
    Bound(
        "min_inertial_number",
        ("tangent", "inertial_tangent"),
        "tangent.inertial_tangent",
        1e-7,
        "min",
        lambda s, p: s.tangent.inertial_tangent if p is not None else None,
        "lower bound on the inertial numbers of the Gauss-point runs (drive steps grow as 1/I)",
    ),
    Bound(
        "max_newton_iter",
        ("solver", "max_iter"),
        "solver.max_iter (Newton iterations per step)",
        100,
        "max",
        lambda s, p: s.solver.max_iter,
        "bound on solver.max_iter",
    ),
    Bound(
        "max_cutbacks",
        ("solver", "max_cutbacks"),
        "solver.max_cutbacks",
        30,
        "max",
        lambda s, p: s.solver.max_cutbacks,
        "bound on solver.max_cutbacks",
    ),
)

# one default per setting
DEFAULTS: dict[str, float] = {}
for _b in BOUNDS:
    DEFAULTS.setdefault(_b.name, _b.default)
del _b


@dataclass(frozen=True)
class Violation:
    bound: Bound
    value: Any
    limit: float

    @property
    def message(self) -> str:
        rel = "exceeds" if self.bound.kind == "max" else "lies below"
        return f"{self.bound.what} = {self.value} {rel} the bound {self.bound.name} = {self.limit}"


def violations(spec, limits: dict | None = None, dem_params=None) -> list[Violation]:
    """Every bound the parsed scene ``spec`` breaks, under ``limits`` (setting name -> value;
    missing settings take :data:`DEFAULTS`). ``dem_params`` are the scene's DEM parameters
    (:func:`services.fe2.dem_params`, for a DEM scene; None otherwise: the DEM bounds are then
    not checked)."""
    lim = {**DEFAULTS, **(limits or {})}
    out = []
    for b in BOUNDS:
        if b.name not in lim or lim[b.name] is None:
            continue
        v = b.value(spec, dem_params)
        if v is None:
            continue
        bad = v > lim[b.name] if b.kind == "max" else v < lim[b.name]
        if bad:
            out.append(Violation(b, v, lim[b.name]))
    return out


def check(spec, limits: dict | None = None, dem_params=None) -> None:
    """Raise ValueError naming the first bound the scene breaks (see :func:`violations`)."""
    v = violations(spec, limits, dem_params)
    if v:
        raise ValueError(v[0].message)
