"""Task keys from content (docs/design.md section 4): equal work has equal keys and runs once.

A key hashes the task kind, the model, the key of the state the task starts from (itself the
SHA-256 of that state's arrays, parameters included), the trial F on the grid, the previous F
where the task depends on it, and every option. F is put on a grid first (``grid_F``) and the
DEM runs at the gridded F, serially and farmed alike.
"""

from __future__ import annotations

import hashlib
import json

import numpy as np

# Version of the task-key layout: bumped when the work a key names changes meaning (the plan's
# runs, the DEM's contact law or relaxation), so a store never hands an old result to new work.
KEY_VERSION = 2


def grid_F(F: np.ndarray, step: float) -> np.ndarray:
    """F rounded to multiples of ``step`` (componentwise), float64."""
    F = np.asarray(F, dtype=np.float64)
    return np.round(F / step) * step


def _arr(F) -> str:
    return np.asarray(F, dtype=np.float64).tobytes().hex()


def task_key(
    kind: str, model: str, state_key: str, *, F_trial=None, F_prev=None, kl: str | None = None, opts: dict | None = None
) -> str:
    """``kind-<24 hex>``: the content key of one task (dask key and attempt-log name); ``kind``
    may carry a ``:suffix`` (a plan's run label), which the key's prefix leaves out."""
    payload = json.dumps(
        {
            "v": KEY_VERSION,
            "kind": kind,
            "model": model,
            "state": state_key,
            "F_trial": None if F_trial is None else _arr(F_trial),
            "F_prev": None if F_prev is None else _arr(F_prev),
            "kl": kl,
            "opts": opts or {},
        },
        sort_keys=True,
        default=str,
    )
    return f"{kind.split(':')[0]}-{hashlib.sha256(payload.encode()).hexdigest()[:24]}"
