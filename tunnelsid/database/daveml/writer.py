"""Writing DAVE-ML 2.0: :func:`write_daveml` (gridded tables on shared breakpoints, units,
uncertainty, check shots computed by reading the written tree back) and
:func:`write_database_daveml` for an xarray database."""

from __future__ import annotations

import datetime as _dt
import math
import os
import re
import xml.etree.ElementTree as ET
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ...data import normalise_units, units_of, write_text
from ...errors import BadInput
from ...tables import EXTRAPOLATIONS
from .elements import DAVEML_NS, DEFAULT_TOL, DTD_PUBLIC, DTD_SYSTEM, MATHML_NS, sub_element
from .reader import parse_daveml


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
    unc = sub_element(parent, "uncertainty", effect=effect)
    attrs = {"numSigmas": _fmt(spec.get("numSigmas", 1.0))} if pdf == "normalPDF" else {}
    node = sub_element(unc, pdf, **attrs)
    for b in bounds_list:
        arr = np.asarray(b, dtype=float)
        el = sub_element(node, "bounds")
        if arr.ndim == 0:
            el.text = _fmt(arr)
        else:
            if arr.shape != shape:
                raise BadInput(f"{what}: uncertainty bounds of shape {arr.shape}, table is {shape}")
            sub_element(el, "dataTable", _fmt_table(arr, max(shape[-1], 1)))


def _build_tree(
    header: Mapping[str, Any],
    inputs: Mapping[str, Any],
    outputs: Mapping[str, Any],
    tables: Mapping[str, Mapping[str, Any]],
    uncertainty: Mapping[str, Mapping[str, Any]],
) -> ET.Element:
    root = ET.Element("DAVEfunc", {"xmlns": DAVEML_NS})
    fh = sub_element(root, "fileHeader", name=str(header.get("name", "tunnelsid database")))
    author = header.get("author", "tunnelsid")
    author = {"name": author} if isinstance(author, str) else dict(author)
    sub_element(
        fh,
        "author",
        name=str(author.get("name", "tunnelsid")),
        org=str(author.get("org", header.get("org", "tunnelsid"))),
        email=author.get("email"),
    )
    sub_element(fh, "creationDate", date=str(header.get("date", _dt.date.today().isoformat())))
    if header.get("version"):
        sub_element(fh, "fileVersion", str(header["version"]))
    lines = [str(header.get("description", "")).strip()]
    for k, v in header.items():
        if k not in ("name", "author", "org", "date", "version", "description"):
            lines.append(f"{k}: {v}")
    text = "\n".join(x for x in lines if x)
    if text:
        sub_element(fh, "description", text)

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
        el = sub_element(
            root,
            "variableDef",
            name=str(spec.get("name", var_id)),
            varID=var_id,
            units=daveml_units(spec.get("units")),
            minValue=_fmt(spec["min"]) if spec.get("min") is not None else None,
            maxValue=_fmt(spec["max"]) if spec.get("max") is not None else None,
        )
        if spec.get("description"):
            sub_element(el, "description", str(spec["description"]))
        if parts:
            calc = sub_element(el, "calculation")
            m = sub_element(calc, "math", xmlns=MATHML_NS)
            if len(parts) == 1:
                sub_element(m, "ci", parts[0])
            else:
                ap = sub_element(m, "apply")
                sub_element(ap, "plus")
                for p in parts:
                    sub_element(ap, "ci", p)
        if is_input:
            sub_element(el, "isInput")
        if is_output:
            sub_element(el, "isOutput")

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
                el = sub_element(
                    root,
                    "breakpointDef",
                    name=var,
                    bpID=bp_id,
                    units=daveml_units((in_specs.get(var) or {}).get("units")),
                )
                sub_element(el, "bpVals", ", ".join(_fmt(b) for b in bp))
            refs.append((var, bp_ids[key], bp))
        prepared.append((k, t, values, refs))

    for k, t, values, refs in prepared:
        gt = sub_element(
            root,
            "griddedTableDef",
            name=f"{k}_table",
            gtID=f"{k}_table",
            units=daveml_units(t.get("units")),
        )
        br = sub_element(gt, "breakpointRefs")
        for _, bp_id, _ in refs:
            sub_element(br, "bpRef", bpID=bp_id)
        if k in uncertainty:
            _uncertainty_element(gt, uncertainty[k], values.shape, f"uncertainty of {k!r}")
        sub_element(gt, "dataTable", _fmt_table(values, max(values.shape[-1], 1)))

    for k, t, _values, refs in prepared:
        fn = sub_element(root, "function", name=f"{k}_fn")
        if t.get("description"):
            sub_element(fn, "description", str(t["description"]))
        extrapolate = t.get("extrapolate", "neither")
        for var, _, bp in refs:
            ex = (
                extrapolate.get(var, "neither") if isinstance(extrapolate, Mapping) else extrapolate
            )
            if ex not in EXTRAPOLATIONS:
                raise BadInput(
                    f"table {k!r}: extrapolate {ex!r} (expected one of {EXTRAPOLATIONS})"
                )
            sub_element(
                fn,
                "independentVarRef",
                varID=var,
                min=_fmt(bp[0]),
                max=_fmt(bp[-1]),
                extrapolate=ex,
                interpolate="linear",
            )
        sub_element(fn, "dependentVarRef", varID=k)
        defn = sub_element(fn, "functionDefn", name=f"{k}_defn")
        sub_element(defn, "griddedTableRef", gtID=f"{k}_table")
    return root


def _signal(parent: ET.Element, name: str, units: str, value: float, tol: float | None) -> None:
    s = sub_element(parent, "signal")
    sub_element(s, "signalName", name)
    sub_element(s, "signalUnits", units)
    sub_element(s, "signalValue", _fmt(value))
    if tol is not None:
        sub_element(s, "tol", _fmt(tol))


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
    root = _build_tree(header, inputs, outputs, tables, uncertainty or {})
    if check_shots:
        model = parse_daveml(ET.tostring(root), source=str(path))
        units = {k: v.units for k, v in model.variables.items()}
        cd = sub_element(root, "checkData")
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
            el = sub_element(cd, "staticShot", name=name)
            if shot.get("description"):
                sub_element(el, "description", str(shot["description"]))
            ci = sub_element(el, "checkInputs")
            for k in model.inputs:
                _signal(ci, model.variables[k].name, units[k], float(given[k]), None)
            co = sub_element(el, "checkOutputs")
            for k, v in expected.items():
                k = model.resolve(k)
                _signal(co, model.variables[k].name, units[k], float(v), tol)
    return write_text(path, _serialise(root))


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
