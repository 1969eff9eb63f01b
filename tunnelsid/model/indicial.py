"""Indicial-function unsteady models from forced-oscillation and ramp tests.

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

Identification (``identify``), the seed's two stages:

1. Equation error: for constant b the model is linear in the other parameters (the lag
   regressors are the inputs ``term(alpha) alpha_dot`` filtered by the exact state
   recursion); b is chosen on a log grid refined by a bounded scalar search, then stepwise
   regression (partial F from the coloured-residual covariance) picks the terms of
   C_static (unless given), C_q and a; terms of b(alpha) enter by the same test on their
   linearised regressors ``d C / d b_j``.
2. Output error, maximum likelihood: Gauss-Newton (modified Newton-Raphson) on
   ``J = 1/2 sum v^2 / R + N/2 ln R`` with the Fisher information ``M = S'S / R`` from the
   output sensitivities S (exact derivatives of the discrete recursion), R re-estimated from
   the residuals each iteration, step halving when J rises. Error bounds: the coloured
   residual covariance ``M^-1 (S' R_vv S / R^2) M^-1`` (Eq. 16-17); the white one is kept too.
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
import scipy.linalg
import xarray as xr
from scipy import signal

from .. import data as tsdata
from ..errors import BadInput
from ..terms import Term, design_matrix, parse_terms, polynomial_terms, term_variables
from . import indicial_engine as eng
from .linear import Model, _jsonable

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
    column, or a campaign folder holding ``dynamic.nc``."""
    if isinstance(source, (str, os.PathLike)):
        path = Path(source)
        if path.is_dir() and (path / "dynamic.nc").exists():
            source = path / "dynamic.nc"
    return tsdata.load(source, what=what)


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
            "rms_fit": _num(self.rms_fit),
            "std_errors": std,
            "white_std_errors": white,
            "noise_sigma": _num(self.noise_sigma),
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
            "info": _jsonable(self.info),
        }

    @classmethod
    def from_json(cls, obj: dict[str, Any] | str | os.PathLike) -> IndicialModel:
        """Rebuild from ``to_json()`` output, a JSON string or a file path."""
        obj, what = _read_json(obj, "indicial model")
        for key in ("response", "l", "V", "static", "a", "b", "q"):
            if key not in obj:
                raise BadInput(f"{what}: missing key {key!r}")
        parts = {p: _part_from_json(obj[p], f"{what}: {p}") for p in PARTS}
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
            ranges={k: list(v) for k, v in (obj.get("ranges") or {}).items()},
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


def _num(x: float | None) -> float | None:
    return None if x is None or not np.isfinite(x) else float(x)


def _list_or_none(x: np.ndarray | None) -> list[float] | None:
    return None if x is None else [float(v) for v in x]


def _read_json(obj: Any, what: str) -> tuple[dict, str]:
    return tsdata.read_json_object(obj, what)


def _part_from_json(obj: Any, what: str) -> Part:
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
        d = eng.discretise(np.diff(t), b)
        u = model.a.evaluate(cols, n) * cols["alpha_dot"]
        y = y - eng.state_scan(d.z, eng.forcing(d, u))[0]
    return y


# -- identification --------------------------------------------------------------------------


@dataclass
class _RunTerms:
    """Per-run regressors: static X_s (n, ps), damping Q (n, pq) = (l/V) q X_q,
    lag inputs U (pa, n) = X_a alpha_dot, b terms at mid-interval Xb (n-1, pb), h."""

    y: np.ndarray
    static: np.ndarray  # fixed static values, or zeros when the static part is identified
    Xs: np.ndarray
    Q: np.ndarray
    U: np.ndarray
    Xb: np.ndarray
    h: np.ndarray


def _run_terms(
    run: DynamicRun, response: str, s_terms, q_terms, a_terms, b_terms, fixed_static
) -> _RunTerms:
    cols = run.columns
    n = run.n
    mid = {k: 0.5 * (v[:-1] + v[1:]) for k, v in cols.items()}

    def X(terms, c, m):
        return design_matrix(terms, c) if terms else np.zeros((m, 0))

    return _RunTerms(
        y=cols[response],
        static=fixed_static(run) if fixed_static else np.zeros(n),
        Xs=X(s_terms, cols, n),
        Q=X(q_terms, cols, n) * (run.l_over_V * cols["q"])[:, None],
        U=(X(a_terms, cols, n) * cols["alpha_dot"][:, None]).T,
        Xb=X(b_terms, mid, n - 1),
        h=np.diff(run.time),
    )


def _lag_regressors(rt: _RunTerms, b: float) -> np.ndarray:
    """States xi_j (n, pa) of x_dot = -b x + U_j for a constant b, so that x = xi @ a.

    With uniform sampling the recursion has constant coefficients: an IIR filter."""
    if rt.U.shape[0] == 0:
        return np.zeros((rt.y.size, 0))
    if np.ptp(rt.h) <= 1e-9 * rt.h[0]:
        d = eng.discretise(rt.h[:1], b)
        w = eng.forcing(d, rt.U)
        x = np.zeros((rt.U.shape[0], rt.y.size))
        x[:, 1:] = signal.lfilter([1.0], [1.0, -float(d.phi[0])], w, axis=1)
        return x.T
    d = eng.discretise(rt.h, b)
    return eng.state_scan(d.z, eng.forcing(d, rt.U)).T


def _response_and_sensitivities(
    rt: _RunTerms, theta: np.ndarray, sizes: tuple[int, int, int, int]
) -> tuple[np.ndarray, np.ndarray]:
    """Model output for one run and dC/dtheta (n, p), theta = [c_s, c_q, c_a, c_b]."""
    ps, pq, pa, pb = sizes
    cs, cq, ca, cb = np.split(theta, np.cumsum([ps, pq, pa]))
    y = rt.static + rt.Xs @ cs + rt.Q @ cq
    if pa == 0:
        return y, np.hstack([rt.Xs, rt.Q])
    b = rt.Xb @ cb
    d = eng.discretise(rt.h, b)
    xi = eng.state_scan(d.z, eng.forcing(d, rt.U))  # (pa, n)
    x = ca @ xi
    y = y - x
    u = ca @ rt.U
    common = d.dphi_db * x[:-1] + d.dg_now_db * u[:-1] + d.dg_next_db * u[1:]
    dx_db = eng.state_scan(d.z, (rt.Xb * common[:, None]).T)  # (pb, n)
    S = np.hstack([rt.Xs, rt.Q, -xi.T, -dx_db.T])
    return y, S


def identify(
    data: Any,
    response: str,
    *,
    static: Model | Sequence[str | Term] | str | Mapping[str, Any] | None = None,
    a_terms: Sequence[str | Term] | str | None = None,
    b_terms: Sequence[str | Term] | str | None = None,
    cq_terms: Sequence[str | Term] | str | None = None,
    max_order: int = 2,
    static_order: int = 3,
    l: float | None = None,
    V: float | None = None,
    f_enter: float = 20.0,
    f_remove: float = 20.0,
    b_range: tuple[float, float] | None = None,
    max_iterations: int = 50,
    max_rounds: int = 4,
    tolerance: float = 1e-9,
) -> IndicialModel:
    """Identify ``C = C_static + (l/V) C_q q - x``, ``x_dot = -b x + a alpha_dot`` from runs.

    ``static``: a :class:`Model` or ``{"terms", "coefficients"}`` (fixed, not identified), a
    list of terms (identified on those terms) or None (terms selected from the alpha
    polynomials up to ``static_order``). ``a_terms``, ``b_terms``, ``cq_terms``: given terms
    are used as they are; None selects them from the alpha polynomials up to ``max_order``.
    ``a_terms=[]`` gives the quasi-steady model ``C_static + (l/V) C_q q``. ``b_range`` (1/s)
    bounds the stage-1 search for b.

    Selection: stage 1 is equation error at the best constant b with stepwise regression
    (partial F on the coloured-residual variance, thresholds ``f_enter``/``f_remove``) over
    the C_static, C_q and a candidates. The structure, now with the candidates of b(alpha),
    is then re-tested by the same stepwise on the output-error linearisation at the ML
    estimate (pseudo-output ``y - y_hat + S theta`` on the sensitivities S), alternating with
    output error, until it no longer changes (at most ``max_rounds`` times).
    """
    if not isinstance(response, str) or not response:
        raise BadInput("indicial: give the response to model (e.g. CL)")
    for name, value in (("max_order", max_order), ("static_order", static_order)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 0:
            raise BadInput(f"indicial: {name} = {value!r} must be an integer >= 0")
    for name, value in (("f_enter", f_enter), ("f_remove", f_remove)):
        if not (np.isfinite(value) and value > 0):
            raise BadInput(f"indicial: {name} = {value!r} must be a positive number")
    if f_remove > f_enter:
        raise BadInput(f"indicial: f_remove = {f_remove:g} above f_enter = {f_enter:g} would cycle")
    runs = dynamic_runs(data, [response], l=l, V=V)

    # -- candidates per part; `given[part]` is None where the part's terms are selected
    fixed_static, static_part = _fixed_static(static, runs)
    alpha_polys = polynomial_terms(["alpha"], max_order)
    given = {
        "static": [] if fixed_static else _given_terms(static),
        "q": _given_terms(cq_terms),
        "a": _given_terms(a_terms),
        "b": _given_terms(b_terms),
    }
    cands = {
        "static": polynomial_terms(["alpha"], static_order)
        if given["static"] is None
        else given["static"],
        "q": alpha_polys if given["q"] is None else given["q"],
        "a": alpha_polys if given["a"] is None else given["a"],
        "b": alpha_polys if given["b"] is None else given["b"],
    }
    if cands["a"] and given["b"] == []:
        raise BadInput("b_terms: a lag (a terms) needs at least one b term, e.g. '1'")
    if not cands["a"]:
        cands["b"] = []
    for v in term_variables(t for ts in cands.values() for t in ts):
        if v not in runs[0].columns:
            raise BadInput(f"DATA: no variable {v!r} (a model term needs it)")
    info: dict[str, Any] = {"method": "equation error (stepwise) + output-error ML"}

    # -- stage 1: equation error at the best constant b, stepwise on C_static, C_q, a
    lin = ("static", "q", "a")
    rts = [
        _run_terms(r, response, cands["static"], cands["q"], cands["a"], [Term()], fixed_static)
        for r in runs
    ]
    b0 = _stage1_b(rts, runs, b_range) if cands["a"] else float("nan")
    info["stage1_b"] = _num(b0)
    A, yv = _stack_ee(rts, b0)
    theta_full = _lsq(A, yv)
    r_vv, _ = eng.residual_autocovariance(_split_rows(yv - A @ theta_full, runs))
    labels = [(p, t) for p in lin for t in cands[p]]
    sw = eng.stepwise(
        A.T @ A,
        A.T @ yv,
        eng.coloured_middle(r_vv, _split_rows(A, runs)),
        forced=_forced(labels, given),
        candidates=range(len(labels)),
        f_enter=f_enter,
        f_remove=f_remove,
    )
    coef = {labels[j]: c for j, c in zip(sw.selected, sw.coefficients, strict=True)}
    if any(p == "a" for p, _ in coef):
        b_terms0 = cands["b"] if given["b"] is not None else [Term()]
        for t, c in zip(b_terms0, _initial_b(b_terms0, runs, b0), strict=True):
            coef[("b", t)] = c
    info["stage1_selection"] = _structure_text(coef)

    # -- stage 2: output error, alternating with stepwise on its linearisation
    rounds = []
    visited = []
    for _ in range(max(1, max_rounds)):
        theta, oe = _output_error_on(coef, runs, response, fixed_static, max_iterations, tolerance)
        coef = theta
        visited.append(frozenset(coef))
        rounds.append({**_structure_text(coef), "iterations": oe["iterations"]})
        if all(given[p] is not None for p in PARTS):
            break
        new = _reselect(coef, cands, given, runs, response, fixed_static, b0, f_enter, f_remove)
        if frozenset(new) in visited:  # unchanged, or back to an earlier one: stop here
            break
        coef = new
    else:
        theta, oe = _output_error_on(coef, runs, response, fixed_static, max_iterations, tolerance)
        coef = theta
    info["selection_rounds"] = rounds

    # -- statistics at the ML estimate
    structure = {p: [t for (q, t) in coef if q == p] for p in PARTS}
    v, S = oe.pop("residuals"), oe.pop("sensitivities")
    info.update(oe)
    resid, Ss = _split_rows(v, runs), _split_rows(S, runs)
    R = float(v @ v / v.size)
    StS = S.T @ S
    norm = np.sqrt(np.diag(StS))
    scaled = StS / np.outer(norm, norm) if np.all(norm > 0) else None
    if scaled is None or np.linalg.cond(scaled) > 1e12:
        raise BadInput(
            "indicial: the parameters are not identifiable from these runs (singular"
            " information matrix); add runs at other frequencies or give fewer terms"
        )
    info_inv = np.linalg.inv(scaled) / np.outer(norm, norm)
    r_oe, K_oe = eng.residual_autocovariance(resid)
    info["lag_window"] = K_oe
    info["residual_autocorrelation_lag1"] = (
        float(r_oe[1] / r_oe[0]) if r_oe.size > 1 and r_oe[0] > 0 else 0.0
    )
    info["rms_per_run"] = {
        str(r.run): float(np.sqrt(np.mean(e**2))) for r, e in zip(runs, resid, strict=True)
    }
    parts = {p: Part(structure[p], np.array([coef[(p, t)] for t in structure[p]])) for p in PARTS}
    return IndicialModel(
        response=response,
        l=float(runs[0].l),
        V=float(runs[0].V),
        static=static_part if static_part is not None else parts["static"],
        q=parts["q"],
        a=parts["a"],
        b=parts["b"],
        parameters=[f"{p}:{t}" for p in PARTS for t in structure[p]],
        covariance=eng.sandwich(info_inv, eng.coloured_middle(r_oe, list(Ss))),
        white_covariance=R * info_inv,
        static_fixed=static_part is not None,
        rms_fit=float(np.sqrt(R)),
        noise_sigma=float(np.sqrt(R)),
        n_runs=len(runs),
        n_samples=int(v.size),
        ranges={
            "alpha": [
                float(min(r["alpha"].min() for r in runs)),
                float(max(r["alpha"].max() for r in runs)),
            ]
        },
        info=info,
    )


def _fixed_static(static: Any, runs: Sequence[DynamicRun]):
    """(function run -> static values, Part) for a fixed static model, else (None, None)."""
    if isinstance(static, Model):
        part = Part(list(static.terms), np.asarray(static.coefficients, dtype=float))
    elif isinstance(static, Mapping):
        part = _part_from_json(static, "static")
    else:
        return None, None
    missing = [v for v in term_variables(part.terms) if v not in runs[0].columns]
    if missing:
        raise BadInput(f"static model: the dynamic data has no {missing[0]!r}")
    return (lambda run: part.evaluate(run.columns, run.n)), part


def _forced(labels: Sequence[tuple[str, Term]], given: Mapping[str, Any]) -> list[int]:
    """Columns that never leave: the static constant, b's constant, every given term."""
    return [
        j
        for j, (p, t) in enumerate(labels)
        if given[p] is not None or (p in ("static", "b") and t.is_constant)
    ]


def _structure_text(coef: Mapping[tuple[str, Term], float]) -> dict[str, list[str]]:
    return {p: [str(t) for (q, t) in coef if q == p] for p in PARTS}


def _stage1_b(rts: Sequence[_RunTerms], runs: Sequence[DynamicRun], b_range) -> float:
    """Constant b (1/s) minimising the equation-error rss: a log grid, then a bounded search."""
    from scipy.optimize import minimize_scalar

    # the b-independent columns' cross products once; per b only the lag columns are new
    F = np.vstack([np.hstack([rt.Xs, rt.Q]) for rt in rts])
    y = np.concatenate([rt.y - rt.static for rt in rts])
    FtF, Fty, yty = F.T @ F, F.T @ y, float(y @ y)

    def rss(b0: float) -> float:
        Xi = -np.vstack([_lag_regressors(rt, b0) for rt in rts])
        G = np.block([[FtF, F.T @ Xi], [Xi.T @ F, Xi.T @ Xi]])
        g = np.concatenate([Fty, Xi.T @ y])
        scale = np.sqrt(np.clip(np.diag(G), 1e-300, None))
        theta = np.linalg.lstsq(G / np.outer(scale, scale), g / scale, rcond=1e-12)[0] / scale
        return yty - float(theta @ g)

    h_min = min(float(np.min(r.h)) for r in rts)
    t_max = max(float(r.time[-1]) for r in runs)
    lo, hi = b_range or (0.5 / t_max, 0.5 / h_min)
    if not (0 < lo < hi):
        raise BadInput(f"b_range {b_range!r}: expected 0 < low < high (1/s)")
    grid = np.geomspace(lo, hi, 20)
    values = np.array([rss(b) for b in grid])
    i = int(np.argmin(values))
    bounds = (np.log(grid[max(i - 1, 0)]), np.log(grid[min(i + 1, grid.size - 1)]))
    res = minimize_scalar(
        lambda lb: rss(float(np.exp(lb))), bounds=bounds, method="bounded", options={"xatol": 1e-4}
    )
    return float(np.exp(res.x)) if res.fun <= values[i] else float(grid[i])


def _output_error_on(coef, runs, response, fixed_static, max_iterations, tolerance):
    """Output error on the structure ``coef`` ({(part, term): start value}); returns the
    estimates in the same form and the iteration record."""
    structure = {p: [t for (q, t) in coef if q == p] for p in PARTS}
    rts = [_run_terms(r, response, *(structure[p] for p in PARTS), fixed_static) for r in runs]
    sizes = tuple(len(structure[p]) for p in PARTS)
    theta0 = np.array([coef[(p, t)] for p in PARTS for t in structure[p]])
    theta, record = _output_error(rts, theta0, sizes, max_iterations, tolerance)
    keys = [(p, t) for p in PARTS for t in structure[p]]
    return dict(zip(keys, theta, strict=True)), record


def _reselect(coef, cands, given, runs, response, fixed_static, b0, f_enter, f_remove):
    """Stepwise on the output-error linearisation at ``coef`` over all candidate terms.

    Regressors are the sensitivities S of every candidate (zero coefficient when out of the
    model), the pseudo-output ``y - y_hat + S theta``; the current terms are the start set.
    """
    theta_of = dict(coef)
    if not any(p == "a" for p, _ in coef):
        if not np.isfinite(b0):
            return coef
        theta_of[("b", Term())] = b0  # test the lag terms at the stage-1 rate
    b_list = cands["b"] if any(p == "a" for p, _ in coef) else [Term()]
    full = {**cands, "b": b_list}
    labels = [(p, t) for p in PARTS for t in full[p]]
    theta = np.array([theta_of.get(k, 0.0) for k in labels])
    sizes = tuple(len(full[p]) for p in PARTS)
    rts = [_run_terms(r, response, *(full[p] for p in PARTS), fixed_static) for r in runs]
    zs, Ss = [], []
    for rt in rts:
        yh, S = _response_and_sensitivities(rt, theta, sizes)
        zs.append(rt.y - yh + S @ theta)
        Ss.append(S)
    live = [j for j, k in enumerate(labels) if np.any(np.concatenate([S[:, j] for S in Ss]))]
    Ss = [S[:, live] for S in Ss]
    labels = [labels[j] for j in live]
    S, z = np.vstack(Ss), np.concatenate(zs)
    # the residual colour is taken from the fit with every candidate in (as stage 1 does):
    # misfit the candidates can explain must not inflate the variances that test them
    full_fit = _lsq(S, z)
    r_vv, _ = eng.residual_autocovariance(_split_rows(z - S @ full_fit, runs))
    forced = _forced(labels, given)
    if any(p == "a" for p, _ in coef):
        forced += [j for j, (p, t) in enumerate(labels) if p == "b" and t.is_constant]
    else:
        forced = [j for j in forced if labels[j][0] != "b"]
    start = [j for j, k in enumerate(labels) if k in coef]
    sw = eng.stepwise(
        S.T @ S,
        S.T @ z,
        eng.coloured_middle(r_vv, Ss),
        forced=forced,
        candidates=range(len(labels)),
        f_enter=f_enter,
        f_remove=f_remove,
        start=start,
    )
    new = {labels[j]: c for j, c in zip(sw.selected, sw.coefficients, strict=True)}
    if not any(p == "a" for p, _ in new):
        new = {k: c for k, c in new.items() if k[0] != "b"}
    elif not any(p == "b" for p, _ in new):
        new[("b", Term())] = b0
    return new


def _given_terms(x: Sequence[str | Term] | str | None) -> list[Term] | None:
    """None (select the terms), [] (no terms) or the parsed terms."""
    if x is None:
        return None
    if isinstance(x, str) and not x.strip() or (not isinstance(x, str) and len(x) == 0):
        return []
    return parse_terms(x)


def _stack_ee(rts: Sequence[_RunTerms], b0: float) -> tuple[np.ndarray, np.ndarray]:
    """Equation-error regressors [X_s, Q, -xi(b0)] and target y - fixed static, all runs."""
    A = np.vstack([np.hstack([rt.Xs, rt.Q, -_lag_regressors(rt, b0)]) for rt in rts])
    y = np.concatenate([rt.y - rt.static for rt in rts])
    return A, y


def _lsq(A: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Least squares by the normal equations, equilibrated (unit diagonal) and solved by
    Cholesky; the SVD solution when they are ill-conditioned. Tall, thin systems only."""
    if A.shape[1] == 0:
        return np.zeros(0)
    G = A.T @ A
    d = np.sqrt(np.diag(G))
    d = np.where(d > 0, d, 1.0)
    Gs = G / np.outer(d, d)
    try:
        if np.linalg.cond(Gs) < 1e10:
            return scipy.linalg.cho_solve(scipy.linalg.cho_factor(Gs), (A.T @ y) / d) / d
    except np.linalg.LinAlgError:
        pass
    return np.linalg.lstsq(A, y, rcond=None)[0]


def _split_rows(M: np.ndarray, runs: Sequence[DynamicRun]) -> list[np.ndarray]:
    return np.split(M, np.cumsum([r.n for r in runs])[:-1], axis=0)


def _initial_b(b_terms: Sequence[Term], runs: Sequence[DynamicRun], b0: float) -> np.ndarray:
    """Coefficients of b(alpha) closest (least squares over the data) to the constant b0."""
    X = np.vstack([design_matrix(list(b_terms), r.columns) for r in runs])
    coef = _lsq(X, np.full(X.shape[0], b0))
    return coef


def _output_error(rts, theta, sizes, max_iterations, tolerance):
    """Gauss-Newton on J = 1/2 sum v^2/R + N/2 ln R, R = v'v/N re-estimated each iteration.

    The Gauss-Newton step (S'S/R)^-1 S'v/R does not depend on R; the cost compared between
    iterations is N/2 ln(v'v/N), its concentrated form. A step that raises J is halved.
    Returns the estimate, the record, and the residuals and sensitivities at the estimate.
    """
    N = sum(rt.y.size for rt in rts)

    def evaluate(th):
        ys, Ss = zip(*(_response_and_sensitivities(rt, th, sizes) for rt in rts), strict=True)
        v = np.concatenate([rt.y - yh for rt, yh in zip(rts, ys, strict=True)])
        return 0.5 * N * np.log(max(float(v @ v) / N, 1e-300)), v, np.vstack(Ss)

    J, v, S = evaluate(theta)
    history = [float(J)]
    converged = False
    it = 0
    while it < max_iterations:
        it += 1
        step = _lsq(S, v)
        lam = 1.0
        while lam > 1e-6:
            trial = theta + lam * step
            J_trial, v_trial, S_trial = evaluate(trial)
            if np.isfinite(J_trial) and J_trial <= J:
                break
            lam *= 0.5
        else:
            converged = True  # no descent along the Gauss-Newton direction: at the minimum
            break
        dJ = J - J_trial
        theta, J, v, S = trial, J_trial, v_trial, S_trial
        history.append(float(J))
        scale = np.maximum(np.abs(theta), 1e-12)
        if dJ < tolerance * max(abs(J), 1.0) or np.max(np.abs(lam * step) / scale) < 1e-8:
            converged = True
            break
    record = {"iterations": it, "converged": converged, "cost_history": history}
    return theta, {**record, "residuals": v, "sensitivities": S}


def quasi_steady(data: Any, response: str, **options: Any) -> IndicialModel:
    """The quasi-steady model ``C_static(alpha) + (l/V) C_q(alpha) q`` (no lag state)."""
    options = {**options, "a_terms": [], "b_terms": None}
    model = identify(data, response, **options)
    model.info["method"] = "quasi-steady: stepwise least squares, no lag state"
    return model


def runs_frame(runs: Sequence[DynamicRun]) -> pd.DataFrame:
    """Runs as a long table with ``run`` and ``time`` columns (the CSV form of dynamic data)."""
    frames = []
    for r in runs:
        df = pd.DataFrame({"run": r.run, "time": r.time, **r.columns})
        frames.append(df)
    return pd.concat(frames, ignore_index=True)
