"""Typed scene specification (docs/design.md section 5), shared by scene files, the CLI and the REST API.

Frozen pydantic v2 models; unknown keys are refused everywhere except in the free
``[material.dem]`` table (DEM parameters, validated by the DEM layer). Units are SI and stated per
field (``json_schema_extra={"unit": ...}``, collected by :func:`units`); 2D stresses and moduli
are forces per unit length [N/m].

Rules beyond the field bounds:

- ``name``, ``scene`` and ``sigma0`` are required; every table has defaults (the paper's mesh:
  0.05 m x 0.10 m, nx = ny = 2, i.e. 4 elements and 16 Gauss points);
- ``platen`` is accepted only for ``oedometer`` and ``biaxial`` (default ``smooth``); giving it
  for ``isochoric`` or ``shear`` is an error, not silently ignored;
- compression scenes need ``loading.strain < 1`` (the platen must stay above the base);
- ``solver.floor_tol >= solver.tol``; ``solver.accept_tol``, when set, ``>= solver.floor_tol``.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Literal, Union

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    StrictBool,
    StrictFloat,
    StrictInt,
    StrictStr,
    ValidationError,
    model_validator,
)

__all__ = [
    "MeshSpec",
    "LoadingSpec",
    "NeoHookeanSpec",
    "MaterialSpec",
    "TangentSpec",
    "SolverSpec",
    "SceneSpec",
    "RESUME_SOLVER_KEYS",
    "load_scene",
    "parse_scene",
    "units",
    "format_errors",
]

SceneName = Literal["oedometer", "biaxial", "isochoric", "shear"]


def _u(unit: str) -> dict:
    return {"unit": unit}


class _Spec(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", populate_by_name=True, allow_inf_nan=False)


class MeshSpec(_Spec):
    """The modelled domain (the quarter specimen for ``biaxial``), a structured Q4 mesh."""

    width: float = Field(0.05, gt=0.0, description="domain width W [m]", json_schema_extra=_u("m"))
    height: float = Field(0.10, gt=0.0, description="domain height H [m]", json_schema_extra=_u("m"))
    nx: int = Field(2, ge=1, le=512, description="elements along x", json_schema_extra=_u("1"))
    ny: int = Field(2, ge=1, le=512, description="elements along y", json_schema_extra=_u("1"))


class LoadingSpec(_Spec):
    """Displacement-controlled load path."""

    strain: float = Field(
        0.10,
        ge=0.0,
        description="final nominal axial strain (shear strain for shear), magnitude",
        json_schema_extra=_u("1"),
    )
    steps: int = Field(100, ge=1, le=100000, description="macro load steps", json_schema_extra=_u("1"))


class NeoHookeanSpec(_Spec):
    """Analytic stand-in material; prestress -sigma0 I added to the hyperelastic stress."""

    shear_modulus: float = Field(2.0e7, gt=0.0, description="G [N/m]", json_schema_extra=_u("N/m"))
    bulk_modulus: float = Field(5.0e7, gt=0.0, description="2D bulk modulus K [N/m]", json_schema_extra=_u("N/m"))
    fibre_modulus: float = Field(
        0.0, ge=0.0, description="fibre stiffness k_f [N/m]; 0 = isotropic", json_schema_extra=_u("N/m")
    )
    fibre_angle: float = Field(
        0.0, ge=-180.0, le=180.0, description="fibre angle to x [deg]", json_schema_extra=_u("deg")
    )


DemValue = Union[StrictBool, StrictInt, StrictFloat, StrictStr]


class MaterialSpec(_Spec):
    """Which material sits at the Gauss points."""

    kind: Literal["dem", "neo-hookean"] = Field("dem", json_schema_extra=_u("-"))
    samples: Literal["shared", "per-point"] = Field(
        "shared", description="shared: one prepared sample copied to every Gauss point", json_schema_extra=_u("-")
    )
    dem: dict[str, DemValue] = Field(
        default_factory=dict,
        description="DEM parameters, names as on the command line (validated by the DEM layer)",
        json_schema_extra=_u("-"),
    )
    neo_hookean: NeoHookeanSpec = Field(default_factory=NeoHookeanSpec, alias="neo-hookean")
    cells: int = Field(
        1,
        ge=1,
        le=64,
        description="DEM cells per Gauss point, independently prepared (seeds "
        "seed + c for cell c; per-point samples: seed + M g + c): P and D are their means, the "
        "standard error of P the noise the solver accepts steps at",
        json_schema_extra=_u("1"),
    )
    cells_max: int | None = Field(
        2,
        ge=1,
        le=64,
        description="cells per Gauss point the run may grow to: a step that still fails after its "
        "cut-backs adds a cell to every point (seeds seed + c; per-point samples seed + n c + g for "
        "the added cell c of point g, n points), driven along the committed path, and is tried "
        "again from its nominal increment; at or below cells, or null: never",
        json_schema_extra=_u("1"),
    )


class TangentSpec(_Spec):
    """How the DEM tangent D = dP/dF is obtained (docs/design.md section 2)."""

    method: Literal["rate", "algorithmic", "condensed"] = Field("rate", json_schema_extra=_u("-"))
    df: float = Field(0.01, gt=0.0, description="variation step", json_schema_extra=_u("1"))
    eps: float = Field(2.0e-5, gt=0.0, description="perturbation of F (absolute)", json_schema_extra=_u("1"))
    # scene defaults, measured on the FE2 time / error front at the paper's size (docs/fe2_front.md):
    # FIRE 2.0 relaxations at inertial numbers 10x below the paper's (1.5e-3, 1.5e-4); the paper's
    # own settings are worker.gauss.PAPER_SETTINGS
    inertial_iter: float = Field(
        1.5e-4,
        gt=0.0,
        le=0.5,
        description="inertial number of base (iteration) runs (the paper: 1.5e-3)",
        json_schema_extra=_u("1"),
    )
    inertial_tangent: float = Field(
        1.5e-5,
        gt=0.0,
        le=0.5,
        description="inertial number of variation and perturbation runs (the paper: 1.5e-4)",
        json_schema_extra=_u("1"),
    )
    tol: float = Field(
        1.0e-5, gt=0.0, lt=1.0, description="equilibrium residual R of every relaxation", json_schema_extra=_u("1")
    )
    max_relax_steps: int | None = Field(
        None, ge=1, description="relaxation step cap (default: the DEM's)", json_schema_extra=_u("1")
    )
    relax_damping: float = Field(
        0.0,
        ge=0.0,
        lt=1.0,
        description="local (Cundall) damping alpha of the "
        "relaxation ending every Gauss-point run; drives are never damped (0: none, "
        "as the paper)",
        json_schema_extra=_u("1"),
    )
    relax_fire: StrictBool = Field(
        True,
        description="FIRE 2.0 relaxations (Guenole et al. 2020; adaptive time "
        "step up to material.dem fire_dt_max sqrt(m_min/k_n)), alone or with relax_damping",
        json_schema_extra=_u("-"),
    )
    # false: measured on the FE2 front (0.80 of the DEM steps, the same mean error) and on the
    # 3 x 6 per-point biaxial to 2 % (0.75 of the DEM steps, no cut-back; docs/fe2_front.md)
    relax_tangent_runs: StrictBool = Field(
        False,
        description="relax the variation and perturbation runs at their end (false: D compares their P "
        "at the end of their drives; base runs always relax)",
        json_schema_extra=_u("-"),
    )
    fallback_floor: float = Field(
        1.0e-4,
        gt=0.0,
        description="increment floor below which the scene's loading direction replaces F_(n+1) - F_n",
        json_schema_extra=_u("1"),
    )
    newton: Literal["rate", "algorithmic", "condensed"] | None = Field(
        None,
        description="tangent operator of the Newton iterations (null: method); the tangent of method is "
        "then computed only at the committed steps it is recorded at (detq_every)",
        json_schema_extra=_u("-"),
    )
    detq_every: int = Field(
        1,
        ge=0,
        le=100000,
        description="record the tangent of method (and det Q) at every "
        "k-th committed step (record index % k == 0); 0: never",
        json_schema_extra=_u("1"),
    )
    eps_relative: float | None = Field(
        None,
        gt=0.0,
        le=100.0,
        description="when set: eps = eps_relative df "
        "max|F_(n+1) - F_n|, within [eps_floor, eps_cap], instead of the absolute "
        "eps",
        json_schema_extra=_u("1"),
    )
    eps_floor: float = Field(2.0e-7, gt=0.0, description="smallest relative eps", json_schema_extra=_u("1"))
    eps_cap: float = Field(2.0e-5, gt=0.0, description="largest relative eps", json_schema_extra=_u("1"))

    @model_validator(mode="after")
    def _eps_bounds(self):
        if self.eps_floor > self.eps_cap:
            raise ValueError(f"tangent.eps_floor ({self.eps_floor}) must be <= tangent.eps_cap ({self.eps_cap})")
        if self.method == "algorithmic" and self.newton not in (None, "algorithmic"):
            raise ValueError(
                "tangent.method = 'algorithmic' is recorded only as the Newton operator too "
                "(tangent.newton null or 'algorithmic')"
            )
        return self


class FarmSpec(_Spec):
    """How Gauss-point jobs are farmed out and stored (docs/design.md section 4)."""

    f_grid: float = Field(
        1.0e-12,
        gt=0.0,
        le=1.0e-6,
        description="grid of trial F components: the DEM runs at the gridded F, so equal work gets equal task keys",
        json_schema_extra=_u("1"),
    )
    merge_tol: float = Field(
        0.0,
        ge=0.0,
        le=1.0e-2,
        description="Gauss points with the same committed state "
        "whose trial F agree within this (max-abs) share one job; 0 = exact only",
        json_schema_extra=_u("1"),
    )
    checkpoint_every: int = Field(
        1, ge=1, description="checkpoint every k committed steps (and the last)", json_schema_extra=_u("1")
    )
    twin: bool = Field(True, description="also run the direct-DEM twin on the same sample", json_schema_extra=_u("-"))
    twin_points: int = Field(50, ge=1, le=10000, description="output points of the twin", json_schema_extra=_u("1"))
    retries: int = Field(
        3, ge=0, le=20, description="resubmissions of a task lost with its worker", json_schema_extra=_u("1")
    )


class SolverSpec(_Spec):
    """Incremental Newton-Raphson options (all dimensionless)."""

    # tol 1e-3: above the DEM stress noise; 1e-4 cost 1.7 times the wall time for the same answer and
    # 1e-6 took 7-19 Newton iterations per step where 1e-3 took 3-4 (docs/time_vs_error.md)
    tol: float = Field(
        1.0e-3, gt=0.0, lt=1.0, description="relative residual |T^T R| / |f| for convergence", json_schema_extra=_u("1")
    )
    floor_tol: float = Field(
        1.0e-2,
        gt=0.0,
        lt=1.0,
        description="looser tolerance accepted when the residual stagnates (material noise floor)",
        json_schema_extra=_u("1"),
    )
    max_iter: int = Field(20, ge=1, le=1000, description="Newton iterations per step", json_schema_extra=_u("1"))
    stagnation_ratio: float = Field(
        0.9,
        gt=0.0,
        le=1.0,
        description="stagnation when r_k > ratio r_(k-1) after a fresh-tangent update",
        json_schema_extra=_u("1"),
    )
    divergence_factor: float = Field(
        1.0e3, gt=1.0, description="divergence when r_k > factor r_0", json_schema_extra=_u("1")
    )
    max_cutbacks: int = Field(
        8, ge=0, le=60, description="consecutive step cut-backs before giving up", json_schema_extra=_u("1")
    )
    cutback_factor: float = Field(
        0.5, gt=0.0, lt=1.0, description="step multiplier on a cut-back", json_schema_extra=_u("1")
    )
    growth_factor: float = Field(
        2.0,
        ge=1.0,
        description="step multiplier on regrowth (capped at max_growth times the nominal step)",
        json_schema_extra=_u("1"),
    )
    easy_iterations: int = Field(
        4, ge=0, description="a step converged within this many iterations is easy", json_schema_extra=_u("1")
    )
    easy_steps: int = Field(
        2, ge=1, description="easy steps in a row before the step grows again", json_schema_extra=_u("1")
    )
    max_growth: float = Field(
        1.0,
        ge=1.0,
        le=1000.0,
        description="largest increment as a multiple of the "
        "nominal step 1/steps: > 1 lets easy stretches grow past it (adaptive load "
        "steps)",
        json_schema_extra=_u("1"),
    )
    hard_iterations: int | None = Field(
        None,
        ge=1,
        le=1000,
        description="a step that needed more corrections "
        "than this makes the next one smaller by cutback_factor, down to "
        "min_fraction of the nominal step (adaptive load steps; null: only "
        "failed steps cut back)",
        json_schema_extra=_u("1"),
    )
    min_fraction: float = Field(
        0.25,
        gt=0.0,
        le=1.0,
        description="smallest increment the iteration-count "
        "control shrinks to, as a fraction of the nominal step (cut-backs after a "
        "failure may go below it)",
        json_schema_extra=_u("1"),
    )
    tangent_reuse: int = Field(
        0,
        ge=0,
        description="solves a tangent D may serve after the one it was "
        "computed for (0: full Newton; >0: modified Newton across iterations "
        "and steps)",
        json_schema_extra=_u("1"),
    )
    predictor: Literal["tangent", "none"] = Field(
        "tangent",
        description="tangent: first trial of a step from the last tangent's linear response "
        "to the prescribed increment; none: prescribed dofs moved alone",
        json_schema_extra=_u("-"),
    )
    fbar: bool = Field(False, description="F-bar element against volumetric locking", json_schema_extra=_u("-"))
    noise_factor: float = Field(
        2.0,
        ge=0.0,
        le=100.0,
        description="with an ensemble of cells per Gauss point "
        "(material.cells > 1): where Newton stagnates or reaches max_iter, a step is accepted "
        "when its residual is within this many times the residual the standard error of P "
        "alone produces (recorded as accepted at the noise); 0: never",
        json_schema_extra=_u("1"),
    )
    accept_tol: float | None = Field(
        None,
        gt=0.0,
        lt=1.0,
        description="largest residual a step that cannot converge may be accepted with: "
        "after max_cutbacks failures the attempt that got furthest with an iterate at or below it is "
        "committed there (recorded as forced) and the next step starts from the nominal increment; "
        "null: the run stops at such a step",
        json_schema_extra=_u("1"),
    )

    @model_validator(mode="after")
    def _floor_above_tol(self):
        if self.floor_tol < self.tol:
            raise ValueError(f"solver.floor_tol ({self.floor_tol}) must be >= solver.tol ({self.tol})")
        if self.accept_tol is not None and self.accept_tol < self.floor_tol:
            raise ValueError(f"solver.accept_tol ({self.accept_tol}) must be >= solver.floor_tol ({self.floor_tol})")
        return self


# Solver options a run may change when it is resumed (services.fe2.change_solver): they decide how
# the load path is stepped and when a step is accepted, not what the material or the elements
# compute (solver.fbar does: it stays fixed, like every other section of the scene).
RESUME_SOLVER_KEYS = tuple(k for k in SolverSpec.model_fields if k != "fbar")


class SceneSpec(_Spec):
    """A macro element test: scene, domain, load path, material, tangent, solver."""

    name: str = Field(min_length=1, max_length=200, json_schema_extra=_u("-"))
    scene: SceneName = Field(json_schema_extra=_u("-"))
    platen: Literal["smooth", "rough"] | None = Field(
        None, description="oedometer and biaxial only; default smooth", json_schema_extra=_u("-")
    )
    sigma0: float = Field(gt=0.0, description="confining stress [N/m, 2D]", json_schema_extra=_u("N/m"))
    mesh: MeshSpec = Field(default_factory=MeshSpec)
    loading: LoadingSpec = Field(default_factory=LoadingSpec)
    material: MaterialSpec = Field(default_factory=MaterialSpec)
    tangent: TangentSpec = Field(default_factory=TangentSpec)
    solver: SolverSpec = Field(default_factory=SolverSpec)
    farm: FarmSpec = Field(default_factory=FarmSpec)

    @model_validator(mode="after")
    def _scene_rules(self):
        if self.platen is not None and self.scene not in ("oedometer", "biaxial"):
            raise ValueError(
                f"platen is only defined for the oedometer and biaxial scenes, not for scene {self.scene!r}: remove it"
            )
        if self.scene != "shear" and self.loading.strain >= 1.0:
            raise ValueError(f"loading.strain must be < 1 for scene {self.scene!r}, got {self.loading.strain}")
        return self

    @property
    def platen_used(self) -> str | None:
        """The platen in effect: smooth by default for oedometer and biaxial, None otherwise."""
        if self.scene in ("oedometer", "biaxial"):
            return self.platen or "smooth"
        return None


# keys a stored run's scene lacks when it was created before they existed, at the value the run
# meant then (a stored scene is the whole spec, every key written, so a missing key is an old run's)
STORED_ABSENT_AS = {("tangent", "relax_tangent_runs"): True, ("material", "cells_max"): None}


def stored_scene(d: dict) -> dict:
    """A stored run's scene dict with the keys it predates set to their meaning then
    (:data:`STORED_ABSENT_AS`): a run resumed after a default changed goes on as it began."""
    d = dict(d)
    for (section, key), value in STORED_ABSENT_AS.items():
        sec = d.get(section)
        if isinstance(sec, dict) and key not in sec:
            d[section] = {**sec, key: value}
    return d


def format_errors(exc: ValidationError) -> str:
    """One line per error: ``field 'mesh.width': Input should be greater than 0 (got -1)``."""
    lines = []
    for err in exc.errors():
        loc = ".".join(str(p) for p in err.get("loc", ())) or "<scene>"
        msg = err.get("msg", "invalid").removeprefix("Value error, ")
        if err.get("type") == "missing":
            msg = "required field is missing"
        elif err.get("type") == "extra_forbidden":
            msg = "unknown key"
        got = "" if err.get("type") in ("missing", "extra_forbidden", "value_error") else f" (got {err.get('input')!r})"
        lines.append(f"field '{loc}': {msg}{got}")
    return "; ".join(lines)


def parse_scene(data: dict, source: str = "scene", strict: bool = False) -> SceneSpec:
    """Validate a dict into a :class:`SceneSpec`, raising ValueError with a readable message.

    Parameters
    ----------
    data : dict
        The scene, e.g. a parsed TOML file or a REST body.
    source : str
        Named in the error message (a path).
    strict : bool
        No type coercion anywhere (a "10" or a true is no number), as the REST body is validated.
        False keeps the fields' own rules (the Strict* fields stay strict).
    """
    if not isinstance(data, dict):
        raise ValueError(f"{source}: a scene must be a table/object, got {type(data).__name__}")
    try:
        # strict=False would switch the Strict* fields' own strictness off: pass None instead
        return SceneSpec.model_validate(data, strict=True if strict else None)
    except ValidationError as exc:
        raise ValueError(f"{source}: invalid scene: {format_errors(exc)}") from None


def load_scene(path: str | Path) -> SceneSpec:
    """Read and validate a TOML scene file.

    Raises
    ------
    ValueError
        When the file is missing, is not valid TOML or does not validate.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ValueError(f"{path}: cannot read scene file ({exc.strerror})") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{path}: not valid TOML: {exc}") from None
    return parse_scene(data, source=str(path))


def units(model: type[BaseModel] = SceneSpec, prefix: str = "") -> dict[str, str]:
    """Units of every field, flattened with dotted names (``mesh.width`` -> ``m``)."""
    out: dict[str, str] = {}
    for name, f in model.model_fields.items():
        key = prefix + (f.alias or name)
        ann = f.annotation
        if isinstance(ann, type) and issubclass(ann, BaseModel):
            out.update(units(ann, key + "."))
        else:
            extra = f.json_schema_extra if isinstance(f.json_schema_extra, dict) else {}
            out[key] = str(extra.get("unit", "-"))
    return out


def reference_markdown() -> str:
    """The scene-spec reference (docs/scene.md): every table and key with its type, default, unit
    and description, generated from the models, so the document cannot drift from the code."""
    import json as _json
    import typing

    def name_of(ann) -> str:
        origin, args = typing.get_origin(ann), typing.get_args(ann)
        if origin is typing.Literal:
            return " \\| ".join(f"`{a}`" for a in args)
        if origin is typing.Union or type(ann).__name__ == "UnionType":
            return " or ".join(name_of(a) for a in args)
        if origin is dict:
            return "table"
        if ann is type(None):
            return "null"
        return {"StrictBool": "bool", "StrictInt": "int", "StrictFloat": "float"}.get(
            getattr(ann, "__name__", str(ann)), getattr(ann, "__name__", str(ann))
        )

    def typ(f) -> str:
        return name_of(f.annotation)

    def default(f) -> str:
        if f.default_factory is not None:
            return "(table)" if isinstance(f.annotation, type) and issubclass(f.annotation, BaseModel) else "{}"
        if f.is_required():
            return "required"
        return "`" + _json.dumps(f.default) + "`"

    def section(model: type[BaseModel], name: str) -> list[str]:
        out = [
            f"## `{name}`" if name else "## top level",
            "",
            (model.__doc__ or "").strip(),
            "",
            "| key | type | default | unit | description |",
            "|---|---|---|---|---|",
        ]
        subs = []
        for key, f in model.model_fields.items():
            key = f.alias or key
            ann = f.annotation
            if isinstance(ann, type) and issubclass(ann, BaseModel):
                subs.append((ann, f"{name}.{key}" if name else key))
                out.append(f"| `{key}` | table | | | see `[{name + '.' if name else ''}{key}]` |")
                continue
            extra = f.json_schema_extra if isinstance(f.json_schema_extra, dict) else {}
            desc = (f.description or "").replace("|", "\\|")
            out.append(f"| `{key}` | {typ(f)} | {default(f)} | {extra.get('unit', '-')} | {desc} |")
        out.append("")
        for m, n in subs:
            out += section(m, n)
        return out

    head = [
        "# Scene specification",
        "",
        'Generated from `macro.spec` (`python3 -c "from macro.spec import reference_markdown; '
        "print(reference_markdown(), end='')\" > docs/scene.md`; a test checks it is current). Scene files "
        "(TOML), `rvefarm run`, `rvefarm fem` and `POST /runs` (JSON) validate into the same model; unknown "
        "keys are refused, and every error names the field and its bound. `[material.dem]` takes DEM "
        "parameters by their command-line names (docs/dem.md, Commands).",
        "",
    ]
    return "\n".join(head + section(SceneSpec, "")) + "\n"
