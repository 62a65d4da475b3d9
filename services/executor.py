"""Where Gauss-point tasks run: in-process (serial) or on a dask cluster the caller hands over.

Both run the same task functions on the same arguments, so a farmed run and a serial one give
the same bits. A job is ``Job(key, fn, args)`` where ``args`` may hold ``Dep(key)`` placeholders
for the results of other jobs of the same batch. Keys already known (earlier in the batch or in
an earlier iteration of the same load step) are not run again: they count as deduplicated.
"""

from __future__ import annotations

import logging
import time
import uuid
from dataclasses import dataclass
from typing import Any, Callable

log = logging.getLogger(__name__)

try:  # dask's task spec (dask >= 2024.12): a batch goes to the scheduler as one graph
    from dask._expr import LLGExpr as _LLGExpr
    from dask._task_spec import Task as _Task
    from dask._task_spec import TaskRef as _TaskRef
    from dask._task_spec import parse_input as _parse_input
except ImportError:  # pragma: no cover - older dask: one submit per job
    _Task = _TaskRef = _LLGExpr = _parse_input = None


class SchedulerLost(Exception):
    """The dask client lost its scheduler (a scheduler restart, a network cut): every future it
    held was cancelled with it. Nothing of the run failed; its driver resumes it from its last
    checkpoint once a scheduler answers at the address again (:mod:`services.manager`)."""


def scheduler_lost(client, exc: BaseException) -> bool:
    """Whether ``exc``, raised while working on ``client``, comes from the client's lost
    connection to its scheduler rather than from a task: a cancelled future or a closed comm
    while the client is not running (reconnecting, or closing or closed after it gave up), or a
    future cancelled for that reason. A client that gives up cancels the futures submitted while
    it was reconnecting with no reason ("unknown"), its status then "closing"."""
    from concurrent.futures import CancelledError

    if client is None or not isinstance(exc, (CancelledError, OSError)):
        return False
    return client_status(client) != "running" or "scheduler-connection-lost" in str(exc)


def client_status(client) -> str:
    """The dask client's status; anything but "running" means its scheduler connection is lost
    (reconnecting, or closing or closed after it gave up)."""
    return getattr(client, "status", "running")


def lost_scheduler(executor, exc: BaseException) -> bool:
    """Whether ``exc``, out of work on ``executor`` (serial or farmed), comes from a lost dask
    scheduler: a :class:`SchedulerLost`, or :func:`scheduler_lost` on the executor's client."""
    return isinstance(exc, SchedulerLost) or scheduler_lost(getattr(executor, "client", None), exc)


@dataclass(frozen=True)
class Dep:
    key: str


@dataclass(frozen=True)
class Job:
    key: str
    fn: Callable
    args: tuple
    priority: int = 0  # higher runs first among ready tasks (dask); the serial order is the batch order
    # ``gather=False``: the result stays where it was computed (a worker's memory), for the
    # dependants of the same batch or of a later batch of the same load step; it is never sent to
    # the caller (a base state). ``counted=False``: bookkeeping jobs (a base result's summary, the
    # write of a committed state) that are not Gauss-point work: not in the task counts.
    gather: bool = True
    counted: bool = True


@dataclass
class Counts:
    submitted: int = 0
    deduplicated: int = 0
    retried: int = 0
    done: int = 0

    def as_dict(self) -> dict:
        return {"submitted": self.submitted, "deduplicated": self.deduplicated, "retried": self.retried}


class SerialExecutor:
    """Runs jobs in the calling process, in batch order."""

    def __init__(self):
        self.memo: dict[str, Any] = {}
        self.last_new: list[str] = []  # keys run by the last ``run`` call (not deduplicated)
        self.counts = Counts()
        self.on_progress: Callable[[Counts], None] | None = None
        self.should_stop: Callable[[], None] | None = None  # raises to stop (the driver's check)

    def run(self, jobs: list[Job]) -> dict[str, Any]:
        self.last_new = []
        for job in jobs:
            if job.key in self.memo:
                self.counts.deduplicated += job.counted
                continue
            args = tuple(self.memo[a.key] if isinstance(a, Dep) else a for a in job.args)
            self.memo[job.key] = job.fn(*args, job.key)
            if job.counted:
                self.counts.submitted += 1
                self.last_new.append(job.key)
                self.counts.done += 1
                if self.on_progress:
                    self.on_progress(self.counts)
        return {j.key: self.memo[j.key] for j in jobs if j.gather}

    def background(self, key: str, fn: Callable, *args):
        """A job whose result is wanted later (the direct-DEM twin): run lazily, here, on ``result()``."""
        return _Lazy(fn, args, key)

    def release(self, keep=()) -> None:
        """Forget results (called when a load step is committed), but those of ``keep``."""
        keep = set(keep)
        self.memo = {k: v for k, v in self.memo.items() if k in keep}

    def cancel(self) -> None:
        pass


class _Lazy:
    def __init__(self, fn, args, key):
        self.fn, self.args, self.key, self._done, self._res = fn, args, key, False, None

    def result(self):
        if not self._done:
            self._res, self._done = self.fn(*self.args, self.key), True
        return self._res

    def cancel(self):
        pass


# seconds between the driver's stop checks while it waits for its tasks
STOP_POLL_S = 0.5


def _unwanted_by_others(dask_scheduler=None, keys=(), client=None):
    """The keys no client but ``client`` wants (forgotten ones included): safe to stop."""
    out = []
    for k in keys:
        ts = dask_scheduler.tasks.get(k)
        if ts is None or all(cs.client_key == client for cs in ts.who_wants):
            out.append(k)
    return out


def _suspicious(dask_scheduler=None, keys=()):
    tasks = dask_scheduler.tasks
    return sum(int(tasks[k].suspicious) for k in keys if k in tasks)


class DaskExecutor:
    """Submits jobs to a ``distributed.Client`` it is handed (and never creates).

    All jobs of a batch are submitted at once, dependencies as futures, so the cluster works on
    every Gauss point together; results are gathered by key. A job whose worker died is
    rescheduled by dask itself; a job that ends in ``KilledWorker`` (or a lost connection) is
    resubmitted under a new key up to ``retries`` times.
    """

    def __init__(
        self, client, retries: int = 3, timeline: bool = False, batched: bool = True, direct: bool | None = None
    ):
        self.client = client
        # ``batched``: a batch's jobs go to the scheduler as one graph per priority; False: one
        # ``submit`` per job (the same tasks and results; kept for the farm benchmark's comparison)
        self.batched = bool(batched) and _Task is not None
        # results fetched from the workers directly, not relayed by the scheduler (a third of the
        # driver's CPU per result): on a cluster this process started, whose workers it can
        # reach; on a scheduler given by address, dask's default (its workers may sit on a
        # network only the scheduler sees)
        self.direct = (getattr(client, "cluster", None) is not None) if direct is None else bool(direct)
        self.retries = int(retries)
        self.futures: dict[str, Any] = {}
        self.jobs: dict[str, Job] = {}  # job of every held future (a lost chain is resubmitted from it)
        # with ``timeline``: (submitted, gathered, [(key, (pid, start, end))]) per run call, for
        # benchmarks of idle workers (off by default: it grows with the run)
        self.timeline = bool(timeline)
        self.batches: list = []
        self.last_new: list[str] = []
        self.counts = Counts()
        self.on_progress: Callable[[Counts], None] | None = None
        self.should_stop: Callable[[], None] | None = None  # raises to stop (the driver's check)

    def _submit(self, job: Job, key: str):
        args = tuple(self.futures[a.key] if isinstance(a, Dep) else a for a in job.args)
        fut = self.client.submit(job.fn, *args, job.key, key=key, pure=False, priority=job.priority)
        if self.on_progress and job.counted:
            fut.add_done_callback(lambda f: self._done())
        return fut

    def _submit_batch(self, jobs: list[Job]) -> None:
        """Submits a batch's new jobs, one graph per priority, dependencies (on jobs of this batch
        or on held futures of earlier ones) as references; the futures in ``self.futures``.

        One graph message per priority instead of one per task: the client's and the scheduler's
        CPU per task goes down by a quarter to a third (docs/farm_overhead.md), and on a machine with
        no spare core that CPU is taken from the DEM work. Without dask's task spec (older dask),
        one ``submit`` per job."""
        if not jobs:
            return
        if not self.batched:
            for job in jobs:
                self.futures[job.key] = self._submit(job, job.key)
            return
        by_priority: dict[int, list[Job]] = {}
        for job in jobs:
            by_priority.setdefault(job.priority, []).append(job)
        # a job depends only on jobs before it in the batch (or on earlier batches), and the
        # lower priorities never feed the higher ones' graphs: base runs (1) come first in the
        # graph order too, then the tangent runs (0) that take them
        for prio in sorted(by_priority, reverse=True):
            group = by_priority[prio]
            dsk = {}
            for job in group:
                args = [self._ref(a, dsk) if isinstance(a, Dep) else _parse_input(a) for a in job.args]
                dsk[job.key] = _Task(job.key, job.fn, *args, job.key)
            keys = [j.key for j in group]
            # a token of our own: the graph's content need not be hashed (keys are unique already)
            expr = _LLGExpr(dsk, _determ_token=uuid.uuid4().hex)
            futs = self.client.get(expr, keys, sync=False, priority=prio, fifo_timeout=0)
            for job, fut in zip(group, futs):
                self.futures[job.key] = fut
                if self.on_progress and job.counted:
                    fut.add_done_callback(lambda f: self._done())

    def _ref(self, dep: Dep, dsk: dict):
        """A dependency: on a job of the graph being built, or on a held future."""
        if dep.key in dsk:
            return _TaskRef(dep.key)
        try:
            return self.futures[dep.key]
        except KeyError:
            raise RuntimeError(
                f"job depends on {dep.key}, which is neither held nor submitted before it "
                "(a dependency of lower priority in the same batch?)"
            ) from None

    def _done(self):
        self.counts.done += 1
        if self.on_progress:
            try:
                self.on_progress(self.counts)
            except Exception:  # progress display must never break a run
                log.debug("progress callback failed", exc_info=True)

    def run(self, jobs: list[Job]) -> dict[str, Any]:
        """The results of the jobs to gather, by key (see :meth:`_run`); :class:`SchedulerLost`
        if the client lost its scheduler meanwhile."""
        try:
            return self._run(jobs)
        except Exception as exc:
            if scheduler_lost(self.client, exc):
                raise SchedulerLost(str(exc)) from exc
            raise

    def _run(self, jobs: list[Job]) -> dict[str, Any]:
        from distributed import KilledWorker
        from distributed import wait as dask_wait

        from worker.cancel import Cancelled as TaskCancelled

        status = client_status(self.client)
        if status != "running":  # work submitted now would wait for the reconnection, or its end
            raise SchedulerLost(f"the dask client is {status}: its scheduler connection is lost")
        new = []
        self.last_new = []
        t_submit = time.time()
        batch_keys: set[str] = set()
        for job in jobs:
            if job.key in self.futures or job.key in batch_keys:
                self.counts.deduplicated += job.counted
                continue
            batch_keys.add(job.key)
            self.jobs[job.key] = job
            new.append(job)
            if job.counted:
                self.counts.submitted += 1
                self.last_new.append(job.key)
        self._submit_batch(new)
        # the results wanted, fetched while the others still run: each gather takes the results
        # finished since the last one (one transfer per worker, not one round trip per task), so
        # the call ends soon after its last task instead of after one gather of all of them
        # (80 results: 0.1-0.3 s on a slow host). A task lost with its worker is resubmitted,
        # with the chain of lost results it depends on, and the next round fetches what is
        # still missing.
        want = list(dict.fromkeys(j.key for j in jobs if j.gather))
        out = {}
        attempts: dict[str, int] = {}
        while want:
            key_of = {self.futures[k].key: k for k in want}
            remaining = [self.futures[k] for k in want]
            while remaining:
                # the driver's stop check (a cancel, a shutdown) runs while the tasks do: it
                # raises, and the caller cancels the tasks (self.cancel)
                if self.should_stop is not None:
                    self.should_stop()
                try:
                    dask_wait(remaining, timeout=STOP_POLL_S, return_when="FIRST_COMPLETED")
                except TimeoutError:
                    continue
                ok = [f for f in remaining if f.status == "finished"]
                remaining = [f for f in remaining if not f.done()]
                if not ok:
                    continue
                try:
                    out.update(zip((key_of[f.key] for f in ok), self.client.gather(ok, direct=self.direct or None)))
                except (KilledWorker, OSError):  # a holder died after its task finished
                    log.warning("results lost during the gather: fetching them again")
            lost = [k for k in want if k not in out]
            for k in lost:
                try:
                    self.futures[k].result()  # raises the task's own error
                except (KilledWorker, OSError, TaskCancelled) as exc:
                    if scheduler_lost(self.client, exc):
                        raise  # not this task's loss: every future went with the scheduler
                    # TaskCancelled: the execution dask handed this run was another run's,
                    # cancelled under it (the same content key, submitted again at once)
                    attempts[k] = attempts.get(k, 0) + 1
                    if attempts[k] > self.retries:
                        raise
                    log.warning("task %s lost (%s): resubmitting (%d/%d)", k, exc, attempts[k], self.retries)
                    self.counts.retried += 1
                    self._resubmit_chain(k, attempts[k])
            want = lost
        if self.timeline:
            spans = []
            for k, r in out.items():
                if isinstance(r, dict):
                    spans += [(k, r["span"])] if "span" in r else []
                    # a base result's small part rides in its variation / condensed result
                    base = r.get("base")
                    spans += [(f"{k}:base", base["span"])] if isinstance(base, dict) and "span" in base else []
            self.batches.append((t_submit, time.time(), spans))
        # tasks rescheduled by dask after their worker died ("suspicious" on the scheduler)
        try:
            self.counts.retried += int(
                self.client.run_on_scheduler(_suspicious, keys=[j.key for j in new if j.counted])
            )
        except Exception:  # counting must never break a run
            log.debug("could not read task retries from the scheduler", exc_info=True)
        return out

    def _resubmit_chain(self, key: str, attempt: int) -> None:
        job = self.jobs[key]
        for a in job.args:
            if isinstance(a, Dep) and self.futures[a.key].status == "error":
                self._resubmit_chain(a.key, attempt)
        self.futures[key] = self._submit(job, f"{key}-retry{attempt}")

    def background(self, key: str, fn: Callable, *args):
        return self.client.submit(fn, *args, key, key=key, pure=False)

    def release(self, keep=()) -> None:
        """Release the futures (called when a load step is committed), but those of ``keep``:
        their results stay in the workers' memory for the next step (dask recomputes them from
        their lineage if a worker holding one dies)."""
        keep = set(keep)
        for k, f in self.futures.items():
            if k not in keep:
                f.release()
        self.futures = {k: f for k, f in self.futures.items() if k in keep}
        self.jobs = {k: j for k, j in self.jobs.items() if k in keep}

    def cancel(self) -> None:
        """Drop the run's tasks: their futures are released, not ``client.cancel``-ed. Task keys
        are content addresses, so another run of the same scene on this client may hold the
        same keys, and ``client.cancel`` would cancel them under it (its results come back as
        FutureCancelledError), as it would for a run submitting a cancelled run's keys again at
        once. Released, a task no other run holds is forgotten by the scheduler before it
        starts; one already running, that no other run of this client and no other client
        wants, is stopped inside its DEM time loop (:mod:`worker.cancel`: the flag its compiled
        loop checks every ``check_every`` steps, set on every worker by ``client.run``)."""
        keys = [str(k) for k in self.futures]
        self.release()
        mine = [k for k in keys if self.client.refcount.get(k, 0) == 0]
        if not mine:
            return
        try:
            stop = self.client.run_on_scheduler(_unwanted_by_others, keys=mine, client=self.client.id)
            if stop:
                from worker.cancel import cancel_keys

                self.client.run(cancel_keys, stop)
        except Exception:  # a cancellation must never break the caller: the tasks then just end
            log.debug("could not stop the running tasks", exc_info=True)
