"""Incremental Newton-Raphson driver with cut-back, stagnation detection and tangent reuse.

Equilibrium at load factor lambda, with u = T a + g(lambda) (:mod:`macro.constraints`):

    r(a) = T^T R(u),    R = f_int(u) - f_ext(u),
    (T^T (K_int - K_load) T) da = -r,      K_int from D = dP/dF (no extra geometric stiffness).

Convergence is measured by the relative residual rho = |r| / max(|f_int|, |f_ext|) (full
vectors, so the prestress sets the scale from step 0 on). A step (lambda_n -> lambda_n + dlambda):

1. predictor (``predictor = "tangent"``): the free dofs follow the linear response of the last
   tangent to the prescribed increment, da = -(T^T K T)^-1 T^T (R_n + K dg); otherwise only the
   prescribed dofs move;
2. iterate: evaluate the material at the trial F (always from the committed state), stop when
   rho <= tol. A material point that reports ``converged = False``, a non-finite stress, a singular
   matrix, rho > divergence_factor rho_0, or the iteration cap with rho above floor_tol and the
   noise fail the step. Stagnation: after an update made with a fresh tangent, rho_k >
   stagnation_ratio rho_(k-1) means the material's noise floor is reached; the step is accepted
   when rho_k <= floor_tol, or when rho_k <= noise_factor rho_noise, the residual the material's
   standard error of P alone produces (an ensemble of cells per point; ``accepted_by =
   "noise"``), else it fails. A step that fails for any reason but had an iterate at or below floor_tol is
   accepted at that iterate instead (evaluated again: the same trial F, the same response).
   After an update with a reused tangent, the same symptom only forces a fresh D;
3. on success: ``material.commit()``, record the outputs; after ``easy_steps`` steps in a row with
   at most ``easy_iterations`` corrections the increment grows by ``growth_factor`` up to
   ``max_growth`` times the nominal 1/steps (1 by default: the nominal step); a step that needed
   more than ``hard_iterations`` corrections (when set) makes the next one smaller by
   ``cutback_factor``, not below ``min_fraction`` of the nominal step: adaptive load steps, large
   where the response is smooth, small near a peak. On failure: nothing is committed, the increment is multiplied by
   ``cutback_factor``; more than ``max_cutbacks`` consecutive failures end the run (status
   ``failed``, outputs so far kept), unless ``accept_tol`` is set and one of the step's attempts
   had an iterate at residual <= accept_tol: the one that got furthest is then committed at that
   iterate (``accepted_by = "forced"``, counted in ``n_forced``) and the next step starts from
   the nominal increment. Before forcing or failing, a material that can grow its ensemble of
   cells (``grow()``, optional) does so, and the step is tried again from the nominal increment.

Tangent reuse (modified Newton, ``tangent_reuse = m > 0``): a D serves up to m + 1 solves,
across iterations and steps (the predictor counts as a solve) before the material is asked for a
new one; ``m = 0`` asks for D at every evaluation (full Newton).

Step 0 evaluates the material at F = I: its P(I) (about -sigma0 I) against the boundary pressure
gives the step-0 residual, reported and logged, and the state at F = I is committed; a reference
state the material cannot evaluate (a point not converged) is an error.
"""

from __future__ import annotations

import logging
import time
import warnings
from dataclasses import dataclass
from typing import Callable

import numpy as np
import scipy.sparse.linalg as spla

from .assembly import Kinematics, internal_force, kinematics, stiffness
from .element import geometry
from .loads import pressure_force, pressure_stiffness
from .material import Material, MaterialResponse
from .problem import Problem
from .results import FEMResult, StepRecord, mean_measures
from .spec import SolverSpec

__all__ = ["solve", "CHECKPOINT_KEYS"]

CHECKPOINT_KEYS = (
    "lam",
    "dlam",
    "easy",
    "cut_run",
    "n_cut",
    "dem_steps",
    "step0",
    "n_records",
    "n_evaluations",
    "n_tangents",
    "D_age",
    "a",
    "P",
    "D",
    "D_keep",
)

log = logging.getLogger(__name__)


@dataclass
class _State:
    """A trial or committed point of the path."""

    a: np.ndarray
    u: np.ndarray
    kin: Kinematics
    resp: MaterialResponse
    R: np.ndarray
    f_int: np.ndarray
    rho: float


@dataclass
class _Attempt:
    ok: bool
    state: _State | None
    residuals: list
    iterations: int
    evaluations: int
    tangents: int
    accepted_by: str = ""
    reason: str = ""
    dem_steps: int = 0
    best_rho: float = float("inf")  # lowest residual among the attempt's evaluated iterates
    best_a: np.ndarray | None = None  # and its free dofs (for solver.accept_tol)


class _Newton:
    """Holds the problem's fixed arrays and the tangent kept for reuse."""

    def __init__(self, problem: Problem, material: Material, opts: SolverSpec):
        self.problem, self.material, self.opts = problem, material, opts
        mesh = problem.mesh
        self.mesh = mesh
        self.geom = geometry(mesh)
        self.cons = problem.constraints()
        self.n_dofs = mesh.n_dofs
        self.ne = mesh.n_elements
        self.K_load = pressure_stiffness(mesh.n_nodes, problem.pressure_segments, problem.pressure)
        self.D_keep: np.ndarray | None = None
        self.D_age = 0  # solves already made with D_keep
        self._noise_w: np.ndarray | None = None
        self.n_evaluations = 0
        self.n_tangents = 0

    # ---- pieces -----------------------------------------------------------------------
    def evaluate(self, a: np.ndarray, lam: float, need_D: bool) -> tuple[_State | None, str, int]:
        u = self.cons.expand(a, lam)
        kin = kinematics(self.geom, u, self.opts.fbar)
        Fm = kin.F_mat.reshape(-1, 2, 2)
        if not np.all(np.isfinite(Fm)) or np.any(Fm[:, 0, 0] * Fm[:, 1, 1] - Fm[:, 0, 1] * Fm[:, 1, 0] <= 0.0):
            return None, "inverted element (det F <= 0)", 0
        self.n_evaluations += 1
        self.n_tangents += int(need_D)
        resp = self.material.evaluate(Fm, need_D)
        dem_steps = int(resp.info.get("dem_steps", 0)) if isinstance(resp.info, dict) else 0
        n = self.mesh.n_points
        if resp.P.shape != (n, 2, 2):
            raise ValueError(f"material returned P of shape {resp.P.shape}, expected ({n}, 2, 2)")
        if need_D and (resp.D is None or resp.D.shape != (n, 2, 2, 2, 2)):
            raise ValueError(f"material must return D of shape ({n}, 2, 2, 2, 2) when need_tangent=True")
        conv = np.asarray(resp.converged, dtype=bool)
        if not conv.all():
            return None, f"material did not converge at {int((~conv).sum())} of {n} points", dem_steps
        if not np.all(np.isfinite(resp.P)) or (resp.D is not None and not np.all(np.isfinite(resp.D))):
            return None, "material returned non-finite values", dem_steps
        return self.state_from(a, u, kin, resp), "", dem_steps

    def noise_weights(self, kin: Kinematics) -> np.ndarray:
        """|T^T b_(g, iJ)|^2 for every point g and stress component iJ, b the internal force of a
        unit P_iJ at g: independent stress errors of standard deviation se_(g, iJ) give a reduced
        residual of expected norm sqrt(sum se^2 |T^T b|^2). Fixed by the reference geometry
        (total Lagrangian), so computed once (per call with F-bar, whose weights follow F)."""
        if self._noise_w is not None and kin.alpha is None:
            return self._noise_w
        n = self.mesh.n_points
        w = np.zeros((n, 2, 2))
        unit = np.zeros((n, 2, 2))
        for g in range(n):
            for i in range(2):
                for J in range(2):
                    unit[g, i, J] = 1.0
                    f = internal_force(self.geom, kin, unit.reshape(self.ne, 4, 2, 2), self.n_dofs)
                    w[g, i, J] = float(np.sum(self.cons.reduce(f) ** 2))
                    unit[g, i, J] = 0.0
        if kin.alpha is None:
            self._noise_w = w
        return w

    def noise_residual(self, st: "_State") -> float:
        """The relative residual the standard error of P alone produces (0 without it)."""
        se = getattr(st.resp, "P_se", None)
        if se is None:
            return 0.0
        ref = max(float(np.linalg.norm(st.f_int)), 1e-300)
        return float(np.sqrt(np.sum(np.asarray(se) ** 2 * self.noise_weights(st.kin)))) / ref

    def noise_note(self, st: "_State") -> str:
        """What the noise said of a stagnated step that failed: its residual and the acceptance
        bound, or that the material measures none (one cell per Gauss point)."""
        if getattr(st.resp, "P_se", None) is None:
            return (
                "; the material measures no noise to accept it at (one cell per Gauss point:"
                " material.cells >= 2 measures it)"
            )
        nr = self.noise_residual(st)
        if self.opts.noise_factor <= 0.0:
            return f"; noise residual {nr:.3e}, acceptance at the noise off (noise_factor 0)"
        return f"; above noise_factor {self.opts.noise_factor:g} x the noise residual {nr:.3e}"

    def state_from(self, a: np.ndarray, u: np.ndarray, kin: Kinematics, resp: MaterialResponse) -> _State:
        """Residuals of a point of the path from its material response (no material call)."""
        P = resp.P.reshape(self.ne, 4, 2, 2)
        f_int = internal_force(self.geom, kin, P, self.n_dofs)
        x = self.mesh.X + u.reshape(-1, 2)
        f_ext = pressure_force(x, self.problem.pressure_segments, self.problem.pressure)
        R = f_int - f_ext
        r = self.cons.reduce(R)
        ref = max(float(np.linalg.norm(f_int)), float(np.linalg.norm(f_ext)))
        rn = float(np.linalg.norm(r))
        rho = rn / ref if ref > 0.0 else (0.0 if rn == 0.0 else np.inf)
        return _State(a=a, u=u, kin=kin, resp=resp, R=R, f_int=f_int, rho=rho)

    def restore(self, a: np.ndarray, lam: float, P: np.ndarray, D: np.ndarray | None) -> _State:
        u = self.cons.expand(a, lam)
        kin = kinematics(self.geom, u, self.opts.fbar)
        resp = MaterialResponse(P=P, D=D, converged=np.ones(self.mesh.n_points, dtype=bool), info={})
        return self.state_from(a, u, kin, resp)

    def full_tangent(self, st: _State, D: np.ndarray):
        P = st.resp.P.reshape(self.ne, 4, 2, 2)
        K = stiffness(self.geom, st.kin, P, D.reshape(self.ne, 4, 2, 2, 2, 2), self.n_dofs)
        return K - self.K_load

    def reduced_solve(self, K, rhs: np.ndarray) -> np.ndarray | None:
        if self.cons.n_free == 0:
            return np.zeros(0)
        A = self.cons.project(K)
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("error")
                x = spla.splu(A).solve(rhs)
        except (RuntimeError, Warning):
            return None
        return x if np.all(np.isfinite(x)) else None

    def need_tangent(self, force: bool) -> bool:
        m = self.opts.tangent_reuse
        return m == 0 or force or self.D_keep is None or self.D_age > m

    # ---- one load step ----------------------------------------------------------------
    def step(self, committed: _State, lam0: float, lam1: float) -> _Attempt:
        o = self.opts
        a = committed.a.copy()
        if o.predictor == "tangent" and self.D_keep is not None and self.cons.n_free > 0:
            K = self.full_tangent(committed, self.D_keep)
            dg = self.cons.g(lam1) - self.cons.g(lam0)
            da = self.reduced_solve(K, -self.cons.reduce(committed.R + K @ dg))
            self.D_age += 1
            if da is not None:
                a = a + da
        hist: list[float] = []
        it = evals = tangents = dem = 0
        fresh_update = True
        force_D = False
        best = [float("inf"), None]
        while True:
            need_D = self.need_tangent(force_D)
            st, why, ds = self.evaluate(a, lam1, need_D)
            evals += 1
            tangents += int(need_D)
            dem += ds

            def fail(why: str) -> _Attempt:
                # the attempt's best iterate within floor_tol is accepted at once (as a stagnation
                # at the floor would be) rather than cut back: a noisy material's residual can
                # rise again past it (seen past the biaxial's peak: best 6.9e-3, last 1.7e-2)
                if best[1] is not None and best[0] <= o.floor_tol:
                    if st is not None and np.array_equal(best[1], a):
                        return _Attempt(True, st, hist, it, evals, tangents, accepted_by="floor", dem_steps=dem)
                    sb, _, db = self.evaluate(best[1], lam1, True)  # the same trial F: the same response
                    if sb is not None and sb.rho <= o.floor_tol:
                        if sb.resp.D is not None:
                            self.D_keep, self.D_age = sb.resp.D, 0
                        return _Attempt(
                            True,
                            sb,
                            hist + [sb.rho],
                            it,
                            evals + 1,
                            tangents + 1,
                            accepted_by="floor",
                            dem_steps=dem + db,
                        )
                return _Attempt(
                    False, None, hist, it, evals, tangents, reason=why, dem_steps=dem, best_rho=best[0], best_a=best[1]
                )

            if st is None:
                return fail(why)
            if st.resp.D is not None:
                self.D_keep, self.D_age, force_D = st.resp.D, 0, False
            rho = st.rho
            hist.append(rho)
            if rho < best[0]:
                best = [rho, a.copy()]
            log.debug("  lambda=%.6g it=%d rho=%.3e tangent=%s", lam1, it, rho, need_D)
            done = lambda by: _Attempt(True, st, hist, it, evals, tangents, accepted_by=by, dem_steps=dem)  # noqa: E731
            if rho <= o.tol:
                return done("tol")
            # acceptance at the measured noise, only where Newton stops making progress (as at
            # the floor): an ensemble's standard error of P is mostly its cells' spread, which
            # Newton balances, so a step within it is not accepted before Newton has tried
            at_noise = o.noise_factor > 0.0 and rho <= o.noise_factor * self.noise_residual(st)
            if not np.isfinite(rho):
                return fail("non-finite residual")
            if it > 0 and rho > o.divergence_factor * hist[0]:
                return fail(f"diverged (residual {rho:.3e} > {o.divergence_factor:g} x {hist[0]:.3e})")
            if it > 0 and rho > o.stagnation_ratio * hist[-2]:
                if fresh_update:
                    if rho <= o.floor_tol:
                        return done("floor")
                    if at_noise:
                        return done("noise")
                    return fail(f"stagnated at residual {rho:.3e} > floor_tol {o.floor_tol:g}" + self.noise_note(st))
                force_D = True  # a reused tangent may be the culprit: refresh it first
            if it >= o.max_iter:
                if rho <= o.floor_tol:
                    return done("floor")
                if at_noise:
                    return done("noise")
                return fail(f"no convergence in {o.max_iter} iterations (residual {rho:.3e})")
            r = self.cons.reduce(st.R)
            da = self.reduced_solve(self.full_tangent(st, self.D_keep), -r)
            if da is None:
                return fail("singular tangent")
            fresh_update = self.D_age == 0
            self.D_age += 1
            a = a + da
            it += 1


def _forced(nw: _Newton, tried: list, accept_tol: float | None):
    """``solver.accept_tol``: after a step's last cut-back, the failed attempt that got furthest
    (largest load factor) with an iterate at residual <= accept_tol is taken at that iterate,
    evaluated once more with D (the same trial F, so the same response) and returned as
    ``(lam1, attempt)``; None when the option is off or no attempt qualifies."""
    if accept_tol is None:
        return None
    ok = [t for t in tried if t[1] <= accept_tol]
    if not ok:
        return None
    lam1, _, a = max(ok, key=lambda t: t[0])
    st, _, ds = nw.evaluate(a, lam1, True)
    if st is None or st.rho > accept_tol:
        return None
    nw.D_keep, nw.D_age = st.resp.D, 0
    return lam1, _Attempt(True, st, [st.rho], 0, 1, 1, accepted_by="forced", dem_steps=ds)


def _record(
    nw: _Newton,
    st: _State,
    index: int,
    lam: float,
    dlam: float,
    att: _Attempt | None,
    cutbacks: int,
    store_fields: bool,
    detq_fn,
) -> StepRecord:
    mesh, prob = nw.mesh, nw.problem
    F = st.kin.F.reshape(-1, 2, 2)
    Fm = st.kin.F_mat.reshape(-1, 2, 2)
    P = st.resp.P
    m = mean_measures(F, Fm, P, nw.geom.dV.reshape(-1))
    nodes = prob.platen_nodes
    c = prob.platen_component
    if nodes.size:
        Rn = st.R.reshape(-1, 2)[nodes]
        react = Rn.sum(axis=0)
        disp = float(st.u.reshape(-1, 2)[nodes, c].mean())
        x = mesh.X[nodes] + st.u.reshape(-1, 2)[nodes]
        length = float(np.linalg.norm(x[-1] - x[0]))
        pstress = float(react[c] / length) if length > 0 else float("nan")
    else:
        react, disp, pstress = np.zeros(2), 0.0, float("nan")
    D = st.resp.D
    rec_fn = getattr(nw.material, "recorded_tangent", None)
    if rec_fn is not None:  # the material records its own tangent (det Q), maybe not Newton's
        D = rec_fn(index)
    detq = detq_fn(D) if (detq_fn is not None and D is not None) else None
    return StepRecord(
        index=index,
        load_factor=float(lam),
        increment=float(dlam),
        iterations=att.iterations if att else 0,
        residuals=list(att.residuals) if att else [st.rho],
        accepted_by=att.accepted_by if att else "initial",
        cutbacks=cutbacks,
        evaluations=att.evaluations if att else 1,
        tangent_evaluations=att.tangents if att else int(D is not None),
        E=m["E"],
        sigma=m["sigma"],
        E_v=m["E_v"],
        p=m["p"],
        q=m["q"],
        reaction=float(react[c]),
        reaction_vector=np.asarray(react, dtype=np.float64),
        displacement=disp,
        platen_stress=pstress,
        F=Fm.copy() if store_fields else None,
        P=P.copy() if store_fields else None,
        D=(None if D is None else D.copy()) if store_fields else None,
        detq=detq,
        info=dict(st.resp.info) if isinstance(st.resp.info, dict) else {},
        P_se=None if getattr(st.resp, "P_se", None) is None else np.array(st.resp.P_se),
        noise_residual=nw.noise_residual(st),
        u=st.u.reshape(-1, 2).copy() if store_fields else None,
    )


@dataclass
class _Path:
    """Where the load stepper is: with the committed material states and the kept tangent, this
    is everything a checkpoint holds (:data:`CHECKPOINT_KEYS`)."""

    lam: float = 0.0  # committed load factor
    dlam: float = 0.0  # the next increment
    easy: int = 0  # easy steps in a row
    cut_run: int = 0  # consecutive cut-backs of the step in hand
    n_cut: int = 0
    n_forced: int = 0
    dem_steps: int = 0
    step0: float = 0.0  # the step-0 residual
    n_records: int = 0


class _LoadStepper:
    """Drives lambda from the committed state to 1: one attempt per :meth:`advance`, cut-back and
    forced acceptance on failure, the increment adapted on success; its state is the checkpoint."""

    def __init__(self, problem, material, opts, detq_fn, store_fields, callback, checkpoint):
        self.problem, self.material, self.opts = problem, material, opts
        self.detq_fn, self.store_fields = detq_fn, store_fields
        self.callback, self.on_checkpoint = callback, checkpoint
        self.nw = _Newton(problem, material, opts)
        self.dlam_nom = 1.0 / problem.steps
        self.dlam_max = opts.max_growth * self.dlam_nom  # easy stretches may grow past nominal
        self.path = _Path(dlam=self.dlam_nom)
        self.records: list[StepRecord] = []
        self.committed: _State | None = None
        self.tried: list[tuple[float, float, np.ndarray]] = []  # this step's failures: (lam1, best rho, dofs)
        self.status, self.message = "finished", "reached load factor 1"

    # ---- records and checkpoints ---------------------------------------------------------
    def emit(self, rec: StepRecord) -> None:
        self.path.n_records += 1
        self.records.append(rec)
        if self.callback is not None:
            self.callback(rec)

    def checkpoint(self) -> dict:
        """The solver state after a committed step, as numbers and float64 arrays."""
        p, nw, st = self.path, self.nw, self.committed
        D = st.resp.D
        return {
            "lam": float(p.lam),
            "dlam": float(p.dlam),
            "easy": int(p.easy),
            "cut_run": int(p.cut_run),
            "n_cut": int(p.n_cut),
            "dem_steps": int(p.dem_steps),
            "step0": float(p.step0),
            "n_forced": int(p.n_forced),
            "n_records": int(p.n_records),
            "n_evaluations": int(nw.n_evaluations),
            "n_tangents": int(nw.n_tangents),
            "D_age": int(nw.D_age),
            "a": np.array(st.a, dtype=np.float64),
            "P": np.array(st.resp.P, dtype=np.float64),
            "D": None if D is None else np.array(D, dtype=np.float64),
            "D_keep": None if nw.D_keep is None else np.array(nw.D_keep, dtype=np.float64),
        }

    def save(self) -> None:
        if self.on_checkpoint is not None:
            self.on_checkpoint(self.checkpoint())

    # ---- the two ways to begin -----------------------------------------------------------
    def start(self) -> None:
        """Step 0: the material at F = I, committed, recorded and checkpointed."""
        nw = self.nw
        st, why, dem_steps = nw.evaluate(np.zeros(nw.cons.n_free), 0.0, True)
        if st is None:
            raise ValueError(f"the reference state cannot be evaluated: {why}")
        nw.D_keep, nw.D_age = st.resp.D, 0
        log.info("%s: step-0 residual %.3e (prestress P(I) against the boundary pressure)", self.problem.name, st.rho)
        self.material.commit()
        self.emit(_record(nw, st, 0, 0.0, 0.0, None, 0, self.store_fields, self.detq_fn))
        self.path = _Path(dlam=self.dlam_nom, dem_steps=dem_steps, step0=st.rho, n_records=self.path.n_records)
        self.committed = st
        self.save()

    def resume(self, cp: dict) -> None:
        """Continue from a checkpoint (the material already holds the matching committed states)."""
        missing = [k for k in CHECKPOINT_KEYS if k not in cp]
        if missing:
            raise ValueError(f"resume: checkpoint lacks {missing}")
        nw = self.nw
        self.path = _Path(
            lam=float(cp["lam"]),
            dlam=float(cp["dlam"]),
            easy=int(cp["easy"]),
            cut_run=int(cp["cut_run"]),
            n_cut=int(cp["n_cut"]),
            n_forced=int(cp.get("n_forced", 0)),  # checkpoints older than solver.accept_tol lack it
            dem_steps=int(cp["dem_steps"]),
            step0=float(cp["step0"]),
            n_records=int(cp["n_records"]),
        )
        nw.n_evaluations, nw.n_tangents = int(cp["n_evaluations"]), int(cp["n_tangents"])
        nw.D_keep = None if cp["D_keep"] is None else np.asarray(cp["D_keep"], dtype=np.float64)
        nw.D_age = int(cp["D_age"])
        D = None if cp["D"] is None else np.asarray(cp["D"], dtype=np.float64)
        self.committed = nw.restore(
            np.asarray(cp["a"], dtype=np.float64), self.path.lam, np.asarray(cp["P"], dtype=np.float64), D
        )
        log.info("%s: resumed at load factor %.6g (record %d)", self.problem.name, self.path.lam, self.path.n_records)

    # ---- one step ------------------------------------------------------------------------
    def advance(self) -> bool:
        """One attempt from the committed state; False once the run has failed."""
        p, nw = self.path, self.nw
        p.dlam = min(p.dlam, 1.0 - p.lam)
        lam1 = 1.0 if 1.0 - (p.lam + p.dlam) < 1e-9 * self.dlam_nom else p.lam + p.dlam
        D_start, age_start = nw.D_keep, nw.D_age
        att = nw.step(self.committed, p.lam, lam1)
        p.dem_steps += att.dem_steps
        if not att.ok:
            nw.D_keep, nw.D_age = D_start, age_start
            got = self._failed(att, lam1)
            if got is None:
                return self.status != "failed"
            lam1, att = got
        self._commit(att, lam1)
        return True

    def _failed(self, att: _Attempt, lam1: float):
        """A failed attempt: cut back, or after the last cut-back force or fail. Returns the
        forced ``(lam1, attempt)`` or None (cut back, or failed: see ``status``)."""
        p, opts = self.path, self.opts
        p.cut_run += 1
        p.n_cut += 1
        log.info(
            "%s: step lambda %.6g -> %.6g failed (%s; best iterate %.3e); cut-back %d",
            self.problem.name,
            p.lam,
            lam1,
            att.reason,
            att.best_rho,
            p.cut_run,
        )
        if att.best_a is not None:
            self.tried.append((lam1, att.best_rho, att.best_a))
        if p.cut_run <= opts.max_cutbacks:
            p.dlam *= opts.cutback_factor
            p.easy = 0
            return None
        grow = getattr(self.material, "grow", None)
        if grow is not None and grow():
            # a larger ensemble (macro.material: optional ``grow``): the step again, from the
            # nominal increment; its noise is measured from here on
            log.warning(
                "%s: step from load factor %.6g failed after %d cut-backs (%s): the material grew its "
                "ensemble; trying the step again",
                self.problem.name,
                p.lam,
                opts.max_cutbacks,
                att.reason,
            )
            p.cut_run, p.dlam, p.easy = 0, self.dlam_nom, 0  # advance() clips it to the end
            self.tried = []
            return None
        forced = _forced(self.nw, self.tried, opts.accept_tol)
        if forced is None:
            self.status = "failed"
            self.message = f"step from load factor {p.lam:.6g} failed after {opts.max_cutbacks} cut-backs: {att.reason}"
            if opts.accept_tol is not None:
                best = min((t[1] for t in self.tried), default=float("inf"))
                self.message += f" (best residual {best:.3e} > accept_tol {opts.accept_tol:g})"
            log.warning("%s: %s", self.problem.name, self.message)
            return None
        lam1, att = forced
        p.dem_steps += att.dem_steps
        p.n_forced += 1
        log.warning(
            "%s: step to load factor %.6g accepted at residual %.3e <= accept_tol %g after %d cut-backs (%s)",
            self.problem.name,
            lam1,
            att.state.rho,
            opts.accept_tol,
            opts.max_cutbacks,
            "an earlier iterate than the attempt's last, within floor_tol"
            if att.state.rho <= opts.floor_tol
            else "not in equilibrium to floor_tol",
        )
        return lam1, att

    def _commit(self, att: _Attempt, lam1: float) -> None:
        """Commit an accepted attempt, record it, adapt the next increment, checkpoint."""
        p, opts = self.path, self.opts
        self.tried = []
        self.material.commit()
        self.committed = att.state
        rec = _record(
            self.nw, att.state, p.n_records, lam1, lam1 - p.lam, att, p.cut_run, self.store_fields, self.detq_fn
        )
        self.emit(rec)
        log.info(
            "%s: lambda=%.6g iterations=%d (%s) residuals=%s",
            self.problem.name,
            lam1,
            att.iterations,
            att.accepted_by,
            " ".join(f"{r:.2e}" for r in att.residuals),
        )
        p.lam = lam1
        p.cut_run = 0
        p.easy = p.easy + 1 if att.iterations <= opts.easy_iterations else 0
        if att.accepted_by == "forced":
            p.dlam, p.easy = self.dlam_nom, 0  # a forced step: start again from the nominal increment
        elif opts.hard_iterations is not None and att.iterations > opts.hard_iterations:
            p.dlam = max(p.dlam * opts.cutback_factor, min(p.dlam, opts.min_fraction * self.dlam_nom))
            p.easy = 0
        elif p.easy >= opts.easy_steps and p.dlam < self.dlam_max:
            p.dlam = min(p.dlam * opts.growth_factor, self.dlam_max)
            p.easy = 0
        self.save()

    def result(self, wall_time_s: float) -> FEMResult:
        p, nw = self.path, self.nw
        return FEMResult(
            scene=self.problem.name,
            status=self.status,
            message=self.message,
            steps=self.records,
            step0_residual=p.step0,
            wall_time_s=wall_time_s,
            n_evaluations=nw.n_evaluations,
            n_tangents=nw.n_tangents,
            n_cutbacks=p.n_cut,
            dem_steps=p.dem_steps,
            n_forced=p.n_forced,
            options=self.opts.model_dump(mode="json"),
        )


def solve(
    problem: Problem,
    material: Material,
    options: SolverSpec | None = None,
    detq_fn: Callable[[np.ndarray], dict] | None = None,
    store_fields: bool = True,
    callback: Callable[[StepRecord], None] | None = None,
    checkpoint: Callable[[dict], None] | None = None,
    resume: dict | None = None,
) -> FEMResult:
    """Run a displacement-controlled macro problem from lambda = 0 to 1.

    Parameters
    ----------
    problem : Problem
        Mesh, constraints, follower pressure, nominal steps, platen.
    material : Material
        Serves ``problem.mesh.n_points`` Gauss points (element-major, 4 per element).
    options : SolverSpec, optional
        Newton options; defaults of :class:`macro.spec.SolverSpec`.
    detq_fn : callable, optional
        ``detq_fn(D) -> dict`` with D (n_points, 2, 2, 2, 2), called at every output point where
        the accepted evaluation computed a tangent; stored in ``StepRecord.detq``.
    store_fields : bool
        Keep per-Gauss-point F, P, D in every record.
    callback : callable, optional
        Called with each new :class:`StepRecord` (progress).
    checkpoint : callable, optional
        Called after every committed step (step 0 included), right after ``callback``, with the
        solver state as a dict of numbers and float64 arrays (:data:`CHECKPOINT_KEYS`): the
        committed displacement dofs and load factor, the committed P and D, the kept tangent and
        its age, the step size, cut-back level and counters. With the material's committed
        states this is everything needed to continue.
    resume : dict, optional
        A dict produced by ``checkpoint``: the run continues from that committed step (the
        material must already hold the matching committed states); step 0 is not re-evaluated
        and records are emitted only for the new steps.

    Returns
    -------
    FEMResult
        Status ``finished`` or ``failed`` (with the outputs reached).
    """
    opts = options if options is not None else SolverSpec()
    if material.n_points != problem.mesh.n_points:
        raise ValueError(
            f"material.n_points ({material.n_points}) must equal the mesh's Gauss points "
            f"({problem.mesh.n_points} = 4 x {problem.mesh.n_elements} elements)"
        )
    t0 = time.perf_counter()
    stepper = _LoadStepper(problem, material, opts, detq_fn, store_fields, callback, checkpoint)
    if resume is None:
        stepper.start()
    else:
        stepper.resume(resume)
    while stepper.path.lam < 1.0 and stepper.advance():
        pass
    return stepper.result(time.perf_counter() - t0)
