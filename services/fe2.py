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

import json
import logging
import math
import time
import uuid
from dataclasses import dataclass, field
from datetime import datetime, timezone
from typing import Callable

import numpy as np

from macro.material import Material
from macro.run import analytic_material
from macro.scenes import problem_from_spec
from macro.solver import solve
from macro.spec import RESUME_SOLVER_KEYS, SceneSpec, SolverSpec, parse_scene
from worker import acoustic, gauss
from worker.catalog import LOADING_DIRECTION, TESTS

from .executor import SerialExecutor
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
    )


def cell_seeds(spec: SceneSpec, seed: int, n_points: int) -> list[int]:
    """The sample seed of every slot (point g, cell c at g M + c): shared samples give every
    point the same M cells (seeds seed + c), per-point samples seed + M g + c; M = 1 keeps the
    single cell's seeds (seed, or seed + g)."""
    M = spec.material.cells
    if spec.material.samples == "shared":
        return [seed + c for _ in range(n_points) for c in range(M)]
    return [seed + M * g + c for g in range(n_points) for c in range(M)]


def farm_material(spec: SceneSpec, executor, store_url: str, keys: list[str], **kw) -> FarmMaterial:
    """The scene's farmed DEM material on ``keys`` (one committed state per slot)."""
    t = spec.tangent
    return FarmMaterial(
        executor,
        store_url,
        "dem",
        keys,
        gauss_options(spec),
        spec.farm.f_grid,
        spec.farm.merge_tol,
        cells=spec.material.cells,
        newton=t.newton,
        detq_every=t.detq_every,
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
@dataclass
class Progress:
    step: int = 0
    steps: int = 0
    load_factor: float = 0.0
    newton_iteration: int = 0
    tasks: dict = field(default_factory=dict)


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


def run_scene(
    spec: SceneSpec | dict,
    store: RunStore,
    run_id: str | None = None,
    *,
    executor=None,
    resume: bool = False,
    progress: Callable[[Progress], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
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
    """
    t_start = time.perf_counter()
    if resume:
        if run_id is None:
            raise ValueError("resume needs a run id")
        spec = parse_scene(store.spec(run_id))
    else:
        spec = validate(spec)
        run_id = run_id or new_run_id(spec.name)
        store.create_run(run_id, spec.model_dump(mode="json", by_alias=True), {"name": spec.name, "scene": spec.scene})
    executor = executor or SerialExecutor()
    problem = problem_from_spec(spec)
    n = problem.mesh.n_points
    store.update_run(run_id, status="running", steps=spec.loading.steps, n_points=n, error=None)
    prog = Progress(steps=spec.loading.steps)
    attrs = store.run_attrs(run_id)
    wall_before = float(attrs.get("wall_time_s", 0.0)) if resume else 0.0
    counts0 = (
        attrs.get("tasks", {"submitted": 0, "deduplicated": 0, "retried": 0})
        if resume
        else {"submitted": 0, "deduplicated": 0, "retried": 0}
    )

    def totals() -> dict:
        """Task counts of this run, those before a resume included."""
        c = executor.counts
        return {
            "submitted": c.submitted + counts0["submitted"],
            "deduplicated": c.deduplicated + counts0["deduplicated"],
            "retried": c.retried + counts0["retried"],
        }

    def report(**kw):
        for k, v in kw.items():
            setattr(prog, k, v)
        prog.tasks = {"done": executor.counts.done + counts0.get("done", 0), **totals()}
        if progress:
            progress(prog)

    executor.on_progress = lambda c: report()

    def _stop_check() -> None:
        if should_stop and should_stop():
            raise Cancelled(run_id)

    executor.should_stop = _stop_check  # checked while the executor waits for its tasks

    # ---- samples
    dem = spec.material.kind == "dem"
    twin_handle = None
    sample_keys: list[str] = []
    prep_steps = 0
    if dem:
        params = dem_params(spec)
        if "samples" in attrs:
            sample_keys = list(attrs["samples"])
            prep_steps = int(attrs.get("prep_dem_steps", 0))
        else:
            seeds = cell_seeds(spec, params.seed, n)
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
                res = executor.run(list(jobs.values()))
                for s, j in jobs.items():
                    by_seed[s] = res[j.key]
                    store.add_prepared(j.key, res[j.key])
            for s, r in by_seed.items():
                if not r["converged"]:
                    log.warning("sample seed %d: preparation ended at R = %.3g", s, r["residual"])
            # the run's copies of the prepared samples, with the run's DEM parameters
            run_keys = {s: run_sample(store, by_seed[s]["state_key"], params.replace(seed=s)) for s in uniq}
            sample_keys = [run_keys[s] for s in seeds]
            prep_steps = sum(r["dem_steps"] for r in by_seed.values())
            store.update_run(
                run_id,
                samples=sample_keys,
                prep_dem_steps=prep_steps,
                preparation={str(s): {k: v for k, v in r.items() if k != "state_key"} for s, r in by_seed.items()},
            )
        if spec.farm.twin and "twin" not in attrs:
            tkey = (
                "twin-"
                + hash_arrays(
                    {
                        "k": np.frombuffer(
                            (
                                sample_keys[0] + spec.scene + repr(spec.loading.strain) + str(spec.farm.twin_points)
                            ).encode(),
                            dtype=np.uint8,
                        )
                    }
                )[:24]
            )
            twin_handle = executor.background(
                tkey,
                twin_task,
                store.url,
                sample_keys[0],
                TWIN_TEST[spec.scene],
                spec.loading.strain,
                spec.farm.twin_points,
            )

    # ---- material and resume
    cp = usable_checkpoint(store, run_id, dem) if resume else None
    if resume and cp is None and dem:
        lost = store.missing_states(sample_keys)
        if lost:
            raise ValueError(
                f"store: run {run_id} has no checkpoint to resume from and its sample state "
                f"{lost[0]} is not in the store"
            )
    if dem:
        if cp is not None:
            _, arrays, cattrs = cp
            material: Material = farm_material(
                spec,
                executor,
                store.url,
                cattrs["committed_keys"],
                F_committed=arrays["mat_F_committed"],
                F_prev=arrays["mat_F_prev"],
            )
        else:
            material = farm_material(spec, executor, store.url, sample_keys)
    else:
        material = analytic_material(spec, n)
    resume_dict = None
    if cp is not None:
        step_cp, arrays, cattrs = cp
        resume_dict = dict(cattrs["scalars"])
        for k in ("a", "P", "D", "D_keep"):
            resume_dict[k] = arrays[k] if cattrs["present"][k] else None
        store.truncate_history(run_id, int(resume_dict["n_records"]))
        log.info("run %s: resuming after record %d", run_id, resume_dict["n_records"] - 1)
    elif resume:
        store.truncate_history(run_id, 0)

    ref_detq = store.history(run_id, "detq_min")
    ref_detq = None if ref_detq is None or ref_detq.shape[0] == 0 else ref_detq[0]
    ref_holder = {"ref": ref_detq}
    last_index = {"i": -1}
    kept = store.history(run_id, "accepted_at_noise")  # the rows kept by a resume (truncated above)
    at_noise = {"n": 0 if kept is None else int(np.sum(kept))}
    steps_seen = {"n": 0, "t": 0.0, "a": 0.0, "f": 0.0}

    def on_record(rec) -> None:
        i = rec.index
        last_index["i"] = i
        # one row of every history, written together (one round trip to the store)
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
        total = int(getattr(material, "dem_steps", 0))
        row["dem_steps"] = np.int64(total - steps_seen["n"])
        steps_seen["n"] = total
        tt = float(getattr(material, "task_time_s", 0.0))
        row["task_time_s"] = np.float64(tt - steps_seen["t"])
        steps_seen["t"] = tt
        ta = float(getattr(material, "task_total_s", 0.0))
        row["task_total_s"] = np.float64(ta - steps_seen["a"])
        steps_seen["a"] = ta
        tf = float(getattr(material, "farm_call_s", 0.0))
        row["farm_call_s"] = np.float64(tf - steps_seen["f"])
        steps_seen["f"] = tf
        if rec.D is not None:
            row["D"] = rec.D
            rows = detq_rows(rec.F, rec.P, rec.D, ref_holder["ref"])
            if ref_holder["ref"] is None:
                ref_holder["ref"] = rows["detq_min"]
            row.update(rows)
            tinfo = getattr(material, "last_tangent_info", {}) or {}
            if "eps" in tinfo:  # the perturbation and its ratio to the variation, per point
                row["eps"] = np.asarray(tinfo["eps"], dtype=np.float64)
                row["eps_ratio"] = np.asarray(tinfo["eps_ratio"], dtype=np.float64)
        row["has_D"] = np.bool_(rec.D is not None)
        row["noise_residual"] = np.float64(rec.noise_residual)
        row["accepted_at_noise"] = np.bool_(rec.accepted_by == "noise")
        if rec.P_se is not None:
            row["P_se"] = rec.P_se
        row = {k: np.array(v, copy=True) for k, v in row.items()}  # the writer's own copies
        extra = {}
        if rec.P_se is not None:
            at_noise["n"] += int(rec.accepted_by == "noise")
            extra = {
                "noise": {
                    "step": int(i),
                    "residual": float(rec.noise_residual),
                    "P_se": np.max(np.abs(rec.P_se.reshape(rec.P_se.shape[0], -1)), axis=1).tolist(),
                },
                "accepted_at_noise": at_noise["n"],
            }
        writer.submit(
            _write_record,
            store,
            run_id,
            i,
            row,
            dict(
                step=i,
                load_factor=rec.load_factor,
                tasks=totals(),
                wall_time_s=wall_before + time.perf_counter() - t_start,
                **extra,
            ),
        )
        store_twin_if_done()
        report(step=i, load_factor=rec.load_factor, newton_iteration=0)
        _stop_check()

    twin_stored = {"done": False}

    def store_twin_if_done() -> None:
        # the twin, computed in the background on the farm, stored as soon as it is done (by the
        # ordered writer, after the rows before it): a run interrupted later keeps it, and its
        # resume does not submit it again. A serial executor computes it only when asked, at the end.
        done = getattr(twin_handle, "done", None)
        if twin_handle is None or twin_stored["done"] or done is None or not done():
            return
        if getattr(twin_handle, "status", "finished") != "finished":
            return  # an error or a lost worker: raised at the end, where the result is taken
        writer.submit(store.update_run, run_id, twin=json.dumps(twin_handle.result()))
        twin_stored["done"] = True

    def on_checkpoint(cpd: dict) -> None:
        i = int(cpd["n_records"]) - 1
        last = cpd["lam"] >= 1.0
        if i % spec.farm.checkpoint_every != 0 and not last:
            return
        arrays = {k: cpd[k] for k in ("a", "P", "D", "D_keep") if cpd[k] is not None}
        present = {k: cpd[k] is not None for k in ("a", "P", "D", "D_keep")}
        cattrs = {"scalars": {k: v for k, v in cpd.items() if k not in ("a", "P", "D", "D_keep")}, "present": present}
        if dem:
            material.flush()  # the committed states, in the workers' memory until now (before the checkpoint)
            arrays["mat_F_committed"] = material.F_committed
            arrays["mat_F_prev"] = material.F_prev
            cattrs["committed_keys"] = list(material.committed_keys)
        arrays = {k: np.array(v, copy=True) for k, v in arrays.items()}
        # after this step's history rows (submitted earlier, written first)
        writer.submit(_write_checkpoint, store, run_id, i, arrays, cattrs, totals())

    class _Watch:
        """Material proxy: polls cancellation and reports Newton progress between evaluations."""

        def __init__(self, inner):
            self.inner = inner
            self.n_points = inner.n_points
            self.calls = 0

        def evaluate(self, F, need_tangent):
            _stop_check()
            self.calls += 1
            r = self.inner.evaluate(F, need_tangent)
            report(newton_iteration=prog.newton_iteration + 1)
            return r

        def commit(self):
            self.inner.commit()

        def recorded_tangent(self, index):
            fn = getattr(self.inner, "recorded_tangent", None)
            return None if fn is None else fn(index)

    if not hasattr(material, "recorded_tangent"):
        del _Watch.recorded_tangent  # an analytic material: the solver records Newton's D
    writer = OrderedWriter()
    try:
        result = solve(
            problem,
            _Watch(material),
            spec.solver,
            store_fields=True,
            callback=on_record,
            checkpoint=on_checkpoint,
            resume=resume_dict,
        )
        writer.close()  # every committed step's rows and checkpoint in the store
        # the last step's futures (its committed states, stored now) are let go: the workers free
        # them now, not when the garbage collector breaks the executor's cycle with this run
        executor.release()
    except Cancelled:
        executor.cancel()
        _close_quietly(writer)
        store.update_run(run_id, status="cancelled", wall_time_s=wall_before + time.perf_counter() - t_start)
        raise
    except Stopped:  # the caller stops the run and says what it is now (resumable, or not its own)
        executor.cancel()
        _close_quietly(writer)
        raise
    except Exception as exc:
        executor.cancel()
        _close_quietly(writer)
        store.update_run(
            run_id,
            status="failed",
            error=f"{type(exc).__name__}: {exc}",
            wall_time_s=wall_before + time.perf_counter() - t_start,
        )
        raise
    finally:
        executor.on_progress = None  # the run's progress callback is not kept by the executor
        executor.should_stop = None
    twin = None
    if twin_handle is not None and not twin_stored["done"]:
        tw = twin_handle.result()
        store.update_run(run_id, twin=json.dumps(tw))
    if "twin" in store.run_attrs(run_id):
        twin = json.loads(store.run_attrs(run_id)["twin"])
    wall = wall_before + time.perf_counter() - t_start
    status = "finished" if result.status == "finished" else "failed"
    store.update_run(run_id, status=status, wall_time_s=wall, error=None if status == "finished" else result.message)
    doc = build_result(store, run_id, spec, twin)
    store.update_run(run_id, result=json.dumps(doc))
    return doc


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
    mean_se = np.nanmean(np.max(np.abs(se.reshape(se.shape[0], se.shape[1], -1)), axis=2), axis=1)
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
        },
        "samples": attrs.get("preparation"),
        "store_bytes": attrs.get("store_bytes"),
        "solver_changes": attrs.get("solver_changes", []),
        "store_bytes_per_step": h["store_bytes"].tolist() if "store_bytes" in h else None,
    }
