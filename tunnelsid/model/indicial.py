"""Indicial-function unsteady models: dynamic data, the model, its simulation.

The model (seed Eq. 4, 5, 31-33; CONVENTIONS "Indicial model JSON")::

    C(t)  = C_static(alpha) + (l/V) C_q(alpha) q(t) - x(t)
    x_dot = -b(alpha) x + a(alpha) alpha_dot,        x = 0 at the start of each run

which is the convolution ``- int a(alpha) exp(-b(alpha)(t - tau)) alpha_dot(tau) dtau`` in
state form. Units inside the equations: alpha in deg, alpha_dot in deg/s, so ``a`` is in
1/deg and ``b`` in 1/s; the pitch rate q enters in deg/s too, as in every data file and in
the simulated tunnel's truth, so ``(l/V) q`` is in deg and ``C_q`` is **per deg** of
``q l / V`` (multiply by 180/pi for the textbook per-radian C_q). A positive ``a`` is a
deficiency: the response lags and falls short of the static value while alpha rises.

Every polynomial (C_static, C_q, a, b) is a list of tunnelsid terms, normally in alpha.

The indicial modules, one job each:

- ``indicial`` (here): dynamic data (:func:`dynamic_runs`), :class:`IndicialModel` and its
  JSON, :func:`simulate`, validation on held-out runs and the C-alpha loops;
- ``indicial_lag``: the exact discretisation of the lag state and its scans;
- ``indicial_identify``: identification (equation error + stepwise, output-error maximum
  likelihood, frequency-domain output error);
- ``indicial_frequency``: the frequency response: finite Fourier transforms (offline, high
  accuracy; recursive, sample by sample), oscillation components, the transfer function,
  real-time frequency-domain equation error;
- figures of all of these: ``tunnelsid.report.indicial``.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import xarray as xr

from .. import data as tsdata
from ..errors import BadInput
from ..terms import Term, design_matrix, parse_terms, term_variables
from ..validate import finite_or_none, json_plain, value_ranges
from . import indicial_lag as lag

DEG = math.pi / 180.0
PARTS = ("static", "q", "a", "b")
UNITS = {
    "alpha": "deg",
    "alpha_dot": "deg/s",
    "q": "deg/s",
    "a": "1/deg",
    "b": "1/s",
    "C_q": "1/deg (per deg of q l/V)",
    "l": "m",
    "V": "m/s",
}


# -- dynamic data ----------------------------------------------------------------------------


@dataclass(frozen=True)
class DynamicRun:
    """One dynamic run: sample times (s from the run start), per-sample columns, l and V."""

    run: int
    time: np.ndarray
    columns: dict[str, np.ndarray]
    l: float
    V: float

    @property
    def n(self) -> int:
        return int(self.time.size)

    @property
    def l_over_V(self) -> float:
        return self.l / self.V

    def __getitem__(self, name: str) -> np.ndarray:
        return self.columns[name]


def load_dynamic(source: Any, *, what: str = "DATA") -> xr.Dataset:
    """Dynamic data as a Dataset: a (run, time) Dataset, a .nc file, a CSV with a ``run``
    column, or a campaign folder holding ``dynamic.nc``; a ``dynamic.nc`` as opened by
    xarray (``(run, sample)``, ``elapsed_time``) is read as (run, time) too."""
    if isinstance(source, (str, os.PathLike)):
        path = Path(source)
        if path.is_dir() and (path / "dynamic.nc").exists():
            source = path / "dynamic.nc"
    return tsdata.dynamic_layout(tsdata.load(source, what=what))


def dynamic_runs(
    data: Any,
    required: Sequence[str] = (),
    *,
    l: float | None = None,
    V: float | None = None,
    default_l: float | None = None,
    default_V: float | None = None,
    what: str = "DATA",
) -> list[DynamicRun]:
    """Split dynamic data into runs, checking the variables in ``required`` are there.

    ``alpha_dot`` is derived from alpha by central differences when absent; ``q`` defaults
    to alpha_dot (pure pitch) when absent. NaN padding at the end of a (run, time) row is
    dropped; a NaN inside a run is bad input. ``l`` and ``V`` come from the arguments, else
    ``l``/``V`` variables (mean over each run), else the Dataset attrs, else ``default_l`` and
    ``default_V`` (a model's own, when predicting).
    """
    if isinstance(data, Sequence) and data and isinstance(data[0], DynamicRun):
        return list(data)
    ds = load_dynamic(data, what=what)
    if "run" in ds.dims:
        raw = _runs_from_grid(ds, what)
    elif "run" in ds.variables:
        raw = _runs_from_rows(ds, what)
    else:
        raw = [(0, _time_of(ds, what), {k: v.values for k, v in ds.data_vars.items()})]
    runs = []
    for run_id, t, cols in raw:
        cols = {k: np.asarray(v, dtype=float) for k, v in cols.items() if _numeric(v)}
        if "alpha" not in cols:
            raise BadInput(f"{what}: no variable 'alpha' (deg) in the dynamic data")
        keep = np.isfinite(t) & np.isfinite(cols["alpha"])
        checked = [n for n in dict.fromkeys(("alpha_dot", "q", *required)) if n in cols]
        for name in checked:
            keep &= np.isfinite(cols[name])
        if not keep.any():
            continue
        last = int(np.flatnonzero(keep)[-1]) + 1
        first = int(np.flatnonzero(keep)[0])
        if not keep[first:last].all():
            bad = [n for n in ("alpha", *checked) if not np.isfinite(cols[n][first:last]).all()]
            raise BadInput(
                f"{what}: run {run_id} has NaN inside the run in {', '.join(bad) or 'time'}"
            )
        t = t[first:last] - t[first]
        cols = {k: v[first:last] for k, v in cols.items()}
        if t.size < 3:
            raise BadInput(f"{what}: run {run_id} has only {t.size} samples")
        if np.any(np.diff(t) <= 0):
            raise BadInput(f"{what}: run {run_id}: time is not strictly increasing")
        if "alpha_dot" not in cols:
            cols["alpha_dot"] = np.gradient(cols["alpha"], t)
        if "q" not in cols:
            cols["q"] = cols["alpha_dot"]
        missing = [n for n in required if n not in cols]
        if missing:
            raise BadInput(f"{what}: no variable {missing[0]!r} in the dynamic data")
        run_l = _scalar(l, ds.attrs.get("l", default_l), cols.get("l"), "l (m)", what)
        run_V = _scalar(V, ds.attrs.get("V", default_V), cols.get("V"), "V (m/s)", what)
        runs.append(DynamicRun(int(run_id), t, cols, run_l, run_V))
    if not runs:
        raise BadInput(f"{what}: no run with finite samples")
    return runs


def _numeric(v: Any) -> bool:
    return np.issubdtype(np.asarray(v).dtype, np.number)


def _time_of(ds: xr.Dataset, what: str) -> np.ndarray:
    if "time" not in ds.variables:
        raise BadInput(f"{what}: no 'time' (s) in the dynamic data")
    t = ds["time"].values
    if np.issubdtype(t.dtype, np.datetime64):
        t = t - t.min()
    if np.issubdtype(t.dtype, np.timedelta64):
        t = t / np.timedelta64(1, "s")
    return np.asarray(t, dtype=float)


def _runs_from_grid(ds: xr.Dataset, what: str):
    if "time" not in ds.dims:
        raise BadInput(f"{what}: a dataset with dimension 'run' needs dimension 'time' too")
    t = _time_of(ds, what)
    ids = ds["run"].values if "run" in ds.coords else np.arange(ds.sizes["run"])
    out = []
    for i, run_id in enumerate(ids):
        cols = {}
        for name, v in ds.data_vars.items():
            if v.dims == ("run", "time"):
                cols[str(name)] = v.isel(run=i).values
            elif v.dims == ("time", "run"):
                cols[str(name)] = v.isel(run=i).values
            elif v.dims == ("run",) and _numeric(v.values):
                cols[str(name)] = np.full(t.size, float(v.values[i]))
        tt = t if t.ndim == 1 else t[i]
        out.append((int(run_id), np.asarray(tt, dtype=float), cols))
    return out


def _runs_from_rows(ds: xr.Dataset, what: str):
    df = tsdata.to_frame(ds)
    if "time" not in df.columns:
        raise BadInput(f"{what}: no 'time' (s) column in the dynamic data")
    out = []
    for run_id, g in df.groupby("run", sort=True):
        g = g.sort_values("time", kind="stable")
        cols = {c: g[c].to_numpy() for c in g.columns if c not in ("run", "time")}
        out.append((int(run_id), g["time"].to_numpy(dtype=float), cols))
    return out


def _scalar(arg: float | None, attr: Any, column: np.ndarray | None, name: str, what: str) -> float:
    value = arg
    if value is None and column is not None and np.isfinite(column).any():
        value = float(np.nanmean(column))
    if value is None and attr is not None:
        value = attr
    if value is None:
        raise BadInput(f"{what}: no {name}: give the dataset attr, a column or the option")
    try:
        value = float(value)
    except (TypeError, ValueError):
        raise BadInput(f"{what}: {name} = {value!r} is not a number") from None
    if not np.isfinite(value) or value <= 0:
        raise BadInput(f"{what}: {name} = {value!r} must be a positive number")
    return value


# -- the model -------------------------------------------------------------------------------


@dataclass
class Part:
    """One polynomial of the model: ``sum coefficients[j] * terms[j]``."""

    terms: list[Term]
    coefficients: np.ndarray

    def evaluate(self, columns: Mapping[str, np.ndarray], n: int) -> np.ndarray:
        if not self.terms:
            return np.zeros(n)
        return design_matrix(self.terms, columns) @ self.coefficients

    def to_json(self) -> dict[str, Any]:
        return {
            "terms": [str(t) for t in self.terms],
            "coefficients": [float(c) for c in self.coefficients],
        }


@dataclass
class IndicialModel:
    """An identified indicial model (see the module docstring for the equations and units).

    ``covariance`` is over the identified parameters listed in ``parameters`` (labels
    ``part:term``); it is the coloured-residual estimate, ``white_covariance`` the white one.
    ``static_fixed`` is True when C_static came from a static model and was not identified.
    """

    response: str
    l: float
    V: float
    static: Part
    q: Part
    a: Part
    b: Part
    parameters: list[str] = field(default_factory=list)
    covariance: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    white_covariance: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    static_fixed: bool = False
    rms_fit: float = float("nan")
    noise_sigma: float | None = None
    n_runs: int = 0
    n_samples: int = 0
    ranges: dict[str, list[float]] = field(default_factory=dict)
    info: dict[str, Any] = field(default_factory=dict)

    # -- structure ----------------------------------------------------------------------
    def part(self, name: str) -> Part:
        if name not in PARTS:
            raise BadInput(f"indicial model part {name!r}: expected one of {', '.join(PARTS)}")
        return getattr(self, name)

    @property
    def variables(self) -> list[str]:
        return term_variables(t for p in PARTS for t in self.part(p).terms)

    @property
    def has_lag(self) -> bool:
        return bool(self.a.terms)

    def covariance_of(self, part: str, white: bool = False) -> np.ndarray | None:
        """Covariance of a part's coefficients (None where they were not identified)."""
        labels = [f"{part}:{t}" for t in self.part(part).terms]
        if not all(label in self.parameters for label in labels):
            return None
        idx = [self.parameters.index(label) for label in labels]
        cov = self.white_covariance if white else self.covariance
        return cov[np.ix_(idx, idx)]

    def std_errors(self, part: str, white: bool = False) -> np.ndarray | None:
        """Standard errors of a part's coefficients (None where they were not identified)."""
        cov = self.covariance_of(part, white)
        return None if cov is None else np.sqrt(np.clip(np.diag(cov), 0.0, None))

    # -- evaluation ---------------------------------------------------------------------
    def simulate_run(self, run: DynamicRun, *, l_over_V: float | None = None) -> np.ndarray:
        """Model response over one run (exact discretisation of the state)."""
        lv = run.l_over_V if l_over_V is None else l_over_V
        return simulate(
            self,
            run["alpha"],
            run["alpha_dot"],
            run["q"],
            run.time,
            l_over_V=lv,
            columns=run.columns,
        )

    def predict(self, data: Any) -> list[np.ndarray]:
        """Predicted response for every run of ``data`` (one array per run, in run order).

        l and V are taken from the data when it has them, else the model's.
        """
        return [self.simulate_run(r) for r in self.runs_of(data)]

    def runs_of(self, data: Any, required: Sequence[str] = ()) -> list[DynamicRun]:
        """The runs of ``data`` with the variables this model needs; l and V from the data,
        else the model's."""
        need = list(dict.fromkeys([*required, *self.variables]))
        return dynamic_runs(data, need, default_l=self.l, default_V=self.V)

    def static_part(self, columns: Mapping[str, np.ndarray]) -> np.ndarray:
        n = int(np.asarray(columns["alpha"]).size)
        return self.static.evaluate(columns, n)

    def to_xarray(self, alpha_grid: Sequence[float] | np.ndarray, **fixed: float) -> xr.Dataset:
        """a, b, C_q and C_static on an alpha grid with standard errors, for the database.

        Variables ``<R>_a`` (1/deg), ``<R>_b`` (1/s), ``<R>_q`` (1/deg), ``<R>_static`` and their
        ``_std`` (from the coloured covariance, x' Cov x per grid point; 0 for a part that was
        not identified). Other term variables take the values in ``fixed``.
        """
        alpha = np.asarray(alpha_grid, dtype=float).ravel()
        if alpha.size == 0 or not np.isfinite(alpha).all():
            raise BadInput("alpha grid: expected finite values")
        cols = {"alpha": alpha, **{k: np.full(alpha.size, float(v)) for k, v in fixed.items()}}
        missing = [v for v in self.variables if v not in cols]
        if missing:
            raise BadInput(f"to_xarray: give a value for {missing[0]!r} (a model term needs it)")
        R = self.response
        units = {"a": "1/deg", "b": "1/s", "q": "1/deg", "static": "1"}
        long = {
            "a": "indicial amplitude a(alpha)",
            "b": "indicial decay rate b(alpha)",
            "q": "pitch-rate derivative C_q(alpha) per q l/V",
            "static": "static response C_static(alpha)",
        }
        out = {}
        for part in PARTS:
            p = self.part(part)
            X = design_matrix(p.terms, cols) if p.terms else np.zeros((alpha.size, 0))
            value = X @ p.coefficients
            C = self.covariance_of(part)
            std = (
                np.sqrt(np.clip(np.einsum("ij,jk,ik->i", X, C, X), 0.0, None))
                if p.terms and C is not None
                else np.zeros(alpha.size)
            )
            out[f"{R}_{part}"] = ("alpha", value, {"units": units[part], "long_name": long[part]})
            out[f"{R}_{part}_std"] = (
                "alpha",
                std,
                {"units": units[part], "long_name": f"standard error of {long[part]}"},
            )
        ds = xr.Dataset(out, coords={"alpha": ("alpha", alpha, {"units": "deg"})})
        ds.attrs.update(
            {
                "response": R,
                "kind": "indicial",
                "l": self.l,
                "V": self.V,
                "model": "C = C_static(alpha) + (l/V) C_q(alpha) q - x;"
                " x_dot = -b(alpha) x + a(alpha) alpha_dot",
                "indicial_json": json.dumps(self.to_json(), allow_nan=False),
            }
        )
        return ds

    # -- serialisation ------------------------------------------------------------------
    def to_json(self) -> dict[str, Any]:
        """The CONVENTIONS indicial shape, plus covariance, units and fit statistics."""
        std = {p: _list_or_none(self.std_errors(p)) for p in PARTS}
        white = {p: _list_or_none(self.std_errors(p, white=True)) for p in PARTS}
        return {
            "response": self.response,
            "l": float(self.l),
            "V": float(self.V),
            "static": {**self.static.to_json(), "fixed": bool(self.static_fixed)},
            "a": self.a.to_json(),
            "b": self.b.to_json(),
            "q": self.q.to_json(),
            "rms_fit": finite_or_none(self.rms_fit),
            "std_errors": std,
            "white_std_errors": white,
            "noise_sigma": finite_or_none(self.noise_sigma),
            "n_runs": int(self.n_runs),
            "n_samples": int(self.n_samples),
            "covariance": {
                "parameters": list(self.parameters),
                "kind": "coloured residuals",
                "matrix": [[float(x) for x in row] for row in self.covariance],
                "white": [[float(x) for x in row] for row in self.white_covariance],
            },
            "units": dict(UNITS),
            "ranges": {k: [float(a), float(b)] for k, (a, b) in self.ranges.items()},
            "info": json_plain(self.info),
        }

    @classmethod
    def from_json(cls, obj: dict[str, Any] | str | os.PathLike) -> IndicialModel:
        """Rebuild from ``to_json()`` output, a JSON string or a file path."""
        obj, what = _read_json(obj, "indicial model")
        for key in ("response", "l", "V", "static", "a", "b", "q"):
            if key not in obj:
                raise BadInput(f"{what}: missing key {key!r}")
        parts = {p: part_from_json(obj[p], f"{what}: {p}") for p in PARTS}
        cov = obj.get("covariance") or {}
        params = list(cov.get("parameters") or [])
        k = len(params)
        matrix = np.asarray(cov.get("matrix") or np.zeros((k, k)), dtype=float).reshape(k, k)
        white = np.asarray(cov.get("white") or matrix, dtype=float).reshape(k, k)
        if not params:  # only std_errors given: a diagonal covariance
            diag = []
            for p in PARTS:
                se = (obj.get("std_errors") or {}).get(p)
                if se is not None and len(se) == len(parts[p].terms):
                    params += [f"{p}:{t}" for t in parts[p].terms]
                    diag += [float(s) ** 2 for s in se]
            matrix = white = np.diag(diag) if diag else np.zeros((0, 0))
        try:
            l_val, v_val = float(obj["l"]), float(obj["V"])
        except (TypeError, ValueError):
            raise BadInput(f"{what}: l and V must be numbers") from None
        return cls(
            response=str(obj["response"]),
            l=l_val,
            V=v_val,
            static=parts["static"],
            q=parts["q"],
            a=parts["a"],
            b=parts["b"],
            parameters=params,
            covariance=matrix,
            white_covariance=white,
            static_fixed=bool(obj["static"].get("fixed", False)),
            rms_fit=float(obj.get("rms_fit") if obj.get("rms_fit") is not None else np.nan),
            noise_sigma=obj.get("noise_sigma"),
            n_runs=int(obj.get("n_runs", 0)),
            n_samples=int(obj.get("n_samples", 0)),
            ranges=value_ranges(obj.get("ranges"), f"{what}: ranges"),
            info=dict(obj.get("info") or {}),
        )

    def save(self, path: str | os.PathLike) -> Path:
        """Write ``to_json()`` to ``path`` atomically."""
        return tsdata.write_text(path, json.dumps(self.to_json(), indent=2, allow_nan=False) + "\n")

    def summary(self) -> str:
        """Coefficients with their coloured-residual standard errors, and fit statistics."""
        lines = [
            f"Indicial model for {self.response}: {self.n_runs} runs, {self.n_samples} samples"
            f" (l = {self.l:g} m, V = {self.V:g} m/s)",
            "  C = C_static(alpha) + (l/V) C_q(alpha) q[deg/s] - x,"
            "  x_dot = -b(alpha) x + a(alpha) alpha_dot[deg/s]",
            f"  rms fit {self.rms_fit:.4g}"
            + (
                ""
                if self.noise_sigma is None
                else f"   noise sigma (sqrt R) {self.noise_sigma:.4g}"
            )
            + f"   {self.info.get('method', '')}",
            f"  {'part':<10}{'term':<16}{'coefficient':>14}{'std error':>12}"
            f"{'white s.e.':>12}{'t':>9}",
        ]
        label = {"static": "C_static", "q": "C_q", "a": "a", "b": "b"}
        for part in PARTS:
            p = self.part(part)
            se = self.std_errors(part)
            we = self.std_errors(part, white=True)
            for j, (t, c) in enumerate(zip(p.terms, p.coefficients, strict=True)):
                s = None if se is None else se[j]
                w = None if we is None else we[j]
                tval = "" if not s else f"{c / s:9.1f}"
                lines.append(
                    f"  {label[part]:<10}{str(t):<16}{c:>14.6g}"
                    f"{('fixed' if s is None else f'{s:.3g}'):>12}"
                    f"{('' if w is None else f'{w:.3g}'):>12}{tval}"
                )
            if not p.terms:
                lines.append(f"  {label[part]:<10}{'(none)':<16}")
        lines.append("  units: a 1/deg, b 1/s, C_q 1/deg; std errors from coloured residuals")
        return "\n".join(lines)

    def __str__(self) -> str:
        return self.summary()


def _list_or_none(x: np.ndarray | None) -> list[float] | None:
    return None if x is None else [float(v) for v in x]


def _read_json(obj: Any, what: str) -> tuple[dict, str]:
    return tsdata.read_json_object(obj, what)


def part_from_json(obj: Any, what: str) -> Part:
    if not isinstance(obj, dict) or "terms" not in obj or "coefficients" not in obj:
        raise BadInput(f"{what}: expected an object with terms and coefficients")
    terms = parse_terms(list(obj["terms"])) if obj["terms"] else []
    try:
        coef = np.asarray(obj["coefficients"], dtype=float).ravel()
    except (TypeError, ValueError):
        raise BadInput(f"{what}: coefficients must be numbers") from None
    if coef.size != len(terms):
        raise BadInput(f"{what}: {len(terms)} terms but {coef.size} coefficients")
    return Part(terms, coef)


# -- simulation ------------------------------------------------------------------------------


def simulate(
    model: IndicialModel,
    alpha: np.ndarray,
    alpha_dot: np.ndarray,
    q: np.ndarray,
    t: np.ndarray,
    *,
    l_over_V: float | None = None,
    columns: Mapping[str, np.ndarray] | None = None,
) -> np.ndarray:
    """Response of ``model`` to one run: alpha (deg), alpha_dot and q (deg/s) at times t (s).

    Exact discretisation of ``x_dot = -b(alpha) x + a(alpha) alpha_dot`` with b at the
    interval's mid alpha and a(alpha) alpha_dot linear between samples; x(0) = 0. ``columns``
    supplies any other variable a term uses; ``l_over_V`` (s) overrides the model's l / V.
    """
    t = np.asarray(t, dtype=float).ravel()
    cols = {k: np.asarray(v, dtype=float).ravel() for k, v in (columns or {}).items()}
    cols.update(
        alpha=np.asarray(alpha, dtype=float).ravel(),
        alpha_dot=np.asarray(alpha_dot, dtype=float).ravel(),
        q=np.asarray(q, dtype=float).ravel(),
    )
    n = t.size
    if any(v.size != n for v in cols.values()):
        raise BadInput("simulate: alpha, alpha_dot, q and t must have the same length")
    if n >= 2 and np.any(np.diff(t) <= 0):
        raise BadInput("simulate: t must be strictly increasing")
    lv = model.l / model.V if l_over_V is None else float(l_over_V)
    y = model.static.evaluate(cols, n) + lv * cols["q"] * model.q.evaluate(cols, n)
    if model.a.terms and n >= 2:
        mid = {k: 0.5 * (v[:-1] + v[1:]) for k, v in cols.items()}
        b = model.b.evaluate(mid, n - 1)
        d = lag.discretise(np.diff(t), b)
        u = model.a.evaluate(cols, n) * cols["alpha_dot"]
        y = y - lag.state_scan(d.z, lag.forcing(d, u))[0]
    return y


def runs_frame(runs: Sequence[DynamicRun]) -> pd.DataFrame:
    """Runs as a long table with ``run`` and ``time`` columns (the CSV form of dynamic data)."""
    frames = []
    for r in runs:
        df = pd.DataFrame({"run": r.run, "time": r.time, **r.columns})
        frames.append(df)
    return pd.concat(frames, ignore_index=True)


# -- validation and loops --------------------------------------------------------------------


def validate(
    model: IndicialModel, data: Any, *, reference: IndicialModel | None = None
) -> dict[str, Any]:
    """Prediction error of ``model`` on runs it was not fitted to.

    Returns overall and per-run rms of measured minus predicted, the ratio to the model's
    noise sigma and, with ``reference`` (e.g. the quasi-steady model), the same for it.
    """
    runs = model.runs_of(data, [model.response])
    out_runs, errs, ref_errs = [], [], []
    for run in runs:
        e = run[model.response] - model.simulate_run(run)
        row = {"run": run.run, "n": run.n, "rms": float(np.sqrt(np.mean(e**2)))}
        errs.append(e)
        if reference is not None:
            er = run[model.response] - reference.simulate_run(run)
            row["rms_reference"] = float(np.sqrt(np.mean(er**2)))
            ref_errs.append(er)
        out_runs.append(row)
    e = np.concatenate(errs)
    result: dict[str, Any] = {
        "response": model.response,
        "rms": float(np.sqrt(np.mean(e**2))),
        "noise_sigma": model.noise_sigma,
        "per_run": out_runs,
    }
    if model.noise_sigma:
        result["rms_over_noise"] = result["rms"] / model.noise_sigma
    if ref_errs:
        result["rms_reference"] = float(np.sqrt(np.mean(np.concatenate(ref_errs) ** 2)))
    return result


def hysteresis_loops(
    data: Any, response: str, model: IndicialModel | None = None
) -> list[dict[str, Any]]:
    """Per run: alpha (deg), the measured response, and the model's prediction and its
    static part when ``model`` is given (the C-alpha loops)."""
    runs = model.runs_of(data, [response]) if model else dynamic_runs(data, [response])
    loops = []
    for run in runs:
        loop = {"run": run.run, "alpha": run["alpha"], "measured": run[response]}
        if model is not None:
            loop["predicted"] = model.simulate_run(run)
            loop["static"] = model.static_part(run.columns)
        loops.append(loop)
    return loops
