"""Task functions run on the workers: one per DEM run of a Gauss-point evaluation.

Each task opens the store by URL, reads the state it starts from by its content key, runs the
very same :mod:`worker.gauss` function the serial path runs and returns a small dict. A base run
(:func:`base_run_task`) keeps its state B in its result, which stays in the worker's memory: the
tangent runs of the same point take B from there (dask moves it worker to worker when they run
elsewhere), the variation (or condensed) task hands the caller the base result's small part
with its own, or :func:`summary_task` does when no tangent is asked for, and only when the load step is
committed does B become the next step's starting state, still in memory; at a checkpoint
:func:`write_state_task` writes the committed states to the store. The base states of Newton
iterations that did not converge, and committed states between checkpoints, are never written. Variation and
perturbation states are thrown away. Whole states never travel through the scheduler or to the
client. Task keys come from :mod:`services.keys`; every task receives its own key last (for logs).
"""
from __future__ import annotations

import functools
import importlib
import logging
import os
import time

import numpy as np

from worker import gauss

from .store import hash_arrays, open_store

log = logging.getLogger(__name__)

# model -> (module, class) of its state type (all of them have to_dict / from_dict)
STATE_TYPES = {"dem": ("worker.state", "RVEState"), "standin": ("worker.standin", "StandinState")}


# CPU seconds of the task threads of this process, all tasks so far (read by the farm benchmark:
# the tasks' wall times also count the time their thread waited for a core)
_TASK_CPU = {"s": 0.0}


def task_cpu_seconds() -> float:
    return _TASK_CPU["s"]


def _timed(fn):
    """Adds ``task_total_s``, the task's whole time on the worker (state load, DEM run, state
    write), to its result, so the farm can tell DEM work (``wall_time_s``) from store I/O."""
    @functools.wraps(fn)
    def wrapper(*args, **kw):
        t0, w0, c0 = time.perf_counter(), time.time(), time.thread_time()
        out = fn(*args, **kw)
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
    try:
        mod, cls = STATE_TYPES[model]
    except KeyError:
        raise ValueError(f"model: unknown RVE model {model!r}; known: {sorted(STATE_TYPES)}") from None
    return getattr(importlib.import_module(mod), cls)


def load(store_url: str, model: str, key: str):
    return state_class(model).from_dict(open_store(store_url).get_state(key))


def _committed_state(store_url: str, model: str, committed):
    """A committed state given by its store key, or as the base result holding it in memory."""
    return _base_state(store_url, model, committed) if isinstance(committed, dict) else load(store_url, model, committed)


def _base_state(store_url: str, model: str, base: dict):
    """B from a base result: its in-memory copy (a fresh copy: the dask worker hands the same
    object to every dependant it runs), else the store."""
    if "state" in base:
        return state_class(model).from_dict({k: np.array(v, copy=True) for k, v in base["state"].items()})
    return load(store_url, model, base["state_key"])


def _diag(r) -> dict:
    return {"dem_steps": int(r.dem_steps), "residual": float(r.residual), "converged": bool(r.converged),
            "wall_time_s": float(r.wall_time_s), "contacts_gained": int(r.contacts_gained),
            "contacts_lost": int(r.contacts_lost), "sliding_fraction": float(r.sliding_fraction)}


@_timed
def base_run_task(store_url: str, model: str, committed, F_trial, opts_kw: dict, task_key: str) -> dict:
    """Base step S_n -> F_{n+1}: P, diagnostics and B, kept in the result (``state``, its dict of
    arrays, under its content key ``state_key``), not written. S_n is a store key, or the
    committed base result of the previous step (still in memory)."""
    _single_thread()
    log.debug("task %s", task_key)
    st = _committed_state(store_url, model, committed)
    r = gauss.base_step(model, st, np.asarray(F_trial, dtype=np.float64), gauss.GaussOptions(**opts_kw))
    d = r.state.to_dict()
    return {"P": _wire(r.P), "sigma": _wire(r.sigma), "state_key": hash_arrays(d), "state": d, **_diag(r)}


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
def variation_task(store_url: str, model: str, base: dict, F_prev, F_trial, opts_kw: dict, task_key: str) -> dict:
    """Variation run from B to F_V = F_{n+1} + df (F_{n+1} - F_n)."""
    _single_thread()
    B = _base_state(store_url, model, base)
    opts = gauss.GaussOptions(**opts_kw)
    Fp, Ft = np.asarray(F_prev, dtype=np.float64), np.asarray(F_trial, dtype=np.float64)
    n = gauss.tangent_nsteps(model, B, Fp, Ft, opts)
    r = gauss.variation_run(model, B, Fp, Ft, opts, nsteps=n)
    # the base result's small part rides along: the caller needs no summary task for this point
    return {"P": _wire(r.P), "nsteps": n, **_diag(r), "base": summary_task(base, task_key)}


@_timed
def perturbation_task(store_url: str, model: str, base: dict, F_prev, F_trial, kl: str, opts_kw: dict,
                      task_key: str) -> dict:
    """Perturbation run kl from B to F_V + eps Delta^kl, as many steps as the variation run."""
    _single_thread()
    B = _base_state(store_url, model, base)
    opts = gauss.GaussOptions(**opts_kw)
    Fp, Ft = np.asarray(F_prev, dtype=np.float64), np.asarray(F_trial, dtype=np.float64)
    F_V, _ = gauss.variation_target(Fp, Ft, opts)
    n = gauss.tangent_nsteps(model, B, Fp, Ft, opts)
    r = gauss.perturbation_run(model, B, F_V, kl, n, opts)
    return {"P": _wire(r.P), "nsteps": n, **_diag(r)}


@_timed
def algorithmic_task(store_url: str, model: str, committed, F_trial, kl: str, opts_kw: dict,
                     task_key: str) -> dict:
    """Algorithmic run kl from S_n (a store key or an in-memory base result) to F_{n+1} + eps Delta^kl."""
    _single_thread()
    st = _committed_state(store_url, model, committed)
    r = gauss.algorithmic_run(model, st, np.asarray(F_trial, dtype=np.float64), kl, gauss.GaussOptions(**opts_kw))
    return {"P": _wire(r.P), **_diag(r)}


@_timed
def condensed_task(store_url: str, model: str, base: dict, task_key: str) -> dict:
    """Condensed tangent of B (no DEM run)."""
    _single_thread()
    B = _base_state(store_url, model, base)
    return {"D": _wire(gauss.condensed_tangent(model, B)), "dem_steps": 0, "converged": True,
            "residual": 0.0, "wall_time_s": 0.0, "contacts_gained": 0, "contacts_lost": 0, "sliding_fraction": 0.0,
            "base": summary_task(base, task_key)}
