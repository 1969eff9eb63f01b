"""``tunnelsid database`` and ``tunnelsid export``."""

from __future__ import annotations

import argparse
from typing import Any

from ..cli import add_command, emit, progress_bar


def register(sub: Any) -> None:
    p = add_command(
        sub,
        "database",
        run_database,
        help="evaluate models on a breakpoint grid into an xarray database",
        description="Evaluate MODEL.json files on the breakpoints of GRID.toml into a netCDF"
        " (.nc) or zarr (.zarr) database, block by block (grids larger than memory are fine).",
    )
    p.add_argument(
        "models", nargs="+", metavar="MODEL.json", help="models (several per response add)"
    )
    p.add_argument("--grid", required=True, metavar="GRID.toml", help="breakpoint grid")
    p.add_argument("-o", "--out", required=True, metavar="DB.nc", help="output .nc or .zarr")
    p.add_argument("--level", type=float, default=0.95, help="prediction-interval level (0.95)")
    p.add_argument(
        "--support", metavar="DATA", help="tunnel points: flag cells outside their convex hull"
    )
    p.add_argument("--campaign", default="", help="campaign name or folder for the provenance")

    p = add_command(
        sub,
        "export",
        run_export,
        help="export a database: netcdf, zarr, csv, daveml, jsbsim",
        description="Export a tunnelsid database for simulators and other tools.",
    )
    p.add_argument("database", metavar="DB.nc", help="database (.nc or .zarr)")
    p.add_argument("--format", choices=("netcdf", "zarr", "csv", "daveml", "jsbsim"))
    p.add_argument("-o", "--out", required=True, metavar="PATH")
    p.add_argument(
        "--check-points", metavar="DATA", help="tunnel points for DAVE-ML checkData static shots"
    )
    p.add_argument(
        "--property",
        action="append",
        default=[],
        metavar="NAME=PROP",
        help="JSBSim property a dimension is looked up on, e.g. da=fcs/aileron-pos-deg",
    )
    p.add_argument(
        "--angles", choices=("deg", "rad"), default="deg", help="jsbsim: angle lookups in"
    )
    p.add_argument(
        "--aircraft",
        metavar="NAME",
        help="jsbsim: write a minimal aircraft PATH/aircraft/NAME/ (metrics from the database's"
        " reference geometry) that jsbsim.FGFDMExec(PATH) loads",
    )


def run_database(args: argparse.Namespace) -> int:
    from .build import write_database
    from .exports import open_database
    from .grid import load_grid

    grid = load_grid(args.grid)
    bars: list = []  # opened at the first block, so bad input meets no half-drawn bar

    def progress(done: int, total: int) -> None:
        if not bars:
            bars.append(progress_bar(grid.n_cells, "cell", enabled=not args.json))
        bars[0].update(done - bars[0].n)

    provenance = {"campaign": args.campaign, "models": ", ".join(args.models)}
    path = write_database(
        args.models,
        grid,
        args.out,
        level=args.level,
        provenance=provenance,
        support=args.support,
        progress=progress,
        force=args.force,
    )
    for bar in bars:
        bar.close()
    db = open_database(path)
    frac = float(db["extrapolated"].mean().values)
    variables = [str(v) for v in db.data_vars]
    db.close()
    payload = {
        "path": str(path),
        "dims": dict(zip(grid.names, grid.shape, strict=True)),
        "n_cells": grid.n_cells,
        "variables": variables,
        "extrapolated_fraction": frac,
    }
    text = (
        f"wrote {path}: {grid.n_cells} cells on {' x '.join(grid.names)};"
        f" variables {', '.join(variables)}; {100 * frac:.1f} % of cells extrapolated"
    )
    emit(args, payload, text)
    return 0


def run_export(args: argparse.Namespace) -> int:
    from ..errors import BadInput
    from .exports import export, format_of

    props = {}
    for item in args.property:
        if "=" not in item:
            raise BadInput(f"--property {item!r}: expected NAME=PROPERTY")
        k, v = item.split("=", 1)
        props[k.strip()] = v.strip()
    if args.aircraft:
        from .exports import open_database
        from .jsbsim import write_jsbsim_aircraft

        if args.format not in (None, "jsbsim"):
            raise BadInput("--aircraft goes with --format jsbsim")
        root = write_jsbsim_aircraft(
            open_database(args.database).load(),
            args.out,
            args.aircraft,
            properties=props or None,
            angles=args.angles,
            force=args.force,
        )
        xml = root / "aircraft" / args.aircraft / f"{args.aircraft}.xml"
        emit(
            args,
            {"path": str(xml), "root": str(root), "format": "jsbsim"},
            f"wrote {xml} (load with jsbsim.FGFDMExec({str(root)!r}))",
        )
        return 0
    fmt = format_of(args.out, args.format)
    path = export(
        args.database,
        fmt,
        args.out,
        check_points=args.check_points,
        properties=props or None,
        angles=args.angles,
        force=args.force,
    )
    emit(args, {"path": str(path), "format": fmt}, f"wrote {path} ({fmt})")
    return 0
