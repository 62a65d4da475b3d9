"""``/health`` (liveness, for load balancers and compose healthchecks) and ``/info`` (what the
dashboard needs: the dask dashboard link, whether a token is required, limits; never the token)."""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version

from fastapi import APIRouter

from services.protocol import STATUSES

from ..deps import SettingsDep
from ..models import Health, ServiceInfo

try:
    __version__ = version("rvefarm")
except PackageNotFoundError:  # pragma: no cover - running from a source tree that is not installed
    __version__ = "0+unknown"

router = APIRouter(tags=["service"])


@router.get("/health", response_model=Health, summary="Liveness")
def health() -> Health:
    return Health(version=__version__)


@router.get("/info", response_model=ServiceInfo, summary="Service information for the dashboard")
def info(settings: SettingsDep) -> ServiceInfo:
    return ServiceInfo(
        version=__version__,
        token_required=settings.token_value is not None,
        dask_dashboard=settings.dask_dashboard,
        poll_interval_s=settings.poll_interval_s,
        limits=settings.limits,
        statuses=list(STATUSES),
    )
