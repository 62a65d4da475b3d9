"""``rvefarm export RUN_ID``: a run's fields for ParaView (VTU, XDMF) or netCDF; a Gauss point's
DEM cell (services.export)."""

from __future__ import annotations

from pathlib import Path


def _steps(text: str | None):
    if text is None:
        return None
    try:
        return [int(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise ValueError(f"--steps: a comma-separated list of step numbers, got {text!r}") from None


def register(sub) -> None:
    p = sub.add_parser(
        "export",
        help="a run's mesh and Gauss-point fields as VTU/XDMF time series or netCDF; a Gauss point's DEM cell",
    )
    p.add_argument("run_id", metavar="RUN_ID")
    p.add_argument("--store", default="rvefarm-store", help="run store: a directory or an fsspec URL")
    p.add_argument("--format", choices=("vtu", "xdmf", "netcdf"), default="vtu", dest="fmt")
    p.add_argument("--out", default=None, help="output directory (default out/<run id>/export)")
    p.add_argument("--steps", default=None, help="committed steps to write, e.g. 0,10,20 (default all)")
    p.add_argument(
        "--gauss-point",
        type=int,
        default=None,
        help="write this Gauss point's DEM cell instead (discs, contacts, periodic cell; VTU)",
    )
    p.add_argument("--cell", type=int, default=0, help="with --gauss-point: the cell of an ensemble (default 0)")
    p.add_argument("--step", type=int, default=None, help="with --gauss-point: a checkpointed step (default the last)")
    p.set_defaults(func=run)


def run(args) -> int:
    try:
        return _export(args)
    except ModuleNotFoundError as exc:
        if "pip install" not in str(exc):
            raise
        raise ValueError(str(exc)) from None  # the extra to install, without a traceback


def _export(args) -> int:
    from services import export
    from services.dataset import run_dataset
    from services.store import RunStore

    store = RunStore(args.store)
    if args.run_id not in store.run_ids():
        raise ValueError(f"no run {args.run_id!r} in store {args.store!r}")
    out = Path(args.out or f"out/{args.run_id}/export")
    if args.gauss_point is not None:
        if args.fmt != "vtu":
            raise ValueError("--gauss-point writes VTU files: leave --format out or give --format vtu")
        paths = export.write_cell(store, args.run_id, args.gauss_point, out, step=args.step, cell=args.cell)
    else:
        ds = run_dataset(store, args.run_id)
        if args.fmt == "vtu":
            paths = export.write_vtu(ds, out, _steps(args.steps))
        elif args.fmt == "xdmf":
            paths = export.write_xdmf(ds, out, _steps(args.steps))
        else:
            if args.steps is not None:
                ds = ds.isel(step=export.committed_steps(ds, _steps(args.steps)))
            paths = export.write_netcdf(ds, out)
    print(
        f"rvefarm export: {len(paths)} file(s) in {out}: "
        + ", ".join(p.name for p in paths[:3])
        + (", ..." if len(paths) > 3 else "")
    )
    return 0
