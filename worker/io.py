"""Saving and loading RVE states as ``.npz`` (numeric arrays only, never pickle)."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np

from .params import DemParams
from .state import RVEState


def save_state(path: str | os.PathLike, state: RVEState) -> None:
    """Write ``state`` atomically (temporary file, then rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".npz.tmp")
    os.close(fd)
    try:
        with open(tmp, "wb") as fh:
            np.savez(fh, **state.to_dict())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def load_state(path: str | os.PathLike) -> RVEState:
    """Read a state written by :func:`save_state`; object arrays are refused (no unpickling)."""
    with np.load(path, allow_pickle=False) as data:
        return RVEState.from_dict({k: data[k] for k in data.files})


def prep_key(params: DemParams) -> str:
    """Content key of a preparation (:func:`worker.rve.prep_key`: protocol, code, parameters)."""
    from .rve import prep_key as _key

    return _key(params)


def cached_prepare(params: DemParams, cache_dir: str | os.PathLike):
    """Prepare a sample, or load it from ``cache_dir`` when the same preparation was made (the
    key leaves out how the sample is driven afterwards: :func:`worker.rve.prep_params`); the
    state returned carries ``params``."""
    from .rve import prep_params, prepare, with_params

    path = Path(cache_dir) / f"prep-{params.n}-{params.seed}-{prep_key(params)}.npz"
    if path.exists():
        return with_params(load_state(path), params), None
    state, info = prepare(params)
    save_state(path, with_params(state, prep_params(params)))
    return state, info
