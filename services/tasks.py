"""Task functions run on the workers: one per DEM run of a Gauss-point evaluation.

Each task opens the store by URL, reads the state it starts from by its content key, runs one
run of the very same :func:`worker.gauss.plan` the serial path runs (:func:`worker.gauss.run`)
and returns a small dict. A base run
(:func:`base_run_task`) keeps its state B in its result, which stays in the worker's memory: the
tangent runs of the same point (:func:`tangent_run_task`) take B from there (dask moves it
worker to worker when they run elsewhere), the first of them hands the caller the base result's
small part with its own, or :func:`summary_task` does when no tangent is asked for, and only when the load step is
committed does B become the next step's starting state, still in memory; at a checkpoint
:func:`write_state_task` writes the committed states to the store. The base states of Newton
iterations that did not converge, and committed states between checkpoints, are never written. Variation and
perturbation states are thrown away. Whole states never travel through the scheduler or to the
client. Task keys come from :mod:`services.keys`; every task receives its own key last (for logs).
"""

from __future__ import annotations

import functools
import logging
import os
import time

import numpy as np

from worker import cancel, gauss

from .store import hash_arrays, open_store

log = logging.getLogger(__name__)

# model -> (module, class) of its state type (all of them have to_dict / from_dict)


# CPU seconds of the task threads of this process, all tasks so far (read by the farm benchmark:
# the tasks' wall times also count the time their thread waited for a core)
_TASK_CPU = {"s": 0.0}


def task_cpu_seconds() -> float:
    return _TASK_CPU["s"]


def _dask_task_key():
    """The key of the dask task the calling thread runs, or None (not in a task)."""
    try:
        from distributed.worker import thread_state
    except ImportError:  # pragma: no cover - distributed is a dependency
        return None
    return getattr(thread_state, "key", None)


# the compiled DEM loops of a task stop when its key is cancelled (worker.cancel)
cancel.set_key_source(_dask_task_key)


def _timed(fn):
    """Adds ``task_total_s``, the task's whole time on the worker (state load, DEM run, state
    write), to its result, so the farm can tell DEM work (``wall_time_s``) from store I/O. The
    task's cancellation flag (worker.cancel) is held from its start to its end."""

    @functools.wraps(fn)
    def wrapper(*args, **kw):
        t0, w0, c0 = time.perf_counter(), time.time(), time.thread_time()
        cancel.flag()  # registered for the whole task: a cancel between its DEM runs is kept
        try:
            out = fn(*args, **kw)
        finally:
            cancel.release()
        _TASK_CPU["s"] += time.thread_time() - c0
        out["task_total_s"] = time.perf_counter() - t0
        out["span"] = (os.getpid(), w0, time.time())  # worker process, start, end (epoch s): timelines
        return out

    return wrapper


def _wire(a) -> list:
    """A small float64 array as nested Python floats for the trip to the caller: dask sends a
    dict of plain values in one pickle, where each numpy array costs a frame of its own (a
    gather of 80 tangent results: 120 ms instead of 300 ms on the driver's side, measured in
    docs/farm_overhead.md). Exact: a Python float is the same double; ``np.asarray`` gives it back."""
    return np.asarray(a, dtype=np.float64).tolist()


def _single_thread() -> None:
    for var in ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")


def state_class(model: str):
    """The state type of ``model`` (the one registry, ``worker.models``)."""
    from worker.models import get_state_class

    return get_state_class(model)


def load(store_url: str, model: str, key: str):
    return state_class(model).from_dict(open_store(store_url).get_state(key))


def _committed_state(store_url: str, model: str, committed):
    """A committed state given by its store key, or as the base result holding it in memory."""
    return (
        _base_state(store_url, model, committed) if isinstance(committed, dict) else load(store_url, model, committed)
    )


def _base_state(store_url: str, model: str, base):
    """B from a base result: its in-memory copy (a fresh copy: the dask worker hands the same
    object to every dependant it runs), else the store; a store key: the state stored there."""
    if isinstance(base, str):
        return load(store_url, model, base)
    if "state" in base:
        return state_class(model).from_dict({k: np.array(v, copy=True) for k, v in base["state"].items()})
    return load(store_url, model, base["state_key"])


def _diag(r) -> dict:
    return {
        "dem_steps": int(r.dem_steps),
        "residual": float(r.residual),
        "converged": bool(r.converged),
        "wall_time_s": float(r.wall_time_s),
        "contacts_gained": int(r.contacts_gained),
        "contacts_lost": int(r.contacts_lost),
        "sliding_fraction": float(r.sliding_fraction),
    }


@_timed
def base_run_task(store_url: str, model: str, committed, F_trial, opts_kw: dict, task_key: str) -> dict:
    """The plan's base run S_n -> F_{n+1}: P, diagnostics and B, kept in the result (``state``,
    its dict of arrays, under its content key ``state_key``), not written. S_n is a store key, or
    the committed base result of the previous step (still in memory)."""
    _single_thread()
    log.debug("task %s", task_key)
    st = _committed_state(store_url, model, committed)
    opts = gauss.GaussOptions(**opts_kw)
    Ft = np.asarray(F_trial, dtype=np.float64)
    r = gauss.run(model, gauss.plan(Ft, Ft, opts, need_tangent=False).runs[0], st, opts)
    d = r.state.to_dict()
    return {
        "P": _wire(r.P),
        "sigma": _wire(r.sigma),
        "state_key": hash_arrays(d),
        "state": d,
        **_diag(r),
        "nsteps": int(r.extra.get("nsteps", 0)),
    }


def summary_task(base: dict, task_key: str) -> dict:
    """The small part of a base result (all but the state), for the caller."""
    return {k: v for k, v in base.items() if k != "state"}


@_timed
def write_state_task(store_url: str, base: dict, task_key: str) -> dict:
    """Writes a base result's state B to the store (when its load step is committed)."""
    key = open_store(store_url).put_state(base["state"])
    if key != base["state_key"]:
        raise RuntimeError(f"state {base['state_key']} changed in memory: its content hash is now {key}")
    return {"state_key": key}


@_timed
def tangent_run_task(
    store_url: str, model: str, start, F_prev, F_trial, method: str, label: str, opts_kw: dict, carry, task_key: str
) -> dict:
    """One tangent run of the Gauss-point plan (:func:`worker.gauss.plan` of F_n, F_{n+1} and the
    options, the same plan the caller made): ``label`` ("variation", "perturbation:kl",
    "algorithmic:kl", "condensed") from its start state (B as a base result in memory, or S_n: a
    store key or a base result). Returns the run's :func:`worker.gauss.summary` (P or D, and
    its diagnostics); ``carry`` (a base result) rides along as ``"base"``, its small part, so the
    caller needs no summary task for that point."""
    _single_thread()
    log.debug("task %s", task_key)
    opts = gauss.GaussOptions(**opts_kw)
    Fp, Ft = np.asarray(F_prev, dtype=np.float64), np.asarray(F_trial, dtype=np.float64)
    spec = gauss.plan(Fp, Ft, opts, method=method).run_spec(label)
    st = _base_state(store_url, model, start) if spec.start == "base" else _committed_state(store_url, model, start)
    out = {
        k: (_wire(v) if isinstance(v, np.ndarray) else v)
        for k, v in gauss.summary(gauss.run(model, spec, st, opts)).items()
    }
    if carry is not None:
        out["base"] = summary_task(carry, task_key)
    return out
