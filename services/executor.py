"""Where Gauss-point tasks run: in-process (serial) or on a dask cluster the caller hands over.

Both run the same task functions on the same arguments, so a farmed run and a serial one give
the same bits. A job is ``Job(key, fn, args)`` where ``args`` may hold ``Dep(key)`` placeholders
for the results of other jobs of the same batch. Keys already known (earlier in the batch or in
an earlier iteration of the same load step) are not run again: they count as deduplicated.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Any, Callable

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Dep:
    key: str


@dataclass(frozen=True)
class Job:
    key: str
    fn: Callable
    args: tuple
    priority: int = 0   # higher runs first among ready tasks (dask); the serial order is the batch order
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

    def __init__(self, client, retries: int = 3, timeline: bool = False):
        self.client = client
        self.retries = int(retries)
        self.futures: dict[str, Any] = {}
        self.jobs: dict[str, Job] = {}   # job of every held future (a lost chain is resubmitted from it)
        # with ``timeline``: (submitted, gathered, [(key, (pid, start, end))]) per run call, for
        # benchmarks of idle workers (off by default: it grows with the run)
        self.timeline = bool(timeline)
        self.batches: list = []
        self.last_new: list[str] = []
        self.counts = Counts()
        self.on_progress: Callable[[Counts], None] | None = None

    def _submit(self, job: Job, key: str):
        args = tuple(self.futures[a.key] if isinstance(a, Dep) else a for a in job.args)
        fut = self.client.submit(job.fn, *args, job.key, key=key, pure=False, priority=job.priority)
        if self.on_progress and job.counted:
            fut.add_done_callback(lambda f: self._done())
        return fut

    def _done(self):
        self.counts.done += 1
        if self.on_progress:
            try:
                self.on_progress(self.counts)
            except Exception:  # progress display must never break a run
                log.debug("progress callback failed", exc_info=True)

    def run(self, jobs: list[Job]) -> dict[str, Any]:
        from distributed import KilledWorker, wait

        new = []
        self.last_new = []
        t_submit = time.time()
        for job in jobs:
            if job.key in self.futures:
                self.counts.deduplicated += job.counted
                continue
            self.futures[job.key] = self._submit(job, job.key)
            self.jobs[job.key] = job
            new.append(job)
            if job.counted:
                self.counts.submitted += 1
                self.last_new.append(job.key)
        # the results wanted, fetched in one gather per round (one transfer per worker, not one
        # round trip per task); a task lost with its worker is resubmitted, with the chain of
        # lost results it depends on, and the next round fetches what is still missing
        want = list(dict.fromkeys(j.key for j in jobs if j.gather))
        out = {}
        attempts: dict[str, int] = {}
        while want:
            futs = [self.futures[k] for k in want]
            wait(futs)
            ok = [k for k, f in zip(want, futs) if f.status == "finished"]
            if ok:
                try:
                    out.update(zip(ok, self.client.gather([self.futures[k] for k in ok])))
                except (KilledWorker, OSError):   # a holder died after its task finished
                    log.warning("results lost during the gather: fetching them one by one")
            lost = [k for k in want if k not in out]
            for k in lost:
                try:
                    self.futures[k].result()   # raises the task's own error
                except (KilledWorker, OSError) as exc:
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
            self.counts.retried += int(self.client.run_on_scheduler(_suspicious, keys=[j.key for j in new if j.counted]))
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
        if self.futures:
            self.client.cancel(list(self.futures.values()))
        self.release()
