"""Micro-scale stability study: det Q of the DEM tangent along direct element tests.

Paper section 4 (figures 5 to 8) and docs/design.md section 2. A direct DEM element test (biaxial by
default; any of ``worker.element.TESTS``) is run from a prepared sample as a continuous
quasi-static drive and sampled every reference increment dE of its loading parameter (axial
strain, or shear strain for ``shear``). At M of the K = strain / dE samples, k, the path state
S_k is taken as the committed state and the next sample's deformation gradient as the trial,

    F_n = F(S_k),   F_{n+1} = F(S_{k+1})      (the full F observed along the mixed-control path),

and the Gauss-point recipe of :mod:`worker.gauss` is applied: a base run S_k -> F_{n+1} (relaxed),
then, per setting (df, eps), the rate tangent (paper eq. 2.12-2.13) from the base state,

    F_V = F_{n+1} + df (F_{n+1} - F_n),   D_iJkL = (P(F_V + eps Delta^kL) - P(F_V)) / eps,

so in this study the variation step df is relative to dE: the variation is df * dE in the
loading parameter. The acoustic tensor's minimum (``worker.acoustic.min_detq``) flags a point
unstable when min det Q <= noise band. The base run does not depend on (df, eps) and is shared by
all settings of a point; the tangent runs are the farm decomposition of
:func:`worker.gauss.evaluate_point` and give the same bits.

Settings swept (defaults follow the paper): specimen size N (400, 1024, 3025, 4900) at df = 0.01,
eps = 2e-5 (fig. 5, 6); df in (0.05 .. 1) at eps = 2e-6 (fig. 7) and eps in (2e-6 .. 2e-3) at
df = 0.01 (fig. 8), both on one size (paper: 3025). A stress test of the tangent itself repeats
two points (the first one, elastic, and the one nearest the peak of q/p) with other
perturbations eps, inertial numbers, relaxation tolerances, and compares seeds.

A base run relaxes the flowing path state at fixed F. Near the critical state a relaxed cell can
unjam there (its pressure drops to about 0, z to about 0): D is then about 0 and det Q <= noise
although no band forms. Such points are ``collapsed`` (base pressure < collapse_p sigma0) and
counted apart: ``unstable`` counts every det Q <= noise, ``unstable_rigid`` only rigid base states.

Per point the study also records the micro-structure of the base state: coordination, sliding
fraction, the fabric tensor of contact normals phi = <n (x) n> over force-carrying contacts with
its anisotropy a = 2 (phi_1 - phi_2) (phi = (I + a [[cos 2t, sin 2t], [sin 2t, -cos 2t]]) / 2,
Rothenburg & Bathurst) and major direction, and the condensed tangent (:mod:`worker.condensed`)
with its det Q as the elastic reference.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

from . import acoustic, element, gauss, rve
from .catalog import LOADING_DIRECTION
from .params import check_relax_damping, check_relax_fire
from .state import RVEState

__all__ = [
    "StudySettings",
    "LOAD_DIRECTION",
    "fabric",
    "point_indices",
    "element_path",
    "evaluate_points",
    "stress_test",
    "run_study",
    "setting_label",
    "classify_points",
    "count_unstable",
    "summarise",
    "estimate_wall_time",
    "PartCache",
    "PROTOCOLS",
    "seed_statistics",
    "fit_inv_sqrt_n",
    "fe2_detq",
    "seed_sigma",
    "fe2_unstable_count",
    "merge_results",
]

log = logging.getLogger(__name__)

LOAD_DIRECTION = LOADING_DIRECTION
"""Loading direction of each element test (the Gauss options' fallback direction; worker.catalog)."""


def _tuple_of(name, vals, typ, positive=True):
    try:
        out = tuple(typ(v) for v in vals)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: must be a list of {typ.__name__}s, got {vals!r}") from None
    if not out:
        raise ValueError(f"{name}: must not be empty")
    for v in out:
        if typ is float and not math.isfinite(v):
            raise ValueError(f"{name}: entries must be finite, got {v}")
        if positive and not v > 0:
            raise ValueError(f"{name}: entries must be > 0, got {v}")
    return out


PROTOCOLS = ("relaxed", "driven")
"""``relaxed``: every run ends in a relaxation at fixed F (the base state is the path state
relaxed at F_{n+1}); ``driven``: no run relaxes, the base state is the flowing state the drive
reaches at F_{n+1} at the iteration inertial number, the variation and the perturbations drive on
from it at the tangent one, and eps is relative to the variation (module docstring)."""

DRIVEN_EPS_RELATIVE = 0.01
"""The driven protocol's eps / (df max|dF|) unless set: eps well inside the variation."""

DRIVEN_EPS_RELATIVE_LIST = (1.0e-3, 1.0e-2, 1.0e-1, 1.0)
"""The driven protocol's eps sweep (figure 8) and the eps variants of its stress test: eps /
(df max|dF|), from well inside the variation to as large as it."""

DRIVEN_DF = 1.0
"""The driven protocol's variation factor unless set (``rvefarm stability``): df dE = dE, an
elasto-plastic variation past the contacts' elastic range."""


@dataclass(frozen=True)
class StudySettings:
    """Settings of the stability study (validated on construction; SI units, strains [-]).

    Attributes
    ----------
    test : element test, one of ``worker.element.TESTS`` (default "biaxial").
    strain : final loading parameter (axial or shear strain), magnitude, in (0, 0.9).
    dE : reference increment of the loading parameter between samples (default 1e-3: 100
        samples to 10 %, the step of a 100-step FE2 run); df is relative to it.
    points : M, number of sample points at which tangents are computed (evenly spaced).
    sizes, seeds : specimen sizes N and sample seeds of the size sweep (every N with every seed).
    df, eps : the size sweep's setting (paper: 0.01, 2e-5).
    df_list, df_list_eps : the variation sweep (paper fig. 7: 0.05 .. 1 at eps = 2e-6).
    eps_list, eps_list_df : the perturbation sweep (paper fig. 8: 2e-6 .. 2e-3 at df = 0.01).
    sweep_n : size of the df and eps sweeps and of the stress test (paper: 3025), first seed.
    inertial_iter, inertial_tangent : inertial numbers of base and tangent runs.
    tol : relaxation tolerance of every run (None: the DEM parameter ``tol``).
    condensed : also compute the condensed tangent at every base state.
    stress : run the stress test of the tangent.
    stress_eps, stress_inertial, stress_tol : its variants (inertial: tangent inertial numbers,
        the iteration one is 10 times larger, as in the paper's ranges).
    rel_noise : noise band of det Q relative to max|D|^2 (``worker.acoustic``).
    relax_damping : local damping alpha of the relaxations ending base and tangent runs (0: none).
    relax_fire : FIRE relaxation (Bitzek et al. 2006) of those relaxations instead of plain
        dynamics (``tangent.relax_fire``, docs/gauss.md).
    collapse_p : a base state whose pressure after relaxation is below collapse_p * sigma0 is
        ``collapsed`` (it unjammed at fixed F); its det Q <= noise is counted apart
        (``unstable_rigid`` excludes it).
    sweeps : run the df and eps sweeps (False: the size sweep alone, figures 5 and 6; pieces
        already in a part cache are shared with the full study).
    protocol : ``relaxed`` or ``driven`` (:data:`PROTOCOLS`).
    eps_relative, eps_floor, eps_cap : eps = eps_relative * df * max|F_{n+1} - F_n| within
        [eps_floor, eps_cap] (the driven protocol's default: :data:`DRIVEN_EPS_RELATIVE`); None:
        the absolute eps of each setting.
    eps_relative_list : the driven protocol's eps sweep (figure 8) and the eps variants of its
        stress test, as values of eps / (df max|dF|) at ``eps_list_df`` (an absolute eps would be
        replaced by the relative one; :data:`DRIVEN_EPS_RELATIVE_LIST`). The relaxed protocol
        sweeps ``eps_list`` and ``stress_eps``; the driven one has no relaxation, so no
        ``stress_tol`` variants.
    unstable_se : with several seeds, a point counts as unstable beyond the noise where the
        seeds' mean normalised det Q + unstable_se * its standard error < 0.
    """

    test: str = "biaxial"
    strain: float = 0.1
    dE: float = 1.0e-3
    points: int = 20
    sizes: tuple = (400, 1024, 3025, 4900)
    seeds: tuple = (1,)
    df: float = 0.01
    eps: float = 2.0e-5
    df_list: tuple = (0.05, 0.1, 0.2, 0.5, 1.0)
    df_list_eps: float = 2.0e-6
    eps_list: tuple = (2.0e-6, 2.0e-5, 2.0e-4, 2.0e-3)
    eps_list_df: float = 0.01
    sweep_n: int = 3025
    inertial_iter: float = 1.5e-3
    inertial_tangent: float = 1.5e-4
    tol: float | None = None
    relax_damping: float = 0.0  # local damping of the relaxations ending the Gauss-point runs
    relax_fire: bool = False  # FIRE in those relaxations
    condensed: bool = True
    stress: bool = True
    stress_eps: tuple = (2.0e-7, 2.0e-6, 2.0e-5, 2.0e-4)
    stress_inertial: tuple = (5.0e-5, 1.2e-4, 1.5e-4, 2.1e-4, 5.0e-4)
    stress_tol: tuple = (1.0e-4, 1.0e-5, 1.0e-6, 1.0e-7)
    rel_noise: float = acoustic.DEFAULT_REL_NOISE
    collapse_p: float = 0.1
    sweeps: bool = True  # False: the size sweep only (no df / eps sweeps: figures 5 and 6 alone)
    protocol: str = "relaxed"  # PROTOCOLS: relaxed base states, or the driven, flowing ones
    eps_relative: float | None = None  # eps = eps_relative df max|dF| in [eps_floor, eps_cap]; driven: 0.01
    eps_floor: float = 2.0e-7
    eps_cap: float = 1.0e-3
    eps_relative_list: tuple = DRIVEN_EPS_RELATIVE_LIST
    unstable_se: float = 2.0  # a point is unstable beyond the noise where mean + unstable_se * se < 0

    def __post_init__(self):
        if self.test not in element.TESTS:
            raise ValueError(f"test: must be one of {element.TESTS}, got {self.test!r}")
        if self.protocol not in PROTOCOLS:
            raise ValueError(f"protocol: must be one of {PROTOCOLS}, got {self.protocol!r}")
        for name in ("eps_floor", "eps_cap", "unstable_se") + (
            ("eps_relative",) if self.eps_relative is not None else ()
        ):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not v > 0:
                raise ValueError(f"{name}: must be a finite number > 0, got {v!r}")
            object.__setattr__(self, name, float(v))
        if self.eps_floor > self.eps_cap:
            raise ValueError(f"eps_floor: {self.eps_floor} exceeds eps_cap {self.eps_cap}")
        if self.protocol == "driven" and self.eps_relative is None:
            object.__setattr__(self, "eps_relative", DRIVEN_EPS_RELATIVE)
        for name in (
            "strain",
            "dE",
            "df",
            "eps",
            "df_list_eps",
            "eps_list_df",
            "inertial_iter",
            "inertial_tangent",
            "rel_noise",
            "collapse_p",
        ):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not v > 0:
                raise ValueError(f"{name}: must be a finite number > 0, got {v!r}")
            object.__setattr__(self, name, float(v))
        if not self.strain < 0.9:
            raise ValueError(f"strain: must be < 0.9, got {self.strain}")
        if not isinstance(self.relax_damping, (int, float)):  # numbers only, as every field here
            raise ValueError(f"relax_damping: must be a number in [0, 1), got {self.relax_damping!r}")
        object.__setattr__(self, "relax_damping", check_relax_damping(self.relax_damping))
        object.__setattr__(self, "relax_fire", check_relax_fire(self.relax_fire))
        K = self.strain / self.dE
        if abs(K - round(K)) > 1e-6 * K or round(K) < 2:
            raise ValueError(f"dE: strain / dE must be an integer >= 2, got {self.strain} / {self.dE} = {K:.6g}")
        if isinstance(self.points, bool) or not isinstance(self.points, (int, np.integer)) or self.points < 1:
            raise ValueError(f"points: must be an integer >= 1, got {self.points!r}")
        object.__setattr__(self, "points", int(self.points))
        for name in ("sizes", "seeds"):
            vals = _tuple_of(name, getattr(self, name), int, positive=(name == "sizes"))
            object.__setattr__(self, name, tuple(sorted(set(vals), key=vals.index)))
        for name in ("df_list", "eps_list", "stress_eps", "stress_inertial", "stress_tol", "eps_relative_list"):
            object.__setattr__(self, name, _tuple_of(name, getattr(self, name), float))
        if isinstance(self.sweep_n, bool) or not isinstance(self.sweep_n, (int, np.integer)) or self.sweep_n < 2:
            raise ValueError(f"sweep_n: must be an integer >= 2, got {self.sweep_n!r}")
        if self.tol is not None:
            if not (isinstance(self.tol, (int, float)) and math.isfinite(self.tol) and self.tol > 0):
                raise ValueError(f"tol: must be None or a finite number > 0, got {self.tol!r}")
            object.__setattr__(self, "tol", float(self.tol))

    @property
    def increments(self) -> int:
        """K = strain / dE, the number of sample increments of the path."""
        return int(round(self.strain / self.dE))

    def default_setting(self) -> "Setting":
        return Setting(self.df, self.eps)

    def eps_sweep(self) -> list["Setting"]:
        """The eps sweep (figure 8) at ``eps_list_df``: ``eps_list`` (relaxed protocol), or
        ``eps_relative_list`` as each setting's own eps / (df max|dF|) (driven protocol)."""
        if self.protocol == "driven":
            return [driven_setting(self.eps_list_df, self.eps, r, self.eps_relative) for r in self.eps_relative_list]
        return [Setting(self.eps_list_df, e) for e in self.eps_list]

    def sweep_settings(self) -> list["Setting"]:
        """The df sweep then the eps sweep (duplicates removed, order kept); none without
        ``sweeps``."""
        if not self.sweeps:
            return []
        # driven: every eps is relative (the study's eps_relative), so the df sweep's nominal eps
        # is the study's and its df = df setting is the default setting itself
        eps_df = self.eps if self.protocol == "driven" else self.df_list_eps
        out = [Setting(d, eps_df) for d in self.df_list] + self.eps_sweep()
        seen = []
        for s in out:
            if s not in seen:
                seen.append(s)
        return seen

    def describe(self) -> dict:
        d = dataclasses.asdict(self)
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in d.items()}


def setting_label(df: float, eps: float, eps_rel: float | None = None) -> str:
    """Key of a (df, eps) setting in the results, e.g. ``"df=0.01,eps=2e-05"``; a setting with its
    own relative eps (the driven eps sweep) ``"df=1,eps_rel=0.01"``."""
    if eps_rel is not None:
        return f"df={df:g},eps_rel={eps_rel:g}"
    return f"df={df:g},eps={eps:g}"


class Setting(NamedTuple):
    """One tangent setting of the study: df, eps, and for the driven eps sweep its own eps /
    (df max|dF|) (``eps_rel``; None: ``eps``, or the study's ``eps_relative`` when set)."""

    df: float
    eps: float
    eps_rel: float | None = None

    @property
    def label(self) -> str:
        return setting_label(self.df, self.eps, self.eps_rel)


def driven_setting(df: float, eps: float, eps_rel: float, study_eps_relative: float | None) -> Setting:
    """A driven eps-sweep setting: its own eps / (df max|dF|), or, at the study's own relative
    eps, the plain setting (df, eps), which the study computes anyway (one piece, one label)."""
    if study_eps_relative is not None and float(eps_rel) == float(study_eps_relative):
        return Setting(df, eps)
    return Setting(df, eps, eps_rel)


def _setting(s) -> Setting:
    return s if isinstance(s, Setting) else Setting(*s)


# --------------------------------------------------------------------------- micro-structure
def fabric(state: RVEState) -> dict:
    """Fabric tensor of contact normals over force-carrying contacts, its anisotropy and direction.

    Returns ``{"tensor": (2,2) list, "anisotropy": a = 2 (phi_1 - phi_2), "angle": major direction
    [rad] in [0, pi), "contacts": count}``.
    """
    _, _, _, _, pfn, pft = rve.contact_state(state)
    act = (pfn != 0.0) | (pft != 0.0)
    u = state.s[state.pj[act]] + state.pn[act] - state.s[state.pi[act]]
    l = u @ state.h.T
    if l.shape[0] == 0:
        return {"tensor": [[0.0, 0.0], [0.0, 0.0]], "anisotropy": 0.0, "angle": float("nan"), "contacts": 0}
    n = l / np.linalg.norm(l, axis=1)[:, None]
    phi = np.einsum("ca,cb->ab", n, n) / n.shape[0]
    w, v = np.linalg.eigh(phi)
    ang = math.atan2(v[1, 1], v[0, 1]) % math.pi
    return {
        "tensor": phi.tolist(),
        "anisotropy": float(2.0 * (w[1] - w[0])),
        "angle": float(ang),
        "contacts": int(n.shape[0]),
    }


def _micro(state: RVEState) -> dict:
    ms = rve.measure(state)
    return {
        "z": ms.z,
        "z_nr": ms.z_nr,
        "rattlers": ms.rattlers,
        "sliding_fraction": ms.sliding_fraction,
        "phi": ms.phi,
        "fabric": fabric(state),
    }


# --------------------------------------------------------------------------- path
def point_indices(K: int, M: int) -> list[int]:
    """M sample indices k in [0, K-1] (each has a next sample), evenly spaced, distinct."""
    if K < 1 or M < 1:
        raise ValueError(f"point_indices: K and M must be >= 1, got {K}, {M}")
    return [int(k) for k in np.unique(np.round(np.linspace(0, K - 1, min(M, K))).astype(int))]


def element_path(
    state: RVEState, test: str, strain: float, dE: float, keep, *, inertial_number: float | None = None, progress=None
) -> dict:
    """Run a direct element test sampled every dE (as :func:`worker.element.run_test`), keeping states.

    Returns ``{"curves": K + 1 curve points, "states": {k: state}, "F": (K+1, 2, 2),
    "dem_steps", "wall_time_s", "steps_per_sample"}``.
    """
    t0 = time.perf_counter()
    p = state.params
    I = p.inertial_number if inertial_number is None else float(inertial_number)
    K = int(round(strain / dE))
    n = max(1, int(math.ceil(dE / rve.strain_per_step(state, I))))
    keep = set(int(k) for k in keep)
    curves = [element.curve_point(state)]
    F = [state.F]
    states = {0: state.copy()} if 0 in keep else {}
    steps = 0
    st = state
    for k in range(1, K + 1):
        st, info = rve.advance(st, element.control_for(test, k * dE, p.sigma0), n)
        steps += info.steps
        curves.append(element.curve_point(st, info))
        F.append(st.F)
        if k in keep:
            states[k] = st
        if progress:
            progress("path", k, K)
    return {
        "curves": curves,
        "states": states,
        "F": np.array(F),
        "dem_steps": steps,
        "wall_time_s": time.perf_counter() - t0,
        "steps_per_sample": n,
    }


# --------------------------------------------------------------------------- tangents at points
def _opts(
    study: StudySettings, tol: float, df: float, eps: float, eps_rel: float | None = None, **kw
) -> gauss.GaussOptions:
    base = dict(
        method="rate",
        df=df,
        eps=eps,
        inertial_iter=study.inertial_iter,
        inertial_tangent=study.inertial_tangent,
        tol=tol,
        relax_damping=study.relax_damping,
        relax_fire=study.relax_fire,
        fallback_direction=LOAD_DIRECTION[study.test],
        fallback_floor=0.01 * study.dE,
    )
    rel = study.eps_relative if eps_rel is None else eps_rel
    if rel is not None:
        base.update(eps_relative=rel, eps_floor=study.eps_floor, eps_cap=study.eps_cap)
    if study.protocol == "driven":
        base["max_relax_steps"] = 0  # no relaxation: the drive's own flowing states
    base.update(kw)
    return gauss.GaussOptions(**base)


def _detq_entry(D, F, sigma, rel_noise) -> dict:
    ac = acoustic.min_detq(D, F, sigma, rel_noise=rel_noise)
    return {
        "min": float(ac.min),
        "theta": float(ac.theta),
        "angle_to_major": ac.angle_to_major,
        "n": ac.n.tolist(),
        "unstable": bool(ac.unstable),
        "noise_band": float(ac.noise_band),
        "method": ac.method,
    }


def _rate_tangent(base: "gauss.DriveResult", F_n, F_n1, opts: gauss.GaussOptions) -> dict:
    """The plan's tangent runs from the base state, combined (:mod:`worker.gauss`): the bits of
    ``evaluate_point``."""
    t0 = time.perf_counter()
    p = gauss.plan(F_n, F_n1, opts, method="rate")
    results = {"base": base}
    for r in p.tangent_runs:
        results[r.label] = gauss.run("dem", r, base.state, opts)
    g = gauss.combine(p, results, base=base)
    runs = [results[r.label] for r in p.tangent_runs]
    var = results["variation"]
    # plasticity while the variation runs: the contacts' sliding work during its drive (the
    # frictional dissipation), against the external work S_ref P : dF of that drive
    diss = var.extra.get("slip_work_drive")
    work = float(abs(np.linalg.det(base.state.h_ref)) * np.sum(0.5 * (base.P + var.P) * (g.F_V - base.F)))
    return {
        "D": g.D,
        "eps_ratio": g.eps_ratio,
        "fallback_used": bool(g.fallback_used),
        "nsteps": int(g.nsteps),
        "converged": all(r.converged for r in runs),
        "residual": max(r.residual for r in runs),
        "contacts_changed": int(sum(r.contacts_gained + r.contacts_lost for r in runs)),
        "sliding_fraction_variation": float(var.sliding_fraction),
        "frictional_dissipation_variation": None if diss is None else float(diss),
        "external_work_variation": work,
        "dissipation_to_work_variation": None if (diss is None or work == 0.0) else float(diss) / work,
        "dem_steps": int(sum(r.dem_steps for r in runs)),
        "wall_time_s": time.perf_counter() - t0,
    }


def evaluate_points(
    path: dict,
    indices,
    settings,
    study: StudySettings,
    tol: float,
    *,
    progress=None,
    cache: "PartCache | None" = None,
    case=None,
    keep_bases: bool = False,
) -> list[dict]:
    """Base run and the rate tangents of every (df, eps) setting at each sample index k.

    Returns one dict per point: ``k``, ``strain`` (E at S_k), ``stress`` (path sigma at S_k),
    ``F``, ``F_next``, ``base`` (P, sigma, residual, converged, micro-structure), ``settings``
    (label -> D, detq, eps_ratio, ...) and ``condensed`` (D and detq) when asked.

    With a ``cache`` (and the ``case`` key (n, seed) it files entries under), finished entries
    are read back instead of recomputed and new ones are written as soon as they are done; the
    base run is repeated only when a setting of its point is missing (it is deterministic, so a
    resumed study has the same bits as an uninterrupted one). With ``keep_bases`` the base runs
    are kept in ``path["bases"]`` for a later call on more settings (which then needs no base run).
    """
    cache = cache if cache is not None else PartCache(None)
    settings = [_setting(s) for s in settings]
    bases = path.setdefault("bases", {})
    out = []
    total = len(indices) * (1 + len(settings))
    done = 0
    for k in indices:
        S = path["states"][k]
        F_n = path["F"][k]
        F_n1 = path["F"][k + 1]
        labels = [s.label for s in settings]
        entries = {lab: cache.get(case, k, lab) for lab in labels}
        base_entry = cache.get(case, k, "base")
        cond_entry = cache.get(case, k, "condensed") if study.condensed else None
        need = (
            any(e is None for e in entries.values()) or base_entry is None or (study.condensed and cond_entry is None)
        )
        base = bases.get(k)
        if need and base is None:
            t0 = time.perf_counter()
            opts0 = _opts(study, tol, study.df, study.eps)
            base = gauss.base_step("dem", S, F_n1, opts0)
            t_base = time.perf_counter() - t0
            if base_entry is None:
                base_entry = {
                    "P": base.P.tolist(),
                    "sigma": base.sigma.tolist(),
                    "residual": float(base.residual),
                    "converged": bool(base.converged),
                    "dem_steps": int(base.dem_steps),
                    "wall_time_s": t_base,
                    **_micro(base.state),
                }
                cache.put(case, k, "base", base_entry)
            if keep_bases:
                bases[k] = base
        done += 1
        if progress:
            progress("tangents", done, total)
        c = path["curves"][k]
        pt = {
            "k": int(k),
            "strain": c["E"],
            "stress": c["sigma"],
            "p": c["p"],
            "q": c["q"],
            "sliding_fraction_path": c["sliding_fraction"],
            "z_path": c["z"],
            "F": F_n.tolist(),
            "F_next": F_n1.tolist(),
            "base": base_entry,
            "settings": {},
        }
        for (df, eps, eps_rel), lab in zip(settings, labels):
            if entries[lab] is None:
                opts = _opts(study, tol, df, eps, eps_rel)
                r = _rate_tangent(base, F_n, F_n1, opts)
                D = r.pop("D")
                entries[lab] = {
                    "df": df,
                    "eps": eps,
                    **({"eps_rel": eps_rel} if eps_rel is not None else {}),
                    "D": D.tolist(),
                    "detq": _detq_entry(D, base.F, base.sigma, study.rel_noise),
                    **r,
                }
                cache.put(case, k, lab, entries[lab])
            pt["settings"][lab] = entries[lab]
            done += 1
            if progress:
                progress("tangents", done, total)
        if study.condensed:
            if cond_entry is None:
                from .condensed import condensed_tangent

                t1 = time.perf_counter()
                Dc, diag = condensed_tangent(base.state, report=True)
                cond_entry = {
                    "D": Dc.tolist(),
                    "detq": _detq_entry(Dc, base.F, base.sigma, study.rel_noise),
                    "wall_time_s": time.perf_counter() - t1,
                    **{
                        k2: v
                        for k2, v in diag.items()
                        if k2
                        in ("mechanisms", "rattlers", "free_spins", "sliding_contacts", "condition", "negative_modes")
                    },
                }
                cache.put(case, k, "condensed", cond_entry)
            pt["condensed"] = cond_entry
        out.append(pt)
    _normalise(out)
    return out


class PartCache:
    """Finished pieces of a study (one point's base run, one setting's tangent, one stress-test
    variant), kept so that an interrupted study resumes where it stopped.

    Entries are JSON files ``<fingerprint>-N<n>-s<seed>-k<k>-<what>.json`` in ``root``, written to
    a temporary file and renamed (a half-written entry is never read). The fingerprint hashes
    everything an entry depends on: the DEM parameters of the case (with n and seed), the study's
    path and tangent settings (test, strain, dE, inertial numbers, tolerance, noise band) and the
    state layout version, and the preparation key of the case's sample (its protocol, the code and
    the parameters that make it: pieces computed on another sample are never taken). JSON keeps
    floats exactly (``repr`` round trip), so an entry read back has the bits it was computed with.
    ``root=None`` keeps entries in memory only. Bump ``VERSION`` when a change alters the numbers
    a piece holds without changing its sample (or use a new directory).
    """

    VERSION = 1

    def __init__(self, root, fingerprints: dict | None = None):
        self.root = None if root is None else Path(root)
        if self.root is not None:
            self.root.mkdir(parents=True, exist_ok=True)
        self._fp = dict(fingerprints or {})
        self._mem: dict = {}
        self.hits = 0  # entries read from disk (earlier runs)
        self.writes = 0

    @staticmethod
    def fingerprint(params, study: "StudySettings", tol: float) -> str:
        from .params import omit_absent
        from .state import STATE_VERSION

        # settings added later enter only when set, so that earlier pieces keep their names
        desc = omit_absent(params.describe())
        from .rve import prep_key

        # the sample the pieces are computed on: its preparation's protocol, code and parameters
        d = {
            "version": PartCache.VERSION,
            "state_version": STATE_VERSION,
            "params": desc,
            "sample": prep_key(params),
            "tol": tol,
            **{
                k: getattr(study, k) for k in ("test", "strain", "dE", "inertial_iter", "inertial_tangent", "rel_noise")
            },
            **omit_absent(
                {"relax_damping": study.relax_damping, "relax_fire": study.relax_fire},
                {"relax_damping": 0.0, **gauss.ABSENT_AS},
            ),
            # later settings, only when they are not the earlier behaviour's
            **({"protocol": study.protocol} if study.protocol != "relaxed" else {}),
            **(
                {"eps_relative": study.eps_relative, "eps_floor": study.eps_floor, "eps_cap": study.eps_cap}
                if study.eps_relative is not None
                else {}
            ),
        }
        return hashlib.sha256(json.dumps(d, sort_keys=True, default=str).encode()).hexdigest()[:16]

    def bind(self, case, fingerprint: str) -> None:
        self._fp[case] = fingerprint

    def _name(self, case, k, what) -> str:
        n, seed = case if case is not None else (0, 0)
        safe = str(what).replace("/", "_").replace(" ", "")
        return f"{self._fp.get(case, 'nofp')}-N{n}-s{seed}-k{k}-{safe}.json"

    def get(self, case, k, what):
        name = self._name(case, k, what)
        if name in self._mem:
            return json.loads(self._mem[name])
        if self.root is not None:
            f = self.root / name
            if f.is_file():
                txt = f.read_text()
                try:
                    value = json.loads(txt)
                except ValueError:  # truncated by a machine crash: computed again
                    log.warning("part cache: %s is unreadable, recomputing it", f)
                    return None
                self._mem[name] = txt
                self.hits += 1
                return value
        return None

    def put(self, case, k, what, value) -> None:
        name = self._name(case, k, what)
        txt = json.dumps(value)
        self._mem[name] = txt
        self.writes += 1
        if self.root is not None:
            tmp = self.root / (name + f".tmp{os.getpid()}")
            with open(tmp, "w") as fh:
                fh.write(txt)
                fh.flush()
                os.fsync(fh.fileno())
            os.replace(tmp, self.root / name)


def _normalise(points: list[dict]) -> None:
    """det Q normalised at the first point: ``normalised`` by the same setting's value there,
    ``relative`` by one common reference for all settings (the condensed tangent's value there,
    else the first setting's), so that settings can be compared on one scale."""
    if not points:
        return
    labels = list(points[0]["settings"])
    if "condensed" in points[0]:
        common = points[0]["condensed"]["detq"]["min"]
    else:
        common = points[0]["settings"][labels[0]]["detq"]["min"] if labels else 0.0
    entries = [(lab, [pt["settings"][lab]["detq"] for pt in points]) for lab in labels]
    if "condensed" in points[0]:
        entries.append(("condensed", [pt["condensed"]["detq"] for pt in points]))
    for _, ds in entries:
        ref = ds[0]["min"]
        for d in ds:
            d["normalised"] = d["min"] / ref if ref != 0 else None
            d["relative"] = d["min"] / common if common != 0 else None


def _p_of(sigma) -> float:
    return rve.principal(np.asarray(sigma, dtype=np.float64))[0]


def classify_points(points: list[dict], sigma0: float, collapse_p: float) -> None:
    """Mark collapsed base states and split the unstable flags (in place, from stored data only).

    A base state is ``collapsed`` when its pressure after the relaxation is below
    ``collapse_p * sigma0``: the cell lost rigidity at fixed F (it unjammed), D is about 0 and
    det Q <= noise says nothing about a band. ``unstable_rigid`` = unstable and not collapsed.
    """
    for pt in points:
        pb = _p_of(pt["base"]["sigma"])
        pt["base"]["p"] = pb
        col = bool(pb < collapse_p * sigma0)
        pt["base"]["collapsed"] = col
        entries = list(pt["settings"].values()) + ([pt["condensed"]] if "condensed" in pt else [])
        for e in entries:
            e["detq"]["unstable_rigid"] = bool(e["detq"]["unstable"] and not col)


def count_unstable(points: list[dict], key: str = "unstable") -> dict:
    """Points flagged ``key`` ("unstable" or "unstable_rigid") per setting label (and ``"condensed"``)."""
    out = {}
    if not points:
        return out
    for label in points[0]["settings"]:
        out[label] = int(sum(pt["settings"][label]["detq"][key] for pt in points))
    if "condensed" in points[0]:
        out["condensed"] = int(sum(pt["condensed"]["detq"][key] for pt in points))
    return out


def seed_statistics(cases: list[dict], label: str, unstable_se: float = 2.0) -> list[dict]:
    """Per size, over its seeds, per sample point k: the mean normalised det Q of setting
    ``label``, its seed standard error ``detq_se`` (std / sqrt(K), None with one seed; also
    written into each case's point) and whether the point is unstable beyond that noise (mean +
    ``unstable_se`` se < 0); ``unstable_beyond_noise`` counts those points (None with one seed)."""
    out = []
    for n in sorted({c["n"] for c in cases}):
        cs = [c for c in cases if c["n"] == n and c["points"] and label in c["points"][0]["settings"]]
        if not cs:
            continue
        points = []
        for i, pt0 in enumerate(cs[0]["points"]):
            same = [c["points"][i] for c in cs if i < len(c["points"]) and c["points"][i]["k"] == pt0["k"]]
            vals = np.array(
                [v for v in (q["settings"][label]["detq"].get("normalised") for q in same) if v is not None],
                dtype=float,
            )
            K = int(vals.size)
            mean = float(vals.mean()) if K else None
            se = float(vals.std(ddof=1) / math.sqrt(K)) if K > 1 else None
            for q in same:
                q["settings"][label]["detq"]["detq_se"] = se
            points.append(
                {
                    "k": int(pt0["k"]),
                    "strain": pt0["strain"],
                    "detq_mean": mean,
                    "detq_se": se,
                    "seeds": K,
                    "unstable": None if se is None else bool(mean + unstable_se * se < 0.0),
                }
            )
        several = len(cs) > 1
        out.append(
            {
                "n": int(n),
                "inv_sqrt_n": 1.0 / math.sqrt(n),
                "seeds": [c["seed"] for c in cs],
                "points": points,
                "unstable_beyond_noise": int(sum(bool(q["unstable"]) for q in points)) if several else None,
            }
        )
    return out


def fit_inv_sqrt_n(rows: list[dict], key: str = "unstable_beyond_noise") -> dict | None:
    """Least squares ``key = intercept + slope / sqrt(N)`` over the rows with a count (one row per
    size for ``unstable_beyond_noise``; one per case, every seed a point, for the raw count
    ``unstable``): ``slope`` and ``slope_se`` (from the residuals; None with only two points),
    None with fewer than two distinct sizes."""
    pts = [(r["inv_sqrt_n"], r[key]) for r in rows if r.get(key) is not None]
    if len({x for x, _ in pts}) < 2:
        return None
    x, y = (np.array(v, dtype=float) for v in zip(*pts))
    A = np.stack([np.ones_like(x), x], axis=1)
    coef, *_ = np.linalg.lstsq(A, y, rcond=None)
    dof = len(x) - 2
    slope_se = intercept_se = None
    if dof > 0:
        cov = float(np.sum((y - A @ coef) ** 2) / dof) * np.linalg.inv(A.T @ A)
        slope_se, intercept_se = float(math.sqrt(cov[1, 1])), float(math.sqrt(cov[0, 0]))
    return {
        "model": f"{key} = intercept + slope / sqrt(N)",
        "slope": float(coef[1]),
        "slope_se": slope_se,
        "intercept": float(coef[0]),
        "intercept_se": intercept_se,
        "sizes": len(set(x.tolist())),
        "points": len(x),
    }


def _driven_sweeps(st: dict) -> bool:
    """A stored study whose sweeps are the driven protocol's (eps relative to the variation:
    :meth:`StudySettings.sweep_settings`); results from before those sweeps existed have none."""
    return st.get("protocol") == "driven" and "eps_relative_list" in st


def _eps_rows(st: dict, ref: dict, row) -> list[dict]:
    """Rows of the eps sweep: absolute eps (relaxed), or each setting's own eps / (df max|dF|)
    (``eps_rel``, the driven sweeps)."""
    if _driven_sweeps(st):
        df = st["eps_list_df"]
        labs = [driven_setting(df, st["eps"], r, st.get("eps_relative")).label for r in st["eps_relative_list"]]
        return [
            row(ref, lab, df=df, eps=st["eps"], eps_rel=r, label=lab) for r, lab in zip(st["eps_relative_list"], labs)
        ]
    return [row(ref, setting_label(st["eps_list_df"], e), df=st["eps_list_df"], eps=e) for e in st["eps_list"]]


def summarise(result: dict) -> dict:
    """(Re)compute the classification, the per-case counts and ``result["summary"]`` in place.

    Depends only on the stored points, so an older ``result.json`` can be re-summarised.
    """
    st = result["params"]["study"]
    sigma0 = result["params"]["sigma0"]["value"]
    collapse_p = st.get("collapse_p", 0.1)
    cases = result["cases"]
    for c in cases:
        classify_points(c["points"], sigma0, collapse_p)
        c["unstable"] = count_unstable(c["points"])
        c["unstable_rigid"] = count_unstable(c["points"], "unstable_rigid")
        c["collapsed"] = int(sum(pt["base"]["collapsed"] for pt in c["points"]))
    seed0 = st["seeds"][0]
    ref = next(c for c in cases if c["n"] == st["sweep_n"] and c["seed"] == seed0)
    default = setting_label(st["df"], st["eps"])

    def row(c, lab, **kw):
        return {
            **kw,
            "unstable": c["unstable"][lab],
            "unstable_rigid": c["unstable_rigid"][lab],
            "collapsed": c["collapsed"],
        }

    indices = [pt["k"] for pt in ref["points"]]
    # the driven df sweep's eps is relative: its nominal eps is the study's (StudySettings.sweep_settings)
    df_eps = st["eps"] if _driven_sweeps(st) else st["df_list_eps"]
    result["summary"] = {
        "points": len(indices),
        "indices": indices,
        "collapse_p": collapse_p,
        "by_size": [
            row(c, default, n=c["n"], seed=c["seed"], inv_sqrt_n=1.0 / math.sqrt(c["n"]))
            for c in cases
            if c["n"] in st["sizes"]
        ],
        "by_df": [row(ref, setting_label(d, df_eps), df=d, eps=df_eps) for d in st["df_list"]]
        if st.get("sweeps", True)
        else [],
        "by_eps": _eps_rows(st, ref, row) if st.get("sweeps", True) else [],
        "condensed": [
            {
                "n": c["n"],
                "seed": c["seed"],
                "unstable": c["unstable"].get("condensed"),
                "unstable_rigid": c["unstable_rigid"].get("condensed"),
            }
            for c in cases
        ],
        "unstable_per_setting": {f"N={c['n']},seed={c['seed']}": c["unstable"] for c in cases},
        "unstable_rigid_per_setting": {f"N={c['n']},seed={c['seed']}": c["unstable_rigid"] for c in cases},
        "collapsed_per_case": {f"N={c['n']},seed={c['seed']}": c["collapsed"] for c in cases},
    }
    # the seeds' scatter as det Q's error bar: unstable only beyond it, counted per size, fitted
    by_seeds = seed_statistics([c for c in cases if c["n"] in st["sizes"]], default, st.get("unstable_se", 2.0))
    result["summary"]["by_size_seeds"] = by_seeds
    result["fit"] = result["summary"]["fit"] = fit_inv_sqrt_n(by_seeds)
    # the paper's own count (figure 6): det Q <= noise at every point of every seed, no error bar
    result["summary"]["fit_raw"] = fit_inv_sqrt_n(result["summary"]["by_size"], key="unstable")
    return result


# --------------------------------------------------------------------------- stress test
def stress_test(
    path: dict,
    k: int,
    study: StudySettings,
    tol: float,
    *,
    progress=None,
    cache: "PartCache | None" = None,
    case=None,
    reverse: bool = False,
) -> list[dict]:
    """Scatter of D and min det Q at sample k with eps, the inertial numbers and the tolerance.

    Each variant changes one knob from the default setting (df, eps, inertial numbers, tol);
    returns one dict per variant: ``knob``, ``value``, ``D``, ``detq``, ``eps_ratio``,
    ``converged``, ``dem_steps``, ``wall_time_s``. The driven protocol varies eps as eps / (df
    max|dF|) (knob ``eps_rel``, values ``eps_relative_list``) and has no tolerance variants (its
    runs do not relax).

    With ``reverse`` the variants are computed from the last one back (a second process on the
    same ``cache``); the list returned is in the same order either way.
    """
    S = path["states"][k]
    F_n, F_n1 = path["F"][k], path["F"][k + 1]
    variants = stress_variants(study)
    cache = cache if cache is not None else PartCache(None)
    found = {}
    base_default = None
    run_order = range(len(variants) - 1, -1, -1) if reverse else range(len(variants))
    for done, idx in enumerate(run_order, start=1):
        knob, val = variants[idx]
        # the variants change one knob from the default setting: it is part of the name
        what = f"stress-{knob}-{float(val)!r}-at-{setting_label(study.df, study.eps)}"
        hit = cache.get(case, k, what)
        if hit is not None:
            found[idx] = hit
            if progress:
                progress(f"stress test k={k}", done, len(variants))
            continue
        t0 = time.perf_counter()
        if knob in ("eps", "eps_rel"):
            if base_default is None:  # the eps variants share one base run, counted with the first
                base_default = gauss.base_step("dem", S, F_n1, _opts(study, tol, study.df, study.eps))
            base = base_default
            steps0 = base.dem_steps if idx == 0 else 0
            opts = _opts(study, tol, study.df, val) if knob == "eps" else _opts(study, tol, study.df, study.eps, val)
        elif knob == "inertial_tangent":
            opts = _opts(study, tol, study.df, study.eps, inertial_tangent=val, inertial_iter=10.0 * val)
            base = gauss.base_step("dem", S, F_n1, opts)
            steps0 = base.dem_steps
        else:
            opts = _opts(study, val, study.df, study.eps)
            base = gauss.base_step("dem", S, F_n1, opts)
            steps0 = base.dem_steps
        r = _rate_tangent(base, F_n, F_n1, opts)
        D = r.pop("D")
        found[idx] = {
            "knob": knob,
            "value": float(val),
            "D": D.tolist(),
            "detq": _detq_entry(D, base.F, base.sigma, study.rel_noise),
            "base_residual": float(base.residual),
            "base_converged": bool(base.converged),
            "eps_ratio": r["eps_ratio"],
            "converged": r["converged"] and base.converged,
            "contacts_changed": r["contacts_changed"],
            "dem_steps": int(r["dem_steps"] + steps0),
            "wall_time_s": time.perf_counter() - t0,
        }
        cache.put(case, k, what, found[idx])
        if progress:
            progress(f"stress test k={k}", done, len(variants))
    return [found[i] for i in range(len(variants))]


def stress_variants(study: StudySettings) -> list[tuple[str, float]]:
    """(knob, value) of the stress test's variants, in order: eps (relaxed) or eps_rel
    (driven), the tangent inertial numbers, and the tolerances (relaxed only)."""
    if study.protocol == "driven":
        return [("eps_rel", e) for e in study.eps_relative_list] + [
            ("inertial_tangent", i) for i in study.stress_inertial
        ]
    return (
        [("eps", e) for e in study.stress_eps]
        + [("inertial_tangent", i) for i in study.stress_inertial]
        + [("tol", t) for t in study.stress_tol]
    )


# --------------------------------------------------------------------------- the study
def _peak_index(curves, indices) -> int:
    qp = np.array([c["q_over_p"] if c["p"] > 0 else -np.inf for c in curves])
    kpk = int(np.argmax(qp))
    return min(indices, key=lambda k: (abs(k - kpk), k))


def _stress_points(curves, indices) -> list[int]:
    """Where the stress test runs: the first point and the point nearest the peak of q/p."""
    ks = [indices[0], _peak_index(curves, indices)]
    return sorted(set(ks), key=ks.index)


def run_study(
    study: StudySettings, params, *, get_sample, progress=None, cache_dir=None, reverse_points: bool = False
) -> dict:
    """The whole study; ``get_sample(params) -> (state, prep_info or None)`` prepares or loads samples.

    Work is done in two passes so that the cheap, most wanted results come first: the default
    setting (df, eps) at every size (figures 5 and 6), then the df / eps sweeps and the stress
    test on ``sweep_n`` (figures 7 and 8). With ``cache_dir`` every finished piece is kept there
    (:class:`PartCache`) and a rerun of the same study resumes, with the same bits. Two processes
    may share one ``cache_dir``: with ``reverse_points`` the second takes the first pass's points
    from the last one back, skipping any the first has finished, so the size sweep of a case is
    done in about half the time (the second pass, sweeps and stress test, is not split).

    Returns the ``result.json`` dictionary (``kind: "stability"``), without the states.
    """
    t0 = time.perf_counter()
    tol = params.tol if study.tol is None else study.tol
    K = study.increments
    indices = point_indices(K, study.points)
    keep = set(indices)
    cases_spec = []  # (n, seed, settings)
    for n in study.sizes:
        for seed in study.seeds:
            settings = [study.default_setting()]
            if n == study.sweep_n and seed == study.seeds[0]:
                settings += [s for s in study.sweep_settings() if s not in settings]
            cases_spec.append((n, seed, settings))
    if study.sweep_n not in study.sizes:
        cases_spec.append(
            (
                study.sweep_n,
                study.seeds[0],
                [study.default_setting()] + [s for s in study.sweep_settings() if s != study.default_setting()],
            )
        )
    cache = PartCache(cache_dir)
    loaded = {}

    def case_path(n, seed):
        """Sample and path of a case, computed once per process (both are deterministic)."""
        if (n, seed) not in loaded:
            tc = time.perf_counter()
            p = params.replace(n=int(n), seed=int(seed))
            cache.bind((n, seed), PartCache.fingerprint(p, study, tol))
            state, info = get_sample(p)
            cb = (
                (lambda stage, i, tot, _n=n, _s=seed: progress(f"N={_n} seed={_s} {stage}", i, tot))
                if progress
                else None
            )
            path = element_path(state, study.test, study.strain, study.dE, keep, progress=cb)
            loaded[(n, seed)] = (path, info, cb, time.perf_counter() - tc)
        return loaded[(n, seed)]

    def is_stress(n, seed):
        return study.stress and n == study.sweep_n and seed == study.seeds[0]

    # first pass: the default setting everywhere (figures 5, 6); cached, so the second pass reads it back
    order = indices[::-1] if reverse_points else indices
    first_pass_s = {}
    for n, seed, settings in cases_spec:
        path, _, cb, _ = case_path(n, seed)
        t1 = time.perf_counter()
        for k in order:  # one point at a time, so that pieces another process finished are skipped
            evaluate_points(
                path,
                [k],
                settings[:1],
                study,
                tol,
                progress=cb,
                cache=cache,
                case=(n, seed),
                keep_bases=len(settings) > 1,
            )
        first_pass_s[(n, seed)] = time.perf_counter() - t1
        log.info("stability: N=%d seed=%d default setting done", n, seed)
    # second pass, sweeps and stress test: also one point (one variant) at a time in this
    # process's order, so that two processes on one cache split them; the assembly below then
    # reads every piece back
    sweep_pass_s = {}
    for n, seed, settings in cases_spec:
        t1 = time.perf_counter()
        if len(settings) > 1 and cache_dir is not None:
            path, _, cb, _ = case_path(n, seed)
            for k in order:
                evaluate_points(
                    path, [k], settings, study, tol, progress=cb, cache=cache, case=(n, seed), keep_bases=True
                )
            if is_stress(n, seed):
                ks = _stress_points(path["curves"], indices)
                for k in ks[::-1] if reverse_points else ks:
                    stress_test(path, k, study, tol, progress=cb, cache=cache, case=(n, seed), reverse=reverse_points)
        sweep_pass_s[(n, seed)] = time.perf_counter() - t1
    cases = []
    dem_steps = 0
    for n, seed, settings in cases_spec:
        tc = time.perf_counter()
        path, info, cb, t_path = case_path(n, seed)
        prep_steps = 0 if info is None else int(info.dem_steps)
        prep_time = None if info is None else float(info.wall_time_s)
        pts = evaluate_points(path, indices, settings, study, tol, progress=cb, cache=cache, case=(n, seed))
        path.pop("bases", None)
        case = {
            "n": int(n),
            "seed": int(seed),
            "settings": [setting_label(*s) for s in settings],
            "curves": path["curves"],
            "points": pts,
            "costs": {
                "prep_dem_steps": prep_steps,
                "prep_wall_time_s": prep_time,
                "path_dem_steps": int(path["dem_steps"]),
                "path_wall_time_s": float(path["wall_time_s"]),
                "steps_per_sample": int(path["steps_per_sample"]),
                "base_wall_time_s": [pt["base"]["wall_time_s"] for pt in pts],
                "tangent_wall_time_s": {
                    lab: [pt["settings"][lab]["wall_time_s"] for pt in pts] for lab in pts[0]["settings"]
                },
            },
        }
        if is_stress(n, seed):
            ks = _stress_points(path["curves"], indices)
            case["stress_test"] = {
                str(k): stress_test(path, k, study, tol, progress=cb, cache=cache, case=(n, seed)) for k in ks
            }
        steps = (
            prep_steps
            + path["dem_steps"]
            + sum(pt["base"]["dem_steps"] + sum(s["dem_steps"] for s in pt["settings"].values()) for pt in pts)
        )
        if "stress_test" in case:
            steps += sum(v["dem_steps"] for vs in case["stress_test"].values() for v in vs)
        case["dem_steps"] = int(steps)
        # compute time of this case as measured when each piece was run (pieces read back from the
        # cache keep their original times); this process's own time on it is wall_time_this_run_s
        case["wall_time_s"] = float(
            path["wall_time_s"]
            + sum(
                pt["base"]["wall_time_s"]
                + sum(s["wall_time_s"] for s in pt["settings"].values())
                + pt.get("condensed", {}).get("wall_time_s", 0.0)
                for pt in pts
            )
            + sum(v["wall_time_s"] for vs in case.get("stress_test", {}).values() for v in vs)
        )
        case["wall_time_this_run_s"] = (
            time.perf_counter() - tc + t_path + first_pass_s[(n, seed)] + sweep_pass_s[(n, seed)]
        )
        dem_steps += steps
        cases.append(case)
        log.info(
            "stability: N=%d seed=%d done in %.1f s, unstable %s", n, seed, case["wall_time_s"], count_unstable(pts)
        )
    ref = next(c for c in cases if c["n"] == study.sweep_n and c["seed"] == study.seeds[0])
    result = {
        "kind": "stability",
        "test": study.test,
        "params": {
            **params.describe(),
            "study": study.describe(),
            "tol_used": tol,
            "units": {"D": "N/m", "detq": "(N/m)^2", "stress": "N/m", "strain": "1"},
        },
        "curves": ref["curves"],
        "reference_case": {"n": ref["n"], "seed": ref["seed"]},
        "cases": cases,
        "dem_steps": int(dem_steps),
        "wall_time_s": time.perf_counter() - t0,
        "cache": {
            "dir": None if cache_dir is None else str(cache_dir),
            "entries_read": cache.hits,
            "entries_written": cache.writes,
        },
    }
    return summarise(result)


# --------------------------------------------------------------------------- cost model
def estimate_wall_time(result: dict, study: StudySettings) -> dict:
    """Expected wall time of ``study`` from the per-run costs measured in ``result``.

    Costs per case are fitted as a power law of N (path, one base run, one tangent setting =
    five runs, one stress-test variant); with a single measured size the exponent is taken as 1
    (cost per DEM step grows as N, steps per run assumed constant) and the estimate says so.
    Returns ``{"total_s", "per_case": [...], "fit": {...}}``.
    """
    rows = []
    for c in result["cases"]:
        co = c["costs"]
        tang = [t for ts in co["tangent_wall_time_s"].values() for t in ts]
        st = [v["wall_time_s"] for vs in c.get("stress_test", {}).values() for v in vs]
        rows.append(
            (
                c["n"],
                co["path_wall_time_s"] / max(1, len(c["curves"]) - 1),
                float(np.mean(co["base_wall_time_s"])),
                float(np.mean(tang)),
                float(np.mean(st)) if st else None,
            )
        )
    ns = np.array([r[0] for r in rows], dtype=float)

    def fit(vals):
        v = np.array(vals, dtype=float)
        ok = np.isfinite(v) & (v > 0)
        if len(set(ns[ok])) >= 2:
            b, a = np.polyfit(np.log(ns[ok]), np.log(v[ok]), 1)
            return float(math.exp(a)), float(b)
        if ok.any():
            return float(np.mean(v[ok] / ns[ok])), 1.0
        return 0.0, 1.0

    f_path = fit([r[1] for r in rows])
    f_base = fit([r[2] for r in rows])
    f_tan = fit([r[3] for r in rows])
    f_st = fit([r[4] if r[4] is not None else np.nan for r in rows])
    K = study.increments
    M = len(point_indices(K, study.points))
    per_case = []
    total = 0.0
    specs = [
        (n, s, 1 + (len(study.sweep_settings()) if (n == study.sweep_n and s == study.seeds[0]) else 0))
        for n in study.sizes
        for s in study.seeds
    ]
    if study.sweep_n not in study.sizes:
        specs.append((study.sweep_n, study.seeds[0], 1 + len(study.sweep_settings())))
    nst = len(stress_variants(study))
    for n, s, nset in specs:
        t = f_path[0] * n ** f_path[1] * K + M * (f_base[0] * n ** f_base[1] + nset * f_tan[0] * n ** f_tan[1])
        if study.stress and n == study.sweep_n and s == study.seeds[0]:
            t += 2 * nst * f_st[0] * n ** f_st[1]
        per_case.append({"n": n, "seed": s, "settings": nset, "wall_time_s": t})
        total += t
    return {
        "total_s": total,
        "per_case": per_case,
        "fit": {
            "path_per_sample": f_path,
            "base_run": f_base,
            "tangent_setting": f_tan,
            "stress_variant": f_st,
            "form": "a * N**b seconds, (a, b)",
            "sizes_measured": sorted(set(int(n) for n in ns)),
        },
        "excludes": "sample preparation (cached samples assumed) and the condensed tangent (sparse path: "
        "about 0.02 s at N = 400, 0.08 s at N = 1024 per point)",
    }


# --------------------------------------------------------------------------- det Q along FE2 paths
def fe2_detq(fe2: dict) -> tuple[np.ndarray, np.ndarray]:
    """The recorded steps' loads (n_steps,) and normalised det Q (n_steps, n_points) of an FE2
    result: a ``result.json`` of ``rvefarm run`` (``detq.load`` and ``detq.normalised``: each
    point's min det Q over its own value at step 0) or a figure file of
    ``benchmarks/paper_figures.py`` (``fe2.x`` and ``detq_min``, normalised here the same way).
    Points whose step-0 value is 0 are NaN."""
    if isinstance(fe2.get("detq"), dict) and "normalised" in fe2["detq"]:
        d = fe2["detq"]
        loads = np.asarray(d["load"], dtype=float)
        x = np.array([[np.nan if v is None else v for v in row] for row in d["normalised"]], dtype=float)
    elif "detq_min" in fe2 and isinstance(fe2.get("fe2"), dict):
        dm = np.asarray(fe2["detq_min"], dtype=float)
        loads = np.asarray(fe2["fe2"]["x"], dtype=float)[: len(dm)]
        ref = np.where(dm[0] != 0, dm[0], np.nan)
        x = dm / ref
    else:
        raise ValueError("fe2: neither a result.json with detq.normalised nor a figure file with fe2.x and detq_min")
    if x.ndim != 2 or x.shape[0] != loads.shape[0]:
        raise ValueError(f"fe2: {x.shape[0]} det Q rows against {loads.shape[0]} loads")
    return np.abs(loads), x


def seed_sigma(study_result: dict, n: int, label: str | None = None) -> tuple[np.ndarray, np.ndarray, int]:
    """A single cell's noise of the normalised det Q along a study's path: per sample point the
    loading parameter k dE and the seeds' standard deviation (``detq_se`` sqrt(K)) at size ``n``,
    of setting ``label`` (default: the study's default setting). Needs K >= 2 seeds."""
    st = study_result["params"]["study"]
    lab = label or setting_label(st["df"], st["eps"])
    rows = seed_statistics([c for c in study_result["cases"] if c["n"] == n], lab)
    if not rows:
        raise ValueError(f"noise: the study has no case of N = {n} with setting {lab}")
    pts = [q for q in rows[0]["points"] if q["detq_se"] is not None]
    if not pts:
        raise ValueError(f"noise: N = {n} has fewer than 2 seeds in the study: no seed scatter")
    K = pts[0]["seeds"]
    load = np.array([q["k"] * st["dE"] for q in pts])
    sigma = np.array([q["detq_se"] * math.sqrt(q["seeds"]) for q in pts])
    return load, sigma, int(K)


def fe2_unstable_count(fe2: dict, study_result: dict, n: int = 400, unstable_se: float = 2.0) -> dict:
    """The study's honest count on an FE2 path: every Gauss point's normalised det Q at every
    recorded step, against the seed noise sigma of one cell of N = ``n`` discs measured by a
    stability study at the same Gauss-point settings (:func:`seed_sigma`, interpolated in the
    loading parameter). A point is unstable where det Q < 0 (``raw``) and unstable beyond the
    noise where det Q + ``unstable_se`` sigma < 0. Steps past the study's path are not counted.

    Returns ``{"steps": [{load, points, raw, beyond_noise, sigma}], "raw", "beyond_noise",
    "point_steps", "first_raw_load", "first_beyond_noise_load", "seeds", "n", "unstable_se"}``."""
    loads, x = fe2_detq(fe2)
    lo, sig, K = seed_sigma(study_result, n)
    steps = []
    for load, row in zip(loads, x):
        if load > lo[-1] + 1e-12 or load < lo[0] - 1e-12:
            continue
        s = float(np.interp(load, lo, sig))
        ok = np.isfinite(row)
        steps.append(
            {
                "load": float(load),
                "points": int(ok.sum()),
                "raw": int(np.sum(row[ok] < 0.0)),
                "beyond_noise": int(np.sum(row[ok] + unstable_se * s < 0.0)),
                "sigma": s,
            }
        )

    def first(key):
        return next((r["load"] for r in steps if r[key] > 0), None)

    return {
        "steps": steps,
        "point_steps": int(sum(r["points"] for r in steps)),
        "raw": int(sum(r["raw"] for r in steps)),
        "beyond_noise": int(sum(r["beyond_noise"] for r in steps)),
        "first_raw_load": first("raw"),
        "first_beyond_noise_load": first("beyond_noise"),
        "seeds": K,
        "n": int(n),
        "unstable_se": float(unstable_se),
        "noise_load_range": [float(lo[0]), float(lo[-1])],
    }


# --------------------------------------------------------------------------- merging studies
# study settings that may differ between merged parts: which cases and pieces each ran, and the
# settings of the sweeps and the stress test, which the merged study takes from its first part
_MERGE_FREE = {
    "sizes",
    "seeds",
    "sweep_n",
    "sweeps",
    "stress",
    "condensed",
    "points",
    "df_list",
    "df_list_eps",
    "eps_list",
    "eps_list_df",
    "eps_relative_list",
    "stress_eps",
    "stress_inertial",
    "stress_tol",
}


def merge_results(results: list[dict]) -> dict:
    """One study from parts run separately (e.g. one size or one seed at a time): their cases
    together, the sizes and seeds the union, summarised anew (:func:`summarise`). The parts must
    be the same study: the same test and DEM parameters (but n and seed) and the same path and
    tangent settings; only the sizes, seeds and which pieces each ran (sweeps, stress test,
    condensed, points) may differ. A case (n, seed) in two parts is taken from the first. The
    first part's reference case, sweeps and stress test are kept."""
    if not results:
        raise ValueError("merge: no results")
    first = results[0]
    for i, r in enumerate(results):
        if r.get("kind") != "stability":
            raise ValueError(f"merge: part {i} is not a stability result (kind {r.get('kind')!r})")
    p0 = first["params"]
    for i, r in enumerate(results[1:], start=1):
        p = r["params"]
        if r["test"] != first["test"]:
            raise ValueError(f"merge: part {i} is a {r['test']} test, part 0 a {first['test']} test")
        for k in sorted((set(p) & set(p0)) - {"n", "seed", "study", "units"}):
            if p[k] != p0[k]:
                raise ValueError(f"merge: part {i} has DEM parameter {k} = {p[k]!r}, part 0 {p0[k]!r}")
        s, s0 = p["study"], p0["study"]
        for k in sorted((set(s) & set(s0)) - _MERGE_FREE):
            if s[k] != s0[k]:
                raise ValueError(f"merge: part {i} has study setting {k} = {s[k]!r}, part 0 {s0[k]!r}")
    cases, seen = [], set()
    for r in results:
        for c in r["cases"]:
            if (c["n"], c["seed"]) not in seen:
                seen.add((c["n"], c["seed"]))
                cases.append(c)
    cases.sort(key=lambda c: (c["n"], c["seed"]))
    study = dict(p0["study"])
    sizes = sorted({c["n"] for c in cases if any(c["n"] in r["params"]["study"]["sizes"] for r in results)})
    study["sizes"] = sizes
    study["seeds"] = sorted({c["seed"] for c in cases})
    merged = {
        **first,
        "params": {**p0, "study": study},
        "cases": cases,
        "dem_steps": int(sum(r["dem_steps"] for r in results)),
        "wall_time_s": float(sum(r["wall_time_s"] for r in results)),
        "merged_from": [
            {"sizes": r["params"]["study"]["sizes"], "seeds": r["params"]["study"]["seeds"]} for r in results
        ],
    }
    return summarise(merged)
