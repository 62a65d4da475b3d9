"""A Python client for the rvefarm REST API (``rvefarm serve``).

::

    from api.client import Client

    c = Client("http://127.0.0.1:8000")           # token: argument or RVEFARM_TOKEN
    run_id = c.submit("scenes/biaxial-smooth-small.toml")
    info = c.wait(run_id)                          # a progress bar of the load fraction
    curves = c.curves(run_id)                      # numpy arrays: E, sigma, p, q, E_v, ...
    detq = c.detq(run_id)                          # load, min, angle, unstable per step and point
    f = c.fields(run_id)                           # the last committed step on the mesh
    ds = c.dataset(run_id)                         # curves and det Q as an xarray Dataset

A scene is a TOML file, a dict in the scene-file shape or a :class:`macro.spec.SceneSpec`. A
non-2xx answer raises :class:`ApiError` with the status and the service's detail (a 422 names
the field). Uses httpx (a dependency of the test extra and of FastAPI's test client).
"""

from __future__ import annotations

import os
import time
import tomllib
from typing import Any

import numpy as np

TERMINAL = ("finished", "failed", "cancelled")


class ApiError(RuntimeError):
    """A non-2xx answer: ``status`` and the service's ``detail``."""

    def __init__(self, status: int, detail: Any, method: str, path: str):
        self.status, self.detail = status, detail
        super().__init__(f"{method} {path}: {status} {detail}")


def _scene_dict(scene) -> dict:
    if isinstance(scene, (str, os.PathLike)):
        with open(scene, "rb") as fh:
            return tomllib.load(fh)
    if isinstance(scene, dict):
        return scene
    dump = getattr(scene, "model_dump", None)
    if dump is not None:  # a SceneSpec
        return dump(mode="json", by_alias=True)
    raise TypeError(f"scene: a TOML file path, a dict or a SceneSpec, got {type(scene).__name__}")


def _arrays(d: dict) -> dict:
    """Lists of numbers as float arrays (None as NaN); other values as they are."""
    out = {}
    for k, v in d.items():
        if isinstance(v, list):
            try:
                out[k] = np.array(v, dtype=np.float64)
            except (TypeError, ValueError):
                out[k] = v
        else:
            out[k] = v
    return out


class Client:
    """The REST API at ``url``. ``token``: the bearer token of mutating requests (default the
    ``RVEFARM_TOKEN`` environment variable; reads need none)."""

    def __init__(self, url: str = "http://127.0.0.1:8000", token: str | None = None, timeout: float = 30.0):
        import httpx

        self.url = url.rstrip("/")
        token = os.environ.get("RVEFARM_TOKEN") if token is None else token
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        self._http = httpx.Client(base_url=self.url, headers=headers, timeout=timeout)

    def close(self) -> None:
        self._http.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def _call(self, method: str, path: str, **kw) -> Any:
        r = self._http.request(method, path, **kw)
        try:
            body = r.json()
        except ValueError:
            body = r.text
        if r.status_code >= 400:
            raise ApiError(r.status_code, body.get("detail", body) if isinstance(body, dict) else body, method, path)
        return body

    # ---- runs
    def submit(self, scene) -> str:
        """Submit a scene (a TOML file, a dict or a SceneSpec); returns the run id."""
        return self._call("POST", "/runs", json=_scene_dict(scene))["id"]

    def runs(
        self, status: str | list[str] | None = None, order: str = "id", offset: int = 0, limit: int | None = None
    ) -> list[dict]:
        """The runs (GET /runs): all by default; ``status`` (one or a list) filters them, ``order``
        is id, created or -created (newest first), ``offset`` and ``limit`` take a page."""
        params: list[tuple[str, Any]] = [("status", s) for s in ([status] if isinstance(status, str) else status or [])]
        params += [("order", order), ("offset", offset)] + ([("limit", limit)] if limit is not None else [])
        return self._call("GET", "/runs", params=params)["runs"]

    def run(self, run_id: str) -> dict:
        """Status and progress (``progress`` is the load fraction)."""
        return self._call("GET", f"/runs/{run_id}")

    def cancel(self, run_id: str) -> dict:
        return self._call("DELETE", f"/runs/{run_id}")

    def resume(self, run_id: str, solver: dict | None = None) -> dict:
        return self._call("POST", f"/runs/{run_id}/resume", json={"solver": solver or {}})

    def wait(self, run_id: str, timeout: float | None = None, poll: float = 1.0, progress: bool = True) -> dict:
        """Poll until the run has ended; a tqdm bar of the load fraction with the records,
        cut-backs and the service's estimate of the time left. TimeoutError after ``timeout``."""
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=100.0, desc=run_id, bar_format="{desc}: {percentage:5.1f}% of the load |{bar}| {postfix}")
        t0 = time.monotonic()
        try:
            while True:
                info = self.run(run_id)
                if bar is not None:
                    bar.n = round(100.0 * info["progress"], 2)
                    eta = info.get("eta_s")
                    bar.set_postfix_str(
                        f"{info['status']}, {info['step']} rec, {info.get('cutbacks', 0)} cutbacks"
                        + (f", ~{eta:.0f} s left" if eta is not None else ""),
                        refresh=True,
                    )
                if info["status"] in TERMINAL:
                    return info
                if timeout is not None and time.monotonic() - t0 > timeout:
                    raise TimeoutError(f"run {run_id} still {info['status']} after {timeout} s")
                time.sleep(poll)
        finally:
            if bar is not None:
                bar.close()

    # ---- results
    def curves(self, run_id: str) -> dict:
        """The macro curves as numpy arrays (one entry per committed step), and ``twin``: the
        direct-DEM twin's, or None."""
        body = self._call("GET", f"/runs/{run_id}/curves")
        out = _arrays(body["curves"])
        out["twin"] = None if body.get("twin") is None else _arrays(body["twin"])
        return out

    def detq(self, run_id: str) -> dict:
        """det Q per step with a tangent: ``load`` (step), ``min``, ``angle``, ``unstable``
        (step, gauss point) as numpy arrays."""
        body = self._call("GET", f"/runs/{run_id}/detq")
        out = _arrays({k: v for k, v in body.items() if k != "id"})
        if "unstable" in body:
            out["unstable"] = np.array(body["unstable"], dtype=bool)
        return out

    def fields(self, run_id: str, step: int | None = None) -> dict:
        """One committed step (default the last) on the mesh: ``X``, ``connectivity``, ``u`` and
        ``gauss`` (per Gauss point) as numpy arrays."""
        body = self._call("GET", f"/runs/{run_id}/fields", params={} if step is None else {"step": step})
        out = _arrays({k: v for k, v in body.items() if k not in ("gauss", "id")})
        out["connectivity"] = np.array(body["connectivity"], dtype=np.int64)
        out["gauss"] = _arrays(body["gauss"])
        if body["gauss"].get("unstable") is not None:
            out["gauss"]["unstable"] = np.array(body["gauss"]["unstable"], dtype=bool)
        return out

    def dataset(self, run_id: str):
        """The curves and det Q as an xarray Dataset over ``step`` (and ``gauss_point``), with
        the load as a coordinate (needs the export extra). det Q is NaN at steps without a
        tangent."""
        try:
            import xarray as xr
        except ModuleNotFoundError:
            raise ModuleNotFoundError("Client.dataset needs xarray: pip install -e '.[export]'") from None
        from services.dataset import history_dims

        c = self.curves(run_id)
        d = self.detq(run_id)
        n = len(c["E"])
        data = {}
        for k, v in c.items():  # the dimensions and units of the store's histories of these names
            if isinstance(v, np.ndarray) and v.shape[:1] == (n,) and k not in ("load", "load_factor"):
                dims, unit, desc = history_dims(k, v.ndim)
                data[k] = (("step", *dims), v, {"units": unit, "description": desc})
        coords = {"step": np.arange(n)}
        if "load_factor" in c:
            coords["load_factor"] = ("step", c["load_factor"])
        steps = np.asarray(d.get("steps", []), dtype=np.int64)
        if steps.size and np.asarray(d["min"]).ndim == 2:
            n_gp = d["min"].shape[1]
            full = {k: np.full((n, n_gp), np.nan) for k in ("detq_min", "detq_angle")}
            full["detq_min"][steps] = d["min"]
            full["detq_angle"][steps] = d["angle"]
            for k, v in full.items():
                data[k] = (("step", "gauss_point"), v)
        return xr.Dataset(data, coords=coords, attrs={"run_id": run_id, "url": self.url})


__all__ = ["Client", "ApiError"]
