"""A macro material whose Gauss points are DEM cells evaluated as tasks (serial or on dask).

Per Newton iteration: for every distinct Gauss-point job one base task and, when the FEM asks for
D, its tangent tasks (rate: one variation + four perturbations, all depending on the base task
only; algorithmic: four runs from the committed state; condensed: one linearisation of B), all
handed to the executor together; results are assembled by Gauss-point index. A base run's state
B stays in the memory of the worker that computed it: the tangent runs take it from there, and
:meth:`commit` makes the base results of the last evaluation, the converged one, the committed
states, still in memory, from which the next step's base runs start. :meth:`flush` writes the
committed states to the store; the run calls it at each checkpoint, so states are stored only
where a restart needs them. Base states of iterations that did not converge, committed states
between checkpoints, and variation and perturbation states are never stored.

Jobs: two Gauss points share a job when their committed states have the same key and their
gridded trial F (and, for the tangent, their previous F) are equal, or, with ``merge_tol > 0``,
agree within it (the later point then runs at the first one's F: the error this introduces is
at most the merge tolerance in F, reported in ``info['merge_max_dF']``).
"""
from __future__ import annotations

import dataclasses
import logging
import time

import numpy as np

from macro.material import MaterialResponse
from worker import gauss
from worker.params import omit_absent

from . import tasks
from .executor import Dep, Job
from .keys import grid_F, task_key
from .store import open_store

log = logging.getLogger(__name__)

KL = gauss.KL_ORDER


def _summary_key(bkey: str) -> str:
    return f"{bkey}-summary"


class FarmMaterial:
    """Implements :class:`macro.material.Material` on an executor.

    Parameters
    ----------
    executor : SerialExecutor or DaskExecutor
    store_url : str
        Run store the tasks read and write states in.
    model : str
        RVE model name (``"dem"``, or ``"standin"`` for tests).
    committed_keys : list of str
        Store keys of the committed state of every Gauss point.
    opts : worker.gauss.GaussOptions
    f_grid : float
        Grid of trial F components.
    merge_tol : float
        Tolerance for merging jobs of points with equal committed states (0: exact only).
    F_committed, F_prev : (n, 2, 2), optional
        Committed F and the one before it (defaults: identity).
    """

    def __init__(self, executor, store_url: str, model: str, committed_keys: list[str], opts: gauss.GaussOptions,
                 f_grid: float = 1e-12, merge_tol: float = 0.0, F_committed=None, F_prev=None):
        self.executor = executor
        self.store_url = store_url
        self.model = model
        self.n_points = len(committed_keys)
        self.committed_keys = list(committed_keys)
        self.opts = opts
        # options added later are left out at their old meaning: task keys stay those of earlier runs
        self.opts_kw = omit_absent({f.name: getattr(opts, f.name) for f in dataclasses.fields(opts)},
                                   gauss.ABSENT_AS)
        self.f_grid = float(f_grid)
        self.merge_tol = float(merge_tol)
        eye = np.tile(np.eye(2), (self.n_points, 1, 1))
        self.F_committed = eye.copy() if F_committed is None else np.array(F_committed, dtype=np.float64)
        self.F_prev = eye.copy() if F_prev is None else np.array(F_prev, dtype=np.float64)
        self._trial_keys: list[str] | None = None
        self._trial_F: np.ndarray | None = None
        self._trial_bkeys: list[str] = []
        # per point: key of the base job whose result holds the committed state in memory (None:
        # the committed state is only in the store), and the state keys known to be stored
        self.committed_bkeys: list[str | None] = [None] * self.n_points
        self.stored: set[str] = set(self.committed_keys)
        self.dem_steps = 0
        self.task_time_s = 0.0  # wall time spent inside DEM drives by the tasks of this material
        self.task_total_s = 0.0  # whole time of those tasks on the workers (DEM + state load / write)
        self.farm_call_s = 0.0   # time the driver waited for the farm (submit to last result)
        self.last_info: dict = {}

    # ------------------------------------------------------------------ jobs
    def _point_jobs(self, g: int, F_use: np.ndarray, need_tangent: bool) -> tuple[str, list[Job], list[str], str]:
        """A point's jobs: (base key, jobs, tangent keys, key of the job whose result holds the
        base result's small part: the first tangent job, which carries it as ``"base"``, or the
        summary job)."""
        ck = self.committed_keys[g]
        # the committed state: in a worker's memory since the last commit, else in the store
        src = Dep(self.committed_bkeys[g]) if self.committed_bkeys[g] is not None else ck
        Fp = self.F_committed[g]  # F_n: the rate tangent follows F_{n+1} - F_n
        bkey = task_key("base", self.model, ck, F_trial=F_use, opts=self.opts_kw)
        # base runs first: every point's chain is started before any tangent run, so an
        # iteration does not end waiting for a late base run and its five dependants
        jobs = [Job(bkey, tasks.base_run_task, (self.store_url, self.model, src, F_use, self.opts_kw), priority=1,
                    gather=False)]
        # the caller gets the base result's small part from the variation (condensed) task, which
        # carries it; without one, from a summary task (one task per point less: each costs a few
        # ms of scheduling, against 50-250 ms of DEM work per task at 400 discs)
        carried = need_tangent and self.opts.method in ("rate", "condensed")
        if not carried:
            jobs.append(Job(_summary_key(bkey), tasks.summary_task, (Dep(bkey),), priority=1, counted=False))
        tkeys: list[str] = []
        if need_tangent:
            m = self.opts.method
            if m == "rate":
                vkey = task_key("variation", self.model, bkey, F_trial=F_use, F_prev=Fp, opts=self.opts_kw)
                jobs.append(Job(vkey, tasks.variation_task,
                                (self.store_url, self.model, Dep(bkey), Fp, F_use, self.opts_kw)))
                tkeys.append(vkey)
                for kl in KL:
                    pkey = task_key("perturbation", self.model, bkey, F_trial=F_use, F_prev=Fp, kl=kl,
                                    opts=self.opts_kw)
                    jobs.append(Job(pkey, tasks.perturbation_task,
                                    (self.store_url, self.model, Dep(bkey), Fp, F_use, kl, self.opts_kw)))
                    tkeys.append(pkey)
            elif m == "algorithmic":
                for kl in KL:
                    akey = task_key("algorithmic", self.model, ck, F_trial=F_use, kl=kl, opts=self.opts_kw)
                    jobs.append(Job(akey, tasks.algorithmic_task,
                                    (self.store_url, self.model, src, F_use, kl, self.opts_kw)))
                    tkeys.append(akey)
            else:
                ckey = task_key("condensed", self.model, bkey, opts=self.opts_kw)
                jobs.append(Job(ckey, tasks.condensed_task, (self.store_url, self.model, Dep(bkey))))
                tkeys.append(ckey)
        return bkey, jobs, tkeys, (tkeys[0] if carried else _summary_key(bkey))

    def _tangent(self, res: dict, bkey: str, tkeys: list[str]) -> np.ndarray:
        m = self.opts.method
        if m == "rate":
            return gauss.assemble_rate_tangent(res[tkeys[0]]["P"], [res[k]["P"] for k in tkeys[1:]], self.opts.eps)
        if m == "algorithmic":
            return gauss.assemble_algorithmic_tangent(res[bkey]["P"], [res[k]["P"] for k in tkeys], self.opts.eps)
        return np.asarray(res[tkeys[0]]["D"])

    # ------------------------------------------------------------------ Material protocol
    def evaluate(self, F: np.ndarray, need_tangent: bool) -> MaterialResponse:
        F = np.asarray(F, dtype=np.float64)
        if F.shape != (self.n_points, 2, 2):
            raise ValueError(f"F must have shape ({self.n_points}, 2, 2), got {F.shape}")
        Fg = grid_F(F, self.f_grid)
        F_use = Fg.copy()
        merged = 0
        merge_dF = 0.0
        if self.merge_tol > 0.0:
            reps: list[int] = []
            for g in range(self.n_points):
                for r in reps:
                    if (self.committed_keys[r] == self.committed_keys[g]
                            and np.array_equal(self.F_committed[r], self.F_committed[g])
                            and np.max(np.abs(Fg[g] - Fg[r])) <= self.merge_tol):
                        merge_dF = max(merge_dF, float(np.max(np.abs(Fg[g] - Fg[r]))))
                        F_use[g] = F_use[r]
                        merged += 1
                        break
                else:
                    reps.append(g)
        jobs: list[Job] = []
        per_point = []
        summaries = []
        for g in range(self.n_points):
            bkey, pj, tkeys, skey = self._point_jobs(g, F_use[g], need_tangent)
            jobs.extend(pj)
            per_point.append((bkey, tkeys))
            summaries.append((bkey, skey))
        before = dataclasses.replace(self.executor.counts)
        t_call = time.perf_counter()
        res = self.executor.run(jobs)
        self.farm_call_s += time.perf_counter() - t_call
        for bkey, skey in summaries:
            res[bkey] = res[skey] if skey == _summary_key(bkey) else res[skey]["base"]
        after = self.executor.counts
        new_keys = after.submitted - before.submitted
        P = np.zeros((self.n_points, 2, 2))
        D = np.zeros((self.n_points, 2, 2, 2, 2)) if need_tangent else None
        conv = np.zeros(self.n_points, dtype=bool)
        tconv = np.ones(self.n_points, dtype=bool)
        for g, (bkey, tkeys) in enumerate(per_point):
            b = res[bkey]
            P[g] = b["P"]
            conv[g] = b["converged"]
            if need_tangent:
                D[g] = self._tangent(res, bkey, tkeys)
                tconv[g] = all(res[k]["converged"] for k in tkeys)
        # DEM steps and task time of the work done in this call (each job run once)
        seen = {j.key for j in jobs}
        steps = sum(int(res[k].get("dem_steps", 0)) for k in self.executor.last_new)
        task_s = sum(float(res[k].get("wall_time_s", 0.0)) for k in self.executor.last_new)
        self.task_time_s += task_s
        self.task_total_s += sum(float(res[k].get("task_total_s", 0.0)) for k in self.executor.last_new)
        self._trial_keys = [res[b]["state_key"] for b, _ in per_point]
        self._trial_bkeys = [b for b, _ in per_point]
        self._trial_F = F_use
        self.dem_steps += steps
        self.last_info = {
            "dem_steps": steps, "task_time_s": task_s, "jobs": len(jobs), "distinct_jobs": len(seen), "new_tasks": new_keys,
            "merged_points": merged, "merge_max_dF": merge_dF,
            "tangent_converged": bool(tconv.all()),
            "max_residual": float(max(res[b]["residual"] for b, _ in per_point)),
        }
        return MaterialResponse(P=P, D=D, converged=conv, info=dict(self.last_info))

    def commit(self) -> None:
        if self._trial_keys is None:
            raise RuntimeError("commit() without a preceding evaluate()")
        self.F_prev = self.F_committed
        self.F_committed = self._trial_F.copy()
        self.committed_keys = list(self._trial_keys)
        self.committed_bkeys = list(self._trial_bkeys)
        # everything but the committed states is dropped; those stay in the workers' memory
        self.executor.release(keep=set(self._trial_bkeys))

    def flush(self) -> None:
        """Writes the committed states that are not in the store yet (by the workers holding
        them), so that :attr:`committed_keys` can be read by a restart."""
        # one write per state: two jobs may end in the same content (two writers of one state
        # at once race in the store; seen in a shear run, where the retry recovered it)
        writes, seen = [], set()
        for b, k in zip(self.committed_bkeys, self.committed_keys):
            if b is not None and k not in self.stored and k not in seen:
                seen.add(k)
                writes.append((b, k))
        if not writes:
            return
        store = open_store(self.store_url)
        for attempt in ("write", "write-again"):
            t_call = time.perf_counter()
            res = self.executor.run([Job(f"{b}-{attempt}", tasks.write_state_task, (self.store_url, Dep(b)),
                                         priority=2, counted=False) for b, _ in writes])
            self.farm_call_s += time.perf_counter() - t_call
            for b, k in writes:
                r = res[f"{b}-{attempt}"]
                if r["state_key"] != k:
                    raise RuntimeError(f"flush: state written as {r['state_key']}, expected {k}")
                self.task_total_s += float(r.get("task_total_s", 0.0))
            # the checkpoint will name these states: each is checked in the store from here,
            # and one that is not there is written again from the worker's memory
            missing = set(store.missing_states(k for _, k in writes))
            self.stored.update(k for _, k in writes if k not in missing)
            if not missing:
                return
            writes = [(b, k) for b, k in writes if k in missing]
            log.warning("flush: %d committed state(s) written but not in the store (%s...): writing them again",
                        len(writes), writes[0][1][:12])
        raise RuntimeError(f"flush: committed state {writes[0][1]} is not in the store {self.store_url} "
                           "after two writes")
