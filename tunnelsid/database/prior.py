"""Imported databases as priors: a table C_table(state) that new tunnel data updates.

:func:`load_prior` reads a database (tunnelsid netCDF/zarr, DAVE-ML or JSBSim aerodynamics)
into a :class:`TablePrior`, a callable ``prior(state) -> {coefficient: array}`` in tunnel
names and units. :func:`fit_increment` models what the tunnel sees beyond the table,

    C(x) = C_table(x) + sum_j theta_j term_j(x),   theta by least squares on z - C_table(x),

so that a handful of new points corrects a trusted database where it is wrong while the
table carries the rest. The table is taken as exact: the increment's intervals are the
model's intervals.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .. import data as tsdata
from ..errors import BadInput
from ..terms import Term, column_getter
from .grid import RATES


@dataclass
class TablePrior:
    """A tabulated database as a function of tunnel-named inputs.

    ``kind``: netcdf | daveml | jsbsim. ``mapping`` renames tunnel names to the file's
    input/output names (DAVE-ML varIDs or names; JSBSim properties for inputs).
    """

    kind: str
    path: str
    mapping: dict[str, str] = field(default_factory=dict)
    fixed: dict[str, float] = field(default_factory=dict)
    _impl: Any = field(default=None, repr=False)

    @property
    def responses(self) -> list[str]:
        return list(self._impl.responses)

    @property
    def inputs(self) -> list[str]:
        """Tunnel-named inputs the tables read."""
        return list(self._impl.inputs)

    def __call__(self, state: Any) -> dict[str, np.ndarray]:
        return self._impl(state)

    def to_json(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "path": self.path,
            "mapping": dict(self.mapping),
            "fixed": dict(self.fixed),
        }


class _NetcdfTables:
    def __init__(self, path: str):
        from .exports import open_database

        self.db = open_database(path).load()
        from .jsbsim import MOMENT_AXES

        known = set(tsdata.COEFFICIENT_COLUMNS) | set(MOMENT_AXES)
        self.responses = [str(v) for v in self.db.data_vars if str(v) in known]
        if not self.responses:
            raise BadInput(f"prior {path}: no coefficient variable (CL, CD, ..., Cn) in it")
        self.derivatives = {
            r: [(rate, f"{r}_{rate}") for rate in RATES if f"{r}_{rate}" in self.db]
            for r in self.responses
        }
        self.inputs = list(
            dict.fromkeys(str(d) for r in self.responses for d in self.db[r].squeeze().dims)
        )

    def __call__(self, state: Any) -> dict[str, np.ndarray]:
        from .exports import interpolate

        get = column_getter(state)
        dims = {d: get(d) for d in self.inputs}
        names = self.responses + [v for r in self.responses for _, v in self.derivatives[r]]
        values = interpolate(self.db, dims, names)
        out = {}
        for r in self.responses:
            y = np.asarray(values[r], dtype=float)
            for rate, name in self.derivatives[r]:
                try:
                    y = y + values[name] * get(rate)
                except BadInput:
                    pass  # no rate in the state: zero rate
            out[r] = y
        return out


#: DAVE-ML / AIAA S-119 standard names (and common varIDs) -> tunnel names.
DAVEML_NAMES = {
    "angleOfAttack": "alpha",
    "angleOfSideslip": "beta",
    "elevatorDeflection": "de",
    "aileronDeflection": "da",
    "rudderDeflection": "dr",
    "el": "de",
    "ail": "da",
    "rdr": "dr",
    "mach": "mach",
    "machNumber": "mach",
    "aeroBodyForceCoefficient_X": "CX",
    "aeroBodyForceCoefficient_Y": "CY",
    "aeroBodyForceCoefficient_Z": "CZ",
    "aeroBodyMomentCoefficient_Roll": "Cl",
    "aeroBodyMomentCoefficient_Pitch": "Cm",
    "aeroBodyMomentCoefficient_Yaw": "Cn",
    "aeroStabilityForceCoefficient_Lift": "CL",
    "aeroStabilityForceCoefficient_Drag": "CD",
}
_RAD = {"rad", "radian", "radians"}


class _DavemlTables:
    """A DAVE-ML model in tunnel names: ``mapping`` tunnel name -> file varID or name, else
    the standard names in :data:`DAVEML_NAMES`, else the file's own names; ``fixed`` gives
    file inputs the tunnel data does not have (e.g. true airspeed, zero body rates)."""

    def __init__(self, path: str, mapping: Mapping[str, str], fixed: Mapping[str, float]):
        from .daveml import read_daveml

        self.model = read_daveml(path)
        m = self.model
        by_id = {m.resolve(f): t for t, f in dict(mapping).items()}

        def tunnel(var_id: str) -> str:
            v = m.variables[var_id]
            return (
                by_id.get(var_id)
                or DAVEML_NAMES.get(v.name)
                or DAVEML_NAMES.get(var_id)
                or (var_id if tsdata.units_of(var_id) else v.name)
            )

        self.fixed = {m.resolve(k): float(v) for k, v in dict(fixed).items()}
        self.out_ids = {tunnel(o): o for o in m.outputs}
        self.responses = list(self.out_ids)
        self.in_ids = {tunnel(i): i for i in m.inputs if i not in self.fixed}
        self.inputs = list(self.in_ids)
        self.scale = {}
        for t, i in self.in_ids.items():
            units = (m.variables[i].units or "").strip().lower()
            degrees = tsdata.units_of(t) == "degree"
            self.scale[t] = np.pi / 180.0 if degrees and units in _RAD else 1.0

    def __call__(self, state: Any) -> dict[str, np.ndarray]:
        get = column_getter(state)
        given: dict[str, Any] = dict(self.fixed)
        for t, var_id in self.in_ids.items():
            try:
                given[var_id] = get(t) * self.scale[t]
            except BadInput:
                if self.model.variables[var_id].initial is None:
                    raise BadInput(
                        f"prior {self.model.source}: input {var_id!r} needs a {t!r} column"
                        " or a fixed value"
                    ) from None
        values = self.model.evaluate(given, outputs=list(self.out_ids.values()))
        return {t: np.asarray(values[i], dtype=float) for t, i in self.out_ids.items()}


class _JsbsimTables:
    def __init__(self, path: str, mapping: Mapping[str, str]):
        from .jsbsim import PROPERTIES, RATE_PROPERTIES, read_jsbsim_aero

        self.aero = read_jsbsim_aero(path)
        self.mapping = dict(mapping)
        props = {**PROPERTIES, **self.mapping}
        reverse = {v: k for k, v in props.items()}
        reverse.update({v[:-4] + "-rad": k for k, v in props.items() if v.endswith("-deg")})
        reverse.update({p: r for r, (_, p) in RATE_PROPERTIES.items()})
        skip = {
            "aero/qbar-psf",
            "metrics/Sw-sqft",
            "metrics/bw-ft",
            "metrics/cbarw-ft",
            "aero/bi2vel",
            "aero/ci2vel",
        }
        self.inputs = []
        for p in self.aero.inputs:
            if p in skip:
                continue
            if p not in reverse:
                raise BadInput(
                    f"prior {path}: JSBSim property {p!r} has no tunnel name (give mapping=)"
                )
            self.inputs.append(reverse[p])
        self.inputs = list(dict.fromkeys(self.inputs))
        from .jsbsim import AXIS_COEFFICIENT

        self.responses = [AXIS_COEFFICIENT[a] for a in self.aero.axes if a in AXIS_COEFFICIENT]

    def __call__(self, state: Any) -> dict[str, np.ndarray]:
        get = column_getter(state)
        values = {}
        for name in self.inputs:
            try:
                values[name] = get(name)
            except BadInput:
                if name not in RATES:
                    raise
        return self.aero.coefficients(values, self.mapping)


def load_prior(
    source: str | os.PathLike,
    *,
    kind: str | None = None,
    mapping: Mapping[str, str] | None = None,
    fixed: Mapping[str, float] | None = None,
) -> TablePrior:
    """A :class:`TablePrior` from a .nc/.zarr database, a .dml DAVE-ML file or a JSBSim .xml.

    ``mapping``: tunnel name -> the file's name (DAVE-ML varID/name, JSBSim property).
    ``fixed``: values of DAVE-ML inputs the data lacks (file names), e.g. ``{"vt": 500}``.
    """
    path = Path(source)
    if not path.exists():
        raise BadInput(f"prior {path}: no such file")
    if kind is None:
        kind = {".nc": "netcdf", ".zarr": "netcdf", ".dml": "daveml", ".xml": "jsbsim"}.get(
            path.suffix.lower()
        )
    if kind == "netcdf":
        impl: Any = _NetcdfTables(str(path))
    elif kind == "daveml":
        impl = _DavemlTables(str(path), mapping or {}, fixed or {})
    elif kind == "jsbsim":
        impl = _JsbsimTables(str(path), mapping or {})
    else:
        raise BadInput(f"prior {path}: kind {kind!r}, expected netcdf, daveml or jsbsim")
    return TablePrior(kind, str(path), dict(mapping or {}), dict(fixed or {}), impl)


@dataclass
class IncrementModel:
    """C = C_table + increment model; predict/interval like a :class:`~tunnelsid.model.Model`."""

    response: str
    prior: TablePrior
    increment: Any  # tunnelsid.model.Model fitted on z - C_table

    @property
    def terms(self) -> list[Term]:
        return list(self.increment.terms)

    @property
    def variables(self) -> list[str]:
        return list(dict.fromkeys(self.prior.inputs + list(self.increment.variables)))

    @property
    def ranges(self) -> dict[str, list[float]]:
        return dict(self.increment.ranges)

    def table(self, data: Any) -> np.ndarray:
        values = self.prior(_columns(data))
        if self.response not in values:
            raise BadInput(f"prior {self.prior.path}: has no {self.response}")
        return np.asarray(values[self.response], dtype=float).reshape(-1)

    def predict(self, data: Any) -> np.ndarray:
        return self.table(data) + self.increment.predict(data)

    def interval(
        self, data: Any, level: float = 0.95, kind: str = "prediction"
    ) -> tuple[np.ndarray, np.ndarray]:
        base = self.table(data)
        lo, hi = self.increment.interval(data, level, kind)
        return base + lo, base + hi

    def to_json(self) -> dict[str, Any]:
        return {
            "kind": "increment",
            "response": self.response,
            "prior": self.prior.to_json(),
            "increment": self.increment.to_json(),
        }

    @classmethod
    def from_json(cls, obj: Mapping[str, Any]) -> IncrementModel:
        from ..model import Model

        try:
            p = obj["prior"]
            prior = load_prior(
                p["path"], kind=p.get("kind"), mapping=p.get("mapping"), fixed=p.get("fixed")
            )
            return cls(str(obj["response"]), prior, Model.from_json(dict(obj["increment"])))
        except KeyError as exc:
            raise BadInput(f"increment model: missing key {exc.args[0]!r}") from None

    def save(self, path: str | os.PathLike) -> Path:
        import json

        return tsdata.write_text(path, json.dumps(self.to_json(), indent=2) + "\n")


def _columns(data: Any) -> Any:
    if isinstance(data, (str, os.PathLike)):
        return tsdata.load(data)
    return data


def fit_increment(
    data: Any,
    prior: TablePrior | str | os.PathLike,
    response: str,
    terms: Sequence[str | Term] | str,
    **options: Any,
) -> IncrementModel:
    """Fit ``response - C_table`` on ``terms`` by least squares (tunnelsid.model.fit_terms)."""
    from ..model import fit_terms

    if not isinstance(prior, TablePrior):
        prior = load_prior(prior)
    frame = tsdata.to_frame(_columns(data)).copy()
    if response not in frame.columns:
        raise BadInput(f"data has no column {response!r}")
    values = prior(frame)
    if response not in values:
        raise BadInput(f"prior {prior.path}: has no {response} (it has {prior.responses})")
    frame[response] = frame[response].to_numpy(dtype=float) - values[response]
    model = fit_terms(frame, response, terms, method="least squares on data minus table", **options)
    model.info["prior"] = prior.to_json()
    return IncrementModel(response, prior, model)
