"""Dependencies of the routes, as ``Annotated`` aliases (FastAPI full-stack template style).

The run manager and the settings live on ``app.state`` (set by :func:`api.app.create_app`); tests
may swap either through ``app.dependency_overrides[get_manager]`` / ``[get_settings]``.

Authentication: when a token is configured, every mutating request carries
``Authorization: Bearer <token>``; reads are open. The comparison is constant-time.
"""

from __future__ import annotations

import hmac
from typing import Annotated

from fastapi import Depends, HTTPException, Request, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from services.protocol import RunManagerProtocol

from .settings import Settings

__all__ = ["get_manager", "get_settings", "require_token", "ManagerDep", "SettingsDep", "TokenDep"]

_bearer = HTTPBearer(
    auto_error=False, description="RVEFARM_TOKEN, required on mutating requests when the service is started with one"
)


def get_settings(request: Request) -> Settings:
    return request.app.state.settings


def get_manager(request: Request) -> RunManagerProtocol:
    return request.app.state.manager


SettingsDep = Annotated[Settings, Depends(get_settings)]
ManagerDep = Annotated[RunManagerProtocol, Depends(get_manager)]


def require_token(
    settings: SettingsDep, credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)]
) -> None:
    """401 unless no token is configured or the request's bearer token matches it."""
    expected = settings.token_value
    if expected is None:
        return
    given = credentials.credentials if credentials is not None and credentials.scheme.lower() == "bearer" else ""
    if not hmac.compare_digest(given.encode("utf-8", "surrogateescape"), expected.encode("utf-8")):
        raise HTTPException(
            status_code=status.HTTP_401_UNAUTHORIZED,
            detail="missing or wrong bearer token (Authorization: Bearer <RVEFARM_TOKEN>)",
            headers={"WWW-Authenticate": "Bearer"},
        )


TokenDep = Annotated[None, Depends(require_token)]
