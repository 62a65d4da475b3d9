"""The FastAPI application: :func:`create_app` (an app factory with a lifespan).

The app is handed its run manager (anything implementing
:class:`services.protocol.RunManagerProtocol`) and its :class:`~api.settings.Settings`; it never
builds a dask client itself (``rvefarm serve`` does, see :mod:`api.commands.serve`). Routes are thin
(:mod:`api.routes`); errors are shaped here:

- an unknown run id: 404 ``{"detail": "unknown run ..."}``;
- a bad body: 422 with FastAPI's ``detail`` list (``loc`` names the field, ``msg`` the reason); a
  mutating request without the token gets 401 before any validation detail;
- a body above ``settings.max_body_bytes``: 413; JSON nested too deeply to parse: 400.
"""

from __future__ import annotations

import logging
import math
import re
from contextlib import asynccontextmanager

from fastapi import FastAPI, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exception_handlers import http_exception_handler
from fastapi.exceptions import HTTPException, RequestValidationError
from fastapi.openapi.utils import get_openapi
from fastapi.responses import JSONResponse
from fastapi.security import HTTPAuthorizationCredentials
from fastapi.staticfiles import StaticFiles
from starlette.exceptions import HTTPException as StarletteHTTPException

from macro.spec import SceneSpec
from services.protocol import RunManagerProtocol, UnknownRun

from .deps import require_token
from .routes import dashboard, health, runs
from .routes.health import __version__
from .settings import Settings

__all__ = ["create_app"]

log = logging.getLogger(__name__)

MUTATING = frozenset({"POST", "PUT", "PATCH", "DELETE"})

DESCRIPTION = """\
REST service of rvefarm, a two-scale FEM x DEM solver for granular materials.

Submit a scene spec (the same typed spec as the scene files in `scenes/`, as JSON) to `POST /runs`;
follow it with `GET /runs/{id}`; read its det Q history and curves; cancel it with `DELETE`.
When the service has a token (`RVEFARM_TOKEN`), mutating requests need `Authorization: Bearer <token>`.
Sign convention: continuum mechanics, tension positive; SI units, 2D stresses in N/m.
"""


class RequestGuard:
    """ASGI middleware against cross-site requests and DNS rebinding, in every mode (with or without
    a token): a Host header outside ``allowed`` (None: any) is a 400; a mutating request from
    another origin (an ``Origin`` header whose host and port differ from the Host) is a 403; a
    request with a body that is not ``application/json`` is a 415 (a browser's form or text/plain
    POST, which needs no preflight, never reaches a route)."""

    def __init__(self, app, allowed: frozenset | None) -> None:
        self.app, self.allowed = app, allowed

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope.get("headers") or []}
        host = headers.get("host", "")
        name = host.rsplit(":", 1)[0] if not host.endswith("]") else host
        if self.allowed is not None and name.lower() not in self.allowed:
            return await self._deny(
                scope,
                receive,
                send,
                400,
                f"Host {host!r} is not served here (allowed: the loopback names, --host and RVEFARM_ALLOWED_HOSTS)",
            )
        if scope["method"] in MUTATING:
            origin = headers.get("origin")
            if origin is not None and origin != "null":
                from urllib.parse import urlsplit

                o = urlsplit(origin)
                if (o.netloc or "").lower() != host.lower():
                    return await self._deny(scope, receive, send, 403, f"cross-origin request from {origin!r} refused")
            elif origin == "null":
                return await self._deny(scope, receive, send, 403, "cross-origin request from an opaque origin refused")
            length = headers.get("content-length", "0")
            has_body = (length.isdigit() and int(length) > 0) or "transfer-encoding" in headers
            ctype = headers.get("content-type", "").split(";")[0].strip().lower()
            if has_body and ctype != "application/json":
                return await self._deny(scope, receive, send, 415, "a request body must be application/json")
        return await self.app(scope, receive, send)

    @staticmethod
    async def _deny(scope, receive, send, code: int, detail: str):
        await JSONResponse({"detail": detail}, status_code=code)(scope, receive, send)


class BodySizeLimit:
    """ASGI middleware: 413 for a request body above ``limit`` bytes (declared or streamed)."""

    def __init__(self, app, limit: int) -> None:
        self.app, self.limit = app, limit

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        headers = dict(scope.get("headers") or [])
        declared = headers.get(b"content-length")
        if declared is not None and declared.isdigit() and int(declared) > self.limit:
            return await self._too_large(scope, receive, send)
        if scope["method"] not in MUTATING:
            return await self.app(scope, receive, send)
        # Read the (bounded) body first, then replay it to the app.
        chunks, size, more = [], 0, True
        while more:
            message = await receive()
            if message["type"] == "http.disconnect":
                return
            body = message.get("body", b"")
            size += len(body)
            if size > self.limit:
                return await self._too_large(scope, receive, send)
            chunks.append(body)
            more = message.get("more_body", False)
        replayed = False

        async def replay():
            nonlocal replayed
            if not replayed:
                replayed = True
                return {"type": "http.request", "body": b"".join(chunks), "more_body": False}
            return await receive()

        return await self.app(scope, replay, send)

    async def _too_large(self, scope, receive, send):
        response = JSONResponse(
            {"detail": f"request body larger than max_body_bytes = {self.limit} bytes"}, status_code=413
        )
        await response(scope, receive, send)


def _allowed_methods(app: FastAPI, path: str) -> list[str]:
    """Methods the OpenAPI schema documents for a concrete path (``/runs/abc`` -> DELETE, GET)."""
    methods: set[str] = set()
    for template, item in app.openapi().get("paths", {}).items():
        pattern = "^" + re.sub(r"\\\{[^/]+?\\\}", "[^/]+", re.escape(template)) + "$"
        if re.match(pattern, path):
            methods |= {m.upper() for m in item if m in ("get", "post", "put", "patch", "delete")}
    return sorted(methods)


def create_app(manager: RunManagerProtocol, settings: Settings | None = None, *, close_manager: bool = True) -> FastAPI:
    """Build the app.

    Parameters
    ----------
    manager : RunManagerProtocol
        Queues and executes the runs (``services.manager.RunManager``, or a stub in tests).
    settings : Settings, optional
        Defaults to :meth:`Settings.from_env`.
    close_manager : bool
        Call ``manager.close()`` when the app shuts down (its lifespan ends).
    """
    settings = settings if settings is not None else Settings.from_env()

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        log.info("rvefarm API up (token %s)", "required" if settings.token_value else "not configured")
        try:
            yield
        finally:
            if close_manager:
                try:
                    app.state.manager.close()
                except Exception:  # a failing close must not hide the shutdown itself
                    log.exception("closing the run manager failed")

    app = FastAPI(title="rvefarm", version=__version__, description=DESCRIPTION, lifespan=lifespan)
    app.state.manager = manager
    app.state.settings = settings

    def openapi() -> dict:
        # The scene body is read by a dependency (strict validation after the token check), so
        # FastAPI does not know its model: add SceneSpec and the models it refers to (and the
        # optional body of POST /runs/{id}/resume, read the same way).
        if app.openapi_schema is None:
            schema = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
            scene = SceneSpec.model_json_schema(ref_template="#/components/schemas/{model}")
            comps = schema.setdefault("components", {}).setdefault("schemas", {})
            comps.update(scene.pop("$defs", {}))
            comps["SceneSpec"] = scene
            comps["ResumeIn"] = runs.ResumeIn.model_json_schema(ref_template="#/components/schemas/{model}")
            app.openapi_schema = schema
        return app.openapi_schema

    app.openapi = openapi
    app.include_router(health.router)
    app.include_router(runs.router)
    app.include_router(dashboard.router)
    app.mount("/static", StaticFiles(directory=dashboard.STATIC_DIR), name="static")
    app.add_middleware(BodySizeLimit, limit=settings.max_body_bytes)
    app.add_middleware(RequestGuard, allowed=settings.host_allow_list)

    @app.exception_handler(UnknownRun)
    async def _unknown_run(request: Request, exc: UnknownRun) -> JSONResponse:
        run_id = exc.args[0] if exc.args else request.path_params.get("run_id")
        return JSONResponse({"detail": f"unknown run {run_id!r}"}, status_code=404)

    @app.exception_handler(RequestValidationError)
    async def _invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        # FastAPI parses the JSON body before it solves dependencies: check the token first, so
        # that an unauthenticated client learns nothing from validation messages.
        if request.method in MUTATING and settings.token_value is not None:
            header = request.headers.get("authorization", "")
            scheme, _, cred = header.partition(" ")
            creds = HTTPAuthorizationCredentials(scheme=scheme, credentials=cred.strip()) if cred else None
            try:
                require_token(settings, creds)
            except HTTPException as denied:
                return JSONResponse({"detail": denied.detail}, status_code=denied.status_code, headers=denied.headers)
        # the errors echo the input: a NaN, an Infinity or a 1e400 (parsed as inf) cannot be encoded
        # as JSON, so non-finite numbers are answered as their names
        return JSONResponse({"detail": _json_safe(jsonable_encoder(exc.errors()))}, status_code=422)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException):
        if exc.status_code == 405:
            # Starlette lists only the methods of the first route matching the path; list all the
            # documented ones (the OpenAPI schema is the one place that knows them all).
            allowed = _allowed_methods(app, request.url.path)
            if allowed:
                exc = StarletteHTTPException(405, exc.detail, headers={"Allow": ", ".join(allowed)})
        return await http_exception_handler(request, exc)

    @app.exception_handler(RecursionError)
    async def _too_deep(request: Request, exc: RecursionError) -> JSONResponse:
        return JSONResponse({"detail": "request body nested too deeply"}, status_code=400)

    return app


def _json_safe(x):
    """``x`` with every non-finite float replaced by "NaN", "Infinity" or "-Infinity" (JSON has none)."""
    if isinstance(x, float) and not math.isfinite(x):
        return "NaN" if x != x else ("Infinity" if x > 0 else "-Infinity")
    if isinstance(x, dict):
        return {k: _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    return x
