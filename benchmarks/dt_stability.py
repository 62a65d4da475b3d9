#!/usr/bin/env python3
"""Stable time-step fraction of the DEM integrators (docs/design.md section 6, docs/benchmarks.md).

The time step is dt = f sqrt(m_min / k_n). For each integrator (gear, verlet), normal damping
zeta (0.98, 0.5, 0 by default) and system, a bisection on f finds the largest stable fraction:

(a) ``chain``: a periodic chain of equal discs (r = r_min) compressed along x (overlap 1e-3 of
    the diameter), perturbed with random velocities along the chain only (a 1D problem: normal
    springs and dashpots only);
(b) ``patch``: a periodic hexagonal crystal of the smallest discs (r = r_min, six contacts each,
    overlap 1e-3 d), perturbed in x, y and spin (normal and tangential springs, rotations);
(c) ``packing``: a dense polydisperse packing prepared by :func:`worker.rve.prepare`
    (N = 400, sigma0 = 1e4, mu = 0.5 during the test), perturbed in x, y and spin.

A trial at fraction f: copy the system, set the perturbation velocities (displacement scale
1e-3 of the mean overlap, so the contacts stay closed and below the Coulomb limit: the linear
regime), run ``--steps`` steps at fixed cell in chunks with :func:`worker.rve.advance` and watch
the fluctuation energy E(t) - E_eq (kinetic + rotational + spring energies minus those of the
unperturbed system). The trial is unstable when the run produces NaN/inf (or the kernel raises
FloatingPointError or ZeroDivisionError) or the fluctuation energy exceeds ``--growth`` (10) times its initial value at any chunk; stable otherwise. The
bisection starts from the bracket [0.005, 1.6] and stops when the bracket is narrower than
``--resolution`` (0.002): it reports ``stable`` (the largest fraction found stable) and
``unstable`` (the smallest found unstable).

Since DemParams refuses dt_factor above ``worker.params.DT_LIMIT``, this script raises that
dict at runtime (in this process only; the file is untouched) and restores it at the end.

For the chain a modal analysis gives the exact linear answer to compare with: the chain's
stiffness and damping matrices are both proportional to the graph Laplacian (eigenvalues
lambda in (0, 4]), so mode lambda is the scalar oscillator x'' = -lambda w0^2 x - sqrt(2) zeta
lambda w0 x' (w0 = sqrt(k_n/m), m_eff = m/2, modal damping ratio zeta sqrt(lambda/2)). The
same holds for the normal springs of the equal-disc patch (its 2D stiffness sum n n^T has
lambda_max = 6 for the hexagonal crystal, modal damping ratio up to 1.7 zeta); that "theory"
neglects the tangential springs and the spins, which the mu = 0 variant (``--mu 0``) shows
do not set the limit there. The script
builds the one-step amplification matrix of each integrator as docs/design.md section 6 describes it
(Gear: 4-value predictor, forces incl. the dashpot at the predicted state, corrector
c = (1/6, 5/6, 1, 1/3); velocity Verlet: half kick, drift, dashpot at the half-step velocity,
half kick) and bisects on its spectral radius (max over lambda) <= 1.

Usage::

    NUMBA_CACHE_DIR=.numba_cache NUMBA_NUM_THREADS=1 OMP_NUM_THREADS=1 \\
        python3 benchmarks/dt_stability.py [--systems chain patch packing] [--zetas 0.98 0.5 0] \\
        [--integrators gear verlet] [--steps 40000] [--json out.json] [--quick]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(HERE)
os.environ.setdefault("NUMBA_CACHE_DIR", os.path.join(REPO, ".numba_cache"))
os.environ.setdefault("NUMBA_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
if REPO not in sys.path:
    sys.path.insert(0, REPO)

import numpy as np  # noqa: E402

import worker.params as wparams  # noqa: E402
from worker import rve  # noqa: E402
from worker.params import DemParams  # noqa: E402
from worker.state import RVEState  # noqa: E402

SIGMA0 = 1.0e4  # the LAMMPS anchor's; results are dimensionless at fixed kappa
COMPRESSION = 1.0e-3  # overlap / diameter of the chain and the patch (kappa = 1000 scale)
PERT = 1.0e-3  # perturbation displacement scale / mean overlap


# ----------------------------------------------------------------------------- systems
def _base_params(**kw) -> DemParams:
    return DemParams(sigma0=SIGMA0, **kw)


def chain_system(m_discs: int = 16):
    """Periodic chain of equal discs (r_min) along x, compressed by COMPRESSION."""
    p = _base_params(n=m_discs)
    r = p.r_min
    a = 2.0 * r * (1.0 - COMPRESSION)
    lx = m_discs * a
    ly = 4.0 * (2.0 * r + p.skin) * 1.5
    x = np.stack([(np.arange(m_discs) + 0.5) * a, np.full(m_discs, 0.5 * ly)], axis=1)
    h = np.diag([lx, ly])
    return dict(
        x=x,
        radius=np.full(m_discs, r),
        h=h,
        dims=("x",),
        desc=f"periodic chain of {m_discs} equal discs r = {r * 1e3:g} mm, overlap {COMPRESSION:g} d, "
        "perturbation along x only",
    )


def patch_system(nx: int = 8, ny: int = 8):
    """Periodic hexagonal crystal of the smallest discs (six contacts each)."""
    if ny % 2:
        raise ValueError("ny must be even for a periodic hexagonal patch")
    p = _base_params(n=nx * ny)
    r = p.r_min
    a = 2.0 * r * (1.0 - COMPRESSION)
    dy = a * math.sqrt(3.0) / 2.0
    x = np.array([[(i + 0.5 * (j % 2) + 0.25) * a, (j + 0.5) * dy] for j in range(ny) for i in range(nx)])
    h = np.diag([nx * a, ny * dy])
    return dict(
        x=x,
        radius=np.full(nx * ny, r),
        h=h,
        dims=("x", "y", "w"),
        desc=f"periodic hexagonal patch of {nx * ny} discs r = r_min = {r * 1e3:g} mm, overlap {COMPRESSION:g} d, "
        "perturbation in x, y and spin",
    )


def packing_system(workdir: str, n: int = 400, seed: int = 1):
    """Dense polydisperse packing from rve.prepare (cached as an .npz of RVEState.to_dict())."""
    os.makedirs(workdir, exist_ok=True)
    path = os.path.join(workdir, f"ours_prep_{n}_s{seed}_sigma{SIGMA0:g}.npz")
    if os.path.exists(path):
        with np.load(path, allow_pickle=False) as z:
            st = RVEState.from_dict({k: z[k] for k in z.files})
        wall = None
    else:
        t0 = time.perf_counter()
        st, _ = rve.prepare(_base_params(n=n, seed=seed))
        wall = time.perf_counter() - t0
        np.savez(path, **st.to_dict())
    ms = rve.measure(st)
    return dict(
        x=st.positions,
        radius=st.radius.copy(),
        h=st.h.copy(),
        dims=("x", "y", "w"),
        desc=f"rve.prepare(n={n}, seed={seed}, sigma0={SIGMA0:g}, mu_prep=0): phi = {ms.phi:.4f}, "
        f"z = {ms.z:.3f}, R = {max(ms.residual_force, ms.residual_torque):.2g}; tested with mu = 0.5; "
        "perturbation in x, y and spin",
        prep_wall_s=wall,
        cache=path,
    )


# ----------------------------------------------------------------------------- one trial
class Trial:
    """A system with fixed perturbation; ``run(integrator, zeta, f)`` -> (stable, info)."""

    def __init__(self, sysd: dict, steps: int, chunk: int, growth: float, seed: int = 7, mu: float = 0.5):
        self.mu = mu
        self.sys = sysd
        self.steps = steps
        self.chunk = chunk
        self.growth = growth
        n = len(sysd["radius"])
        p = _base_params(n=n)
        self.m_min = float(np.min(p.rho * np.pi * sysd["radius"] ** 2))
        delta = 2.0 * p.r_min / p.kappa  # mean overlap scale d / kappa
        w0 = math.sqrt(p.kn / self.m_min)
        v0 = PERT * delta * w0
        rng = np.random.default_rng(seed)
        v = np.zeros((n, 2))
        w = np.zeros(n)
        if "x" in sysd["dims"]:
            v[:, 0] = rng.normal(0.0, v0, n)
        if "y" in sysd["dims"]:
            v[:, 1] = rng.normal(0.0, v0, n)
        if "w" in sysd["dims"]:
            w[:] = rng.normal(0.0, v0 / p.r_min, n)
        v -= v.mean(axis=0)
        self.v, self.w = v, w

    def run(self, integrator: str, zeta: float, f: float):
        n = len(self.sys["radius"])
        p = _base_params(n=n, integrator=integrator, damping=zeta, dt_factor=f, mu=self.mu)
        st0 = rve.make_state(self.sys["x"], self.sys["radius"], self.sys["h"], p)
        e_ref = rve.energy(st0)["total"]
        st = rve.make_state(self.sys["x"], self.sys["radius"], self.sys["h"], p, v=self.v, w=self.w)
        e0 = rve.energy(st)["total"] - e_ref
        F = st.F
        ctrl = {"xx": F[0, 0], "xy": F[0, 1], "yx": F[1, 0], "yy": F[1, 1]}
        done, rmax, ratio, k = 0, 0.0, 1.0, 16
        while done < self.steps:
            # chunks of 16, 32, ... up to ``chunk`` steps: a fast divergence is caught before it
            # overflows (a NaN/inf position reaching a neighbour-list build is undefined behaviour)
            k = min(k, self.chunk, self.steps - done)
            try:
                st, _ = rve.advance(st, ctrl, k)
            except (FloatingPointError, ZeroDivisionError) as exc:
                return False, dict(steps=done + k, reason=type(exc).__name__, ratio_max=float("inf"))
            done += k
            k *= 2
            ratio = (rve.energy(st)["total"] - e_ref) / e0
            if not math.isfinite(ratio):
                return False, dict(steps=done, reason="nan", ratio_max=float("inf"))
            rmax = max(rmax, ratio)
            if ratio > self.growth:
                return False, dict(steps=done, reason="growth", ratio_max=rmax)
        return True, dict(steps=done, reason="ok", ratio_max=rmax, ratio_end=ratio)


def bisect(trial: Trial, integrator: str, zeta: float, lo: float = 0.005, hi: float = 1.6, resolution: float = 0.002):
    log = []
    ok, info = trial.run(integrator, zeta, lo)
    log.append((lo, ok, info))
    if not ok:
        return dict(stable=None, unstable=lo, trials=log)
    ok, info = trial.run(integrator, zeta, hi)
    log.append((hi, ok, info))
    if ok:
        return dict(stable=hi, unstable=None, trials=log)
    while hi - lo > resolution:
        mid = 0.5 * (lo + hi)
        ok, info = trial.run(integrator, zeta, mid)
        log.append((mid, ok, info))
        if ok:
            lo = mid
        else:
            hi = mid
    return dict(stable=lo, unstable=hi, trials=log)


# ----------------------------------------------------------------------------- modal theory (chain)
def _verlet_map(wdt: float, cdt: float) -> np.ndarray:
    """one step of velocity Verlet for x'' = -w^2 x - c x' (dt = 1 units), state (x, v, a)"""
    M = np.zeros((3, 3))
    for k in range(3):
        x, v, a = np.eye(3)[k]
        vh = v + 0.5 * a
        x1 = x + vh
        a1 = -(wdt**2) * x1 - cdt * vh
        M[:, k] = (x1, vh + 0.5 * a1, a1)
    return M


def _gear_map(wdt: float, cdt: float) -> np.ndarray:
    """one step of Gear's 4-value predictor-corrector (docs/design.md section 6), dt = 1 units,
    Nordsieck state (r0, r1, r2, r3) = (x, v, a/2, b/6); forces at the predicted state"""
    c = (1.0 / 6.0, 5.0 / 6.0, 1.0, 1.0 / 3.0)
    M = np.zeros((4, 4))
    for k in range(4):
        r0, r1, r2, r3 = np.eye(4)[k]
        p0, p1, p2, p3 = r0 + r1 + r2 + r3, r1 + 2 * r2 + 3 * r3, r2 + 3 * r3, r3
        a = -(wdt**2) * p0 - cdt * p1
        corr = 0.5 * a - p2
        M[:, k] = (p0 + c[0] * corr, p1 + c[1] * corr, p2 + c[2] * corr, p3 + c[3] * corr)
    return M


def chain_spectral_radius(integrator: str, zeta: float, f: float, lambdas=None) -> float:
    lambdas = np.linspace(1e-3, 4.0, 800) if lambdas is None else lambdas
    mk = _gear_map if integrator == "gear" else _verlet_map
    rho = 0.0
    for lam in lambdas:
        wdt = math.sqrt(lam) * f
        cdt = math.sqrt(2.0) * zeta * lam * f
        rho = max(rho, float(np.max(np.abs(np.linalg.eigvals(mk(wdt, cdt))))))
    return rho


def normal_laplacian_eigs(sysd: dict, dims: int) -> np.ndarray:
    """eigenvalues (units k_n/m) of the normal-spring stiffness of an equal-disc system:
    K = sum over touching pairs of n n^T blocks (``dims`` = 1: x only, for the chain). With
    equal masses the linearised dashpots give C = (eta_n / k_n) K, so every mode is the scalar
    oscillator of the chain formula (geometric stiffness f_n/d is neglected: 1e-3 k_n here)"""
    p = _base_params(n=len(sysd["radius"]))
    st = rve.make_state(sysd["x"], sysd["radius"], sysd["h"], p)
    n = st.n
    Kmat = np.zeros((dims * n, dims * n))
    for i, j, img in zip(st.pi, st.pj, st.pn):
        l = st.h @ (st.s[j] + img - st.s[i])
        d = float(np.hypot(*l))
        if d >= st.radius[i] + st.radius[j]:
            continue
        nv = (l / d)[:dims]
        B = np.outer(nv, nv)
        for a_, b_, sg in ((i, i, 1), (j, j, 1), (i, j, -1), (j, i, -1)):
            Kmat[dims * a_ : dims * a_ + dims, dims * b_ : dims * b_ + dims] += sg * B
    lam = np.linalg.eigvalsh(Kmat)
    lam = np.unique(np.round(lam[lam > 1e-9], 9))
    return lam


def chain_theory_limit(integrator: str, zeta: float, m_discs: int = 16, tol: float = 1e-9, lambdas=None) -> float:
    """largest f with spectral radius <= 1 + tol over the modes (default: the chain's,
    lambda = 4 sin^2(pi k / M)); ``lambdas`` in units of k_n/m for other equal-disc systems"""
    if lambdas is None:
        lambdas = np.array([4.0 * math.sin(math.pi * k / m_discs) ** 2 for k in range(1, m_discs // 2 + 1)])
    lo, hi = 1e-3, 3.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if chain_spectral_radius(integrator, zeta, mid, lambdas) <= 1.0 + tol:
            lo = mid
        else:
            hi = mid
    return lo


# ----------------------------------------------------------------------------- main
def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--systems", nargs="+", default=["chain", "patch", "packing"], choices=["chain", "patch", "packing"]
    )
    ap.add_argument("--integrators", nargs="+", default=["gear", "verlet"], choices=["gear", "verlet"])
    ap.add_argument("--zetas", nargs="+", type=float, default=[0.98, 0.5, 0.0])
    ap.add_argument("--steps", type=int, default=40000, help="steps per trial (default 40000)")
    ap.add_argument("--chunk", type=int, default=1000, help="steps between energy checks")
    ap.add_argument("--growth", type=float, default=10.0, help="fluctuation-energy growth factor = unstable")
    ap.add_argument("--resolution", type=float, default=0.002)
    ap.add_argument("--chain-n", type=int, default=16, help="discs in the chain (even: the alternating mode exists)")
    ap.add_argument("--patch-size", type=int, nargs=2, default=[8, 8], metavar=("NX", "NY"))
    ap.add_argument(
        "--mu",
        type=float,
        default=0.5,
        help="friction during the trials (0: no tangential springs, normal contacts only)",
    )
    ap.add_argument("--packing-n", type=int, default=400)
    ap.add_argument("--packing-seed", type=int, default=1)
    ap.add_argument(
        "--workdir",
        default=os.environ.get("RVEFARM_BENCH_DIR", os.path.join(tempfile.gettempdir(), "rvefarm-bench")),
        help="cache of the prepared packing",
    )
    ap.add_argument(
        "--quick", action="store_true", help="smoke run: chain only, zeta 0.98, 5000 steps, resolution 0.01"
    )
    ap.add_argument("--json", help="write all results here")
    a = ap.parse_args(argv)
    if a.quick:
        a.systems, a.zetas, a.steps, a.resolution = ["chain"], [0.98], 5000, 0.01

    saved = dict(wparams.DT_LIMIT)
    wparams.DT_LIMIT.update({k: 10.0 for k in wparams.DT_LIMIT})  # runtime only, restored below
    t_start = time.perf_counter()
    out = dict(
        mu=a.mu,
        dt_limit_in_params=saved,
        dt_default_in_params=dict(wparams.DT_DEFAULT),
        steps=a.steps,
        chunk=a.chunk,
        growth=a.growth,
        resolution=a.resolution,
        results=[],
        systems={},
        theory_chain={},
    )
    try:
        # warm-up (numba compile or cache load), reported separately
        t0 = time.perf_counter()
        tr = Trial(chain_system(), 10, 10, a.growth)
        tr.run("gear", 0.98, 0.01)
        out["first_call_s"] = time.perf_counter() - t0
        builders = dict(
            chain=lambda: chain_system(a.chain_n),
            patch=lambda: patch_system(*a.patch_size),
            packing=lambda: packing_system(a.workdir, a.packing_n, a.packing_seed),
        )
        for name in a.systems:
            sysd = builders[name]()
            out["systems"][name] = {k: v for k, v in sysd.items() if k in ("desc", "prep_wall_s", "cache")}
            print(f"# {name}: {sysd['desc']}", flush=True)
            trial = Trial(sysd, a.steps, a.chunk, a.growth, mu=a.mu)
            for integ in a.integrators:
                for zeta in a.zetas:
                    t0 = time.perf_counter()
                    b = bisect(trial, integ, zeta, resolution=a.resolution)
                    row = dict(
                        system=name,
                        integrator=integ,
                        zeta=zeta,
                        stable=b["stable"],
                        unstable=b["unstable"],
                        wall_s=time.perf_counter() - t0,
                        n_trials=len(b["trials"]),
                        trials=[dict(f=f, stable=ok, **inf) for f, ok, inf in b["trials"]],
                    )
                    if name == "chain":
                        row["theory"] = chain_theory_limit(integ, zeta, a.chain_n)
                        out["theory_chain"][f"{integ}_{zeta:g}"] = row["theory"]
                    elif name == "patch":
                        if "lambdas" not in sysd:
                            sysd["lambdas"] = normal_laplacian_eigs(sysd, 2)
                            out["systems"][name]["lambda_max"] = float(sysd["lambdas"].max())
                        row["theory"] = chain_theory_limit(integ, zeta, lambdas=sysd["lambdas"])
                        out.setdefault("theory_patch", {})[f"{integ}_{zeta:g}"] = row["theory"]
                    out["results"].append(row)
                    th = f"  theory {row['theory']:.4f}" if "theory" in row else ""
                    print(
                        f"{name:8s} {integ:6s} zeta={zeta:<5g} stable {b['stable']}  unstable {b['unstable']}{th}"
                        f"  ({row['wall_s']:.2f} s, {row['n_trials']} trials)",
                        flush=True,
                    )
                # the shipped fractions themselves, at the default damping
                zdef = DemParams().damping
                for label, f in (("default", wparams.DT_DEFAULT[integ]), ("limit", saved[integ])):
                    ok, info = trial.run(integ, zdef, f)
                    out.setdefault("shipped", []).append(
                        dict(system=name, integrator=integ, zeta=zdef, which=label, f=f, stable=ok, **info)
                    )
                    print(
                        f"{name:8s} {integ:6s} zeta={zdef:<5g} DT_{label.upper()} = {f}: "
                        f"{'stable' if ok else 'UNSTABLE'} ({info['reason']}, {info['steps']} steps, "
                        f"max energy ratio {info['ratio_max']:.3g})",
                        flush=True,
                    )
    finally:
        wparams.DT_LIMIT.clear()
        wparams.DT_LIMIT.update(saved)
    out["wall_s"] = time.perf_counter() - t_start

    # summary table
    print()
    print(
        f"stable dt fraction of sqrt(m_min/k_n), {a.steps} steps per trial, unstable = NaN or fluctuation energy "
        f"> {a.growth:g} x initial; largest stable (smallest unstable)"
    )
    zs = a.zetas
    head = "| system | integrator | " + " | ".join(f"zeta = {z:g}" for z in zs) + " |"
    print(head)
    print("|" + " --- |" * (2 + len(zs)))
    for name in a.systems:
        for integ in a.integrators:
            cells = []
            for z in zs:
                r = next(
                    r for r in out["results"] if r["system"] == name and r["integrator"] == integ and r["zeta"] == z
                )
                c = (
                    f"{r['stable']:.3f} ({r['unstable']:.3f})"
                    if r["stable"] is not None and r["unstable"] is not None
                    else f"{r['stable']} ({r['unstable']})"
                )
                if "theory" in r:
                    c += f", theory {r['theory']:.3f}"
                cells.append(c)
            print(f"| {name} | {integ} | " + " | ".join(cells) + " |")
    lim_rows = [r for r in out["results"] if r["zeta"] == 0.98 and r["stable"] is not None]
    for integ in a.integrators:
        rs = [r["stable"] for r in lim_rows if r["integrator"] == integ]
        if rs:
            worst = min(rs)
            verdict = "consistent" if worst >= saved[integ] else "LOWER than"
            print(
                f"{integ}: smallest measured limit at zeta = 0.98 is {worst:.3f}; DT_LIMIT = {saved[integ]} "
                f"({verdict} DT_LIMIT), default {wparams.DT_DEFAULT[integ]}"
            )
            out.setdefault("verdict", {})[integ] = dict(
                min_stable_zeta098=worst, dt_limit=saved[integ], dt_limit_safe=worst >= saved[integ]
            )
    for r in out.get("shipped", []):
        if not r["stable"]:
            print(
                f"WARNING: {r['system']} {r['integrator']} at DT_{r['which'].upper()} = {r['f']} (zeta {r['zeta']}) is unstable"
            )
    print(f"total wall time {out['wall_s']:.1f} s (first call incl. compile/cache load {out['first_call_s']:.2f} s)")
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(out, fh, indent=1, default=float)
    return 0


if __name__ == "__main__":
    sys.exit(main())
