"""Cancellation of running DEM work, checked inside the compiled time loops.

The compiled loops (:func:`worker.kernels.advance`, :func:`worker.kernels.fire_relax`) read a
one-element flag every ``check_every`` steps and stop with status 4 when it is set;
:func:`worker.rve.advance` then raises :class:`Cancelled`. The flag of a running task is found by
the task's key, which the farm supplies (:func:`set_key_source`; this package knows nothing of
dask). :func:`flag` registers the calling task's flag (a flag that is never set outside a task)
and :func:`release` lets it go; registrations are counted, so the farm's task wrapper can hold
the flag for the whole task while each DEM run takes and releases it. :func:`cancel_keys`, run
on a worker by ``client.run`` from the driver (:meth:`services.executor.DaskExecutor.cancel`),
sets the flags of the given keys that are running there; a key that is not running is not
remembered, so the same work submitted again later (a resume) runs. A run that goes to its end
never sees a flag, so cancellation changes no result.
"""

from __future__ import annotations

import threading

import numpy as np

__all__ = ["Cancelled", "flag", "release", "cancel_keys", "running_keys", "set_key_source"]

_lock = threading.Lock()
_flags: dict[str, list] = {}  # task key -> [flag, registrations]
_key_source = None  # () -> the calling thread's task key or None


class Cancelled(RuntimeError):
    """The DEM run of a cancelled task stopped between two checks of its time loop."""


def set_key_source(fn) -> None:
    """Install ``fn() -> key or None``, the task key of the calling thread (the farm's tasks)."""
    global _key_source
    _key_source = fn


def _current_key() -> str | None:
    key = None if _key_source is None else _key_source()
    return None if key is None else str(key)


def flag() -> np.ndarray:
    """The flag the calling task's compiled loops check (int8, shape (1,)), registered once more
    for the task; outside a task a fresh flag that nobody sets."""
    key = _current_key()
    if key is None:
        return np.zeros(1, dtype=np.int8)
    with _lock:
        entry = _flags.setdefault(key, [np.zeros(1, dtype=np.int8), 0])
        entry[1] += 1
        return entry[0]


def release(key: str | None = None) -> None:
    """One registration of ``key``'s flag (default: the calling task's) less; the last one
    forgets it."""
    key = _current_key() if key is None else key
    if key is None:
        return
    with _lock:
        entry = _flags.get(key)
        if entry is not None:
            entry[1] -= 1
            if entry[1] <= 0:
                del _flags[key]


def cancel_keys(keys, dask_worker=None) -> int:
    """Set the flags of the tasks ``keys`` running on this process; returns how many."""
    n = 0
    with _lock:
        for k in keys:
            entry = _flags.get(str(k))
            if entry is not None:
                entry[0][0] = 1
                n += 1
    return n


def running_keys(dask_worker=None) -> list[str]:
    """Keys with a registered flag on this process (tasks running here now)."""
    with _lock:
        return sorted(_flags)
