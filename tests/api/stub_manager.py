"""A stub run manager: implements :class:`services.protocol.RunManagerProtocol` with no dask, no
store and no solver, so the API tests and the fuzzer start no real run.

Progress is a function of time, not of a thread: a run is ``queued`` for ``queue_s`` after its
submission, then commits one macro step every ``step_s`` seconds and ends ``finished`` (or
``failed`` at step 2 when its name starts with ``fail``; resumed, it goes on from there to ``finished``). det Q per Gauss point decreases linearly
with the load and crosses 0 for the upper half of the points, so a dashboard has unstable points to
mark. ``clock`` may be replaced for deterministic tests.
"""

from __future__ import annotations

import math
import threading
import time
import uuid

from pydantic import ValidationError

from macro.spec import RESUME_SOLVER_KEYS, SolverSpec, parse_scene
from services import fe2
from services.protocol import RunConflict, RunInfo, UnknownRun, page_of

_TERMINAL = ("finished", "failed", "cancelled")


class StubManager:
    def __init__(self, step_s: float = 0.05, queue_s: float = 0.0, clock=time.monotonic) -> None:
        self.step_s, self.queue_s, self.clock = step_s, queue_s, clock
        self._runs: dict[str, dict] = {}
        self._lock = threading.Lock()
        self.closed = False
        self.submitted: list[dict] = []

    # -- protocol ---------------------------------------------------------------------------
    def submit(self, spec: dict) -> str:
        # the real manager's validation (services.fe2.validate: the scene spec, the DEM parameters
        # and the Gauss-point options), so the routes' 422 answers are tested on its errors
        parsed = fe2.validate(parse_scene(spec, source="request"))
        run_id = uuid.uuid4().hex[:12]
        with self._lock:
            self._runs[run_id] = {
                "spec": parsed,
                "t0": self.clock(),
                "wall0": time.time(),
                "cancelled_at": None,
                "resumed": False,
            }
            self.submitted.append(spec)
        return run_id

    def list_runs(self) -> list[RunInfo]:
        with self._lock:
            ids = list(self._runs)
        return [self.get(i) for i in ids]

    def runs_page(self, status=(), order="id", offset=0, limit=None):
        return page_of(self.list_runs(), status, order, offset, limit)

    def get(self, run_id: str) -> RunInfo:
        r = self._run(run_id)
        spec = r["spec"]
        steps = spec.loading.steps
        step, status = self._state(r)
        now = time.time()
        fail = status == "failed"
        return RunInfo(
            id=run_id,
            name=spec.name,
            scene=spec.scene,
            status=status,
            step=step,
            steps=steps,
            load_factor=step / steps,  # no cut-backs in the stub: one record per step
            strain=step / steps * spec.loading.strain,
            newton_iteration=0 if status in _TERMINAL else 2,
            tasks_done=4 * step,
            tasks_submitted=4 * step + (0 if status in _TERMINAL else 4),
            created=r["wall0"],
            updated=now,
            wall_time_s=step * self.step_s,
            error="stub: Newton diverged at step 2 (residual 1e3 r0)" if fail else None,
            timings={"assembly_s": 0.001 * step, "tasks_s": self.step_s * step},
        )

    def detq(self, run_id: str) -> dict:
        r = self._run(run_id)
        spec = r["spec"]
        step, _ = self._state(r)
        n_gp = 4 * spec.mesh.nx * spec.mesh.ny
        loads, mins, angles, unstable = [], [], [], []
        for k in range(step + 1):
            lam = k / spec.loading.steps
            loads.append(lam * spec.loading.strain)
            row = [1.0 - lam * (0.5 + 1.5 * g / max(1, n_gp - 1)) for g in range(n_gp)]
            mins.append(row)
            angles.append([math.pi / 4 + 0.01 * g for g in range(n_gp)])
            unstable.append([v <= 0.0 for v in row])
        return {"load": loads, "min": mins, "angle": angles, "unstable": unstable, "noise_band": 1e-3}

    def curves(self, run_id: str) -> dict:
        r = self._run(run_id)
        spec = r["spec"]
        step, _ = self._state(r)
        s0, shear = spec.sigma0, spec.scene == "shear"
        curves: dict[str, list] = {k: [] for k in ("load_factor", "E", "sigma", "p", "q", "E_v")}
        for k in range(step + 1):
            lam = k / spec.loading.steps
            e = lam * spec.loading.strain
            E = [[0.0, e], [0.0, 0.0]] if shear else [[0.0, 0.0], [0.0, -e]]
            sig = [[-s0, 30 * s0 * e], [30 * s0 * e, -s0]] if shear else [[-s0, 0.0], [0.0, -s0 - 50 * s0 * e]]
            p = -(sig[0][0] + sig[1][1]) / 2
            curves["load_factor"].append(lam)
            curves["E"].append(E)
            curves["sigma"].append(sig)
            curves["p"].append(p)
            curves["q"].append(abs(sig[1][1] - sig[0][0]) / 2 if not shear else 30 * s0 * e)
            curves["E_v"].append(-0.2 * e)
        twin = {"curves": {k: list(v) for k, v in curves.items()}}
        return {"curves": curves, "twin": twin if spec.material.kind == "dem" else None}

    def fields(self, run_id: str, step: int | None = None) -> dict:
        """The mesh at a committed step: a uniform vertical compression of the stub's curves."""
        from macro.scenes import problem_from_spec
        from services.dataset import gauss_point_coordinates

        r = self._run(run_id)
        spec = r["spec"]
        n = self._state(r)[0] + 1
        step = n - 1 if step is None else step
        if not 0 <= step < n:
            raise ValueError(f"step: {step} is outside the run's committed steps 0..{n - 1}")
        mesh = problem_from_spec(spec).mesh
        lam = step / spec.loading.steps
        e = lam * spec.loading.strain
        u = [[0.0, -e * y] for _, y in mesh.X.tolist()]
        n_gp = 4 * mesh.elements.shape[0]
        return {
            "step": step,
            "steps": n,
            "load_factor": lam,
            "strain": e,
            "X": mesh.X.tolist(),
            "connectivity": mesh.elements.tolist(),
            "u": u,
            "gauss": {
                "X": gauss_point_coordinates(mesh).tolist(),
                "detq_normalised": [1.0 - lam * (0.5 + 1.5 * g / max(1, n_gp - 1)) for g in range(n_gp)],
                "unstable": [1.0 - lam * (0.5 + 1.5 * g / max(1, n_gp - 1)) <= 0.0 for g in range(n_gp)],
                "detq_angle": [math.pi / 4 + 0.01 * g for g in range(n_gp)],
            },
        }

    def cell(self, run_id: str, gauss_point: int, step: int | None = None, cell: int = 0) -> dict:
        """A 4 x 4 square lattice of touching discs, loaded more along y as the run goes on."""
        r = self._run(run_id)
        spec = r["spec"]
        n_gp = 4 * spec.mesh.nx * spec.mesh.ny
        if not 0 <= gauss_point < n_gp:
            raise ValueError(f"gauss_point: {gauss_point} is outside the run's points 0..{n_gp - 1}")
        n = self._state(r)[0]
        step = n if step is None else min(step, n)
        d = 1.0e-3
        x = [[(i + 0.5) * d, (j + 0.5) * d] for j in range(4) for i in range(4)]
        a, b, fn = [], [], []
        for j in range(4):
            for i in range(4):
                a += [[(i + 0.5) * d, (j + 0.5) * d]] * 2
                b += [[(i + 1.5) * d, (j + 0.5) * d], [(i + 0.5) * d, (j + 1.5) * d]]
                fn += [1.0e3, 1.0e3 * (1.0 + step)]
        return {
            "step": step,
            "gauss_point": gauss_point,
            "cell": cell,
            "h": [[4 * d, 0.0], [0.0, 4 * d]],
            "x": x,
            "radius": [0.5 * d] * 16,
            "a": a,
            "b": b,
            "fn": fn,
            "ft": [0.0] * len(fn),
        }

    def cancel(self, run_id: str) -> RunInfo:
        r = self._run(run_id)
        with self._lock:
            if self._state(r)[1] not in _TERMINAL:
                r["cancelled_at"] = self.clock()
        return self.get(run_id)

    def resume(self, run_id: str, solver: dict | None = None) -> RunInfo:
        r = self._run(run_id)
        step, status = self._state(r)
        if status not in ("failed", "cancelled"):
            raise RunConflict(f"run {run_id!r} is {status}: nothing to resume")
        for k in solver or {}:
            if k not in RESUME_SOLVER_KEYS:
                raise ValueError(f"solver.{k}: not a solver option that can change on resume")
        try:
            SolverSpec.model_validate({**r["spec"].solver.model_dump(), **(solver or {})}, strict=True)
        except ValidationError as exc:
            raise ValueError(f"solver changes refused: {exc.errors()[0]['msg']}") from None
        with self._lock:  # on from the step it reached
            r.update(t0=self.clock() - step * self.step_s - self.queue_s, cancelled_at=None, resumed=True)
        return self.get(run_id)

    def close(self) -> None:
        self.closed = True

    # -- helpers ----------------------------------------------------------------------------
    def _run(self, run_id: str) -> dict:
        try:
            return self._runs[run_id]
        except KeyError:
            raise UnknownRun(run_id) from None

    def _state(self, r: dict) -> tuple[int, str]:
        steps = r["spec"].loading.steps
        t = r["cancelled_at"] if r["cancelled_at"] is not None else self.clock()
        elapsed = t - r["t0"] - self.queue_s
        step = 0 if elapsed < 0 else min(steps, int(elapsed / self.step_s) if self.step_s > 0 else steps)
        if r["spec"].name.startswith("fail") and step >= 2 and not r["resumed"]:
            return 2, "failed"
        if r["cancelled_at"] is not None:
            return step, "cancelled"
        if elapsed < 0:
            return 0, "queued"
        return step, "finished" if step >= steps else "running"
