#!/usr/bin/env python3
"""LAMMPS reference harness for the 2D periodic DEM RVE (see docs/lammps.md).

Times LAMMPS beside our DEM in one run and gives physics figures on the very same packing.
Pure stdlib + numpy; LAMMPS itself is an external binary (pip package ``lammps[mpi]`` installed
in a venv outside the repository), found by :func:`find_lammps`. When it is missing,
``find_lammps()`` returns None and benchmarks should skip.

API
---
find_lammps(root=None)                 -> path of the ``lmp`` binary or None
prepare(n_side, seed, workdir)         -> dict: frictionless compaction to p = sigma0 (in.prep.lmp)
export_packing(restart, path)          -> dict of arrays, also saved as .npz (x, radius, cell, ...)
time_shear(restart, I=1e-3, ...)       -> dict: ns per particle-step from LAMMPS's "Loop time"
shear_physics(restart, I, strain, ...) -> dict: steady-shear mu* = |sigma_xy|/p, phi, Z without rattlers
contact_stress(x, radius, cell, kn)    -> dict: static Love stress / coordination from exported arrays

The model and both inputs are those of the LAMMPS anchor for our RVE problem, kept unchanged in
``benchmarks/lammps/``; ``in.export.lmp`` is ours and integrates nothing.

Only one LAMMPS process runs at a time: every call takes an exclusive lock
(``$TMPDIR/rvefarm-lammps.lock``), with 1 MPI rank and ``OMP_NUM_THREADS=1``.

Demonstration: ``python3 benchmarks/lammps_anchor.py`` (N = 400: prep, export, short shear, timing),
``--protocol readme`` (the anchor README's protocol: prep, pre-shear at I = 1e-2, shear at 1e-3,
steady physics at both I, timing), ``--protocol timing --n-side 32`` (prep, pre-shear, timing).
"""

from __future__ import annotations

import argparse
import contextlib
import fcntl
import glob
import json
import math
import os
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
INPUTS = os.path.join(HERE, "lammps")
INPUT_FILES = ("common.lmp", "in.prep.lmp", "in.shear.lmp", "in.export.lmp")
DEFAULT_VENV = os.path.join(os.path.dirname(HERE), ".lammps-venv")  # in the checkout, git-ignored
SKIN = 0.0005  # m, neighbour skin of the anchor (0.125 d_min)
LOCK_PATH = os.path.join(tempfile.gettempdir(), "rvefarm-lammps.lock")
TIMEOUT_S = 1800

# model of common.lmp (for the numpy checks; the .lmp files are the authority)
MODEL = dict(
    rho=2600.0,
    rmin=0.002,
    rmax=0.005,
    sigma0=1.0e4,
    kappa=1000.0,
    kn=1.0e7,
    kt_ratio=1.0,
    zeta=0.98,
    mu=0.5,
    dt_factor=0.15,
)


class LammpsError(RuntimeError):
    pass


# ------------------------------------------------------------------ locating and running LAMMPS
def _lmp_in(base):
    for cand in sorted(glob.glob(os.path.join(base, "lib", "python3*", "site-packages", "lammps", "lmp"))):
        if os.path.isfile(cand) and os.access(cand, os.X_OK):
            return cand
    return None


def find_lammps(root=None):
    """Path of the ``lmp`` binary of a pip-installed ``lammps[mpi]`` venv, or None.

    Looks at ``root`` if given, else at $ANCHOR_ROOT, $LAMMPS_VENV and ``.lammps-venv`` of the checkout, in
    that order. Each may be the venv itself or a folder holding it as ``venv/`` (the layout
    of the anchor's run script)."""
    roots = [root] if root else [os.environ.get("ANCHOR_ROOT"), os.environ.get("LAMMPS_VENV"), DEFAULT_VENV]
    for r in roots:
        if not r:
            continue
        for base in (r, os.path.join(r, "venv")):
            hit = _lmp_in(base)
            if hit:
                return hit
    return None


def _require_lmp(lmp=None):
    lmp = lmp or find_lammps()
    if not lmp:
        raise LammpsError(
            "LAMMPS not found: install it with `python3 -m venv .lammps-venv && "
            '.lammps-venv/bin/pip install "lammps[mpi]"` (in the checkout) or set LAMMPS_VENV'
        )
    return lmp


def _venv_of(lmp):
    # <venv>/lib/python3.X/site-packages/lammps/lmp
    return os.path.dirname(os.path.dirname(os.path.dirname(os.path.dirname(os.path.dirname(lmp)))))


def _env(lmp):
    e = dict(os.environ)
    lib = os.path.join(_venv_of(lmp), "lib")
    e["LD_LIBRARY_PATH"] = lib + (":" + e["LD_LIBRARY_PATH"] if e.get("LD_LIBRARY_PATH") else "")
    e["OMP_NUM_THREADS"] = "1"
    return e


@contextlib.contextmanager
def _lammps_lock():
    with open(LOCK_PATH, "a") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def _cpu_jiffies():
    """(busy, total) jiffies summed over all CPUs from /proc/stat, or None"""
    try:
        with open("/proc/stat") as fh:
            f = [int(v) for v in fh.readline().split()[1:]]
        idle = f[3] + (f[4] if len(f) > 4 else 0)
        return sum(f) - idle, sum(f)
    except (OSError, ValueError, IndexError):
        return None


def _stage_inputs(workdir):
    os.makedirs(workdir, exist_ok=True)
    for f in INPUT_FILES:
        src, dst = os.path.join(INPUTS, f), os.path.join(workdir, f)
        if not os.path.exists(dst) or open(src, "rb").read() != open(dst, "rb").read():
            shutil.copyfile(src, dst)


def _check_path(p):
    if re.search(r"\s", p):
        raise LammpsError(f"LAMMPS -var values cannot hold whitespace: {p!r}")
    return p


def _vars(**kw):
    out = []
    for k, val in kw.items():
        out += ["-var", k, _check_path(str(val))]
    return out


def _run(args, workdir, log, lmp=None, timeout=TIMEOUT_S):
    """run lmp in workdir (1 rank, 1 thread) under the lock; returns dict(wall_s, other_cores, log)"""
    lmp = _require_lmp(lmp)
    _stage_inputs(workdir)
    logpath = os.path.join(workdir, log)
    cmd = [lmp, "-nocite", "-log", log, "-screen", "none"] + list(args)
    with _lammps_lock():
        j0, c0 = _cpu_jiffies(), os.times()
        t0 = time.perf_counter()
        r = subprocess.run(cmd, cwd=workdir, env=_env(lmp), capture_output=True, text=True, timeout=timeout)
        wall = time.perf_counter() - t0
        j1, c1 = _cpu_jiffies(), os.times()
    txt = open(logpath).read() if os.path.exists(logpath) else ""
    if r.returncode != 0 or re.search(r"^ERROR", txt, re.M):
        tail = "\n".join((txt or r.stdout + r.stderr).splitlines()[-25:])
        raise LammpsError(
            f"LAMMPS failed (rc={r.returncode}): {' '.join(cmd)}\n  in {workdir}\n{tail}\n{r.stderr[-2000:]}"
        )
    other = None
    if j0 and j1 and wall > 0:
        hz = os.sysconf("SC_CLK_TCK")
        child = (c1.children_user + c1.children_system) - (c0.children_user + c0.children_system)
        other = max(0.0, ((j1[0] - j0[0]) / hz - child) / wall)  # CPU cores busy with other work
    return dict(wall_s=wall, other_cores=other, log=logpath, cmd=cmd, text=txt)


def command_line(res):
    """the shell command of a _run result, for the record"""
    lmp = res["cmd"][0]
    venv = _venv_of(lmp)
    return f"cd {os.path.dirname(res['log'])} && LD_LIBRARY_PATH={venv}/lib OMP_NUM_THREADS=1 " + " ".join(res["cmd"])


_INFO_CACHE = {}


def restart_info(restart, lmp=None):
    """natoms, timestep and box of a restart file (lmp -restart2info)"""
    restart = os.path.abspath(restart)
    key = (restart, os.path.getmtime(restart))
    if key in _INFO_CACHE:
        return _INFO_CACHE[key]
    lmp = _require_lmp(lmp)
    with _lammps_lock():
        r = subprocess.run(
            [lmp, "-nocite", "-log", "none", "-restart2info", _check_path(restart)],
            cwd=os.path.dirname(restart),
            env=_env(lmp),
            capture_output=True,
            text=True,
            timeout=60,
        )
    out = r.stdout
    m = re.search(r"^Atoms\s*=\s*(\d+)", out, re.M)
    if r.returncode != 0 or not m:
        raise LammpsError(f"restart2info failed for {restart}:\n{out[-2000:]}{r.stderr[-2000:]}")
    info = dict(natoms=int(m.group(1)))
    m = re.search(r"Current timestep number\s*=\s*(\d+)", out)
    info["timestep"] = int(m.group(1)) if m else None
    info["triclinic"] = "Triclinic box" in out
    _INFO_CACHE[key] = info
    return info


def gain(n_atoms):
    """proportional gain of the stress servo, in units of 1/t_I (the anchor's choice): 1e-3 at
    N = 400, scaled with 1/L because the stable gain falls with the wave crossing time."""
    return 1e-3 * (400.0 / n_atoms) ** 0.5


# ------------------------------------------------------------------ log parsing
def thermo_blocks(text):
    """[(header, rows)] for every thermo block of a log text"""
    blocks, hdr, rows = [], None, []
    for line in text.splitlines():
        s = line.strip()
        if s.startswith("Step "):
            hdr, rows = s.split(), []
            continue
        if hdr is not None:
            if line.startswith("Loop time"):
                blocks.append((hdr, rows))
                hdr = None
                continue
            p = s.split()
            if len(p) == len(hdr):
                try:
                    rows.append([float(x) for x in p])
                except ValueError:
                    pass
    return blocks


_LOOP = re.compile(r"^Loop time of ([0-9.eE+-]+) on (\d+) procs for (\d+) steps with (\d+) atoms", re.M)


def loop_timings(text):
    """every 'Loop time of' line of a log, with the section table that follows it"""
    out = []
    ms = list(_LOOP.finditer(text))
    for k, m in enumerate(ms):
        seg = text[m.start() : ms[k + 1].start() if k + 1 < len(ms) else len(text)]
        T, P, S, N = float(m.group(1)), int(m.group(2)), int(m.group(3)), int(m.group(4))
        sec = {}
        for name in ("Pair", "Neigh", "Comm", "Output", "Modify", "Other"):
            mm = re.search(rf"^{name}\s+\|.*\|\s*([0-9.]+)\s*$", seg, re.M)
            sec[name] = float(mm.group(1)) if mm else None

        def g(pat, f=float, seg=seg):
            m = re.search(pat, seg)
            return f(m.group(1)) if m else None

        d = dict(
            loop_s=T,
            procs=P,
            steps=S,
            N=N,
            sections_pct=sec,
            cpu_pct=g(r"([0-9.]+)% CPU use"),
            neigh_builds=g(r"Neighbor list builds = (\d+)", int),
            dangerous_builds=g(r"Dangerous builds = (\d+)", int),
            ave_neighs=g(r"Ave neighs/atom = ([0-9.eE+-]+)"),
        )
        if S > 0:
            d["us_per_step"] = T / S * 1e6
            d["ns_per_particle_step"] = T / S / N * 1e9
        out.append(d)
    return out


def _kv(line):
    return {k: float(v) for k, v in re.findall(r"(\S+?)=(\S+)", line) if _isnum(v)}


def _isnum(v):
    try:
        float(v)
        return True
    except ValueError:
        return False


def _line(text, prefix):
    ls = [l for l in text.splitlines() if l.startswith(prefix)]
    if not ls:
        raise LammpsError(f"no line starting with {prefix!r} in the log")
    return ls[-1]


# ------------------------------------------------------------------ preparation
def prepare(n_side, seed, workdir, nB=None, skin=SKIN, lmp=None, force=False):
    """Random gas on an n_side x n_side lattice (N = n_side^2), frictionless compaction to
    p = sigma0 (in.prep.lmp: isotropic shrink to phi = 0.78, then nB steps of proportional
    pressure control). Returns phi, p/sigma0, Z, ke, wall time and the restart's path.
    An existing restart with its log is reused unless force."""
    N = n_side * n_side
    workdir = os.path.abspath(workdir)
    nB = nB or (100000 if N <= 1024 else 150000)
    out = f"prep_{N}_s{seed}.restart"
    log = f"log.prep_{N}_s{seed}"
    rpath, lpath = os.path.join(workdir, out), os.path.join(workdir, log)
    if not force and os.path.exists(rpath) and os.path.exists(lpath) and "PREP_DONE" in open(lpath).read():
        res = dict(wall_s=None, other_cores=None, log=lpath, text=open(lpath).read(), cmd=None, reused=True)
    else:
        res = _run(["-in", "in.prep.lmp"] + _vars(n=n_side, seed=seed, out=out, skin=skin, nB=nB), workdir, log, lmp)
    txt = res["text"]
    done = _kv(_line(txt, "PREP_DONE"))
    p1, p2 = _kv(_line(txt, "PARAM dt=")), _kv(_line(txt, "PARAM mmean="))
    loops = loop_timings(txt)
    return dict(
        N=N,
        n_side=n_side,
        seed=seed,
        phi=done["phi"],
        p_over_sigma0=done["p/sigma0"],
        Z=done["Z"],
        ke=done["ke"],
        dt=p1["dt"],
        kn=p1["kn"],
        t_I=p2["tI"],
        m_mean=p2["mmean"],
        steps=sum(l["steps"] for l in loops),
        loop_s=sum(l["loop_s"] for l in loops),
        wall_s=res["wall_s"],
        other_cores=res["other_cores"],
        restart=rpath,
        log=lpath,
        command=command_line(res) if res["cmd"] else None,
        reused=bool(res.get("reused")),
    )


# ------------------------------------------------------------------ export
def read_data(path):
    """parse a LAMMPS data file of atom_style sphere written by write_data (SI units here).
    Returns the raw columns sorted by atom id: id, type, diameter, density (3D!), x (N,3),
    image (N,3), v (N,3), omega (N,3), and the box: lo (3,), hi (3,), tilt (xy, xz, yz)."""
    with open(path) as fh:
        lines = fh.read().splitlines()
    natoms, lo, hi, tilt = None, [0.0] * 3, [0.0] * 3, [0.0, 0.0, 0.0]
    sections, cur = {}, None
    heads = {"Atoms", "Velocities", "Masses", "Pair Coeffs", "PairIJ Coeffs"}
    for raw in lines[1:]:
        s = raw.split("#")[0].strip()
        name = raw.strip().split("#")[0].strip()
        if name in heads:
            cur = name
            sections[cur] = []
            if name == "Atoms" and "#" in raw and "sphere" not in raw.split("#")[1]:
                raise LammpsError(f"expected atom_style sphere, got {raw.strip()}")
            continue
        if not s:
            continue
        if cur is None:
            p = s.split()
            if s.endswith("atoms"):
                natoms = int(p[0])
            for k, ax in enumerate("xyz"):
                if s.endswith(f"{ax}lo {ax}hi"):
                    lo[k], hi[k] = float(p[0]), float(p[1])
            if s.endswith("xy xz yz"):
                tilt = [float(p[0]), float(p[1]), float(p[2])]
        else:
            sections[cur].append(s.split())
    A = np.array(sections["Atoms"], dtype=float)
    if A.shape[0] != natoms:
        raise LammpsError(f"{path}: {A.shape[0]} atoms read, header says {natoms}")
    if A.shape[1] not in (7, 10):
        raise LammpsError(
            f"{path}: unexpected Atoms columns ({A.shape[1]}), expected id type diameter density x y z [ix iy iz]"
        )
    A = A[np.argsort(A[:, 0])]
    ids = A[:, 0].astype(np.int64)
    img = A[:, 7:10].astype(np.int64) if A.shape[1] == 10 else np.zeros((natoms, 3), np.int64)
    if "Velocities" in sections:
        V = np.array(sections["Velocities"], dtype=float)
        V = V[np.argsort(V[:, 0])]
        if not np.array_equal(V[:, 0].astype(np.int64), ids):
            raise LammpsError(f"{path}: Velocities ids differ from Atoms ids")
        v, w = V[:, 1:4], V[:, 4:7]
    else:
        v = w = np.zeros((natoms, 3))
    return dict(
        id=ids,
        type=A[:, 1].astype(np.int64),
        diameter=A[:, 2],
        density=A[:, 3],
        x=A[:, 4:7],
        image=img,
        v=v,
        omega=w,
        lo=np.array(lo),
        hi=np.array(hi),
        tilt=np.array(tilt),
    )


def contact_stress(x, radius, cell, kn=MODEL["kn"]):
    """Static Love stress of the linear normal springs (no dashpot, no tangential force) and the
    coordination, from positions x (N,2), radii (N,) and cell (2x2, columns = cell vectors).
    sigma is Cauchy, tension positive: sigma = (1/S) sum_c f^c (x) l^c, f^c = force on i from j,
    l^c = x_j - x_i (minimum image; the cell must be wider than 2 (2 r_max) across).
    Z counts overlapping pairs like LAMMPS's compute contact/atom; Z_nr averages Z over discs
    with >= 2 contacts (contacts with rattlers still counted), as in in.shear.lmp.
    residual: R of docs/design.md section 1, = sqrt(mean over non-rattlers of |f_net|^2) / mean contact force, of
    these static normal forces (the true R of a frictionless state at rest; for sheared states
    the tangential forces are missing, so it is only indicative)."""
    x = np.asarray(x, float)
    r = np.asarray(radius, float)
    h = np.asarray(cell, float)
    hinv = np.linalg.inv(h)
    S = abs(np.linalg.det(h))
    widths = S / np.linalg.norm(h, axis=0)  # perpendicular widths
    if widths.min() <= 4.0 * r.max():
        raise ValueError("cell too small for the minimum-image contact search")
    s = x @ hinv.T
    N = len(r)
    sig = np.zeros((2, 2))
    nc = np.zeros(N, np.int64)
    fnet = np.zeros((N, 2))
    fsum = 0.0
    ncont = 0
    B = 256
    for a in range(0, N, B):
        ds = s[None, :, :] - s[a : a + B, None, :]  # (b, N, 2): s_j - s_i
        ds -= np.round(ds)
        l = ds @ h.T
        d = np.sqrt((l**2).sum(-1))
        ii = np.arange(a, min(a + B, N))
        ov = r[ii, None] + r[None, :] - d
        mask = (ov > 0) & (np.arange(N)[None, :] > ii[:, None])  # each pair once
        bi, j = np.nonzero(mask)
        i = ii[bi]
        if len(i):
            lc = l[bi, j]
            dc = d[bi, j]
            f = -(kn * ov[bi, j] / dc)[:, None] * lc  # force on i from j (repulsive)
            sig += np.einsum("ci,cj->ij", f, lc)
            np.add.at(fnet, i, f)
            np.add.at(fnet, j, -f)
            fsum += np.sqrt((f**2).sum(-1)).sum()
            np.add.at(nc, i, 1)
            np.add.at(nc, j, 1)
            ncont += len(i)
    sig /= S
    nr = nc >= 2
    fmean = fsum / max(ncont, 1)
    R = float(np.sqrt((fnet[nr] ** 2).sum(-1).mean()) / fmean) if nr.any() and fmean > 0 else float("nan")
    return dict(
        sigma=sig,
        p=-0.5 * np.trace(sig),
        contacts=ncont,
        Z=nc.mean(),
        residual=R,
        f_mean=fmean,
        Z_nr=float(nc[nr].sum() / max(nr.sum(), 1)),
        rattlers=1.0 - nr.mean(),
        phi=float(np.pi * (r**2).sum() / S),
    )


def export_packing(restart, path, gdot=0.0, mu=MODEL["mu"], lmp=None, keep_data=True):
    """Write the packing of a restart with write_data and save it as an .npz for our DEM.

    npz keys (SI units): x (N,2) positions with the cell origin at box lo, wrapped into the
    cell (x = h s, s in [0,1)^2); radius (N,); cell (2,2), columns = cell vectors
    a = (lx, 0), b = (xy, ly); lo (2,) LAMMPS box origin; mass (N,) = rho pi r^2; v (N,2)
    LAMMPS velocities (lab frame, affine shear profile included for sheared states); omega (N,)
    spin about z; id (N,) LAMMPS atom ids (rows sorted by id); image (N,2) image flags after
    wrapping; sigma_lammps (2,2) the state's contact stress from compute pressure NULL virial
    as Cauchy, tension positive (includes dashpot and tangential forces); sigma_static (2,2)
    the static normal-spring Love stress recomputed here from x, radius, cell; scalars
    phi, Z, Z_nr, rattlers (LAMMPS), kn, sigma0, rho, dt; meta (JSON string).
    gdot: the shear rate the restart was sheared at (1/s), for the dashpot across the y boundary;
    0 for prepared states. Returns the dict that was saved plus 'checks'."""
    restart = os.path.abspath(restart)
    path = os.path.abspath(path)
    if not path.endswith(".npz"):
        path += ".npz"
    workdir = os.path.dirname(restart)
    base = os.path.splitext(os.path.basename(path))[0]
    data = base + ".data"
    res = _run(
        ["-in", "in.export.lmp"] + _vars(**{"in": restart}, out=data, mu=mu, gdot=gdot),
        workdir,
        f"log.export_{base}",
        lmp,
    )
    e = _kv(_line(res["text"], "EXPORT"))
    raw = read_data(os.path.join(workdir, data))
    lx, ly = raw["hi"][:2] - raw["lo"][:2]
    xy = raw["tilt"][0]
    h = np.array([[lx, xy], [0.0, ly]])
    rel = raw["x"][:, :2] - raw["lo"][None, :2]
    s = rel @ np.linalg.inv(h).T
    shift = np.floor(s)
    s -= shift
    x = s @ h.T
    image = raw["image"][:, :2] + shift.astype(np.int64)
    radius = 0.5 * raw["diameter"]
    mass = raw["density"] * (4.0 / 3.0) * np.pi * radius**3  # write_data's density is mass / (4/3 pi r^3)
    P = np.array([[e["pxx"], e["pxy"]], [e["pxy"], e["pyy"]]])
    sigma_l = -P
    st_ = contact_stress(x, radius, h, e["kn"])
    rho_from_mass = mass / (np.pi * radius**2)
    checks = dict(
        rho_from_mass_minmax=[float(rho_from_mass.min()), float(rho_from_mass.max())],
        phi_lammps=e["phi"],
        phi_numpy=st_["phi"],
        p_over_sigma0_lammps=float(-0.5 * np.trace(sigma_l) / e["sigma0"]),
        p_over_sigma0_static=float(st_["p"] / e["sigma0"]),
        sigma_rel_diff=float(np.abs(st_["sigma"] - sigma_l).max() / abs(0.5 * np.trace(sigma_l))),
        Z_lammps=e["Z"],
        Z_numpy=st_["Z"],
        Z_nr_lammps=e["Zs"],
        Z_nr_numpy=st_["Z_nr"],
        rattlers_lammps=e["xr"],
        rattlers_numpy=st_["rattlers"],
        ke=e["ke"],
        residual_static=st_["residual"],
        deviator_over_sigma0=float(0.5 * (sigma_l[0, 0] - sigma_l[1, 1]) / e["sigma0"]),
        shear_over_sigma0=float(sigma_l[0, 1] / e["sigma0"]),
    )
    meta = dict(
        source=restart,
        step=int(e["step"]),
        natoms=int(len(radius)),
        lammps_box_lo=raw["lo"].tolist(),
        lammps_box_hi=raw["hi"].tolist(),
        tilt_xy=xy,
        gdot=gdot,
        mu=mu,
        units="SI: m, kg (per metre thickness), s; stress N/m; tension positive",
        cell="columns are cell vectors a=(lx,0), b=(xy,ly); x = h s, s in [0,1)^2, origin at LAMMPS box lo",
        command=command_line(res),
    )
    out = dict(
        x=x,
        radius=radius,
        cell=h,
        lo=raw["lo"][:2].copy(),
        mass=mass,
        v=raw["v"][:, :2].copy(),
        omega=raw["omega"][:, 2].copy(),
        id=raw["id"],
        image=image,
        sigma_lammps=sigma_l,
        sigma_static=st_["sigma"],
        phi=np.float64(e["phi"]),
        Z=np.float64(e["Z"]),
        Z_nr=np.float64(e["Zs"]),
        rattlers=np.float64(e["xr"]),
        kn=np.float64(e["kn"]),
        sigma0=np.float64(e["sigma0"]),
        rho=np.float64(e["rho"]),
        dt=np.float64(e["dt"]),
        meta=np.array(json.dumps(meta)),
    )
    np.savez(path, **out)
    if not keep_data:
        os.remove(os.path.join(workdir, data))
    out["checks"] = checks
    out["path"] = path
    out["data_file"] = os.path.join(workdir, data) if keep_data else None
    out["wall_s"] = res["wall_s"]
    return out


def load_packing(path):
    """the arrays of an exported .npz (no pickle)"""
    with np.load(path, allow_pickle=False) as z:
        d = {k: z[k] for k in z.files}
    d["meta"] = json.loads(str(d["meta"]))
    return d


# ------------------------------------------------------------------ sheared runs
def _shear_args(restart, I, n_atoms, gainS, skin, **extra):
    kw = {"in": os.path.abspath(restart), "I": I, "gainS": gainS if gainS is not None else gain(n_atoms), "skin": skin}
    kw.update({k: v for k, v in extra.items() if v is not None})
    return ["-in", "in.shear.lmp"] + _vars(**kw)


def _tag(prefix):
    return f"{prefix}_{time.strftime('%Y%m%d-%H%M%S')}_{os.getpid()}_{int(time.time() * 1e6) % 1000000:06d}"


def time_shear(
    restart,
    I=1e-3,
    nsteps=20000,
    nwarm=1000,
    reps=1,
    workdir=None,
    gainS=None,
    skin=SKIN,
    nthermo=5000,
    lmp=None,
    tag=None,
):
    """Sheared-phase timing (in.shear.lmp at inertial number I from restart, 1 rank, 1 thread):
    nwarm untimed steps, then nsteps timed; ns per particle-step = loop time / steps / N from
    LAMMPS's own 'Loop time of' line of the timed run. reps > 1: repeated runs, median reported.
    Best from a sheared (steady) restart; from a prepared one the first steps build the shear."""
    workdir = os.path.abspath(workdir or os.path.dirname(os.path.abspath(restart)))
    N = restart_info(restart, lmp)["natoms"]
    runs = []
    for k in range(reps):
        log = f"log.{tag or _tag('time')}_r{k}"
        res = _run(
            _shear_args(restart, I, N, gainS, skin, nsteps=nsteps, nwarm=nwarm, nthermo=nthermo), workdir, log, lmp
        )
        t = loop_timings(res["text"])[-1]
        if t["steps"] != nsteps:
            raise LammpsError(f"timed run has {t['steps']} steps, expected {nsteps} ({res['log']})")
        t.update(
            wall_s=res["wall_s"],
            other_cores=res["other_cores"],
            loadavg_1min=os.getloadavg()[0],
            log=res["log"],
            command=command_line(res),
        )
        runs.append(t)
    ns = [r["ns_per_particle_step"] for r in runs]
    med = sorted(range(reps), key=lambda i: ns[i])[reps // 2]
    m = runs[med]
    return dict(
        N=N,
        I=I,
        steps=nsteps,
        nwarm=nwarm,
        reps=reps,
        ns_per_particle_step=statistics.median(ns),
        ns_min=min(ns),
        ns_max=max(ns),
        us_per_step=m["us_per_step"],
        loop_s=m["loop_s"],
        sections_pct=m["sections_pct"],
        neigh_builds=m["neigh_builds"],
        ave_neighs=m["ave_neighs"],
        cpu_pct=[r["cpu_pct"] for r in runs],
        other_cores=[r["other_cores"] for r in runs],
        wall_s=sum(r["wall_s"] for r in runs),
        runs=runs,
        command=m["command"],
    )


def shear_physics(
    restart,
    I,
    strain,
    skip_strain=None,
    workdir=None,
    rampI=0.0,
    save=None,
    thermo_strain=0.005,
    gainS=None,
    skin=SKIN,
    mu=MODEL["mu"],
    lmp=None,
    tag=None,
    series=False,
):
    """Simple shear (in.shear.lmp: xy erate at gdot = I / t_I, x length fixed, sigma_yy = sigma0
    by proportional control of ly) over the given strain from restart, then averages over the
    steady part gamma > skip_strain (default: min(0.5, strain/2); pass 0 for a restart that is
    already steady). Contact stress from compute pressure NULL virial.
    rampI: superpose an affine profile at the start (the anchor uses rampI = I from a prepared
    state, rampI = I_new - I_old when changing rate). save: path of a restart to write at the end.
    Returns mu* as <|sigma_xy|>/<p> (mu_ratio_of_means) and <|sigma_xy|/p>, p/sigma0, phi, Z,
    Z_nr (coordination without rattlers), rattler fraction, block standard errors, timings."""
    restart = os.path.abspath(restart)
    workdir = os.path.abspath(workdir or os.path.dirname(restart))
    N = restart_info(restart, lmp)["natoms"]
    tag = tag or _tag(f"shear_I{I:g}")
    extra = dict(strain=strain, thermo_strain=thermo_strain, rampI=rampI if rampI else None, mu=mu)
    if save:
        extra.update(save=1, out=os.path.abspath(save))
    res = _run(_shear_args(restart, I, N, gainS, skin, **extra), workdir, f"log.{tag}", lmp)
    txt = res["text"]
    hdr, rows = thermo_blocks(txt)[-1]
    ix = {h: i for i, h in enumerate(hdr)}
    R = np.array(rows)
    gam = R[:, ix["v_gam"]]
    skip = min(0.5, 0.5 * strain) if skip_strain is None else skip_strain
    sel = R[gam > skip + 1e-12]
    if len(sel) < 4:
        raise LammpsError(f"only {len(sel)} thermo samples beyond strain {skip} ({res['log']})")
    col = lambda k: sel[:, ix[k]]
    tau = np.abs(col("v_sxy"))
    pn = col("v_pn")

    def block_se(a, nb=4):
        b = np.array([c.mean() for c in np.array_split(a, nb)])
        return float(b.std(ddof=1) / math.sqrt(nb))

    mus = tau / pn
    sh = _kv(_line(txt, "SHEAR I="))
    t = loop_timings(txt)[-1]
    out = dict(
        N=N,
        I=I,
        strain=strain,
        skip_strain=skip,
        samples=int(len(sel)),
        window=float(col("v_gam")[-1] - col("v_gam")[0]),
        gdot=sh.get("gdot"),
        dt=sh.get("dt"),
        steps=t["steps"],
        mu_ratio_of_means=float(tau.mean() / pn.mean()),
        mu_mean_of_ratio=float(mus.mean()),
        mu_sd=float(mus.std()),
        mu_se_blocks=block_se(mus),
        p_over_sigma0=float(pn.mean()),
        p_sd=float(pn.std()),
        sxx=float(col("v_sxx").mean()),
        syy=float(col("v_syy").mean()),
        sxy=float(col("v_sxy").mean()),
        phi=float(col("v_phi").mean()),
        phi_sd=float(col("v_phi").std()),
        phi_se_blocks=block_se(col("v_phi")),
        Z=float(col("v_Z").mean()),
        Z_nr=float(col("v_Zs").mean()),
        Z_nr_se_blocks=block_se(col("v_Zs")),
        rattlers=float(col("v_xr").mean()),
        ns_per_particle_step=t.get("ns_per_particle_step"),
        loop_s=t["loop_s"],
        wall_s=res["wall_s"],
        other_cores=res["other_cores"],
        log=res["log"],
        restart_out=os.path.abspath(save) if save else None,
        command=command_line(res),
    )
    if series:
        out["series"] = {
            k: R[:, ix[c]].tolist()
            for k, c in (
                ("gamma", "v_gam"),
                ("mu", "v_mus"),
                ("p_over_sigma0", "v_pn"),
                ("sxy", "v_sxy"),
                ("phi", "v_phi"),
                ("Z_nr", "v_Zs"),
                ("xy", "xy"),
            )
        }
    return out


# ------------------------------------------------------------------ demonstration
def _short(d):
    drop = {"runs", "series", "text"}
    return {
        k: (_short(v) if isinstance(v, dict) else v)
        for k, v in d.items()
        if k not in drop and not isinstance(v, np.ndarray)
    }


def _stamp(name, t0, summary, key, value):
    summary[key] = value
    summary.setdefault("stage_wall_s", {})[key] = round(time.perf_counter() - t0, 2)
    print(f"[lammps_anchor] {name} done in {time.perf_counter() - t0:.1f} s", file=sys.stderr, flush=True)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n-side", type=int, default=20, help="N = n_side^2 discs (default 20: N = 400)")
    ap.add_argument("--seed", type=int, default=12345)
    ap.add_argument(
        "--workdir", default=os.environ.get("ANCHOR_WORK", os.path.join(tempfile.gettempdir(), "rvefarm-lammps"))
    )
    ap.add_argument("--protocol", choices=("demo", "readme", "timing"), default="demo")
    ap.add_argument("--reps", type=int, default=3, help="timed runs (median reported)")
    ap.add_argument("--nsteps", type=int, default=20000)
    ap.add_argument("--nwarm", type=int, default=1000)
    ap.add_argument("--force", action="store_true", help="redo the preparation even if its restart exists")
    ap.add_argument("--json", help="also write the summary here")
    a = ap.parse_args(argv)
    lmp = find_lammps()
    if not lmp:
        print(json.dumps({"skipped": "LAMMPS not installed (see docs/lammps.md)"}))
        return 0
    wd = os.path.abspath(a.workdir)
    N = a.n_side**2
    S = dict(lmp=lmp, workdir=wd, protocol=a.protocol, N=N, seed=a.seed)
    t0 = time.perf_counter()
    prep = prepare(a.n_side, a.seed, wd, force=a.force)
    _stamp("prepare", t0, S, "prepare", _short(prep))
    if a.protocol in ("demo", "readme"):
        t0 = time.perf_counter()
        pk = export_packing(prep["restart"], os.path.join(wd, f"packing_{N}_s{a.seed}.npz"))
        _stamp(
            "export",
            t0,
            S,
            "export",
            dict(path=pk["path"], data_file=pk["data_file"], cell=pk["cell"].tolist(), checks=pk["checks"]),
        )
    s1 = os.path.join(wd, f"s1_{N}_s{a.seed}.restart")
    if a.protocol == "demo":
        t0 = time.perf_counter()
        sh = shear_physics(prep["restart"], I=1e-2, strain=1.0, rampI=1e-2, save=s1, skip_strain=0.5)
        _stamp("short shear I=1e-2", t0, S, "shear_I1e-2_short", _short(sh))
        t0 = time.perf_counter()
        tm = time_shear(s1, I=1e-3, nsteps=a.nsteps, nwarm=a.nwarm, reps=a.reps)
        _stamp("timing", t0, S, "timing_I1e-3", _short(tm))
    elif a.protocol == "timing":
        t0 = time.perf_counter()
        sh = shear_physics(prep["restart"], I=1e-2, strain=1.5, rampI=1e-2, save=s1, thermo_strain=0.02)
        _stamp("pre-shear I=1e-2", t0, S, "preshear_I1e-2", _short(sh))
        t0 = time.perf_counter()
        tm = time_shear(s1, I=1e-3, nsteps=a.nsteps, nwarm=a.nwarm, reps=a.reps)
        _stamp("timing", t0, S, "timing_I1e-3_from_s1", _short(tm))
    else:  # the anchor README's protocol (run_anchor.py: S1 = 1.5 at 1e-2, S2 = 1.0 at 1e-3, physics, bench)
        s2 = os.path.join(wd, f"s2_{N}_s{a.seed}.restart")
        t0 = time.perf_counter()
        sh1 = shear_physics(prep["restart"], I=1e-2, strain=1.5, rampI=1e-2, save=s1, thermo_strain=0.02)
        _stamp("pre-shear I=1e-2 (s1)", t0, S, "s1_I1e-2", _short(sh1))
        t0 = time.perf_counter()
        sh2 = shear_physics(s1, I=1e-3, strain=1.0, rampI=-9e-3, save=s2, thermo_strain=0.01)
        _stamp("shear I=1e-3 (s2)", t0, S, "s2_I1e-3", _short(sh2))
        t0 = time.perf_counter()
        ph3 = shear_physics(s2, I=1e-3, strain=2.0, skip_strain=0.0)
        _stamp("physics I=1e-3", t0, S, "physics_I1e-3", _short(ph3))
        t0 = time.perf_counter()
        ph2 = shear_physics(s1, I=1e-2, strain=4.0, skip_strain=0.0)
        _stamp("physics I=1e-2", t0, S, "physics_I1e-2", _short(ph2))
        t0 = time.perf_counter()
        tm = time_shear(s2, I=1e-3, nsteps=a.nsteps, nwarm=a.nwarm, reps=a.reps)
        _stamp("timing from s2", t0, S, "timing_I1e-3_from_s2", _short(tm))
        t0 = time.perf_counter()
        pk2 = export_packing(s2, os.path.join(wd, f"sheared_{N}_s{a.seed}.npz"), gdot=sh2["gdot"])
        _stamp("export s2", t0, S, "export_s2", dict(path=pk2["path"], cell=pk2["cell"].tolist(), checks=pk2["checks"]))
    txt = json.dumps(S, indent=1, default=float)
    print(txt)
    if a.json:
        with open(a.json, "w") as fh:
            fh.write(txt + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
