"""Response models of the REST API (they are what the OpenAPI schema documents).

Request bodies are the scene spec itself, :class:`macro.spec.SceneSpec`. The run manager answers
with plain dicts and :class:`services.protocol.RunInfo`; the helpers here shape them into these
models. JSON has no NaN or infinity, so :func:`finite` turns non-finite numbers (a det Q not yet
computed, say) into ``null`` and numpy scalars and arrays into Python numbers and lists.
"""

from __future__ import annotations

import math
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from services.protocol import STATUSES, RunInfo

__all__ = [
    "RunCreated",
    "RunOut",
    "RunList",
    "DetQOut",
    "CurvesOut",
    "Health",
    "ServiceInfo",
    "ErrorOut",
    "ValidationErrorOut",
    "finite",
    "run_out",
    "columns",
]

Status = Literal[STATUSES]  # type: ignore[valid-type]


def finite(x: Any) -> Any:
    """JSON-safe copy: NaN and +-inf become None, numpy values become Python ones."""
    if isinstance(x, dict):
        return {str(k): finite(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [finite(v) for v in x]
    if hasattr(x, "tolist") and not isinstance(x, (str, bytes)):  # numpy array or scalar
        return finite(x.tolist())
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


class _Out(BaseModel):
    model_config = ConfigDict(extra="forbid")


class RunCreated(_Out):
    """Answer of ``POST /runs`` (202 Accepted)."""

    id: str = Field(description="run id, for /runs/{id}")


class RunOut(_Out):
    """Status and progress of one run."""

    id: str
    name: str
    scene: str
    status: Status = Field(description="queued | running | finished | failed | cancelled")
    step: int = Field(0, description="the last committed record (cut-backs add records)")
    steps: int = Field(0, description="planned macro steps (loading.steps)")
    progress: float = Field(
        0.0,
        ge=0.0,
        le=1.0,
        description="the load fraction reached, lambda (1 when finished): cut-backs add records (step), not progress",
    )
    load_factor: float = Field(0.0, description="the committed load factor lambda in [0, 1]")
    strain: float = Field(0.0, description="the macro strain of the load path reached (lambda * loading.strain)")
    cutbacks: int = Field(0, description="failed step attempts so far (each halves the step)")
    eta_s: float | None = Field(
        None, description="time left [s] at the rate of load over the last committed records (running runs)"
    )
    newton_iteration: int = Field(0, description="Newton iteration of the step in progress")
    tasks_done: int = 0
    tasks_submitted: int = 0
    tasks_deduplicated: int = 0
    tasks_retried: int = 0
    created: float = Field(0.0, description="unix time [s]")
    updated: float = Field(0.0, description="unix time [s] of the last change")
    wall_time_s: float = Field(0.0, description="[s]")
    error: str | None = Field(None, description="why the run failed")
    timings: dict[str, Any] = Field(default_factory=dict, description="named wall times [s]")
    noise: dict[str, Any] | None = Field(
        None,
        description="with material.cells > 1: the last committed step "
        "(step), the standard error of P per Gauss point (P_se, max-abs "
        "component, N/m) and the relative residual it implies (residual)",
    )
    accepted_at_noise: int = Field(0, description="committed steps accepted at the ensemble's noise")
    checkpoint_step: int | None = Field(
        None,
        description="the last record whose checkpoint is complete in the store: what a crash "
        "keeps (a resume goes on after it); step is the step driven now",
    )


class RunList(_Out):
    runs: list[RunOut]
    total: int = Field(0, description="the runs the listing's status filter matched (all pages)")
    offset: int = Field(0, description="the index of the page's first run in that listing")
    limit: int | None = Field(None, description="the page size asked for; null: every run from offset")


class DetQOut(BaseModel):
    """det Q history: per committed step the load, and per step and Gauss point the minimum of
    det Q(theta) over the reference normal angle, its angle and the flag det Q <= 0."""

    model_config = ConfigDict(extra="allow")

    id: str
    load: list[float | None] = Field(
        default_factory=list, description="load per step (nominal strain or load factor, as the manager records)"
    )
    min: list[list[float | None]] = Field(
        default_factory=list, description="[step][gauss point] minimum of det Q over theta"
    )
    angle: list[list[float | None]] = Field(
        default_factory=list, description="[step][gauss point] theta of the minimum [rad]"
    )
    unstable: list[list[bool | None]] = Field(
        default_factory=list, description="[step][gauss point] det Q <= 0 (beyond the noise band)"
    )
    noise_band: float | list[float | None] | list[list[float | None]] | None = Field(
        None,
        description="det Q within this band of 0 is noise: one value, one per step, or one per step and Gauss point",
    )


class GaussFieldsOut(BaseModel):
    """Per Gauss point (element-major) at one committed step; the histories the run has."""

    model_config = ConfigDict(extra="allow")

    X: list[list[float]] = Field(description="[gauss point] reference place (x, y) [m]")
    F: list[list[list[float | None]]] | None = Field(None, description="[gauss point] deformation gradient")
    P: list[list[list[float | None]]] | None = Field(
        None, description="[gauss point] first Piola-Kirchhoff stress [N/m]"
    )
    detq_min: list[float | None] | None = Field(None, description="[gauss point] min over theta of det Q")
    detq_normalised: list[float | None] | None = Field(None, description="[gauss point] det Q over its value at step 0")
    detq_angle: list[float | None] | None = Field(None, description="[gauss point] theta of the minimum [rad]")
    unstable: list[bool | None] | None = Field(None, description="[gauss point] det Q <= 0 beyond the noise band")
    P_se: list[list[list[float | None]]] | None = Field(None, description="[gauss point] standard error of P [N/m]")
    dem_steps_gp: list[int] | None = Field(
        None,
        description="[gauss point] DEM time steps of the point's tasks in the step (a shared task counts for each)",
    )


class FieldsOut(BaseModel):
    """One committed step's fields on the mesh: the mesh, the nodal displacements and the
    Gauss-point fields."""

    id: str
    step: int = Field(description="the committed step")
    steps: int = Field(description="committed steps so far")
    load_factor: float | None = None
    strain: float | None = Field(None, description="macro strain of the load path")
    X: list[list[float]] = Field(description="[node] reference coordinates (x, y) [m]")
    connectivity: list[list[int]] = Field(description="[element] node indices, counter-clockwise")
    u: list[list[float | None]] | None = Field(
        None, description="[node] displacement (x, y) [m]; null for runs made before it was recorded"
    )
    gauss: GaussFieldsOut


class CellOut(BaseModel):
    """A Gauss point's DEM cell at a checkpointed step: discs, periodic cell, touching contacts."""

    id: str
    step: int = Field(description="the checkpointed step the state is from (at or before the one asked)")
    gauss_point: int
    cell: int = Field(description="the cell of the point's ensemble")
    h: list[list[float]] = Field(description="the periodic cell, columns the cell vectors [m]")
    x: list[list[float]] = Field(description="[disc] centre (x, y) [m]")
    radius: list[float] = Field(description="[disc] radius [m]")
    a: list[list[float]] = Field(description="[contact] centre of one disc [m]")
    b: list[list[float]] = Field(description="[contact] centre of the periodic image of its partner [m]")
    fn: list[float] = Field(description="[contact] normal force [N/m]")
    ft: list[float] = Field(description="[contact] tangential force [N/m]")


class CurvesOut(BaseModel):
    """Macro curves, one entry per output point (docs/design.md section 5 ``curves``), and the
    direct-DEM twin's curves when it was run."""

    model_config = ConfigDict(extra="allow")

    id: str
    curves: dict[str, list[Any]] = Field(
        default_factory=dict, description="E, sigma, p, q, E_v, ... each a list over output points"
    )
    twin: dict[str, list[Any]] | None = Field(None, description="the direct-DEM twin's curves, or null")


class Health(_Out):
    status: Literal["ok"] = "ok"
    version: str


class ServiceInfo(_Out):
    """What the dashboard needs to know about the service (no secrets)."""

    version: str
    token_required: bool
    dask_dashboard: str | None
    poll_interval_s: float
    limits: dict[str, float]
    statuses: list[str]


class ErrorOut(_Out):
    detail: Any


class ValidationErrorItem(BaseModel):
    loc: list[str | int] = Field(description="where: body, then the field path (body.mesh.width)")
    msg: str = Field(description="why, naming the bound when a size limit is exceeded")
    type: str
    input: Any = None
    ctx: dict[str, Any] | None = None


class ValidationErrorOut(_Out):
    detail: list[ValidationErrorItem]


def run_out(info: RunInfo | dict) -> RunOut:
    """Shape a manager's RunInfo into the response model (progress added)."""
    d = finite(info.to_dict() if hasattr(info, "to_dict") else dict(info))
    d = {k: v for k, v in d.items() if k in RunOut.model_fields}
    # the load fraction: records are not progress (cut-backs add them; a 20-step run at half its
    # load once showed 20/20)
    lam = d.get("load_factor") or 0.0
    d["progress"] = 1.0 if d.get("status") == "finished" else min(1.0, max(0.0, float(lam)))
    d["timings"] = d.get("timings") or {}
    return RunOut.model_validate(d)


def columns(curves: Any) -> dict[str, list[Any]]:
    """Curves as a dict of lists whether the manager gives columns or a list of records."""
    if curves is None:
        return {}
    if isinstance(curves, dict):
        return {str(k): list(v) if isinstance(v, (list, tuple)) else [v] for k, v in finite(curves).items()}
    records = finite(list(curves))
    keys: list[str] = []
    for r in records:
        for k in r:
            if k not in keys:
                keys.append(k)
    return {k: [r.get(k) for r in records] for k in keys}
