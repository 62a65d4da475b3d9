"""The run manager: queues FE2 runs, executes a bounded number at once, survives restarts.

Implements :class:`services.protocol.RunManagerProtocol` on a run store and an optional dask
client it is handed (None: tasks run in the manager's own threads, serially per run).

Restarts: every run lives in the store (spec, status, histories, checkpoints). On start the
manager lists the store and takes over the runs that were ``queued`` or ``running`` and whose
lock is free or stale (no heartbeat for ``lock_timeout`` seconds): a run that was running
resumes from its last checkpoint. A manager holds the lock of each run it drives and renews its
heartbeat, so two services on one store never drive the same run.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import threading
import time
import uuid
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from . import fe2
from . import limits as limits_mod
from .executor import DaskExecutor, SerialExecutor, client_status, lost_scheduler
from .protocol import RunConflict, RunInfo, UnknownRun, check_page, order_key
from .store import RunStore

log = logging.getLogger(__name__)

# the work bounds every submitted scene is checked against (services.limits, one table)
DEFAULT_LIMITS = dict(limits_mod.DEFAULTS)


class _Interrupted(fe2.Stopped):
    """The manager is shutting down: the run stays resumable."""


# seconds between the driver's reads of a cancel stored by another service
CANCEL_POLL_S = 1.0
# seconds a take-over waits for a run's write lock; held longer, a driver is inside a write of
# the run (or paused there): the run is not free
TAKE_OVER_WAIT_S = 0.5
# seconds between a waiting run's looks for a scheduler that was lost (a restart, a network cut)
SCHEDULER_POLL_S = 1.0


class RunManager:
    """Queue and execute runs.

    Parameters
    ----------
    client : distributed.Client or None
        Cluster to farm tasks to (never created here); None runs tasks in-process.
    store_url : str
        Run store (directory or fsspec URL).
    max_concurrent : int
        Runs executed at once (>= 1).
    limits : dict, optional
        ``max_discs``, ``max_elements``, ``max_steps`` checked on submit.
    resume : bool
        Take over queued/running runs found in the store on start.
    lock_timeout : float
        Seconds without heartbeat after which another manager's lock is stale.
    """

    def __init__(
        self,
        client,
        store_url: str,
        max_concurrent: int = 2,
        limits: dict | None = None,
        resume: bool = True,
        lock_timeout: float = 15.0,
        heartbeat: float = 2.0,
    ):
        if max_concurrent < 1:
            raise ValueError(f"max_concurrent must be >= 1, got {max_concurrent}")
        self.client = client
        # the scheduler's address, for a new client if the one handed over gives up reconnecting
        self._address = getattr(getattr(client, "scheduler", None), "address", None) if client is not None else None
        self._client_lock = threading.Lock()
        self._made_client = None  # a client this manager made (closed by close())
        self.store = RunStore(store_url)
        self.limits = {**DEFAULT_LIMITS, **(limits or {})}
        self.owner = uuid.uuid4().hex
        self.lock_timeout = float(lock_timeout)
        self._pool = ThreadPoolExecutor(max_workers=max_concurrent, thread_name_prefix="rvefarm-run")
        self._lock = threading.Lock()
        self._progress: dict[str, fe2.Progress] = {}
        self._cancel: set[str] = set()
        self._lost: set[str] = set()  # runs whose lock another manager holds now
        self._epochs: dict[str, int] = {}  # the lock epoch of each run this manager drives
        self._lock_io = threading.Lock()  # a lock's renewal and its release, one at a time
        self._driving: set[str] = set()
        self._queued: set[str] = set()
        self._closing = False
        self._hb_period = float(heartbeat)
        self._resume = bool(resume)
        self._hb = threading.Thread(target=self._heartbeat, daemon=True, name="rvefarm-heartbeat")
        self._hb.start()
        if resume:
            self._take_over()

    # ------------------------------------------------------------------ locking
    def _lock_free(self, run_id: str) -> bool:
        lk = self.store.run_lock(run_id)
        return (
            not lk.get("owner")
            or lk.get("owner") == self.owner
            or time.time() - float(lk.get("heartbeat", 0)) > self.lock_timeout
        )

    def _acquire(self, run_id: str) -> bool:
        """Take the run's lock with the next epoch (fencing: a driver of an earlier epoch, this
        manager's or another's, finds the lock changed at its next write and stops)."""
        try:
            # inside the run's write lock: a driver paused inside a write of the run (holding it)
            # holds the take-over off until it goes on; its next write then sees the new epoch
            with self.store.write_lock(run_id, timeout=TAKE_OVER_WAIT_S):
                if not self._lock_free(run_id):
                    return False
                epoch = int(self.store.run_lock(run_id).get("epoch", 0)) + 1
                self.store.set_run_lock(run_id, self.owner, epoch, time.time())
        except TimeoutError:
            return False
        time.sleep(0.05)  # a remote store has no write lock: a racing manager's lock write shows here
        lk = self.store.run_lock(run_id)
        if lk.get("owner") != self.owner or lk.get("epoch") != epoch:
            return False
        with self._lock:
            self._epochs[run_id] = epoch
        return True

    def _owns(self, run_id: str) -> bool:
        """The run's lock is still this drive's (owner and epoch); a run found lost is marked so."""
        lk = self.store.run_lock(run_id)
        with self._lock:
            epoch = self._epochs.get(run_id)
        if lk.get("owner") == self.owner and epoch is not None and lk.get("epoch") == epoch:
            return True
        with self._lock:
            self._lost.add(run_id)
        return False

    def _release(self, run_id: str) -> None:
        with self._lock_io:  # not between the heartbeat's check and its renewal
            with self._lock:
                epoch = self._epochs.pop(run_id, None)
            try:
                with self.store.write_lock(run_id):
                    lk = self.store.run_lock(run_id)
                    if lk.get("owner") == self.owner and lk.get("epoch") == epoch:
                        self.store.set_run_lock(run_id, None, epoch, 0.0)
            except (KeyError, TimeoutError):
                pass  # no such run any more, or its lock held elsewhere: it goes stale by itself

    def _heartbeat(self) -> None:
        last_scan = time.time()
        while not self._closing:
            if self._resume and time.time() - last_scan > self.lock_timeout / 2:
                last_scan = time.time()
                try:  # a crashed service's runs: their locks go stale, take them over
                    self._take_over()
                except Exception:
                    log.debug("take-over scan failed", exc_info=True)
            with self._lock:
                runs = list(self._driving)
            for rid in runs:
                try:
                    # renew only our own lock: a run another manager took over (this one was
                    # paused past lock_timeout) is lost, and its driver stops at its next check
                    with self._lock_io:  # a release waits: it must not be renewed after it
                        with self._lock:
                            epoch = self._epochs.get(rid)
                        if epoch is None:
                            continue  # not locked yet, or released
                        with self.store.write_lock(rid, timeout=self._hb_period):
                            if not self._owns(rid):
                                lk = self.store.run_lock(rid)
                                log.warning("run %s was taken over by %s: stopping", rid, lk.get("owner"))
                                continue
                            self.store.set_run_lock(rid, self.owner, epoch, time.time())
                except Exception:  # the store may be briefly unavailable; the next beat retries
                    log.debug("heartbeat failed for %s", rid, exc_info=True)
            time.sleep(self._hb_period)

    def _claim(self, run_id: str) -> bool:
        """Mark a run as this manager's (queued here) unless it is queued or driven here already:
        a run is in one of the two sets from its submit or take-over to the end of its drive, so
        the take-over scan never queues this manager's own run a second time."""
        with self._lock:
            if run_id in self._queued or run_id in self._driving:
                return False
            self._queued.add(run_id)
            return True

    def _unclaim(self, run_id: str) -> None:
        with self._lock:
            self._queued.discard(run_id)

    def _take_over(self) -> None:
        for rid in self.store.run_ids():
            if not self._claim(rid):
                continue
            queued = False
            try:
                a = self.store.run_attrs(rid)
                live = a.get("status") in ("queued", "running")
                if live and a.get("cancel_requested") and self._lock_free(rid):
                    log.info("run %s was cancelled while nobody drove it", rid)
                    self.store.update_run(rid, status="cancelled")
                elif live and self._lock_free(rid):
                    log.info("run %s was %s: taking it over", rid, a.get("status"))
                    self._enqueue(rid, resume=a.get("status") == "running" or "samples" in a)
                    queued = True
            finally:
                if not queued:
                    self._unclaim(rid)

    # ------------------------------------------------------------------ protocol
    def submit(self, spec: dict) -> str:
        if self._closing:
            raise RuntimeError("the run manager is shutting down")
        sp = fe2.validate(spec, self.limits)
        run_id = fe2.new_run_id(sp.name)
        self._claim(run_id)  # before the store has it: a take-over scan must not queue it too
        try:
            self.store.create_run(
                run_id,
                sp.model_dump(mode="json", by_alias=True),
                {"name": sp.name, "scene": sp.scene, "steps": sp.loading.steps},
            )
            self._enqueue(run_id, resume=False)
        except BaseException:
            self._unclaim(run_id)
            raise
        return run_id

    def _enqueue(self, run_id: str, resume: bool) -> None:
        a = self.store.run_attrs(run_id)
        with self._lock:
            self._queued.add(run_id)
            self._progress[run_id] = fe2.Progress(
                step=max(int(a.get("step", 0)), 0),
                steps=int(a.get("steps", 0)),
                load_factor=float(a.get("load_factor", 0.0)),
                strain=float(a.get("strain", 0.0)),
                cutbacks=int(a.get("cutbacks", 0)),
            )
        self._pool.submit(self._execute, run_id, resume)

    def _execute(self, run_id: str, resume: bool) -> None:
        with self._lock:  # from queued to driving in one move (see _claim)
            self._queued.discard(run_id)
            self._driving.add(run_id)
        go = False
        try:
            go = self._begin(run_id)
        finally:
            if not go:
                with self._lock:
                    self._driving.discard(run_id)
        if go:
            self._drive(run_id, resume)

    def _begin(self, run_id: str) -> bool:
        """Whether this manager drives the run now (its lock taken); a cancelled one is recorded."""
        if run_id in self._cancel or self.store.run_attrs(run_id).get("cancel_requested"):
            self.store.update_run(run_id, status="cancelled")
            return False
        if self._closing:
            return False
        if not self._acquire(run_id):
            log.info("run %s is driven by another manager", run_id)
            return False
        if self.store.run_attrs(run_id).get("status") not in ("queued", "running"):
            self._release(run_id)  # another manager finished it meanwhile
            return False
        return True

    def _drive(self, run_id: str, resume: bool) -> None:
        try:
            # a lost scheduler ends one drive without a verdict: once a scheduler answers again,
            # the run goes on from its last checkpoint (same bits), its lock held all along
            while not self._drive_once(run_id, resume):
                resume = True
        finally:
            with self._lock:
                self._driving.discard(run_id)
                # per-run state is freed when the run ends (its status and histories are in the store)
                self._progress.pop(run_id, None)
                self._cancel.discard(run_id)
                self._lost.discard(run_id)
            self.store.forget_run(run_id)
            self._release(run_id)

    def _drive_once(self, run_id: str, resume: bool) -> bool:
        """One drive of the run; False if the scheduler was lost and came back (drive again)."""
        client = self.client
        executor = DaskExecutor(client) if client is not None else SerialExecutor()

        def progress(p: fe2.Progress) -> None:
            with self._lock:
                self._progress[run_id] = dataclasses.replace(p, tasks=dict(p.tasks))

        polled = {"t": time.monotonic()}

        def should_stop() -> bool:
            if self._closing:
                raise _Interrupted(run_id)
            if run_id in self._lost:
                raise fe2.Lost(run_id)
            if run_id in self._cancel:
                return True
            # a cancel sent to another service sharing the store is stored with the run
            if time.monotonic() - polled["t"] > CANCEL_POLL_S:
                polled["t"] = time.monotonic()
                if self.store.run_attrs(run_id).get("cancel_requested"):
                    with self._lock:
                        self._cancel.add(run_id)
                    return True
            return False

        try:
            has_cp = self.store.run_attrs(run_id).get("checkpoint") is not None
            fe2.run_scene(
                None if (resume and has_cp) else fe2.parse_scene(self.store.spec(run_id)),
                self.store,
                run_id,
                executor=executor,
                resume=resume and has_cp,
                progress=progress,
                should_stop=should_stop,
                fence=fe2.Fence(
                    self._epochs[run_id], lambda: self._owns(run_id), lambda: self.store.write_lock(run_id)
                ),
            )
        except fe2.Cancelled:
            log.info("run %s cancelled", run_id)  # recorded by the driver, in whichever phase
        except _Interrupted:
            self._leave_resumable(run_id)
        except fe2.Lost:
            log.warning("run %s: another service holds its lock now; this one stopped without writing", run_id)
        except Exception as exc:
            if lost_scheduler(executor, exc):
                log.warning("run %s: the dask scheduler was lost (%s); waiting for it to resume the run", run_id, exc)
                self.store.forget_run(run_id)  # the next drive reads the run afresh
                return self._await_scheduler(run_id)
            log.exception("run %s failed", run_id)
            # a failure in any phase (a sample's preparation, the store, the solver) is recorded
            # with its reason, so that no take-over scan queues the run again by itself
            try:
                if self.store.run_attrs(run_id).get("status") in ("queued", "running"):
                    self._write_if_owned(run_id, status="failed", error=f"{type(exc).__name__}: {exc}")
            except Exception:
                log.exception("run %s: its failure could not be recorded", run_id)
        return True

    def _write_if_owned(self, run_id: str, **attrs) -> bool:
        """Run attributes written if the run is still this manager's (checked inside the run's
        write lock, as a driver's writes are); whether they were."""
        try:
            with self.store.write_lock(run_id):
                if not self._owns(run_id):
                    return False
                self.store.update_run(run_id, **attrs)
                return True
        except TimeoutError:
            return False

    def _leave_resumable(self, run_id: str) -> None:
        self._write_if_owned(run_id, status="running", error=None)  # resumable by the next manager

    def _await_scheduler(self, run_id: str) -> bool:
        """After the scheduler was lost under a drive: False once a scheduler answers at its
        address again (the run is driven again, from its checkpoint); True if the run ends here
        meanwhile: cancelled (recorded), taken by another service, or this one shutting down
        (left resumable). The run's lock is renewed all the while (it stays in ``_driving``)."""
        while True:
            if self._closing:
                self._leave_resumable(run_id)
                return True
            if run_id in self._lost or not self._owns(run_id):
                return True
            if run_id in self._cancel or self.store.run_attrs(run_id).get("cancel_requested"):
                log.info("run %s cancelled while the scheduler was away", run_id)
                self._write_if_owned(run_id, status="cancelled")
                return True
            if self._client_ready():
                log.warning("run %s: the dask scheduler answers again: resuming the run", run_id)
                return False
            time.sleep(SCHEDULER_POLL_S)

    def _client_ready(self) -> bool:
        """Whether the client is connected to a scheduler. dask's client reconnects by itself
        for its connect timeout and then closes; a closed one is replaced by a new client to the
        same address (one attempt per call)."""
        with self._client_lock:
            status = client_status(self.client)
            if status == "running":
                return True
            if status != "closed" or not self._address:
                return False  # still reconnecting
            from distributed import Client

            try:
                client = Client(self._address, timeout=f"{SCHEDULER_POLL_S * 4}s")
            except OSError:
                return False
            if self._made_client is not None:
                self._made_client.close()
            self.client = self._made_client = client
            log.warning("a new dask client for the scheduler at %s", self._address)
            return True

    def list_runs(self) -> list[RunInfo]:
        return self.runs_page()[0]

    def runs_page(
        self, status: tuple[str, ...] = (), order: str = "id", offset: int = 0, limit: int | None = None
    ) -> tuple[list[RunInfo], int]:
        """See :meth:`services.protocol.RunManagerProtocol.runs_page`. Only the page's runs are
        made into :class:`RunInfo`; a filter or an order by time reads every run's attributes
        (the metadata file of each, on a local store)."""
        check_page(status, order, offset, limit)
        end = None if limit is None else offset + limit
        ids = self.store.run_ids()  # sorted by id
        if not status and order == "id":
            return [self._info(r, self._attrs(r)) for r in ids[offset:end]], len(ids)
        attrs = {r: self._attrs(r) for r in ids}
        kept = [r for r in ids if not status or str(attrs[r].get("status", "queued")) in status]
        if order != "id":
            kept.sort(key=lambda r: order_key(order, r, float(attrs[r].get("created", 0.0))))
        return [self._info(r, attrs[r]) for r in kept[offset:end]], len(kept)

    def _attrs(self, run_id: str) -> dict:
        try:
            return self.store.run_attrs(run_id)
        except KeyError:
            raise UnknownRun(run_id) from None

    def get(self, run_id: str) -> RunInfo:
        return self._info(run_id, self._attrs(run_id))

    def _info(self, run_id: str, a: dict) -> RunInfo:
        """A run's status and progress from its attributes and, while it runs here, its live progress."""
        with self._lock:
            p = self._progress.get(run_id)
        tasks = a.get("tasks", {}) or {}
        live = p is not None and a.get("status") == "running"
        return RunInfo(
            id=run_id,
            name=str(a.get("name", "")),
            scene=str(a.get("scene", "")),
            status=str(a.get("status", "queued")),
            step=int(p.step if live else max(int(a.get("step", 0)), 0)),
            steps=int(a.get("steps", 0)),
            newton_iteration=int(p.newton_iteration if live else 0),
            load_factor=float(p.load_factor if live else a.get("load_factor", 0.0)),
            strain=float(p.strain if live else a.get("strain", 0.0)),
            cutbacks=int(p.cutbacks if live else a.get("cutbacks", 0)),
            eta_s=p.eta_s if live else None,
            tasks_done=int(p.tasks.get("done", 0) if live else tasks.get("submitted", 0)),
            tasks_submitted=int(p.tasks.get("submitted", 0) if live else tasks.get("submitted", 0)),
            tasks_deduplicated=int(tasks.get("deduplicated", 0)),
            tasks_retried=int(tasks.get("retried", 0)),
            created=float(a.get("created", 0.0)),
            updated=float(a.get("updated", 0.0)),
            wall_time_s=float(a.get("wall_time_s", 0.0)),
            error=a.get("error"),
            timings={
                "wall_time_s": float(a.get("wall_time_s", 0.0)),
                # a finished run's wait for its last store writes (the ordered writer's queue)
                **({"final_flush_s": float(a["final_flush_s"])} if "final_flush_s" in a else {}),
            },
            noise=a.get("noise"),
            accepted_at_noise=int(a.get("accepted_at_noise", 0)),
            checkpoint_step=None if a.get("checkpoint") is None else int(a["checkpoint"]),
        )

    def detq(self, run_id: str) -> dict:
        self.get(run_id)
        return fe2.detq_history(self.store, run_id) or {
            "load": [],
            "steps": [],
            "min": [],
            "angle": [],
            "unstable": [],
            "noise_band": [],
        }

    def curves(self, run_id: str) -> dict:
        self.get(run_id)
        s = self.store
        out = {}
        for name in ("load", "E", "sigma", "p", "q", "E_v", "reaction", "displacement"):
            h = s.history(run_id, name)
            out[name] = [] if h is None else np.nan_to_num(h, nan=0.0).tolist()
        tw = s.run_attrs(run_id).get("twin")
        return {"curves": out, "twin": json.loads(tw)["curves"] if tw else None}

    def fields(self, run_id: str, step: int | None = None) -> dict:
        """One committed step's fields on the mesh (:func:`services.dataset.fields_at`)."""
        from .dataset import fields_at

        self.get(run_id)
        return fields_at(self.store, run_id, step)

    def cell(self, run_id: str, gauss_point: int, step: int | None = None, cell: int = 0) -> dict:
        """A Gauss point's DEM cell at the latest checkpoint at or before ``step`` (default the
        last), as lists: the discs (``x``, ``radius``), the periodic cell ``h`` and the touching
        contacts (``a``, ``b``, ``fn``, ``ft``). ValueError for a point, cell or step out of range."""
        from .export import cell_data

        self.get(run_id)
        c = cell_data(self.store, run_id, gauss_point, step, cell, at_or_before=True)
        keep = ("x", "radius", "h", "a", "b", "fn", "ft")
        return {**{k: c[k] for k in ("step", "gauss_point", "cell")}, **{k: c[k].tolist() for k in keep}}

    def result(self, run_id: str) -> dict | None:
        self.get(run_id)
        r = self.store.run_attrs(run_id).get("result")
        return json.loads(r) if r else None

    def cancel(self, run_id: str) -> RunInfo:
        info = self.get(run_id)
        if info.status in ("queued", "running"):
            with self._lock:  # a driver that begins after this sees the cancel (see _begin)
                self._cancel.add(run_id)
                driven_here = run_id in self._driving
            # stored with the run: the service driving it, whichever it is, honours it
            self.store.update_run(run_id, cancel_requested=True)
            # a queued run nobody drives yet is cancelled now; a driver that has begun records the
            # cancel itself as it stops (written here too, the run would read "cancelled" and then
            # "running" again until the driver's next check)
            if info.status == "queued" and not driven_here:
                self.store.update_run(run_id, status="cancelled")
        return self.get(run_id)

    def resume(self, run_id: str, solver: dict | None = None) -> RunInfo:
        """Queue a failed or cancelled run again, from its last checkpoint, with ``solver``
        options changed for the steps after it (:func:`services.fe2.change_solver`).

        Raises
        ------
        UnknownRun
            No such run.
        RunConflict
            The run is queued, running or finished.
        ValueError
            A solver option that cannot change, or a value out of its bounds (nothing is changed).
        RuntimeError
            The manager is shutting down.
        """
        if self._closing:
            raise RuntimeError("the run manager is shutting down")
        info = self.get(run_id)
        if info.status in ("queued", "running"):
            raise RunConflict(f"run {run_id!r} is {info.status}: it resumes by itself")
        if info.status == "finished":
            raise RunConflict(f"run {run_id!r} has finished: nothing to resume")
        # the driver thread writes the final status and then lets go of the run: give it that moment
        deadline = time.time() + 5.0
        while True:
            with self._lock:
                busy = run_id in self._queued or run_id in self._driving
                if not busy:
                    self._cancel.discard(run_id)
                    break
            if time.time() > deadline:
                raise RunConflict(f"run {run_id!r} is still stopping: try again")
            time.sleep(0.02)
        if solver:
            fe2.change_solver(self.store, run_id, solver)
        self.store.update_run(run_id, status="queued", error=None, cancel_requested=False)
        self._enqueue(run_id, resume=True)
        return self.get(run_id)

    def wait(self, run_id: str, timeout: float = 600.0) -> RunInfo:
        """Block until the run leaves queued/running (tests and scripts)."""
        t0 = time.time()
        while time.time() - t0 < timeout:
            info = self.get(run_id)
            if info.status not in ("queued", "running"):
                return info
            time.sleep(0.1)
        raise TimeoutError(f"run {run_id} still {self.get(run_id).status} after {timeout} s")

    def close(self, wait: bool = True) -> None:
        """Stop: running runs are interrupted and stay resumable; nothing is cancelled."""
        self._closing = True
        self._pool.shutdown(wait=wait, cancel_futures=True)
        if self._made_client is not None:
            self._made_client.close()
