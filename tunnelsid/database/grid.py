"""Breakpoint grids for aerodynamic databases: the GRID.toml format.

A grid is the set of breakpoints a database is tabulated on: one table per breakpoint
dimension, in the order the dimensions appear (the first varies slowest, the last fastest,
as in a DAVE-ML ``dataTable``), fixed values for the other inputs the models need, and the
reference geometry the dimensional exports (JSBSim) scale by::

    [grid.alpha]                 # a breakpoint dimension, named as in CONVENTIONS
    values = [-4, 0, 4, 8, 12]   # explicit breakpoints (strictly increasing) ...
    units = "deg"                # optional; defaults to the CONVENTIONS unit of the name
    chunk = 5                    # optional storage chunk length along this dimension

    [grid.beta]
    start = -10.0                # ... or start/stop/step (stop included; it must be
    stop = 10.0                  #     start + k*step) or start/stop/num
    step = 2.0

    [fixed]                      # optional: values of other model inputs on every cell
    mach = 0.2
    de = 0.0

    [reference]                  # optional: reference geometry, SI units
    S = 0.15                     # reference area, m^2
    b = 0.9                      # reference span, m
    c = 0.17                     # mean aerodynamic chord, m

    [evaluation]                 # optional
    chunk_cells = 250000         # cells evaluated at a time (memory ~ 16 bytes x terms each)

Rate inputs (``p_hat``, ``q_hat``, ``r_hat``) that are neither breakpoints nor fixed are
tabulated as derivatives (damping tables), see :mod:`tunnelsid.database.build`.
Limits: at most :data:`MAX_BREAKPOINTS` (10^6) breakpoints per dimension and
:data:`MAX_CELLS` (10^9) cells, refused before anything is allocated.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .. import data as tsdata
from ..errors import BadInput
from ..validate import number as _number
from ..validate import parse_toml, read_toml

#: Non-dimensional rates tabulated as derivatives when they are not breakpoints.
RATES = ("p_hat", "q_hat", "r_hat")

DEFAULT_CHUNK_CELLS = 250_000


@dataclass(frozen=True)
class Dimension:
    """One breakpoint dimension: name, strictly increasing breakpoints, units, storage chunk."""

    name: str
    values: np.ndarray
    units: str
    chunk: int | None = None

    @property
    def size(self) -> int:
        return int(self.values.size)


@dataclass(frozen=True)
class Grid:
    """A breakpoint grid: dimensions (slowest first), fixed inputs, reference geometry."""

    dims: tuple[Dimension, ...]
    fixed: dict[str, float] = field(default_factory=dict)
    reference: dict[str, float] = field(default_factory=dict)
    chunk_cells: int = DEFAULT_CHUNK_CELLS
    source: str = "grid"

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(d.name for d in self.dims)

    @property
    def shape(self) -> tuple[int, ...]:
        return tuple(d.size for d in self.dims)

    @property
    def n_cells(self) -> int:
        return int(math.prod(self.shape))

    def dim(self, name: str) -> Dimension:
        for d in self.dims:
            if d.name == name:
                return d
        raise KeyError(name)

    def inputs(self) -> set[str]:
        """Every input a cell has a value for: the breakpoint dimensions and the fixed inputs."""
        return set(self.names) | set(self.fixed)

    def storage_chunks(self) -> tuple[int, ...]:
        """Chunk lengths per dimension for netCDF/zarr storage (whole dims unless given)."""
        return tuple(d.chunk or d.size for d in self.dims)

    def blocks(self, max_cells: int | None = None) -> list[tuple[slice, ...]]:
        """Hyper-rectangular blocks that tile the grid in C order, each <= ``max_cells`` cells.

        The trailing dimensions are whole; the first partial dimension is cut into runs; the
        leading dimensions take one index at a time. Every block is a plain slice tuple, so it
        can be written straight into a netCDF or zarr variable.
        """
        max_cells = int(max_cells or self.chunk_cells)
        shape = self.shape
        if not shape:
            return [()]
        k = len(shape)
        tail = 1
        while k > 0 and tail * shape[k - 1] <= max_cells:
            tail *= shape[k - 1]
            k -= 1
        if k == 0:
            return [tuple(slice(0, n) for n in shape)]
        run = max(1, max_cells // tail)
        out = []
        for lead in np.ndindex(*shape[: k - 1]):
            for a in range(0, shape[k - 1], run):
                b = min(a + run, shape[k - 1])
                out.append(
                    tuple(slice(i, i + 1) for i in lead)
                    + (slice(a, b),)
                    + tuple(slice(0, n) for n in shape[k:])
                )
        return out

    def cells(self, block: tuple[slice, ...]) -> dict[str, np.ndarray]:
        """Input values at every cell of ``block`` (flattened in C order), fixed inputs too."""
        axes = [d.values[s] for d, s in zip(self.dims, block, strict=True)]
        n = int(math.prod(a.size for a in axes)) if axes else 1
        out: dict[str, np.ndarray] = {}
        if axes:
            mesh = np.meshgrid(*axes, indexing="ij", sparse=False, copy=False)
            for d, m in zip(self.dims, mesh, strict=True):
                out[d.name] = np.ascontiguousarray(m, dtype=float).reshape(-1)
        for k, v in self.fixed.items():
            out[k] = np.full(n, float(v))
        return out

    def to_dict(self) -> dict[str, Any]:
        """The grid as a GRID.toml-shaped dict (breakpoints listed explicitly)."""
        out: dict[str, Any] = {
            "grid": {
                d.name: {"values": [float(x) for x in d.values], "units": d.units}
                | ({"chunk": d.chunk} if d.chunk else {})
                for d in self.dims
            },
            "evaluation": {"chunk_cells": self.chunk_cells},
        }
        if self.fixed:
            out["fixed"] = dict(self.fixed)
        if self.reference:
            out["reference"] = dict(self.reference)
        return out


def load_grid(source: Grid | Mapping[str, Any] | str | os.PathLike) -> Grid:
    """Read a grid from a :class:`Grid`, a GRID.toml-shaped dict, TOML text or a file path."""
    if isinstance(source, Grid):
        return source
    what = "grid"
    if isinstance(source, (str, os.PathLike)):
        text = str(source)
        if isinstance(source, str) and ("[" in text and "\n" in text):
            what = "grid text"
            spec = parse_toml(text, what)
        else:
            what = str(source)
            spec, _ = read_toml(source, "grid")
    elif isinstance(source, Mapping):
        spec = dict(source)
    else:
        raise BadInput(f"grid: expected a path, TOML text or a dict, got {type(source).__name__}")
    return _parse(spec, what)


#: Size limits, checked before any breakpoint array is built: breakpoints per dimension and
#: cells in the whole grid (streamed to disk block by block, but each cell still costs time).
MAX_BREAKPOINTS = 1_000_000
MAX_CELLS = 1_000_000_000


def _breakpoints(name: str, table: Mapping[str, Any], what: str) -> np.ndarray:
    where = f"{what}: [grid.{name}]"
    if "values" in table:
        extra = {"start", "stop", "step", "num"} & set(table)
        if extra:
            raise BadInput(f"{where}: give values or start/stop/step, not both ({sorted(extra)})")
        vals = table["values"]
        if not isinstance(vals, list) or not vals:
            raise BadInput(f"{where}.values: expected a non-empty list of numbers")
        x = np.array([_number(v, f"{where}.values") for v in vals])
    elif "start" in table and "stop" in table:
        start = _number(table["start"], f"{where}.start")
        stop = _number(table["stop"], f"{where}.stop")
        if ("step" in table) == ("num" in table):
            raise BadInput(f"{where}: give exactly one of step or num with start/stop")
        if "num" in table:
            num = table["num"]
            if isinstance(num, bool) or not isinstance(num, int) or num < 1:
                raise BadInput(f"{where}.num: expected a positive integer, got {num!r}")
            if num > MAX_BREAKPOINTS:
                raise BadInput(f"{where}.num: {num} is more than {MAX_BREAKPOINTS} breakpoints")
            x = np.linspace(start, stop, num)
        else:
            step = _number(table["step"], f"{where}.step")
            if step <= 0:
                raise BadInput(f"{where}.step: must be positive, got {step!r}")
            k = (stop - start) / step
            if k > MAX_BREAKPOINTS:
                raise BadInput(
                    f"{where}.step: {step!r} from {start!r} to {stop!r} gives more than"
                    f" {MAX_BREAKPOINTS} breakpoints"
                )
            n = round(k)
            if n < 0 or abs(k - n) > 1e-9 * max(1.0, abs(k)):
                raise BadInput(f"{where}: stop {stop!r} is not start {start!r} + k*step {step!r}")
            x = start + step * np.arange(n + 1)
            x[-1] = stop
    else:
        raise BadInput(f"{where}: needs values = [...] or start, stop and step (or num)")
    if x.size > 1 and np.any(np.diff(x) <= 0):
        raise BadInput(f"{where}: breakpoints must be strictly increasing")
    return x


def _parse(spec: Mapping[str, Any], what: str) -> Grid:
    known = {"grid", "fixed", "reference", "evaluation"}
    unknown = set(spec) - known
    if unknown:
        raise BadInput(f"{what}: unknown table(s) {sorted(unknown)} (expected {sorted(known)})")
    grid = spec.get("grid")
    if not isinstance(grid, Mapping) or not grid:
        raise BadInput(f"{what}: needs at least one [grid.<name>] table")
    dims = []
    for name, table in grid.items():
        if not isinstance(table, Mapping):
            raise BadInput(f"{what}: [grid.{name}] must be a table")
        allowed = {"values", "start", "stop", "step", "num", "units", "chunk", "long_name"}
        bad = set(table) - allowed
        if bad:
            raise BadInput(f"{what}: [grid.{name}] has unknown key(s) {sorted(bad)}")
        units = table.get("units", tsdata.units_of(name) or "1")
        if not isinstance(units, str):
            raise BadInput(f"{what}: [grid.{name}].units must be text")
        units = tsdata.normalise_units(units)
        conventional = tsdata.units_of(name)
        if conventional is not None and units != conventional:
            raise BadInput(
                f"{what}: [grid.{name}].units = {units!r}, but tunnelsid uses {conventional!r}"
                f" for {name}"
            )
        chunk = table.get("chunk")
        if chunk is not None and (isinstance(chunk, bool) or not isinstance(chunk, int)):
            raise BadInput(f"{what}: [grid.{name}].chunk must be a positive integer")
        if chunk is not None and chunk < 1:
            raise BadInput(f"{what}: [grid.{name}].chunk must be a positive integer")
        dims.append(Dimension(str(name), _breakpoints(str(name), table, what), units, chunk))
    fixed_spec = spec.get("fixed", {})
    if not isinstance(fixed_spec, Mapping):
        raise BadInput(f"{what}: [fixed] must be a table of name = value")
    fixed = {str(k): _number(v, f"{what}: [fixed].{k}") for k, v in fixed_spec.items()}
    both = set(fixed) & {d.name for d in dims}
    if both:
        raise BadInput(f"{what}: {sorted(both)} is both a grid dimension and a [fixed] value")
    ref_spec = spec.get("reference", {})
    if not isinstance(ref_spec, Mapping):
        raise BadInput(f"{what}: [reference] must be a table (S in m^2, b and c in m)")
    reference = {}
    for k, v in ref_spec.items():
        if k not in ("S", "b", "c"):
            raise BadInput(f"{what}: [reference].{k}: expected S (m^2), b (m) or c (m)")
        x = _number(v, f"{what}: [reference].{k}")
        if x <= 0:
            raise BadInput(f"{what}: [reference].{k} must be positive, got {v!r}")
        reference[k] = x
    ev = spec.get("evaluation", {})
    if not isinstance(ev, Mapping):
        raise BadInput(f"{what}: [evaluation] must be a table")
    chunk_cells = ev.get("chunk_cells", DEFAULT_CHUNK_CELLS)
    if isinstance(chunk_cells, bool) or not isinstance(chunk_cells, int) or chunk_cells < 1:
        raise BadInput(f"{what}: [evaluation].chunk_cells must be a positive integer")
    cells = math.prod(d.size for d in dims)
    if cells > MAX_CELLS:
        raise BadInput(
            f"{what}: {' x '.join(str(d.size) for d in dims)} = {cells} cells, more than the"
            f" limit of {MAX_CELLS}"
        )
    return Grid(tuple(dims), fixed, reference, int(chunk_cells), what)
