"""The run manager's interface, as the REST layer sees it.

`services.manager.RunManager` implements it on dask + zarr; tests of the API may use any object
with these methods (for instance a stub that starts no real runs).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any, Protocol

STATUSES = ("queued", "running", "finished", "failed", "cancelled")
# the orders of a run listing: by id (the names, then the time of submission), by creation time
# (oldest first), or newest first
ORDERS = ("id", "created", "-created")
MAX_PAGE = 1000  # the largest page of a run listing (GET /runs?limit=)


@dataclass
class RunInfo:
    """Status and progress of one run (JSON-able through :meth:`to_dict`)."""

    id: str
    name: str
    scene: str
    status: str  # one of STATUSES
    step: int = 0  # committed macro steps
    steps: int = 0  # planned macro steps
    newton_iteration: int = 0  # current Newton iteration of the step in progress
    load_factor: float = 0.0  # committed load factor in [0, 1] (true progress: cut-backs add records)
    strain: float = 0.0  # the macro strain of the load path reached (load_factor * loading.strain)
    cutbacks: int = 0  # failed step attempts so far
    eta_s: float | None = None  # time left at the rate of load over the last records [s]
    tasks_done: int = 0
    tasks_submitted: int = 0
    tasks_deduplicated: int = 0
    tasks_retried: int = 0
    created: float = 0.0  # unix time [s]
    updated: float = 0.0
    wall_time_s: float = 0.0
    error: str | None = None
    timings: dict = field(default_factory=dict)
    # ensembles of cells (material.cells > 1): the last committed step's standard error of P per
    # point (max-abs component) [N/m] and the residual it implies; steps accepted at that noise
    noise: dict | None = None
    accepted_at_noise: int = 0
    # the last record whose checkpoint is complete in the store: what a crash keeps (the run
    # resumes after it), while ``step`` is the step driven now
    checkpoint_step: int | None = None

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


class UnknownRun(KeyError):
    """No run with this id."""


class RunConflict(RuntimeError):
    """The run's status does not allow the request (e.g. resuming a running or finished run)."""


class RunManagerProtocol(Protocol):
    def submit(self, spec: dict) -> str:
        """Validate a scene spec (dict in the scene-file shape), queue a run, return its id.

        Raises ValueError (message names the field) on a bad spec.
        """

    def list_runs(self) -> list[RunInfo]: ...

    def runs_page(
        self, status: tuple[str, ...] = (), order: str = "id", offset: int = 0, limit: int | None = None
    ) -> tuple[list[RunInfo], int]:
        """One page of the runs: those with a status in ``status`` (every run if empty), in
        ``order`` (one of :data:`ORDERS`), ``limit`` of them from ``offset`` (all if None); and
        how many runs the filter matched."""

    def get(self, run_id: str) -> RunInfo:
        """Raises UnknownRun."""

    def detq(self, run_id: str) -> dict:
        """{"load": [...per step with a tangent...], "steps": [...], "min": [[per gp] per step],
        "angle": [...], "unstable": [...], "noise_band": [[per gp] per step]}. Raises UnknownRun."""

    def curves(self, run_id: str) -> dict:
        """{"curves": [...per output point, docs/design.md section 5 keys...], "twin": {...} | None}."""

    def fields(self, run_id: str, step: int | None = None) -> dict:
        """One committed step's fields on the mesh (services.dataset.fields_at). Raises
        UnknownRun; ValueError for a step outside the committed ones."""

    def cell(self, run_id: str, gauss_point: int, step: int | None = None, cell: int = 0) -> dict:
        """A Gauss point's DEM cell at the latest checkpoint at or before ``step``. Raises
        UnknownRun; ValueError for a point, cell or step out of range, or a run without cells."""

    def cancel(self, run_id: str) -> RunInfo:
        """Cancel a queued or running run (its store is kept). Raises UnknownRun."""

    def resume(self, run_id: str, solver: dict | None = None) -> RunInfo:
        """Queue a failed or cancelled run again from its last checkpoint, ``solver`` options
        changed for the steps after it. Raises UnknownRun, RunConflict (queued, running or
        finished), ValueError (an option that cannot change or a value out of bounds, named)."""

    def close(self) -> None: ...


def page_of(
    infos: list[RunInfo], status: tuple[str, ...] = (), order: str = "id", offset: int = 0, limit: int | None = None
) -> tuple[list[RunInfo], int]:
    """:meth:`RunManagerProtocol.runs_page` over runs already read (a manager without a cheaper
    way to filter and sort)."""
    check_page(status, order, offset, limit)
    kept = [r for r in infos if not status or r.status in status]
    kept.sort(key=lambda r: order_key(order, r.id, r.created))
    end = None if limit is None else offset + limit
    return kept[offset:end], len(kept)


def order_key(order: str, run_id: str, created: float) -> tuple:
    """The sort key of a run in a listing of ``order`` (ties of creation time go by id)."""
    if order == "id":
        return (run_id,)
    return (-created if order == "-created" else created, run_id)


def check_page(status: tuple[str, ...], order: str, offset: int, limit: int | None) -> None:
    """ValueError naming the bad argument of a run listing."""
    bad = [s for s in status if s not in STATUSES]
    if bad:
        raise ValueError(f"status: {bad[0]!r} is none of {', '.join(STATUSES)}")
    if order not in ORDERS:
        raise ValueError(f"order: {order!r} is none of {', '.join(ORDERS)}")
    if offset < 0:
        raise ValueError(f"offset: {offset} < 0")
    if limit is not None and not 1 <= limit <= MAX_PAGE:
        raise ValueError(f"limit: {limit} outside [1, {MAX_PAGE}]")
