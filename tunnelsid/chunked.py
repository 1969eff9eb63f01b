"""Point tables too large for memory, read as a sequence of row chunks.

:func:`open_chunked` accepts what ``tunnelsid fit`` streams: an xarray Dataset (dask-backed
or not) or a DataFrame, a zarr store, a netCDF or CSV path, a campaign folder, a folder of
campaign folders, or a list of any of these. The result is a :class:`ChunkedTable`: an
ordered list of :class:`Chunk` s, each loading only the columns asked for, either here
(``chunk.load(columns)``) or as a dask task (``chunk.delayed(columns)``) that a
``dask.distributed`` worker computes (the workers must see the files). Nothing is read
until a chunk is loaded, except the column names and lengths.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import xarray as xr

from .data import _check_csv_header, _first_line
from .errors import BadInput

#: Rows read per chunk when the source does not fix its own chunks (8 MB per column).
READ_ROWS = 1 << 20


@dataclass(frozen=True)
class Chunk:
    """Rows ``start:stop`` of one table (a Dataset, lazily backed or not, or a CSV file)."""

    table: Any  # xr.Dataset | pd.DataFrame | Path (CSV read whole)
    start: int
    stop: int | None  # None: to the end (a CSV file, whose rows are counted when read)
    label: str
    blocks: _Blocks | None = None  # a dask-backed Dataset's graph, shared by its chunks

    def load(self, columns: Sequence[str]) -> dict[str, np.ndarray]:
        """The chunk's ``columns`` as float arrays (reads the file here)."""
        if isinstance(self.table, Path):
            return _read_csv(self.table, list(columns), self.label)
        if isinstance(self.table, pd.DataFrame):
            part = self.table.iloc[self.start : self.stop]
            return {c: _floats(part[c].to_numpy(), c, self.label) for c in columns}
        keys = self.blocks.keys(columns, self.start, self.stop) if self.blocks else None
        if keys is not None:  # one block of each dask column: its own tasks only
            from dask.local import get_sync

            wanted = [k for k in keys if k is not None]
            got = iter(get_sync(self.blocks.subgraph(wanted), wanted) if wanted else ())
            arrays = [
                next(got) if k is not None else self.table[c].data[self.start : self.stop]
                for c, k in zip(columns, keys, strict=True)
            ]
        else:
            arrays = [self.table[c].data[self.start : self.stop] for c in columns]
            if any(hasattr(a, "dask") for a in arrays):
                import dask

                arrays = dask.compute(*arrays, scheduler="sync", optimize_graph=False)
        return {c: _floats(a, c, self.label) for c, a in zip(columns, arrays, strict=True)}

    def delayed(self, columns: Sequence[str]) -> Any:
        """A dask ``Delayed`` computing :meth:`load` where the task runs."""
        import dask

        columns = list(columns)
        if isinstance(self.table, Path):
            return dask.delayed(_read_csv, pure=True)(self.table, columns, self.label)
        if isinstance(self.table, pd.DataFrame):
            part = self.table.iloc[self.start : self.stop]
            return dask.delayed(_as_columns)(
                columns, self.label, *[part[c].to_numpy() for c in columns]
            )
        keys = self.blocks.keys(columns, self.start, self.stop) if self.blocks else None
        if keys is not None:  # one block of each column: its own tasks only
            from dask.delayed import Delayed

            sub = self.blocks.subgraph([k for k in keys if k is not None])
            arrays = [
                Delayed(k, sub) if k is not None else self.table[c].data[self.start : self.stop]
                for c, k in zip(columns, keys, strict=True)
            ]
        else:
            arrays = [self.table[c].data[self.start : self.stop] for c in columns]
        return dask.delayed(_as_columns, pure=True)(columns, self.label, *arrays)


class _Blocks:
    """The dask graph of a Dataset's point variables, materialised once, and the subgraph
    of single blocks: a chunk that is one block of every column it reads costs its own
    tasks, not a walk of the store's whole graph (which grows with the chunks: quadratic
    in N over a fit)."""

    def __init__(self, table: xr.Dataset) -> None:
        self.table = table
        self._graph: dict | None = None
        self._bounds: dict[str, np.ndarray] = {}

    def keys(self, columns: Sequence[str], start: int, stop: int | None) -> list | None:
        """The key of each column's block spanning exactly rows start:stop (None for a
        column held in memory), else None."""
        keys = []
        for c in columns:
            a = self.table[c].data
            if not hasattr(a, "dask"):
                keys.append(None)
                continue
            if a.ndim != 1:
                return None
            if c not in self._bounds:
                self._bounds[c] = np.concatenate([[0], np.cumsum(a.chunks[0])])
            b = self._bounds[c]
            j = int(np.searchsorted(b, start))
            if j >= b.size - 1 or b[j] != start or b[j + 1] != stop:
                return None
            keys.append((a.name, j))
        return keys

    def subgraph(self, keys: list) -> dict:
        from dask.optimization import cull

        if self._graph is None:
            self._graph = {}
            for v in self.table.variables.values():
                if hasattr(v.data, "dask"):
                    self._graph.update(v.data.__dask_graph__())
        return cull(self._graph, keys)[0]


def _floats(values: Any, column: str, label: str) -> np.ndarray:
    """``values`` as a float array, or BadInput naming the column that is not numeric."""
    try:
        return np.asarray(values, dtype=float)
    except (TypeError, ValueError):
        raise BadInput(f"DATA: {label}: column {column!r} is not numeric") from None


def _as_columns(columns: list[str], label: str, *arrays: Any) -> dict[str, np.ndarray]:
    return {c: _floats(a, c, label).ravel() for c, a in zip(columns, arrays, strict=True)}


def _read_csv(path: Path, columns: list[str], label: str) -> dict[str, np.ndarray]:
    try:
        df = pd.read_csv(path, usecols=columns)
    except ValueError as exc:
        raise BadInput(f"DATA: {label}: {str(exc).splitlines()[0]}") from None
    return {c: _floats(df[c].to_numpy(), c, label) for c in columns}


@dataclass
class ChunkedTable:
    """An ordered sequence of row chunks and the columns every one of them holds."""

    chunks: list[Chunk]
    columns: list[str]
    description: str

    def require(self, columns: Sequence[str]) -> None:
        """BadInput naming the first missing column."""
        for c in columns:
            if c not in self.columns:
                raise BadInput(f"data has no column {c!r} ({self.description})")


def is_chunked(data: Any) -> bool:
    """True for sources that ``tunnelsid fit`` streams rather than loads: a dask-backed
    Dataset, a zarr store, a folder of campaign folders or a list of sources."""
    if isinstance(data, xr.Dataset):
        return any(v.chunks is not None for v in data.data_vars.values())
    if isinstance(data, (list, tuple)):
        return True
    if isinstance(data, (str, os.PathLike)):
        p = Path(data)
        return _is_zarr(p) or (p.is_dir() and not _is_campaign(p))
    return False


def open_chunked(data: Any, *, rows: int = READ_ROWS) -> ChunkedTable:
    """The chunks of ``data`` (see the module docstring); ``rows`` caps a chunk's length."""
    if int(rows) < 1:
        raise BadInput(f"chunk rows {rows}: must be at least 1")
    sources = list(data) if isinstance(data, (list, tuple)) else [data]
    if not sources:
        raise BadInput("DATA: an empty list of sources")
    chunks: list[Chunk] = []
    columns: list[str] | None = None
    labels = []
    for src in sources:
        for table, label in _tables(src, int(rows)):
            cols, n = _schema(table, label)
            columns = cols if columns is None else [c for c in columns if c in cols]
            labels.append(label)
            if n is None:  # a CSV file with rows is read whole: one chunk
                chunks.append(Chunk(table, 0, None, label))
                continue
            step = _chunk_rows(table, int(rows))
            blocks = _Blocks(table) if is_chunked(table) and isinstance(table, xr.Dataset) else None
            chunks += [
                Chunk(table, a, min(a + step, n), label, blocks) for a in range(0, n, max(step, 1))
            ]
    if not chunks:
        raise BadInput(f"DATA: {', '.join(labels) or 'the sources'} hold no rows")
    what = labels[0] if len(labels) == 1 else f"{len(labels)} tables ({labels[0]}, ...)"
    return ChunkedTable(chunks, list(columns or []), what)


def _tables(src: Any, rows: int = READ_ROWS) -> list[tuple[Any, str]]:
    """(table, label) for one source: Datasets (lazily opened files) or CSV paths."""
    if isinstance(src, xr.Dataset):
        return [(src, "the Dataset")]
    if isinstance(src, pd.DataFrame):
        return [(src.reset_index(drop=True), "the DataFrame")]
    if not isinstance(src, (str, os.PathLike)):
        raise BadInput(f"DATA: expected paths, a DataFrame or a Dataset, got {type(src).__name__}")
    p = Path(src)
    if _is_zarr(p):
        try:
            return [(xr.open_zarr(p), str(p))]
        except (OSError, ValueError, KeyError) as exc:
            raise BadInput(f"DATA: {p} is not a readable zarr store ({_first_line(exc)})") from None
    if p.is_dir():
        if _is_campaign(p):
            name = "points.nc" if (p / "points.nc").exists() else "points.csv"
            return _tables(p / name, rows)
        found = sorted(c for c in p.iterdir() if c.is_dir() and _is_campaign(c))
        if not found:
            raise BadInput(f"DATA: folder {p} holds no points.nc nor campaign folders")
        return [t for c in found for t in _tables(c, rows)]
    if not p.exists():
        raise BadInput(f"DATA: no such file {p}")
    suffix = p.suffix.lower()
    if suffix == ".csv":
        return [(p, str(p))]
    if suffix in (".nc", ".netcdf", ".h5"):
        try:
            ds = xr.open_dataset(p, chunks={"point": rows})
        except (OSError, ValueError) as exc:
            why = _first_line(exc)
            raise BadInput(f"DATA: {p} is not a readable netCDF file ({why})") from None
        return [(ds, str(p))]
    raise BadInput(f"DATA: {p} is neither .csv, .nc nor a zarr store")


def _schema(table: Any, label: str) -> tuple[list[str], int | None]:
    """The column names and the number of rows; for a CSV file None when it has rows (they
    are counted when it is read, not here), 0 when it has none."""
    if isinstance(table, Path):
        _check_csv_header(table, "DATA")
        try:
            head = pd.read_csv(table, nrows=1)
        except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
            raise BadInput(f"DATA: {label} is not a readable CSV ({_first_line(exc)})") from None
        return [str(c) for c in head.columns], (None if len(head) else 0)
    if isinstance(table, pd.DataFrame):
        return [str(c) for c in table.columns], len(table)
    if "point" not in table.sizes:
        raise BadInput(f"DATA: {label} has no dimension 'point' (a point table)")
    names = [str(k) for k, v in table.variables.items() if v.dims == ("point",)]
    return names, int(table.sizes["point"])


def _chunk_rows(table: Any, rows: int) -> int:
    """Chunk length: a dask-backed Dataset's own chunks along point (a chunk is read whole
    anyway), else ``rows``."""
    if isinstance(table, xr.Dataset):
        sizes = [v.chunks[0][0] for v in table.data_vars.values() if v.chunks is not None]
        if sizes:
            return max(1, min(sizes))
    return rows


def _is_zarr(p: Path) -> bool:
    return p.suffix.lower() == ".zarr" or (
        p.is_dir() and any((p / m).exists() for m in (".zgroup", "zarr.json", ".zmetadata"))
    )


def _is_campaign(p: Path) -> bool:
    return (p / "points.nc").exists() or (p / "points.csv").exists()
