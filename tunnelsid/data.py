"""Point tables and campaign datasets: loading, writing, units, replicate groups.

A point table is one row per tunnel point (CONVENTIONS, "Point tables"), read and written as
CSV or as netCDF (an xarray Dataset with dimension ``point``). Every writer here is atomic:
the file appears complete or not at all.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import json
import os
import re
import tempfile
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import xarray as xr

from .errors import BadInput
from .replicates import (  # the grouping rule's numerics; its constants are read from here
    EXACT_FRACTION,  # noqa: F401
    READBACK_SIGMAS,  # noqa: F401
    REPLICATE_FRACTION,  # noqa: F401
    cell_keys,
    link_cells,
    never_repeats,
    pure_error_from_within,
    setting_cells,
    setting_tolerance,
)
from .validate import read_text

#: name -> (units, long_name), from CONVENTIONS "Variables, names, units".
VARIABLES: dict[str, tuple[str, str]] = {
    "alpha": ("degree", "angle of attack"),
    "beta": ("degree", "sideslip angle (wind from the right positive)"),
    "de": ("degree", "elevator deflection (trailing edge down positive)"),
    "da": ("degree", "aileron deflection"),
    "dr": ("degree", "rudder deflection"),
    "mach": ("1", "Mach number"),
    "qbar": ("Pa", "dynamic pressure"),
    "V": ("m/s", "airspeed"),
    "p_hat": ("1", "non-dimensional roll rate pb/2V"),
    "q_hat": ("1", "non-dimensional pitch rate qc/2V"),
    "r_hat": ("1", "non-dimensional yaw rate rb/2V"),
    "alpha_dot": ("degree/s", "rate of angle of attack"),
    "p": ("degree/s", "body roll rate"),
    "q": ("degree/s", "body pitch rate"),
    "r": ("degree/s", "body yaw rate"),
    "time": ("s", "seconds since the campaign started"),
    "run": ("1", "run id"),
    "point": ("1", "acquisition step id (journal step number) of the point"),
    "matrix_point": ("1", "point id in the test matrix (replicates share it)"),
    "block": ("1", "block id"),
    "replicate": ("1", "replicate index"),
    "sweep": ("1", "approach direction: +1 up, -1 down, 0 none"),
    "CL": ("1", "lift coefficient (wind axes)"),
    "CD": ("1", "drag coefficient (wind axes)"),
    "CY": ("1", "side force coefficient (wind axes)"),
    "CX": ("1", "body-axis axial force coefficient"),
    "CZ": ("1", "body-axis normal force coefficient"),
    "Cl": ("1", "rolling moment coefficient (body axes, at the MRC)"),
    "Cm": ("1", "pitching moment coefficient (body axes, at the MRC)"),
    "Cn": ("1", "yawing moment coefficient (body axes, at the MRC)"),
    "NF": ("N", "balance normal force"),
    "AF": ("N", "balance axial force"),
    "SF": ("N", "balance side force"),
    "RM": ("N*m", "balance rolling moment"),
    "PM": ("N*m", "balance pitching moment"),
    "YM": ("N*m", "balance yawing moment"),
}

#: The aerodynamic coefficient columns a point table may hold: wind-axis CL, CD, CY and
#: body-axis CX, CZ, Cl, Cm, Cn (the responses of models and databases).
COEFFICIENT_COLUMNS = ("CL", "CD", "CY", "CX", "CZ", "Cl", "Cm", "Cn")
#: The body-axis coefficients at the moment reference centre: what an aerodynamic truth
#: returns, what the simulator turns into balance loads (DEVELOPING, "Aerodynamic truth").
BODY_COEFFICIENTS = ("CX", "CY", "CZ", "Cl", "Cm", "Cn")
#: Columns that label points rather than measure them (never regressors by default).
LABELS = ("run", "point", "matrix_point", "block", "replicate", "run_order")
#: Balance loads: measured outputs like the coefficients.
LOADS = ("NF", "AF", "SF", "RM", "PM", "YM")
#: Roles a point-table column can have (attrs["role"] in a campaign dataset).
ROLES = ("factor", "setpoint", "covariate", "category", "label", "response", "spread")
_RESPONSE_RE = re.compile(r"^(C[LDYXZlmnNAC]|CN|CA|CC)(_[A-Za-z0-9_]+)?$")
_ID_LABELS = (
    "point",
    "matrix_point",
    "replicate",
    "check_standard",
    "step",
    "zero_step",
    "tare_step",
    "confirmation",
)
#: The column that marks confirmation points: 1 = held out of every fit (the model is
#: judged on it between the tested points), 0 = a point the models are fitted to.
CONFIRMATION = "confirmation"
_CATEGORIES = ("block", "run", "config", "configuration", "entry", "day")


def variable_role(data: Any, name: str) -> str:
    """What a point-table column is, so that no stage explains one response by another.

    ``attrs["role"]`` when the dataset records it (a campaign dataset does), else by name:
    ``response`` (coefficients in any axes or variant such as ``Cl_s`` or ``CY_body``, balance
    loads, bridge outputs), ``spread`` (``*_std``), ``setpoint`` (``*_set``), ``label`` (point,
    replicate, step ids), ``category`` (block, run, configuration), ``factor`` (the
    conventional factor names and ``d_<name>`` effectors), else ``covariate`` (time,
    temperatures, pressures, the sweep direction, any other recorded variable).
    """
    attrs = getattr(getattr(data, "variables", {}).get(name, None), "attrs", None)
    if attrs and attrs.get("role") in ROLES:
        return str(attrs["role"])
    if name.endswith("_std"):
        return "spread"
    if name.endswith("_set"):
        return "setpoint"
    if name in LOADS or name.startswith("bridge_") or _RESPONSE_RE.match(name):
        return "response"
    if name in _ID_LABELS:
        return "label"
    if name in _CATEGORIES:
        return "category"
    if name in FACTOR_NAMES or name.startswith("d_") or name in ("alpha", "beta"):
        return "factor"
    return "covariate"


#: Long names of the other columns tunnelsid writes (the table above has the conventional ones).
LONG_NAMES: dict[str, str] = {
    "step": "journal step number",
    "zero_step": "journal step of the wind-off zero the point was reduced with",
    "tare_step": "journal step of the tare polar the point was reduced with",
    "run_order": "run order in the test matrix",
    "check_standard": "check-standard flag (1: a repeat of the check-standard point)",
    "T_balance": "balance temperature",
    "T0": "tunnel air temperature",
    "p0": "tunnel air pressure",
    "Cl_s": "rolling moment coefficient (stability axes)",
    "Cn_s": "yawing moment coefficient (stability axes)",
    "CY_body": "side force coefficient (body axes)",
    "d_alpha": "angle of attack correction for lift interference",
    "alpha_uncorrected": "angle of attack before the lift-interference correction",
    "eps_blockage": "blockage factor",
    "qbar_corrected": "dynamic pressure corrected for blockage",
}
#: Old unit spellings (files written before tunnelsid followed CF-1.8) -> UDUNITS spelling.
_UNIT_ALIASES = {
    "-": "1",
    "nd": "1",
    "1/deg": "degree-1",
    "1/degree": "degree-1",
    "per deg": "degree-1",
    "deg_s": "degree/s",
    "deg_s2": "degree/s2",
    "deg/s^2": "degree/s2",
    "rad_s": "rad/s",
}
_DEG = re.compile(r"(?<![A-Za-z])deg(?:rees?)?(?![A-Za-z])")
#: The ``Conventions`` attribute of every netCDF file tunnelsid writes.
CONVENTIONS = "CF-1.8"
#: The matrix point id of a point table; its index (dimension ``point``) is the journal step.
MATRIX_POINT = "matrix_point"
#: Dynamic runs on disk: dimension ``sample`` and the time since each run's start
#: ``elapsed_time`` (s) for the (run, time) layout's dimension and coordinate ``time``.
SAMPLE, ELAPSED_TIME = "sample", "elapsed_time"
ELAPSED_TIME_LONG_NAME = "time since the run's start"


def normalise_units(units: Any) -> Any:
    """The UDUNITS spelling of a units string, as every file tunnelsid writes holds it.

    ``deg`` -> ``degree``, ``1/deg`` -> ``degree-1``, ``deg/s`` -> ``degree/s`` (also
    ``deg_s``, ``degrees``), ``-`` -> ``1``: the old spellings read back. Any other text is
    returned unchanged (stripped); a non-string as is.
    """
    if not isinstance(units, str):
        return units
    u = units.strip()
    u = _UNIT_ALIASES.get(u, u)
    return _DEG.sub("degree", u)


def units_of(name: str) -> str | None:
    """Units of a conventional variable (``d_<name>`` effectors are degree), else None."""
    if name in VARIABLES:
        return VARIABLES[name][0]
    if name.startswith("d_"):
        return "degree"
    return None


def long_name_of(name: str) -> str:
    """A description of a column: the CONVENTIONS meaning, ``<x>_std``, ``<x>_set``,
    ``<x>_lower``/``<x>_upper``, ``bridge_<X>``, ``d_<name>``; else the name itself."""
    if name in VARIABLES:
        return VARIABLES[name][1]
    if name in LONG_NAMES:
        return LONG_NAMES[name]
    for suffix, text in (
        ("_cal_std", "standard uncertainty of {} from the balance calibration"),
        ("_std", "standard deviation over the samples of {}"),
        ("_set", "commanded {}"),
        ("_lower", "lower bound of {}"),
        ("_upper", "upper bound of {}"),
    ):
        if name.endswith(suffix) and len(name) > len(suffix):
            return text.format(long_name_of(name[: -len(suffix)]))
    if name.startswith("bridge_"):
        return f"balance bridge output {name[7:]}"
    if name.startswith("d_"):
        return f"deflection of {name[2:]}"
    return name


def annotate(ds: xr.Dataset) -> xr.Dataset:
    """Units in UDUNITS spelling, and ``units``/``long_name`` on the variables that lack them
    (conventional units only for the conventional names)."""
    for name in list(ds.variables):
        n = str(name)
        attrs = ds.variables[name].attrs
        if "units" in attrs:
            attrs["units"] = normalise_units(attrs["units"])
        else:
            u = units_of(n)
            if u is not None:
                attrs["units"] = u
        attrs.setdefault("long_name", long_name_of(n))
    return ds


def point_layout(ds: xr.Dataset) -> xr.Dataset:
    """A point table whose ``point`` index is unique and increasing (a CF coordinate).

    A campaign table's index is the journal step of each point and the test matrix's point
    id is the ``matrix_point`` variable. Tables written before tunnelsid followed CF-1.8 used
    the matrix id as the index (replicates and check standards repeat it) beside a ``step``
    variable: their ``point`` becomes ``matrix_point`` and ``step`` the index. Any other
    ``point`` column that is not strictly increasing becomes ``matrix_point`` with the row
    number as the index. Rows are never reordered.
    """
    if "point" not in ds.dims or "point" not in ds.variables:
        return ds
    if (
        MATRIX_POINT not in ds.variables
        and "step" in ds.variables
        and ds["step"].dims == ("point",)
        and _increasing(ds["step"].values)
    ):
        out = _matrix_point(ds)
        step = out["step"]
        out = out.drop_vars("step").assign_coords(point=("point", step.values, dict(step.attrs)))
        out["point"].attrs["long_name"] = VARIABLES["point"][1]
        return out
    if _increasing(ds["point"].values):
        return ds
    out = _matrix_point(ds) if MATRIX_POINT not in ds.variables else ds.drop_vars("point")
    n = out.sizes["point"]
    return out.assign_coords(point=("point", np.arange(n), {"long_name": "row number"}))


def dynamic_file_layout(ds: xr.Dataset) -> xr.Dataset:
    """Dynamic runs (dimensions ``(run, time)``, ``time`` s from each run's start) as CF-1.8
    stores them: dimension ``sample``, coordinate ``elapsed_time`` (s).

    CF makes a dimension named ``time`` a time axis (standard_name ``time``, units
    ``<unit> since <epoch>``), but the runs share one axis of time since each run's own
    start; the runs' start dates are the auxiliary coordinate ``run_start(run)``. This is CF's
    orthogonal multidimensional representation without ``featureType`` (CF 9.1: a tunnel run
    has no geolocation, which every discrete sampling geometry requires). Anything else is
    returned as is. :func:`dynamic_layout` reads it back.
    """
    if "run" not in ds.dims or "time" not in ds.dims or "time" not in ds.coords:
        return ds
    out = ds.rename_vars(time=ELAPSED_TIME).swap_dims(time=SAMPLE)  # no index on sample
    out[ELAPSED_TIME].attrs.update(units="s", long_name=ELAPSED_TIME_LONG_NAME)
    return out


def dynamic_layout(ds: xr.Dataset) -> xr.Dataset:
    """Dynamic runs as tunnelsid reads them, ``(run, time)`` with coordinate ``time`` (s from
    each run's start), from the file layout of :func:`dynamic_file_layout`; files written
    before it (already ``(run, time)``) and any other Dataset are returned as they are."""
    if (
        "run" not in ds.dims
        or SAMPLE not in ds.dims
        or ELAPSED_TIME not in ds.variables
        or ds[ELAPSED_TIME].dims != (SAMPLE,)
        or "time" in ds.variables
    ):
        return ds
    out = ds.swap_dims({SAMPLE: ELAPSED_TIME}).rename({ELAPSED_TIME: "time"})
    out["time"].attrs.update(units="s", long_name=ELAPSED_TIME_LONG_NAME)
    return out


def _matrix_point(ds: xr.Dataset) -> xr.Dataset:
    """``point`` (index values) as the ``matrix_point`` data variable; no index left."""
    old = ds["point"]
    out = ds.drop_vars("point")
    attrs = {**old.attrs, "long_name": VARIABLES[MATRIX_POINT][1]}
    out[MATRIX_POINT] = ("point", old.values, attrs)
    return out


def _increasing(values: Any) -> bool:
    x = np.asarray(values)
    return bool(np.issubdtype(x.dtype, np.number) and np.all(np.diff(x.astype(float)) > 0))


def from_frame(df: pd.DataFrame) -> xr.Dataset:
    """A point table DataFrame as a Dataset with dimension ``point`` (see
    :func:`point_layout`)."""
    df = df.reset_index(drop=True)
    ds = xr.Dataset({str(c): ("point", df[c].to_numpy()) for c in df.columns})
    return annotate(point_layout(ds))


def to_frame(data: Any) -> pd.DataFrame:
    """A point table (DataFrame, Dataset with dimension point, or path) as a DataFrame."""
    if isinstance(data, pd.DataFrame):
        return data
    ds = load(data)
    cols = {str(k): v.values for k, v in ds.data_vars.items() if v.dims == ("point",)}
    for k, v in ds.coords.items():
        if v.dims == ("point",):
            cols.setdefault(str(k), v.values)
    return pd.DataFrame(cols)


def load(source: Any, *, what: str = "DATA") -> xr.Dataset:
    """Load a point table or campaign dataset as an xarray Dataset.

    ``source``: a DataFrame, a Dataset (returned as is), a ``.csv`` or ``.nc`` path, or a
    campaign folder (its ``points.nc``). Raises :class:`BadInput` naming the file on failure.
    """
    if isinstance(source, xr.Dataset):
        return source
    if isinstance(source, pd.DataFrame):
        return from_frame(source)
    if not isinstance(source, (str, os.PathLike)):
        raise BadInput(
            f"{what}: expected a path, DataFrame or Dataset, got {type(source).__name__}"
        )
    path = Path(source)
    if path.is_dir():
        for candidate in ("points.nc", "points.csv"):
            if (path / candidate).exists():
                return load(path / candidate, what=what)
        raise BadInput(f"{what}: folder {path} holds no points.nc (is it a campaign folder?)")
    if not path.exists():
        raise BadInput(f"{what}: no such file {path}")
    suffix = path.suffix.lower()
    if suffix == ".csv":
        try:
            _check_csv_header(path, what)
            df = pd.read_csv(path)
        except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
            raise BadInput(f"{what}: {path} is not a readable CSV ({_first_line(exc)})") from None
        if df.empty:
            raise BadInput(f"{what}: {path} has no data rows")
        return from_frame(df)
    if suffix in (".nc", ".netcdf", ".h5"):
        try:
            with xr.open_dataset(path) as ds:
                return annotate(point_layout(dynamic_layout(ds.load())))
        except (OSError, ValueError) as exc:
            raise BadInput(
                f"{what}: {path} is not a readable netCDF file ({_first_line(exc)})"
            ) from None
    raise BadInput(f"{what}: {path} is neither .csv nor .nc")


def _check_csv_header(path: Path, what: str) -> None:
    """BadInput for a header that names a column twice (pandas would rename the second
    copy ``name.1`` and the first would silently be the one used)."""
    import csv

    try:
        with open(path, encoding="utf-8", newline="") as fh:
            header = next(csv.reader(fh), [])
    except csv.Error as exc:
        raise BadInput(f"{what}: {path} is not a readable CSV ({_first_line(exc)})") from None
    seen: set[str] = set()
    for name in (h.strip() for h in header):
        if name in seen:
            raise BadInput(f"{what}: {path}: column {name!r} appears more than once in the header")
        seen.add(name)


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return text[0] if text else type(exc).__name__


def numeric_columns(ds: xr.Dataset, dim: str = "point") -> list[str]:
    """Names of the numeric 1-D variables along ``dim``."""
    out = []
    for name, v in ds.data_vars.items():
        if v.dims == (dim,) and np.issubdtype(v.dtype, np.number):
            out.append(str(name))
    return out


#: Conventional factor names that a test matrix sets (besides ``d_<name>`` effectors).
FACTOR_NAMES = ("alpha", "beta", "de", "da", "dr", "mach", "qbar", "V", "p_hat", "q_hat", "r_hat")


def confirmation_mask(data: Any) -> np.ndarray:
    """True for the rows of a point table that are confirmation points.

    The ``confirmation`` column (1 = held out, 0 = fitted; booleans too) marks them; a table
    without it has none. Any other value is a :class:`BadInput` naming the column.
    """
    df = to_frame(data)
    if CONFIRMATION not in df.columns:
        return np.zeros(len(df), dtype=bool)
    x = pd.to_numeric(df[CONFIRMATION], errors="coerce").to_numpy(dtype=float)
    bad = ~np.isin(x, (0.0, 1.0))
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise BadInput(
            f"column {CONFIRMATION!r} row {i + 1}: {str(df[CONFIRMATION].iloc[i])!r}"
            " (expected 1 for a confirmation point, 0 for a fitted one)"
        )
    return x == 1.0


def split_confirmation(data: Any, confirm: Any = None) -> tuple[Any, pd.DataFrame | None]:
    """The one rule that keeps confirmation points out of every fit: (fit rows, held out).

    ``data``: a point table (DataFrame, Dataset with dimension point, or path); its rows
    marked in the ``confirmation`` column are held out. ``confirm``: a user's own
    confirmation table (any point table; every row of it is held out), added to those.
    Returns the fit rows in the type given (a path is loaded as a Dataset; data without
    confirmation points is returned as is) and the held-out rows as one DataFrame, or None
    when there are none. Time histories (no point dimension) have no confirmation points.
    """
    if isinstance(data, (str, os.PathLike)):
        data = load(data)
    held: list[pd.DataFrame] = []
    fit = data
    if not (isinstance(data, xr.Dataset) and "point" not in data.dims):
        mask = confirmation_mask(data)
        if mask.any():
            if isinstance(data, xr.Dataset):
                fit = data.isel(point=np.flatnonzero(~mask))
                held.append(to_frame(data).loc[mask])
            else:
                frame = to_frame(data)
                fit = frame.loc[~mask].reset_index(drop=True)
                held.append(frame.loc[mask])
    if confirm is not None:
        table = to_frame(load(confirm, what="confirmation table"))
        if table.empty:
            raise BadInput("confirmation table: it has no rows")
        held.append(table.assign(**{CONFIRMATION: 1}))
    if not held:
        return fit, None
    return fit, pd.concat(held, ignore_index=True)


def design_factors(
    data: Any, variables: Sequence[str] = (), factors: Sequence[str] = ()
) -> list[str]:
    """The columns that define replicate groups for a model in ``variables``.

    The one rule (used by the model, the diagnosis and the live model): of ``variables``
    (the variables the model's terms use), every *factor* (role ``factor`` by
    :func:`variable_role`, or with a commanded ``<name>_set`` twin) and every other column
    whose values repeat exactly (fewer distinct values than 80 % of the points: labels,
    blocks, discrete settings); then the sweep direction when the table records one (points
    approached from opposite sides are different conditions: hysteresis is lack of fit, not
    noise) and every other commanded factor (``<name>_set`` twin: points at different
    commanded settings are never replicates). Covariates that never repeat (time, measured
    temperatures) are left out; fits regress them out within the groups instead
    (:func:`pure_error` with ``covariates``). ``factors`` always count (the factors a MOF
    fit searched, whatever their names).
    """
    df = to_frame(data)

    def repeats(v: str) -> bool:
        x = pd.to_numeric(df[v], errors="coerce").to_numpy(dtype=float)
        return bool(x.size) and distinct_values(x).size <= 0.8 * x.size

    return design_factor_rule(
        list(df.columns), variables, factors, lambda v: variable_role(data, v), repeats
    )


def distinct_values(x: np.ndarray) -> np.ndarray:
    """The distinct finite values of a column, to 9 decimals (what "repeats" counts)."""
    x = np.asarray(x, dtype=float)
    return np.unique(np.round(x[np.isfinite(x)], 9))


def design_factor_rule(
    columns: Sequence[str],
    variables: Sequence[str],
    factors: Sequence[str],
    role: Any,
    repeats: Any,
) -> list[str]:
    """:func:`design_factors` on a table's column names, with ``role(name)`` (its
    :func:`variable_role`) and ``repeats(name)`` (fewer distinct values than 80 % of the
    points) asked only of the variables that need them (a streamed fit counts those)."""
    cols = set(columns)
    out: list[str] = [f for f in factors if f in cols]
    for v in dict.fromkeys(variables):
        if v not in cols:
            continue
        if f"{v}_set" in cols or role(v) == "factor" or repeats(v):
            out.append(v)
    extra = ["sweep"] if "sweep" in cols else []
    extra += [c[:-4] for c in columns if isinstance(c, str) and c.endswith("_set")]
    return list(dict.fromkeys(out + [c for c in extra if c in cols]))


def check_tolerance(tolerance: Any, columns: Sequence[str]) -> None:
    """A replicate tolerance is a positive number or a mapping of known columns to them."""
    if isinstance(tolerance, Mapping):  # names of other columns are kept for other models
        unknown = [k for k in tolerance if k not in set(columns)]
        if unknown:
            raise BadInput(f"replicate_tolerance: data has no column {unknown[0]!r}")
    elif tolerance is not None and (not np.isfinite(tolerance) or tolerance <= 0):
        raise BadInput(f"replicate_tolerance {tolerance!r}: must be a positive number")


def grouping_column_name(columns: Sequence[str], f: str) -> str:
    """The column whose values group a factor: its commanded twin ``<f>_set`` when the
    table has one, else the factor itself."""
    return f"{f}_set" if f"{f}_set" in set(columns) else f


def _grouping_column(df: pd.DataFrame, f: str) -> tuple[np.ndarray, bool]:
    """(values, exact) of a grouping factor (:func:`grouping_column_name`,
    :func:`grouping_is_exact`)."""
    name = grouping_column_name(list(df.columns), f)
    if name not in df.columns:
        raise BadInput(f"data has no column {f!r}")
    x = pd.to_numeric(df[name], errors="coerce").to_numpy(dtype=float)
    finite = x[np.isfinite(x)]
    integer = bool(finite.size and np.all(finite == np.round(finite)))
    return x, grouping_is_exact(list(df.columns), f, integer)


def grouping_is_exact(columns: Sequence[str], f: str, integer_valued: bool) -> bool:
    """Whether a grouping factor's values group when equal: commanded values (a
    ``<f>_set`` twin) and integer-valued columns that are no factor (labels, the sweep
    direction, blocks) do; measured factors group within a tolerance."""
    if f"{f}_set" in set(columns):
        return True
    if variable_role(None, f) == "factor":
        return False
    return integer_valued


def parse_tolerance(text: str, what: str = "--replicate-tolerance") -> float | dict[str, float]:
    """A replicate tolerance from user text: ``0.01`` (a fraction of each factor's range) or
    ``alpha=0.1,beta=0.05`` (per factor, in the factor's units)."""
    text = str(text).strip()
    if "=" not in text:
        try:
            value = float(text)
        except ValueError:
            raise BadInput(
                f"{what} {text!r}: expected a fraction of the range (0.01) or NAME=VALUE,..."
            ) from None
        if not np.isfinite(value) or value <= 0:
            raise BadInput(f"{what} {text!r}: must be a positive number")
        return value
    out: dict[str, float] = {}
    for item in text.split(","):
        name, sep, value = item.partition("=")
        try:
            if not sep or not name.strip():
                raise ValueError
            v = float(value)
        except ValueError:
            raise BadInput(f"{what} {item!r}: expected NAME=VALUE, e.g. alpha=0.1") from None
        if not np.isfinite(v) or v <= 0:
            raise BadInput(f"{what} {item!r}: the tolerance must be a positive number")
        out[name.strip()] = v
    return out


def replicate_tolerance(
    data: Any, factors: Sequence[str], tolerance: float | Mapping[str, float] | None = None
) -> dict[str, float]:
    """Per-factor tolerance (in the factor's units) within which points are one setting.

    Commanded (``<factor>_set``) and integer-valued non-factor columns (labels, sweep,
    blocks): ``EXACT_FRACTION`` of the range (equal values). Measured factors:
    ``tolerance[f]`` when ``tolerance`` is a mapping naming ``f``; ``tolerance * range`` when
    it is a number; else ``READBACK_SIGMAS`` times the median readback spread ``<f>_std``
    where the table has it, else ``REPLICATE_FRACTION`` of the factor's range. A factor with
    no spread gets a tolerance of 1e-12.
    """
    df = to_frame(data)
    check_tolerance(tolerance, list(df.columns))
    out: dict[str, float] = {}
    for f in factors:
        x, exact = _grouping_column(df, f)
        finite = x[np.isfinite(x)]
        spread = None
        if f"{f}_std" in df.columns:
            sd = pd.to_numeric(df[f"{f}_std"], errors="coerce").to_numpy(dtype=float)
            sd = sd[np.isfinite(sd)]
            spread = float(np.median(sd)) if sd.size else None
        out[f] = setting_tolerance(
            float(np.ptp(finite)) if finite.size else 0.0,
            exact,
            absolute=tolerance.get(f) if isinstance(tolerance, Mapping) else None,
            fraction=None if isinstance(tolerance, Mapping) else tolerance,
            spread=spread,
        )
    return out


def replicate_groups(
    data: Any,
    factors: Sequence[str],
    tolerance: float | Mapping[str, float] | None = None,
) -> np.ndarray:
    """Integer group labels (0 .. G-1, one per point) of the points at one factor setting.

    Two points are replicates when their values of every factor in ``factors`` lie within
    that factor's tolerance of each other (:func:`replicate_tolerance`; commanded
    ``<factor>_set`` values are used where the table has them). Linear in N: each point is
    hashed to a cell of width one tolerance per factor, and occupied cells that touch (in
    every measured factor the same or the next cell) are merged, so points straddling a cell
    edge still group; groups are these connected cells. Points within a tolerance always
    share a group, points in touching cells may be up to two tolerances apart; a merged
    group spreading over more than two tolerances in a factor (a chain of closely spaced
    settings, as a dense sweep gives) is no replicate group: its points stand alone. When
    some factor never repeats (no two points in the same or touching cells) every point is
    its own group, found from that factor alone. Rows with a non-finite factor value are
    their own group. No factors: one group.
    """
    df = to_frame(data)
    n = len(df)
    if not factors:
        return np.zeros(n, dtype=np.int64)
    tol = replicate_tolerance(df, factors, tolerance)
    singletons = np.arange(n, dtype=np.int64)
    coords, linked = [], []
    finite = np.ones(n, dtype=bool)
    for f in factors:
        x, exact = _grouping_column(df, f)
        finite &= np.isfinite(x)
        coords.append((f, x, exact))
    if n < 2 or finite.sum() < 2:
        return singletons
    cells = np.zeros((int(finite.sum()), len(factors)), dtype=np.int64)
    values = np.zeros(cells.shape)
    for d, (f, x, exact) in enumerate(coords):
        own = x[np.isfinite(x)]
        cells[:, d] = setting_cells(x[finite], float(own.min()), tol[f], exact)
        values[:, d] = x[finite]
        if never_repeats(cells[:, d], exact):  # within its tolerance: all stand alone
            return singletons
        linked.append(not exact)
    key, _ = cell_keys(cells, np.asarray(linked))
    cell_of, uniq = pd.factorize(key)
    first = np.unique(cell_of, return_index=True)[1]
    by_cell = pd.DataFrame(values).groupby(cell_of, sort=True)
    lo, hi = by_cell.min().to_numpy(), by_cell.max().to_numpy()
    tols = np.array([tol[f] for f in factors])
    labels = link_cells(cells[first], np.asarray(linked), tols, lo, hi)[cell_of]
    alone = labels < 0
    labels[alone] = labels.max(initial=0) + 1 + np.arange(int(alone.sum()))
    out = singletons.copy()
    codes, _ = pd.factorize(labels)
    out[np.flatnonzero(finite)] = codes
    out[~finite] = codes.max() + 1 + np.arange(int((~finite).sum()))
    return out


def pure_error(
    y: np.ndarray,
    groups: np.ndarray,
    covariates: np.ndarray | None = None,
    weights: np.ndarray | None = None,
) -> tuple[float, int]:
    """Pure-error sum of squares and its degrees of freedom from replicate groups.

    The one pure-error rule. SS_pe = sum_g sum_i w_i (y_i - ybar_g)^2 with ybar_g the
    (weighted) group mean; df_pe = N - G. ``covariates`` (N x q, e.g. the columns of a
    model's terms in variables that do not define the groups: time, temperature) are
    regressed out within the groups first (Frisch-Waugh: the residual of the demeaned y on
    the demeaned covariates), and df_pe falls by their rank, so a drift does not count as
    noise. ``weights`` (w_i > 0, 1 / relative variance) make it a weighted sum.
    """
    y = np.asarray(y, dtype=float)
    n = y.size
    if n == 0:
        return 0.0, 0
    inv, uniq = pd.factorize(np.asarray(groups))
    w = np.ones(n) if weights is None else np.asarray(weights, dtype=float)
    if w.shape != (n,) or not np.all(w > 0):
        raise BadInput("pure_error: weights must be positive, one per point")
    sw = np.sqrt(w)
    wsum = np.bincount(inv, weights=w)

    def demean(v: np.ndarray) -> np.ndarray:
        means = np.bincount(inv, weights=w * v) / wsum
        return sw * (v - means[inv])

    df = n - uniq.size
    V = demean(y)[:, None]
    norms = np.zeros(0)
    if covariates is not None and np.size(covariates) and df > 0:
        C = np.asarray(covariates, dtype=float).reshape(n, -1)
        V = np.column_stack([V, *(demean(C[:, j]) for j in range(C.shape[1]))])
        norms = np.sqrt(np.sum((sw[:, None] * C) ** 2, axis=0))
    return pure_error_from_within(V.T @ V, norms, df)


def noise_sigma(y: np.ndarray, groups: np.ndarray) -> float | None:
    """Noise standard deviation from replicates, sqrt(SS_pe / df_pe); None without replicates."""
    ss, df = pure_error(y, groups)
    return float(np.sqrt(ss / df)) if df > 0 else None


def point_labels(data: Any, rows: Sequence[int]) -> list[Any]:
    """The table's own label of each row of ``data`` (as given: DataFrame, Dataset or path),
    None where it has none (outlier reports).

    A DataFrame's ``point`` column, else ``step``, else ``matrix_point``. A Dataset's
    ``point`` index (the journal step of a campaign table), unless it is only the row
    number :func:`point_layout` gave a table without one: then ``matrix_point`` (the
    table's own point ids).
    """
    if isinstance(data, pd.DataFrame):
        order = ("point", "step", MATRIX_POINT)
        df = data
    else:
        ds = load(data)
        synthetic = ds["point"].attrs.get("long_name") == "row number" if "point" in ds else True
        order = (MATRIX_POINT, "step") if synthetic else ("point", MATRIX_POINT)
        df = to_frame(ds)
    col = next((c for c in order if c in df.columns), None)
    if col is None:
        return [None] * len(rows)
    values = df[col].to_numpy()
    out = []
    for r in rows:
        v = values[int(r)]
        out.append(v.item() if hasattr(v, "item") else v)
    return out


#: What every stage says when the data has no replicated points.
NO_REPLICATES = "noise unknown: no replicated points; tests use the residual"


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it is renamed onto ``path``.

    On any error the temporary file is removed and ``path`` is untouched; a directory at
    ``path`` is refused (:class:`BadInput`). What writers killed earlier left is removed
    first (:func:`tunnelsid.outputs.remove_stale_temps`); what to allow replacing is the
    caller's choice (:func:`tunnelsid.outputs.check_output`).
    """
    from .outputs import remove_stale_temps, temp_prefix

    path = Path(path)
    if path.is_dir():
        raise BadInput(f"output {str(path)!r}: is a directory; give the file name to write")
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temps(path)  # what a writer killed earlier left beside it
    fd, tmp = tempfile.mkstemp(prefix=temp_prefix(path), suffix=path.suffix, dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        with open(tmp_path, "rb+") as fh:
            os.fsync(fh.fileno())
        os.chmod(tmp_path, 0o666 & ~current_umask())  # mkstemp made it owner-only
        os.replace(tmp_path, path)
    except BaseException:
        tmp_path.unlink(missing_ok=True)
        raise
    fsync_folder(path.parent)  # the rename itself survives a power cut (before the journal
    # records the file: a raw file the journal calls acquired is on disk, not just renamed)


def fsync_folder(folder: str | os.PathLike) -> None:
    """Make the entries of ``folder`` (a rename into it) durable; a filesystem that cannot
    sync a directory is left as it is."""
    try:
        fd = os.open(folder, os.O_RDONLY | os.O_DIRECTORY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def current_umask() -> int:
    """The process umask (read without changing it where /proc allows)."""
    try:
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def write_text(path: str | os.PathLike, text: str) -> Path:
    """Write a text file atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return Path(path)


def write_table(
    data: Any, path: str | os.PathLike, *, title: str | None = None, history: str | None = None
) -> Path:
    """Write a point table as CSV or netCDF (by suffix), atomically; netCDF as
    :func:`write_netcdf` writes it (``title``, ``history``: see there)."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".csv":
        df = to_frame(data)
        with atomic_path(path) as tmp:
            df.to_csv(tmp, index=False)
    elif suffix == ".nc":
        write_netcdf(
            point_layout(load(data)),
            path,
            title=title or "tunnelsid point table",
            history=history or "point table written",
        )
    else:
        raise BadInput(f"output {path}: expected a .csv or .nc file name")
    return path


def netcdf_attrs(attrs: Mapping[str, Any]) -> dict[str, Any]:
    """Attribute values netCDF can store: bools as 0/1, lists and dicts of non-numbers as
    JSON text, None left out; strings, numbers and numeric arrays as they are."""
    out: dict[str, Any] = {}
    for k, v in attrs.items():
        if v is None:
            continue
        if isinstance(v, (bool, np.bool_)):
            out[str(k)] = int(v)
        elif isinstance(v, (dict, list, tuple)) and not _numeric_list(v):
            out[str(k)] = json.dumps(v, default=str)
        else:
            out[str(k)] = v
    return out


def _numeric_list(v: Any) -> bool:
    return isinstance(v, (list, tuple)) and all(
        isinstance(x, (int, float, np.number)) and not isinstance(x, (bool, np.bool_)) for x in v
    )


def cf_attrs(name: str, attrs: Mapping[str, Any]) -> dict[str, Any]:
    """A variable's attrs as a CF file holds them: units in UDUNITS spelling (conventional
    units where none are given), a ``long_name`` (:func:`long_name_of` by default), values
    netCDF can store (:func:`netcdf_attrs`)."""
    out = dict(attrs)
    if "units" in out:
        out["units"] = normalise_units(out["units"])
        if out["units"] == "":
            del out["units"]
    elif units_of(name) is not None:
        out["units"] = units_of(name)
    out.setdefault("long_name", long_name_of(name))
    return netcdf_attrs(out)


def history_line(what: str) -> str:
    """One ``history`` entry: UTC time, the software and what it did (CF 2.6.2)."""
    now = _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
    return f"{now} tunnelsid {_version()}: {what}"


def cf_dataset(ds: xr.Dataset, *, title: str, history: str) -> tuple[xr.Dataset, dict]:
    """``ds`` as CF-1.8 wants it on disk, and the netCDF encoding to write it with.

    Units in UDUNITS spelling and a ``long_name`` on every variable (:func:`cf_attrs`);
    integers as 32-bit ``int`` (CF-1.8 has no 64-bit type; values beyond its range become
    double), booleans as ``byte``; datetimes (UTC) as microseconds since the earliest (CF 4.4);
    no ``_FillValue`` on coordinates (CF 2.5.1); attrs ``Conventions``, ``title`` (kept when
    present) and ``history`` (``history`` appended as a new line, CF 2.6.2).
    """
    out = ds.copy()
    encoding: dict[str, dict[str, Any]] = {}
    for name in list(out.variables):
        var = out.variables[name]
        enc: dict[str, Any] = {}
        kind, size = var.dtype.kind, var.dtype.itemsize
        if kind == "b":
            out[name] = var.astype(np.int8)
        elif kind in "iu" and (size > 4 or (kind == "u" and size == 4)):
            values = np.asarray(var.values)
            info = np.iinfo(np.int32)
            fits = values.size == 0 or (values.min() >= info.min and values.max() <= info.max)
            enc["dtype"] = "int32" if fits else "float64"
        elif kind == "u":
            enc["dtype"] = "int16" if size == 1 else "int32"
        elif kind == "M":
            enc.update(_time_encoding(np.asarray(var.values)))
        target = out.variables[name]
        target.attrs = cf_attrs(str(name), target.attrs)
        if "flag_values" in target.attrs:  # CF 3.5: of the variable's own type
            dtype = enc.get("dtype", target.dtype)
            target.attrs["flag_values"] = np.asarray(target.attrs["flag_values"]).astype(dtype)
        chunks = var.encoding.get("chunksizes")
        target.encoding = {}
        if chunks is not None and len(chunks) == target.ndim:
            enc["chunksizes"] = chunks
        if name in out.coords:
            enc["_FillValue"] = None
        encoding[str(name)] = enc
    attrs = netcdf_attrs(out.attrs)
    attrs["Conventions"] = CONVENTIONS
    attrs.setdefault("title", title)
    previous = str(attrs.get("history", "")).strip()
    attrs["history"] = (previous + "\n" if previous else "") + history_line(history)
    out.attrs = attrs
    return out, encoding


def _time_encoding(values: np.ndarray) -> dict[str, Any]:
    """Encoding of datetime64 values (UTC): microseconds since the earliest, ISO-8601 (CF 4.4).

    Microseconds, not seconds: a time to the microsecond is then a whole number in the
    double, so it reads back exactly (fractional seconds come back a nanosecond off now and
    then); a double holds whole microseconds exactly for 285 years."""
    finite = values[~np.isnat(values)]
    if finite.size == 0:
        return {}
    epoch = np.datetime_as_string(finite.min().astype("datetime64[s]"))
    return {"units": f"microseconds since {epoch}Z", "calendar": "standard", "dtype": "float64"}


def write_netcdf(ds: xr.Dataset, path: str | os.PathLike, *, title: str, history: str) -> Path:
    """Write ``ds`` as a CF-1.8 netCDF-4 file (:func:`cf_dataset`), atomically."""
    out, encoding = cf_dataset(ds, title=title, history=history)
    with atomic_path(path) as tmp:
        out.to_netcdf(tmp, engine="netcdf4", encoding=encoding)
    return Path(path)


def _version() -> str:
    from . import __version__

    return __version__


def read_json_object(source: Any, what: str) -> tuple[dict[str, Any], str]:
    """A JSON object from a dict, JSON text or a file path; ``what`` names it in errors.

    Returns the object and the name to use in later messages (with the path when read from
    a file). Bad JSON, a missing file or a non-object is a one-line :class:`BadInput`.
    """
    obj = source
    text = source if isinstance(source, str) else None
    if isinstance(source, (str, os.PathLike)) and not str(source).lstrip().startswith("{"):
        text, what = read_text(source, what, "JSON")
    if text is not None:
        try:
            obj = json.loads(text)
        except json.JSONDecodeError as exc:
            raise BadInput(f"{what}: not valid JSON ({_first_line(exc)})") from None
    if not isinstance(obj, dict):
        raise BadInput(f"{what}: expected a JSON object")
    return obj, what


def bundled_file(folder: str, name: str) -> Path:
    """A file of the repository's ``rigs/`` or ``designs/`` folder, shipped with the package.

    Installed wheels carry them as ``tunnelsid.rigs`` / ``tunnelsid.designs``; an editable
    install reads them from the repository checkout.
    """
    if folder not in ("rigs", "designs"):
        raise BadInput(f"bundled folder {folder!r}: expected rigs or designs")
    import importlib.resources

    try:
        candidate = Path(str(importlib.resources.files(f"tunnelsid.{folder}") / name))
        if candidate.exists():
            return candidate
    except ModuleNotFoundError:
        pass
    candidate = Path(__file__).resolve().parents[1] / folder / name
    if not candidate.exists():
        raise BadInput(f"bundled file {folder}/{name} is missing from this installation")
    return candidate
