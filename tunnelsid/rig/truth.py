"""Aerodynamic truths for the simulated tunnel: what the model in the test section really does.

    truth = load_truth({"kind": "f16"})
    C = truth({"alpha": np.linspace(-4, 20, 7), "de": -5.0})   # CX CY CZ Cl Cm Cn arrays
    truth.describe()                                            # kind, inputs and ranges

A truth is a callable ``truth(state) -> dict`` of body-axis CX, CY, CZ, Cl, Cm, Cn at the
moment reference centre, one array per coefficient in the broadcast shape of the state's
arrays. ``state`` maps CONVENTIONS names to floats or arrays; missing inputs default to 0
(``V`` to :data:`NOMINAL_V`). Rates are taken as ``p_hat``/``q_hat``/``r_hat``; where only
the dimensional ``p``/``q``/``r`` (deg/s) are given, they are made non-dimensional with the
truth's reference span and chord and ``V`` (m/s).

Kinds (``spec["kind"]``, default "f16"):
- ``f16``: the F-16 of NASA TP-1538 (tunnelsid.rig.f16, packaged tables).
- ``gtm``: the NASA GTM T-2 (tunnelsid.rig.gtm, packaged tables; stall near alpha 14-16).
- ``daveml``: any DAVE-ML file, ``path`` (relative paths against ``base_dir`` when given),
  optional ``inputs`` {file varID: our name} and ``outputs`` {file varID: our name}; names
  not given are guessed from common spellings (alpha/angleOfAttack, el/elevator -> de, ...).
  Angles, rates and airspeed convert by the file's units (deg/rad, deg_s/rad_s, m_s/ft_s/kt).
- ``python``: ``function = "package.module:function"`` (imported, never evaluated), called
  with the state; it returns the body coefficients, or CL/CD/CY which are converted.
- ``database``: ``path`` to an xarray database (netCDF) of CX..Cn or CL/CD/CY + Cl/Cm/Cn on
  grid dimensions named like the state variables; interpolated linearly, held at the ends.
Optional for every kind: ``reference`` {"b": m, "c": m} for the rate conversion.
"""

from __future__ import annotations

import importlib
import os
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from ..data import BODY_COEFFICIENTS
from ..errors import BadInput
from ..tables import lookup

#: Airspeed assumed when the state has none (m/s), for models that need one.
NOMINAL_V = 30.0
STATE_UNITS = {
    "alpha": "deg",
    "beta": "deg",
    "de": "deg",
    "da": "deg",
    "dr": "deg",
    "p_hat": "1",
    "q_hat": "1",
    "r_hat": "1",
    "p": "deg/s",
    "q": "deg/s",
    "r": "deg/s",
    "alpha_dot": "deg/s",
    "V": "m/s",
    "mach": "1",
    "qbar": "Pa",
}
_RATES = (("p_hat", "p", "b"), ("q_hat", "q", "c"), ("r_hat", "r", "b"))


def wind_to_body(
    CL: Any, CD: Any, CY: Any, alpha: Any, beta: Any
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Body CX, CY, CZ from wind-axis lift, drag and side force (angles in deg).

    The inverse of ``tunnelsid.reduce.steps.wind_axes``: with wind-axis force
    (-D, Y_w, -L), body force = T (-D, Y_w, -L) where T's columns are the wind axes in body
    axes, the first being (cos a cos b, sin b, sin a cos b)."""
    a = np.radians(np.asarray(alpha, dtype=float))
    b = np.radians(np.asarray(beta, dtype=float))
    CL, CD, CY = (np.asarray(x, dtype=float) for x in (CL, CD, CY))
    ca, sa, cb, sb = np.cos(a), np.sin(a), np.cos(b), np.sin(b)
    CX = -CD * ca * cb - CY * ca * sb + CL * sa
    CYb = -CD * sb + CY * cb
    CZ = -CD * sa * cb - CY * sa * sb - CL * ca
    return CX, CYb, CZ


class Truth:
    """Base of the truths: state handling, defaults, rate conversion, describe()."""

    kind = "truth"
    #: The state variables this truth reads (after rate conversion).
    inputs: tuple[str, ...] = ()

    def __init__(self, *, reference: Mapping[str, float] | None = None, source: str = ""):
        self.reference = dict(reference or {})
        self.source = source

    def _evaluate(self, x: dict[str, np.ndarray], state: Mapping[str, Any]) -> Mapping[str, Any]:
        """The coefficients at ``x`` (the inputs, broadcast float arrays); ``state`` is the
        caller's mapping, for truths that read more than their inputs."""
        raise NotImplementedError

    def ranges(self) -> dict[str, tuple[float, float]]:
        return {}

    def _state(self, state: Mapping[str, Any]) -> dict[str, np.ndarray]:
        if not isinstance(state, Mapping):
            raise BadInput(
                f"truth state: expected a mapping of names to arrays, got {type(state).__name__}"
            )
        reads = self._reads()
        given = {}
        for k, v in state.items():
            if k in reads:
                try:
                    given[k] = np.asarray(v, dtype=float)
                except (TypeError, ValueError):
                    raise BadInput(f"truth state: {k!r} is not numeric") from None
        try:
            shape = np.broadcast_shapes(*(v.shape for v in given.values()))
        except ValueError:
            shapes = {k: v.shape for k, v in given.items()}
            raise BadInput(f"truth state: arrays of shapes {shapes} do not broadcast") from None
        x: dict[str, np.ndarray] = {}
        for hat, dim, length in _RATES:
            if hat in self.inputs and hat not in given and dim in given:
                V = given.get("V", np.asarray(NOMINAL_V))
                L = self.reference.get(length)
                if L is None:
                    raise BadInput(
                        f"truth {self.kind}: {dim} given without {hat}, and no reference {length!r}"
                    )
                with np.errstate(divide="ignore", invalid="ignore"):
                    given[hat] = np.where(V > 0, np.radians(given[dim]) * L / (2.0 * V), 0.0)
        for name in self.inputs:
            default = NOMINAL_V if name == "V" else 0.0
            x[name] = np.broadcast_to(given.get(name, np.asarray(default)), shape).astype(float)
        return x

    def _reads(self) -> set[str]:
        extra = {"V"} | {dim for hat, dim, _ in _RATES if hat in self.inputs}
        return set(self.inputs) | extra

    def __call__(self, state: Mapping[str, Any]) -> dict[str, np.ndarray]:
        x = self._state(state)
        shape = next(iter(x.values())).shape if x else ()
        out = _body(self._evaluate(x, state), x, f"truth {self.kind}")
        return {
            k: np.broadcast_to(np.asarray(out[k], dtype=float), shape).copy()
            for k in BODY_COEFFICIENTS
        }

    def describe(self) -> dict[str, Any]:
        """Kind, source and the inputs read, each with units, default and valid range
        (the span of the data; beyond it tables hold their end values)."""
        ranges = self.ranges()
        return {
            "kind": self.kind,
            "source": self.source,
            "outputs": list(BODY_COEFFICIENTS),
            "inputs": {
                name: {
                    "units": STATE_UNITS.get(name, "deg" if name.startswith("d_") else ""),
                    "default": NOMINAL_V if name == "V" else 0.0,
                    "range": [float(v) for v in ranges[name]] if name in ranges else None,
                }
                for name in self.inputs
            },
            "reference": dict(self.reference),
        }


def _body(out: Mapping[str, Any], x: Mapping[str, np.ndarray], where: str) -> dict[str, Any]:
    """Body coefficients from a model's outputs: as they are, or from CL/CD/CY."""
    out = dict(out)
    if not all(k in out for k in ("CX", "CZ")):
        if not all(k in out for k in ("CL", "CD")):
            raise BadInput(f"{where}: gives neither CX/CZ nor CL/CD (got {sorted(out)})")
        zero = np.zeros(())
        CX, CY, CZ = wind_to_body(
            out["CL"], out["CD"], out.get("CY", zero), x.get("alpha", zero), x.get("beta", zero)
        )
        out.update(CX=CX, CY=CY, CZ=CZ)
    for k in BODY_COEFFICIENTS:
        out.setdefault(k, 0.0)
    return out


_AIRCRAFT_INPUTS = ("alpha", "beta", "de", "da", "dr", "p_hat", "q_hat", "r_hat")


class F16Truth(Truth):
    kind = "f16"
    inputs = _AIRCRAFT_INPUTS

    def __init__(self, **kw: Any):
        from . import f16

        self._f16 = f16
        tables = f16.load_tables()
        kw.setdefault("reference", {"b": tables.span_m, "c": tables.chord_m})
        super().__init__(source="NASA F16_aero.dml (packaged tables)", **kw)
        # da and dr enter linearly (no table): their ranges are the F-16's travel limits
        # (Stevens & Lewis), not the data's.
        self._ranges = {**tables.ranges(), "da": (-21.5, 21.5), "dr": (-30.0, 30.0)}

    def _evaluate(self, x, state):
        return self._f16.coefficients(**x)

    def ranges(self):
        return dict(self._ranges)


class GTMTruth(Truth):
    kind = "gtm"
    inputs = _AIRCRAFT_INPUTS

    def __init__(self, **kw: Any):
        from . import gtm

        self._gtm = gtm
        kw.setdefault("reference", {"b": gtm.GEOMETRY["b"], "c": gtm.GEOMETRY["c"]})
        super().__init__(source="NASA GTM T-2 aero database (packaged tables)", **kw)
        self._ranges = gtm.ranges()

    def _evaluate(self, x, state):
        return self._gtm.coefficients(**x)

    def ranges(self):
        return dict(self._ranges)


# --- DAVE-ML -------------------------------------------------------------------------------

#: Common DAVE-ML names (lower case varID or name) -> ours.
_GUESS_INPUTS = {
    "alpha": "alpha",
    "angleofattack": "alpha",
    "alpha_deg": "alpha",
    "aoa": "alpha",
    "beta": "beta",
    "angleofsideslip": "beta",
    "beta_deg": "beta",
    "el": "de",
    "de": "de",
    "dele": "de",
    "elev": "de",
    "elevator": "de",
    "elevatordeflection": "de",
    "delta_e": "de",
    "ail": "da",
    "da": "da",
    "dail": "da",
    "aileron": "da",
    "ailerondeflection": "da",
    "delta_a": "da",
    "rdr": "dr",
    "dr": "dr",
    "rud": "dr",
    "rudder": "dr",
    "rudderdeflection": "dr",
    "delta_r": "dr",
    "p": "p",
    "bodyangularrate_roll": "p",
    "q": "q",
    "bodyangularrate_pitch": "q",
    "r": "r",
    "bodyangularrate_yaw": "r",
    "phat": "p_hat",
    "p_hat": "p_hat",
    "qhat": "q_hat",
    "q_hat": "q_hat",
    "rhat": "r_hat",
    "r_hat": "r_hat",
    "vt": "V",
    "v": "V",
    "vtas": "V",
    "trueairspeed": "V",
    "airspeed": "V",
    "mach": "mach",
    "machnumber": "mach",
    "qbar": "qbar",
    "dynamicpressure": "qbar",
    "alphadot": "alpha_dot",
    "alpha_dot": "alpha_dot",
}
_GUESS_OUTPUTS = {
    "cx": "CX",
    "aerobodyforcecoefficient_x": "CX",
    "cy": "CY",
    "aerobodyforcecoefficient_y": "CY",
    "cz": "CZ",
    "aerobodyforcecoefficient_z": "CZ",
    "cl": "Cl",
    "aerobodymomentcoefficient_roll": "Cl",
    "croll": "Cl",
    "cm": "Cm",
    "aerobodymomentcoefficient_pitch": "Cm",
    "cn": "Cn",
    "aerobodymomentcoefficient_yaw": "Cn",
    "clift": "CL",
    "aeroliftcoefficient": "CL",
    "cd": "CD",
    "aerodragcoefficient": "CD",
}


def _guess_output(var_id: str, name: str) -> str | None:
    """Our coefficient for a file's output: its exact name first (CL is lift, Cl roll),
    then common spellings in any case (the NASA files' cx ... cn are body axes)."""
    for key in (var_id, name):
        if key in BODY_COEFFICIENTS + ("CL", "CD"):
            return key
    return _GUESS_OUTPUTS.get(var_id.lower()) or _GUESS_OUTPUTS.get(name.lower())


_LENGTH_NAMES = {
    "b": ("bspan", "referencewingspan", "bref", "span"),
    "c": ("cbar", "referencewingchord", "cref", "chord", "mac"),
}
_FT = 0.3048


def _unit_factor(ours: str, units: str, where: str) -> float:
    """Multiply a value in our units by this to get it in the file's ``units``."""
    u = units.strip().lower().replace("/", "_")
    ours_units = STATE_UNITS.get(ours, "deg" if ours.startswith("d_") else "1")
    if ours_units == "deg":
        return {"deg": 1.0, "rad": np.pi / 180.0}.get(u, 1.0)
    if ours_units == "deg/s":
        return {"deg_s": 1.0, "rad_s": np.pi / 180.0}.get(u, 1.0)
    if ours_units == "Pa":
        factors = {"pa": 1.0, "n_m2": 1.0, "psf": 1.0 / 47.880259, "lbf_ft2": 1.0 / 47.880259}
        if u not in factors:
            raise BadInput(f"{where}: dynamic pressure in units {units!r} is not understood")
        return factors[u]
    if ours_units == "m/s":
        factors = {"m_s": 1.0, "ft_s": 1.0 / _FT, "kt": 1.0 / 0.514444, "kts": 1.0 / 0.514444}
        if u not in factors:
            raise BadInput(f"{where}: airspeed in units {units!r} is not understood")
        return factors[u]
    return 1.0


class DaveMLTruth(Truth):
    kind = "daveml"

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        inputs: Mapping[str, str] | None = None,
        outputs: Mapping[str, str] | None = None,
        reference: Mapping[str, float] | None = None,
    ):
        from ..database.daveml import read_daveml

        self.model = read_daveml(path)
        m = self.model
        where = f"truth daveml {path}"
        given_in = {m.resolve(k): v for k, v in (inputs or {}).items()}
        given_out = {m.resolve(k): v for k, v in (outputs or {}).items()}
        self.input_map: dict[str, tuple[str, float]] = {}  # file varID -> (ours, factor)
        for var in m.inputs:
            v = m.variables[var]
            ours = (
                given_in.get(var)
                or _GUESS_INPUTS.get(var.lower())
                or _GUESS_INPUTS.get(v.name.lower())
            )
            if ours is None:
                if v.initial is not None:
                    continue  # the file's own default
                raise BadInput(f"{where}: cannot map input {var!r} ({v.name}); give truth.inputs")
            self.input_map[var] = (ours, _unit_factor(ours, v.units, where))
        self.output_map: dict[str, str] = {}
        for var in m.outputs:
            v = m.variables[var]
            ours = given_out.get(var) or _guess_output(var, v.name)
            if ours in BODY_COEFFICIENTS + ("CL", "CD"):
                self.output_map[var] = ours
        got = set(self.output_map.values())
        if not ({"CX", "CZ"} <= got or {"CL", "CD"} <= got):
            raise BadInput(
                f"{where}: no body (CX, CZ) or wind (CL, CD) outputs recognised; give truth.outputs"
            )
        if reference is None:
            reference = self._reference()
        self.inputs = tuple(dict.fromkeys(ours for ours, _ in self.input_map.values()))
        super().__init__(reference=reference, source=str(path))
        if {"p", "q", "r"} & set(self.inputs) and "V" not in self.inputs:
            self.inputs = self.inputs + ("V",)
        self._ranges = {
            self.input_map[k][0]: tuple(sorted(np.array(r) / self.input_map[k][1]))
            for k, r in m.input_ranges().items()
            if k in self.input_map
        }

    def _reference(self) -> dict[str, float]:
        """Span and chord from the file's constants (in ft or m), for rate conversion."""
        ref = {}
        for key, names in _LENGTH_NAMES.items():
            for var_id, v in self.model.variables.items():
                if v.initial is not None and (var_id.lower() in names or v.name.lower() in names):
                    factor = _FT if v.units.lower() in ("ft", "f") else 1.0
                    ref[key] = v.initial * factor
                    break
        return ref

    def _state(self, state):
        x = super()._state(state)
        # The file wants dimensional rates: from p/q/r when given, else from the hats.
        for hat, dim, length in _RATES:
            if dim in x and dim not in state and hat in state and length in self.reference:
                V = x.get("V", np.asarray(NOMINAL_V))
                rate = np.degrees(
                    np.asarray(state[hat], dtype=float) * 2.0 * V / self.reference[length]
                )
                x[dim] = np.broadcast_to(rate, x[dim].shape).astype(float)
        return x

    def _reads(self) -> set[str]:
        return super()._reads() | {"p_hat", "q_hat", "r_hat"}

    def _evaluate(self, x, state):
        values = {var: x[ours] * factor for var, (ours, factor) in self.input_map.items()}
        res = self.model.evaluate(values, outputs=list(self.output_map))
        return {self.output_map[k]: v for k, v in res.items()}

    def ranges(self):
        return dict(self._ranges)


# --- Python callables and databases --------------------------------------------------------


class PythonTruth(Truth):
    kind = "python"

    def __init__(
        self, function: str, *, inputs: Any = None, reference: Mapping[str, float] | None = None
    ):
        if not isinstance(function, str) or ":" not in function:
            raise BadInput(f"truth.function: expected 'package.module:function', got {function!r}")
        module_name, _, attr = function.partition(":")
        try:
            obj: Any = importlib.import_module(module_name)
            for part in attr.split("."):
                obj = getattr(obj, part)
        except (ImportError, AttributeError) as exc:
            raise BadInput(f"truth.function: cannot import {function!r} ({exc})") from None
        if not callable(obj):
            raise BadInput(f"truth.function: {function!r} is not callable")
        self.function: Callable[[Mapping[str, np.ndarray]], Mapping[str, Any]] = obj
        self.inputs = tuple(inputs or _AIRCRAFT_INPUTS)
        super().__init__(reference=reference, source=function)

    def _evaluate(self, x, state):
        full = {**{k: np.asarray(v, dtype=float) for k, v in state.items()}, **x}
        out = self.function(full)
        if not isinstance(out, Mapping):
            raise BadInput(
                f"truth.function {self.source!r} returned {type(out).__name__}, not a mapping"
            )
        return out


class DatabaseTruth(Truth):
    kind = "database"

    def __init__(self, path: str | os.PathLike, *, reference: Mapping[str, float] | None = None):
        import xarray as xr

        from ..database.daveml import database_coefficients

        path = Path(path)
        if not path.exists():
            raise BadInput(f"truth.path: no such database {path}")
        try:
            with xr.open_dataset(path) as ds:
                db = ds.load()
        except (OSError, ValueError) as exc:
            raise BadInput(
                f"truth.path: {path} is not a readable netCDF database ({exc})"
            ) from None
        names = [n for n in database_coefficients(db) if n in BODY_COEFFICIENTS + ("CL", "CD")]
        have = set(names)
        if not ({"CX", "CZ"} <= have or {"CL", "CD"} <= have):
            raise BadInput(f"truth.path: {path} holds neither CX/CZ nor CL/CD on grid dimensions")
        self.tables: dict[str, tuple[tuple[str, ...], list[np.ndarray], np.ndarray]] = {}
        dims: list[str] = []
        for n in names:
            da = db[n]
            bps = []
            for d in da.dims:
                v = np.asarray(db[d].values, dtype=float)
                if v.size > 1 and np.all(np.diff(v) < 0):
                    da = da.isel({d: slice(None, None, -1)})
                    v = v[::-1]
                elif v.size > 1 and not np.all(np.diff(v) > 0):
                    raise BadInput(f"truth.path: coordinate {d!r} of {path} is not monotonic")
                bps.append(v)
                if d not in dims:
                    dims.append(str(d))
            self.tables[n] = (tuple(map(str, da.dims)), bps, np.asarray(da.values, dtype=float))
        for d in ("alpha", "beta"):
            if "CL" in have and "CX" not in have and d not in dims:
                dims.append(d)  # needed for the wind -> body conversion
        self.inputs = tuple(dims)
        super().__init__(reference=reference, source=str(path))
        self._ranges = {
            d: (float(db[d].values.min()), float(db[d].values.max()))
            for d in dims
            if d in db.coords
        }

    def _evaluate(self, x, state):
        return {
            n: lookup(bps, data, [x[d] for d in axes])
            for n, (axes, bps, data) in self.tables.items()
        }

    def ranges(self):
        return dict(self._ranges)


# --- the entry point -------------------------------------------------------------------


def load_truth(
    spec: Mapping[str, Any] | None = None, *, base_dir: str | os.PathLike | None = None
) -> Truth:
    """A truth from its spec (the rig file's ``[truth]`` table); see the module doc.

    ``base_dir``: where relative ``path`` values are resolved (the rig file's folder); the
    spec may carry it as ``base_dir`` too. Bad specs raise BadInput naming the field."""
    spec = dict(spec or {})
    kind = spec.pop("kind", "f16")
    base = spec.pop("base_dir", None) or base_dir
    reference = spec.pop("reference", None)
    if reference is not None:
        if not isinstance(reference, Mapping) or not all(
            k in ("b", "c", "S") and isinstance(v, (int, float)) and v > 0
            for k, v in reference.items()
        ):
            raise BadInput(
                "truth.reference: expected {b = span m, c = chord m} with positive numbers"
            )
    kw: dict[str, Any] = {"reference": reference} if reference is not None else {}

    def path_field() -> Path:
        p = spec.pop("path", None)
        if not isinstance(p, (str, os.PathLike)) or not str(p):
            raise BadInput(f"truth.path: kind {kind!r} needs a path")
        p = Path(p)
        return p if p.is_absolute() or base is None else Path(base) / p

    if kind == "f16":
        truth: Truth = F16Truth(**kw)
    elif kind == "gtm":
        truth = GTMTruth(**kw)
    elif kind == "daveml":
        path = path_field()
        for field in ("inputs", "outputs"):
            if field in spec and not (
                isinstance(spec[field], Mapping)
                and all(isinstance(v, str) for v in spec[field].values())
            ):
                raise BadInput(f"truth.{field}: expected a table of file name = our name")
        truth = DaveMLTruth(
            path, inputs=spec.pop("inputs", None), outputs=spec.pop("outputs", None), **kw
        )
    elif kind == "python":
        if "function" not in spec:
            raise BadInput(
                "truth.function: kind 'python' needs function = 'package.module:function'"
            )
        truth = PythonTruth(spec.pop("function"), inputs=spec.pop("inputs", None), **kw)
    elif kind == "database":
        truth = DatabaseTruth(path_field(), **kw)
    else:
        raise BadInput(f"truth.kind: {kind!r} (expected f16, gtm, daveml, python or database)")
    if spec:
        raise BadInput(f"truth.{sorted(spec)[0]}: unknown field for kind {kind!r}")
    return truth
