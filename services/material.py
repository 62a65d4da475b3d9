"""A macro material whose Gauss points are DEM cells evaluated as tasks (serial or on dask).

Per Newton iteration, for every distinct Gauss-point job, the runs of :func:`worker.gauss.plan`:
one base task and, when the FEM asks for D, the tangent tasks of the Newton operator
(``newton``: rate, one variation + four perturbations depending on the base task only;
algorithmic, four runs from the committed state; condensed, one linearisation of B), all handed
to the executor together; results are combined by :func:`worker.gauss.combine` and assembled by
Gauss-point index. A base run's state B stays in the memory of the worker that computed it: the
tangent runs take it from there, and :meth:`commit` makes the base results of the last
evaluation, the converged one, the committed states, still in memory, from which the next
step's base runs start. :meth:`flush` writes the committed states to the store; the run calls
it at each checkpoint, so states are stored only where a restart needs them. Base states of
iterations that did not converge, committed states between checkpoints, and variation and
perturbation states are never stored.

Recorded tangent (det Q). :meth:`recorded_tangent` gives the tangent the run records at a
committed step: every ``detq_every``-th one (0: never). It is the converged iteration's D when
the Newton operator is the recorded method; otherwise the recorded method's runs (a rate
tangent: variation and perturbations from the committed base states) are submitted then, once
per recorded step, not at every iteration.

Ensembles (``cells = M``): every Gauss point holds M cells (slots g M + c), each with its own
task chain and stored state. P and D are the means over the cells (computed as
x_0 + sum(x_c - x_0) / M, so M identical cells give the single cell's bits), and the standard
error of P (the sample standard deviation over sqrt(M)) comes with every response.

Growth (``cells_max``): :meth:`grow` adds a cell to every point when the solver cannot get a step
through (a single cell's stress jump past the peak). Each added cell's sample is driven along the
committed path, one base run per committed step to the F that step committed, from the sample
(step 0 at F = I) on: the state a cell of the ensemble would hold had it been there from the
start on the same path. The slots are laid out anew (point g, cell c at g M + c) and the step is
tried again.

Jobs: two slots share a job when their committed states have the same key and their gridded
trial F (and, for the tangent, their previous F) are equal, or, with ``merge_tol > 0``, agree
within it (the later slot then runs at the first one's F: the error this introduces is at most
the merge tolerance in F, reported in ``info['merge_max_dF']``).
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
# options that only the tangent runs use: left out of the base run's key (equal work, equal keys)
_TANGENT_ONLY = (
    "method",
    "df",
    "eps",
    "inertial_tangent",
    "fallback_direction",
    "fallback_floor",
    "eps_relative",
    "eps_floor",
    "eps_cap",
    "relax_tangent_runs",
)


def _summary_key(bkey: str) -> str:
    return f"{bkey}-summary"


def ensemble_mean(x: np.ndarray) -> np.ndarray:
    """Mean over axis 1 (the cells) as x_0 + sum_c (x_c - x_0) / M: identical cells give x_0's bits."""
    x = np.asarray(x, dtype=np.float64)
    x0 = x[:, 0]
    return x0 + np.sum(x - x0[:, None], axis=1) / x.shape[1]


def ensemble_se(x: np.ndarray) -> np.ndarray | None:
    """Standard error of the mean over axis 1: std (ddof 1) / sqrt(M); None for M = 1."""
    m = x.shape[1]
    if m < 2:
        return None
    return np.std(x, axis=1, ddof=1) / np.sqrt(m)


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
        Store keys of the committed state of every slot (point g, cell c at g cells + c).
    opts : worker.gauss.GaussOptions
        Its ``method`` is the recorded tangent's (det Q).
    f_grid : float
        Grid of trial F components.
    merge_tol : float
        Tolerance for merging jobs of slots with equal committed states (0: exact only).
    F_committed, F_prev : (n_points, 2, 2), optional
        Committed F and the one before it (defaults: identity).
    cells : int
        Cells per Gauss point (M >= 1).
    newton : str, optional
        Tangent method of the Newton iterations; default ``opts.method``.
    detq_every : int
        Record the tangent at every k-th committed step (record index % k == 0); 0: never.
    """

    def __init__(
        self,
        executor,
        store_url: str,
        model: str,
        committed_keys: list[str],
        opts: gauss.GaussOptions,
        f_grid: float = 1e-12,
        merge_tol: float = 0.0,
        F_committed=None,
        F_prev=None,
        *,
        cells: int = 1,
        newton: str | None = None,
        detq_every: int = 1,
        cells_max: int | None = None,
        new_samples=None,
        F_path=None,
    ):
        if not isinstance(cells, int) or cells < 1 or len(committed_keys) % cells:
            raise ValueError(
                f"cells: must be an integer >= 1 dividing the {len(committed_keys)} committed keys, got {cells!r}"
            )
        if newton is not None and newton not in gauss.METHODS:
            raise ValueError(f"newton: must be one of {gauss.METHODS}, got {newton!r}")
        if not isinstance(detq_every, int) or detq_every < 0:
            raise ValueError(f"detq_every: must be an integer >= 0, got {detq_every!r}")
        self.executor = executor
        self.store_url = store_url
        self.model = model
        self.cells = cells
        self.n_slots = len(committed_keys)
        self.n_points = self.n_slots // cells
        self.committed_keys = list(committed_keys)
        self.opts = opts
        self.newton = opts.method if newton is None else newton
        if self.newton != opts.method and opts.method == "algorithmic":
            raise ValueError(
                "tangent.method: the algorithmic tangent is recorded only when it is also the Newton "
                "operator (it starts from the state before the step, which a commit lets go)"
            )
        self.newton_opts = dataclasses.replace(opts, method=self.newton)
        self.detq_every = detq_every
        self.opts_kw = self._kw(self.newton_opts)
        self.record_kw = self._kw(opts)
        self.base_kw = {k: v for k, v in self.opts_kw.items() if k not in _TANGENT_ONLY}
        self.f_grid = float(f_grid)
        self.merge_tol = float(merge_tol)
        eye = np.tile(np.eye(2), (self.n_points, 1, 1))
        self.F_committed = eye.copy() if F_committed is None else np.array(F_committed, dtype=np.float64)
        self.F_prev = eye.copy() if F_prev is None else np.array(F_prev, dtype=np.float64)
        self._trial_keys: list[str] | None = None
        self._trial_F: np.ndarray | None = None
        self._trial_bkeys: list[str] = []
        self._trial_D: np.ndarray | None = None
        self._trial_tinfo: dict = {}
        self._committed_D: np.ndarray | None = None
        self._committed_tinfo: dict = {}
        # per slot: key of the base job whose result holds the committed state in memory (None:
        # the committed state is only in the store), and the state keys known to be stored
        self.committed_bkeys: list[str | None] = [None] * self.n_slots
        self.stored: set[str] = set(self.committed_keys)
        self.dem_steps = 0
        # per Gauss point, the DEM steps of its slots' tasks run so far (a task shared by several
        # points, deduplicated or merged, counts for each of them)
        self.dem_steps_points = np.zeros(self.n_points, dtype=np.int64)
        self.task_time_s = 0.0  # wall time spent inside DEM drives by the tasks of this material
        self.task_total_s = 0.0  # whole time of those tasks on the workers (DEM + state load / write)
        self.farm_call_s = 0.0  # time the driver waited for the farm (submit to last result)
        self.last_info: dict = {}
        self.last_tangent_info: dict = {}
        # growth: the largest ensemble, the callable that gives the sample keys of an added cell
        # (new_samples(cells) -> per point, the key of the sample of its cell cells - 1), and the
        # committed F of every point at every committed step so far (gridded, as evaluated)
        self.cells_max = cells if cells_max is None else max(cells, int(cells_max))
        self.new_samples = new_samples
        self.F_path: list[np.ndarray] = [np.array(f, dtype=np.float64) for f in (F_path or [])]
        self.grown: list[dict] = []

    def _count_point_steps(self, res: dict, slot_keys: list[list[str]]) -> None:
        """Add the DEM steps of the tasks the last farm call ran to the points whose slots use them."""
        ran = set(self.executor.last_new)
        per_slot = np.array(
            [sum(int(res[k].get("dem_steps", 0)) for k in keys if k in ran and k in res) for keys in slot_keys],
            dtype=np.int64,
        )
        self.dem_steps_points += per_slot.reshape(self.n_points, self.cells).sum(axis=1)

    @staticmethod
    def _kw(opts: gauss.GaussOptions) -> dict:
        # options added later are left out at their old meaning: task keys stay those of earlier runs
        return omit_absent({f.name: getattr(opts, f.name) for f in dataclasses.fields(opts)}, gauss.ABSENT_AS)

    def _point(self, s: int) -> int:
        return s // self.cells

    # ------------------------------------------------------------------ jobs
    def _source(self, s: int):
        """A slot's committed state: in a worker's memory since the last commit, else in the store."""
        return Dep(self.committed_bkeys[s]) if self.committed_bkeys[s] is not None else self.committed_keys[s]

    def _tangent_jobs(self, p: gauss.Plan, s: int, bkey: str, base_src, method: str, kw: dict, carry: bool):
        """Jobs of a plan's tangent runs for slot s: (jobs, {label: key})."""
        ck = self.committed_keys[s]
        jobs, keys = [], {}
        Fp, Ft = np.array(p.F_prev), np.array(p.F_trial)
        for i, r in enumerate(p.tangent_runs):
            start_key, start = (bkey, base_src) if r.start == "base" else (ck, self._source(s))
            key = task_key(
                r.label,
                self.model,
                start_key,
                F_trial=Ft,
                F_prev=Fp if method != "condensed" else None,
                kl=r.label,
                opts={**kw, "method": method},
            )
            jobs.append(
                Job(
                    key,
                    tasks.tangent_run_task,
                    (
                        self.store_url,
                        self.model,
                        start,
                        Fp,
                        Ft,
                        method,
                        r.label,
                        kw,
                        base_src if (carry and i == 0) else None,
                    ),
                )
            )
            keys[r.label] = key
        return jobs, keys

    def _base_job(self, start_key: str, source, F_use: np.ndarray) -> Job:
        """The base run from the state ``source`` (a store key or a Dep) known by ``start_key``,
        to ``F_use``: its result stays on the worker (the trial state B)."""
        bkey = task_key("base", self.model, start_key, F_trial=F_use, opts=self.base_kw)
        return Job(
            bkey,
            tasks.base_run_task,
            (self.store_url, self.model, source, F_use, self.opts_kw),
            priority=1,
            gather=False,
        )

    def _point_jobs(self, s: int, F_use: np.ndarray, need_tangent: bool):
        """A slot's jobs: (plan, base key, jobs, {label: key}, key of the job whose result holds
        the base result's small part: the first tangent job, which carries it as ``"base"``, or the
        summary job)."""
        ck = self.committed_keys[s]
        Fp = self.F_committed[self._point(s)]  # F_n: the rate tangent follows F_{n+1} - F_n
        p = gauss.plan(Fp, F_use, self.newton_opts, need_tangent)
        # base runs first: every point's chain is started before any tangent run, so an
        # iteration does not end waiting for a late base run and its five dependants
        jobs = [self._base_job(ck, self._source(s), F_use)]
        bkey = jobs[0].key
        # the caller gets the base result's small part from the first tangent task that depends on
        # the base run, which carries it; without one, from a summary task (one task per point
        # less: each costs a few ms of scheduling, against 50-250 ms of DEM work per task)
        carried = bool(p.tangent_runs) and p.tangent_runs[0].start == "base"
        if not carried:
            jobs.append(Job(_summary_key(bkey), tasks.summary_task, (Dep(bkey),), priority=1, counted=False))
        tjobs, tkeys = self._tangent_jobs(p, s, bkey, Dep(bkey), self.newton, self.opts_kw, carried)
        jobs += tjobs
        skey = tjobs[0].key if carried else _summary_key(bkey)
        return p, bkey, jobs, tkeys, skey

    def _combine(self, plans, bkeys, tkeys, res, with_D: bool):
        """Per slot: combine its plan's results; then the ensemble means and errors per point."""
        P = np.zeros((self.n_slots, 2, 2))
        D = np.zeros((self.n_slots, 2, 2, 2, 2)) if with_D else None
        eps = np.full(self.n_slots, np.nan)
        ratio = np.full(self.n_slots, np.nan)
        for s in range(self.n_slots):
            results = {"base": res[bkeys[s]], **{lab: res[k] for lab, k in tkeys[s].items()}}
            g = gauss.combine(plans[s], results)
            P[s] = g.P
            if with_D:
                D[s] = g.D
            eps[s] = np.nan if g.eps is None else g.eps
            ratio[s] = np.nan if g.eps_ratio is None else g.eps_ratio
        M = self.cells
        Pc = P.reshape(self.n_points, M, 2, 2)
        out_P = ensemble_mean(Pc)
        out_D = None if D is None else ensemble_mean(D.reshape(self.n_points, M, 2, 2, 2, 2))
        se = ensemble_se(Pc)
        tinfo = {
            "eps": ensemble_mean(eps.reshape(self.n_points, M)),
            "eps_ratio": ensemble_mean(ratio.reshape(self.n_points, M)),
        }
        return out_P, out_D, se, tinfo

    # ------------------------------------------------------------------ Material protocol
    def evaluate(self, F: np.ndarray, need_tangent: bool) -> MaterialResponse:
        F = np.asarray(F, dtype=np.float64)
        if F.shape != (self.n_points, 2, 2):
            raise ValueError(f"F must have shape ({self.n_points}, 2, 2), got {F.shape}")
        Fg = grid_F(F, self.f_grid)
        F_use = np.repeat(Fg, self.cells, axis=0)
        merged = 0
        merge_dF = 0.0
        if self.merge_tol > 0.0:
            reps: list[int] = []
            for s in range(self.n_slots):
                for r in reps:
                    if (
                        self.committed_keys[r] == self.committed_keys[s]
                        and np.array_equal(self.F_committed[self._point(r)], self.F_committed[self._point(s)])
                        and np.max(np.abs(F_use[s] - F_use[r])) <= self.merge_tol
                    ):
                        merge_dF = max(merge_dF, float(np.max(np.abs(F_use[s] - F_use[r]))))
                        F_use[s] = F_use[r]
                        merged += 1
                        break
                else:
                    reps.append(s)
        jobs: list[Job] = []
        plans, bkeys, tkeys, skeys = [], [], [], []
        for s in range(self.n_slots):
            p, bkey, pj, tk, skey = self._point_jobs(s, F_use[s], need_tangent)
            jobs.extend(pj)
            plans.append(p)
            bkeys.append(bkey)
            tkeys.append(tk)
            skeys.append(skey)
        before = dataclasses.replace(self.executor.counts)
        t_call = time.perf_counter()
        res = self.executor.run(jobs)
        self.farm_call_s += time.perf_counter() - t_call
        for bkey, skey in zip(bkeys, skeys):
            res[bkey] = res[skey] if skey == _summary_key(bkey) else res[skey]["base"]
        new_keys = self.executor.counts.submitted - before.submitted
        P, D, se, tinfo = self._combine(plans, bkeys, tkeys, res, need_tangent)
        conv_s = np.array([bool(res[b]["converged"]) for b in bkeys])
        tconv = all(bool(res[k]["converged"]) for tk in tkeys for k in tk.values())
        conv = conv_s.reshape(self.n_points, self.cells).all(axis=1)
        # DEM steps and task time of the work done in this call (each job run once)
        seen = {j.key for j in jobs}
        steps = sum(int(res[k].get("dem_steps", 0)) for k in self.executor.last_new)
        task_s = sum(float(res[k].get("wall_time_s", 0.0)) for k in self.executor.last_new)
        self.task_time_s += task_s
        self.task_total_s += sum(float(res[k].get("task_total_s", 0.0)) for k in self.executor.last_new)
        self._trial_keys = [res[b]["state_key"] for b in bkeys]
        self._trial_bkeys = list(bkeys)
        self._trial_F = F_use[:: self.cells].copy()
        self._trial_D = D
        self._trial_tinfo = tinfo if need_tangent else {}
        self.dem_steps += steps
        self._count_point_steps(res, [[b, *tk.values()] for b, tk in zip(bkeys, tkeys)])
        self.last_info = {
            "dem_steps": steps,
            "task_time_s": task_s,
            "jobs": len(jobs),
            "distinct_jobs": len(seen),
            "new_tasks": new_keys,
            "merged_points": merged,
            "merge_max_dF": merge_dF,
            "tangent_converged": bool(tconv),
            "max_residual": float(max(res[b]["residual"] for b in bkeys)),
        }
        return MaterialResponse(P=P, D=D, converged=conv, info=dict(self.last_info), P_se=se)

    def commit(self) -> None:
        if self._trial_keys is None:
            raise RuntimeError("commit() without a preceding evaluate()")
        self.F_prev = self.F_committed
        self.F_committed = self._trial_F.copy()
        self.F_path.append(self.F_committed.copy())
        self.committed_keys = list(self._trial_keys)
        self.committed_bkeys = list(self._trial_bkeys)
        self._committed_D = self._trial_D
        self._committed_tinfo = self._trial_tinfo
        # everything but the committed states is dropped; those stay in the workers' memory
        self.executor.release(keep=set(self._trial_bkeys))

    def recorded_tangent(self, index: int):
        """The tangent recorded at committed step ``index`` (record index, 0 = the reference
        state), (n_points, 2, 2, 2, 2), or None where none is recorded (``detq_every``).

        With the Newton operator equal to the recorded method this is the converged
        iteration's D (no new work); otherwise the recorded method's runs of every slot, from
        its committed base state, are submitted now. ``last_tangent_info`` then holds the eps
        and eps / |df dF| of each point."""
        if self.detq_every == 0 or index % self.detq_every != 0:
            self.last_tangent_info = {}
            return None
        if self.newton == self.opts.method and self._committed_D is not None:
            self.last_tangent_info = dict(self._committed_tinfo)
            return self._committed_D
        jobs, plans, bkeys, tkeys = [], [], [], []
        for s in range(self.n_slots):
            g = self._point(s)
            p = gauss.plan(self.F_prev[g], self.F_committed[g], self.opts, True)
            bkey = self.committed_bkeys[s]
            src = Dep(bkey) if bkey is not None else self.committed_keys[s]
            start_key = bkey if bkey is not None else self.committed_keys[s]
            tj, tk = self._tangent_jobs(p, s, start_key, src, self.opts.method, self.record_kw, False)
            jobs += tj
            plans.append(p)
            bkeys.append(start_key)
            tkeys.append(tk)
        t_call = time.perf_counter()
        res = self.executor.run(jobs)
        self.farm_call_s += time.perf_counter() - t_call
        steps = sum(int(res[k].get("dem_steps", 0)) for k in self.executor.last_new if k in res)
        self.dem_steps += steps
        self._count_point_steps(res, [list(tk.values()) for tk in tkeys])
        self.task_time_s += sum(float(res[k].get("wall_time_s", 0.0)) for k in self.executor.last_new if k in res)
        self.task_total_s += sum(float(res[k].get("task_total_s", 0.0)) for k in self.executor.last_new if k in res)
        # the base results are not needed by combine for the tangent: a stand-in "base" entry
        for b in bkeys:
            res[b] = {"P": np.zeros((2, 2))}
        _, D, _, tinfo = self._combine(plans, bkeys, tkeys, res, True)
        self.last_tangent_info = tinfo
        return D

    def grow(self) -> bool:
        """Adds one cell to every Gauss point (up to ``cells_max``), its state driven along the
        committed path; False when the ensemble is at its largest or cannot grow here."""
        if self.cells >= self.cells_max or self.new_samples is None or not self.F_path:
            return False
        M, M2 = self.cells, self.cells + 1
        samples = self.new_samples(M2)  # per point: the sample key of its added cell
        jobs, chains = [], []  # chains[g]: the base-job keys of point g's added cell, in path order
        for g in range(self.n_points):
            src, start_key, keys = samples[g], samples[g], []
            for F in self.F_path:
                job = self._base_job(start_key, src, np.array(F[g]))
                jobs += [
                    job,
                    Job(_summary_key(job.key), tasks.summary_task, (Dep(job.key),), priority=1, counted=False),
                ]
                keys.append(job.key)
                src, start_key = Dep(job.key), job.key
            chains.append(keys)
        t_call = time.perf_counter()
        res = self.executor.run(jobs)
        self.farm_call_s += time.perf_counter() - t_call
        bad = [k for keys in chains for k in keys if not res[_summary_key(k)]["converged"]]
        ran = set(self.executor.last_new)
        steps = 0
        for g, keys in enumerate(chains):
            new = [res[_summary_key(k)] for k in keys if k in ran]
            s = sum(int(r.get("dem_steps", 0)) for r in new)
            self.dem_steps_points[g] += s
            steps += s
            self.task_time_s += sum(float(r.get("wall_time_s", 0.0)) for r in new)
            self.task_total_s += sum(float(r.get("task_total_s", 0.0)) for r in new)
        self.dem_steps += steps
        # the slots anew: point g, cell c at g M2 + c, the added cell last
        keys, bkeys = [], []
        for g, chain in enumerate(chains):
            keys += self.committed_keys[g * M : (g + 1) * M] + [res[_summary_key(chain[-1])]["state_key"]]
            bkeys += self.committed_bkeys[g * M : (g + 1) * M] + [chain[-1]]
        self.committed_keys, self.committed_bkeys = keys, bkeys
        self.cells, self.n_slots = M2, self.n_points * M2
        self._trial_keys = None
        self.executor.release(keep={b for b in bkeys if b is not None})
        self.grown.append({"cells": M2, "record": len(self.F_path) - 1, "dem_steps": steps, "not_converged": len(bad)})
        log.info(
            "ensemble grown to %d cells per point: %d replay runs along %d committed steps, %d DEM steps",
            M2,
            len(chains) * len(self.F_path),
            len(self.F_path),
            steps,
        )
        return True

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
            res = self.executor.run(
                [
                    Job(f"{b}-{attempt}", tasks.write_state_task, (self.store_url, Dep(b)), priority=2, counted=False)
                    for b, _ in writes
                ]
            )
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
            log.warning(
                "flush: %d committed state(s) written but not in the store (%s...): writing them again",
                len(writes),
                writes[0][1][:12],
            )
        raise RuntimeError(
            f"flush: committed state {writes[0][1]} is not in the store {self.store_url} after two writes"
        )
