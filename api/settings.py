"""The one settings object of the REST service (docs/design.md section 4).

Every knob of ``rvefarm serve`` and of :func:`api.app.create_app` lives in :class:`Settings`; values
come from keyword arguments (the command line) over environment variables over the defaults.
Environment variables are ``RVEFARM_<FIELD>`` in upper case (``RVEFARM_MAX_DISCS=2000``), and the
API token is ``RVEFARM_TOKEN`` (docs/design.md section 5). An empty ``RVEFARM_TOKEN`` means no token.

Work bounds (:mod:`services.limits`: discs, elements, steps, cells, DEM step caps, tolerances,
inertial numbers, Newton iterations, cut-backs) are checked on submit
(:func:`api.routes.runs.check_limits`), so that no request starts a 10^9-disc RVE or a relaxation
without end; a refused spec answers 422 naming the field and the bound.
"""

from __future__ import annotations

import ipaddress
import os
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, SecretStr, ValidationError

from services.limits import BOUNDS, DEFAULTS

__all__ = ["Settings", "is_loopback", "check_bind"]

ENV_PREFIX = "RVEFARM_"
MIN_TOKEN_LENGTH = 16
_L = DEFAULTS
_D = {b.name: b.description for b in BOUNDS}


class Settings(BaseModel):
    """Service settings (frozen). Build with :meth:`from_env` to read the environment."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    host: str = Field("127.0.0.1", description="address uvicorn binds")
    port: int = Field(8000, ge=0, le=65535, description="port uvicorn binds (0: any free port)")
    token: SecretStr | None = Field(
        None, description="bearer token required on mutating requests (environment variable RVEFARM_TOKEN)"
    )
    store: str = Field("rvefarm-store", description="zarr store URL or directory of the run manager")
    workers: int = Field(2, ge=1, le=1024, description="workers of the embedded local dask cluster")
    scheduler: str | None = Field(
        None, description="address of an existing dask scheduler (replaces the embedded cluster)"
    )
    cluster: str | None = Field(
        None,
        description="a cluster spec file (TOML, [cluster]: local, an address, SLURM or PBS through "
        "dask-jobqueue; docs/deploy.md), in place of workers / scheduler",
    )
    max_concurrent: int = Field(2, ge=1, le=1024, description="runs executing at once; more are queued")
    dask_dashboard: str | None = Field(None, description="URL of dask's own dashboard, linked from ours")
    # Work bounds checked on POST /runs (services.limits: defaults, fields, messages).
    max_discs: int = Field(_L["max_discs"], ge=1, description=_D["max_discs"])
    max_elements: int = Field(_L["max_elements"], ge=1, description=_D["max_elements"])
    max_steps: int = Field(_L["max_steps"], ge=1, description=_D["max_steps"])
    max_cells: int = Field(_L["max_cells"], ge=1, description=_D["max_cells"])
    max_prep_steps: int = Field(_L["max_prep_steps"], ge=1, description=_D["max_prep_steps"])
    max_relax_steps: int = Field(_L["max_relax_steps"], ge=1, description=_D["max_relax_steps"])
    min_dem_tol: float = Field(_L["min_dem_tol"], gt=0.0, lt=1.0, description=_D["min_dem_tol"])
    min_inertial_number: float = Field(_L["min_inertial_number"], gt=0.0, le=0.5, description=_D["min_inertial_number"])
    max_newton_iter: int = Field(_L["max_newton_iter"], ge=1, description=_D["max_newton_iter"])
    max_cutbacks: int = Field(_L["max_cutbacks"], ge=0, description=_D["max_cutbacks"])
    max_body_bytes: int = Field(65536, ge=1024, description="bound on a request body [bytes]")
    poll_interval_s: float = Field(1.5, gt=0.0, le=60.0, description="dashboard refresh period [s]")
    allowed_hosts: str = Field(
        "",
        description="comma-separated Host names the API answers besides the "
        "loopback names and --host (RVEFARM_ALLOWED_HOSTS); '*' answers any",
    )

    @property
    def host_allow_list(self) -> frozenset[str] | None:
        """Host header names answered (lower case, no port), or None for any: the loopback names,
        ``host`` itself and ``allowed_hosts``; a wildcard bind (0.0.0.0, ::) with no list, or '*',
        answers any (such a bind needs a token)."""
        extra = {h.strip().lower() for h in self.allowed_hosts.split(",") if h.strip()}
        if "*" in extra or (self.host in ("0.0.0.0", "::") and not extra):
            return None
        return frozenset({"127.0.0.1", "localhost", "::1", "[::1]", self.host.lower()} | extra)

    @property
    def token_value(self) -> str | None:
        """The token in clear, or None when no token is configured."""
        if self.token is None:
            return None
        value = self.token.get_secret_value()
        return value or None

    @property
    def limits(self) -> dict[str, float]:
        """The work bounds (services.limits) and the body size bound."""
        return {**{name: getattr(self, name) for name in _L}, "max_body_bytes": self.max_body_bytes}

    @classmethod
    def from_env(cls, environ: dict[str, str] | None = None, **overrides: Any) -> "Settings":
        """Settings from ``RVEFARM_*`` environment variables, then ``overrides`` (None ignored).

        Raises
        ------
        ValueError
            Naming the variable or field and the reason.
        """
        env = os.environ if environ is None else environ
        data: dict[str, Any] = {}
        for name in cls.model_fields:
            key = ENV_PREFIX + name.upper()
            if key in env:
                data[name] = env[key]
        data.update({k: v for k, v in overrides.items() if v is not None})
        try:
            return cls.model_validate(data)
        except ValidationError as exc:
            msgs = []
            for err in exc.errors():
                field = ".".join(str(p) for p in err["loc"])
                source = f"{ENV_PREFIX}{field.upper()}" if field in env_keys(env) else field
                msgs.append(f"setting {source!r}: {err['msg']}")
            raise ValueError("; ".join(msgs)) from None


def env_keys(env) -> set[str]:
    """Field names given through the environment."""
    return {k[len(ENV_PREFIX) :].lower() for k in env if k.startswith(ENV_PREFIX)}


def is_loopback(host: str) -> bool:
    """True for ``localhost`` and addresses in 127.0.0.0/8 or ``::1``; False for 0.0.0.0 and names."""
    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def check_bind(settings: Settings) -> None:
    """Refuse to expose the API beyond this machine without a token.

    Raises
    ------
    ValueError
        When ``settings.host`` is not a loopback address and no token is configured, or the
        token is shorter than ``MIN_TOKEN_LENGTH`` characters.
    """
    if not is_loopback(settings.host) and settings.token_value is None:
        raise ValueError(
            f"refusing to bind {settings.host!r} (not a loopback address) without a token: "
            "set RVEFARM_TOKEN, or bind 127.0.0.1"
        )
    token = settings.token_value
    if token is not None and len(token) < MIN_TOKEN_LENGTH:
        raise ValueError(
            f"RVEFARM_TOKEN: a token of {len(token)} characters is too short to resist guessing: "
            f"give at least {MIN_TOKEN_LENGTH} (e.g. openssl rand -hex 32)"
        )
