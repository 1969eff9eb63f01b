"""JSBSim aerodynamics: export a database as dimensional force and moment functions, and read
JSBSim aerodynamic tables back as functions evaluable at states.

Export (:func:`jsbsim_aerodynamics_xml`): each database coefficient becomes one function of an
axis, in JSBSim's units (qbar in psf, areas in ft^2, lengths in ft, forces in lbf)::

    force  = C(table)     x qbar-psf x Sw-sqft                     (lbf)
    moment = C(table)     x qbar-psf x Sw-sqft x bw-ft | cbarw-ft  (lbf ft)
    damping: C_q_hat(table) x qbar x S x c x ci2vel x q-aero-rad_sec  (ci2vel = c/2V, s)

Tables look up JSBSim properties (``aero/alpha-deg``, ``aero/beta-deg``,
``fcs/elevator-pos-deg``, ...; ``da`` on ``fcs/left-aileron-pos-deg``, ``d_<name>`` on
``fcs/<name>-pos-deg``, all overridable) with ``lookup="row"|"column"|"table"`` in the
database's dimension order; JSBSim interpolates linearly and clamps at the ends. Body-axis
databases (CX, CY, CZ; chosen when the database has both CX and CZ) go on the X, Y, Z axes,
wind-axis ones (CD, CY, CL) on DRAG, SIDE, LIFT; Cl, Cm, Cn on ROLL, PITCH, YAW. The
aircraft file supplies S, b and c through its
``<metrics>`` (``metrics/Sw-sqft`` ...), and places AERORP at the moment reference centre:
:func:`write_jsbsim_aircraft` writes such an aircraft from the database's reference geometry.

Import (:func:`read_jsbsim_aero`): the ``<aerodynamics>`` section of any JSBSim file, its
functions evaluated (vectorised) from a mapping of property values, without ``eval``.
"""

from __future__ import annotations

import math
import os
import xml.etree.ElementTree as ET
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import xarray as xr

from .. import data as tsdata
from ..errors import BadInput
from ..tables import lookup
from .daveml.elements import numbers, sub_element
from .grid import RATES

FT_PER_M = 1.0 / 0.3048
FT2_PER_M2 = FT_PER_M**2
LBF_PER_N = 1.0 / 4.4482216152605
PSF_PER_PA = LBF_PER_N / FT2_PER_M2

#: tunnel variable -> JSBSim property a table looks up (degrees, as in the database).
PROPERTIES: dict[str, str] = {
    "alpha": "aero/alpha-deg",
    "beta": "aero/beta-deg",
    "de": "fcs/elevator-pos-deg",
    "da": "fcs/left-aileron-pos-deg",
    "dr": "fcs/rudder-pos-deg",
    "mach": "velocities/mach",
    "d_flap": "fcs/flap-pos-deg",
    "d_speedbrake": "fcs/speedbrake-pos-deg",
    "d_spoiler": "fcs/spoiler-pos-deg",
}
#: non-dimensional rate -> (JSBSim factor l/2V, JSBSim body rate in rad/s).
RATE_PROPERTIES = {
    "p_hat": ("aero/bi2vel", "velocities/p-aero-rad_sec"),
    "q_hat": ("aero/ci2vel", "velocities/q-aero-rad_sec"),
    "r_hat": ("aero/bi2vel", "velocities/r-aero-rad_sec"),
}
BODY_AXES = {"CX": "X", "CY": "Y", "CZ": "Z"}
WIND_AXES = {"CD": "DRAG", "CY": "SIDE", "CL": "LIFT"}
MOMENT_AXES = {
    "Cl": ("ROLL", "metrics/bw-ft"),
    "Cm": ("PITCH", "metrics/cbarw-ft"),
    "Cn": ("YAW", "metrics/bw-ft"),
}
AXIS_COEFFICIENT = {
    "X": "CX",
    "Y": "CY",
    "Z": "CZ",
    "DRAG": "CD",
    "SIDE": "CY",
    "LIFT": "CL",
    "ROLL": "Cl",
    "PITCH": "Cm",
    "YAW": "Cn",
}
AXIS_ORDER = ("DRAG", "SIDE", "LIFT", "X", "Y", "Z", "ROLL", "PITCH", "YAW")


def property_of(name: str, mapping: Mapping[str, str] | None = None) -> str:
    """The JSBSim property a database dimension ``name`` is looked up on."""
    table = {**PROPERTIES, **dict(mapping or {})}
    if name in table:
        return table[name]
    if name.startswith("d_"):
        return f"fcs/{name[2:]}-pos-deg"
    raise BadInput(
        f"jsbsim export: no JSBSim property for dimension {name!r}; give it in properties="
    )


@dataclass(frozen=True)
class _Entry:
    variable: str
    coefficient: str
    rate: str | None
    axis: str


def _entries(db: xr.Dataset) -> list[_Entry]:
    names = set(map(str, db.data_vars))
    body = {"CX", "CZ"} <= names
    force_axes = BODY_AXES if body else WIND_AXES
    out = []
    for name in map(str, db.data_vars):
        coef, rate = name, None
        for r in RATES:
            if name.endswith(f"_{r}"):
                coef, rate = name[: -len(r) - 1], r
        if coef in force_axes:
            axis = force_axes[coef]
        elif coef in MOMENT_AXES:
            axis = MOMENT_AXES[coef][0]
        else:
            continue
        out.append(_Entry(name, coef, rate, axis))
    if not out:
        raise BadInput("jsbsim export: the database has none of CX CY CZ / CD CY CL / Cl Cm Cn")
    return out


def _num(x: float) -> str:
    return repr(float(x))


def _lookup(name: str, properties: Mapping[str, str] | None, angles: str) -> tuple[str, float]:
    """(JSBSim property, breakpoint scale) of a dimension; ``angles="rad"`` looks degree
    inputs up on their ``-rad`` property with breakpoints in radians."""
    prop = property_of(name, properties)
    if angles == "rad" and prop.endswith("-deg"):
        return prop[: -len("-deg")] + "-rad", math.pi / 180.0
    return prop, 1.0


def _table_element(
    parent: ET.Element,
    da: xr.DataArray,
    properties: Mapping[str, str] | None,
    angles: str = "deg",
) -> ET.Element:
    """A JSBSim <table> (or <value>) under ``parent`` for a DataArray on at most three
    dimensions: rows on the first, columns on the second, one tableData per breakPoint of
    the third."""
    da = da.squeeze(drop=True)  # single-breakpoint dimensions are constant in them
    dims = [str(d) for d in da.dims]
    if len(dims) > 3:
        raise BadInput(
            f"jsbsim export: {da.name} has {len(dims)} dimensions ({', '.join(dims)}); JSBSim"
            " tables have at most 3 (select or fix the others first)"
        )
    values = np.asarray(da.values, dtype=float)
    if not np.all(np.isfinite(values)):
        raise BadInput(f"jsbsim export: {da.name} has NaN or inf values")
    if not dims:
        return sub_element(parent, "value", _num(values))
    for d in dims:
        bp = np.asarray(da[d].values, dtype=float)
        if bp.size > 1 and np.any(np.diff(bp) <= 0):
            raise BadInput(f"jsbsim export: breakpoints of {d} must be strictly increasing")
    table = sub_element(parent, "table")
    for d, kind in zip(dims, ("row", "column", "table"), strict=False):
        sub_element(table, "independentVar", _lookup(d, properties, angles)[0], lookup=kind)
    bps = [np.asarray(da[d].values, dtype=float) * _lookup(d, properties, angles)[1] for d in dims]

    def rows_text(v2: np.ndarray) -> list[str]:
        out = ["  " + " ".join(_num(c) for c in bps[1])]
        out += [
            _num(r) + " " + " ".join(_num(x) for x in row)
            for r, row in zip(bps[0], v2, strict=True)
        ]
        return out

    def data(lines: list[str], **attrs: str) -> None:
        sub_element(table, "tableData", "\n" + "\n".join(lines) + "\n", **attrs)

    if len(dims) == 1:
        data([f"{_num(r)} {_num(x)}" for r, x in zip(bps[0], values, strict=True)])
    elif len(dims) == 2:
        data(rows_text(values))
    else:
        for k, t in enumerate(bps[2]):
            data(rows_text(values[:, :, k]), breakPoint=_num(t))
    return table


def aerodynamics_element(
    db: xr.Dataset,
    *,
    properties: Mapping[str, str] | None = None,
    prefix: str = "aero/coefficient",
    angles: str = "deg",
) -> ET.Element:
    """The database as a JSBSim ``<aerodynamics>`` element, see the module docstring.

    ``angles``: look angles up in degrees (``aero/alpha-deg``, breakpoints as in the
    database) or radians (``aero/alpha-rad``, breakpoints converted).
    """
    if angles not in ("deg", "rad"):
        raise BadInput(f"jsbsim export: angles {angles!r}, expected deg or rad")
    entries = _entries(db)
    root = ET.Element("aerodynamics")
    prov = ", ".join(
        f"{k}={db.attrs[k]}" for k in ("campaign", "tunnelsid_version", "created") if k in db.attrs
    )
    root.append(ET.Comment(_comment(f" tunnelsid database export ({prov}) ")))
    axes: dict[str, ET.Element] = {}
    for axis in AXIS_ORDER:
        if any(e.axis == axis for e in entries):
            axes[axis] = sub_element(root, "axis", name=axis)
    for e in entries:
        factors = ["aero/qbar-psf", "metrics/Sw-sqft"]
        if e.coefficient in MOMENT_AXES:
            factors.append(MOMENT_AXES[e.coefficient][1])
        if e.rate is not None:
            factors += list(RATE_PROPERTIES[e.rate])
        fn = sub_element(axes[e.axis], "function", name=f"{prefix}/{e.variable}")
        sub_element(fn, "description", str(db[e.variable].attrs.get("long_name", e.variable)))
        product = sub_element(fn, "product")
        for p in factors:
            sub_element(product, "property", p)
        _table_element(product, db[e.variable], properties, angles)
    return root


def jsbsim_aerodynamics_xml(
    db: xr.Dataset,
    *,
    properties: Mapping[str, str] | None = None,
    prefix: str = "aero/coefficient",
    angles: str = "deg",
) -> str:
    """The database's ``<aerodynamics>`` element (:func:`aerodynamics_element`) as XML text."""
    root = aerodynamics_element(db, properties=properties, prefix=prefix, angles=angles)
    return _serialise(root)


def _comment(text: str) -> str:
    """Text a comment can hold (no ``--``, no trailing ``-``)."""
    while "--" in text:
        text = text.replace("--", "- -")
    return text if not text.endswith("-") else text + " "


def _location(parent: ET.Element, xyz: tuple[float, float, float], **attrs: str) -> None:
    """A JSBSim <location> in inches."""
    loc = sub_element(parent, "location", unit="IN", **attrs)
    for tag, v in zip(("x", "y", "z"), xyz, strict=True):
        sub_element(loc, tag, f" {v:g} ")


def _serialise(root: ET.Element) -> str:
    ET.indent(root, space="  ")
    return ET.tostring(root, encoding="unicode") + "\n"


def write_jsbsim_aero(
    db: xr.Dataset,
    path: str | os.PathLike,
    *,
    properties: Mapping[str, str] | None = None,
    angles: str = "deg",
) -> Path:
    """Write the database's ``<aerodynamics>`` as a stand-alone XML file, atomically."""
    xml = jsbsim_aerodynamics_xml(db, properties=properties, angles=angles)
    text = '<?xml version="1.0"?>\n' + xml
    return tsdata.write_text(path, text)


def reference_geometry(db: xr.Dataset, reference: Mapping[str, float] | None = None) -> dict:
    """S (m^2), b (m), c (m) from ``reference`` or the database attrs; BadInput if absent."""
    ref = dict(reference or {})
    keys = {"S": "reference_area_m2", "b": "reference_span_m", "c": "reference_chord_m"}
    for k, a in keys.items():
        if k not in ref and a in db.attrs:
            ref[k] = float(db.attrs[a])
    missing = [k for k in keys if k not in ref]
    if missing:
        raise BadInput(
            f"jsbsim aircraft: reference geometry {missing} unknown (give [reference] S, b, c"
            " in the grid or reference=)"
        )
    return ref


def write_jsbsim_aircraft(
    db: xr.Dataset,
    root: str | os.PathLike,
    name: str = "tunnelsid_model",
    *,
    reference: Mapping[str, float] | None = None,
    properties: Mapping[str, str] | None = None,
    weight_lbs: float = 1000.0,
    angles: str = "deg",
    force: bool = False,
) -> Path:
    """A minimal JSBSim aircraft ``root/aircraft/<name>/<name>.xml`` flying the database.

    Metrics from the reference geometry converted to JSBSim units (S ft^2, b and c ft);
    AERORP at the CG so that aerodynamic moments are those about the moment reference centre;
    no engines; the aerodynamics in ``<name>_aero.xml`` included with ``file=``.
    Returns the folder to give ``jsbsim.FGFDMExec(root)``. ``name`` is a plain name (it
    cannot lead outside ``root``); existing files that are not XML are refused unless
    ``force``.
    """
    from ..outputs import check_output, child_path

    root = Path(root)
    folder = child_path(root / "aircraft", name, "--aircraft")
    for file in (folder / f"{name}_aero.xml", folder / f"{name}.xml"):
        check_output(file, "xml", force=force, what="--aircraft")
    ref = reference_geometry(db, reference)
    write_jsbsim_aero(db, folder / f"{name}_aero.xml", properties=properties, angles=angles)
    S, b, c = ref["S"] * FT2_PER_M2, ref["b"] * FT_PER_M, ref["c"] * FT_PER_M
    fdm = ET.Element("fdm_config", name=name, version="2.0", release="ALPHA")
    header = sub_element(fdm, "fileheader")
    sub_element(header, "author", "tunnelsid")
    sub_element(header, "description", "Minimal aircraft carrying a tunnelsid aerodynamic database")
    metrics = sub_element(fdm, "metrics")
    sub_element(metrics, "wingarea", f" {_num(S)} ", unit="FT2")
    sub_element(metrics, "wingspan", f" {_num(b)} ", unit="FT")
    sub_element(metrics, "chord", f" {_num(c)} ", unit="FT")
    for tag, unit in (("htailarea", "FT2"), ("htailarm", "FT"), ("vtailarea", "FT2")):
        sub_element(metrics, tag, " 0 ", unit=unit)
    sub_element(metrics, "vtailarm", " 0 ", unit="FT")
    for where in ("AERORP", "EYEPOINT", "VRP"):
        _location(metrics, (0, 0, 0), name=where)
    mass = sub_element(fdm, "mass_balance")
    for axis in ("ixx", "iyy", "izz"):
        sub_element(mass, axis, " 100 ", unit="SLUG*FT2")
    sub_element(mass, "emptywt", f" {_num(weight_lbs)} ", unit="LBS")
    _location(mass, (0, 0, 0), name="CG")
    ground = sub_element(fdm, "ground_reactions")
    contact = sub_element(ground, "contact", type="STRUCTURE", name="NOSE")
    _location(contact, (-10, 0, -10))
    sub_element(contact, "static_friction", " 0.8 ")
    sub_element(contact, "dynamic_friction", " 0.5 ")
    sub_element(contact, "spring_coeff", " 10000 ", unit="LBS/FT")
    sub_element(contact, "damping_coeff", " 2000 ", unit="LBS/FT/SEC")
    sub_element(fdm, "propulsion")
    sub_element(fdm, "aerodynamics", file=f"{name}_aero.xml")
    text = '<?xml version="1.0"?>\n' + _serialise(fdm)
    tsdata.write_text(folder / f"{name}.xml", text)
    return root


# --------------------------------------------------------------------------------------
# reading JSBSim aerodynamics
# --------------------------------------------------------------------------------------
_UNARY: dict[str, Callable[[np.ndarray], np.ndarray]] = {
    "abs": np.abs,
    "sqrt": np.sqrt,
    "sin": np.sin,
    "cos": np.cos,
    "tan": np.tan,
    "asin": np.arcsin,
    "acos": np.arccos,
    "atan": np.arctan,
    "exp": np.exp,
    "ln": np.log,
    "log10": np.log10,
    "floor": np.floor,
    "ceil": np.ceil,
    "integer": np.trunc,
    "sign": np.sign,
}
_COMPARE = {
    "lt": np.less,
    "le": np.less_equal,
    "gt": np.greater,
    "ge": np.greater_equal,
    "eq": np.equal,
    "nq": np.not_equal,
}


@dataclass
class JSBSimTable:
    """A JSBSim table: 1 to 3 independent properties, linear interpolation, clamped ends."""

    properties: list[str]
    breakpoints: list[np.ndarray]
    values: np.ndarray  # shape (n_row[, n_col[, n_table]])

    def __call__(self, inputs: list[np.ndarray]) -> np.ndarray:
        """The table at the property values ``inputs`` (the one lookup,
        :func:`tunnelsid.tables.lookup`, held at the ends as JSBSim does)."""
        return lookup(self.breakpoints, self.values, inputs)


def _parse_table(el: ET.Element, where: str) -> JSBSimTable:
    ivars = el.findall("independentVar")
    order = {"row": 0, "column": 1, "table": 2}
    props = [""] * len(ivars)
    for iv in ivars:
        k = order.get(iv.get("lookup", "row"), None)
        if k is None or k >= len(ivars):
            raise BadInput(f"{where}: independentVar lookup {iv.get('lookup')!r} not understood")
        props[k] = (iv.text or "").strip()
    datas = el.findall("tableData")
    if not ivars or not datas:
        raise BadInput(f"{where}: a table needs independentVar and tableData")

    data = f"{where}: tableData"

    def two_d(text: str | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        rows = [numbers(r, data) for r in (text or "").strip().splitlines() if r.strip()]
        if len(rows) < 2 or any(r.size != rows[0].size + 1 for r in rows[1:]):
            raise BadInput(
                f"{data}: a 2-D table is a row of column breakpoints, then rows of a"
                " breakpoint and one value per column"
            )
        body = np.array(rows[1:])
        return body[:, 0], rows[0], body[:, 1:]

    if len(ivars) == 1:
        v = numbers(datas[0].text or "", data)
        if v.size == 0 or v.size % 2:
            raise BadInput(f"{where}: 1-D tableData must hold breakpoint/value pairs")
        v = v.reshape(-1, 2)
        return JSBSimTable(props, [v[:, 0]], v[:, 1])
    if len(ivars) == 2:
        r, c, v = two_d(datas[0].text)
        return JSBSimTable(props, [r, c], v)
    tbps, slabs = [], []
    r = c = None
    for d in datas:
        if d.get("breakPoint") is None:
            raise BadInput(f"{where}: 3-D tableData needs breakPoint attributes")
        bp = numbers(d.get("breakPoint"), f"{data} breakPoint")
        if bp.size != 1:
            raise BadInput(f"{data} breakPoint {d.get('breakPoint')!r}: expected one number")
        tbps.append(float(bp[0]))
        r, c, v = two_d(d.text)
        slabs.append(v)
    return JSBSimTable(props, [r, c, np.array(tbps)], np.stack(slabs, axis=-1))


@dataclass
class JSBSimAero:
    """JSBSim aerodynamics: named functions on axes, evaluable at property values.

    ``evaluate(props)`` gives every function's value and each axis total; properties that
    are neither functions nor declared with a value must be given in ``props``.
    """

    functions: dict[str, ET.Element]
    axes: dict[str, list[str]]
    defaults: dict[str, float] = field(default_factory=dict)
    source: str = "aerodynamics"

    @property
    def inputs(self) -> list[str]:
        """Properties the functions read that they do not define themselves."""
        seen: dict[str, None] = {}
        for el in self.functions.values():
            for node in el.iter():
                if node.tag in ("property", "p", "independentVar"):
                    name = (node.text or "").strip()
                    if name not in self.functions and name not in self.defaults:
                        seen[name] = None
        return list(seen)

    def evaluate(self, props: Mapping[str, Any]) -> dict[str, np.ndarray]:
        cache: dict[str, np.ndarray] = {}
        arrays = {k: np.asarray(v, dtype=float) for k, v in props.items()}

        def prop(name: str) -> np.ndarray:
            name = name.strip()
            if name in cache:
                return cache[name]
            if name in arrays:
                return arrays[name]
            if name in self.functions:
                cache[name] = np.asarray(node(self._body(name)), dtype=float)
                return cache[name]
            if name in self.defaults:
                return np.asarray(self.defaults[name])
            raise BadInput(f"{self.source}: JSBSim property {name!r} has no value")

        def node(el: ET.Element) -> np.ndarray:
            tag = el.tag
            kids = [k for k in el if k.tag != "description"]
            if tag in ("value", "v"):
                return np.asarray(float((el.text or "").strip()))
            if tag in ("property", "p"):
                return prop(el.text or "")
            if tag in ("table", "t"):
                table = self._table(el)
                return table([prop(p) for p in table.properties])
            vals = [node(k) for k in kids]
            if tag == "product":
                return math.prod(vals[1:], start=vals[0])
            if tag == "sum":
                return sum(vals[1:], start=vals[0])
            if tag == "difference":
                return vals[0] - sum(vals[1:], start=np.asarray(0.0))
            if tag == "quotient":
                return vals[0] / vals[1]
            if tag == "pow":
                return np.power(vals[0], vals[1])
            if tag in _UNARY:
                return _UNARY[tag](vals[0])
            if tag == "max":
                return np.maximum.reduce(np.broadcast_arrays(*vals))
            if tag == "min":
                return np.minimum.reduce(np.broadcast_arrays(*vals))
            if tag == "avg":
                return sum(vals[1:], start=vals[0]) / len(vals)
            if tag in _COMPARE:
                return _COMPARE[tag](vals[0], vals[1]).astype(float)
            if tag == "ifthen":
                return np.where(vals[0] != 0, vals[1], vals[2])
            if tag == "function":
                return vals[0]
            raise BadInput(f"{self.source}: JSBSim function element <{tag}> is not supported")

        out: dict[str, np.ndarray] = {}
        for name in self.functions:
            out[name] = prop(name)
        for axis, names in self.axes.items():
            total = sum((out[n] for n in names), start=np.asarray(0.0))
            out[axis] = np.asarray(total, dtype=float)
        return out

    def _body(self, name: str) -> ET.Element:
        el = self.functions[name]
        kids = [k for k in el if k.tag != "description"]
        if len(kids) != 1:
            raise BadInput(f"{self.source}: function {name!r} must hold exactly one element")
        return kids[0]

    def _table(self, el: ET.Element) -> JSBSimTable:
        key = id(el)
        cache = self.__dict__.setdefault("_tables", {})
        if key not in cache:
            cache[key] = _parse_table(el, f"{self.source}: table")
        return cache[key]

    def coefficients(
        self, state: Mapping[str, Any], properties: Mapping[str, str] | None = None
    ) -> dict[str, np.ndarray]:
        """Coefficients per axis (CX.. or CD CY CL, Cl Cm Cn) at tunnel-named ``state``.

        Evaluates with qbar-psf = Sw-sqft = bw-ft = cbarw-ft = 1, so each axis total is its
        coefficient (the JSBSim standard build-up coefficient x qbar x S (x b | c)); a rate
        term's l/2V x rate is the tunnel's non-dimensional rate (p_hat, q_hat, r_hat).
        """
        props: dict[str, Any] = {
            "aero/qbar-psf": 1.0,
            "metrics/Sw-sqft": 1.0,
            "metrics/bw-ft": 1.0,
            "metrics/cbarw-ft": 1.0,
            "aero/bi2vel": 1.0,
            "aero/ci2vel": 1.0,
        }
        for rate, (_, p) in RATE_PROPERTIES.items():
            props[p] = np.asarray(state.get(rate, 0.0), dtype=float)
        for name, value in state.items():
            if name in RATE_PROPERTIES:
                continue
            try:
                p = property_of(name, properties)
            except BadInput:
                continue
            props[p] = np.asarray(value, dtype=float)
            if p.endswith("-deg"):
                props[p[: -len("-deg")] + "-rad"] = np.radians(np.asarray(value, dtype=float))
        values = self.evaluate(props)
        return {AXIS_COEFFICIENT[a]: values[a] for a in self.axes if a in AXIS_COEFFICIENT}


def read_jsbsim_aero(path: str | os.PathLike) -> JSBSimAero:
    """Read the ``<aerodynamics>`` of a JSBSim aircraft file (or a stand-alone aero file).

    Follows ``<aerodynamics file="...">`` relative to the file. Functions on axes and
    top-level helper functions are kept as element trees and evaluated on demand.
    """
    path = Path(path)
    if not path.exists():
        raise BadInput(f"jsbsim aerodynamics {path}: no such file")
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as exc:
        raise BadInput(f"jsbsim aerodynamics {path}: not well-formed XML ({exc})") from None
    aero = root if root.tag == "aerodynamics" else root.find("aerodynamics")
    if aero is None:
        raise BadInput(f"jsbsim aerodynamics {path}: no <aerodynamics> element")
    if aero.get("file"):
        return read_jsbsim_aero(path.parent / aero.get("file"))
    functions: dict[str, ET.Element] = {}
    axes: dict[str, list[str]] = {}
    defaults: dict[str, float] = {}
    for el in aero:
        if el.tag == "property":
            if el.get("value") is not None:
                defaults[(el.text or "").strip()] = float(el.get("value"))
        elif el.tag == "function":
            functions[_fname(el, path)] = el
        elif el.tag == "axis":
            axis = (el.get("name") or "").upper()
            if not axis:
                raise BadInput(f"jsbsim aerodynamics {path}: an <axis> without a name")
            for k, f in enumerate(el.findall("function")):
                name = f.get("name") or f"{axis.lower()}-function-{k}"
                functions[name] = f
                axes.setdefault(axis, []).append(name)
    if not axes:
        raise BadInput(f"jsbsim aerodynamics {path}: no <axis> with functions")
    return JSBSimAero(functions, axes, defaults, f"jsbsim aerodynamics {path.name}")


def _fname(el: ET.Element, path: Path) -> str:
    name = el.get("name")
    if not name:
        raise BadInput(f"jsbsim aerodynamics {path}: a top-level <function> without a name")
    return name
