"""Export a database for the tools people already use (CONVENTIONS ``tunnelsid export``).

Formats: ``netcdf`` (CF attrs), ``zarr`` (v2 store, consolidated), ``csv`` (tidy: one row per
cell, the breakpoint columns first, then every variable on the grid), ``daveml``
(ANSI/AIAA S-119 through :func:`tunnelsid.database.daveml.write_database_daveml`, with
checkData static shots at the given tunnel points) and ``jsbsim`` (an ``<aerodynamics>`` file
of dimensional forces and moments, :mod:`tunnelsid.database.jsbsim`). Every write is atomic.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import xarray as xr

from .. import data as tsdata
from ..errors import BadInput
from ..outputs import atomic_dir, check_output
from ..tables import lookup

FORMATS = ("netcdf", "zarr", "csv", "daveml", "jsbsim")
#: export format -> output kind of :func:`tunnelsid.outputs.check_output`
OUTPUT_KINDS = {"netcdf": "netcdf", "zarr": "zarr", "csv": "csv", "daveml": "xml", "jsbsim": "xml"}
SUFFIXES = {".nc": "netcdf", ".zarr": "zarr", ".csv": "csv", ".dml": "daveml", ".xml": "jsbsim"}


def open_database(source: Any) -> xr.Dataset:
    """A database from a Dataset, a ``.nc`` file or a ``.zarr`` store (opened lazily, on dask
    chunks: call ``.load()`` for an in-memory copy)."""
    if isinstance(source, xr.Dataset):
        return source
    path = Path(source)
    if not path.exists():
        raise BadInput(f"database {path}: no such file")
    try:
        if path.is_dir() or path.suffix.lower() == ".zarr":
            return xr.open_zarr(path, consolidated=None)
        # dask-backed on the file's own chunks: exports stream instead of loading it whole
        return xr.open_dataset(path, engine="netcdf4", chunks={})
    except (OSError, ValueError, KeyError) as exc:
        raise BadInput(f"database {path}: not a readable netCDF/zarr database ({exc})") from None


def format_of(path: str | os.PathLike, format: str | None = None) -> str:
    """The export format: given, or from the suffix (.nc .zarr .csv .dml .xml)."""
    if format is None:
        fmt = SUFFIXES.get(Path(path).suffix.lower())
        if fmt is None:
            raise BadInput(f"export {path}: give --format ({'|'.join(FORMATS)})")
        return fmt
    if format not in FORMATS:
        raise BadInput(f"export: format {format!r}, expected one of {', '.join(FORMATS)}")
    return format


def export(
    db: xr.Dataset | str | os.PathLike,
    format: str | None,
    path: str | os.PathLike,
    *,
    check_points: Any = None,
    properties: Mapping[str, str] | None = None,
    angles: str = "deg",
    force: bool = False,
) -> Path:
    """Write the database ``db`` as ``format`` to ``path`` atomically; returns the path.

    ``check_points``: tunnel points (DataFrame, Dataset or path) that become DAVE-ML
    checkData static shots. ``properties``: JSBSim property for a dimension, overriding
    :data:`tunnelsid.database.jsbsim.PROPERTIES`; ``angles``: JSBSim lookups in deg or rad.
    An existing ``path`` that is not an earlier export of that format (a campaign folder, a
    file of another kind) is refused before anything is read, unless ``force``.
    """
    fmt = format_of(path, format)
    path = Path(path)
    check_output(path, OUTPUT_KINDS[fmt], force=force)
    ds = open_database(db)
    if fmt == "netcdf":
        tsdata.write_netcdf(
            ds, path, title="tunnelsid aerodynamic database", history="exported as netCDF"
        )
    elif fmt == "zarr":
        out = _encodable(ds)
        for v in out.variables.values():
            v.encoding.pop("chunks", None)
            v.encoding.pop("preferred_chunks", None)
        with atomic_dir(path, kind="zarr", force=force) as tmp:
            out.to_zarr(tmp, mode="w", zarr_format=2, consolidated=True)
    elif fmt == "csv":
        write_tidy_csv(ds, path)
    elif fmt == "daveml":
        from .daveml import write_database_daveml

        frame = None if check_points is None else tsdata.to_frame(check_points)
        write_database_daveml(ds.load(), path, check_points=frame)
    else:
        from .jsbsim import write_jsbsim_aero

        write_jsbsim_aero(ds.load(), path, properties=properties, angles=angles)
    return path


def _encodable(ds: xr.Dataset) -> xr.Dataset:
    """The database with CF attrs netCDF and zarr can store (:func:`tunnelsid.data.cf_attrs`)."""
    out = ds.copy()
    out.attrs = tsdata.netcdf_attrs(out.attrs)
    for name in out.variables:
        out[name].attrs = tsdata.cf_attrs(str(name), out[name].attrs)
    return out


def _tidy_layout(ds: xr.Dataset) -> tuple[list[str], list[str]]:
    dims = [str(d) for d in (ds["extrapolated"].dims if "extrapolated" in ds else ds.dims)]
    names = [str(n) for n, v in ds.data_vars.items() if set(v.dims) == set(dims)]
    if not names:
        raise BadInput("export csv: the database has no variable on its grid")
    return dims, names


def tidy_frame(ds: xr.Dataset):
    """One row per grid cell: breakpoint columns, then every variable on all the grid dims."""
    dims, names = _tidy_layout(ds)
    frame = ds[names].transpose(*dims).to_dataframe().reset_index()
    return frame[dims + names]


def write_tidy_csv(ds: xr.Dataset, path: str | os.PathLike, *, max_cells: int = 1_000_000) -> Path:
    """The tidy CSV, written slab by slab along the first dimension (atomically), so a
    database opened lazily from disk is never held in memory whole."""
    dims, names = _tidy_layout(ds)
    ds = ds[names].transpose(*dims)
    lead = dims[0]
    per_row = max(1, int(np.prod([ds.sizes[d] for d in dims[1:]])))
    step = max(1, max_cells // per_row)
    with tsdata.atomic_path(path) as tmp:
        with open(tmp, "w", encoding="utf-8", newline="") as fh:
            for i, start in enumerate(range(0, ds.sizes[lead], step)):
                part = ds.isel({lead: slice(start, start + step)}).load()
                frame = part.to_dataframe().reset_index()[dims + names]
                frame.to_csv(fh, index=False, header=i == 0)
    return Path(path)


def interpolate(
    db: xr.Dataset, state: Mapping[str, Any], names: list[str] | None = None
) -> dict[str, np.ndarray]:
    """Database values at ``state`` by the one table lookup (:func:`tunnelsid.tables.lookup`):
    multilinear, a state outside the breakpoints takes the edge value, as JSBSim tables and
    DAVE-ML ``interpolate="linear"`` functions without extrapolation do.
    """
    names = names or [
        str(n) for n, v in db.data_vars.items() if v.dims and np.issubdtype(v.dtype, np.floating)
    ]
    out = {}
    for name in names:
        da = db[name].squeeze(drop=True)
        dims = [str(d) for d in da.dims]
        missing = [d for d in dims if d not in state]
        if missing:
            raise BadInput(f"interpolate: state has no {missing[0]!r} (a breakpoint of {name})")
        if not dims:
            out[name] = np.asarray(float(da.values))
            continue
        axes = [np.asarray(da[d].values, dtype=float) for d in dims]
        out[name] = lookup(axes, np.asarray(da.values, dtype=float), [state[d] for d in dims])
    return out
