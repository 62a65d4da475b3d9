"""DEM options shared by the subcommands (names: docs/design.md section 5)."""

from __future__ import annotations

import argparse

# (flag, dest, type, help)
DEM_OPTIONS = (
    ("--n", "n", int, "number of discs (default 400)"),
    ("--seed", "seed", int, "random seed of the sample (default 1)"),
    ("--mu", "mu", float, "contact friction during tests (default 0.5)"),
    ("--mu-prep", "mu_prep", float, "friction during compaction (default 0: dense samples)"),
    ("--kappa", "kappa", float, "stiffness number k_n / sigma0 (default 1000)"),
    ("--kt-ratio", "kt_ratio", float, "k_t / k_n (default 1)"),
    ("--damping", "damping", float, "normal damping zeta, fraction of critical (default 0.98)"),
    ("--rho", "rho", float, "grain density [kg/m^3] (default 2600)"),
    ("--sigma0", "sigma0", float, "confining stress [N/m] (default 1e5)"),
    ("--inertial-number", "inertial_number", float, "inertial number of drives (default 1e-3)"),
    ("--tol", "tol", float, "equilibrium residual tolerance (default 1e-5)"),
    ("--integrator", "integrator", str, "verlet (default) | gear"),
    ("--dt-factor", "dt_factor", float, "time step / sqrt(m_min/k_n) (default: verlet 0.15, gear 0.05)"),
)


def add_dem_options(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("DEM parameters")
    for flag, dest, typ, hlp in DEM_OPTIONS:
        g.add_argument(flag, dest=dest, type=typ, default=None, help=hlp)
    g.add_argument(
        "--no-attractive",
        dest="attractive",
        action="store_false",
        default=None,
        help="clip the total normal force at 0 (default: the viscous term may pull, as LAMMPS)",
    )


def params_from_args(args: argparse.Namespace):
    from worker.params import DemParams

    kw = {dest: getattr(args, dest) for _, dest, _, _ in DEM_OPTIONS if getattr(args, dest, None) is not None}
    if getattr(args, "attractive", None) is not None:
        kw["attractive"] = args.attractive
    return DemParams(**kw)
