"""Offline regeneration: re-reduce, re-model and rebuild the databases of many campaigns on dask.

One dask task per campaign folder: reduce (``reducer(folder) -> point table``; by default the
campaign stage's re-reduction from the raw samples where the folder has them, else the
folder's ``points.nc``), fit every response's model, and stream the database to
``OUT/<campaign>/database.nc`` block by block, so that grids of 10^7 cells and more never sit
in memory. Works on a :class:`distributed.LocalCluster` (default) or on any
``dask.distributed`` scheduler address; progress goes to stderr.

The regeneration spec (REGEN.toml) holds the models and the grid::

    level = 0.95                         # prediction-interval level (optional)
    grid = "GRID.toml"                   # a GRID.toml path (relative to the spec), or
                                         # inline [grid.alpha] / [fixed] / [reference] /
                                         # [evaluation] tables as in GRID.toml
    [models.CL]
    terms = ["1", "alpha", "alpha^2", "de"]     # least squares on these terms, or
    [models.Cm]
    factors = ["alpha", "de"]            # MOF term selection (tunnelsid.model.fit)
    max_order = 3
    [reduction]                          # optional: new reduction settings for the
    blockage = true                      # re-reduction from the raw samples (the campaign
    eps_solid = 0.01                     # file's [reduction] keys)
"""

from __future__ import annotations

import argparse
import json
import os
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from .. import data as tsdata
from ..cli import add_command, emit, progress_bar
from ..database.grid import Grid, load_grid
from ..errors import BadInput
from ..outputs import MARKER
from ..validate import read_toml


def load_spec(path: str | os.PathLike) -> dict[str, Any]:
    """Read a REGEN.toml: ``{"models": {...}, "grid": Grid, "level": float, "reduction": ...}``."""
    path = Path(path)
    raw, _ = read_toml(path, "regeneration spec")
    models = raw.get("models")
    if not isinstance(models, Mapping) or not models:
        raise BadInput(f"regeneration spec {path}: needs [models.<response>] tables")
    for response, m in models.items():
        _check_model_spec(response, m, str(path))
    if isinstance(raw.get("grid"), str):
        grid = load_grid(path.parent / raw["grid"])
    else:
        grid_tables = {k: raw[k] for k in ("grid", "fixed", "reference", "evaluation") if k in raw}
        grid = load_grid(grid_tables) if grid_tables else None
    if grid is None:
        raise BadInput(f"regeneration spec {path}: needs grid = 'GRID.toml' or [grid.*] tables")
    level = raw.get("level", 0.95)
    if isinstance(level, bool) or not isinstance(level, (int, float)) or not 0 < level < 1:
        raise BadInput(f"regeneration spec {path}: level must be a number in (0, 1)")
    reduction = raw.get("reduction")
    if reduction is not None and not isinstance(reduction, Mapping):
        raise BadInput(f"regeneration spec {path}: [reduction] must be a table")
    return {
        "models": dict(models),
        "grid": grid,
        "level": float(level),
        "reduction": dict(reduction) if reduction else None,
    }


def _check_model_spec(response: str, m: Any, where: str) -> None:
    if isinstance(m, (list, str)):
        return
    if not isinstance(m, Mapping):
        raise BadInput(f"{where}: [models.{response}] must be a table or a list of terms")
    if ("terms" in m) == ("factors" in m):
        raise BadInput(f"{where}: [models.{response}] needs exactly one of terms or factors")
    unknown = set(m) - {"terms", "factors", "max_order"}
    if unknown:
        raise BadInput(f"{where}: [models.{response}] has unknown key(s) {sorted(unknown)}")


def campaign_folders(sources: Sequence[str | os.PathLike] | str | os.PathLike) -> list[Path]:
    """Campaign folders (holding points.nc or points.csv) named directly or one level down."""
    if isinstance(sources, (str, os.PathLike)):
        sources = [sources]
    out: list[Path] = []
    for s in sources:
        p = Path(s)
        if not p.is_dir():
            raise BadInput(f"regenerate: {p} is not a folder")
        if _is_campaign(p):
            out.append(p)
            continue
        found = sorted(c for c in p.iterdir() if c.is_dir() and _is_campaign(c))
        if not found:
            raise BadInput(f"regenerate: {p} holds no campaign folder (no points.nc)")
        out.extend(found)
    names = [p.name for p in out]
    dup = {n for n in names if names.count(n) > 1}
    if dup:
        raise BadInput(f"regenerate: two campaign folders are named {sorted(dup)[0]!r}")
    return out


def _is_campaign(p: Path) -> bool:
    return (p / "points.nc").exists() or (p / "points.csv").exists()


def default_reducer(
    folder: str | os.PathLike, reduction: Mapping[str, Any] | None = None
) -> tuple[Any, str]:
    """Re-reduce ``folder`` from its raw samples (``tunnelsid.campaign.reduce_campaign``,
    with ``reduction`` settings overriding the folder's own), else read its points.nc.

    A folder that cannot be re-reduced (no journal or raw samples, e.g. an imported point
    table) keeps its recorded reduction, unless new ``reduction`` settings were asked for.
    Returns (point table, description of the source).
    """
    from ..campaign import reduce_campaign

    try:
        ds = reduce_campaign(folder, reduction=dict(reduction) if reduction else None)
    except BadInput as exc:
        if reduction:
            raise
        return tsdata.load(folder), f"recorded point table (not re-reduced: {exc})"
    how = "re-reduced from the raw samples"
    if reduction:
        how += " with " + ", ".join(f"{k}={v}" for k, v in reduction.items())
    return ds, how


def fit_models(data: Any, models: Mapping[str, Any]) -> list[Any]:
    """Fit each response's model spec (terms -> least squares; factors -> MOF selection)."""
    from ..model import fit, fit_terms

    out = []
    for response, spec in models.items():
        if isinstance(spec, (list, str)):
            out.append(fit_terms(data, response, spec))
        elif "terms" in spec:
            out.append(fit_terms(data, response, spec["terms"]))
        else:
            out.append(
                fit(
                    data,
                    response,
                    factors=list(spec["factors"]),
                    max_order=int(spec.get("max_order", 3)),
                )
            )
    return out


def regenerate_campaign(
    folder: str | os.PathLike,
    out_dir: str | os.PathLike,
    models: Mapping[str, Any],
    grid: Mapping[str, Any] | Grid,
    level: float = 0.95,
    reducer: Callable[[Any], Any] | None = None,
    db_format: str = "netcdf",
    reduction: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Reduce, model and rebuild one campaign; the dask task (plain, picklable arguments)."""
    from ..database.build import NETCDF_IO_LOCK, write_database

    folder = Path(folder)
    t0 = time.perf_counter()
    with NETCDF_IO_LOCK:  # HDF5 is not thread-safe: one reader at a time per process
        result = reducer(folder) if reducer else default_reducer(folder, reduction)
    data, source = result if isinstance(result, tuple) else (result, "reducer")
    fitted = fit_models(data, models)
    out = Path(out_dir) / folder.name
    model_paths = []
    for m in fitted:
        model_paths.append(str(m.save(out / f"model_{m.response}.json")))
    args = dict(
        format=db_format,
        level=level,
        support=data,
        provenance={"campaign": folder.name, "campaign_path": str(folder), "data": source},
    )
    path = out / ("database.zarr" if db_format == "zarr" else "database.nc")
    fan_out = _fan_out(grid, db_format)
    if fan_out:
        from distributed import worker_client

        # the task leaves its worker slot while the block tasks fill the store (no deadlock)
        with worker_client() as client:
            db_path = write_database(fitted, grid, path, client=client, **args)
    else:
        db_path = write_database(fitted, grid, path, **args)
    return {
        "name": folder.name,
        "source": source,
        "database": str(db_path),
        "models": model_paths,
        "n_points": int(tsdata.to_frame(data).shape[0]),
        "rms_fit": {m.response: float(m.rms_fit) for m in fitted},
        "blocks_on_all_workers": fan_out,
        "seconds": time.perf_counter() - t0,
    }


def _campaign_task(folder: str, *args: Any) -> dict[str, Any]:
    """:func:`regenerate_campaign` as the dask task: an expected BadInput comes back as a
    value, ``{"bad_input": "campaign NAME: message"}``, that the client raises, so the
    worker logs no "Compute Failed" traceback for it (the user sees the one-line error);
    anything else raises in the worker, logged with its traceback."""
    try:
        return regenerate_campaign(folder, *args)
    except BadInput as exc:
        return {"bad_input": f"campaign {Path(folder).name}: {exc}"}


def _fan_out(grid: Any, db_format: str) -> bool:
    """True inside a dask task when a zarr database is big enough (over 4 evaluation blocks)
    to share its blocks among the cluster's workers."""
    if db_format != "zarr" or len(load_grid(grid).blocks()) <= 4:
        return False
    try:
        from distributed import get_worker

        get_worker()  # raises outside a worker
    except (ImportError, ValueError):
        return False
    return True


def local_cluster(n_workers: int, processes: bool = True) -> Any:
    """A :class:`distributed.LocalCluster` of ``n_workers`` single-threaded workers (worker
    processes, or threads of this process) whose every server listens on 127.0.0.1 only:
    the scheduler and worker processes talk over TCP on the loopback (threads over
    inproc://), and their HTTP servers take free loopback ports (never 0.0.0.0:8787)."""
    from distributed import LocalCluster

    where = {"host": "127.0.0.1"} if processes else {}
    return LocalCluster(
        n_workers=n_workers,
        threads_per_worker=1,
        processes=processes,
        dashboard_address="127.0.0.1:0",
        worker_dashboard_address="127.0.0.1:0",
        **where,
    )


def regenerate(
    campaign_dirs: Sequence[str | os.PathLike] | str | os.PathLike,
    out_dir: str | os.PathLike,
    *,
    scheduler: Any = None,
    models: Mapping[str, Any],
    grid: Any,
    level: float = 0.95,
    reducer: Callable[[Any], Any] | None = None,
    n_workers: int = 1,
    processes: bool = True,
    progress: bool = True,
    db_format: str = "netcdf",
    reduction: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Regenerate every campaign's models and database on dask; returns a JSON-able summary.

    ``scheduler``: None (a LocalCluster of ``n_workers`` single-threaded workers, in
    processes unless ``processes=False``), a scheduler address (``tcp://host:8786``) or a
    ``distributed.Client``. Writes ``OUT/<campaign>/{database.nc, model_<R>.json}`` and
    ``OUT/regeneration.json``. ``db_format``: netcdf (database.nc) or zarr (database.zarr).
    ``reduction``: reduction settings (a campaign ``[reduction]`` table, e.g. wall corrections
    switched on) for the re-reduction from raw samples; ``reducer(folder)`` replaces it all.
    """
    if reduction and reducer:
        raise BadInput("regenerate: give reduction settings or a reducer, not both")
    if db_format not in ("netcdf", "zarr"):
        raise BadInput(f"regenerate: database format {db_format!r}, expected netcdf or zarr")
    from distributed import Client, as_completed

    folders = campaign_folders(campaign_dirs)
    grid_obj = load_grid(grid)
    grid_spec = grid_obj.to_dict()
    for response, m in models.items():
        _check_model_spec(response, m, "regenerate models")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / MARKER).write_text("tunnelsid regenerate\n", encoding="utf-8")  # ours to rewrite
    cluster = None
    own_client = False
    if isinstance(scheduler, Client):
        client = scheduler
    else:
        if scheduler is None:
            if n_workers < 1:
                raise BadInput(f"regenerate: n_workers {n_workers} must be at least 1")
            cluster = local_cluster(n_workers, processes)
            client = Client(cluster)
        else:
            client = Client(str(scheduler))
        own_client = True
    try:
        futures = [
            client.submit(
                _campaign_task,
                str(f),
                str(out),
                dict(models),
                grid_spec,
                level,
                reducer,
                db_format,
                dict(reduction) if reduction else None,
                key=f"regenerate-{f.name}-{time.time_ns()}",
                pure=False,
            )
            for f in folders
        ]
        results = []
        bar = progress_bar(len(futures), "campaign", enabled=progress)
        for fut in as_completed(futures):
            result = fut.result()
            if "bad_input" in result:
                bar.close()
                raise BadInput(result["bad_input"])
            results.append(result)
            bar.update(1)
            bar.set_postfix_str(results[-1]["name"])
        bar.close()
    finally:
        if own_client:
            client.close()
        if cluster is not None:
            cluster.close()
    results.sort(key=lambda r: r["name"])
    summary = {
        "out": str(out),
        "campaigns": results,
        "n_cells": grid_obj.n_cells,
        "workers": n_workers if scheduler is None else None,
    }
    tsdata.write_text(out / "regeneration.json", json.dumps(summary, indent=2) + "\n")
    return summary


# --------------------------------------------------------------------------------------
# `tunnelsid regenerate`


def register(sub: Any) -> None:
    p = add_command(
        sub,
        "regenerate",
        run_regenerate,
        help="re-reduce, re-model and rebuild the databases of a folder of campaigns on dask",
        description="Regenerate the databases of campaign folders (re-reduced from their raw"
        " samples where they have them, else their points.nc), on a dask cluster.",
    )
    p.add_argument(
        "campaigns", nargs="+", metavar="DIR", help="campaign folders or a folder of them"
    )
    p.add_argument("--spec", required=True, metavar="REGEN.toml", help="models and grid")
    p.add_argument("--out", required=True, metavar="OUT", help="output folder")
    p.add_argument("--scheduler", help="dask.distributed scheduler address (default: local)")
    p.add_argument(
        "--format", choices=("netcdf", "zarr"), default="netcdf", help="database store format"
    )
    p.add_argument("--workers", type=int, default=1, help="local workers without --scheduler")
    p.add_argument(
        "--in-process",
        action="store_true",
        help="run the local workers as threads of this process (small jobs, tests)",
    )


def run_regenerate(args: argparse.Namespace) -> int:
    spec = load_spec(args.spec)
    result = regenerate(
        args.campaigns,
        args.out,
        scheduler=args.scheduler,
        n_workers=args.workers,
        processes=not args.in_process,
        db_format=args.format,
        reduction=spec.get("reduction"),
        models=spec["models"],
        grid=spec["grid"],
        level=spec.get("level", 0.95),
        progress=not args.json,
    )
    lines = [f"regenerated {len(result['campaigns'])} campaign(s) into {result['out']}"]
    for c in result["campaigns"]:
        lines.append(f"  {c['name']}: {c['database']} ({c['source']})")
    emit(args, result, "\n".join(lines))
    return 0
