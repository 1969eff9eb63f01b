"""A parsed DAVE-ML model: its objects (variables, tables, functions, check shots) and
:class:`DaveModel`, which evaluates them (gridded tables through the one table lookup,
:func:`tunnelsid.tables.lookup`) and checks them against their own check cases."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

from ...errors import BadInput
from ...tables import lookup
from .elements import DEFAULT_TOL, local_name
from .mathml import _cn_value, _eval_math, _math_refs


@dataclass
class Uncertainty:
    """An S-119 ``uncertainty``: ``pdf`` 'normalPDF' (``num_sigmas``, one bound) or
    'uniformPDF' (one symmetric or two bounds). A bound is a float or an array shaped like
    the table it belongs to."""

    effect: str
    pdf: str
    bounds: list[Any]
    num_sigmas: float | None = None


@dataclass
class Variable:
    var_id: str
    name: str
    units: str
    description: str = ""
    initial: float | None = None
    is_input: bool = False
    is_output: bool = False
    calculation: ET.Element | None = None
    min_value: float | None = None
    max_value: float | None = None
    uncertainty: Uncertainty | None = None


@dataclass
class GriddedTable:
    """``data`` has one axis per breakpoint set, in ``bp_ids`` order (C order)."""

    gt_id: str
    name: str
    bp_ids: list[str]
    data: np.ndarray
    units: str = ""
    uncertainty: Uncertainty | None = None


@dataclass
class UngriddedTable:
    """``points`` (n, d) independent values, ``values`` (n,) dependent values."""

    ut_id: str
    name: str
    points: np.ndarray
    values: np.ndarray
    units: str = ""
    uncertainty: Uncertainty | None = None
    _interpolator: Any = field(default=None, repr=False)


@dataclass
class IndependentVar:
    var_id: str
    breakpoints: np.ndarray | None
    lo: float | None = None
    hi: float | None = None
    extrapolate: str = "neither"
    interpolate: str = "linear"


@dataclass
class Function:
    name: str
    independents: list[IndependentVar]
    dependent: str
    table: GriddedTable | UngriddedTable


@dataclass
class Signal:
    """A check-case signal: ``key`` is its signalName or varID as written."""

    key: str
    value: float
    units: str | None = None
    tol: float | None = None


@dataclass
class StaticShot:
    name: str
    inputs: list[Signal]
    internal: list[Signal]
    outputs: list[Signal]
    description: str = ""


class CheckResult(NamedTuple):
    shot: str
    signal: str
    expected: float
    got: float
    ok: bool


def _interpolate_ungridded(table: UngriddedTable, xs: Sequence[np.ndarray]) -> np.ndarray:
    arrays = np.broadcast_arrays(*[np.asarray(x, dtype=float) for x in xs])
    shape = arrays[0].shape
    pts = np.column_stack([a.ravel() for a in arrays])
    if table.points.shape[1] == 1:
        order = np.argsort(table.points[:, 0])
        return np.interp(pts[:, 0], table.points[order, 0], table.values[order]).reshape(shape)
    if table._interpolator is None:
        from scipy.interpolate import LinearNDInterpolator, NearestNDInterpolator

        table._interpolator = (
            LinearNDInterpolator(table.points, table.values),
            NearestNDInterpolator(table.points, table.values),
        )
    linear, nearest = table._interpolator
    out = linear(pts)
    outside = ~np.isfinite(out)
    if outside.any():
        out[outside] = nearest(pts[outside])
    return out.reshape(shape)


class DaveModel:
    """A parsed DAVE-ML model: evaluate it, check it against its own check cases."""

    def __init__(
        self,
        *,
        source: str,
        header: dict[str, Any],
        variables: dict[str, Variable],
        breakpoints: dict[str, np.ndarray],
        tables: dict[str, GriddedTable | UngriddedTable],
        functions: list[Function],
        shots: list[StaticShot],
    ) -> None:
        self.source = source
        self.header = header
        self.variables = variables
        self.breakpoints = breakpoints
        self.tables = tables
        self.functions = functions
        self.shots = shots
        self._by_name = {v.name: k for k, v in variables.items()}
        self._producer: dict[str, Function] = {}
        for f in functions:
            if f.dependent not in variables:
                raise BadInput(f"{source}: function {f.name!r} sets undefined {f.dependent!r}")
            for iv in f.independents:
                if iv.var_id not in variables:
                    raise BadInput(f"{source}: function {f.name!r} reads undefined {iv.var_id!r}")
            self._producer[f.dependent] = f
        self._order = self._sort()

    # --- introspection -----------------------------------------------------------------
    @property
    def inputs(self) -> list[str]:
        """varIDs of the model's inputs (flagged ``isInput``, or else every variable with no
        calculation, table or value)."""
        flagged = [k for k, v in self.variables.items() if v.is_input]
        if flagged:
            return flagged
        return [
            k
            for k, v in self.variables.items()
            if v.calculation is None and v.initial is None and k not in self._producer
        ]

    @property
    def outputs(self) -> list[str]:
        """varIDs flagged ``isOutput`` (every computed variable nobody reads, if none is)."""
        flagged = [k for k, v in self.variables.items() if v.is_output]
        if flagged:
            return flagged
        read = set()
        for v in self.variables.values():
            if v.calculation is not None:
                read |= _math_refs(v.calculation)
        for f in self.functions:
            read |= {iv.var_id for iv in f.independents}
        return [k for k in self.variables if k not in read and k not in self.inputs]

    def resolve(self, key: str) -> str:
        """The varID for ``key``, given as a varID or a variable ``name``."""
        if key in self.variables:
            return key
        if key in self._by_name:
            return self._by_name[key]
        raise BadInput(f"{self.source}: no variable named {key!r}")

    def constants(self, key: str) -> list[float]:
        """The numbers (MathML ``cn``) in a variable's calculation, in document order."""
        var = self.variables[self.resolve(key)]
        if var.calculation is None:
            return []
        where = f"{self.source}: variable {var.var_id!r}"
        return [_cn_value(c, where) for c in var.calculation.iter() if local_name(c.tag) == "cn"]

    def input_ranges(self) -> dict[str, tuple[float, float]]:
        """Per input that indexes a table directly, the span of its breakpoints (over every
        table it indexes). Inputs that reach tables only through a calculation are absent."""
        ranges: dict[str, tuple[float, float]] = {}
        inputs = set(self.inputs)
        for f in self.functions:
            for iv in f.independents:
                if iv.breakpoints is None or iv.var_id not in inputs:
                    continue
                lo, hi = float(iv.breakpoints[0]), float(iv.breakpoints[-1])
                a, b = ranges.get(iv.var_id, (lo, hi))
                ranges[iv.var_id] = (min(a, lo), max(b, hi))
        return ranges

    # --- evaluation --------------------------------------------------------------------
    def _deps(self, k: str) -> set[str]:
        v = self.variables[k]
        if v.is_input:
            return set()
        if k in self._producer:
            return {iv.var_id for iv in self._producer[k].independents}
        if v.calculation is not None:
            return _math_refs(v.calculation)
        return set()

    def _sort(self) -> list[str]:
        order: list[str] = []
        state: dict[str, int] = {}

        def visit(k: str, path: tuple[str, ...]) -> None:
            if state.get(k) == 2:
                return
            if state.get(k) == 1:
                raise BadInput(
                    f"{self.source}: variables depend on each other: {' -> '.join(path + (k,))}"
                )
            state[k] = 1
            for d in sorted(self._deps(k)):
                if d not in self.variables:
                    raise BadInput(f"{self.source}: variable {k!r} refers to undefined {d!r}")
                visit(d, path + (k,))
            state[k] = 2
            order.append(k)

        for k in self.variables:
            visit(k, ())
        return order

    def evaluate(
        self,
        inputs: Mapping[str, Any],
        *,
        outputs: Iterable[str] | None = None,
        all_values: bool = False,
    ) -> dict[str, np.ndarray]:
        """Evaluate the model at ``inputs`` (varID or name -> float or array; arrays
        broadcast together). Returns the ``outputs`` (default :attr:`outputs`; every
        variable when ``all_values``) as float arrays of the broadcast shape. An input not
        given takes its ``initialValue``; without one, BadInput names it."""
        given: dict[str, Any] = {}
        for key, value in inputs.items():
            given[self.resolve(key)] = np.asarray(value, dtype=float)
        shapes = [np.shape(v) for v in given.values()]
        shape = np.broadcast_shapes(*shapes) if shapes else ()
        env: dict[str, Any] = {}
        for k in self._order:
            v = self.variables[k]
            where = f"{self.source}: variable {k!r}"
            if k in given:
                value = given[k]
            elif v.is_input:
                if v.initial is None:
                    raise BadInput(f"{self.source}: input {k!r} ({v.name}) was not given")
                value = v.initial
            elif k in self._producer:
                f = self._producer[k]
                xs = [env[iv.var_id] for iv in f.independents]
                if isinstance(f.table, GriddedTable):
                    value = lookup(
                        [iv.breakpoints for iv in f.independents],
                        f.table.data,
                        xs,
                        extrapolate=[iv.extrapolate for iv in f.independents],
                        interpolate=[iv.interpolate for iv in f.independents],
                        limits=[(iv.lo, iv.hi) for iv in f.independents],
                    )
                else:
                    value = _interpolate_ungridded(f.table, xs)
            elif v.calculation is not None:
                value = _eval_math(v.calculation, env, where)
            elif v.initial is not None:
                value = v.initial
            else:
                raise BadInput(f"{where} has no calculation, table or initialValue")
            if v.min_value is not None:
                value = np.maximum(value, v.min_value)
            if v.max_value is not None:
                value = np.minimum(value, v.max_value)
            env[k] = value
        wanted = (
            list(self.variables)
            if all_values
            else [self.resolve(o) for o in (outputs if outputs is not None else self.outputs)]
        )
        return {k: np.broadcast_to(np.asarray(env[k], dtype=float), shape).copy() for k in wanted}

    def check(self, *, internal: bool = False) -> list[CheckResult]:
        """Every checkOutputs signal of every static shot (and the internalValues too when
        ``internal``): (shot, signal, expected, got, ok) with ok = |got - expected| <= tol
        (the signal's tol, else :data:`DEFAULT_TOL`)."""
        results: list[CheckResult] = []
        for shot in self.shots:
            values = self.evaluate({s.key: s.value for s in shot.inputs}, all_values=True)
            signals = list(shot.outputs) + (list(shot.internal) if internal else [])
            for s in signals:
                got = float(values[self.resolve(s.key)])
                tol = DEFAULT_TOL if s.tol is None else s.tol
                ok = bool(abs(got - s.value) <= tol)
                results.append(CheckResult(shot.name, s.key, s.value, got, ok))
        return results
