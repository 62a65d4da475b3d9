#!/usr/bin/env python3
"""DEM speed beside LAMMPS, and the physics check against the LAMMPS anchor (docs/benchmarks.md).

Speed. For each N (400, 1024, 3025, 4900 by default; N = n_side^2 for LAMMPS):

1. LAMMPS prepares the packing (``benchmarks/lammps_anchor.prepare``: frictionless compaction to
   p = sigma0 = 1e4 N/m) and exports it (``export_packing``); our DEM loads the very same
   positions, radii and cell with :func:`worker.rve.make_state` (sigma0 = 1e4, kappa = 1000,
   zeta = 0.98, mu = 0.5, k_t = k_n: the anchor's model).
2. Both codes pre-shear their copy to a steady state: simple shear at I = 1e-2 to strain 1.5
   (LAMMPS: in.shear.lmp with rampI = 1e-2, as ``--protocol timing`` of the harness; ours:
   F_xy imposed, F_xx = 1, F_yx = 0, sigma_yy = -sigma0 servo, velocity Verlet at 0.15).
3. Timing at I = 1e-3 from the pre-sheared states, interleaved: every repetition runs LAMMPS
   (``time_shear``, one run: ``--nwarm`` (4000) untimed + ``--steps`` (20000) timed steps, its
   own "Loop time"), ours with Gear at dt = 0.05 t_c and ours with velocity Verlet at 0.15 t_c
   (each: ``--steps`` steps of :func:`worker.rve.advance` timed with perf_counter, from a state
   advanced by ``--nwarm`` untimed steps at I = 1e-3, after a first call that loads or compiles
   the numba kernels), in an order rotating with the repetition. A run counts as clean when
   its process had >= 95 % of a core (LAMMPS's "% CPU use"; ours: own CPU / wall); the table
   quotes medians over all runs, the clean-only medians are printed and stored beside them.
   t_c = sqrt(m_min / k_n); LAMMPS runs at 0.15 t_c.
   Figures: ns per particle-step (median over repetitions) and seconds per unit of strain at
   I = 1e-3 (ns per particle-step x N x steps per unit strain; steps per unit strain =
   t_I / (I dt), so Gear at 0.05 needs 3x the steps of LAMMPS or Verlet at 0.15). Ratios
   ours / LAMMPS are taken per repetition (adjacent runs) and their median is quoted. Goal of
   the issue: ratio <= 0.5 per particle-step and per unit strain at every N.
   ``other_cores`` is the CPU used by other processes during each run (/proc/stat minus our
   own CPU time): near 1 means the second core of this 2-core box was busy.
4. Profile (``--no-profile`` to skip): CPU time of one of our steps split into the force kernel
   (as ``advance`` calls it), list rebuilds (build_pairs x rebuild rate) and the rest.
Without LAMMPS (or with ``--no-lammps``) our DEM is timed alone on samples from rve.prepare.
The cold numba compile (fresh cache, subprocess) is measured separately (``--no-compile``).

Base RVE step: 400 discs prepared by :func:`worker.rve.prepare` (seed 1, sigma0 = 1e4),
:func:`worker.rve.drive` by a strain increment 1e-3 at I = 1e-3 (compression F_yy = 0.999 and
shear F_xy = 0.001, full strain control) and relaxation to R < 1e-5; wall time, drive and
relaxation steps, for both integrators.

Physics (N = 400, the LAMMPS-prepared packing of the speed part, mu = 0.5; the anchor README's
protocol): s1 = shear at I = 1e-2 to strain 1.5 from the frictionless state; steady shear at
I = 1e-2 over strain 4 from s1; s2 = shear at I = 1e-3 over strain 1 from s1; steady shear at
I = 1e-3 over strain 2 from s2. Samples every 0.005 strain (as the harness's thermo rows):
mu* = <|sigma_xy|>/<p> (ratio of means, sigma_xy the symmetric part), phi, z_nr (contacts of
discs with >= 2 contacts / their number, LAMMPS's definition), rattler fraction, p/sigma0;
+- are 4-block standard errors. The stress of a sample is the Love stress of the stored state
evaluated with the cell rate of the drive (dh/dt = dF/dt h_ref over the last chunk), i.e. with
the affine part of the contact velocities in the dashpot, as LAMMPS's ``compute pressure``; the
figure of :func:`worker.rve.measure` (which evaluates the dashpot without the cell rate) is
reported beside it. Compacted phi: :func:`worker.rve.prepare` (mu_prep = 0) over
``--prep-seeds`` seeds. References (the LAMMPS anchor's own figures for this model, docs/lammps.md):
I = 1e-3: mu* 0.290-0.293, phi 0.812-0.817, z_nr 3.30-3.32; I = 1e-2: mu* 0.304-0.307,
phi 0.807-0.810; compaction phi 0.848-0.850. PASS when the value lies within the reference
range widened by 2 standard errors (ours) plus a margin: mu* 0.010, phi 0.003, z_nr 0.03,
compacted phi 0.003 (allowance for the sample-to-sample spread of N = 400 cells and the
different servo and preparation protocols). By default the physics runs with velocity Verlet
at 0.15 t_c (like for like with LAMMPS, 1.35e6 steps, about 30 s) and with Gear at 0.05 t_c
(3x the steps, about 1.5-3 min); ``--lammps-physics`` adds the same protocol in LAMMPS on the
same packing (about 2 min).

Usage (one heavy process at a time; states and LAMMPS restarts are cached in --workdir)::

    NUMBA_CACHE_DIR=.numba_cache NUMBA_NUM_THREADS=1 OMP_NUM_THREADS=1 \\
        python3 benchmarks/dem_speed.py [--n 400 1024 3025 4900] [--reps 5] [--steps 20000] \\
        [--quick] [--json OUT] [--workdir DIR] [--no-physics] [--no-base-step] [--no-compile] \\
        [--only-physics] [--lammps-physics] [--no-lammps] [--nwarm 4000] [--no-profile]
"""

from __future__ import annotations

import argparse
import inspect
import json
import math
import os
import statistics
import subprocess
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

import benchmarks.lammps_anchor as la  # noqa: E402
from worker import kernels as K  # noqa: E402
from worker import rve  # noqa: E402
from worker.params import DemParams  # noqa: E402
from worker.state import RVEState  # noqa: E402

SIGMA0 = 1.0e4  # the anchor's sigma0 (results are dimensionless at fixed kappa)
LAMMPS_DT_FACTOR = 0.15
PRE_I, PRE_STRAIN = 1.0e-2, 1.5
TIME_I = 1.0e-3
REF = {  # anchor README ranges
    "I=1e-3": {"mu": (0.290, 0.293), "phi": (0.812, 0.817), "z_nr": (3.30, 3.32)},
    "I=1e-2": {"mu": (0.304, 0.307), "phi": (0.807, 0.810)},
    "prep": {"phi": (0.848, 0.850)},
}
MARGIN = {"mu": 0.010, "phi": 0.003, "z_nr": 0.03}


def log(msg):
    print(f"[dem_speed {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


# ----------------------------------------------------------------------------- helpers
class CpuMeter:
    """Wall time and the CPU used by other processes (cores) during a block."""

    def __enter__(self):
        self.j0, self.p0, self.t0 = la._cpu_jiffies(), time.process_time(), time.perf_counter()
        return self

    def __exit__(self, *exc):
        self.wall = time.perf_counter() - self.t0
        own = time.process_time() - self.p0  # this process only (ns resolution; os.times ticks at 10 ms)
        j1 = la._cpu_jiffies()
        self.own_cpu = own
        self.other = None
        if self.j0 and j1 and self.wall > 0:
            self.other = max(0.0, ((j1[0] - self.j0[0]) / os.sysconf("SC_CLK_TCK") - own) / self.wall)
        return False


def params(n, integrator="verlet", **kw) -> DemParams:
    return DemParams(n=n, sigma0=SIGMA0, integrator=integrator, **kw)


def with_integrator(st: RVEState, integrator: str) -> RVEState:
    s = st.copy()
    s.params = st.params.replace(integrator=integrator, dt_factor=None)
    return s


def save_state(st: RVEState, path: str) -> None:
    np.savez(path, **st.to_dict())


def load_state(path: str) -> RVEState:
    with np.load(path, allow_pickle=False) as z:
        return RVEState.from_dict({k: z[k] for k in z.files})


def shear_ctrl(gamma: float) -> dict:
    return {"xx": 1.0, "xy": float(gamma), "yx": 0.0, "yy": ("stress", -SIGMA0)}


def shear_by(st: RVEState, strain: float, I: float):
    n = max(1, int(round(strain / rve.strain_per_step(st, I))))
    return rve.advance(st, shear_ctrl(st.F[0, 1] + n * rve.strain_per_step(st, I)), n)


def med(xs):
    xs = [x for x in xs if x is not None]
    return statistics.median(xs) if xs else None


def block_se(a, nb=4):
    a = np.asarray(a, float)
    if len(a) < 2 * nb:
        return float("nan")
    b = np.array([c.mean() for c in np.array_split(a, nb)])
    return float(b.std(ddof=1) / math.sqrt(nb))


# ----------------------------------------------------------------------------- samples
def lammps_packing(N: int, seed: int, wd: str):
    """LAMMPS prep (cached) and its export (cached) -> (prep dict, packing dict)"""
    n_side = int(round(math.sqrt(N)))
    if n_side * n_side != N:
        raise ValueError(f"N = {N} is not a square: LAMMPS's prep needs N = n_side^2")
    t0 = time.perf_counter()
    prep = la.prepare(n_side, seed, wd)
    path = os.path.join(wd, f"packing_{N}_s{seed}.npz")
    if not os.path.exists(path):
        la.export_packing(prep["restart"], path)
    pk = la.load_packing(path)
    prep["bench_wall_s"] = time.perf_counter() - t0
    return prep, pk


def lammps_preshear(prep: dict, N: int, seed: int, wd: str, strain: float):
    s1 = os.path.join(wd, f"s1_{N}_s{seed}_g{strain:g}.restart")
    if not os.path.exists(s1):
        log(f"LAMMPS pre-shear N={N} I={PRE_I:g} strain {strain:g}")
        r = la.shear_physics(
            prep["restart"],
            I=PRE_I,
            strain=strain,
            rampI=PRE_I,
            save=s1,
            thermo_strain=max(0.02, strain / 50.0),
            workdir=wd,
        )
        with open(s1 + ".json", "w") as fh:
            json.dump({k: v for k, v in r.items() if k != "series"}, fh, indent=1, default=float)
    with open(s1 + ".json") as fh:
        return s1, json.load(fh)


def ours_from_packing(pk: dict, integrator="verlet") -> RVEState:
    N = len(pk["radius"])
    return rve.make_state(pk["x"], pk["radius"], pk["cell"], params(N, integrator), v=pk["v"], w=pk["omega"])


def ours_preshear(st0: RVEState, tag: str, wd: str, strain: float):
    path = os.path.join(wd, f"ours_s1_{tag}_g{strain:g}.npz")
    if os.path.exists(path):
        return load_state(path), None
    log(f"our pre-shear {tag} I={PRE_I:g} strain {strain:g}")
    with CpuMeter() as cm:
        st, info = shear_by(st0, strain, PRE_I)
    save_state(st, path)
    return st, dict(steps=info.steps, wall_s=cm.wall, rebuilds=info.rebuilds, flips=info.flips)


def ours_prepared(n: int, seed: int, wd: str):
    path = os.path.join(wd, f"ours_prep_{n}_s{seed}_sigma{SIGMA0:g}.npz")
    if os.path.exists(path):
        return load_state(path), None
    with CpuMeter() as cm:
        st, info = rve.prepare(params(n, "gear", seed=seed))
    save_state(st, path)
    return st, dict(dem_steps=info.dem_steps, wall_s=cm.wall, residual=info.residual, converged=info.converged)


# ----------------------------------------------------------------------------- timing
def time_ours(st: RVEState, nsteps: int):
    gamma = st.F[0, 1] + nsteps * rve.strain_per_step(st, TIME_I)
    with CpuMeter() as cm:
        st2, info = rve.advance(st, shear_ctrl(gamma), nsteps)
    return dict(
        ns_per_particle_step=cm.wall / nsteps / st.n * 1e9,
        wall_s=cm.wall,
        other_cores=cm.other,
        cpu_pct=100.0 * cm.own_cpu / cm.wall,
        ns_cpu=cm.own_cpu / nsteps / st.n * 1e9,
        cpu_s=cm.own_cpu,
        rebuilds=info.rebuilds,
        flips=info.flips,
        pairs=int(st2.pi.shape[0]),
    )


def profile_ours(st: RVEState, nsteps: int = 5000, reps: int = 3):
    """cost split of one step in CPU time of this process (robust to a busy second core), all
    measured here back to back (medians of ``reps``): a plain
    advance of ``nsteps`` steps (step time and rebuild rate), contact_forces and build_pairs
    timed in isolation (the Python call overhead, measured with empty pair arrays, subtracted);
    the rest (integrator, list check, servo) is the difference"""
    p = st.params
    n = st.n
    f, t, nc, stress = np.zeros((n, 2)), np.zeros(n), np.zeros(n, np.int64), np.zeros((2, 2))
    hdot = np.zeros((2, 2))
    pft = st.pft.copy()
    pfn = np.zeros_like(pft)
    eta = 2.0 * p.damping * math.sqrt(p.kn)
    args = (st.s, st.v, st.w, st.radius, st.mass, st.h, hdot)
    tail = (p.kn, p.kt, eta, p.mu, bool(p.attractive), st.dt, True, f, t, nc, stress)
    e0 = np.zeros(0, np.int64)
    e2 = np.zeros((0, 2), np.int64)
    ef = np.zeros(0)
    s = np.mod(st.s, 1.0)
    ncf = max(20, int(2e6 / max(st.pi.shape[0], 1)) // 10)

    def tm(fn, k):
        fn()
        t0 = time.process_time()
        for _ in range(k):
            fn()
        return (time.process_time() - t0) / k

    # the force kernel as advance calls it: with per-pair damping precomputed at list builds
    # when the kernels offer it (contact_forces_p / pair_damping), else the plain one
    if hasattr(K, "contact_forces_p") and hasattr(K, "pair_damping"):
        peta = K.pair_damping(st.pi, st.pj, st.mass, eta)
        # the drives sum the sliding work (a one-entry accumulator); older kernels lack it
        acc = (np.zeros(1),) if "acc" in inspect.signature(K.contact_forces_p.py_func).parameters else ()
        cf_call = lambda: K.contact_forces_p(*args, st.pi, st.pj, st.pn, pft, pfn, *tail, peta, *acc)  # noqa: E731
        em_call = lambda: K.contact_forces_p(*args, e0, e0, e2, ef, ef, *tail, ef, *acc)  # noqa: E731
        kernel = "contact_forces_p"
    else:
        cf_call = lambda: K.contact_forces(*args, st.pi, st.pj, st.pn, pft, pfn, *tail)  # noqa: E731
        em_call = lambda: K.contact_forces(*args, e0, e0, e2, ef, ef, *tail)  # noqa: E731
        kernel = "contact_forces"
    step, cf, em, bp, rb = [], [], [], [], []
    for _ in range(reps):
        r = time_ours(st, nsteps)
        step.append(r["cpu_s"] / nsteps)
        rb.append(r["rebuilds"] / nsteps)
        cf.append(tm(cf_call, ncf))
        em.append(tm(em_call, ncf))
        bp.append(tm(lambda: K.build_pairs(s, st.radius, st.h, p.skin), 5))
    step_us, cf_us, em_us, bp_us = (statistics.median(x) * 1e6 for x in (step, cf, em, bp))
    rb_per_step = statistics.median(rb)
    _, _, _, _, pfn2, _ = rve.contact_state(st)
    out = dict(
        kernel=kernel,
        step_us=step_us,
        contact_forces_us=cf_us - em_us,
        call_overhead_us=em_us,
        build_pairs_us=bp_us,
        rebuilds_per_1000_steps=1000 * rb_per_step,
        pairs_per_disc=st.pi.shape[0] / n,
        contacts_per_disc=float(np.count_nonzero(pfn2)) / n,
    )
    out["share_contact_forces"] = out["contact_forces_us"] / step_us
    out["share_rebuild"] = rb_per_step * bp_us / step_us
    out["share_rest"] = 1.0 - out["share_contact_forces"] - out["share_rebuild"]
    out["ns_per_pair_contact_forces"] = out["contact_forces_us"] * 1e3 / max(st.pi.shape[0], 1)
    return out


def compile_check():
    """cold numba compile (fresh cache dir, subprocess) vs a warm first call"""
    code = (
        "import time,sys,json; t0=time.perf_counter()\n"
        f"sys.path.insert(0,{REPO!r})\n"
        "from worker import rve; from worker.params import DemParams\n"
        "t1=time.perf_counter()\n"
        "st=rve.make_gas(DemParams(n=64, seed=3, sigma0=1e4)); t2=time.perf_counter()\n"
        "st,_=rve.advance(st,{'xx':0.999,'xy':0.0,'yx':0.0,'yy':0.999},50); t3=time.perf_counter()\n"
        "rve.measure(st); t4=time.perf_counter()\n"
        "print(json.dumps(dict(import_s=t1-t0, build_pairs_s=t2-t1, advance_s=t3-t2, measure_s=t4-t3, total_s=t4-t0)))\n"
    )
    out = {}
    with tempfile.TemporaryDirectory() as cold:
        for label, cache in (
            ("cold", cold),
            ("cold_again_cached", cold),
            ("repo_cache", os.environ["NUMBA_CACHE_DIR"]),
        ):
            env = dict(os.environ, NUMBA_CACHE_DIR=cache)
            r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=900)
            if r.returncode != 0:
                out[label] = dict(error=r.stderr[-1500:])
            else:
                out[label] = json.loads(r.stdout.strip().splitlines()[-1])
    return out


def speed_for_n(N, a, wd, have_lammps):
    res = dict(N=N)
    if have_lammps:
        prep, pk = lammps_packing(N, a.seed, wd)
        res["lammps_prep"] = {
            k: prep[k]
            for k in (
                "phi",
                "p_over_sigma0",
                "Z",
                "dt",
                "t_I",
                "steps",
                "loop_s",
                "wall_s",
                "restart",
                "command",
                "reused",
            )
        }
        s1, s1info = lammps_preshear(prep, N, a.seed, wd, a.pre_strain)
        res["lammps_s1"] = {
            k: s1info.get(k)
            for k in ("mu_ratio_of_means", "phi", "Z_nr", "p_over_sigma0", "steps", "loop_s", "wall_s", "command")
        }
        st0 = ours_from_packing(pk)
        tag = f"{N}_s{a.seed}_lmp"
    else:
        st0, pinfo = ours_prepared(N, a.seed, wd)
        st0 = with_integrator(st0, "verlet")
        res["ours_prep"] = pinfo
        tag = f"{N}_s{a.seed}_ours"
    st1, sh = ours_preshear(st0, tag, wd, a.pre_strain)
    ms = rve.measure(st1)
    res["ours_s1"] = dict(run=sh, phi=ms.phi, z_nr=ms.z_nr, p_over_sigma0=ms.p / SIGMA0)
    # warm states per integrator (untimed 1000 steps; the first call also loads the kernels)
    warm = {}
    for integ in a.integrators:
        s = with_integrator(st1, integ)
        t0 = time.perf_counter()
        s, _ = rve.advance(s, shear_ctrl(s.F[0, 1] + a.nwarm * rve.strain_per_step(s, TIME_I)), a.nwarm)
        warm[integ] = s
        res.setdefault("warmup_s", {})[integ] = time.perf_counter() - t0
    # interleaved timing
    codes = (["lammps"] if have_lammps else []) + list(a.integrators)
    runs = {c: [] for c in codes}
    for k in range(a.reps):
        order = codes[k % len(codes) :] + codes[: k % len(codes)]
        for c in order:
            if c == "lammps":
                t = la.time_shear(s1, I=TIME_I, nsteps=a.steps, nwarm=a.nwarm, reps=1, workdir=wd)
                r0 = t["runs"][0]
                cpu = r0["cpu_pct"] / 100.0 if r0.get("cpu_pct") else None
                runs[c].append(
                    dict(
                        ns_per_particle_step=r0["ns_per_particle_step"],
                        other_cores=r0["other_cores"],
                        ns_cpu=r0["ns_per_particle_step"] * cpu if cpu else None,
                        cpu_pct=r0["cpu_pct"],
                        neigh_builds=r0["neigh_builds"],
                        ave_neighs=r0["ave_neighs"],
                        sections_pct=r0["sections_pct"],
                        wall_s=r0["wall_s"],
                        command=r0["command"],
                    )
                )
            else:
                runs[c].append(time_ours(warm[c], a.steps))
            log(
                f"N={N} rep {k} {c}: {runs[c][-1]['ns_per_particle_step']:.1f} ns/particle-step "
                f"(other cores {runs[c][-1]['other_cores'] if runs[c][-1]['other_cores'] is None else round(runs[c][-1]['other_cores'], 2)})"
            )
    res["runs"] = runs
    # a run is clean when it had a core to itself: CPU use >= 95 % of its wall time
    for c in codes:
        for r in runs[c]:
            r["clean"] = r.get("cpu_pct") is None or r["cpu_pct"] >= 95.0
    summ = {}
    for c in codes:
        ns = [r["ns_per_particle_step"] for r in runs[c]]
        ns_clean = [r["ns_per_particle_step"] for r in runs[c] if r["clean"]]
        if c == "lammps":
            dt = res["lammps_prep"]["dt"]
            tI = res["lammps_prep"]["t_I"]
            sps = tI / (TIME_I * dt)
            dtf = LAMMPS_DT_FACTOR
        else:
            sps = 1.0 / rve.strain_per_step(warm[c], TIME_I)
            dtf = warm[c].params.dt_frac
        m = statistics.median(ns)
        summ[c] = dict(
            ns_median=m,
            ns_min=min(ns),
            ns_max=max(ns),
            dt_factor=dtf,
            steps_per_strain=sps,
            ns_median_clean=med(ns_clean),
            n_clean=len(ns_clean),
            n_runs=len(ns),
            ns_cpu_median=med([r.get("ns_cpu") for r in runs[c]]),
            s_per_strain=m * 1e-9 * N * sps,
            other_cores_median=med([r["other_cores"] for r in runs[c]]),
        )
        if c != "lammps":
            summ[c]["rebuilds_per_1000_steps"] = 1000.0 * med([r["rebuilds"] for r in runs[c]]) / a.steps
            summ[c]["pairs_per_disc"] = med([r["pairs"] for r in runs[c]]) / N
        else:
            summ[c]["cpu_pct"] = [r["cpu_pct"] for r in runs[c]]
            summ[c]["neigh_builds_per_1000_steps"] = 1000.0 * med([r["neigh_builds"] for r in runs[c]]) / a.steps
            summ[c]["ave_neighs"] = med([r["ave_neighs"] for r in runs[c]])
            summ[c]["sections_pct"] = runs[c][len(runs[c]) // 2]["sections_pct"]
    if have_lammps:
        for c in a.integrators:
            rat = [o["ns_per_particle_step"] / l["ns_per_particle_step"] for o, l in zip(runs[c], runs["lammps"])]
            f_strain = summ[c]["steps_per_strain"] / summ["lammps"]["steps_per_strain"]
            summ[c]["ratio_per_step"] = statistics.median(rat)
            summ[c]["ratio_per_step_min_max"] = [min(rat), max(rat)]
            rc = [
                o["ns_per_particle_step"] / l["ns_per_particle_step"]
                for o, l in zip(runs[c], runs["lammps"])
                if o["clean"] and l["clean"]
            ]
            summ[c]["ratio_per_step_clean"] = med(rc)
            rcpu = [
                o["ns_cpu"] / l["ns_cpu"]
                for o, l in zip(runs[c], runs["lammps"])
                if o.get("ns_cpu") and l.get("ns_cpu")
            ]
            summ[c]["ratio_per_step_cpu"] = med(rcpu)
            summ[c]["ratio_per_strain_cpu"] = med(rcpu) * f_strain if rcpu else None
            summ[c]["n_clean_pairs"] = len(rc)
            summ[c]["ratio_per_strain"] = statistics.median(rat) * f_strain
            summ[c]["goal_per_step"] = summ[c]["ratio_per_step"] <= 0.5
            summ[c]["goal_per_strain"] = summ[c]["ratio_per_strain"] <= 0.5
    res["summary"] = summ
    if a.profile:
        res["profile"] = {c: profile_ours(warm[c]) for c in a.integrators}
    return res


# ----------------------------------------------------------------------------- base RVE step
def base_step(a, wd):
    st, pinfo = ours_prepared(400, 1, wd)
    incs = {"compression": np.array([[1.0, 0.0], [0.0, 1.0 - 1e-3]]), "shear": np.array([[1.0, 1e-3], [0.0, 1.0]])}
    out = dict(prep=pinfo, rows=[])
    rows = {}
    for k in range(a.base_reps):
        for integ in a.integrators if k % 2 == 0 else a.integrators[::-1]:
            s = with_integrator(st, integ)
            for name, F in incs.items():
                with CpuMeter() as cm:
                    r = rve.drive(s, F, inertial_number=TIME_I, tol=1e-5)
                rows.setdefault((integ, name), []).append(
                    dict(
                        wall_s=r.wall_time_s,
                        other_cores=cm.other,
                        drive_steps=r.extra["nsteps"],
                        relax_steps=r.extra["relax_steps"],
                        residual=r.residual,
                        converged=r.converged,
                    )
                )
    for (integ, name), rs in rows.items():
        w = [x["wall_s"] for x in rs]
        x0 = rs[0]
        out["rows"].append(
            dict(
                integrator=integ,
                increment=name,
                wall_median_s=statistics.median(w),
                wall_min_s=min(w),
                wall_max_s=max(w),
                drive_steps=x0["drive_steps"],
                relax_steps=x0["relax_steps"],
                residual=x0["residual"],
                converged=x0["converged"],
                ns_per_particle_step=statistics.median(w) / (x0["drive_steps"] + x0["relax_steps"]) / 400 * 1e9,
                other_cores_median=med([x["other_cores"] for x in rs]),
            )
        )
    return out


# ----------------------------------------------------------------------------- physics
def sample(st: RVEState, F_prev: np.ndarray, nsteps: int) -> dict:
    """stress with the cell rate of the last chunk (as LAMMPS), plus rve.measure's"""
    p = st.params
    n = st.n
    Fdot = (st.F - F_prev) / (nsteps * st.dt)
    hdot = Fdot @ st.h_ref
    f, t, nc, stress = np.zeros((n, 2)), np.zeros(n), np.zeros(n, np.int64), np.zeros((2, 2))
    pft = st.pft.copy()
    pfn = np.zeros_like(pft)
    K.contact_forces(
        st.s,
        st.v,
        st.w,
        st.radius,
        st.mass,
        st.h,
        hdot,
        st.pi,
        st.pj,
        st.pn,
        pft,
        pfn,
        p.kn,
        p.kt,
        2.0 * p.damping * math.sqrt(p.kn),
        p.mu,
        bool(p.attractive),
        st.dt,
        False,
        f,
        t,
        nc,
        stress,
    )
    sig = stress / st.area
    nr = nc >= 2
    ms = rve.measure(st)
    return dict(
        sxy=0.5 * (sig[0, 1] + sig[1, 0]),
        p=-0.5 * (sig[0, 0] + sig[1, 1]),
        sxy_m=0.5 * (ms.sigma[0, 1] + ms.sigma[1, 0]),
        p_m=ms.p,
        phi=ms.phi,
        z_nr=float(nc[nr].sum() / max(nr.sum(), 1)),
        rattlers=float(1.0 - nr.mean()),
        z_nr_m=ms.z_nr,
        skew=0.5 * (sig[0, 1] - sig[1, 0]),
    )


def steady(st: RVEState, I: float, strain: float, every: float = 0.005):
    n = max(1, int(round(every / rve.strain_per_step(st, I))))
    nchunks = max(1, int(round(strain / (n * rve.strain_per_step(st, I)))))
    rows = []
    t0 = time.perf_counter()
    steps = 0
    for _ in range(nchunks):
        F_prev = st.F
        st, info = rve.advance(st, shear_ctrl(F_prev[0, 1] + n * rve.strain_per_step(st, I)), n)
        steps += info.steps
        rows.append(sample(st, F_prev, n))
    col = lambda k: np.array([r[k] for r in rows])
    tau, p = np.abs(col("sxy")), col("p")
    tau_m, p_m = np.abs(col("sxy_m")), col("p_m")
    return st, dict(
        I=I,
        strain=strain,
        samples=len(rows),
        steps=steps,
        wall_s=time.perf_counter() - t0,
        mu=float(tau.mean() / p.mean()),
        mu_se=block_se(tau / p),
        mu_mean_of_ratio=float((tau / p).mean()),
        mu_measure=float(tau_m.mean() / p_m.mean()),
        mu_measure_se=block_se(tau_m / p_m),
        p_over_sigma0=float(p.mean() / SIGMA0),
        p_measure_over_sigma0=float(p_m.mean() / SIGMA0),
        phi=float(col("phi").mean()),
        phi_se=block_se(col("phi")),
        z_nr=float(col("z_nr").mean()),
        z_nr_se=block_se(col("z_nr")),
        rattlers=float(col("rattlers").mean()),
        skew_over_p=float(col("skew").mean() / p.mean()),
    )


def check(value, se, lo_hi, margin):
    lo, hi = lo_hi
    tol = 2.0 * (se if math.isfinite(se) else 0.0) + margin
    ok = lo - tol <= value <= hi + tol
    return dict(value=value, se=se, ref=[lo, hi], tol=tol, status="PASS" if ok else "FAIL")


def physics(a, wd, have_lammps):
    out = dict(integrators={}, checks=[])
    if have_lammps:
        _, pk = lammps_packing(400, a.seed, wd)
        src = f"LAMMPS prep N=400 seed {a.seed}"
    else:
        pk = None
        src = "rve.prepare N=400 seed 1"
    out["sample"] = src
    q = a.quick
    S1, W2, S2, W3 = (0.3, 0.5, 0.1, 0.1) if q else (1.5, 4.0, 1.0, 2.0)
    for integ in a.physics_integrators:
        t0 = time.perf_counter()
        if pk is not None:
            st = ours_from_packing(pk, integ)
        else:
            st = with_integrator(ours_prepared(400, 1, wd)[0], integ)
        log(f"physics {integ}: s1 I=1e-2 strain {S1}")
        s1, _ = shear_by(st, S1, 1e-2)
        log(f"physics {integ}: steady I=1e-2 strain {W2}")
        _, ph2 = steady(s1, 1e-2, W2)
        log(f"physics {integ}: s2 I=1e-3 strain {S2}")
        s2, _ = shear_by(s1, S2, 1e-3)
        log(f"physics {integ}: steady I=1e-3 strain {W3}")
        _, ph3 = steady(s2, 1e-3, W3)
        out["integrators"][integ] = {
            "I=1e-2": ph2,
            "I=1e-3": ph3,
            "dt_factor": st.params.dt_frac,
            "wall_s": time.perf_counter() - t0,
        }
        for key, ph in (("I=1e-2", ph2), ("I=1e-3", ph3)):
            for qn in REF[key]:
                c = check(ph[qn], ph[f"{qn}_se"], REF[key][qn], MARGIN[qn])
                out["checks"].append(dict(integrator=integ, case=key, quantity=qn, **c))
    # compacted solid fraction of our preparation
    phis = []
    for sd in range(1, a.prep_seeds + 1):
        stp, _ = ours_prepared(400, sd, wd)
        phis.append(rve.measure(stp).phi)
    se = float(np.std(phis, ddof=1) / math.sqrt(len(phis))) if len(phis) > 1 else float("nan")
    out["prep_phi"] = dict(seeds=list(range(1, a.prep_seeds + 1)), phi=phis, mean=float(np.mean(phis)), se=se)
    c = check(float(np.mean(phis)), se, REF["prep"]["phi"], MARGIN["phi"])
    out["checks"].append(dict(integrator="(rve.prepare)", case="prep", quantity="phi", **c))
    if pk is not None:
        out["lammps_prep_phi"] = float(pk["phi"])
    if have_lammps and a.lammps_physics:
        # the same protocol in LAMMPS on the same packing (README / run_anchor.py: s2 with rampI = -9e-3)
        prep, _ = lammps_packing(400, a.seed, wd)
        s1, _ = lammps_preshear(prep, 400, a.seed, wd, S1)
        s2 = os.path.join(wd, f"s2_400_s{a.seed}_g{S1:g}_{S2:g}.restart")
        log("LAMMPS physics: s2, steady I=1e-3, steady I=1e-2")
        if not os.path.exists(s2):
            la.shear_physics(s1, I=1e-3, strain=S2, rampI=-9e-3, save=s2, thermo_strain=0.01, workdir=wd)
        l3 = la.shear_physics(s2, I=1e-3, strain=W3, skip_strain=0.0, workdir=wd)
        l2 = la.shear_physics(s1, I=1e-2, strain=W2, skip_strain=0.0, workdir=wd)
        keep = (
            "mu_ratio_of_means",
            "mu_se_blocks",
            "mu_mean_of_ratio",
            "phi",
            "phi_se_blocks",
            "Z_nr",
            "Z_nr_se_blocks",
            "rattlers",
            "p_over_sigma0",
            "samples",
            "steps",
            "wall_s",
            "other_cores",
            "command",
        )
        out["lammps_same_packing"] = {"I=1e-3": {k: l3.get(k) for k in keep}, "I=1e-2": {k: l2.get(k) for k in keep}}
    return out


# ----------------------------------------------------------------------------- report
def fmt(x, d=1):
    return "-" if x is None else f"{x:.{d}f}"


def print_tables(R):
    sp = R.get("speed", [])
    if sp:
        print("\n## Speed: sheared packing at I = 1e-3, single thread (median of reps)\n")
        integ = [c for c in sp[0]["summary"] if c != "lammps"]
        hl = "lammps" in sp[0]["summary"]
        head = (
            ["N"]
            + (["LAMMPS ns/pstep (0.15 t_c)"] if hl else [])
            + [f"{c} ns/pstep ({sp[0]['summary'][c]['dt_factor']:g} t_c)" for c in integ]
        )
        if hl:
            for c in integ:
                head += [f"{c}/LAMMPS per step", f"{c}/LAMMPS per strain"]
        head += (["LAMMPS s/strain"] if hl else []) + [f"{c} s/strain" for c in integ] + ["other cores (L/ours)"]
        print("| " + " | ".join(head) + " |")
        print("|" + " --- |" * len(head))
        for r in sp:
            s = r["summary"]
            row = [str(r["N"])]
            if hl:
                row.append(
                    f"{fmt(s['lammps']['ns_median'])} ({fmt(s['lammps']['ns_min'])}-{fmt(s['lammps']['ns_max'])})"
                )
            for c in integ:
                row.append(f"{fmt(s[c]['ns_median'])} ({fmt(s[c]['ns_min'])}-{fmt(s[c]['ns_max'])})")
            if hl:
                for c in integ:
                    row += [
                        f"{s[c]['ratio_per_step']:.2f} {'ok' if s[c]['goal_per_step'] else 'MISS'}",
                        f"{s[c]['ratio_per_strain']:.2f} {'ok' if s[c]['goal_per_strain'] else 'MISS'}",
                    ]
                row.append(fmt(s["lammps"]["s_per_strain"]))
            row += [fmt(s[c]["s_per_strain"]) for c in integ]
            oc = [s[c]["other_cores_median"] for c in (["lammps"] if hl else []) + integ]
            row.append("/".join("-" if x is None else f"{x:.2f}" for x in oc))
            print("| " + " | ".join(row) + " |")
        print(
            "\nGoal (issue): ours/LAMMPS <= 0.5 per particle-step and per unit strain; ratios are medians of "
            "per-repetition ratios of adjacent runs."
        )
        for r in sp:
            s = r["summary"]
            parts = []
            if "lammps" in s:
                L = s["lammps"]
                parts.append(
                    f"LAMMPS {fmt(L['neigh_builds_per_1000_steps'], 2)} builds/1000 steps, {fmt(L['ave_neighs'], 2)} "
                    f"neighbours/atom, Pair {L['sections_pct'].get('Pair')} % Modify {L['sections_pct'].get('Modify')} %, "
                    f"CPU {L['cpu_pct']} %"
                )
            cl = ", ".join(
                f"{c} {s[c]['n_clean']}/{s[c]['n_runs']} clean, median {fmt(s[c]['ns_median_clean'])}" for c in s
            )
            rcl = ", ".join(
                f"{c}/LAMMPS {fmt(s[c].get('ratio_per_step_clean'), 2)} ({s[c].get('n_clean_pairs')} pairs)"
                for c in integ
                if "ratio_per_step_clean" in s[c]
            )
            print(f"N={r['N']} clean runs (CPU >= 95 %): {cl}; clean ratios per step: {rcl}")
            cpu = ", ".join(f"{c} {fmt(s[c]['ns_cpu_median'])}" for c in s)
            rcpu = ", ".join(
                f"{c}/LAMMPS per step {fmt(s[c].get('ratio_per_step_cpu'), 2)} per strain "
                f"{fmt(s[c].get('ratio_per_strain_cpu'), 2)}"
                for c in integ
                if "ratio_per_step_cpu" in s[c]
            )
            print(f"N={r['N']} CPU-time ns/particle-step (medians): {cpu}; CPU-time ratios: {rcpu}")
            for c in integ:
                parts.append(
                    f"{c} {fmt(s[c]['rebuilds_per_1000_steps'], 2)} rebuilds/1000 steps, "
                    f"{fmt(s[c]['pairs_per_disc'], 2)} pairs/disc"
                )
            print(f"N={r['N']}: " + "; ".join(parts))
        for r in sp:
            if "profile" in r:
                for c, pr in r["profile"].items():
                    print(
                        f"profile N={r['N']} {c}: step {pr['step_us']:.1f} us = contact_forces {pr['contact_forces_us']:.1f} us "
                        f"({100 * pr['share_contact_forces']:.0f} %, {pr['ns_per_pair_contact_forces']:.1f} ns/pair) "
                        f"+ rebuilds {100 * pr['share_rebuild']:.0f} % ({pr['rebuilds_per_1000_steps']:.2f}/1000 steps x "
                        f"build_pairs {pr['build_pairs_us']:.0f} us) + integration/list check/servo {100 * pr['share_rest']:.0f} %; "
                        f"pairs/disc {pr['pairs_per_disc']:.2f}, contacts/disc {pr['contacts_per_disc']:.2f}, "
                        f"call overhead {pr['call_overhead_us']:.1f} us"
                    )
    if R.get("base_step"):
        print("\n## Base RVE step: N = 400, strain increment 1e-3 at I = 1e-3, relaxation to R < 1e-5\n")
        print("| integrator | increment | wall s (median, min-max) | drive steps | relax steps | R | converged |")
        print("| --- | --- | --- | --- | --- | --- | --- |")
        for r in R["base_step"]["rows"]:
            print(
                f"| {r['integrator']} | {r['increment']} | {r['wall_median_s']:.3f} ({r['wall_min_s']:.3f}-{r['wall_max_s']:.3f}) | "
                f"{r['drive_steps']} | {r['relax_steps']} | {r['residual']:.2g} | {r['converged']} |"
            )
    if R.get("compile"):
        c = R["compile"]
        print(
            "\nnumba: "
            + ", ".join(
                f"{k}: {v.get('total_s', float('nan')):.2f} s (advance {v.get('advance_s', float('nan')):.2f} s)"
                for k, v in c.items()
                if isinstance(v, dict)
            )
        )
    if R.get("physics"):
        ph = R["physics"]
        print(f"\n## Physics check, N = 400 ({ph['sample']}), mu = 0.5\n")
        print("| integrator | case | quantity | ours (+- 2 se) | LAMMPS ref | tolerance | status | rve.measure mu* |")
        print("| --- | --- | --- | --- | --- | --- | --- | --- |")
        for c in ph["checks"]:
            extra = ""
            if c["quantity"] == "mu" and c["integrator"] in ph["integrators"]:
                extra = f"{ph['integrators'][c['integrator']][c['case']]['mu_measure']:.4f}"
            print(
                f"| {c['integrator']} | {c['case']} | {c['quantity']} | {c['value']:.4f} +- {2 * c['se']:.4f} | "
                f"{c['ref'][0]:g}-{c['ref'][1]:g} | +-{c['tol']:.4f} | {c['status']} | {extra} |"
            )
        for key, x in ph.get("lammps_same_packing", {}).items():
            print(
                f"LAMMPS same packing {key}: mu* {x['mu_ratio_of_means']:.4f} +- {2 * x['mu_se_blocks']:.4f}, "
                f"phi {x['phi']:.4f} +- {2 * x['phi_se_blocks']:.4f}, z_nr {x['Z_nr']:.3f} +- {2 * x['Z_nr_se_blocks']:.3f}, "
                f"rattlers {x['rattlers']:.3f}, p/sigma0 {x['p_over_sigma0']:.4f} (+- = 2 block se)"
            )
        for integ, d in ph["integrators"].items():
            for key in ("I=1e-2", "I=1e-3"):
                x = d[key]
                print(
                    f"{integ} {key}: p/sigma0 {x['p_over_sigma0']:.4f}, rattlers {x['rattlers']:.3f}, z_nr {x['z_nr']:.3f}, "
                    f"mu* mean of ratios {x['mu_mean_of_ratio']:.4f}, skew/p {x['skew_over_p']:.2g}, "
                    f"{x['samples']} samples, {x['steps']} steps, {x['wall_s']:.1f} s"
                )


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, nargs="+", default=[400, 1024, 3025, 4900])
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--steps", type=int, default=20000, help="timed steps per run (LAMMPS and ours)")
    ap.add_argument("--nwarm", type=int, default=4000, help="untimed warm-up steps before each timed run (both codes)")
    ap.add_argument("--seed", type=int, default=12345, help="LAMMPS prep seed")
    ap.add_argument("--pre-strain", type=float, default=PRE_STRAIN)
    ap.add_argument("--integrators", nargs="+", default=["gear", "verlet"], choices=["gear", "verlet"])
    ap.add_argument("--physics-integrators", nargs="+", default=["verlet", "gear"], choices=["gear", "verlet"])
    ap.add_argument("--prep-seeds", type=int, default=6, help="rve.prepare seeds for the compacted phi")
    ap.add_argument("--base-reps", type=int, default=3)
    ap.add_argument(
        "--workdir", default=os.environ.get("RVEFARM_BENCH_DIR", os.path.join(tempfile.gettempdir(), "rvefarm-bench"))
    )
    ap.add_argument("--no-lammps", action="store_true")
    ap.add_argument("--no-physics", action="store_true")
    ap.add_argument("--only-physics", action="store_true")
    ap.add_argument("--no-base-step", action="store_true")
    ap.add_argument(
        "--lammps-physics",
        action="store_true",
        help="also run LAMMPS's steady shear on the same N = 400 packing (about 2 min)",
    )
    ap.add_argument("--no-compile", action="store_true", help="skip the cold-compile measurement (subprocess)")
    ap.add_argument("--no-profile", dest="profile", action="store_false")
    ap.add_argument("--quick", action="store_true", help="smoke run: N = 400, 2 reps of 4000 steps, short physics")
    ap.add_argument("--json")
    a = ap.parse_args(argv)
    if a.quick:
        a.n, a.reps, a.steps, a.pre_strain, a.nwarm = [400], 2, 4000, 0.3, 1000
        a.physics_integrators, a.prep_seeds, a.base_reps, a.no_compile = ["verlet"], 2, 1, True
    wd = os.path.abspath(a.workdir)
    os.makedirs(wd, exist_ok=True)
    have_lammps = (not a.no_lammps) and la.find_lammps() is not None
    R = dict(
        argv=sys.argv,
        workdir=wd,
        lammps=la.find_lammps() if have_lammps else None,
        env={k: os.environ.get(k) for k in ("NUMBA_CACHE_DIR", "NUMBA_NUM_THREADS", "OMP_NUM_THREADS")},
        loadavg_start=os.getloadavg(),
        started=time.strftime("%Y-%m-%d %H:%M:%S"),
    )
    if not have_lammps:
        log("LAMMPS not used: timing ours alone on our own prepared samples")
    t0 = time.perf_counter()
    # first call in this process (numba cache load or compile), reported separately
    t1 = time.perf_counter()
    st = rve.make_gas(DemParams(n=64, seed=3, sigma0=SIGMA0))
    rve.advance(st, {"xx": 0.999, "xy": 0.0, "yx": 0.0, "yy": 0.999}, 20)
    rve.measure(st)
    R["first_call_s"] = time.perf_counter() - t1
    if not a.no_compile and not a.only_physics:
        R["compile"] = compile_check()
    if not a.only_physics:
        R["speed"] = []
        for N in a.n:
            R["speed"].append(speed_for_n(N, a, wd, have_lammps))
        if not a.no_base_step:
            R["base_step"] = base_step(a, wd)
    if not a.no_physics:
        R["physics"] = physics(a, wd, have_lammps)
    R["wall_s"] = time.perf_counter() - t0
    R["loadavg_end"] = os.getloadavg()
    print_tables(R)
    print(
        f"\ntotal wall {R['wall_s']:.0f} s; first call (kernel load) {R['first_call_s']:.2f} s; "
        f"loadavg start {R['loadavg_start'][0]:.2f} end {R['loadavg_end'][0]:.2f}"
    )
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(R, fh, indent=1, default=lambda o: o.tolist() if isinstance(o, np.ndarray) else float(o))
    fails = [c for c in R.get("physics", {}).get("checks", []) if c["status"] != "PASS"]
    if R.get("physics"):
        print(
            f"physics: {len(R['physics']['checks']) - len(fails)} PASS, {len(fails)} FAIL"
            + (" (quick run: windows too short to be steady, status informative only)" if a.quick else "")
        )
    return 1 if fails and not a.quick else 0


if __name__ == "__main__":
    sys.exit(main())
