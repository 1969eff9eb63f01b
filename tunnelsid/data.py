"""Point tables and campaign datasets: loading, writing, units, replicate groups.

A point table is one row per tunnel point (CONVENTIONS, "Point tables"), read and written as
CSV or as netCDF (an xarray Dataset with dimension ``point``). Every writer here is atomic:
the file appears complete or not at all.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import tempfile
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import xarray as xr

from .errors import BadInput

#: name -> (units, long_name), from CONVENTIONS "Variables, names, units".
VARIABLES: dict[str, tuple[str, str]] = {
    "alpha": ("deg", "angle of attack"),
    "beta": ("deg", "sideslip angle (wind from the right positive)"),
    "de": ("deg", "elevator deflection (trailing edge down positive)"),
    "da": ("deg", "aileron deflection"),
    "dr": ("deg", "rudder deflection"),
    "mach": ("1", "Mach number"),
    "qbar": ("Pa", "dynamic pressure"),
    "V": ("m/s", "airspeed"),
    "p_hat": ("1", "non-dimensional roll rate pb/2V"),
    "q_hat": ("1", "non-dimensional pitch rate qc/2V"),
    "r_hat": ("1", "non-dimensional yaw rate rb/2V"),
    "alpha_dot": ("deg/s", "rate of angle of attack"),
    "p": ("deg/s", "body roll rate"),
    "q": ("deg/s", "body pitch rate"),
    "r": ("deg/s", "body yaw rate"),
    "time": ("s", "seconds since the campaign started"),
    "run": ("1", "run id"),
    "point": ("1", "point id in the matrix"),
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

COEFFICIENTS = ("CL", "CD", "CY", "CX", "CZ", "Cl", "Cm", "Cn")
#: Columns that label points rather than measure them (never regressors by default).
LABELS = ("run", "point", "block", "replicate", "run_order")
#: Balance loads: measured outputs like the coefficients.
LOADS = ("NF", "AF", "SF", "RM", "PM", "YM")
#: Roles a point-table column can have (attrs["role"] in a campaign dataset).
ROLES = ("factor", "setpoint", "covariate", "category", "label", "response", "spread")
_RESPONSE_RE = re.compile(r"^(C[LDYXZlmnNAC]|CN|CA|CC)(_[A-Za-z0-9_]+)?$")
_ID_LABELS = (
    "point",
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


def units_of(name: str) -> str | None:
    """Units of a conventional variable (``d_<name>`` effectors are deg), else None."""
    if name in VARIABLES:
        return VARIABLES[name][0]
    if name.startswith("d_"):
        return "deg"
    return None


def annotate(ds: xr.Dataset) -> xr.Dataset:
    """Add ``units`` and ``long_name`` attrs to the conventional variables that lack them."""
    for name in list(ds.variables):
        if name in VARIABLES:
            units, long_name = VARIABLES[str(name)]
            ds[name].attrs.setdefault("units", units)
            ds[name].attrs.setdefault("long_name", long_name)
        elif str(name).startswith("d_"):
            ds[name].attrs.setdefault("units", "deg")
    return ds


def from_frame(df: pd.DataFrame) -> xr.Dataset:
    """A point table DataFrame as a Dataset with dimension ``point``."""
    df = df.reset_index(drop=True)
    ds = xr.Dataset({str(c): ("point", df[c].to_numpy()) for c in df.columns})
    return annotate(ds)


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
            df = pd.read_csv(path)
        except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
            raise BadInput(f"{what}: {path} is not a readable CSV ({_first_line(exc)})") from None
        if df.empty:
            raise BadInput(f"{what}: {path} has no data rows")
        return from_frame(df)
    if suffix in (".nc", ".netcdf", ".h5"):
        try:
            with xr.open_dataset(path) as ds:
                return annotate(ds.load())
        except (OSError, ValueError) as exc:
            raise BadInput(
                f"{what}: {path} is not a readable netCDF file ({_first_line(exc)})"
            ) from None
    raise BadInput(f"{what}: {path} is neither .csv nor .nc")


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


def design_factors(data: Any, variables: Sequence[str] = ()) -> list[str]:
    """The columns that define replicate groups: the factors the test matrix set.

    Candidates are ``variables``, the conventional factor columns present and every column
    with a commanded ``<name>_set`` twin. A candidate counts when it has the ``_set`` twin or
    when its values repeat (fewer distinct values than 80 % of the points), so covariates
    that never repeat (time, measured temperatures, a fluctuating qbar) do not split groups.
    """
    df = to_frame(data)
    cols = set(df.columns)
    candidates = list(variables) + [
        c for c in df.columns if c in FACTOR_NAMES or c.startswith("d_")
    ]
    candidates += [c[:-4] for c in df.columns if c.endswith("_set") and c[:-4] in cols]
    out: list[str] = []
    for v in dict.fromkeys(candidates):
        if v not in cols or v in out:
            continue
        if f"{v}_set" in cols:
            out.append(v)
            continue
        x = pd.to_numeric(df[v], errors="coerce").to_numpy(dtype=float)
        if x.size and np.unique(np.round(x[np.isfinite(x)], 9)).size <= 0.8 * x.size:
            out.append(v)
    return out


def replicate_groups(data: Any, factors: Sequence[str]) -> np.ndarray:
    """Integer labels grouping the points taken at the same nominal factor setting.

    Uses the commanded ``<factor>_set`` columns where the data has them (the campaign dataset
    records both), else the factor values themselves rounded to 1e-6 of each factor's range.
    Points whose label occurs once are their own group.
    """
    df = to_frame(data)
    keys = []
    for f in factors:
        col = f"{f}_set" if f"{f}_set" in df.columns else f
        if col not in df.columns:
            raise BadInput(f"data has no column {f!r}")
        x = df[col].to_numpy(dtype=float)
        span = float(np.nanmax(x) - np.nanmin(x)) if x.size else 0.0
        scale = span * 1e-6 if span > 0 else 1e-9
        keys.append(np.round(x / scale).astype(np.int64))
    if not keys:
        return np.zeros(len(df), dtype=int)
    # labels in lexicographic key order, as np.unique(axis=0) would give, built one column at
    # a time (1-D sorts; stops once every point is its own group)
    _, code = np.unique(keys[0], return_inverse=True)
    code = code.ravel()
    for k in keys[1:]:
        if code.size == 0 or code.max() + 1 == code.size:
            break
        _, r = np.unique(k, return_inverse=True)
        r = r.ravel()
        _, code = np.unique(code * (int(r.max()) + 1) + r, return_inverse=True)
        code = code.ravel()
    return code


def pure_error(y: np.ndarray, groups: np.ndarray) -> tuple[float, int]:
    """Pure-error sum of squares and its degrees of freedom from replicate groups.

    SS_pe = sum over groups of sum (y_i - ybar_g)^2; df_pe = N - number of groups.
    """
    y = np.asarray(y, dtype=float)
    _, inv, counts = np.unique(groups, return_inverse=True, return_counts=True)
    sums = np.bincount(inv, weights=y)
    means = sums / counts
    ss = float(np.sum((y - means[inv]) ** 2))
    return ss, int(y.size - counts.size)


def noise_sigma(y: np.ndarray, groups: np.ndarray) -> float | None:
    """Noise standard deviation from replicates, sqrt(SS_pe / df_pe); None without replicates."""
    ss, df = pure_error(y, groups)
    return float(np.sqrt(ss / df)) if df > 0 else None


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it is renamed onto ``path``.

    On any error the temporary file is removed and ``path`` is untouched.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=path.suffix, dir=path.parent)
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


def write_table(data: Any, path: str | os.PathLike) -> Path:
    """Write a point table as CSV or netCDF (by suffix), atomically."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".csv":
        df = to_frame(data)
        with atomic_path(path) as tmp:
            df.to_csv(tmp, index=False)
    elif suffix == ".nc":
        ds = annotate(load(data).copy())
        with atomic_path(path) as tmp:
            ds.to_netcdf(tmp, engine="netcdf4")
    else:
        raise BadInput(f"output {path}: expected a .csv or .nc file name")
    return path


def read_json_object(source: Any, what: str) -> tuple[dict[str, Any], str]:
    """A JSON object from a dict, JSON text or a file path; ``what`` names it in errors.

    Returns the object and the name to use in later messages (with the path when read from
    a file). Bad JSON, a missing file or a non-object is a one-line :class:`BadInput`.
    """
    obj = source
    if isinstance(source, (str, os.PathLike)) and not str(source).lstrip().startswith("{"):
        path = Path(source)
        what = f"{what} {path}"
        if not path.exists():
            raise BadInput(f"{what}: no such file")
        try:
            obj = json.loads(path.read_text(encoding="utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise BadInput(f"{what}: not valid JSON ({_first_line(exc)})") from None
    elif isinstance(source, str):
        try:
            obj = json.loads(source)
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
