"""Reading DAVE-ML: ``read_daveml(path)`` / ``parse_daveml(text)`` -> :class:`DaveModel`."""

from __future__ import annotations

import os
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

import numpy as np

from ...errors import BadInput
from ...tables import EXTRAPOLATIONS, INTERPOLATIONS
from .elements import child, children, local_name, numbers, text_of
from .model import (
    DaveModel,
    Function,
    GriddedTable,
    IndependentVar,
    Signal,
    StaticShot,
    Uncertainty,
    UngriddedTable,
    Variable,
)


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
    pdfs = children(el)
    if not pdfs:
        raise BadInput(f"{where}: empty <uncertainty>")
    pdf = pdfs[0]
    bounds = []
    for b in children(pdf, "bounds"):
        table = child(b, "dataTable")
        if table is not None:
            vals = numbers(text_of(table), f"{where} uncertainty bounds")
            if shape is not None and vals.size == int(np.prod(shape)):
                vals = vals.reshape(shape)
            bounds.append(vals)
        elif child(b, "variableRef") is not None:
            bounds.append(child(b, "variableRef").get("varID"))
        else:
            vals = numbers(text_of(b), f"{where} uncertainty bounds")
            bounds.append(float(vals[0]) if vals.size == 1 else vals)
    return Uncertainty(
        effect=el.get("effect", "additive"),
        pdf=local_name(pdf.tag),
        bounds=bounds,
        num_sigmas=_float_attr(pdf, "numSigmas", where),
    )


def _parse_gridded(el: ET.Element, breakpoints: dict[str, np.ndarray], where: str) -> GriddedTable:
    gt_id = el.get("gtID") or el.get("name") or "anonymous"
    refs = child(el, "breakpointRefs")
    if refs is None:
        raise BadInput(f"{where}: gridded table {gt_id!r} has no <breakpointRefs>")
    bp_ids = [r.get("bpID", "") for r in children(refs, "bpRef")]
    for b in bp_ids:
        if b not in breakpoints:
            raise BadInput(f"{where}: gridded table {gt_id!r} refers to undefined bpID {b!r}")
    shape = tuple(breakpoints[b].size for b in bp_ids)
    values = numbers(text_of(child(el, "dataTable")), f"{where}: table {gt_id!r}")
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
            child(el, "uncertainty"), f"{where}: table {gt_id!r}", shape
        ),
    )


def _parse_ungridded(el: ET.Element, n_in: int | None, where: str) -> UngriddedTable:
    ut_id = el.get("utID") or el.get("name") or "anonymous"
    rows = [numbers(text_of(p), f"{where}: table {ut_id!r}") for p in children(el, "dataPoint")]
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
        uncertainty=_parse_uncertainty(child(el, "uncertainty"), where, None),
    )


def _independent(el: ET.Element, bp: np.ndarray | None, where: str) -> IndependentVar:
    extrapolate = el.get("extrapolate", "neither")
    interpolate = el.get("interpolate", "linear")
    if extrapolate not in EXTRAPOLATIONS:
        raise BadInput(f"{where}: extrapolate={extrapolate!r} (expected one of {EXTRAPOLATIONS})")
    if interpolate not in INTERPOLATIONS:
        raise BadInput(
            f"{where}: interpolate={interpolate!r} is not supported (supported: {INTERPOLATIONS})"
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
        text_of(child(el, "signalName"))
        or text_of(child(el, "varID"))
        or text_of(child(el, "signalID"))
    )
    if not key:
        raise BadInput(f"{where}: a <signal> has neither signalName nor varID")
    value = numbers(text_of(child(el, "signalValue")), f"{where}: signal {key!r}")
    if value.size != 1:
        raise BadInput(f"{where}: signal {key!r} needs one signalValue")
    tol = child(el, "tol")
    return Signal(
        key=key,
        value=float(value[0]),
        units=text_of(child(el, "signalUnits")) or None,
        tol=float(numbers(text_of(tol), f"{where}: tol of {key!r}")[0])
        if tol is not None
        else None,
    )


def parse_daveml(text: str | bytes, *, source: str = "<string>") -> DaveModel:
    """Parse DAVE-ML text (see :func:`read_daveml`)."""
    try:
        root = ET.fromstring(text)
    except ET.ParseError as exc:
        raise BadInput(f"{source}: not well-formed XML ({exc})") from None
    if local_name(root.tag) != "DAVEfunc":
        raise BadInput(f"{source}: root element is <{local_name(root.tag)}>, expected <DAVEfunc>")

    header: dict[str, Any] = {}
    fh = child(root, "fileHeader")
    if fh is not None:
        header["name"] = fh.get("name", "")
        header["description"] = text_of(child(fh, "description"))
        header["version"] = text_of(child(fh, "fileVersion"))
        date = child(fh, "creationDate")
        header["date"] = date.get("date", "") if date is not None else ""
        header["authors"] = [dict(a.attrib) for a in children(fh, "author")]

    variables: dict[str, Variable] = {}
    for el in children(root, "variableDef"):
        var_id = el.get("varID")
        where = f"{source}: variableDef {var_id or el.get('name')!r}"
        if not var_id:
            raise BadInput(f"{where} has no varID")
        calc = child(el, "calculation")
        math_el = child(calc, "math") if calc is not None else None
        if calc is not None and math_el is None:
            raise BadInput(f"{where}: <calculation> holds no <math>")
        variables[var_id] = Variable(
            var_id=var_id,
            name=el.get("name", var_id),
            units=el.get("units", ""),
            description=text_of(child(el, "description")),
            initial=_float_attr(el, "initialValue", where),
            is_input=child(el, "isInput") is not None,
            is_output=child(el, "isOutput") is not None,
            calculation=math_el,
            min_value=_float_attr(el, "minValue", where),
            max_value=_float_attr(el, "maxValue", where),
            uncertainty=_parse_uncertainty(child(el, "uncertainty"), where, None),
        )

    breakpoints: dict[str, np.ndarray] = {}
    for el in children(root, "breakpointDef"):
        bp_id = el.get("bpID", "")
        vals = numbers(text_of(child(el, "bpVals")), f"{source}: breakpointDef {bp_id!r}")
        if vals.size == 0 or np.any(np.diff(vals) <= 0):
            raise BadInput(f"{source}: breakpointDef {bp_id!r} is empty or not increasing")
        breakpoints[bp_id] = vals

    tables: dict[str, GriddedTable | UngriddedTable] = {}
    for el in children(root, "griddedTableDef"):
        t = _parse_gridded(el, breakpoints, source)
        tables[t.gt_id] = t
    for el in children(root, "ungriddedTableDef"):
        t = _parse_ungridded(el, None, source)
        tables[t.ut_id] = t

    functions = [
        _parse_function(el, breakpoints, tables, source) for el in children(root, "function")
    ]

    shots: list[StaticShot] = []
    cd = child(root, "checkData")
    if cd is not None:
        for el in children(cd, "staticShot"):
            name = el.get("name", f"shot {len(shots) + 1}")
            where = f"{source}: staticShot {name!r}"

            def signals(tag: str, el: ET.Element = el, where: str = where) -> list[Signal]:
                block = child(el, tag)
                return (
                    []
                    if block is None
                    else [_parse_signal(s, where) for s in children(block, "signal")]
                )

            shots.append(
                StaticShot(
                    name=name,
                    inputs=signals("checkInputs"),
                    internal=signals("internalValues"),
                    outputs=signals("checkOutputs"),
                    description=text_of(child(el, "description")),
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
    pts = children(el, "independentVarPts")
    if pts:  # the simple form: breakpoints and values inline
        dep = child(el, "dependentVarPts")
        if dep is None:
            raise BadInput(f"{where}: <independentVarPts> without <dependentVarPts>")
        ivs = [_independent(p, numbers(text_of(p), where), where) for p in pts]
        shape = tuple(iv.breakpoints.size for iv in ivs)
        vals = numbers(text_of(dep), where)
        if vals.size != int(np.prod(shape)):
            raise BadInput(f"{where}: {vals.size} dependent values for a {shape} grid")
        table = GriddedTable(gt_id=name, name=name, bp_ids=[], data=vals.reshape(shape))
        return Function(name, ivs, dep.get("varID", ""), table)

    refs = children(el, "independentVarRef")
    dep = child(el, "dependentVarRef")
    defn = child(el, "functionDefn")
    if not refs or dep is None or defn is None:
        raise BadInput(f"{where}: needs independentVarRef, dependentVarRef and functionDefn")
    body = children(defn)
    if not body:
        raise BadInput(f"{where}: empty <functionDefn>")
    kind = local_name(body[0].tag)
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
