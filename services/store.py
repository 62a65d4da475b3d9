"""The run store: zarr v3, a local directory by default, any fsspec URL accepted.

Layout (declared once, here)::

    <root>/
      states/                 attribute "prepared": preparation key -> prepared sample (reused)
      states/<sha256>/        one committed RVE state (or prepared sample): the dict of typed
                              numeric arrays; attribute "complete" written last, so a state a
                              killed worker half wrote is never read (it is rewritten)
      runs/<run id>/          attributes: spec (JSON), status, progress, timings
        lock                  attributes owner, epoch, heartbeat: the driving service's lock,
                              apart from the run's attributes (a stale copy of those written by a
                              paused service cannot bring an old lock back)
        history/<name>        per committed step (first axis), single writer: the run driver
                              F, P (steps, ngp, 2, 2), D (steps, ngp, 2, 2, 2, 2), detq_min,
                              detq_angle, unstable (steps, ngp), load (steps,), newton_iter (steps,),
                              residual (steps, max_iter + 1) NaN padded, curves (JSON attribute)
        checkpoints/<step>/   solver state arrays + attributes; "complete" last; the run's
                              attribute "checkpoint" names the latest complete one
        states                attribute list of committed state keys per Gauss point at each
                              checkpoint

Nothing stored is ever unpickled: states are numeric arrays, everything else JSON attributes.
"""

from __future__ import annotations

import asyncio
import contextlib
import fcntl
import json
import logging
import os
import threading
import time
import uuid
from pathlib import Path
from typing import Any

import numpy as np
import zarr
from zarr.core.sync import sync as zsync
from zarr.errors import ContainsArrayError, ContainsGroupError

# the content hash of a state and of any stored arrays, and the arrays' layout: one piece each
# (worker.state)
from worker.state import ALLOWED_KINDS as _ALLOWED_KINDS
from worker.state import contiguous as _c
from worker.state import hash_arrays  # noqa: F401 - re-exported: services.store.hash_arrays

log = logging.getLogger(__name__)


class OrderedWriter:
    """Store writes run in order on one thread of their own, so that the caller goes on while
    zarr writes (an FE2 run's driver submits the next step's tasks while the last step's history
    rows and checkpoint are written: about 0.3-0.6 s per step on a slow host, during which the
    workers would otherwise wait).

    A write's error is raised by every later :meth:`submit` and :meth:`drain`, and the writes
    queued after a failed one do not run; :meth:`drain` waits for all pending writes. What is
    still pending when the process dies is lost like any unwritten step: a checkpoint is marked
    complete only after its arrays, and its history rows are submitted before it, so a resume
    finds the last complete one."""

    def __init__(self, name: str = "rvefarm-store", max_pending: int = 8):
        from concurrent.futures import ThreadPoolExecutor

        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix=name)
        self._pending: list = []
        self._error: BaseException | None = None
        # bounded: a driver faster than the store waits here instead of piling writes up (a
        # queue without bound let the saved progress lag the reported step by tens of steps,
        # and a cancel or the end of a run waited for the whole backlog)
        self.max_pending = int(max_pending)

    def submit(self, fn, *args, **kw) -> None:
        self._check()
        while len(self._pending) >= self.max_pending:
            self._pending[0].exception()  # waits for the oldest write
            self._check()
        self._pending.append(self._pool.submit(self._run, fn, args, kw))

    def _run(self, fn, args, kw):
        # after a failed write none of the later ones run: a later step's rows or checkpoint
        # must not land in the store without the failed one
        if self._error is not None:
            return None
        try:
            return fn(*args, **kw)
        except BaseException as exc:
            self._error = exc
            raise

    def _check(self) -> None:
        self._pending = [f for f in self._pending if not f.done()]
        if self._error is not None:
            raise self._error

    def drain(self) -> None:
        pending, self._pending = self._pending, []
        for f in pending:
            f.exception()  # waits
        if self._error is not None:
            raise self._error

    def close(self) -> None:
        try:
            self.drain()
        finally:
            self._pool.shutdown(wait=True)


def _rows(z) -> int:
    """Rows of a history array in use (the array may be longer: it grows by whole chunks)."""
    return int(z.attrs.get("rows", z.shape[0]))


def _chunks(shape):
    return tuple(max(1, s) for s in shape) if shape else ()


class RunStore:
    """A zarr group holding states, runs, histories and checkpoints.

    Parameters
    ----------
    url : str or path
        Local directory (created) or an fsspec URL (``s3://...``, ``file://...``, ``memory://...``).
    """

    def __init__(self, url: str | os.PathLike):
        self.url = str(url)
        self._rows: dict[tuple, int] = {}  # rows written per history array (cache of its "rows" attribute)
        self._hist: dict[tuple, Any] = {}  # (run, name) -> open AsyncArray of the run's writer
        self._hist_group: dict[str, Any] = {}  # run -> its open history AsyncGroup
        self._state_bytes: dict[str, int] = {}  # complete state key -> bytes on disk (final)
        self._run_bytes: dict[str, tuple] = {}  # ended run -> (its "updated" attribute, bytes on disk)
        is_url = "://" in self.url
        self._local = not is_url
        self._path = None if is_url else os.path.abspath(self.url)  # as zarr resolved it, at open
        if not is_url:
            path = Path(self.url)
            try:
                path.mkdir(parents=True, exist_ok=True)
                probe = path / f".probe-{uuid.uuid4().hex}"
                probe.write_bytes(b"")
                probe.unlink()
            except OSError as exc:
                raise ValueError(f"store: {self.url!r} is not a writable directory ({exc.strerror})") from None
        try:
            self.root = zarr.open_group(store=self.url, mode="a")
            for name in ("states", "runs"):
                if name not in self.root:
                    self.root.create_group(name)
        except (OSError, PermissionError) as exc:
            raise ValueError(f"store: cannot open {self.url!r} for writing: {exc}") from None

    # ------------------------------------------------------------------ states
    def put_state(self, d: dict[str, np.ndarray]) -> str:
        """Store a state's dict of arrays at its content address; returns the key (sha256).

        The arrays are packed by dtype into a few typed arrays (one per dtype: float64, int64,
        uint8...) with the layout (name, dtype, shape, offset) in the group's attributes, so a
        state is a handful of files, not one per field.
        """
        key = hash_arrays(d)
        path = f"states/{key}"
        stale = path in self.root  # present but not complete: a killed writer's leftover
        if stale and self.root[path].attrs.get("complete", False):
            return key
        packs: dict[str, list] = {}
        layout = []
        for name in sorted(d):
            a = _c(d[name])
            dt = a.dtype.str
            lst = packs.setdefault(dt, [])
            off = sum(x.size for x in lst)
            lst.append(a.reshape(-1))
            layout.append([name, dt, list(a.shape), int(off), int(a.size)])
        flats = {dt: (np.concatenate(parts) if parts else np.zeros(0, dtype=dt)) for dt, parts in packs.items()}

        async def write(stale: bool):
            # one round trip to zarr's I/O loop: the packs are written concurrently, then the
            # "complete" attribute, last. A group that exists without it (a killed writer's
            # leftover, or another writer of the same content still at work) is never deleted:
            # its packs are rewritten in place with the same bytes
            root = self.root._async_group
            g = await (root.require_group(path) if stale else root.create_group(path))
            await asyncio.gather(
                *(
                    g.create_array(
                        _pack_name(dt),
                        data=flat if flat.size else None,
                        shape=None if flat.size else flat.shape,
                        dtype=None if flat.size else flat.dtype,
                        chunks=_chunks(flat.shape),
                        # only floats are worth compressing (about 30 % of a packed state)
                        compressors="auto" if flat.dtype.kind == "f" else None,
                        overwrite=stale,
                    )
                    for dt, flat in flats.items()
                )
            )
            await g.update_attributes({"layout": layout, "complete": True})

        try:
            zsync(write(stale))
        except (ContainsGroupError, ContainsArrayError):  # another writer created it meanwhile
            if self.has_state(key):
                return key
            zsync(write(True))
        _STATE_CACHE.put(key, {k: np.array(v, copy=True) for k, v in d.items()})
        return key

    def has_state(self, key: str) -> bool:
        path = f"states/{key}"
        return path in self.root and bool(self.root[path].attrs.get("complete", False))

    def missing_states(self, keys) -> list[str]:
        """The keys, each once and in order, of the states that are not complete in the store."""
        return [k for k in dict.fromkeys(keys) if not self.has_state(k)]

    def get_state(self, key: str) -> dict[str, np.ndarray]:
        """The dict of arrays of a complete state; its hash is checked against the key.

        A small per-process cache (by content key, so never stale) saves re-reading a state
        several tasks on one worker start from (the base state of five tangent runs).
        """
        hit = _STATE_CACHE.get(key)
        if hit is not None:
            return {k: v.copy() for k, v in hit.items()}
        if not self.has_state(key):
            if self._local and _complete_on_disk(os.path.join(self.url, "states", key)):
                # the file says complete, the open group does not: open the group again
                log.warning("store: state %s is complete on disk but not through the open group: reopening", key)
                self.root = zarr.open_group(store=self.url, mode="a")
            if not self.has_state(key):
                raise KeyError(f"store: no complete state {key}")
        g = self.root[f"states/{key}"]
        flats = {}
        out = {}
        for name, dt, shape, off, size in g.attrs["layout"]:
            if np.dtype(dt).kind not in _ALLOWED_KINDS:
                raise ValueError(f"store: state {key} array {name} has dtype {dt}")
            if dt not in flats:
                z = g[_pack_name(dt)]
                if np.dtype(z.dtype) != np.dtype(dt):
                    raise ValueError(f"store: state {key} pack {dt} has dtype {z.dtype}")
                flats[dt] = np.asarray(z[...]) if z.size else np.zeros(0, dtype=dt)
            out[name] = flats[dt][off : off + size].reshape(shape).copy()
        if hash_arrays(out) != key:
            raise ValueError(f"store: state {key} does not match its content hash (corrupt?)")
        _STATE_CACHE.put(key, {k: v.copy() for k, v in out.items()})
        return out

    def state_nbytes(self, key: str) -> int:
        g = self.root[f"states/{key}"]
        return int(sum(np.dtype(dt).itemsize * size for _, dt, _, _, size in g.attrs["layout"]))

    # ------------------------------------------------------------------ prepared samples
    def prepared(self) -> dict:
        """Preparation key -> summary (with ``state_key``) of samples prepared in this store."""
        return dict(self.root["states"].attrs.get("prepared", {}))

    def add_prepared(self, key: str, summary: dict) -> None:
        with _ATTRS_LOCK:
            g = self.root["states"]  # opened inside the lock: its attributes as now stored
            d = dict(g.attrs.get("prepared", {}))
            d[key] = {k: v for k, v in summary.items() if isinstance(v, (int, float, str, bool))}
            g.attrs["prepared"] = d

    # ------------------------------------------------------------------ runs
    def run_group(self, run_id: str):
        path = f"runs/{run_id}"
        if path not in self.root:
            raise KeyError(run_id)
        return self.root[path]

    def create_run(self, run_id: str, spec: dict, attrs: dict | None = None):
        g = self.root.require_group(f"runs/{run_id}")
        g.require_group("history")
        g.require_group("checkpoints")
        with _ATTRS_LOCK:  # opened inside the lock, as in update_run
            g = self.run_group(run_id)
            g.attrs.update({"spec": json.dumps(spec), "created": time.time(), "status": "queued", **(attrs or {})})
        return g

    def run_ids(self) -> list[str]:
        if self._local:
            runs = os.path.join(self._path, "runs")
            return sorted(e.name for e in os.scandir(runs) if os.path.isfile(os.path.join(e.path, "zarr.json")))
        return sorted(self.root["runs"].group_keys())

    def _run_path(self, run_id: str) -> str:
        """The directory of a run on a local store; an id that is not one name is no run."""
        if not run_id or run_id.startswith(".") or "/" in run_id or "\\" in run_id or "\0" in run_id:
            raise KeyError(run_id)
        return os.path.join(self._path, "runs", run_id)

    def run_attrs(self, run_id: str) -> dict:
        """The run's attributes. On a local store they are read from the group's metadata file
        itself (0.03 ms), not through zarr's I/O loop, which every store operation of the
        process shares: there a read waited 10-20 ms behind the drivers' history writes, and the
        REST service's reads queued for seconds under load. zarr replaces the file whole (it
        writes a temporary file and renames it), so a read sees one version or the other."""
        if self._local:
            meta = _metadata_on_disk(self._run_path(run_id))
            if meta is None:
                raise KeyError(run_id)
            return dict(meta.get("attributes", {}))
        return dict(self.run_group(run_id).attrs)

    def update_run(self, run_id: str, **attrs) -> None:
        attrs["updated"] = time.time()
        with _ATTRS_LOCK:  # the group is opened inside the lock: merged into the stored attributes
            self.run_group(run_id).attrs.update(attrs)

    # ------------------------------------------------------------------ locks
    def run_lock(self, run_id: str) -> dict:
        """The run's lock: ``{"owner", "epoch", "heartbeat"}`` (owner None once released; the
        epoch stays, the next lock takes the one after it); ``{}`` before the first. It is kept
        apart from the run's attributes, so that a paused writer landing a stale copy of those
        cannot bring an old lock back."""
        if self._local:
            meta = _metadata_on_disk(os.path.join(self._run_path(run_id), "lock"))
            if meta is None:
                if _metadata_on_disk(self._run_path(run_id)) is None:
                    raise KeyError(run_id)
                return {}
            return dict(meta.get("attributes", {}))
        g = self.run_group(run_id)
        if "lock" not in g:
            return {}
        return dict(g["lock"].attrs)

    def set_run_lock(self, run_id: str, owner: str | None, epoch: int, heartbeat: float) -> None:
        with _ATTRS_LOCK:
            g = self.run_group(run_id).require_group("lock")
            g.attrs.put({"owner": owner, "epoch": int(epoch), "heartbeat": float(heartbeat)})

    @contextlib.contextmanager
    def write_lock(self, run_id: str, timeout: float = 30.0):
        """Held around every write of a run's driver (with the fence's check inside it) and
        around every change of the run's lock, so that a driver's check and its write cannot
        interleave with a take-over: a driver paused inside a write holds off the take-over
        until it goes on, and its next write then sees the lock changed. On a local store it is
        a file lock (``flock``) on ``runs/<id>/lock/fence``, exclusive across the processes and
        threads of the host, let go by the kernel when its process dies. On a remote store it is
        nothing: there the fence's check alone guards a write (docs/service.md, Faults).

        Raises TimeoutError after ``timeout`` seconds without it, KeyError for no such run."""
        if not self._local:
            yield
            return
        run_dir = self._run_path(run_id)
        if not os.path.isdir(run_dir):
            raise KeyError(run_id)
        os.makedirs(os.path.join(run_dir, "lock"), exist_ok=True)
        fd = os.open(os.path.join(run_dir, "lock", "fence"), os.O_RDWR | os.O_CREAT, 0o644)
        try:
            deadline = time.monotonic() + timeout
            while True:
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                    break
                except BlockingIOError:
                    if time.monotonic() > deadline:
                        raise TimeoutError(f"run {run_id}: its write lock is held by another writer") from None
                    time.sleep(0.005)
            yield
        finally:
            os.close(fd)  # lets go of the lock

    def spec(self, run_id: str) -> dict:
        """The run's scene as stored, with the keys it predates at their meaning then
        (``macro.spec.stored_scene``)."""
        from macro.spec import stored_scene

        return stored_scene(json.loads(self.run_group(run_id).attrs["spec"]))

    # ------------------------------------------------------------------ histories
    def set_history_row(self, run_id: str, name: str, step: int, value: np.ndarray) -> None:
        """Write row ``step`` of history ``name`` (grown as needed); single writer per run."""
        self.set_history_rows(run_id, step, {name: value})

    def set_history_rows(self, run_id: str, step: int, rows: dict[str, Any]) -> None:
        """Row ``step`` of several histories at once (a committed step writes about 25): the
        arrays stay open between calls and are written concurrently in one round trip to zarr's
        I/O loop. Same layout as :meth:`set_history_row`; single writer per run."""
        vals = {name: np.asarray(v) for name, v in rows.items()}
        missing = [n for n in vals if (run_id, n) not in self._hist]
        if missing:
            h = self.run_group(run_id)["history"]
            have = set(h.array_keys())
            for name in missing:
                v = vals[name]
                if name not in have:
                    z = h.create_array(
                        name,
                        shape=(0, *v.shape),
                        dtype=v.dtype,
                        chunks=(16, *_chunks(v.shape)),
                        fill_value=np.nan if v.dtype.kind == "f" else 0,
                    )
                else:
                    z = h[name]
                self._hist[(run_id, name)] = z.async_array
        for name, v in vals.items():
            shape = tuple(self._hist[(run_id, name)].shape[1:])
            if shape != v.shape:
                raise ValueError(f"history {name}: row shape {v.shape} != {shape}")

        # histories whose "rows" attribute grows with this row
        longer = [n for n in vals if self._rows.get((run_id, n), -1) < step + 1]
        hist = self._hist_group.get(run_id)
        if hist is None:
            hist = self._hist_group[run_id] = self.run_group(run_id)["history"]._async_group

        async def one(name, v):
            z = self._hist[(run_id, name)]
            if z.shape[0] <= step:  # grow geometrically: few metadata rewrites
                # a resize starts from the array's shape as stored now, not as this writer last
                # saw it: a driver paused inside a write, whose run another took over, must not
                # resize the other's array to its stale shape when it goes on (that deletes the
                # chunks past it). Only here: a re-read at every row costs ~30 % of a row's write.
                z = await hist.getitem(name)
                self._hist[(run_id, name)] = z
                if z.shape[0] <= step:
                    await z.resize((max(step + 1, 2 * z.shape[0], 16), *z.shape[1:]))
            await z.setitem(step, v)
            if name in longer:
                await z.update_attributes({"rows": step + 1})

        async def all_rows():
            await asyncio.gather(*(one(n, v) for n, v in vals.items()))

        zsync(all_rows())
        for name in longer:
            self._rows[(run_id, name)] = step + 1

    def truncate_history(self, run_id: str, n_rows: int) -> None:
        """Drop rows written after the last checkpoint (a resumed run rewrites them)."""
        self._hist = {k: v for k, v in self._hist.items() if k[0] != run_id}
        h = self.run_group(run_id)["history"]
        for name in list(h.array_keys()):
            z = h[name]
            if _rows(z) > n_rows:
                z.attrs["rows"] = n_rows
                self._rows[(run_id, name)] = n_rows
                if z.shape[0] > n_rows:
                    z[n_rows:] = z.fill_value  # stale rows of the interrupted attempt

    def history(self, run_id: str, name: str) -> np.ndarray | None:
        h = self.run_group(run_id)["history"]
        if name not in h:
            return None
        z = h[name]
        return np.asarray(z[: _rows(z)])

    def history_length(self, run_id: str, name: str) -> int:
        """Committed rows of history ``name`` (0 if the run has none)."""
        h = self.run_group(run_id)["history"]
        return _rows(h[name]) if name in h else 0

    def history_rows(self, run_id: str, names, step: int) -> dict[str, np.ndarray]:
        """Row ``step`` of each history of ``names`` the run has (one chunk read each)."""
        h = self.run_group(run_id)["history"]
        arrays = dict(h.arrays())
        out = {}
        for name in names:
            z = arrays.get(name)
            if z is not None and step < _rows(z):
                out[name] = np.asarray(z[step])
        return out

    def histories(self, run_id: str, names=None) -> dict[str, np.ndarray]:
        """Several histories (default: all) as :meth:`history` gives them, read together: the
        history group opened and listed once and the arrays read concurrently in one round trip
        to zarr's I/O loop (the end of a run reads about 30: 1.5 s one by one on a slow host)."""
        h = self.run_group(run_id)["history"]
        arrays = dict(h.arrays())
        if names is not None:
            arrays = {n: arrays[n] for n in names if n in arrays}

        async def read():
            async def one(z):
                return await z.async_array.getitem(slice(0, _rows(z)))

            return await asyncio.gather(*(one(z) for z in arrays.values()))

        return {n: np.asarray(v) for n, v in zip(arrays, zsync(read()))}

    # ------------------------------------------------------------------ checkpoints
    def forget_run(self, run_id: str) -> None:
        """Drop this process's caches of a run's history arrays (a run that ended)."""
        for cache in (self._rows, self._hist):
            for k in [k for k in cache if k[0] == run_id]:
                cache.pop(k, None)
        self._hist_group.pop(run_id, None)

    def write_checkpoint(self, run_id: str, step: int, arrays: dict[str, np.ndarray], attrs: dict[str, Any]) -> None:
        g = self.run_group(run_id)["checkpoints"].require_group(str(step))
        if g.attrs.get("complete", False):
            # a checkpoint of an earlier attempt rewritten: not complete while its arrays change
            g.update_attributes({"complete": False})
        packed = {name: _c(arr) for name, arr in arrays.items()}

        async def write():
            # the arrays concurrently, in one round trip to zarr's I/O loop; "complete" last
            ag = g._async_group

            async def one(name, a):
                z = await ag.create_array(name, shape=a.shape, dtype=a.dtype, chunks=_chunks(a.shape), overwrite=True)
                if a.size:
                    await z.setitem(Ellipsis, a)

            await asyncio.gather(*(one(n, a) for n, a in packed.items()))
            await ag.update_attributes({"arrays": sorted(arrays), "attrs": json.dumps(attrs), "complete": True})

        zsync(write())
        self.update_run(run_id, checkpoint=int(step))

    def checkpoint_steps(self, run_id: str) -> list[int]:
        """The steps of the run's complete checkpoints up to the latest one (the run attribute
        ``checkpoint``), newest first. Groups past it are an abandoned attempt's, not the run's."""
        rg = self.run_group(run_id)
        last = rg.attrs.get("checkpoint")
        if last is None or "checkpoints" not in rg:
            return []
        cg = rg["checkpoints"]
        steps = sorted((int(k) for k in cg.group_keys() if k.isdigit() and int(k) <= int(last)), reverse=True)
        return [s for s in steps if cg[str(s)].attrs.get("complete", False)]

    def read_checkpoint(self, run_id: str, step: int | None = None) -> tuple[int, dict[str, np.ndarray], dict] | None:
        """The run's latest checkpoint, or the one at ``step``: (step, arrays, attributes)."""
        rg = self.run_group(run_id)
        if step is None:
            step = rg.attrs.get("checkpoint")
        if step is None:
            return None
        g = rg["checkpoints"][str(step)]
        if not g.attrs.get("complete", False):
            raise ValueError(f"store: checkpoint {step} of run {run_id} is incomplete")
        arrays = {}
        for n in g.attrs["arrays"]:
            z = g[n]
            if np.dtype(z.dtype).kind not in _ALLOWED_KINDS:
                raise ValueError(f"store: checkpoint array {n} has dtype {z.dtype}")
            arrays[n] = np.asarray(z[...]) if z.size else np.zeros(z.shape, dtype=z.dtype)
        return int(step), arrays, json.loads(g.attrs["attrs"])

    def size_bytes(self) -> int:
        """Bytes on disk (local stores only; 0 otherwise).

        A complete state never changes (its address is its content), so its size is walked once
        and remembered; so is an ended run's (finished, failed or cancelled), until its
        ``updated`` attribute changes (a resume). Each call walks only the states that are new or
        still being written, the runs that are live, and the top-level metadata. On a store of
        2 200 states (20 000 files) that is 80 ms a checkpoint instead of 0.65 s; walking every
        run's group at every checkpoint took 2-6 s once 240 short runs were in the store.
        """
        if not self._local:
            return 0
        root = self.url
        total = 0
        for e in os.scandir(root):
            if e.name == "states" and e.is_dir(follow_symlinks=False):
                total += self._states_bytes(e.path)
            elif e.name == "runs" and e.is_dir(follow_symlinks=False):
                total += self._runs_bytes(e.path)
            else:
                total += _tree_bytes(e)
        return total

    def _runs_bytes(self, path: str) -> int:
        total = 0
        for e in os.scandir(path):
            if not e.is_dir(follow_symlinks=False):
                total += _tree_bytes(e)
                continue
            attrs = _attrs_on_disk(e.path)  # read before the walk, as for states
            ended = attrs.get("status") in ("finished", "failed", "cancelled")
            stamp = attrs.get("updated")
            hit = self._run_bytes.get(e.name)
            if ended and hit is not None and hit[0] == stamp:
                total += hit[1]
                continue
            n = _tree_bytes(e)
            if ended:
                self._run_bytes[e.name] = (stamp, n)
            else:
                self._run_bytes.pop(e.name, None)
            total += n
        return total

    def _states_bytes(self, path: str) -> int:
        total = 0
        for e in os.scandir(path):
            if not e.is_dir(follow_symlinks=False):
                total += _tree_bytes(e)
                continue
            n = self._state_bytes.get(e.name)
            if n is None:
                done = _complete_on_disk(e.path)  # read before the walk: a complete state is final
                n = _tree_bytes(e)
                if done:
                    self._state_bytes[e.name] = n
            total += n
        return total


def _tree_bytes(entry: os.DirEntry) -> int:
    """Bytes of the regular files at or below a directory entry (symlinks not followed)."""
    if entry.is_file(follow_symlinks=False):
        try:
            return entry.stat(follow_symlinks=False).st_size
        except FileNotFoundError:  # a writer's temporary file (zarr's "*.partial"), renamed meanwhile
            return 0
    if not entry.is_dir(follow_symlinks=False):
        return 0
    try:
        return sum(_tree_bytes(e) for e in os.scandir(entry.path))
    except FileNotFoundError:  # removed meanwhile
        return 0


def _metadata_on_disk(path: str) -> dict | None:
    """A local group's metadata (zarr.json), None when it has none. zarr writes the file whole
    (temporary file, then rename), so this reads one version or the other, never half of one."""
    try:
        with open(os.path.join(path, "zarr.json"), "rb") as f:
            meta = json.load(f)
    except (FileNotFoundError, NotADirectoryError):
        return None
    if not isinstance(meta, dict) or meta.get("node_type") != "group":
        return None
    return meta


def _attrs_on_disk(path: str) -> dict:
    """A local group's attributes, read from its metadata file ({} when absent or unreadable)."""
    try:
        meta = _metadata_on_disk(path)
    except (OSError, ValueError):
        return {}
    a = {} if meta is None else meta.get("attributes", {})
    return a if isinstance(a, dict) else {}


def _complete_on_disk(path: str) -> bool:
    """Whether a local state group's metadata carries ``complete`` (written last): what
    :meth:`RunStore.has_state` answers, read from the file itself because ``size_bytes`` asks it
    of every state it has not seen (0.03 ms here against 1.6 ms through zarr: 3.5 s on the first
    checkpoint of a resumed run on a 2 200-state store)."""
    return bool(_attrs_on_disk(path).get("complete", False))


def _pack_name(dt: str) -> str:
    return "pack_" + np.dtype(dt).name


class _LRU:
    """Least-recently-used cache of states by content key (per process)."""

    def __init__(self, size: int = 64):
        self.size = size
        self.data: dict[str, dict] = {}
        # the worker threads of an in-process cluster share it: a get's pop-and-reinsert must
        # not let another thread's get of the same key miss in between, nor a put's eviction
        # iterate the dict while another thread changes it
        self._lock = threading.Lock()

    def get(self, key):
        with self._lock:
            v = self.data.pop(key, None)
            if v is not None:
                self.data[key] = v
            return v

    def put(self, key, value):
        with self._lock:
            self.data.pop(key, None)
            self.data[key] = value
            while len(self.data) > self.size:
                self.data.pop(next(iter(self.data)))


_STATE_CACHE = _LRU()
_OPEN: dict[str, RunStore] = {}
# zarr writes a group's attributes as one document: ``attrs.update`` reads it, merges and writes
# it back. Two threads updating one run (a run's store writer and the manager's heartbeat, which
# hold different RunStore objects on one URL) would each write back the document they read and
# drop the other's keys (a run's final status or checkpoint lost to a heartbeat). Every
# read-merge-write of attributes in this process takes this lock. Across processes a run has
# one writer: the manager holding its lock (services/manager.py).
_ATTRS_LOCK = threading.RLock()


def open_store(url: str) -> RunStore:
    """A per-process cache of open stores (workers reopen by URL, never receive store objects)."""
    st = _OPEN.get(url)
    if st is None:
        st = _OPEN[url] = RunStore(url)
    return st
