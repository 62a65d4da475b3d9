"""Drivers of one periodic DEM cell: sample preparation, drives, relaxation, measurements.

The time loops run in :func:`worker.kernels.advance` (compiled); this module validates,
allocates, chooses the control of each component of F (docs/design.md section 1) and measures.

Control of a drive: a dict with, per component name in ("xx", "xy", "yx", "yy"), either a float
(the prescribed final F component) or ``("stress", target)`` (servo to Cauchy sigma_c = target
[N/m], tension positive), and optionally ``"xx": "isochoric"`` (F_xx = 1 / F_yy).

The rate of a drive follows from the inertial number: the largest absolute component of the
prescribed increment of F per unit time equals I / t_I, t_I = sqrt(<m> / sigma0).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from dataclasses import dataclass

import numpy as np

from . import kernels as K
from .cancel import Cancelled
from .cancel import flag as cancel_flag
from .cancel import release as cancel_release
from .params import DemParams, check_relax_damping, check_relax_fire
from .state import RVEState
from .types import DriveResult

log = logging.getLogger(__name__)

# the state type of this model (worker.models: one registry)
STATE_CLASS = RVEState

COMPONENTS = ("xx", "xy", "yx", "yy")
_COMP_INDEX = {c: k for k, c in enumerate(COMPONENTS)}


# --------------------------------------------------------------------------- sample creation
def make_gas(params: DemParams) -> RVEState:
    """Random granular gas: discs on a jittered square lattice in a square periodic cell."""
    p = params
    rng = np.random.default_rng(p.seed)
    radius = rng.uniform(p.r_min, p.r_max, p.n)
    side = int(math.ceil(math.sqrt(p.n)))
    spacing = 2.0 * p.r_max * 1.05
    length = side * spacing
    sites = rng.permutation(side * side)[: p.n]
    ij = np.stack([sites % side, sites // side], axis=1).astype(np.float64)
    jitter = rng.uniform(-0.02, 0.02, (p.n, 2)) * spacing
    x = (ij + 0.5) * spacing + jitter
    h = np.eye(2) * length
    s = np.mod(x / length, 1.0)
    cut = 2.0 * p.r_max + p.skin
    # the compacted cell (solid fraction about 0.85) must stay wider than 2 (2 r_max + skin)
    if math.sqrt(np.sum(np.pi * radius**2) / 0.85) < 2.0 * cut:
        raise ValueError(
            f"DEM parameter n = {p.n} gives a cell too narrow for its discs: the perpendicular widths "
            f"must stay above 2 (2 r_max + skin) = {2 * cut:.4g} m"
        )
    z2 = np.zeros((p.n, 2))
    z1 = np.zeros(p.n)
    pi, pj, pn = K.build_pairs(s, radius, h, p.skin)
    st = RVEState(
        s=s,
        v=z2.copy(),
        a=z2.copy(),
        b=z2.copy(),
        w=z1.copy(),
        wa=z1.copy(),
        wb=z1.copy(),
        radius=radius,
        h=h,
        h_ref=h.copy(),
        hdot=np.zeros((2, 2)),
        pi=pi,
        pj=pj,
        pn=pn,
        pft=np.zeros(pi.shape[0]),
        pfn=np.zeros(pi.shape[0]),
        s_build=s.copy(),
        h_build=h.copy(),
        servo_int=np.zeros(4),
        servo_target=np.full(4, np.nan),
        params=p,
    )
    return st


def make_state(x, radius, h, params: DemParams, v=None, w=None) -> RVEState:
    """A state from positions x (N,2) [m], radii (N,), cell h (2,2) and optional velocities."""
    x = np.asarray(x, dtype=np.float64)
    radius = np.asarray(radius, dtype=np.float64)
    h = np.asarray(h, dtype=np.float64)
    n = radius.shape[0]
    if x.shape != (n, 2) or h.shape != (2, 2):
        raise ValueError(f"make_state: x must be (N,2) and h (2,2), got {x.shape}, {h.shape}")
    if np.any(radius <= 0):
        raise ValueError("make_state: radii must be > 0")
    cut = 2.0 * radius.max() + params.skin
    w1, w2 = K._perp_widths(h)
    if min(w1, w2) < 2.0 * cut:
        raise ValueError(
            f"cell too narrow for its discs: perpendicular widths {min(w1, w2):.4g} m must stay "
            f"above 2 (2 r_max + skin) = {2 * cut:.4g} m"
        )
    s = np.mod(np.linalg.solve(h, x.T).T, 1.0)
    pi, pj, pn = K.build_pairs(s, radius, h, params.skin)
    z2 = np.zeros((n, 2))
    z1 = np.zeros(n)
    return RVEState(
        s=s,
        v=z2.copy() if v is None else np.array(v, dtype=np.float64),
        a=z2.copy(),
        b=z2.copy(),
        w=z1.copy() if w is None else np.array(w, dtype=np.float64),
        wa=z1.copy(),
        wb=z1.copy(),
        radius=radius.copy(),
        h=h.copy(),
        h_ref=h.copy(),
        hdot=np.zeros((2, 2)),
        pi=pi,
        pj=pj,
        pn=pn,
        pft=np.zeros(pi.shape[0]),
        pfn=np.zeros(pi.shape[0]),
        s_build=s.copy(),
        h_build=h.copy(),
        servo_int=np.zeros(4),
        servo_target=np.full(4, np.nan),
        params=params,
    )


def energy(state: RVEState) -> dict:
    """Kinetic (fluctuation + spin) and elastic (normal and tangential springs) energies [J/m]."""
    p = state.params
    m = state.mass
    ke = 0.5 * float(np.sum(m * np.sum(state.v**2, axis=1)))
    kr = 0.5 * float(np.sum(state.inertia * state.w**2))
    u = state.s[state.pj] + state.pn - state.s[state.pi]
    l = u @ state.h.T
    d = np.sqrt(np.sum(l**2, axis=1))
    ov = np.clip(state.radius[state.pi] + state.radius[state.pj] - d, 0.0, None)
    en = 0.5 * p.kn * float(np.sum(ov**2))
    et = 0.5 * float(np.sum(state.pft**2)) / p.kt if p.kt > 0 else 0.0
    return {"kinetic": ke, "rotational": kr, "normal": en, "tangential": et, "total": ke + kr + en + et}


def _check_state(state: RVEState) -> None:
    for name in ("s", "v", "w", "h", "pft"):
        if not np.all(np.isfinite(getattr(state, name))):
            raise ValueError(f"RVE state array {name} contains NaN or inf")


# --------------------------------------------------------------------------- low-level advance
@dataclass(frozen=True)
class AdvanceInfo:
    steps: int
    status: int  # 0 ok, 1 step cap, 2 NaN, 3 cell too narrow
    residual_force: float
    residual_torque: float
    servo_error: float
    rebuilds: int
    flips: int
    dt_last: float = 0.0  # time step of the last step [s] (FIRE: the adapted one)
    time: float = 0.0  # time integrated [s]
    slip_work: float = 0.0  # work of sliding at the contacts, the frictional dissipation [N m / m]

    @property
    def residual(self) -> float:
        return max(self.residual_force, self.residual_torque)


def _control_arrays(state: RVEState, control: dict):
    F0 = state.F.reshape(4)
    mode = np.zeros(4, dtype=np.int64)
    F_end = F0.copy()
    target = np.zeros(4)
    for key in control:
        if key not in _COMP_INDEX:
            raise ValueError(f"control component must be one of {COMPONENTS}, got {key!r}")
    for c, k in _COMP_INDEX.items():
        spec = control.get(c, None)
        if spec is None:
            continue
        if isinstance(spec, str):
            if spec != "isochoric" or c != "xx":
                raise ValueError(f"control {c}: only 'xx': 'isochoric' is a string control, got {spec!r}")
            mode[k] = 2
        elif isinstance(spec, tuple):
            if len(spec) != 2 or spec[0] != "stress" or not math.isfinite(float(spec[1])):
                raise ValueError(f"control {c}: expected ('stress', target), got {spec!r}")
            mode[k] = 1
            target[k] = float(spec[1])
        else:
            val = float(spec)
            if not math.isfinite(val):
                raise ValueError(f"control {c}: prescribed F component must be finite, got {spec!r}")
            F_end[k] = val
    if mode[0] == 2:
        F_end[0] = 1.0 / F_end[3]
    Fe = F_end.reshape(2, 2)
    if mode[1] == 0 and mode[2] == 0 and mode[0] != 1 and mode[3] != 1 and np.linalg.det(Fe) <= 0.0:
        raise ValueError(f"prescribed F = {Fe.tolist()} would invert the cell (det F <= 0)")
    return mode, F0, F_end, target


def advance(
    state: RVEState,
    control: dict,
    nsteps: int,
    *,
    relax: bool = False,
    tol: float | None = None,
    mu: float | None = None,
    relax_damping: float | None = None,
    relax_fire: bool = False,
) -> tuple[RVEState, AdvanceInfo]:
    """Run the compiled time loop on a copy of ``state``; return the new state and diagnostics.

    ``relax_damping`` (relaxations only; default ``state.params.relax_damping``) and
    ``relax_fire`` (relaxations only: FIRE 2.0 with its adaptive time step up to
    ``params.fire_dt_max``, :func:`worker.kernels.fire_relax`) are options of this run, not of the
    state: the returned state keeps its parameters."""
    if nsteps < 1:
        raise ValueError(f"nsteps must be >= 1, got {nsteps}")
    ld = state.params.relax_damping if relax_damping is None else check_relax_damping(relax_damping)
    fire = check_relax_fire(relax_fire)
    p = state.params
    st = state.copy()
    mode, F0, F_end, target = _control_arrays(st, control)
    # the servo integral belongs to a controlled component; it restarts when the control changes
    for k in range(4):
        if mode[k] != 1 or target[k] != st.servo_target[k]:
            st.servo_int[k] = 0.0
    st.servo_target[:] = np.where(mode == 1, target, np.nan)
    m = st.mass
    mu_ = p.mu if mu is None else mu
    tol_ = p.tol if tol is None else tol
    tI = st.t_inertial
    law = (float(p.kn), float(p.kt), 2.0 * p.damping * math.sqrt(p.kn), float(mu_), bool(p.attractive))
    ctrl = (float(p.sigma0), float(tI), float(p.servo_gain_eff), float(p.servo_max_i / tI), float(p.servo_ti))
    pairs = (st.pi, st.pj, st.pn, st.pft, st.pfn)
    cancel = cancel_flag()  # set from another thread when the dask task running this is cancelled
    # the discs and the cell (updated in place), the pair list and the contact law, and the
    # tolerances with the cancellation flag: the same for both kernels (worker.kernels.advance)
    discs = (st.s, st.v, st.a, st.b, st.w, st.wa, st.wb)
    props = (st.radius, m, st.inertia)
    cell = (st.h, st.h_ref, st.s_build, st.h_build)
    checks = (float(p.servo_tol), int(p.check_every), float(p.flip_tilt), ld, cancel)
    try:
        if relax and fire:
            dt_max = p.fire_dt_max * float(np.sqrt(m.min() / p.kn))
            control = (mode, F_end, target, ctrl, st.servo_int, st.hdot)
            run = (st.dt, max(dt_max, st.dt), p.skin, int(nsteps), float(tol_))
            pi, pj, pn, pft, pfn, res = K.fire_relax(discs, props, cell, pairs, law, control, run, checks)
        else:
            integ = K.GEAR if p.integrator == "gear" else K.VERLET
            control = (mode, F0, F_end, target, ctrl, st.servo_int, st.hdot)
            run = (st.dt, p.skin, integ, int(nsteps), bool(relax), float(tol_))
            pi, pj, pn, pft, pfn, res = K.advance(discs, props, cell, pairs, law, control, run, checks)
    finally:
        cancel_release()
    st.pi, st.pj, st.pn, st.pft, st.pfn = pi, pj, pn, pft, pfn
    info = AdvanceInfo(
        steps=int(res[K.RES_STEPS]),
        status=int(res[K.RES_STATUS]),
        residual_force=float(res[K.RES_RF]),
        residual_torque=float(res[K.RES_RT]),
        servo_error=float(res[K.RES_SERVO]),
        rebuilds=int(res[K.RES_REBUILDS]),
        flips=int(res[K.RES_FLIPS]),
        dt_last=float(res[K.RES_DT]),
        time=float(res[K.RES_TIME]),
        slip_work=float(res[K.RES_SLIP_WORK]),
    )
    st.dem_steps += info.steps
    if info.status == 2:
        raise FloatingPointError("DEM integration produced NaN or inf (time step too large for the contact law?)")
    if info.status == 4:
        raise Cancelled("the task running this DEM work was cancelled")
    if info.status == 3:
        raise ValueError(
            "the cell became too narrow for its discs: perpendicular widths must stay above "
            "2 (2 r_max + skin); use more discs or smaller deformations"
        )
    return st, info


# --------------------------------------------------------------------------- measurements
@dataclass(frozen=True)
class Measures:
    sigma: np.ndarray  # (2,2) Love stress, tension positive [N/m]
    P: np.ndarray  # (2,2) first Piola-Kirchhoff stress
    F: np.ndarray
    p: float  # -(s1+s2)/2
    q: float  # (s1-s2)/2 >= 0
    skew: float  # (sigma_xy - sigma_yx)/2
    phi: float  # solid fraction
    z: float  # mean coordination (force-carrying contacts)
    z_nr: float  # without rattlers (< 2 contacts), LAMMPS definition
    rattlers: float  # fraction of rattlers
    n_contacts: int
    sliding_fraction: float
    kinetic_energy: float  # [J/m]
    residual_force: float
    residual_torque: float


def contact_state(state: RVEState, static: bool = False):
    """Forces at the stored state (no history update): f (N,2), torque (N,), ncont, sigma, pfn, pft.

    The dashpots see the stored fluctuating velocities and the last cell rate ``state.hdot`` (the
    affine field): the stress of a state in motion includes its viscous part, as the kernel's.
    ``static`` leaves the cell rate out (the contact network's elastic and fluctuation forces).
    """
    p = state.params
    n = state.n
    f = np.zeros((n, 2))
    t = np.zeros(n)
    nc = np.zeros(n, dtype=np.int64)
    stress = np.zeros((2, 2))
    pft = state.pft.copy()
    pfn = np.zeros_like(state.pfn)
    K.contact_forces(
        state.s,
        state.v,
        state.w,
        state.radius,
        state.mass,
        state.h,
        np.zeros((2, 2)) if static else state.hdot,
        state.pi,
        state.pj,
        state.pn,
        pft,
        pfn,
        p.kn,
        p.kt,
        2.0 * p.damping * math.sqrt(p.kn),
        p.mu,
        bool(p.attractive),
        state.dt,
        False,
        f,
        t,
        nc,
        stress,
    )
    return f, t, nc, stress / state.area, pfn, pft


def principal(sigma: np.ndarray) -> tuple[float, float]:
    """p = -(s1 + s2)/2 and q = (s1 - s2)/2 of the symmetric part of a 2x2 stress."""
    s = 0.5 * (sigma + sigma.T)
    c = 0.5 * (s[0, 0] + s[1, 1])
    r = math.hypot(0.5 * (s[0, 0] - s[1, 1]), s[0, 1])
    return -c, r


def measure(state: RVEState, static: bool = False, forces=None) -> Measures:
    """Stress, structure and residuals of a state; ``forces``: its :func:`contact_state`, if known."""
    f, t, nc, sigma, pfn, pft = contact_state(state, static) if forces is None else forces
    F = state.F
    J = float(np.linalg.det(F))
    P = J * sigma @ np.linalg.inv(F).T
    pp, qq = principal(sigma)
    active = (pfn != 0.0) | (pft != 0.0)
    n_act = int(active.sum())
    cap = state.params.mu * np.maximum(pfn, 0.0)  # the kernel's Coulomb cap: no friction under tension
    slide = active & (np.abs(pft) >= cap * (1.0 - 1e-12)) & (cap > 0)
    if state.params.mu == 0.0:
        slide = np.zeros_like(active)
    nr = nc >= 2
    z_nr = float(nc[nr].sum() / nr.sum()) if nr.any() else 0.0
    rf, rt = K.residuals(f, t, state.radius, state.pi, state.pj, pfn, pft, nc, float(state.params.sigma0))
    m = state.mass
    ke = 0.5 * float(np.sum(m * np.sum(state.v**2, axis=1)) + np.sum(state.inertia * state.w**2))
    return Measures(
        sigma=sigma,
        P=P,
        F=F,
        p=pp,
        q=qq,
        skew=0.5 * (sigma[0, 1] - sigma[1, 0]),
        phi=float(np.sum(np.pi * state.radius**2) / state.area),
        z=2.0 * n_act / state.n,
        z_nr=z_nr,
        rattlers=float(1.0 - nr.mean()),
        n_contacts=n_act,
        sliding_fraction=float(slide.sum() / n_act) if n_act else 0.0,
        kinetic_energy=ke,
        residual_force=float(rf),
        residual_torque=float(rt),
    )


def contact_keys(state: RVEState, forces=None) -> set:
    """Keys (i, j) of force-carrying contacts (one image per pair: the cell is wide enough)."""
    _, _, _, _, pfn, pft = contact_state(state) if forces is None else forces
    act = (pfn != 0.0) | (pft != 0.0)
    return set(zip(state.pi[act].tolist(), state.pj[act].tolist()))


# --------------------------------------------------------------------------- preparation
@dataclass(frozen=True)
class PrepInfo:
    dem_steps: int
    wall_time_s: float
    residual: float
    servo_error: float
    converged: bool


# Version of the preparation protocol: part of every prepared sample's cache key, so a sample made
# by an older protocol is never taken for one of this one.
PREP_VERSION = 3
# The preparation's own dynamics: samples do not depend on how the Gauss-point runs integrate.
PREP_INTEGRATOR = "verlet"
# Parameters that set how a prepared sample is later driven, not how it is prepared.
RUN_ONLY_FIELDS = (
    "mu",
    "integrator",
    "dt_factor",
    "inertial_number",
    "max_relax_steps",
    "relax_damping",
    "fire_dt_max",
)


def _code_hash() -> str:
    """SHA-256 of the source of the modules a preparation runs (this one, the kernels, the state
    and the parameters): a code change makes a new preparation key."""
    import hashlib
    from pathlib import Path

    here = Path(__file__).resolve().parent
    h = hashlib.sha256()
    for name in ("rve.py", "kernels.py", "state.py", "params.py"):
        h.update(name.encode())
        h.update((here / name).read_bytes())
    return h.hexdigest()


_CODE_HASH = _code_hash()


def prep_key(params: DemParams) -> str:
    """Content key of a preparation: the protocol version, the preparation code and every
    parameter that changes the prepared sample (:func:`prep_params`), so equal keys mean equal
    samples and a sample prepared by other code is never reused."""
    import hashlib

    text = f"v{PREP_VERSION}:{_CODE_HASH}:{prep_params(params).to_json()}"
    return hashlib.sha256(text.encode()).hexdigest()[:24]


def with_params(state: RVEState, params: DemParams) -> RVEState:
    """A prepared sample carrying other run parameters (same arrays): the parameters must
    prepare the same sample (:func:`prep_params` equal), else a ValueError naming the fields."""
    a, b = prep_params(state.params), prep_params(params)
    if a != b:
        diff = [f.name for f in dataclasses.fields(a) if getattr(a, f.name) != getattr(b, f.name)]
        raise ValueError(f"the sample was prepared with other parameters: {', '.join(diff)} differ")
    st = state.copy()
    st.params = params
    return st


def prep_params(params: DemParams) -> DemParams:
    """The parameters the preparation runs with: ``params`` with the run-only fields
    (:data:`RUN_ONLY_FIELDS`) at canonical values and the preparation's integrator, so two
    parameter sets that differ only in how their samples are driven prepare the same sample,
    bit for bit."""
    base = DemParams()
    return params.replace(**{k: getattr(base, k) for k in RUN_ONLY_FIELDS}).replace(integrator=PREP_INTEGRATOR)


def prepare(params: DemParams, *, progress=None) -> tuple[RVEState, PrepInfo]:
    """Isotropic sample at sigma0 (docs/design.md section 1).

    Stage A: random gas compressed isotropically under kinematic control (friction mu_prep) at
    the preparation inertial number until p >= sigma0, by velocity Verlet at its default step.
    Stage B: sigma_xx, sigma_yy and sigma_xy servo-controlled to -sigma0 I with the cell free
    (F_yx held), relaxed (the same Verlet dynamics: FIRE's restarts fight a servo that moves the
    cell) until |sigma - (-sigma0 I)| < servo_tol sigma0 componentwise and R < tol. The prepared cell is the
    reference configuration (F = I). Both stages run with :func:`prep_params`: the sample does not
    depend on the integrator, friction, inertial number or relaxation options it is later driven
    with; the returned state carries ``params`` itself.

    ``progress(stage, measures, steps)`` is called after every chunk of steps (stage
    "compaction" or "servo").
    """
    t0 = time.perf_counter()
    p = prep_params(params)
    st = make_gas(p)
    tI = st.t_inertial
    rate = p.prep_inertial_number / tI
    steps = 0
    # stage A; near jamming the pressure rises by orders of magnitude within a few hundred steps,
    # so the chunks are short once the network carries any stress (it stops close to sigma0,
    # which the servo of stage B then has little to correct)
    chunk = 2000
    while True:
        F = st.F
        shrink = math.exp(-rate * chunk * st.dt)
        st, info = advance(
            st, {"xx": F[0, 0] * shrink, "yy": F[1, 1] * shrink, "xy": F[0, 1], "yx": F[1, 0]}, chunk, mu=p.mu_prep
        )
        steps += info.steps
        ms = measure(st, static=True)  # the network's pressure, not the compaction's viscous part
        if progress:
            progress("compaction", ms, steps)
        if ms.p >= p.sigma0:
            break
        chunk = 2000 if ms.p < 1e-2 * p.sigma0 else 100
        if steps > p.max_prep_steps:
            raise RuntimeError(
                f"preparation: compaction did not reach sigma0 within max_prep_steps = {p.max_prep_steps}"
            )
    # stage B: full stress servo (xy servo on sigma_xy, yx held fixed)
    target = -p.sigma0
    ctrl = {"xx": ("stress", target), "yy": ("stress", target), "xy": ("stress", 0.0), "yx": st.F[1, 0]}
    budget = p.max_prep_steps - steps
    converged = False
    while budget > 0:
        n = min(budget, 20_000)
        st, info = advance(st, ctrl, n, relax=True, mu=p.mu_prep)
        steps += info.steps
        budget -= info.steps
        if progress:
            progress("servo", measure(st), steps)
        if info.status == 0:
            converged = True
            break
    # the prepared cell is the reference configuration
    st.h_ref = st.h.copy()
    st.params = params
    ms = measure(st)
    res = max(ms.residual_force, ms.residual_torque)
    serr = float(np.max(np.abs(0.5 * (ms.sigma + ms.sigma.T) + p.sigma0 * np.eye(2))) / p.sigma0)
    if not converged:
        log.warning("preparation ended at the step cap: R = %.3g, servo error = %.3g", res, serr)
    return st, PrepInfo(
        dem_steps=steps, wall_time_s=time.perf_counter() - t0, residual=res, servo_error=serr, converged=converged
    )


# --------------------------------------------------------------------------- drives
def strain_per_step(state: RVEState, inertial_number: float) -> float:
    """Largest F-component increment per time step at inertial number I: I dt / t_I."""
    return inertial_number * state.dt / state.t_inertial


def steps_for(state: RVEState, F_target: np.ndarray, inertial_number: float) -> int:
    """Number of drive steps from ``state.F`` to ``F_target`` at inertial number I (>= 1)."""
    dF = np.max(np.abs(np.asarray(F_target, dtype=np.float64) - state.F))
    return max(1, int(math.ceil(dF / strain_per_step(state, inertial_number) - 1e-9)))


def relax(
    state: RVEState,
    control: dict | None = None,
    *,
    tol: float | None = None,
    relax_damping: float | None = None,
    max_steps: int | None = None,
    relax_fire: bool = False,
) -> tuple[RVEState, AdvanceInfo]:
    """Relax at fixed prescribed F components (servo components active) until R < tol or the cap."""
    p = state.params
    if control is None:
        F = state.F
        control = {c: F.reshape(4)[k] for c, k in _COMP_INDEX.items()}
    return advance(
        state,
        control,
        int(p.max_relax_steps if max_steps is None else max_steps),
        relax=True,
        tol=tol,
        relax_damping=relax_damping,
        relax_fire=relax_fire,
    )


def drive(
    state: RVEState,
    F_target,
    *,
    nsteps: int | None = None,
    inertial_number: float | None = None,
    tol: float | None = None,
    max_relax_steps: int | None = None,
    relax_damping: float | None = None,
    relax_fire: bool = False,
) -> DriveResult:
    """Drive the cell under full strain control from ``state.F`` to ``F_target``, then relax.

    Parameters
    ----------
    state : committed or base state (not modified).
    F_target : (2, 2) deformation gradient to reach (relative to the reference cell).
    nsteps : drive steps; default from the inertial number (:func:`steps_for`).
    inertial_number : default ``state.params.inertial_number``.
    tol : equilibrium tolerance of the relaxation; default ``state.params.tol``.
    max_relax_steps : relaxation step cap; default ``state.params.max_relax_steps``.
    relax_damping : local damping alpha of the relaxation (the drive is never damped); default
        ``state.params.relax_damping``.
    relax_fire : FIRE velocity control during the relaxation (:func:`worker.kernels.advance`).

    Returns
    -------
    DriveResult with P, sigma, residual, converged (never raises on non-convergence), steps,
    wall time, contacts gained and lost, sliding fraction; ``extra['nsteps']`` drive steps.
    """
    t0 = time.perf_counter()
    Ft = np.asarray(F_target, dtype=np.float64)
    if Ft.shape != (2, 2) or not np.all(np.isfinite(Ft)):
        raise ValueError(f"F_target must be a finite 2x2 array, got {Ft!r}")
    if np.linalg.det(Ft) <= 0.0:
        raise ValueError(f"F_target = {Ft.tolist()} would invert the cell (det F <= 0)")
    _check_state(state)
    check_relax_fire(relax_fire)  # before the drive, not after it
    p = state.params
    I = p.inertial_number if inertial_number is None else float(inertial_number)
    if not I > 0.0:
        raise ValueError(f"inertial_number must be > 0, got {I}")
    n = steps_for(state, Ft, I) if nsteps is None else int(nsteps)
    if n < 1:
        raise ValueError(f"nsteps must be >= 1, got {n}")
    before = contact_keys(state)
    control = {c: Ft.reshape(4)[k] for c, k in _COMP_INDEX.items()}
    st, info = advance(state, control, n)
    relax_cap = int(p.max_relax_steps if max_relax_steps is None else max_relax_steps)
    if relax_cap > 0:
        st, rinfo = advance(
            st, control, relax_cap, relax=True, tol=tol, relax_damping=relax_damping, relax_fire=relax_fire
        )
    else:  # no relaxation: the drive's own, flowing state ("converged" if it is in equilibrium anyway)
        within = info.residual < (p.tol if tol is None else float(tol))
        rinfo = dataclasses.replace(info, steps=0, rebuilds=0, status=0 if within else 1)
    forces = contact_state(st)  # one force evaluation serves the contact changes and the measures
    after = contact_keys(st, forces)
    ms = measure(st, forces=forces)
    return DriveResult(
        state=st,
        F=ms.F,
        P=ms.P,
        sigma=ms.sigma,
        residual=rinfo.residual,
        converged=rinfo.status == 0,
        dem_steps=info.steps + rinfo.steps,
        wall_time_s=time.perf_counter() - t0,
        contacts_gained=len(after - before),
        contacts_lost=len(before - after),
        sliding_fraction=ms.sliding_fraction,
        extra={
            "nsteps": n,
            "relax_steps": rinfo.steps,
            "rebuilds": info.rebuilds + rinfo.rebuilds,
            "residual_force": rinfo.residual_force,
            "residual_torque": rinfo.residual_torque,
            # frictional dissipation [N m / m] of the drive, and of the drive and its relaxation
            "slip_work_drive": info.slip_work,
            "slip_work": info.slip_work + (rinfo.slip_work if relax_cap > 0 else 0.0),
        },
    )


def condensed_tangent(state: RVEState, **kw):
    """Condensed (static, linearised contact network) tangent dP/dF: see :mod:`worker.condensed`."""
    from .condensed import condensed_tangent as _ct

    return _ct(state, **kw)
