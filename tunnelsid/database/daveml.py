"""DAVE-ML (ANSI/AIAA S-119) models: a reader that evaluates them and a writer.

Reader: ``read_daveml(path) -> DaveModel``. It parses ``variableDef`` (inputs, constants,
MathML ``calculation`` build-ups, ``minValue``/``maxValue`` limits), ``breakpointDef``,
``griddedTableDef`` (data flattened with the last breakpoint varying fastest),
``ungriddedTableDef``, ``function`` (both the breakpoint-reference form and the simple
``independentVarPts``/``dependentVarPts`` form; linear, discrete, floor and ceiling
interpolation; extrapolation as each ``independentVarRef`` says) and ``checkData`` static
shots. MathML is interpreted node by node; nothing is ever passed to ``eval``.

    model = read_daveml("F16_aero.dml")
    model.evaluate({"vt": 300.0, "alpha": np.linspace(0, 20, 5), ...})["cx"]
    all(r.ok for r in model.check())

Writer: ``write_daveml(path, header=..., inputs=..., outputs=..., tables=..., check_shots=...,
uncertainty=...)`` writes a DAVE-ML 2.0 file of gridded tables on shared breakpoints, with
units, ``normalPDF``/``uniformPDF`` uncertainty and ``checkData`` static shots whose expected
values come from evaluating the written file with this reader. ``write_database_daveml`` does
the same for an xarray database (one variable per coefficient on grid dimensions).
``structure_problems(path)`` checks a file against the S-119 content model of the elements
this writer emits (used where the DTD is not at hand).
"""

from __future__ import annotations

import datetime as _dt
import itertools
import math
import os
import re
import xml.etree.ElementTree as ET
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from ..data import normalise_units
from ..errors import BadInput

DAVEML_NS = "http://daveml.org/2010/DAVEML"
MATHML_NS = "http://www.w3.org/1998/Math/MathML"
DTD_PUBLIC = "-//AIAA//DTD for Flight Dynamic Models - Functions 2.0//EN"
DTD_SYSTEM = "http://www.daveml.org/DTDs/2p0/DAVEfunc.dtd"

#: Tolerance written into check shots when the caller gives none (absolute, as S-119 says).
DEFAULT_TOL = 1e-6

_EXTRAPOLATE = ("neither", "min", "max", "both")
_INTERPOLATE = ("linear", "discrete", "floor", "ceiling")


def _local(tag: Any) -> str:
    """Element tag without its namespace ('{ns}apply' -> 'apply'); '' for comments."""
    if not isinstance(tag, str):
        return ""
    return tag.rsplit("}", 1)[-1]


def _children(el: ET.Element, name: str | None = None) -> list[ET.Element]:
    return [c for c in el if _local(c.tag) and (name is None or _local(c.tag) == name)]


def _child(el: ET.Element, name: str) -> ET.Element | None:
    for c in el:
        if _local(c.tag) == name:
            return c
    return None


def _text(el: ET.Element | None) -> str:
    return "" if el is None else "".join(el.itertext()).strip()


def _numbers(text: str, where: str) -> np.ndarray:
    """Comma- or white-space-separated numbers (comments already dropped by the parser)."""
    parts = [p for p in re.split(r"[\s,]+", text.strip()) if p]
    try:
        return np.array([float(p) for p in parts], dtype=float)
    except ValueError as exc:
        raise BadInput(f"{where}: not a list of numbers ({exc})") from None


# --------------------------------------------------------------------------------------
# Model objects
# --------------------------------------------------------------------------------------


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


# --------------------------------------------------------------------------------------
# Interpolation (vectorised)
# --------------------------------------------------------------------------------------


def _bracket(
    bp: np.ndarray,
    x: np.ndarray,
    lo: float | None,
    hi: float | None,
    extrapolate: str,
    interpolate: str,
) -> tuple[np.ndarray, np.ndarray]:
    """Lower breakpoint index and fraction toward the next one, for every x."""
    x = np.asarray(x, dtype=float)
    if lo is not None:
        x = np.maximum(x, lo)
    if hi is not None:
        x = np.minimum(x, hi)
    if extrapolate not in ("min", "both") or interpolate != "linear":
        x = np.maximum(x, bp[0])
    if extrapolate not in ("max", "both") or interpolate != "linear":
        x = np.minimum(x, bp[-1])
    n = bp.size
    if n == 1:
        return np.zeros(x.shape, dtype=np.intp), np.zeros(x.shape)
    i = np.clip(np.searchsorted(bp, x, side="right") - 1, 0, n - 2)
    t = (x - bp[i]) / (bp[i + 1] - bp[i])
    if interpolate == "discrete":
        t = (t >= 0.5).astype(float)
    elif interpolate == "floor":
        t = (t >= 1.0).astype(float)
    elif interpolate == "ceiling":
        t = (t > 0.0).astype(float)
    return i, t


def interpolate_gridded(
    breakpoints: Sequence[np.ndarray],
    data: np.ndarray,
    xs: Sequence[Any],
    *,
    extrapolate: Sequence[str] | None = None,
    interpolate: Sequence[str] | None = None,
    limits: Sequence[tuple[float | None, float | None]] | None = None,
) -> np.ndarray:
    """Multilinear interpolation of ``data`` (one axis per breakpoint vector) at ``xs``.

    ``xs`` broadcast together; the result has their broadcast shape (followed by any axes
    of ``data`` beyond the ``len(breakpoints)`` grid axes: components). Beyond the end
    breakpoints a dimension holds its end value unless its ``extrapolate`` ('neither', 'min',
    'max', 'both') says to extrapolate linearly; ``limits`` clip the inputs first.
    """
    d = len(breakpoints)
    arrays = np.broadcast_arrays(*[np.asarray(x, dtype=float) for x in xs])
    shape = arrays[0].shape if arrays else ()
    extrapolate = list(extrapolate or ["neither"] * d)
    interpolate = list(interpolate or ["linear"] * d)
    limits = list(limits or [(None, None)] * d)
    idx, frac = [], []
    for k in range(d):
        i, t = _bracket(
            np.asarray(breakpoints[k], dtype=float),
            arrays[k].ravel(),
            limits[k][0],
            limits[k][1],
            extrapolate[k],
            interpolate[k],
        )
        idx.append(i)
        frac.append(t)
    data = np.asarray(data, dtype=float)
    extra = data.shape[d:]
    n = math.prod(shape)
    out = np.zeros((n,) + extra)
    for corner in itertools.product((0, 1), repeat=d):
        w = np.ones(n)
        index = []
        for k, c in enumerate(corner):
            if breakpoints[k].size == 1:
                if c:
                    w = w * 0.0
                index.append(idx[k])
                continue
            w = w * (frac[k] if c else 1.0 - frac[k])
            index.append(idx[k] + c)
        if d and not np.any(w):
            continue
        out += w.reshape((n,) + (1,) * len(extra)) * data[tuple(index)]
    return out.reshape(shape + extra)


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


# --------------------------------------------------------------------------------------
# MathML content markup
# --------------------------------------------------------------------------------------

_NARY = {
    "plus": lambda a: _reduce(np.add, a),
    "times": lambda a: _reduce(np.multiply, a),
    "max": lambda a: _reduce(np.maximum, a),
    "min": lambda a: _reduce(np.minimum, a),
    "and": lambda a: _reduce(np.logical_and, a),
    "or": lambda a: _reduce(np.logical_or, a),
    "xor": lambda a: _reduce(np.logical_xor, a),
}
_UNARY = {
    "abs": np.abs,
    "exp": np.exp,
    "ln": np.log,
    "sin": np.sin,
    "cos": np.cos,
    "tan": np.tan,
    "sec": lambda x: 1.0 / np.cos(x),
    "csc": lambda x: 1.0 / np.sin(x),
    "cot": lambda x: 1.0 / np.tan(x),
    "arcsin": np.arcsin,
    "arccos": np.arccos,
    "arctan": np.arctan,
    "sinh": np.sinh,
    "cosh": np.cosh,
    "tanh": np.tanh,
    "floor": np.floor,
    "ceiling": np.ceil,
    "not": np.logical_not,
}
_BINARY = {
    "divide": np.divide,
    "power": np.power,
    "quotient": lambda a, b: np.trunc(np.divide(a, b)),
    "rem": np.fmod,
    "atan2": np.arctan2,
}
_RELATION = {
    "eq": np.equal,
    "neq": np.not_equal,
    "lt": np.less,
    "leq": np.less_equal,
    "gt": np.greater,
    "geq": np.greater_equal,
}
_CONSTANTS = {
    "pi": math.pi,
    "exponentiale": math.e,
    "true": True,
    "false": False,
    "notanumber": math.nan,
    "infinity": math.inf,
}


def _reduce(op: Any, args: list[Any]) -> Any:
    out = args[0]
    for a in args[1:]:
        out = op(out, a)
    return out


def _math_refs(el: ET.Element) -> set[str]:
    """varIDs that a MathML tree refers to with ``ci``."""
    return {_text(c) for c in el.iter() if _local(c.tag) == "ci"}


def _cn_value(el: ET.Element, where: str) -> float:
    kind = el.get("type", "real")
    parts = [p.strip() for p in _cn_parts(el)]
    try:
        if kind == "e-notation" and len(parts) == 2:
            return float(parts[0]) * 10.0 ** float(parts[1])
        if kind == "rational" and len(parts) == 2:
            return float(parts[0]) / float(parts[1])
        return float(parts[0])
    except (ValueError, IndexError):
        raise BadInput(f"{where}: bad MathML number {_text(el)!r}") from None


def _cn_parts(el: ET.Element) -> list[str]:
    """Text of a ``cn`` split at ``<sep/>``."""
    parts = [el.text or ""]
    for c in el:
        if _local(c.tag) == "sep":
            parts.append(c.tail or "")
        else:
            parts[-1] += c.tail or ""
    return parts


def _operator_name(el: ET.Element) -> str:
    name = _local(el.tag)
    if name == "csymbol":  # DAVE-ML's atan2 and friends
        return _text(el) or (el.get("definitionURL") or "").rsplit("#", 1)[-1]
    return name


def _eval_math(el: ET.Element, env: Mapping[str, Any], where: str) -> Any:
    tag = _local(el.tag)
    if tag in ("math", "semantics"):
        kids = _children(el)
        if not kids:
            raise BadInput(f"{where}: empty MathML")
        return _eval_math(kids[0], env, where)
    if tag == "cn":
        return _cn_value(el, where)
    if tag == "ci":
        name = _text(el)
        if name not in env:
            raise BadInput(f"{where}: MathML refers to undefined variable {name!r}")
        return env[name]
    if tag in _CONSTANTS:
        return _CONSTANTS[tag]
    if tag == "piecewise":
        return _eval_piecewise(el, env, where)
    if tag != "apply":
        raise BadInput(f"{where}: MathML element <{tag}> is not supported")
    kids = _children(el)
    if not kids:
        raise BadInput(f"{where}: empty MathML <apply>")
    op = _operator_name(kids[0])
    if op == "piecewise" and len(kids) == 1:
        return _eval_piecewise(kids[0], env, where)
    qualifiers = {_local(k.tag): k for k in kids[1:] if _local(k.tag) in ("degree", "logbase")}
    args = [_eval_math(k, env, where) for k in kids[1:] if _local(k.tag) not in qualifiers]
    try:
        return _apply(op, args, qualifiers, env, where)
    except (TypeError, IndexError):
        raise BadInput(f"{where}: MathML <{op}> with {len(args)} arguments") from None


def _apply(op: str, args: list[Any], qualifiers: dict, env: Mapping, where: str) -> Any:
    if op in _NARY:
        return _NARY[op](args)
    if op == "minus":
        return np.negative(args[0]) if len(args) == 1 else np.subtract(args[0], args[1])
    if op in _UNARY:
        (x,) = args
        return _UNARY[op](x)
    if op in _BINARY:
        a, b = args
        return _BINARY[op](a, b)
    if op in _RELATION:
        pairs = [_RELATION[op](args[i], args[i + 1]) for i in range(len(args) - 1)]
        return _reduce(np.logical_and, pairs)
    if op == "root":
        n = (
            _eval_math(_children(qualifiers["degree"])[0], env, where)
            if "degree" in qualifiers
            else 2.0
        )
        if float(n).is_integer() and int(n) % 2 == 1:  # odd roots of negatives are real
            return np.sign(args[0]) * np.power(np.abs(args[0]), 1.0 / n)
        return np.power(args[0], 1.0 / n)
    if op == "log":
        base = (
            _eval_math(_children(qualifiers["logbase"])[0], env, where)
            if "logbase" in qualifiers
            else 10.0
        )
        return np.log(args[0]) / np.log(base)
    raise BadInput(f"{where}: MathML operator <{op}> is not supported")


def _eval_piecewise(el: ET.Element, env: Mapping[str, Any], where: str) -> Any:
    pieces = []
    otherwise: Any = math.nan
    for c in _children(el):
        kind = _local(c.tag)
        kids = _children(c)
        if kind == "piece" and len(kids) == 2:
            pieces.append((_eval_math(kids[0], env, where), _eval_math(kids[1], env, where)))
        elif kind == "otherwise" and kids:
            otherwise = _eval_math(kids[0], env, where)
        else:
            raise BadInput(f"{where}: malformed MathML <{kind}> in <piecewise>")
    out = otherwise
    for value, cond in reversed(pieces):  # the first true piece wins
        out = np.where(cond, value, out)
    return out


# --------------------------------------------------------------------------------------
# The model
# --------------------------------------------------------------------------------------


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
        return [_cn_value(c, where) for c in var.calculation.iter() if _local(c.tag) == "cn"]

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
                    value = interpolate_gridded(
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


# --------------------------------------------------------------------------------------
# Reading
# --------------------------------------------------------------------------------------


def _float_attr(el: ET.Element, name: str, where: str) -> float | None:
    text = el.get(name)
    if text is None or not text.strip():
        return None
    try:
        return float(text)
    except ValueError:
        raise BadInput(f"{where}: attribute {name}={text!r} is not a number") from None


def _parse_uncertainty(
    el: ET.Element | None, where: str, shape: tuple | None
) -> Uncertainty | None:
    if el is None:
        return None
    pdfs = _children(el)
    if not pdfs:
        raise BadInput(f"{where}: empty <uncertainty>")
    pdf = pdfs[0]
    bounds = []
    for b in _children(pdf, "bounds"):
        table = _child(b, "dataTable")
        if table is not None:
            vals = _numbers(_text(table), f"{where} uncertainty bounds")
            if shape is not None and vals.size == int(np.prod(shape)):
                vals = vals.reshape(shape)
            bounds.append(vals)
        elif _child(b, "variableRef") is not None:
            bounds.append(_child(b, "variableRef").get("varID"))
        else:
            vals = _numbers(_text(b), f"{where} uncertainty bounds")
            bounds.append(float(vals[0]) if vals.size == 1 else vals)
    return Uncertainty(
        effect=el.get("effect", "additive"),
        pdf=_local(pdf.tag),
        bounds=bounds,
        num_sigmas=_float_attr(pdf, "numSigmas", where),
    )


def _parse_gridded(el: ET.Element, breakpoints: dict[str, np.ndarray], where: str) -> GriddedTable:
    gt_id = el.get("gtID") or el.get("name") or "anonymous"
    refs = _child(el, "breakpointRefs")
    if refs is None:
        raise BadInput(f"{where}: gridded table {gt_id!r} has no <breakpointRefs>")
    bp_ids = [r.get("bpID", "") for r in _children(refs, "bpRef")]
    for b in bp_ids:
        if b not in breakpoints:
            raise BadInput(f"{where}: gridded table {gt_id!r} refers to undefined bpID {b!r}")
    shape = tuple(breakpoints[b].size for b in bp_ids)
    values = _numbers(_text(_child(el, "dataTable")), f"{where}: table {gt_id!r}")
    if values.size != int(np.prod(shape)):
        raise BadInput(
            f"{where}: table {gt_id!r} has {values.size} values, its breakpoints need "
            f"{int(np.prod(shape))} ({' x '.join(map(str, shape))})"
        )
    return GriddedTable(
        gt_id=gt_id,
        name=el.get("name", gt_id),
        bp_ids=bp_ids,
        data=values.reshape(shape),
        units=el.get("units", ""),
        uncertainty=_parse_uncertainty(
            _child(el, "uncertainty"), f"{where}: table {gt_id!r}", shape
        ),
    )


def _parse_ungridded(el: ET.Element, n_in: int | None, where: str) -> UngriddedTable:
    ut_id = el.get("utID") or el.get("name") or "anonymous"
    rows = [_numbers(_text(p), f"{where}: table {ut_id!r}") for p in _children(el, "dataPoint")]
    if not rows or len({r.size for r in rows}) != 1 or rows[0].size < 2:
        raise BadInput(f"{where}: ungridded table {ut_id!r} has ragged or empty dataPoints")
    arr = np.vstack(rows)
    n_in = arr.shape[1] - 1 if n_in is None else n_in
    return UngriddedTable(
        ut_id=ut_id,
        name=el.get("name", ut_id),
        points=arr[:, :n_in],
        values=arr[:, n_in],
        units=el.get("units", ""),
        uncertainty=_parse_uncertainty(_child(el, "uncertainty"), where, None),
    )


def _independent(el: ET.Element, bp: np.ndarray | None, where: str) -> IndependentVar:
    extrapolate = el.get("extrapolate", "neither")
    interpolate = el.get("interpolate", "linear")
    if extrapolate not in _EXTRAPOLATE:
        raise BadInput(f"{where}: extrapolate={extrapolate!r} (expected one of {_EXTRAPOLATE})")
    if interpolate not in _INTERPOLATE:
        raise BadInput(
            f"{where}: interpolate={interpolate!r} is not supported (supported: {_INTERPOLATE})"
        )
    return IndependentVar(
        var_id=el.get("varID", ""),
        breakpoints=bp,
        lo=_float_attr(el, "min", where),
        hi=_float_attr(el, "max", where),
        extrapolate=extrapolate,
        interpolate=interpolate,
    )


def _parse_signal(el: ET.Element, where: str) -> Signal:
    key = (
        _text(_child(el, "signalName"))
        or _text(_child(el, "varID"))
        or _text(_child(el, "signalID"))
    )
    if not key:
        raise BadInput(f"{where}: a <signal> has neither signalName nor varID")
    value = _numbers(_text(_child(el, "signalValue")), f"{where}: signal {key!r}")
    if value.size != 1:
        raise BadInput(f"{where}: signal {key!r} needs one signalValue")
    tol = _child(el, "tol")
    return Signal(
        key=key,
        value=float(value[0]),
        units=_text(_child(el, "signalUnits")) or None,
        tol=float(_numbers(_text(tol), f"{where}: tol of {key!r}")[0]) if tol is not None else None,
    )


def parse_daveml(text: str | bytes, *, source: str = "<string>") -> DaveModel:
    """Parse DAVE-ML text (see :func:`read_daveml`)."""
    try:
        root = ET.fromstring(text)
    except ET.ParseError as exc:
        raise BadInput(f"{source}: not well-formed XML ({exc})") from None
    if _local(root.tag) != "DAVEfunc":
        raise BadInput(f"{source}: root element is <{_local(root.tag)}>, expected <DAVEfunc>")

    header: dict[str, Any] = {}
    fh = _child(root, "fileHeader")
    if fh is not None:
        header["name"] = fh.get("name", "")
        header["description"] = _text(_child(fh, "description"))
        header["version"] = _text(_child(fh, "fileVersion"))
        date = _child(fh, "creationDate")
        header["date"] = date.get("date", "") if date is not None else ""
        header["authors"] = [dict(a.attrib) for a in _children(fh, "author")]

    variables: dict[str, Variable] = {}
    for el in _children(root, "variableDef"):
        var_id = el.get("varID")
        where = f"{source}: variableDef {var_id or el.get('name')!r}"
        if not var_id:
            raise BadInput(f"{where} has no varID")
        calc = _child(el, "calculation")
        math_el = _child(calc, "math") if calc is not None else None
        if calc is not None and math_el is None:
            raise BadInput(f"{where}: <calculation> holds no <math>")
        variables[var_id] = Variable(
            var_id=var_id,
            name=el.get("name", var_id),
            units=el.get("units", ""),
            description=_text(_child(el, "description")),
            initial=_float_attr(el, "initialValue", where),
            is_input=_child(el, "isInput") is not None,
            is_output=_child(el, "isOutput") is not None,
            calculation=math_el,
            min_value=_float_attr(el, "minValue", where),
            max_value=_float_attr(el, "maxValue", where),
            uncertainty=_parse_uncertainty(_child(el, "uncertainty"), where, None),
        )

    breakpoints: dict[str, np.ndarray] = {}
    for el in _children(root, "breakpointDef"):
        bp_id = el.get("bpID", "")
        vals = _numbers(_text(_child(el, "bpVals")), f"{source}: breakpointDef {bp_id!r}")
        if vals.size == 0 or np.any(np.diff(vals) <= 0):
            raise BadInput(f"{source}: breakpointDef {bp_id!r} is empty or not increasing")
        breakpoints[bp_id] = vals

    tables: dict[str, GriddedTable | UngriddedTable] = {}
    for el in _children(root, "griddedTableDef"):
        t = _parse_gridded(el, breakpoints, source)
        tables[t.gt_id] = t
    for el in _children(root, "ungriddedTableDef"):
        t = _parse_ungridded(el, None, source)
        tables[t.ut_id] = t

    functions = [
        _parse_function(el, breakpoints, tables, source) for el in _children(root, "function")
    ]

    shots: list[StaticShot] = []
    cd = _child(root, "checkData")
    if cd is not None:
        for el in _children(cd, "staticShot"):
            name = el.get("name", f"shot {len(shots) + 1}")
            where = f"{source}: staticShot {name!r}"

            def signals(tag: str, el: ET.Element = el, where: str = where) -> list[Signal]:
                block = _child(el, tag)
                return (
                    []
                    if block is None
                    else [_parse_signal(s, where) for s in _children(block, "signal")]
                )

            shots.append(
                StaticShot(
                    name=name,
                    inputs=signals("checkInputs"),
                    internal=signals("internalValues"),
                    outputs=signals("checkOutputs"),
                    description=_text(_child(el, "description")),
                )
            )
    return DaveModel(
        source=source,
        header=header,
        variables=variables,
        breakpoints=breakpoints,
        tables=tables,
        functions=functions,
        shots=shots,
    )


def _parse_function(
    el: ET.Element,
    breakpoints: dict[str, np.ndarray],
    tables: dict[str, GriddedTable | UngriddedTable],
    source: str,
) -> Function:
    name = el.get("name", "")
    where = f"{source}: function {name!r}"
    pts = _children(el, "independentVarPts")
    if pts:  # the simple form: breakpoints and values inline
        dep = _child(el, "dependentVarPts")
        if dep is None:
            raise BadInput(f"{where}: <independentVarPts> without <dependentVarPts>")
        ivs = [_independent(p, _numbers(_text(p), where), where) for p in pts]
        shape = tuple(iv.breakpoints.size for iv in ivs)
        vals = _numbers(_text(dep), where)
        if vals.size != int(np.prod(shape)):
            raise BadInput(f"{where}: {vals.size} dependent values for a {shape} grid")
        table = GriddedTable(gt_id=name, name=name, bp_ids=[], data=vals.reshape(shape))
        return Function(name, ivs, dep.get("varID", ""), table)

    refs = _children(el, "independentVarRef")
    dep = _child(el, "dependentVarRef")
    defn = _child(el, "functionDefn")
    if not refs or dep is None or defn is None:
        raise BadInput(f"{where}: needs independentVarRef, dependentVarRef and functionDefn")
    body = _children(defn)
    if not body:
        raise BadInput(f"{where}: empty <functionDefn>")
    kind = _local(body[0].tag)
    if kind in ("griddedTableDef", "griddedTable"):
        table: GriddedTable | UngriddedTable = _parse_gridded(body[0], breakpoints, where)
    elif kind in ("ungriddedTableDef", "ungriddedTable"):
        table = _parse_ungridded(body[0], len(refs), where)
    elif kind in ("griddedTableRef", "ungriddedTableRef"):
        ref = body[0].get("gtID") or body[0].get("utID") or ""
        if ref not in tables:
            raise BadInput(f"{where}: refers to undefined table {ref!r}")
        table = tables[ref]
    else:
        raise BadInput(f"{where}: <{kind}> in <functionDefn> is not supported")
    if isinstance(table, GriddedTable):
        if len(table.bp_ids) != len(refs):
            raise BadInput(
                f"{where}: {len(refs)} independent variables for a {len(table.bp_ids)}-D table"
            )
        ivs = [
            _independent(r, breakpoints[b], where) for r, b in zip(refs, table.bp_ids, strict=True)
        ]
    else:
        if table.points.shape[1] != len(refs):
            raise BadInput(f"{where}: {len(refs)} independent variables for table {table.ut_id!r}")
        ivs = [_independent(r, None, where) for r in refs]
    return Function(name, ivs, dep.get("varID", ""), table)


def read_daveml(path: str | os.PathLike) -> DaveModel:
    """Read a DAVE-ML file. Raises BadInput naming the file and the element at fault."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise BadInput(f"{path}: cannot read ({exc.strerror or exc})") from None
    return parse_daveml(data, source=str(path))


# --------------------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------------------


def daveml_units(units: str | None) -> str:
    """S-119 units text for a tunnelsid units string (either spelling): '1'/'-'/'' -> 'nd',
    'm/s' -> 'm_s', 'degree'/'deg' -> 'deg', 'degree/s' -> 'deg_s', 'degree-1' -> '1_deg',
    'N*m' -> 'N_m'."""
    u = normalise_units((units or "").strip())
    if u in ("", "1", "none"):
        return "nd"
    u = u.replace("degree-1", "1/deg").replace("degree", "deg")
    return u.replace("/", "_").replace("*", "_").replace(" ", "")


def _fmt(x: float) -> str:
    """Shortest text that reads back as the same float."""
    x = float(x)
    if not math.isfinite(x):
        raise BadInput(f"DAVE-ML cannot hold the non-finite value {x}")
    return repr(x)


def _fmt_table(values: np.ndarray, per_line: int) -> str:
    flat = [_fmt(v) for v in np.asarray(values, dtype=float).ravel()]
    lines = [", ".join(flat[i : i + per_line]) for i in range(0, len(flat), per_line)]
    return "\n" + ",\n".join(lines) + "\n"


def _spec(value: Any, what: str) -> dict[str, Any]:
    """A variable spec given as a units string or a mapping."""
    if value is None:
        return {}
    if isinstance(value, str):
        return {"units": value}
    if isinstance(value, Mapping):
        return dict(value)
    raise BadInput(f"{what}: expected a units string or a mapping, got {type(value).__name__}")


_ID_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_.\-]*$")


def _check_id(name: str, what: str) -> str:
    if not isinstance(name, str) or not _ID_RE.match(name):
        raise BadInput(f"{what}: {name!r} is not a valid DAVE-ML identifier")
    return name


def _sub(parent: ET.Element, tag: str, text: str | None = None, **attrs: str) -> ET.Element:
    el = ET.SubElement(parent, tag, {k: v for k, v in attrs.items() if v is not None})
    if text is not None:
        el.text = text
    return el


def _uncertainty_element(
    parent: ET.Element, spec: Mapping[str, Any], shape: tuple, what: str
) -> None:
    pdf = spec.get("pdf", "normalPDF")
    if pdf not in ("normalPDF", "uniformPDF"):
        raise BadInput(f"{what}: uncertainty pdf {pdf!r} (expected normalPDF or uniformPDF)")
    effect = spec.get("effect", "additive")
    if effect not in ("additive", "multiplicative", "percentage", "absolute"):
        raise BadInput(f"{what}: uncertainty effect {effect!r}")
    bounds = spec.get("bounds")
    bounds_list = list(bounds) if isinstance(bounds, (list, tuple)) else [bounds]
    if pdf == "normalPDF" and len(bounds_list) != 1:
        raise BadInput(f"{what}: a normalPDF takes one bound (the numSigmas half-width)")
    unc = _sub(parent, "uncertainty", effect=effect)
    attrs = {"numSigmas": _fmt(spec.get("numSigmas", 1.0))} if pdf == "normalPDF" else {}
    node = _sub(unc, pdf, **attrs)
    for b in bounds_list:
        arr = np.asarray(b, dtype=float)
        el = _sub(node, "bounds")
        if arr.ndim == 0:
            el.text = _fmt(arr)
        else:
            if arr.shape != shape:
                raise BadInput(f"{what}: uncertainty bounds of shape {arr.shape}, table is {shape}")
            _sub(el, "dataTable", _fmt_table(arr, max(shape[-1], 1)))


def _build_tree(
    header: Mapping[str, Any],
    inputs: Mapping[str, Any],
    outputs: Mapping[str, Any],
    tables: Mapping[str, Mapping[str, Any]],
    uncertainty: Mapping[str, Mapping[str, Any]],
) -> ET.Element:
    root = ET.Element("DAVEfunc", {"xmlns": DAVEML_NS})
    fh = _sub(root, "fileHeader", name=str(header.get("name", "tunnelsid database")))
    author = header.get("author", "tunnelsid")
    author = {"name": author} if isinstance(author, str) else dict(author)
    _sub(
        fh,
        "author",
        name=str(author.get("name", "tunnelsid")),
        org=str(author.get("org", header.get("org", "tunnelsid"))),
        email=author.get("email"),
    )
    _sub(fh, "creationDate", date=str(header.get("date", _dt.date.today().isoformat())))
    if header.get("version"):
        _sub(fh, "fileVersion", str(header["version"]))
    lines = [str(header.get("description", "")).strip()]
    for k, v in header.items():
        if k not in ("name", "author", "org", "date", "version", "description"):
            lines.append(f"{k}: {v}")
    text = "\n".join(x for x in lines if x)
    if text:
        _sub(fh, "description", text)

    # Variables: inputs, then table outputs and internal tables, then build-up outputs.
    in_specs = {_check_id(k, "inputs"): _spec(v, f"input {k!r}") for k, v in inputs.items()}
    out_specs = {_check_id(k, "outputs"): _spec(v, f"output {k!r}") for k, v in outputs.items()}
    for k in tables:
        _check_id(k, "tables")
        if k in in_specs:
            raise BadInput(f"tables: {k!r} is also an input")
    for k, spec in out_specs.items():
        if k not in tables and not spec.get("sum"):
            raise BadInput(f"output {k!r}: neither a table nor a 'sum' of tables")
        for part in spec.get("sum", ()):
            if part not in tables:
                raise BadInput(f"output {k!r}: sums {part!r}, which is not a table")
    for k in uncertainty:
        if k not in tables:
            raise BadInput(f"uncertainty: {k!r} is not a table")

    def variable(
        var_id: str,
        spec: Mapping[str, Any],
        *,
        is_input: bool,
        is_output: bool,
        parts: Sequence[str] = (),
    ) -> None:
        el = _sub(
            root,
            "variableDef",
            name=str(spec.get("name", var_id)),
            varID=var_id,
            units=daveml_units(spec.get("units")),
            minValue=_fmt(spec["min"]) if spec.get("min") is not None else None,
            maxValue=_fmt(spec["max"]) if spec.get("max") is not None else None,
        )
        if spec.get("description"):
            _sub(el, "description", str(spec["description"]))
        if parts:
            calc = _sub(el, "calculation")
            m = _sub(calc, "math", xmlns=MATHML_NS)
            if len(parts) == 1:
                _sub(m, "ci", parts[0])
            else:
                ap = _sub(m, "apply")
                _sub(ap, "plus")
                for p in parts:
                    _sub(ap, "ci", p)
        if is_input:
            _sub(el, "isInput")
        if is_output:
            _sub(el, "isOutput")

    for k, spec in in_specs.items():
        variable(k, spec, is_input=True, is_output=False)
    for k, t in tables.items():
        spec = {
            **_spec(t.get("units"), f"table {k!r}"),
            **{x: t[x] for x in ("name", "description") if t.get(x)},
            **out_specs.get(k, {}),
        }
        variable(k, spec, is_input=False, is_output=k in out_specs)
    for k, spec in out_specs.items():
        if k not in tables:
            variable(k, spec, is_input=False, is_output=True, parts=list(spec["sum"]))

    # Breakpoints, shared by every table that uses the same input with the same values.
    bp_ids: dict[tuple[str, bytes], str] = {}
    prepared = []
    for k, t in tables.items():
        bps = t.get("breakpoints")
        if not isinstance(bps, Mapping) or not bps:
            raise BadInput(f"table {k!r}: 'breakpoints' must map input names to values")
        values = np.asarray(t.get("values"), dtype=float)
        shape = tuple(np.asarray(v, dtype=float).size for v in bps.values())
        if values.shape != shape:
            raise BadInput(f"table {k!r}: values of shape {values.shape}, breakpoints give {shape}")
        if not np.all(np.isfinite(values)):
            raise BadInput(f"table {k!r}: holds NaN or infinite values")
        refs = []
        for var, bp in bps.items():
            if var not in in_specs and var not in tables:
                raise BadInput(f"table {k!r}: breakpoints on {var!r}, which is not an input")
            bp = np.asarray(bp, dtype=float).ravel()
            if bp.size == 0 or np.any(np.diff(bp) <= 0):
                raise BadInput(f"table {k!r}: breakpoints of {var!r} are not increasing")
            key = (var, bp.tobytes())
            if key not in bp_ids:
                bp_id = (
                    f"{var}_bp" if all(b[0] != var for b in bp_ids) else f"{var}_bp{len(bp_ids)}"
                )
                bp_ids[key] = bp_id
                el = _sub(
                    root,
                    "breakpointDef",
                    name=var,
                    bpID=bp_id,
                    units=daveml_units((in_specs.get(var) or {}).get("units")),
                )
                _sub(el, "bpVals", ", ".join(_fmt(b) for b in bp))
            refs.append((var, bp_ids[key], bp))
        prepared.append((k, t, values, refs))

    for k, t, values, refs in prepared:
        gt = _sub(
            root,
            "griddedTableDef",
            name=f"{k}_table",
            gtID=f"{k}_table",
            units=daveml_units(t.get("units")),
        )
        br = _sub(gt, "breakpointRefs")
        for _, bp_id, _ in refs:
            _sub(br, "bpRef", bpID=bp_id)
        if k in uncertainty:
            _uncertainty_element(gt, uncertainty[k], values.shape, f"uncertainty of {k!r}")
        _sub(gt, "dataTable", _fmt_table(values, max(values.shape[-1], 1)))

    for k, t, _values, refs in prepared:
        fn = _sub(root, "function", name=f"{k}_fn")
        if t.get("description"):
            _sub(fn, "description", str(t["description"]))
        extrapolate = t.get("extrapolate", "neither")
        for var, _, bp in refs:
            ex = (
                extrapolate.get(var, "neither") if isinstance(extrapolate, Mapping) else extrapolate
            )
            if ex not in _EXTRAPOLATE:
                raise BadInput(f"table {k!r}: extrapolate {ex!r} (expected one of {_EXTRAPOLATE})")
            _sub(
                fn,
                "independentVarRef",
                varID=var,
                min=_fmt(bp[0]),
                max=_fmt(bp[-1]),
                extrapolate=ex,
                interpolate="linear",
            )
        _sub(fn, "dependentVarRef", varID=k)
        defn = _sub(fn, "functionDefn", name=f"{k}_defn")
        _sub(defn, "griddedTableRef", gtID=f"{k}_table")
    return root


def _signal(parent: ET.Element, name: str, units: str, value: float, tol: float | None) -> None:
    s = _sub(parent, "signal")
    _sub(s, "signalName", name)
    _sub(s, "signalUnits", units)
    _sub(s, "signalValue", _fmt(value))
    if tol is not None:
        _sub(s, "tol", _fmt(tol))


def _serialise(root: ET.Element) -> str:
    ET.indent(root, space="  ")
    body = ET.tostring(root, encoding="unicode")
    return (
        '<?xml version="1.0" encoding="UTF-8" standalone="no"?>\n'
        f'<!DOCTYPE DAVEfunc PUBLIC "{DTD_PUBLIC}"\n  "{DTD_SYSTEM}">\n{body}\n'
    )


def write_daveml(
    path: str | os.PathLike,
    *,
    header: Mapping[str, Any],
    inputs: Mapping[str, Any],
    outputs: Mapping[str, Any],
    tables: Mapping[str, Mapping[str, Any]],
    check_shots: Sequence[Mapping[str, Any]] = (),
    uncertainty: Mapping[str, Mapping[str, Any]] | None = None,
) -> Path:
    """Write a DAVE-ML 2.0 file atomically and return its path.

    header: ``name``, ``author`` (text or {name, org, email}), ``org``, ``date`` (ISO),
      ``version``, ``description``; any other key becomes a "key: value" line of the
      description (provenance: campaign, model terms, versions).
    inputs: varID -> units text or {units, name, description, min, max}, in table-axis order.
    tables: varID -> {"breakpoints": {input varID: increasing values, ...} (axis order),
      "values": array of that shape, "units", "description", "extrapolate"
      ('neither' (default: hold end values) | 'min' | 'max' | 'both', or per input)}.
      Tables that are not outputs are internal variables.
    outputs: varID -> units text or {units, name, description, "sum": [table varIDs]};
      an output is a table of the same varID, or the sum of tables (a MathML build-up).
    check_shots: [{"name", "inputs": {varID: value}, "outputs": {varID: expected} (optional:
      computed from the written tables when absent), "tol" (absolute, default 1e-6),
      "description"}]. Expected values that are given are written as given.
    uncertainty: table varID -> {"pdf": "normalPDF", "numSigmas": 2, "bounds": scalar or
      array shaped like the table, "effect": "additive"} or {"pdf": "uniformPDF",
      "bounds": [lower, upper]}; written inside the table's griddedTableDef.
    """
    from ..data import write_text

    root = _build_tree(header, inputs, outputs, tables, uncertainty or {})
    if check_shots:
        model = parse_daveml(ET.tostring(root), source=str(path))
        units = {k: v.units for k, v in model.variables.items()}
        cd = _sub(root, "checkData")
        for i, shot in enumerate(check_shots):
            name = str(shot.get("name", f"check {i + 1}"))
            given = dict(shot.get("inputs") or {})
            missing = [k for k in model.inputs if k not in given]
            if missing:
                raise BadInput(f"check shot {name!r}: no value for input(s) {', '.join(missing)}")
            expected = shot.get("outputs")
            if expected is None:
                values = model.evaluate(given)
                expected = {k: float(values[k]) for k in model.outputs}
            tol = float(shot.get("tol", DEFAULT_TOL))
            el = _sub(cd, "staticShot", name=name)
            if shot.get("description"):
                _sub(el, "description", str(shot["description"]))
            ci = _sub(el, "checkInputs")
            for k in model.inputs:
                _signal(ci, model.variables[k].name, units[k], float(given[k]), None)
            co = _sub(el, "checkOutputs")
            for k, v in expected.items():
                k = model.resolve(k)
                _signal(co, model.variables[k].name, units[k], float(v), tol)
    return write_text(path, _serialise(root))


# --------------------------------------------------------------------------------------
# xarray databases
# --------------------------------------------------------------------------------------

_BOUND_SUFFIXES = ("_lower", "_upper")


def database_coefficients(db: Any) -> list[str]:
    """The coefficient variables of a database: float variables on coordinate dimensions,
    other than ``<name>_lower``/``<name>_upper`` bounds."""
    out = []
    for name, v in db.data_vars.items():
        name = str(name)
        if name.endswith(_BOUND_SUFFIXES) or not v.dims:
            continue
        if not np.issubdtype(v.dtype, np.floating):
            continue
        if all(d in db.coords for d in v.dims):
            out.append(name)
    return out


def write_database_daveml(
    db: Any,
    path: str | os.PathLike,
    check_points: Any = None,
    *,
    header: Mapping[str, Any] | None = None,
    level: float | None = None,
) -> Path:
    """Export an xarray database as DAVE-ML.

    ``db``: one variable per coefficient on grid dimensions named like the factors (alpha,
    beta, de, ...; the coordinates are the breakpoints, ``units`` in their attrs), optional
    ``<name>_lower``/``<name>_upper`` prediction bounds (written as a normalPDF whose
    numSigmas is the two-sided normal quantile of ``level``, from the argument, the bound's
    ``level`` attr or the database's ``interval_level``/``level`` attr, default 0.95; the
    bound is the larger half-width). Global attrs go into the header description.
    ``check_points``: a DataFrame of points (e.g. tunnel points) with a column per grid
    dimension; each row becomes a static shot whose expected outputs are the database's
    values there (measured coefficients in the row are quoted in the shot description).
    Without it, shots are written at the grid's first, middle and last nodes and at the
    middle of the first cell.
    """
    from scipy.stats import norm

    names = database_coefficients(db)
    if not names:
        raise BadInput("database: no coefficient variable on grid dimensions to export")
    dims: list[str] = []
    for n in names:
        for d in db[n].dims:
            if d not in dims:
                dims.append(str(d))
    inputs = {}
    for d in dims:
        coord = db[d]
        units = coord.attrs.get("units")
        if units is None:
            from ..data import units_of

            units = units_of(d) or "1"
        inputs[d] = {"units": units, "description": str(coord.attrs.get("long_name", d))}
    tables: dict[str, dict[str, Any]] = {}
    uncertainty: dict[str, dict[str, Any]] = {}
    outputs: dict[str, Any] = {}
    for n in names:
        da = db[n]
        bps = {}
        for d in da.dims:
            vals = np.asarray(db[d].values, dtype=float)
            if vals.size > 1 and np.all(np.diff(vals) < 0):
                da = da.isel({d: slice(None, None, -1)})
                vals = vals[::-1]
            bps[str(d)] = vals
        da = da.transpose(*bps)
        tables[n] = {
            "breakpoints": bps,
            "values": np.asarray(da.values, dtype=float),
            "units": da.attrs.get("units", "1"),
            "description": str(da.attrs.get("long_name", n)),
        }
        outputs[n] = {"units": da.attrs.get("units", "1")}
        lo_name, hi_name = f"{n}_lower", f"{n}_upper"
        if lo_name in db and hi_name in db:
            lo = db[lo_name]
            hi = db[hi_name]
            for d in bps:
                if db[d].values.size > 1 and np.all(np.diff(db[d].values) < 0):
                    lo, hi = (
                        lo.isel({d: slice(None, None, -1)}),
                        hi.isel({d: slice(None, None, -1)}),
                    )
            lo = np.asarray(lo.transpose(*bps).values, dtype=float)
            hi = np.asarray(hi.transpose(*bps).values, dtype=float)
            nominal = tables[n]["values"]
            half = np.maximum(nominal - lo, hi - nominal)
            lev = (
                level
                or db[lo_name].attrs.get("level")
                or db.attrs.get("interval_level")
                or (db.attrs.get("level", 0.95))
            )
            try:
                lev = float(lev)
            except (TypeError, ValueError):
                raise BadInput(
                    f"database: interval level {lev!r} of {n!r} is not a number"
                ) from None
            if not 0.0 < lev < 1.0:
                raise BadInput(f"database: interval level {lev} of {n!r} is not in (0, 1)")
            uncertainty[n] = {
                "pdf": "normalPDF",
                "numSigmas": float(norm.ppf(0.5 + lev / 2.0)),
                "bounds": np.nan_to_num(half, nan=0.0),
                "effect": "additive",
            }
    hdr = {"name": str(db.attrs.get("title", "tunnelsid aerodynamic database"))}
    for k, v in db.attrs.items():
        if k != "title":
            hdr[str(k)] = v
    hdr.update(header or {})
    shots = _database_shots(db, dims, check_points)
    return write_daveml(
        path,
        header=hdr,
        inputs=inputs,
        outputs=outputs,
        tables=tables,
        check_shots=shots,
        uncertainty=uncertainty,
    )


def _database_shots(db: Any, dims: list[str], check_points: Any) -> list[dict[str, Any]]:
    shots = []
    if check_points is not None:
        import pandas as pd

        df = check_points if isinstance(check_points, pd.DataFrame) else pd.DataFrame(check_points)
        missing = [d for d in dims if d not in df.columns]
        if missing:
            raise BadInput(f"check points: no column for grid dimension(s) {', '.join(missing)}")
        coeffs = database_coefficients(db)
        for i, row in enumerate(df.itertuples(index=False)):
            row = row._asdict()
            label = f"point {int(row['point'])}" if "point" in row else f"check point {i + 1}"
            measured = [f"{c}={row[c]:.6g}" for c in coeffs if c in row]
            shots.append(
                {
                    "name": label,
                    "inputs": {d: float(row[d]) for d in dims},
                    "description": "tunnel point"
                    + (f"; measured {', '.join(measured)}" if measured else ""),
                }
            )
        return shots
    sizes = [db[d].values.size for d in dims]
    picks = {
        "first grid node": [0] * len(dims),
        "middle grid node": [s // 2 for s in sizes],
        "last grid node": [s - 1 for s in sizes],
    }
    for label, idx in picks.items():
        shots.append(
            {
                "name": label,
                "inputs": {d: float(db[d].values[i]) for d, i in zip(dims, idx, strict=True)},
            }
        )
    mid = {}
    for d in dims:
        v = np.sort(np.asarray(db[d].values, dtype=float))
        mid[d] = float(0.5 * (v[0] + v[1])) if v.size > 1 else float(v[0])
    shots.append({"name": "middle of the first cell", "inputs": mid})
    return shots


# --------------------------------------------------------------------------------------
# Structural check (the S-119 content model of what this module writes)
# --------------------------------------------------------------------------------------

_ROOT_ORDER = (
    "fileHeader",
    "variableDef",
    "breakpointDef",
    "griddedTableDef",
    "ungriddedTableDef",
    "function",
    "checkData",
)
_VARDEF_ORDER = (
    "description",
    "provenance",
    "calculation",
    "isInput",
    "isState",
    "isStateDeriv",
    "isOutput",
    "isStdAIAA",
    "uncertainty",
)
_GT_ORDER = ("description", "provenance", "breakpointRefs", "uncertainty", "dataTable")
_FN_ORDER = ("description", "provenance", "independentVarRef", "dependentVarRef", "functionDefn")
_SHOT_ORDER = ("description", "provenance", "checkInputs", "internalValues", "checkOutputs")
_HEADER_ORDER = (
    "author",
    "creationDate",
    "fileVersion",
    "description",
    "reference",
    "modificationRecord",
    "provenance",
)


def _in_order(el: ET.Element, order: Sequence[str], where: str, problems: list[str]) -> None:
    last = -1
    for c in _children(el):
        name = _local(c.tag)
        if name not in order:
            problems.append(f"{where}: <{name}> is not allowed here")
            continue
        pos = order.index(name)
        if pos < last:
            problems.append(f"{where}: <{name}> is out of order")
        last = pos


def structure_problems(source: str | os.PathLike | bytes) -> list[str]:
    """Problems with a DAVE-ML file against the S-119 content model of the elements this
    module writes (element order, required attributes, ID uniqueness and references,
    table sizes, signal shapes). An empty list means none was found. This is the check
    used where the DTD (with its MathML 2 module) is not at hand."""
    text = source if isinstance(source, bytes) else Path(source).read_bytes()
    problems: list[str] = []
    root = ET.fromstring(text)
    if root.tag != f"{{{DAVEML_NS}}}DAVEfunc":
        return [f"root is {root.tag}, expected {{{DAVEML_NS}}}DAVEfunc"]
    _in_order(root, _ROOT_ORDER, "DAVEfunc", problems)
    fh = _children(root, "fileHeader")
    if len(fh) != 1:
        problems.append("DAVEfunc needs exactly one fileHeader")
    else:
        _in_order(fh[0], _HEADER_ORDER, "fileHeader", problems)
        if not _children(fh[0], "author") or not _children(fh[0], "creationDate"):
            problems.append("fileHeader needs an author and a creationDate")
        for a in _children(fh[0], "author"):
            if not a.get("name") or not a.get("org"):
                problems.append("author needs name and org")
    ids: dict[str, str] = {}

    def declare(kind: str, value: str | None) -> None:
        if not value:
            problems.append(f"{kind} without its ID attribute")
        elif value in ids:
            problems.append(f"ID {value!r} declared twice ({ids[value]} and {kind})")
        else:
            ids[value] = kind

    variables = _children(root, "variableDef")
    if not variables:
        problems.append("DAVEfunc needs at least one variableDef")
    for v in variables:
        where = f"variableDef {v.get('varID')!r}"
        declare("variableDef", v.get("varID"))
        for attr in ("name", "units"):
            if not v.get(attr):
                problems.append(f"{where}: missing {attr}")
        _in_order(v, _VARDEF_ORDER, where, problems)
        calc = _child(v, "calculation")
        if calc is not None:
            kids = _children(calc)
            if len(kids) != 1 or kids[0].tag != f"{{{MATHML_NS}}}math":
                problems.append(f"{where}: calculation must hold one MathML <math>")
    bp_sizes: dict[str, int] = {}
    for b in _children(root, "breakpointDef"):
        declare("breakpointDef", b.get("bpID"))
        vals = _child(b, "bpVals")
        if vals is None:
            problems.append(f"breakpointDef {b.get('bpID')!r}: no bpVals")
        else:
            bp_sizes[b.get("bpID", "")] = _numbers(_text(vals), "bpVals").size
    for g in _children(root, "griddedTableDef"):
        where = f"griddedTableDef {g.get('gtID')!r}"
        declare("griddedTableDef", g.get("gtID"))
        _in_order(g, _GT_ORDER, where, problems)
        refs = [r.get("bpID") for r in g.iter(f"{{{DAVEML_NS}}}bpRef")]
        if any(r not in bp_sizes for r in refs):
            problems.append(f"{where}: bpRef to an undefined breakpointDef")
            continue
        n = int(np.prod([bp_sizes[r] for r in refs]))
        got = _numbers(_text(_child(g, "dataTable")), where).size
        if got != n:
            problems.append(f"{where}: {got} values, breakpoints need {n}")
        unc = _child(g, "uncertainty")
        if unc is not None:
            if unc.get("effect") not in ("additive", "multiplicative", "percentage", "absolute"):
                problems.append(f"{where}: uncertainty needs a valid effect")
            pdfs = _children(unc)
            if len(pdfs) != 1 or _local(pdfs[0].tag) not in ("normalPDF", "uniformPDF"):
                problems.append(f"{where}: uncertainty holds one normalPDF or uniformPDF")
            elif _local(pdfs[0].tag) == "normalPDF" and pdfs[0].get("numSigmas") is None:
                problems.append(f"{where}: normalPDF needs numSigmas")
    for f in _children(root, "function"):
        where = f"function {f.get('name')!r}"
        if not f.get("name"):
            problems.append("function without a name")
        _in_order(f, _FN_ORDER, where, problems)
        for r in _children(f, "independentVarRef") + _children(f, "dependentVarRef"):
            if r.get("varID") not in ids or ids[r.get("varID")] != "variableDef":
                problems.append(f"{where}: refers to undefined variable {r.get('varID')!r}")
        for r in f.iter(f"{{{DAVEML_NS}}}griddedTableRef"):
            if ids.get(r.get("gtID", "")) != "griddedTableDef":
                problems.append(f"{where}: refers to undefined table {r.get('gtID')!r}")
    cd = _children(root, "checkData")
    for shot in cd[0].iter(f"{{{DAVEML_NS}}}staticShot") if cd else ():
        where = f"staticShot {shot.get('name')!r}"
        if not shot.get("name"):
            problems.append("staticShot without a name")
        _in_order(shot, _SHOT_ORDER, where, problems)
        if _child(shot, "checkOutputs") is None:
            problems.append(f"{where}: no checkOutputs")
        for block in ("checkInputs", "checkOutputs"):
            for s in _children(_child(shot, block) or ET.Element("x"), "signal"):
                names = [_local(c.tag) for c in _children(s)]
                head = names[:2]
                if head != ["signalName", "signalUnits"] or "signalValue" not in names:
                    problems.append(
                        f"{where}: {block} signal needs signalName, signalUnits, signalValue"
                    )
                if block == "checkOutputs" and "tol" not in names:
                    problems.append(f"{where}: checkOutputs signal needs a tol")
    return problems
