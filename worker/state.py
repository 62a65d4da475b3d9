"""The RVE state: a plain dataclass of numpy arrays with a lossless dict-of-arrays form.

No pickle anywhere: :meth:`RVEState.to_dict` gives only numeric numpy arrays (the parameters
travel as UTF-8 JSON bytes in a uint8 array), and :meth:`RVEState.from_dict` checks names,
dtypes and shapes before building a state.
"""

from __future__ import annotations

import dataclasses
import hashlib
from dataclasses import dataclass

import numpy as np

from .params import DemParams

STATE_VERSION = 2

# name -> (dtype, shape with "n" for discs and "m" for pairs)
_ARRAYS = {
    "s": ("f8", ("n", 2)),  # reduced coordinates
    "v": ("f8", ("n", 2)),  # fluctuating velocity [m/s]
    "a": ("f8", ("n", 2)),  # acceleration [m/s^2]
    "b": ("f8", ("n", 2)),  # time derivative of the acceleration (Gear) [m/s^3]
    "w": ("f8", ("n",)),  # spin [rad/s]
    "wa": ("f8", ("n",)),  # angular acceleration
    "wb": ("f8", ("n",)),  # its time derivative (Gear)
    "radius": ("f8", ("n",)),  # [m]
    "h": ("f8", (2, 2)),  # cell, columns = cell vectors [m]
    "h_ref": ("f8", (2, 2)),  # reference cell (F = I)
    "hdot": ("f8", (2, 2)),  # cell rate of the last step [m/s] (0 after a relaxation at fixed F)
    "pi": ("i8", ("m",)),  # pair list: i < j, image n, tangential force history [N/m]
    "pj": ("i8", ("m",)),
    "pn": ("i8", ("m", 2)),
    "pft": ("f8", ("m",)),
    "pfn": ("f8", ("m",)),
    "s_build": ("f8", ("n", 2)),  # positions and cell at the last list build
    "h_build": ("f8", (2, 2)),
    "servo_int": ("f8", (4,)),  # PI servo integral per F component (xx, xy, yx, yy)
    "servo_target": ("f8", (4,)),  # its target stress, NaN when the component is not servoed
}


ALLOWED_KINDS = "biuf"  # bool, signed/unsigned integers, floats: never object arrays


def contiguous(arr) -> np.ndarray:
    """C-contiguous array keeping its shape (np.ascontiguousarray turns 0-d into 1-d)."""
    a = np.asarray(arr)
    return a if a.flags.c_contiguous else a.copy(order="C")


def hash_arrays(d: dict) -> str:
    """SHA-256 of a dict of arrays (names, dtypes, shapes and bytes, sorted by name): the content
    key of a stored state (``services.store``) and :meth:`RVEState.content_hash`. A 0-d array
    keeps its shape ``()``."""
    h = hashlib.sha256()
    for k in sorted(d):
        a = contiguous(d[k])
        if a.dtype.kind not in ALLOWED_KINDS:
            raise ValueError(f"array {k!r} has dtype {a.dtype}: only numeric arrays are stored")
        h.update(k.encode())
        h.update(str(a.dtype).encode())
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


@dataclass
class RVEState:
    """State of a periodic cell of discs (docs/design.md section 1). Arrays as in ``_ARRAYS``."""

    s: np.ndarray
    v: np.ndarray
    a: np.ndarray
    b: np.ndarray
    w: np.ndarray
    wa: np.ndarray
    wb: np.ndarray
    radius: np.ndarray
    h: np.ndarray
    h_ref: np.ndarray
    hdot: np.ndarray
    pi: np.ndarray
    pj: np.ndarray
    pn: np.ndarray
    pft: np.ndarray
    pfn: np.ndarray
    s_build: np.ndarray
    h_build: np.ndarray
    servo_int: np.ndarray
    servo_target: np.ndarray
    params: DemParams
    dem_steps: int = 0

    # ---- derived
    @property
    def n(self) -> int:
        return int(self.radius.shape[0])

    @property
    def mass(self) -> np.ndarray:
        return self.params.rho * np.pi * self.radius**2

    @property
    def inertia(self) -> np.ndarray:
        return 0.5 * self.mass * self.radius**2

    @property
    def F(self) -> np.ndarray:
        """Deformation gradient of the cell relative to the reference cell, (2, 2)."""
        return self.h @ np.linalg.inv(self.h_ref)

    @property
    def area(self) -> float:
        return float(abs(np.linalg.det(self.h)))

    @property
    def positions(self) -> np.ndarray:
        """Positions x = h s, (N, 2) [m] (wrapped reduced coordinates)."""
        return (np.mod(self.s, 1.0)) @ self.h.T

    @property
    def dt(self) -> float:
        p = self.params
        return p.dt_frac * float(np.sqrt(self.mass.min() / p.kn))

    @property
    def t_inertial(self) -> float:
        """Inertial time sqrt(<m> / sigma0) [s]."""
        return float(np.sqrt(self.mass.mean() / self.params.sigma0))

    def copy(self) -> "RVEState":
        kw = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        for k in _ARRAYS:
            kw[k] = np.array(kw[k], copy=True)
        return RVEState(**kw)

    # ---- lossless conversion
    def to_dict(self) -> dict[str, np.ndarray]:
        out = {k: np.ascontiguousarray(getattr(self, k)) for k in _ARRAYS}
        out["params_json"] = np.frombuffer(self.params.to_json().encode("utf-8"), dtype=np.uint8).copy()
        out["dem_steps"] = np.array(self.dem_steps, dtype=np.int64)
        out["version"] = np.array(STATE_VERSION, dtype=np.int64)
        return out

    @classmethod
    def from_dict(cls, d: dict) -> "RVEState":
        missing = [k for k in (*_ARRAYS, "params_json", "dem_steps", "version") if k not in d]
        if missing:
            raise ValueError(f"RVE state dict lacks {missing}")
        if int(np.asarray(d["version"])) != STATE_VERSION:
            raise ValueError(f"RVE state version {int(np.asarray(d['version']))} != {STATE_VERSION}")
        params = DemParams.from_json(bytes(np.asarray(d["params_json"], dtype=np.uint8)).decode("utf-8"))
        n = np.asarray(d["radius"]).shape[0]
        m = np.asarray(d["pi"]).shape[0]
        kw = {}
        for k, (dt, shape) in _ARRAYS.items():
            arr = np.asarray(d[k])
            want = tuple(n if x == "n" else m if x == "m" else x for x in shape)
            if arr.dtype != np.dtype(dt) or arr.shape != want:
                raise ValueError(f"RVE state array {k}: expected {dt}{want}, got {arr.dtype}{arr.shape}")
            kw[k] = np.array(arr, copy=True)
        return cls(**kw, params=params, dem_steps=int(np.asarray(d["dem_steps"])))

    def content_hash(self) -> str:
        """SHA-256 of the state's arrays (names, dtypes, shapes, bytes): equal states, equal hashes;
        the store's key of the state (:func:`hash_arrays`)."""
        return hash_arrays(self.to_dict())
