"""An FE2 run of a scene: samples, the farmed material, the macro Newton driver, the store.

One function, :func:`run_scene`, drives a run from start or from its last checkpoint. It is the
single writer of the run's histories. Order of work:

1. samples: one prepared sample copied to every Gauss point (``samples = "shared"``) or one per
   point (seed + point index); preparation runs as a task and is cached in the store by its
   parameters;
2. the direct-DEM twin of the scene on the same sample, as a background task (it runs while
   the FE2 run does);
3. the macro Newton driver with :class:`services.material.FarmMaterial`; every committed step
   writes its history rows (F, P, D, det Q, curves, Newton residuals), and a checkpoint (the
   solver state, the committed state keys and counters) every ``farm.checkpoint_every`` steps
   and at the end;
4. ``result.json`` (docs/design.md section 5, ``kind: "fe2"``), built from the store, so a resumed run
   and an uninterrupted one write the same file (timings aside).
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import time
import uuid
from dataclasses import dataclass, field
from datetime import datetime, timezone
from typing import Any, Callable

import numpy as np

from macro.material import Material
from macro.run import analytic_material
from macro.scenes import problem_from_spec
from macro.solver import solve
from macro.spec import RESUME_SOLVER_KEYS, SceneSpec, SolverSpec, parse_scene
from worker import acoustic, gauss
from worker.catalog import LOADING_DIRECTION, TESTS

from .executor import SchedulerLost, SerialExecutor, lost_scheduler
from .keys import grid_F
from .material import FarmMaterial
from .store import OrderedWriter, RunStore, hash_arrays

log = logging.getLogger(__name__)

# a scene's direct-DEM twin is the element test of its name (worker.catalog: one list)
TWIN_TEST = {name: name for name in TESTS}
MAX_RESIDUALS = 64


class Stopped(Exception):
    """Raised by ``should_stop`` to end a run without recording a status: the caller says what
    the run is now (a shutting-down service leaves it resumable; a service that lost the run's
    lock to another writes nothing)."""


class Cancelled(Exception):
    """The run was cancelled (its store is kept)."""


RUN_ID_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9._:-]{0,199}$"
"""Every run id matches it (the routes use it too): ASCII, starting with a letter or digit,
at most 200 characters (a file name in the store's directory)."""


def new_run_id(name: str) -> str:
    """An id for a run named ``name``: an ASCII slug of the name (letters, digits, '-', '_'; other
    characters become '-', runs of them one; at most 60), a UTC stamp and a random suffix. A name
    with no ASCII letter or digit gives "run"."""
    stamp = datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%S")
    slug = "".join(c if (c.isascii() and (c.isalnum() or c in "-_")) else "-" for c in name)
    while "--" in slug:
        slug = slug.replace("--", "-")
    slug = slug.strip("-_")[:60].rstrip("-_") or "run"
    return f"{slug}-{stamp}-{uuid.uuid4().hex[:6]}"


def dem_params(spec: SceneSpec):
    """DEM parameters of the scene: ``[material.dem]`` (command-line names) with the scene's sigma0."""
    from worker.params import DemParams

    opts = dict(spec.material.dem)
    if "sigma0" in opts and float(opts["sigma0"]) != spec.sigma0:
        raise ValueError(f"material.dem.sigma0 ({opts['sigma0']}) must equal the scene's sigma0 ({spec.sigma0})")
    opts["sigma0"] = spec.sigma0
    try:
        return DemParams.from_options(opts)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"material.dem: {exc}") from None


def gauss_options(spec: SceneSpec) -> gauss.GaussOptions:
    t = spec.tangent
    return gauss.GaussOptions(
        method=t.method,
        df=t.df,
        eps=t.eps,
        inertial_iter=t.inertial_iter,
        inertial_tangent=t.inertial_tangent,
        tol=t.tol,
        max_relax_steps=t.max_relax_steps,
        relax_damping=t.relax_damping,
        relax_fire=t.relax_fire,
        fallback_direction=LOADING_DIRECTION[spec.scene],
        fallback_floor=t.fallback_floor,
        eps_relative=t.eps_relative,
        eps_floor=t.eps_floor,
        eps_cap=t.eps_cap,
        relax_tangent_runs=t.relax_tangent_runs,
    )


def cell_seeds(spec: SceneSpec, seed: int, n_points: int) -> list[int]:
    """The sample seed of every slot (point g, cell c at g M + c): shared samples give every
    point the same M cells (seeds seed + c), per-point samples seed + M g + c; M = 1 keeps the
    single cell's seeds (seed, or seed + g)."""
    M = spec.material.cells
    if spec.material.samples == "shared":
        return [seed + c for _ in range(n_points) for c in range(M)]
    return [seed + M * g + c for g in range(n_points) for c in range(M)]


def grown_seeds(spec: SceneSpec, seed: int, n_points: int, cell: int) -> list[int]:
    """The sample seed of cell ``cell`` (>= material.cells) of every point when an ensemble grows
    (material.cells_max): seed + cell for shared samples, seed + n_points cell + g for per-point
    ones; neither collides with a seed of :func:`cell_seeds` (those of per-point samples are below
    seed + n_points cells)."""
    if spec.material.samples == "shared":
        return [seed + cell] * n_points
    return [seed + n_points * cell + g for g in range(n_points)]


def farm_material(
    spec: SceneSpec, executor, store_url: str, keys: list[str], cells: int | None = None, **kw
) -> FarmMaterial:
    """The scene's farmed DEM material on ``keys`` (one committed state per slot; ``cells`` per
    point, default material.cells: a resume after a growth has more)."""
    t = spec.tangent
    return FarmMaterial(
        executor,
        store_url,
        "dem",
        keys,
        gauss_options(spec),
        spec.farm.f_grid,
        spec.farm.merge_tol,
        cells=spec.material.cells if cells is None else cells,
        newton=t.newton,
        detq_every=t.detq_every,
        cells_max=spec.material.cells_max,
        **kw,
    )


def validate(spec_dict: dict, limits: dict | None = None) -> SceneSpec:
    """Parse and check a scene before any task is submitted (clear errors naming the field)."""
    spec = parse_scene(spec_dict) if not isinstance(spec_dict, SceneSpec) else spec_dict
    p = None
    if spec.material.kind == "dem":
        p = dem_params(spec)
        gauss_options(spec)
    if limits is not None:  # the work bounds of services.limits (the service's settings)
        from services.limits import check

        check(spec, limits, p)
    return spec


# ---------------------------------------------------------------------------- tasks (workers)
def sample_key(params_json: str) -> str:
    """Key of a prepared sample in a store: its preparation key (:func:`worker.rve.prep_key`:
    protocol, code and the parameters that change the sample, not those of the later drives)."""
    from worker import rve
    from worker.params import DemParams

    return "prepare-" + rve.prep_key(DemParams.from_json(params_json))


def prepare_task(store_url: str, params_json: str, task_key: str) -> dict:
    """Prepare a sample on a worker; store it (carrying its preparation's parameters,
    :func:`worker.rve.prep_params`); return its key and the preparation summary."""
    from worker import rve
    from worker.params import DemParams

    from .store import open_store

    store = open_store(store_url)
    log.debug("task %s", task_key)
    params = DemParams.from_json(params_json)
    st, info = rve.prepare(params)
    key = store.put_state(rve.with_params(st, rve.prep_params(params)).to_dict())
    ms = rve.measure(st)
    return {
        "state_key": key,
        "dem_steps": info.dem_steps,
        "wall_time_s": info.wall_time_s,
        "residual": info.residual,
        "converged": info.converged,
        "phi": ms.phi,
        "z_nr": ms.z_nr,
        "p_over_sigma0": ms.p / st.params.sigma0,
    }


def run_sample(store: RunStore, prepared_key: str, params) -> str:
    """The run's copy of a prepared sample: the same arrays with the run's DEM parameters (its
    integrator, friction...), stored at its own content key, which the Gauss points start from."""
    from worker import rve
    from worker.state import RVEState

    st = RVEState.from_dict(store.get_state(prepared_key))
    return store.put_state(rve.with_params(st, params).to_dict())


def twin_task(store_url: str, state_key: str, test: str, strain: float, points: int, task_key: str) -> dict:
    """The direct-DEM twin: one periodic cell under the scene's mixed control (worker.element)."""
    from worker import element
    from worker.state import RVEState

    from .store import open_store

    store = open_store(store_url)
    log.debug("task %s", task_key)
    st = RVEState.from_dict(store.get_state(state_key))
    res = element.run_test(st, test, strain, points=points)
    return {
        "curves": element.columns(res["curves"]),
        "dem_steps": res["dem_steps"],
        "wall_time_s": res["wall_time_s"],
        "test": test,
        "n": st.n,
    }


# ---------------------------------------------------------------------------- the run
# committed records the estimate of the time left looks back over (the recent rate)
ETA_RECORDS = 5


@dataclass
class Progress:
    """Where a run is. The load fraction ``load_factor`` is its progress: cut-backs add records
    (``step`` counts them), not load. ``eta_s``: the time left at the rate of load over the last
    :data:`ETA_RECORDS` committed records (None before two)."""

    step: int = 0
    steps: int = 0
    load_factor: float = 0.0
    newton_iteration: int = 0
    tasks: dict = field(default_factory=dict)
    strain: float = 0.0
    cutbacks: int = 0
    eta_s: float | None = None


def eta_seconds(recent: list[tuple[float, float]]) -> float | None:
    """Seconds left to load factor 1 at the rate of the ``(wall time, load factor)`` points
    given (oldest first): None without two points or without progress between them."""
    if len(recent) < 2:
        return None
    (t0, l0), (t1, l1) = recent[0], recent[-1]
    if l1 <= l0 or t1 <= t0:
        return None
    return max(0.0, (1.0 - l1) * (t1 - t0) / (l1 - l0))


def _sigma_of(F: np.ndarray, P: np.ndarray) -> np.ndarray:
    return P @ F.T / np.linalg.det(F)


def detq_rows(F: np.ndarray, P: np.ndarray, D: np.ndarray, ref: np.ndarray | None) -> dict:
    n = F.shape[0]
    mins, angles, unst, bands = np.zeros(n), np.zeros(n), np.zeros(n, dtype=bool), np.zeros(n)
    for g in range(n):
        r = acoustic.min_detq(
            D[g], F=F[g], sigma=_sigma_of(F[g], P[g]), reference=None if ref is None else float(ref[g])
        )
        mins[g], angles[g], unst[g], bands[g] = r.min, r.theta, r.unstable, r.noise_band
    return {"detq_min": mins, "detq_angle": angles, "unstable": unst, "noise_band": bands}


def change_solver(store: RunStore, run_id: str, changes: dict) -> SceneSpec:
    """Change solver options of a stored run before it is resumed (``rvefarm run --resume ID
    --set solver.KEY=VALUE``, ``POST /runs/{id}/resume``).

    The committed steps are kept as they are; the steps after the run's last checkpoint are taken
    with the new options. The run's stored spec is rewritten and the change appended to its
    ``solver_changes`` attribute (``after_record``: the last record kept, -1 before any
    checkpoint; ``solver``: the options and their new values; ``before``: the old values), which
    ``result.json`` reports.

    Raises
    ------
    ValueError
        An option that is not a resumable solver option (named, with the allowed ones), or a value
        the scene's validation refuses (the field and its bound).
    KeyError
        No run ``run_id`` in the store.
    """
    if not isinstance(changes, dict) or not changes:
        raise ValueError("solver changes: give at least one solver option and its new value")
    for k in changes:
        if k == "fbar":
            raise ValueError("solver.fbar: the element formulation of the committed steps cannot change on resume")
        if k not in RESUME_SOLVER_KEYS:
            raise ValueError(
                f"solver.{k}: not a solver option that can change on resume (one of {', '.join(RESUME_SOLVER_KEYS)})"
            )
    attrs = store.run_attrs(run_id)
    d = store.spec(run_id)
    before = {k: d.get("solver", {}).get(k, SolverSpec.model_fields[k].default) for k in changes}
    d["solver"] = {**d.get("solver", {}), **changes}
    spec = parse_scene(d, source=f"run {run_id}: solver changes refused", strict=True)
    cp = attrs.get("checkpoint")
    entry = {
        "after_record": -1 if cp is None else int(cp),
        "solver": dict(changes),
        "before": before,
        "time": time.time(),
    }
    store.update_run(
        run_id,
        spec=json.dumps(spec.model_dump(mode="json", by_alias=True)),
        solver_changes=list(attrs.get("solver_changes", [])) + [entry],
    )
    log.info("run %s: solver options %s from record %d on", run_id, changes, entry["after_record"] + 1)
    return spec


@dataclass(frozen=True)
class Fence:
    """A driver's claim on a run (fencing): the epoch of its lock, a check that the lock is
    still its own, and ``hold``, the run's write lock (:meth:`RunStore.write_lock`), which a
    take-over takes too. Every commit, checkpoint and status a driver writes runs inside
    :meth:`guard`: the lock held, the check passed. A driver that has lost the run stops
    (:class:`Lost`) without writing."""

    epoch: int
    owns: Callable[[], bool]
    hold: Callable[[], Any] = contextlib.nullcontext

    def check(self, run_id: str) -> None:
        if not self.owns():
            raise Lost(run_id)

    @contextlib.contextmanager
    def guard(self, run_id: str):
        """The write lock held and the check passed, for the write inside the block. A lock
        that stays held elsewhere (a writer paused inside a write) counts as lost: stop."""
        with contextlib.ExitStack() as held:
            try:
                held.enter_context(self.hold())
            except TimeoutError:
                raise Lost(run_id) from None
            self.check(run_id)
            yield


class Lost(Stopped):
    """Another driver holds the run's lock now: stop, write nothing."""


UNFENCED = Fence(0, lambda: True)
"""The fence of a run outside a service (``rvefarm run``, tests): epoch 0, always its own."""


def run_scene(
    spec: SceneSpec | dict,
    store: RunStore,
    run_id: str | None = None,
    *,
    executor=None,
    resume: bool = False,
    progress: Callable[[Progress], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
    fence: Fence | None = None,
) -> dict:
    """Run (or resume) an FE2 scene; returns the result dict (also stored in the run's attributes).

    Parameters
    ----------
    spec : SceneSpec or dict (scene-file shape)
    store : RunStore
    run_id : str, optional
        New runs get one from :func:`new_run_id`; ``resume`` needs an existing one.
    executor : SerialExecutor or DaskExecutor, optional
        Default: serial, in this process.
    resume : bool
        Continue from the last checkpoint of ``run_id``.
    progress : callable, optional
        Called with a :class:`Progress` after every material evaluation and committed step.
    should_stop : callable, optional
        Polled between evaluations; True cancels the run (raises :class:`Cancelled`).
    fence : Fence, optional
        The driver's lock on the run (a service): checked before every write of the run; its
        epoch is written with every committed step (history ``driver_epoch``). Default
        :data:`UNFENCED`.

    A failure in any phase (the samples' preparation, the store, the solver) is recorded as
    ``failed`` with its reason; a cancel in any phase as ``cancelled``; a :class:`Stopped`
    records nothing, nor does a lost scheduler (:class:`services.executor.SchedulerLost`,
    raised: the run resumes from its checkpoint).
    """
    t_start = time.perf_counter()
    if resume:
        if run_id is None:
            raise ValueError("resume needs a run id")
        spec = parse_scene(store.spec(run_id))
    else:
        spec = validate(spec)
        run_id = run_id or new_run_id(spec.name)
        try:  # a run the manager created (its id, spec and creation time stand) or a new one
            store.run_attrs(run_id)
        except KeyError:
            store.create_run(
                run_id, spec.model_dump(mode="json", by_alias=True), {"name": spec.name, "scene": spec.scene}
            )
    fence = fence or UNFENCED
    fence.check(run_id)
    run = _SceneRun(spec, store, run_id, executor or SerialExecutor(), resume, progress, should_stop, fence, t_start)
    return run.execute()


class _SceneRun:
    """One drive of a run, in phases: :meth:`samples`, :meth:`start_twin`, :meth:`material`,
    :meth:`drive` (the solver, with :meth:`on_record` and :meth:`on_checkpoint` writing through
    the run's ordered writer) and :meth:`finish`. :meth:`execute` runs them in one ``try``."""

    def __init__(self, spec, store, run_id, executor, resume, progress, should_stop, fence, t_start):
        self.spec, self.store, self.run_id, self.executor = spec, store, run_id, executor
        self.resume, self.progress, self.should_stop, self.fence = resume, progress, should_stop, fence
        self.t_start = t_start
        self.dem = spec.material.kind == "dem"
        self.wall_before = 0.0
        self.counts0 = {"submitted": 0, "deduplicated": 0, "retried": 0}
        self.prog = Progress(steps=spec.loading.steps)
        self.attrs: dict = {}
        self.twin_handle = None
        self.twin_stored = False
        self.sample_keys: list[str] = []
        self.writer: OrderedWriter | None = None
        self.flush_s = 0.0

    # ---- bookkeeping ---------------------------------------------------------------------
    def wall(self) -> float:
        return self.wall_before + time.perf_counter() - self.t_start

    def totals(self) -> dict:
        """Task counts of this run, those before a resume included."""
        c, c0 = self.executor.counts, self.counts0
        return {
            "submitted": c.submitted + c0["submitted"],
            "deduplicated": c.deduplicated + c0["deduplicated"],
            "retried": c.retried + c0["retried"],
        }

    def report(self, **kw) -> None:
        for k, v in kw.items():
            setattr(self.prog, k, v)
        self.prog.tasks = {"done": self.executor.counts.done + self.counts0.get("done", 0), **self.totals()}
        if self.progress:
            self.progress(self.prog)

    def stop_check(self) -> None:
        if self.should_stop and self.should_stop():
            raise Cancelled(self.run_id)

    def commit_attrs(self, **attrs) -> None:
        """Run attributes the driver writes, after the fence's check (:class:`Lost` if the run
        is another's now)."""
        with self.fence.guard(self.run_id):
            self.store.update_run(self.run_id, **attrs)

    def update_status(self, **attrs) -> None:
        """A status the run's driver records as it stops (nothing if the run is another's now)."""
        try:
            with self.fence.guard(self.run_id):
                self.store.update_run(self.run_id, **attrs)
        except Lost:
            pass

    # ---- the phases ----------------------------------------------------------------------
    def execute(self) -> dict:
        ex = self.executor
        try:
            self.open()
            self.samples()
            self.start_twin()
            material, resume_dict = self.material()
            result = self.drive(material, resume_dict)
        except Cancelled:
            ex.cancel()
            self.close_writer()
            self.update_status(status="cancelled", wall_time_s=self.wall())
            raise
        except Stopped:  # the caller stops the run and says what it is now (resumable, or not its own)
            ex.cancel()
            self.close_writer()
            raise
        except Exception as exc:
            ex.cancel()
            self.close_writer()
            if lost_scheduler(ex, exc):
                # not a failure of the run: its driver resumes it once the scheduler is back
                raise SchedulerLost(str(exc)) from exc
            self.update_status(status="failed", error=f"{type(exc).__name__}: {exc}", wall_time_s=self.wall())
            raise
        finally:
            ex.on_progress = None  # the run's progress callback is not kept by the executor
            ex.should_stop = None
        return self.finish(result)

    def open(self) -> None:
        """The run marked running; progress, counters and the stop check wired to the executor."""
        spec, store, run_id = self.spec, self.store, self.run_id
        self.problem = problem_from_spec(spec)
        self.n = self.problem.mesh.n_points
        self.commit_attrs(status="running", steps=spec.loading.steps, n_points=self.n, error=None)
        self.attrs = store.run_attrs(run_id)
        if self.resume:
            self.wall_before = float(self.attrs.get("wall_time_s", 0.0))
            self.counts0 = self.attrs.get("tasks", self.counts0)
        self.executor.on_progress = lambda c: self.report()
        self.executor.should_stop = self.stop_check  # checked while the executor waits for its tasks

    def samples(self) -> None:
        """The run's samples: from its attributes (a resume), or prepared (cached in the store by
        their parameters) and copied with the run's DEM parameters."""
        if not self.dem:
            return
        spec, attrs = self.spec, self.attrs
        params = self.params = dem_params(spec)
        if "samples" in attrs:
            self.sample_keys = list(attrs["samples"])
            return
        seeds = cell_seeds(spec, params.seed, self.n)
        run_keys, by_seed = self.prepare_seeds(seeds)
        self.sample_keys = [run_keys[s] for s in seeds]
        self.commit_attrs(
            samples=self.sample_keys,
            prep_dem_steps=sum(r["dem_steps"] for r in by_seed.values()),
            preparation={str(s): {k: v for k, v in r.items() if k != "state_key"} for s, r in by_seed.items()},
        )

    def prepare_seeds(self, seeds: list[int]) -> tuple[dict, dict]:
        """The run's copies of the samples of ``seeds`` (prepared, or found prepared in the store):
        ({seed: state key}, {seed: preparation summary})."""
        store, params = self.store, self.params
        uniq = sorted(set(seeds))
        from .executor import Job

        jobs = {}
        by_seed = {}
        known = store.prepared()
        for s in uniq:
            pj = params.replace(seed=s).to_json()
            key = sample_key(pj)
            hit = known.get(key)
            if hit is not None and store.has_state(hit["state_key"]):
                by_seed[s] = {**hit, "dem_steps": 0, "reused": True}  # prepared by an earlier run
            else:
                jobs[s] = Job(key, prepare_task, (store.url, pj))
        if jobs:
            res = self.executor.run(list(jobs.values()))
            for s, j in jobs.items():
                by_seed[s] = res[j.key]
                store.add_prepared(j.key, res[j.key])
        for s, r in by_seed.items():
            if not r["converged"]:
                log.warning("sample seed %d: preparation ended at R = %.3g", s, r["residual"])
        # the run's copies of the prepared samples, with the run's DEM parameters
        run_keys = {s: run_sample(store, by_seed[s]["state_key"], params.replace(seed=s)) for s in uniq}
        return run_keys, by_seed

    def grow_samples(self, cells: int) -> list[str]:
        """Per point, the sample key of the cell an ensemble grown to ``cells`` adds;
        their preparation's DEM steps count with the run's (``prep_dem_steps``)."""
        attrs = self.store.run_attrs(self.run_id)
        seeds = grown_seeds(self.spec, self.params.seed, self.n, cells - 1)
        run_keys, by_seed = self.prepare_seeds(seeds)
        prep = dict(attrs.get("preparation") or {})
        fresh = {str(s): {k: v for k, v in r.items() if k != "state_key"} for s, r in by_seed.items()}
        self.commit_attrs(
            prep_dem_steps=int(attrs.get("prep_dem_steps", 0)) + sum(r["dem_steps"] for r in by_seed.values()),
            preparation={**prep, **fresh},
        )
        return [run_keys[s] for s in seeds]

    def on_grow(self) -> None:
        """The ensemble grew: recorded with the run (``ensemble_growth``)."""
        self.commit_attrs(ensemble_growth=json.dumps(self.mat.grown))

    def start_twin(self) -> None:
        """The direct-DEM twin on the first sample, in the background (unless stored already)."""
        spec = self.spec
        if not self.dem or not spec.farm.twin or "twin" in self.attrs:
            return
        sk = self.sample_keys[0]
        name = (sk + spec.scene + repr(spec.loading.strain) + str(spec.farm.twin_points)).encode()
        tkey = "twin-" + hash_arrays({"k": np.frombuffer(name, dtype=np.uint8)})[:24]
        self.twin_handle = self.executor.background(
            tkey,
            twin_task,
            self.store.url,
            sk,
            TWIN_TEST[spec.scene],
            spec.loading.strain,
            spec.farm.twin_points,
        )

    def material(self) -> tuple[Material, dict | None]:
        """The material (farmed, from the checkpoint's committed states on a resume) and the
        solver's resume state; the histories past the checkpoint are cut."""
        spec, store, run_id, dem = self.spec, self.store, self.run_id, self.dem
        cp = usable_checkpoint(store, run_id, dem) if self.resume else None
        if self.resume and cp is None and dem:
            lost = store.missing_states(self.sample_keys)
            if lost:
                raise ValueError(
                    f"store: run {run_id} has no checkpoint to resume from and its sample state "
                    f"{lost[0]} is not in the store"
                )
        if not dem:
            material = analytic_material(spec, self.n)
        elif cp is not None:
            _, arrays, cattrs = cp
            keys = cattrs["committed_keys"]
            n_rec = int(cattrs["scalars"]["n_records"])
            F_hist = store.history(run_id, "F")
            material = farm_material(
                spec,
                self.executor,
                store.url,
                keys,
                cells=len(keys) // self.n,  # more than material.cells after a growth
                F_committed=arrays["mat_F_committed"],
                F_prev=arrays["mat_F_prev"],
                new_samples=self.grow_samples,
                F_path=[grid_F(F, spec.farm.f_grid) for F in F_hist[:n_rec]],
            )
            # the growths the checkpoint's states include (one recorded after it is made again)
            grown = json.loads(store.run_attrs(run_id).get("ensemble_growth", "[]"))
            material.grown = [g for g in grown if g["cells"] <= material.cells]
        else:
            material = farm_material(spec, self.executor, store.url, self.sample_keys, new_samples=self.grow_samples)
        resume_dict = None
        if cp is not None:
            _, arrays, cattrs = cp
            resume_dict = dict(cattrs["scalars"])
            for k in ("a", "P", "D", "D_keep"):
                resume_dict[k] = arrays[k] if cattrs["present"][k] else None
            with self.fence.guard(run_id):
                store.truncate_history(run_id, int(resume_dict["n_records"]))
            log.info("run %s: resuming after record %d", run_id, resume_dict["n_records"] - 1)
        elif self.resume:
            with self.fence.guard(run_id):
                store.truncate_history(run_id, 0)
        return material, resume_dict

    def drive(self, material: Material, resume_dict: dict | None):
        """The macro Newton driver on the material; every committed step and checkpoint written
        in order by the run's writer, all of them in the store when it returns."""
        store, run_id = self.store, self.run_id
        self.mat = material
        ref = store.history(run_id, "detq_min")
        self.ref_detq = None if ref is None or ref.shape[0] == 0 else ref[0]
        kept = store.history(run_id, "accepted_at_noise")  # the rows kept by a resume (truncated above)
        self.at_noise = 0 if kept is None else int(np.sum(kept))
        kept = store.history(run_id, "cutbacks")
        self.cutbacks = 0 if kept is None else int(np.sum(kept))
        self.recent: list[tuple[float, float]] = []  # (wall, load factor) of the last records
        self.seen = {"n": 0, "t": 0.0, "a": 0.0, "f": 0.0}  # the material's running totals at the last record
        self.seen_gp = np.zeros(self.n, dtype=np.int64)
        watched = _Watch(material, self)
        if not hasattr(material, "recorded_tangent"):
            watched.recorded_tangent = None  # an analytic material: the solver records Newton's D
        self.writer = OrderedWriter()
        result = solve(
            self.problem,
            watched,
            self.spec.solver,
            store_fields=True,
            callback=self.on_record,
            checkpoint=self.on_checkpoint,
            resume=resume_dict,
        )
        t_flush = time.perf_counter()
        self.writer.close()  # every committed step's rows and checkpoint in the store
        self.flush_s = time.perf_counter() - t_flush  # what was still queued when the solver returned
        # the last step's futures (its committed states, stored now) are let go: the workers free
        # them now, not when the garbage collector breaks the executor's cycle with this run
        self.executor.release()
        return result

    def close_writer(self) -> None:
        if self.writer is not None:
            _close_quietly(self.writer)

    def _delta(self, name: str, attr: str, kind=float):
        """The material's running total ``attr`` since the last record."""
        total = kind(getattr(self.mat, attr, 0))
        d = total - self.seen[name]
        self.seen[name] = total
        return d

    def on_record(self, rec) -> None:
        """A committed step: one row of every history and the run's progress, written together."""
        spec, i = self.spec, rec.index
        row = {
            "load": np.float64(rec.load_factor * spec.loading.strain),
            "load_factor": np.float64(rec.load_factor),
            "F": rec.F,
            "P": rec.P,
            "E": rec.E,
            "sigma": rec.sigma,
        }
        for name in ("p", "q", "E_v", "reaction", "displacement", "platen_stress"):
            row[name] = np.float64(getattr(rec, name))
        row["newton_iter"] = np.int64(rec.iterations)
        row["cutbacks"] = np.int64(rec.cutbacks)
        row["forced"] = np.bool_(rec.accepted_by == "forced")  # solver.accept_tol: not in equilibrium to floor_tol
        res = np.full(MAX_RESIDUALS, np.nan)
        rr = np.asarray(rec.residuals, dtype=np.float64)[:MAX_RESIDUALS]
        res[: rr.size] = rr
        row["residual"] = res
        row["dem_steps"] = np.int64(self._delta("n", "dem_steps", int))
        per_point = getattr(self.mat, "dem_steps_points", None)
        if per_point is not None:  # the DEM steps of each point's tasks since the last record
            row["dem_steps_gp"] = per_point - self.seen_gp
            self.seen_gp = per_point.copy()
        row["task_time_s"] = np.float64(self._delta("t", "task_time_s"))
        row["task_total_s"] = np.float64(self._delta("a", "task_total_s"))
        row["farm_call_s"] = np.float64(self._delta("f", "farm_call_s"))
        if rec.D is not None:
            row["D"] = rec.D
            rows = detq_rows(rec.F, rec.P, rec.D, self.ref_detq)
            if self.ref_detq is None:
                self.ref_detq = rows["detq_min"]
            row.update(rows)
            tinfo = getattr(self.mat, "last_tangent_info", {}) or {}
            if "eps" in tinfo:  # the perturbation and its ratio to the variation, per point
                row["eps"] = np.asarray(tinfo["eps"], dtype=np.float64)
                row["eps_ratio"] = np.asarray(tinfo["eps_ratio"], dtype=np.float64)
        row["has_D"] = np.bool_(rec.D is not None)
        row["noise_residual"] = np.float64(rec.noise_residual)
        row["accepted_at_noise"] = np.bool_(rec.accepted_by == "noise")
        row["driver_epoch"] = np.int64(self.fence.epoch)
        if rec.P_se is not None:
            row["P_se"] = rec.P_se
        if rec.u is not None:
            row["u"] = rec.u  # nodal displacements, for the fields on the mesh (export, xarray)
        row = {k: np.array(v, copy=True) for k, v in row.items()}  # the writer's own copies
        extra = {}
        if rec.P_se is not None:
            self.at_noise += int(rec.accepted_by == "noise")
            extra = {
                "noise": {
                    "step": int(i),
                    "residual": float(rec.noise_residual),
                    "P_se": np.max(np.abs(rec.P_se.reshape(rec.P_se.shape[0], -1)), axis=1).tolist(),
                },
                "accepted_at_noise": self.at_noise,
            }
        self.cutbacks += int(rec.cutbacks)
        self.recent = (self.recent + [(self.wall(), float(rec.load_factor))])[-ETA_RECORDS:]
        eta = eta_seconds(self.recent)
        strain = float(rec.load_factor * spec.loading.strain)
        attrs = dict(
            step=i,
            load_factor=rec.load_factor,
            strain=strain,
            cutbacks=self.cutbacks,
            eta_s=eta,
            tasks=self.totals(),
            wall_time_s=self.wall(),
            **extra,
        )
        self.writer.submit(_fenced, self.fence, self.run_id, _write_record, self.store, self.run_id, i, row, attrs)
        self.store_twin_if_done()
        self.report(
            step=i, load_factor=rec.load_factor, strain=strain, cutbacks=self.cutbacks, eta_s=eta, newton_iteration=0
        )
        self.stop_check()

    def store_twin_if_done(self) -> None:
        """The twin, computed in the background on the farm, stored as soon as it is done (by the
        ordered writer, after the rows before it): a run interrupted later keeps it, and its
        resume does not submit it again. A serial executor computes it only when asked, at the end."""
        th = self.twin_handle
        done = getattr(th, "done", None)
        if th is None or self.twin_stored or done is None or not done():
            return
        if getattr(th, "status", "finished") != "finished":
            return  # an error or a lost worker: raised at the end, where the result is taken
        self.writer.submit(
            _fenced, self.fence, self.run_id, self.store.update_run, self.run_id, twin=json.dumps(th.result())
        )
        self.twin_stored = True

    def on_checkpoint(self, cpd: dict) -> None:
        """Every ``farm.checkpoint_every`` committed steps and at the end: the solver state, the
        material's committed states (flushed to the store first) and its committed F."""
        i = int(cpd["n_records"]) - 1
        if i % self.spec.farm.checkpoint_every != 0 and not cpd["lam"] >= 1.0:
            return
        names = ("a", "P", "D", "D_keep")
        arrays = {k: cpd[k] for k in names if cpd[k] is not None}
        present = {k: cpd[k] is not None for k in names}
        cattrs = {"scalars": {k: v for k, v in cpd.items() if k not in names}, "present": present}
        if self.dem:
            mat = self.mat
            mat.flush()  # the committed states, in the workers' memory until now (before the checkpoint)
            arrays["mat_F_committed"] = mat.F_committed
            arrays["mat_F_prev"] = mat.F_prev
            cattrs["committed_keys"] = list(mat.committed_keys)
        arrays = {k: np.array(v, copy=True) for k, v in arrays.items()}
        # after this step's history rows (submitted earlier, written first)
        self.writer.submit(
            _fenced,
            self.fence,
            self.run_id,
            _write_checkpoint,
            self.store,
            self.run_id,
            i,
            arrays,
            cattrs,
            self.totals(),
        )

    def finish(self, result) -> dict:
        """The twin (if still to store), the final status and ``result.json``."""
        store, run_id = self.store, self.run_id
        if self.twin_handle is not None and not self.twin_stored:
            self.commit_attrs(twin=json.dumps(self.twin_handle.result()))
        attrs = store.run_attrs(run_id)
        twin = json.loads(attrs["twin"]) if "twin" in attrs else None
        status = "finished" if result.status == "finished" else "failed"
        self.commit_attrs(
            status=status,
            wall_time_s=self.wall(),
            final_flush_s=self.flush_s,
            error=None if status == "finished" else result.message,
        )
        doc = build_result(store, run_id, self.spec, twin)
        self.commit_attrs(result=json.dumps(doc))
        return doc


class _Watch:
    """Material proxy: polls cancellation and reports Newton progress between evaluations."""

    def __init__(self, inner, run: _SceneRun):
        self.inner, self.run = inner, run
        self.n_points = inner.n_points

    def evaluate(self, F, need_tangent):
        self.run.stop_check()
        r = self.inner.evaluate(F, need_tangent)
        self.run.report(newton_iteration=self.run.prog.newton_iteration + 1)
        return r

    def commit(self):
        self.inner.commit()

    def recorded_tangent(self, index):
        return self.inner.recorded_tangent(index)

    def grow(self):
        grow = getattr(self.inner, "grow", None)
        ok = grow is not None and grow()
        if ok:
            self.run.on_grow()
        return ok


def _fenced(fence: Fence, run_id: str, fn, *args, **kw):
    """``fn(*args, **kw)`` on the run's writer, inside the fence's guard (its check passed, the
    run's write lock held: no take-over between the check and the write)."""
    with fence.guard(run_id):
        return fn(*args, **kw)


def _write_record(store: RunStore, run_id: str, i: int, row: dict, attrs: dict) -> None:
    """A committed step's history rows and progress attributes (on the run's store writer)."""
    store.set_history_rows(run_id, i, row)
    store.update_run(run_id, **attrs)


def _write_checkpoint(store: RunStore, run_id: str, i: int, arrays: dict, cattrs: dict, tasks: dict) -> None:
    """A checkpoint (marked complete last), then the store's size (on the run's store writer)."""
    store.write_checkpoint(run_id, i, arrays, cattrs)
    nbytes = store.size_bytes()
    store.set_history_row(run_id, "store_bytes", i, np.int64(nbytes))
    store.update_run(run_id, tasks=tasks, store_bytes=nbytes)


def usable_checkpoint(store: RunStore, run_id: str, dem: bool = True):
    """The checkpoint a resume starts from: the newest complete one whose committed states are
    all complete in the store (a state lost from the store makes its checkpoints unusable; the
    resume then starts from the one before, and takes the steps after it again, to the same
    bits). None when there is none: the run starts again from step 0."""
    for step in store.checkpoint_steps(run_id):
        cp = store.read_checkpoint(run_id, step)
        keys = cp[2].get("committed_keys") if dem else None
        lost = store.missing_states(keys or [])
        if not lost:
            if step != store.run_attrs(run_id).get("checkpoint"):
                store.update_run(run_id, checkpoint=int(step))  # the later ones are not the run's any more
            return cp
        log.warning(
            "run %s: checkpoint %d is not usable, its committed state %s is not in the store%s",
            run_id,
            step,
            lost[0],
            f" (and {len(lost) - 1} more)" if len(lost) > 1 else "",
        )
    return None


def _close_quietly(writer) -> None:
    """Waits for the pending writes of a run that is stopping with an error of its own; a write
    error then is logged, not raised over the first one."""
    try:
        writer.close()
    except Exception:
        log.exception("a store write failed while the run was stopping")


def detq_history(store: RunStore, run_id: str, h: dict | None = None) -> dict | None:
    """det Q per output point that has a tangent: load, step index, per Gauss point min det Q,
    its angle, the unstable flag and the noise band; None before the first tangent. ``h``: the
    run's histories when the caller has read them already."""
    if h is None:
        h = store.histories(run_id, ("load", "detq_min", "has_D", "detq_angle", "unstable", "noise_band"))
    load, dm = h.get("load"), h.get("detq_min")
    if load is None or dm is None:
        return None
    has = h.get("has_D")
    angle, unstable, band = (h.get(k) for k in ("detq_angle", "unstable", "noise_band"))
    idx = [i for i in range(min(dm.shape[0], load.shape[0])) if has is None or bool(has[i])]
    return {
        "load": [float(load[i]) for i in idx],
        "steps": idx,
        "min": [dm[i].tolist() for i in idx],
        "angle": [angle[i].tolist() for i in idx],
        "unstable": [unstable[i].astype(bool).tolist() for i in idx],
        "noise_band": [band[i].tolist() for i in idx],
    }


def noise_history(h: dict) -> dict | None:
    """Per committed step: the mean over points of the standard error of P (max-abs over its
    components) [N/m] and the relative residual it implies; None without ensembles."""
    if "P_se" not in h or "noise_residual" not in h:
        return None
    se = np.asarray(h["P_se"], dtype=np.float64)
    per_point = np.max(np.abs(se.reshape(se.shape[0], se.shape[1], -1)), axis=2)
    measured = ~np.all(np.isnan(per_point), axis=1)  # the rows of a run's one-cell steps have none
    mean_se = np.full(se.shape[0], np.nan)
    mean_se[measured] = np.nanmean(per_point[measured], axis=1)
    res = np.asarray(h["noise_residual"], dtype=np.float64)
    return {
        "mean_se": [None if math.isnan(x) else float(x) for x in mean_se],
        "residual": [float(x) for x in res[: len(mean_se)]],
    }


def build_result(store: RunStore, run_id: str, spec: SceneSpec, twin: dict | None) -> dict:
    """``result.json`` of an FE2 run, from the store (docs/design.md section 5)."""
    attrs = store.run_attrs(run_id)
    h = store.histories(run_id)
    curves = {
        "load": h["load"].tolist(),
        "E": h["E"].tolist(),
        "sigma": h["sigma"].tolist(),
        "p": h["p"].tolist(),
        "q": h["q"].tolist(),
        "E_v": h["E_v"].tolist(),
        "reaction": h["reaction"].tolist(),
        "displacement": h["displacement"].tolist(),
        "platen_stress": h["platen_stress"].tolist(),
    }
    detq = detq_history(store, run_id, h)
    if detq is not None:
        dm = h["detq_min"]
        ref = np.where(dm[0] != 0, dm[0], np.nan)
        detq["normalised"] = [(dm[i] / ref).tolist() for i in detq["steps"]]
    prep = attrs.get("prep_dem_steps", 0)
    dem_steps = int(prep + (h["dem_steps"].sum() if "dem_steps" in h else 0)) + (twin["dem_steps"] if twin else 0)
    params = {"scene": spec.model_dump(mode="json", by_alias=True)}
    if spec.material.kind == "dem":
        params["dem"] = dem_params(spec).describe()
        params["gauss"] = {k: v for k, v in gauss_options(spec).__dict__.items()}
    return {
        "kind": "fe2" if spec.material.kind == "dem" else "fem",
        "test": spec.scene,
        "name": spec.name,
        "run_id": run_id,
        "status": attrs.get("status"),
        "message": attrs.get("error"),
        "params": params,
        "curves": curves,
        "dem_steps": dem_steps,
        "wall_time_s": float(attrs.get("wall_time_s", 0.0)),
        "detq": detq,
        "newton": h["newton_iter"].tolist(),
        "forced_steps": np.nonzero(h["forced"])[0].tolist() if "forced" in h else [],
        "accepted_at_noise": int(np.sum(h["accepted_at_noise"])) if "accepted_at_noise" in h else 0,
        "noise": noise_history(h),
        "residuals": [[x for x in row if not math.isnan(x)] for row in h["residual"].tolist()],
        "tasks": attrs.get("tasks", {}),
        "twin": None if twin is None else twin["curves"],
        "twin_info": None if twin is None else {k: v for k, v in twin.items() if k != "curves"},
        "timings": {
            "wall_time_s": float(attrs.get("wall_time_s", 0.0)),
            "dem_task_time_s": float(h["task_time_s"].sum()) if "task_time_s" in h else 0.0,
            # nansum: a run begun before these histories existed has NaN rows before its resume
            "task_total_time_s": float(np.nansum(h["task_total_s"])) if "task_total_s" in h else 0.0,
            "farm_call_time_s": float(np.nansum(h["farm_call_s"])) if "farm_call_s" in h else 0.0,
            # the wait for the store writes still queued when the solver returned
            "final_flush_s": float(attrs.get("final_flush_s", 0.0)),
        },
        "samples": attrs.get("preparation"),
        "ensemble_growth": json.loads(attrs.get("ensemble_growth", "[]")),
        "store_bytes": attrs.get("store_bytes"),
        "solver_changes": attrs.get("solver_changes", []),
        "store_bytes_per_step": h["store_bytes"].tolist() if "store_bytes" in h else None,
    }
