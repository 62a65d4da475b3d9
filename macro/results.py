"""Per-step outputs of a macro run: plain dataclasses, a JSON-able dict and the mean measures.

Specimen means over the Gauss points (reference weights dV = w det J0, V = sum dV, current
volume v = sum J dV, J = det F), tension positive (docs/design.md section 1):

    sigma_mean = (1/v) sum sigma J dV,    sigma = P F_m^T / det F_m   (F_m: the F the material saw),
    E = (1/V) sum (F - I) dV            (mean nominal strain, = platen displacement / H for E_yy),
    E_v = v / V - 1                     (volumetric strain of the specimen, det F - 1 when uniform),
    p = -(s1 + s2) / 2,   q = (s1 - s2) / 2   (principal values of the symmetric part of sigma_mean;
                                               q/p = sin of the mobilised friction angle).

The platen reaction is the summed R = f_int - f_ext over the platen nodes [N/m, per unit
thickness]; ``platen_stress`` divides it by the current platen length.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["StepRecord", "FEMResult", "mean_measures", "p_q"]


def p_q(sigma: np.ndarray) -> tuple[float, float]:
    """Pressure and deviator of a 2 x 2 stress, from the principal values of its symmetric part.

    Returns
    -------
    p : float
        -(s1 + s2) / 2 [N/m], positive in compression.
    q : float
        (s1 - s2) / 2 >= 0 [N/m].
    """
    s = 0.5 * (sigma + sigma.T)
    c = 0.5 * (s[0, 0] + s[1, 1])
    r = float(np.hypot(0.5 * (s[0, 0] - s[1, 1]), s[0, 1]))
    return float(-c), r


def mean_measures(F: np.ndarray, F_mat: np.ndarray, P: np.ndarray, dV: np.ndarray) -> dict:
    """Volume averages of a deformed specimen.

    Parameters
    ----------
    F : (n, 2, 2) float64
        Compatible deformation gradients at the Gauss points.
    F_mat : (n, 2, 2) float64
        Deformation gradients the material saw (F-bar or F).
    P : (n, 2, 2) float64
        First Piola-Kirchhoff stresses at F_mat [N/m].
    dV : (n,) float64
        Reference integration weights [m^2].

    Returns
    -------
    dict
        ``E`` (2, 2), ``sigma`` (2, 2) [N/m], ``E_v``, ``p`` [N/m], ``q`` [N/m].
    """
    J = F[:, 0, 0] * F[:, 1, 1] - F[:, 0, 1] * F[:, 1, 0]
    Jm = F_mat[:, 0, 0] * F_mat[:, 1, 1] - F_mat[:, 0, 1] * F_mat[:, 1, 0]
    sig = np.einsum("piJ,pkJ->pik", P, F_mat) / Jm[:, None, None]
    V = dV.sum()
    v = (J * dV).sum()
    sigma = np.einsum("pik,p->ik", sig, J * dV) / v
    E = np.einsum("piJ,p->iJ", F - np.eye(2), dV) / V
    p, q = p_q(sigma)
    return {"E": E, "sigma": sigma, "E_v": float(v / V - 1.0), "p": p, "q": q}


@dataclass
class StepRecord:
    """One output point (index 0 is the prestressed initial state).

    Attributes
    ----------
    index : int
    load_factor : float
        lambda reached, in [0, 1].
    increment : float
        Accepted increment of lambda (after cut-backs).
    iterations : int
        Newton corrections (linear solves) in the step, predictor excluded.
    residuals : list[float]
        Relative residual |T^T R| / max(|f_int|, |f_ext|) after each material evaluation.
    accepted_by : str
        ``initial``, ``tol`` (below solver.tol), ``noise`` (within solver.noise_factor of the
        residual the ensemble's standard error of P produces), ``floor`` (stagnated below
        solver.floor_tol) or ``forced`` (solver.accept_tol).
    cutbacks : int
        Failed attempts of this step before the accepted one.
    evaluations, tangent_evaluations : int
        Material calls in the accepted attempt, and those that asked for D.
    E, sigma : (2, 2) float64
        Mean nominal strain and mean Cauchy stress [N/m].
    E_v, p, q : float
        Volumetric strain, pressure and deviator [N/m].
    reaction : float
        Platen reaction along the platen component [N/m].
    reaction_vector : (2,) float64
        Both components of the platen reaction [N/m].
    displacement : float
        Platen displacement along the platen component [m].
    platen_stress : float
        reaction / current platen length [N/m].
    F, P : (n_points, 2, 2) float64 or None
        Per Gauss point (element-major) deformation gradient seen by the material and its stress.
    D : (n_points, 2, 2, 2, 2) float64 or None
        Tangent computed at the accepted state (None when that evaluation did not ask for one).
    detq : dict or None
        Output of the ``detq_fn`` hook on D.
    info : dict
        Material diagnostics of the accepted evaluation.
    P_se : (n_points, 2, 2) float64 or None
        Standard error of P per point (ensembles of cells), None otherwise.
    noise_residual : float
        The relative residual the standard error of P alone produces (0 without ensembles):
        ``accepted_by = "noise"`` means the residual was within ``solver.noise_factor`` of it.
    u : (n_nodes, 2) float64 or None
        Nodal displacements [m] (with the fields: None without them).
    """

    index: int
    load_factor: float
    increment: float
    iterations: int
    residuals: list
    accepted_by: str
    cutbacks: int
    evaluations: int
    tangent_evaluations: int
    E: np.ndarray
    sigma: np.ndarray
    E_v: float
    p: float
    q: float
    reaction: float
    reaction_vector: np.ndarray
    displacement: float
    platen_stress: float
    F: np.ndarray | None = None
    P: np.ndarray | None = None
    D: np.ndarray | None = None
    detq: dict | None = None
    info: dict = field(default_factory=dict)
    P_se: np.ndarray | None = None
    noise_residual: float = 0.0
    u: np.ndarray | None = None

    def to_dict(self, include_fields: bool = True) -> dict:
        d = {
            "index": self.index,
            "load_factor": self.load_factor,
            "increment": self.increment,
            "iterations": self.iterations,
            "residuals": [float(r) for r in self.residuals],
            "accepted_by": self.accepted_by,
            "cutbacks": self.cutbacks,
            "evaluations": self.evaluations,
            "tangent_evaluations": self.tangent_evaluations,
            "E": self.E.tolist(),
            "sigma": self.sigma.tolist(),
            "E_v": self.E_v,
            "p": self.p,
            "q": self.q,
            "reaction": self.reaction,
            "reaction_vector": np.asarray(self.reaction_vector).tolist(),
            "displacement": self.displacement,
            "platen_stress": self.platen_stress,
            "detq": _jsonable(self.detq),
            "info": _jsonable(self.info),
            "noise_residual": float(self.noise_residual),
        }
        if include_fields:
            d["F"] = None if self.F is None else self.F.tolist()
            d["P"] = None if self.P is None else self.P.tolist()
            d["D"] = None if self.D is None else self.D.tolist()
        return d


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    return x


@dataclass
class FEMResult:
    """Outcome of a macro run.

    Attributes
    ----------
    scene : str
    status : str
        ``finished`` (lambda = 1 reached) or ``failed``.
    message : str
        Why it failed, or a summary.
    steps : list[StepRecord]
        Output points, step 0 first.
    step0_residual : float
        Relative residual of the prestressed reference state (prestress vs boundary pressure).
    wall_time_s : float
    n_evaluations, n_tangents, n_cutbacks : int
        Material calls, calls that asked for D, failed step attempts.
    n_forced : int
        Steps accepted above ``floor_tol`` by ``solver.accept_tol`` (their records say
        ``accepted_by = "forced"``; 0 when the option is off).
    dem_steps : int
        Sum of ``info["dem_steps"]`` reported by the material (0 for analytic materials).
    options : dict
        Solver options used.
    """

    scene: str
    status: str
    message: str
    steps: list
    step0_residual: float
    wall_time_s: float
    n_evaluations: int
    n_tangents: int
    n_cutbacks: int
    dem_steps: int = 0
    options: dict = field(default_factory=dict)
    n_forced: int = 0

    @property
    def finished(self) -> bool:
        return self.status == "finished"

    @property
    def final(self) -> StepRecord:
        return self.steps[-1]

    def curves(self) -> dict:
        """Lists with one entry per output point (docs/design.md section 5 ``curves``)."""
        s = self.steps
        return {
            "load_factor": [r.load_factor for r in s],
            "E": [r.E.tolist() for r in s],
            "sigma": [r.sigma.tolist() for r in s],
            "p": [r.p for r in s],
            "q": [r.q for r in s],
            "E_v": [r.E_v for r in s],
            "reaction": [r.reaction for r in s],
            "displacement": [r.displacement for r in s],
            "platen_stress": [r.platen_stress for r in s],
        }

    def newton(self) -> list:
        """Newton iterations per output point (0 for the initial state)."""
        return [r.iterations for r in self.steps]

    def to_dict(self, include_fields: bool = True) -> dict:
        """JSON-able summary; ``include_fields`` adds per-Gauss-point F, P, D per step."""
        return {
            "scene": self.scene,
            "status": self.status,
            "message": self.message,
            "step0_residual": self.step0_residual,
            "wall_time_s": self.wall_time_s,
            "n_evaluations": self.n_evaluations,
            "n_tangents": self.n_tangents,
            "n_cutbacks": self.n_cutbacks,
            "dem_steps": self.dem_steps,
            "options": _jsonable(self.options),
            "curves": self.curves(),
            "newton": self.newton(),
            "forced_steps": [i for i, r in enumerate(self.steps) if r.accepted_by == "forced"],
            "residuals": [[float(x) for x in r.residuals] for r in self.steps],
            "steps": [r.to_dict(include_fields) for r in self.steps],
        }
