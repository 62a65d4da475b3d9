"""``/runs``: submit, list, status and progress, det Q history, curves, cancel, resume.

Thin routes: read from the run manager, shape into the response models, return. The request body
of ``POST /runs`` is the scene spec itself (:class:`macro.spec.SceneSpec`, the shape of the scene
files), validated strictly as JSON (a JSON ``false`` or ``"10"`` is no integer; 422 naming the field),
then checked against the size limits of the settings (422 naming the field and the bound), then
handed to the manager as a plain dict.

The body is read by the :func:`scene_body` dependency, after the token check, rather than declared
as a FastAPI body parameter: FastAPI parses declared bodies leniently (pydantic's lax mode) and
before any dependency runs. The OpenAPI schema still documents it as ``SceneSpec``
(:data:`SCENE_BODY_OPENAPI`, completed by :func:`api.app.create_app`).
"""

from __future__ import annotations

import logging
from typing import Annotated, Any, Literal
from urllib.parse import quote

from fastapi import APIRouter, Depends, HTTPException, Path, Query, Request, Response, status
from fastapi.exceptions import RequestValidationError
from pydantic import BaseModel, ConfigDict, Field, StrictBool, StrictFloat, StrictInt, StrictStr, ValidationError

from macro.spec import SceneSpec
from services.fe2 import RUN_ID_PATTERN
from services.protocol import MAX_PAGE, ORDERS, STATUSES, RunConflict

from ..deps import ManagerDep, SettingsDep, TokenDep
from ..models import (
    CellOut,
    CurvesOut,
    DetQOut,
    ErrorOut,
    FieldsOut,
    RunCreated,
    RunList,
    RunOut,
    ValidationErrorOut,
    columns,
    finite,
    run_out,
)
from ..settings import Settings

__all__ = ["router", "check_limits", "scene_body", "SCENE_BODY_OPENAPI", "ResumeIn", "RESUME_BODY_OPENAPI"]

log = logging.getLogger(__name__)

router = APIRouter(prefix="/runs", tags=["runs"])

# Run ids are made by the manager; this pattern only keeps path tricks and junk out.
RunId = Annotated[str, Path(description="run id, as answered by POST /runs", pattern=RUN_ID_PATTERN)]

SCENE_BODY_OPENAPI = {
    "requestBody": {
        "required": True,
        "description": "a scene spec: the same typed spec as the scene files (scenes/*.toml), as JSON",
        "content": {"application/json": {"schema": {"$ref": "#/components/schemas/SceneSpec"}}},
    }
}

_INVALID = {422: {"model": ValidationErrorOut, "description": "invalid spec, or a size limit exceeded"}}
_NOT_FOUND = {404: {"model": ErrorOut, "description": "no run with this id"}}
_UNAUTHORIZED = {401: {"model": ErrorOut, "description": "missing or wrong bearer token"}}


def _jsonable_ctx(ctx: dict | None) -> dict | None:
    if not ctx:
        return None
    return {k: v if isinstance(v, (str, int, float, bool, type(None))) else str(v) for k, v in ctx.items()}


async def scene_body(request: Request) -> SceneSpec:
    """The request body validated strictly as a :class:`SceneSpec` (422 naming the field)."""
    raw = await request.body()
    try:
        return SceneSpec.model_validate_json(raw, strict=True)
    except ValidationError as exc:
        errors = []
        for e in exc.errors(include_url=False):
            item = {"type": e["type"], "loc": ("body", *e["loc"]), "msg": e["msg"], "input": e.get("input")}
            if e.get("ctx"):
                item["ctx"] = _jsonable_ctx(e["ctx"])
            if e["type"] == "json_invalid":
                item["input"] = None  # not echoing undecodable bytes
            errors.append(item)
        raise RequestValidationError(errors) from None


SceneBody = Annotated[SceneSpec, Depends(scene_body)]


def check_limits(spec: SceneSpec, settings: Settings) -> None:
    """Refuse specs beyond the configured work bounds (:mod:`services.limits`).

    Raises
    ------
    RequestValidationError
        One error per broken bound, located at the field (``body.material.dem.n``, ...), the
        message naming the field, its value and the setting that bounds it.
    """
    from services import fe2
    from services.limits import violations

    params = None
    if spec.material.kind == "dem":
        try:
            params = fe2.dem_params(spec)
        except ValueError:
            params = None  # the manager's validation names the bad parameter
    errors: list[dict[str, Any]] = [
        {
            "type": "limit_exceeded",
            "loc": ("body", *v.loc),
            "input": v.value,
            "msg": v.message,
            "ctx": {"bound": v.bound.name, "limit": v.limit},
        }
        for v in violations(spec, settings.limits, params)
    ]
    if errors:
        raise RequestValidationError(errors)


@router.post(
    "",
    status_code=status.HTTP_202_ACCEPTED,
    response_model=RunCreated,
    summary="Submit a run",
    openapi_extra=SCENE_BODY_OPENAPI,
    responses={
        **_UNAUTHORIZED,
        **_INVALID,
        413: {"model": ErrorOut, "description": "body too large"},
        503: {"model": ErrorOut, "description": "the service is shutting down"},
    },
)
def submit_run(
    _auth: TokenDep, spec: SceneBody, manager: ManagerDep, settings: SettingsDep, response: Response
) -> RunCreated:
    """Queue a run of a scene spec (the same typed spec as the scene files, as JSON).

    Answers 202 with the run's id at once; the run manager executes it when a slot is free.
    """
    check_limits(spec, settings)
    try:
        run_id = manager.submit(spec.model_dump(mode="json", by_alias=True))
    except ValueError as exc:
        # The manager validates what the spec leaves free (the DEM parameters, ...).
        raise RequestValidationError(
            [{"type": "value_error", "loc": ("body",), "msg": str(exc), "input": None}]
        ) from None
    except RuntimeError as exc:  # the manager is shutting down
        raise HTTPException(status_code=status.HTTP_503_SERVICE_UNAVAILABLE, detail=str(exc)) from None
    response.headers["Location"] = f"/runs/{quote(str(run_id), safe='')}"
    log.info("submitted run %s (%s)", run_id, spec.name)
    return RunCreated(id=str(run_id))


Status = Literal[STATUSES]
Order = Literal[ORDERS]


@router.get("", response_model=RunList, summary="List runs")
def list_runs(
    manager: ManagerDep,
    status: Annotated[list[Status] | None, Query(description="only runs in these states (repeatable)")] = None,
    order: Annotated[Order, Query(description="id, created (oldest first) or -created (newest first)")] = "id",
    offset: Annotated[int, Query(ge=0, description="skip this many runs of the listing")] = 0,
    limit: Annotated[int | None, Query(ge=1, le=MAX_PAGE, description="at most this many runs")] = None,
) -> RunList:
    """The runs the manager knows (those of earlier sessions on the same store included): all of
    them by default, in id order; or a page of them (``offset``, ``limit``), filtered by
    ``status`` and ordered by creation time. ``total`` counts the runs the filter matched."""
    runs, total = _query_answer(manager.runs_page, tuple(status or ()), order, offset, limit)
    return RunList(runs=[run_out(r) for r in runs], total=total, offset=offset, limit=limit)


@router.get("/{run_id}", response_model=RunOut, summary="Status and progress", responses=_NOT_FOUND)
def get_run(run_id: RunId, manager: ManagerDep) -> RunOut:
    """Status, progress (step / steps, Newton iteration, tasks done / submitted), timings and,
    for a failed run, the error text."""
    return run_out(manager.get(run_id))


@router.get("/{run_id}/detq", response_model=DetQOut, summary="det Q history", responses=_NOT_FOUND)
def get_detq(run_id: RunId, manager: ManagerDep) -> DetQOut:
    """Per committed step the load and, per Gauss point, min det Q, its angle and the unstable flag."""
    data = finite(manager.detq(run_id)) or {}
    data.pop("id", None)
    return DetQOut(id=run_id, **data)


@router.get("/{run_id}/curves", response_model=CurvesOut, summary="Macro curves and the DEM twin", responses=_NOT_FOUND)
def get_curves(run_id: RunId, manager: ManagerDep) -> CurvesOut:
    """Macro curves (one entry per output point) and the direct-DEM twin's curves, if it was run."""
    data = dict(manager.curves(run_id) or {})
    twin = data.pop("twin", None)
    if isinstance(twin, dict) and "curves" in twin:
        twin = twin["curves"]
    data.pop("id", None)
    extra = finite({k: v for k, v in data.items() if k != "curves"})
    return CurvesOut(
        id=run_id, curves=columns(data.get("curves")), twin=None if twin is None else columns(twin), **extra
    )


def _query_answer(call, *args):
    """``call(*args)`` of the manager; its ValueError (a query value out of range, named in the
    message) answered as 422 with that message."""
    try:
        return call(*args)
    except ValueError as exc:
        raise HTTPException(status_code=status.HTTP_422_UNPROCESSABLE_ENTITY, detail=str(exc)) from None


@router.get(
    "/{run_id}/fields",
    response_model=FieldsOut,
    summary="Fields on the mesh at a committed step",
    responses={**_NOT_FOUND, 422: {"model": ErrorOut, "description": "no such committed step"}},
)
def get_fields(
    run_id: RunId,
    manager: ManagerDep,
    step: Annotated[int | None, Query(ge=0, description="a committed step (default the last)")] = None,
) -> FieldsOut:
    """The mesh, the nodal displacements and, per Gauss point, F, P, det Q (normalised by its
    first value), the band angle, the unstable flag and the standard error of P."""
    return FieldsOut(id=run_id, **finite(_query_answer(manager.fields, run_id, step)))


@router.get(
    "/{run_id}/cell",
    response_model=CellOut,
    summary="A Gauss point's DEM cell",
    responses={**_NOT_FOUND, 422: {"model": ErrorOut, "description": "no such point, cell or checkpointed step"}},
)
def get_cell(
    run_id: RunId,
    manager: ManagerDep,
    gauss_point: Annotated[int, Query(ge=0, description="the Gauss point (element-major)")],
    step: Annotated[
        int | None, Query(ge=0, description="the latest checkpoint at or before it (default the last)")
    ] = None,
    cell: Annotated[int, Query(ge=0, description="the cell of the point's ensemble")] = 0,
) -> CellOut:
    """The point's cell state at a checkpoint (states are stored there: farm.checkpoint_every):
    discs, periodic cell and the contacts that carry force, for drawing its force chains."""
    return CellOut(id=run_id, **finite(_query_answer(manager.cell, run_id, gauss_point, step, cell)))


@router.delete(
    "/{run_id}",
    response_model=RunOut,
    summary="Cancel a run",
    responses={**_NOT_FOUND, **_UNAUTHORIZED, 409: {"model": ErrorOut, "description": "the run has already ended"}},
)
def cancel_run(run_id: RunId, manager: ManagerDep, _auth: TokenDep) -> RunOut:
    """Cancel a queued or running run: its tasks are cancelled, its store is kept.

    Cancelling a cancelled run answers its status again; a finished or failed run answers 409.
    """
    info = manager.get(run_id)
    if info.status in ("finished", "failed"):
        raise HTTPException(
            status_code=status.HTTP_409_CONFLICT,
            detail=f"run {run_id!r} has already ended ({info.status}): nothing to cancel",
        )
    if info.status == "cancelled":
        return run_out(info)
    return run_out(manager.cancel(run_id))


class ResumeIn(BaseModel):
    """Body of ``POST /runs/{id}/resume`` (optional): solver options for the steps after the
    run's last checkpoint."""

    model_config = ConfigDict(extra="forbid")

    solver: dict[str, StrictBool | StrictInt | StrictFloat | StrictStr | None] = Field(
        default_factory=dict,
        description="solver options and their new values, e.g. "
        '{"max_cutbacks": 4, "accept_tol": 0.05}; not solver.fbar',
    )


async def resume_body(request: Request) -> ResumeIn:
    """The optional body of ``POST /runs/{id}/resume``, validated strictly (422 naming the field)."""
    raw = await request.body()
    if not raw.strip():
        return ResumeIn()
    try:
        return ResumeIn.model_validate_json(raw, strict=True)
    except ValidationError as exc:
        raise RequestValidationError(
            [
                {
                    "type": e["type"],
                    "loc": ("body", *e["loc"]),
                    "msg": e["msg"],
                    "input": None if e["type"] == "json_invalid" else e.get("input"),
                }
                for e in exc.errors(include_url=False)
            ]
        ) from None


RESUME_BODY_OPENAPI = {
    "requestBody": {
        "required": False,
        "description": "optional: solver options to change for the steps after the checkpoint",
        "content": {"application/json": {"schema": {"$ref": "#/components/schemas/ResumeIn"}}},
    }
}


@router.post(
    "/{run_id}/resume",
    status_code=status.HTTP_202_ACCEPTED,
    response_model=RunOut,
    summary="Resume a failed or cancelled run",
    openapi_extra=RESUME_BODY_OPENAPI,
    responses={
        **_NOT_FOUND,
        **_UNAUTHORIZED,
        **_INVALID,
        409: {"model": ErrorOut, "description": "the run is queued, running or finished"},
        503: {"model": ErrorOut, "description": "the service is shutting down"},
    },
)
def resume_run(
    run_id: RunId, manager: ManagerDep, _auth: TokenDep, body: Annotated[ResumeIn, Depends(resume_body)]
) -> RunOut:
    """Queue a failed or cancelled run again from its last checkpoint (its committed steps are
    kept), optionally with solver options changed for the steps after it (recorded in the run's
    ``solver_changes``). A run failed at a step that would not converge may go on with, say, more
    cut-backs or an ``accept_tol``.
    """
    solver = body.solver
    try:
        info = manager.resume(run_id, solver or None)
    except RunConflict as exc:
        raise HTTPException(status_code=status.HTTP_409_CONFLICT, detail=str(exc)) from None
    except ValueError as exc:
        raise RequestValidationError(
            [{"type": "value_error", "loc": ("body", "solver"), "msg": str(exc), "input": solver}]
        ) from None
    except RuntimeError as exc:
        raise HTTPException(status_code=status.HTTP_503_SERVICE_UNAVAILABLE, detail=str(exc)) from None
    log.info("resumed run %s%s", run_id, f" with solver {solver}" if solver else "")
    return run_out(info)
