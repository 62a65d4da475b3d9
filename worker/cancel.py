"""Cancellation of running DEM work, checked inside the compiled time loops.

The compiled loops (:func:`worker.kernels.advance`, :func:`worker.kernels.fire_relax`) read a
one-element flag every ``check_every`` steps and stop with status 4 when it is set;
:func:`worker.rve.advance` then raises :class:`Cancelled`. The flag of a running dask task is
found by the task's key, which the farm supplies (:func:`set_key_source`; this package knows
nothing of dask): :func:`flag` registers one for the calling thread's current task (a flag that
is never set outside a task), and :func:`cancel_keys`, run on a worker by ``client.run`` from
the driver (:meth:`services.executor.DaskExecutor.cancel`), sets the flags of the given keys. Setting a flag never changes a result that runs to its end: a cancelled task's
result is never used.
"""

from __future__ import annotations

import threading

import numpy as np

__all__ = ["Cancelled", "flag", "release", "cancel_keys", "running_keys", "set_key_source"]

_lock = threading.Lock()
_flags: dict[str, np.ndarray] = {}  # task key -> flag of the running task
_cancelled: set[str] = set()  # keys cancelled before their flag was registered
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
    """The flag the calling task's compiled loops check (int8, shape (1,)); outside a dask task a
    fresh flag that nobody sets."""
    key = _current_key()
    f = np.zeros(1, dtype=np.int8)
    if key is None:
        return f
    with _lock:
        f = _flags.setdefault(key, f)
        if key in _cancelled:
            f[0] = 1
    return f


def release(key: str | None = None) -> None:
    """Forget the flag of ``key`` (default: the calling task's), at the end of each compiled run
    (:func:`worker.rve.advance`): a cancel that arrives before the task's next run is kept by
    key (:func:`cancel_keys`) and stops that run at its first check."""
    key = _current_key() if key is None else key
    if key is not None:
        with _lock:
            _flags.pop(key, None)
            _cancelled.discard(key)


def cancel_keys(keys, dask_worker=None) -> int:
    """Set the flags of the tasks ``keys`` on this process; returns how many were running. Keys
    not running yet are remembered, so a task that starts later stops at its first check."""
    n = 0
    with _lock:
        for k in keys:
            k = str(k)
            if k in _flags:
                _flags[k][0] = 1
                n += 1
            else:
                _cancelled.add(k)
        if len(_cancelled) > 100_000:  # bounded: old keys of tasks that never ran here
            _cancelled.clear()
    return n


def running_keys(dask_worker=None) -> list[str]:
    """Keys with a registered flag on this process (tasks inside DEM work now)."""
    with _lock:
        return sorted(_flags)
