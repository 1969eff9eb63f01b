"""Evaluate models on a breakpoint grid into an aerodynamic database (an xarray Dataset).

For each response R the database holds, on the grid's dimensions:

- ``R``: the sum of the models of R (a static model plus increments such as a partitioned
  model's pieces or a dynamic part), evaluated at every cell;
- ``R_lower`` / ``R_upper``: the prediction-interval bounds at ``level``. One linear model
  gives ``y +- t sqrt(x' Cov x + s^2 + tau^2)`` (the model's
  :class:`tunnelsid.model.bounds.BoundRule`, as ``Model.interval``); for a sum of
  independent parts the half widths add in quadrature, each part's with its own t: the
  noise of a new point enters once, from the first model given for R (its prediction rule;
  the others' confidence rule);
- ``R_<rate>`` for every rate input (``p_hat``, ``q_hat``, ``r_hat``) a model uses that is
  neither a breakpoint nor fixed: the damping derivative ``dR/d<rate>`` (terms linear in the
  rate, with the rate factor removed) and its confidence bounds ``R_<rate>_lower/_upper``;
  ``R`` itself is then the value at zero rate;
- indicial models (:class:`tunnelsid.model.indicial.IndicialModel`) add their
  ``to_xarray(alpha)`` tables ``R_a`` (1/deg), ``R_b`` (1/s), ``R_q``, ``R_static`` and
  their ``_std``, broadcast over the other dimensions; partitioned models evaluate region
  by region (their support is the union of the regions' boxes);
- covariates a model uses (time, temperatures, the sweep direction: any input whose
  ``tunnelsid.data.variable_role`` is not a factor) that are neither breakpoints nor fixed
  are evaluated at a stated reference value, in the attrs ``reference_<name>`` and
  ``reference_<name>_source``: the mean of the tunnel points given as ``support``, else the
  mean over the model's fitted points (``info["means"]``), else its range midpoint;
  ``sweep`` at 0 (no approach direction: the mean of the up and down branches). A factor
  that is neither a breakpoint nor fixed is still an error;
- confirmation statistics of each value's model (attrs ``confirmation_n``,
  ``confirmation_rms``, ``confirmation_coverage_95``, ``confirmation_p_value``,
  ``confirmation_fails_between_points`` and a ``confirmation`` sentence; the bounds carry
  ``confirmation_coverage_95`` too): how often the printed bounds held held-out points;
- ``extrapolated`` (int8, 1 = outside the data's support): outside the box of every model's
  fitted ``ranges`` or, when the tunnel points are given as ``support``, outside their
  convex hull in the model inputs (the attr ``extrapolation`` says which test was used).

Model terms (and the whole model JSON) go in each variable's attrs; provenance (campaign,
tunnelsid version, creation time, grid) in the global attrs. Cells are evaluated block by
block (``Grid.blocks``) so that :func:`write_database` can stream grids far larger than
memory into netCDF or zarr.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import threading
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import xarray as xr
from scipy import stats

from .. import __version__
from .. import data as tsdata
from ..errors import BadInput
from ..model.bounds import BoundRule, noise_at
from ..model.linear import covariance_factor, covariance_variance
from ..outputs import atomic_dir, check_output
from ..tables import lookup
from ..terms import Term, design_matrix, is_name
from ..validate import json_plain
from .grid import RATES, Grid, load_grid
from .support import BlockCells, Support, make_support, model_variables


# --------------------------------------------------------------------------------------
# models
# --------------------------------------------------------------------------------------
def load_model(source: Any) -> Any:
    """A model object from a Model-like object, a JSON dict, JSON text or a MODEL.json path.

    Plain least-squares models become :class:`tunnelsid.model.Model`; JSON with a ``kind``
    of ``partitioned`` / ``increment`` (or the a, b, static parts of an indicial model) goes
    to the matching class.
    """
    if hasattr(source, "predict"):
        return source

    obj, what = tsdata.read_json_object(source, "model")
    try:
        return _model_from_json(obj)
    except BadInput as exc:  # name the file the bad model came from
        text = str(exc)
        if what != "model" and text.startswith("model: "):
            raise BadInput(f"{what}: {text[len('model: ') :]}") from None
        raise


def _model_from_json(obj: dict[str, Any]) -> Any:
    from ..model import Model

    kind = obj.get("kind")
    if kind == "increment":
        from .prior import IncrementModel

        return IncrementModel.from_json(obj)
    if kind == "partitioned" or "partitions" in obj:
        from ..model.partitioned import PartitionedModel

        return PartitionedModel.from_json(obj)
    if {"a", "b", "static"} <= set(obj):
        from ..model.indicial import IndicialModel

        return IndicialModel.from_json(obj)
    return Model.from_json(obj)


def _is_linear(model: Any) -> bool:
    return all(hasattr(model, a) for a in ("terms", "coefficients", "covariance", "sigma"))


def _strip(term: Term, rate: str) -> Term:
    """``term`` with one plain factor ``rate`` removed (term = rate * result)."""
    return Term(tuple(f for f in term.factors if not (f.var == rate and f.knot is None)))


@dataclass
class _LinearPart:
    """sum_j c_j term_j with covariance A A'; its bound by the model's
    :class:`~tunnelsid.model.bounds.BoundRule` (``noise``: with the noise of a new point,
    prediction, or without, confidence)."""

    terms: list[Term]
    coefficients: np.ndarray
    factor: np.ndarray  # A, A A' = Cov of these coefficients
    rule: BoundRule
    noise: bool
    #: the model's weight rule (``info['weights']``): the noise of a new point at each cell
    weights: Mapping[str, Any] | None = None
    level: float = 0.95

    def evaluate(self, cells: Mapping[str, np.ndarray], n: int, bounds: bool):
        if not self.terms:
            X = np.zeros((n, 0))
        elif isinstance(cells, BlockCells):
            X = cells.design(self.terms)
        else:
            X = design_matrix(self.terms, cells)
        y = self.coefficients @ X.T
        if not bounds:
            return y, None
        cov_var = covariance_variance(X, self.factor)
        noise_var: float | np.ndarray = 0.0
        log_noise_var: float | np.ndarray = 0.0
        if self.noise:
            from ..model.weights import VARIANCE_VARIABLE, log_noise_variance

            given = {k: np.broadcast_to(cells[k], (n,)) for k in cells if k == VARIANCE_VARIABLE}
            noise_var = np.asarray(noise_at(self.rule.sigma, self.weights, given)) ** 2
            log_noise_var = log_noise_variance(self.weights, given)
        t = self.rule.t(self.level, cov_var, noise_var, log_noise_var)
        return y, t * np.sqrt(self.rule.variance(cov_var, noise_var))

    def noise_text(self, grid_inputs: Sequence[str]) -> str:
        """At what noise the prediction bounds are (for the bounds' attrs)."""
        from ..model.weights import VARIANCE_VARIABLE, noise_scale

        frame = {VARIANCE_VARIABLE: np.ones(1)} if VARIANCE_VARIABLE in grid_inputs else {}
        return noise_scale(self.weights, frame)[1]


@dataclass
class _OpaquePart:
    """A model known only by predict/interval (partitioned models, increment models)."""

    model: Any
    level: float
    zero: tuple[str, ...]

    def evaluate(self, cells: Mapping[str, np.ndarray], n: int, bounds: bool):
        cells = pd.DataFrame({k: cells[k] for k in cells})
        for r in self.zero:
            cells[r] = 0.0
        y = np.asarray(self.model.predict(cells), dtype=float).reshape(-1)
        if not bounds:
            return y, None
        if not hasattr(self.model, "interval"):
            return y, np.full(n, np.nan)
        lo, hi = self.model.interval(cells, self.level, "prediction")
        return y, 0.5 * (np.asarray(hi, dtype=float) - np.asarray(lo, dtype=float)).reshape(-1)


@dataclass
class _Variable:
    """One database variable: the parts that sum into it and its metadata."""

    name: str
    response: str
    kind: str  # "value" | "derivative"
    rate: str | None
    parts: list[Any] = field(default_factory=list)
    models: list[Any] = field(default_factory=list)


# --------------------------------------------------------------------------------------
# the plan: what every cell of the database is computed from
# --------------------------------------------------------------------------------------
@dataclass
class DatabasePlan:
    """Everything needed to evaluate any block of the grid; built by :func:`plan_database`."""

    grid: Grid
    variables: list[_Variable]
    support: Support
    level: float | None
    attrs: dict[str, Any]
    tables: list[_Table] = field(default_factory=list)

    @property
    def names(self) -> list[str]:
        """Data variable names in output order."""
        out = []
        for v in self.variables:
            out.append(v.name)
            if self.level is not None:
                out += [f"{v.name}_lower", f"{v.name}_upper"]
        return out + [t.name for t in self.tables] + ["extrapolated"]

    def evaluate_block(self, block: tuple[slice, ...]) -> dict[str, np.ndarray]:
        """Every data variable on ``block``, each shaped like the block."""
        cells = BlockCells(self.grid, block)
        shape, n = cells.shape, cells.n
        out: dict[str, np.ndarray] = {}
        bounds = self.level is not None
        for var in self.variables:
            y = np.zeros(n)
            hw2 = np.zeros(n) if bounds else None
            for part in var.parts:
                yi, hi = part.evaluate(cells, n, bounds)
                y += yi
                if bounds:
                    hw2 += hi**2
            out[var.name] = y.reshape(shape)
            if bounds:
                hw = np.sqrt(hw2)
                out[f"{var.name}_lower"] = (y - hw).reshape(shape)
                out[f"{var.name}_upper"] = (y + hw).reshape(shape)
        for table in self.tables:
            out[table.name] = table.evaluate(cells).reshape(shape)
        out["extrapolated"] = self.support.extrapolated(cells, n).astype(np.int8).reshape(shape)
        return out

    def variable_attrs(self) -> dict[str, dict[str, Any]]:
        """units, long_name and model attrs of every data variable."""
        out: dict[str, dict[str, Any]] = {}
        pct = None if self.level is None else f"{100 * self.level:g} %"
        for var in self.variables:
            base = tsdata.VARIABLES.get(var.response, ("1", var.response))[1]
            terms = "; ".join(
                ", ".join(str(t) for t in getattr(m, "terms", [])) or type(m).__name__
                for m in var.models
            )
            model_json = json.dumps(
                json_plain([m.to_json() if hasattr(m, "to_json") else repr(m) for m in var.models])
            )
            if var.kind == "value":
                long_name = base
                interval = "prediction"
            else:
                long_name = f"d {var.response} / d {var.rate} (damping derivative of {base})"
                interval = "confidence"
            out[var.name] = {
                "units": "1",
                "long_name": long_name,
                "response": var.response,
                "model_terms": terms,
                "model_json": model_json,
            }
            if var.kind == "derivative":
                out[var.name]["rate"] = str(var.rate)
            conf = confirmation_attrs(var.models) if var.kind == "value" else {}
            out[var.name].update(conf)
            if pct is not None:
                for side in ("lower", "upper"):
                    out[f"{var.name}_{side}"] = {
                        "units": "1",
                        "long_name": f"{side} bound of the {pct} {interval} interval of {var.name}",
                        "interval": interval,
                        "level": float(self.level),
                    }
                    noisy = next(
                        (p for p in var.parts if isinstance(p, _LinearPart) and p.noise), None
                    )
                    if noisy is not None and var.kind == "value":
                        inputs = [d.name for d in self.grid.dims] + list(self.grid.fixed)
                        out[f"{var.name}_{side}"]["prediction_noise"] = noisy.noise_text(inputs)
                    if "confirmation_coverage_95" in conf:
                        out[f"{var.name}_{side}"]["confirmation_coverage_95"] = conf[
                            "confirmation_coverage_95"
                        ]
        for table in self.tables:
            out[table.name] = tsdata.cf_attrs(table.name, table.attrs)
        out["extrapolated"] = {
            "units": "1",
            "long_name": "cell outside the data's support (extrapolation)",
            "flag_values": np.array([0, 1], dtype=np.int8),
            "flag_meanings": "inside_support extrapolated",
            "extrapolation": self.support.description,
        }
        return out

    def coords(self) -> dict[str, tuple[str, np.ndarray, dict[str, str]]]:
        out = {}
        for d in self.grid.dims:
            long_name = tsdata.VARIABLES.get(d.name, ("", d.name))[1]
            attrs = {"units": tsdata.normalise_units(d.units), "long_name": long_name}
            out[d.name] = (d.name, d.values, attrs)
        return out


def confirmation_attrs(models: Sequence[Any]) -> dict[str, Any]:
    """netCDF attrs stating the confirmation statistics of the first of ``models`` that has
    them (the model a value's bounds come from); {} when none was confirmed."""
    c = next((m.confirmation for m in models if getattr(m, "confirmation", None)), None)
    if not c or not c.get("n"):
        return {}
    out: dict[str, Any] = {"confirmation_n": int(c["n"])}
    for key in ("rms", "expected_rms", "coverage_95", "p_value", "p_coverage"):
        if c.get(key) is not None:
            out[f"confirmation_{key}"] = float(c[key])
    fails = bool(c.get("fails_between_points"))
    out["confirmation_fails_between_points"] = np.int8(fails)
    verdict = (
        "the model fails between the tested points: these bounds do not hold there"
        if fails
        else "consistent with the bounds"
    )
    out["confirmation"] = (
        f"{c['n']} held-out confirmation points: rms error {c['rms']:.3g},"
        f" {100 * c['coverage_95']:.0f} % inside the 95 % prediction intervals; {verdict}"
    )
    return out


def plan_database(
    models: Sequence[Any] | Any,
    grid: Any,
    *,
    level: float | None = 0.95,
    provenance: Mapping[str, Any] | None = None,
    support: Any = None,
) -> DatabasePlan:
    """Check the models against the grid and decide every database variable.

    ``models``: Model objects (or anything :func:`load_model` reads), several per response to
    sum. ``support``: the tunnel points (DataFrame, Dataset or path) whose convex hull marks
    the interpolation region; without it the box of the models' ``ranges`` is used.
    """
    grid = load_grid(grid)
    if not isinstance(models, (list, tuple)):
        models = [models]
    if not models:
        raise BadInput("database: give at least one model")
    if level is not None and not (0.0 < float(level) < 1.0):
        raise BadInput(f"database: level {level!r} must be between 0 and 1")
    if support is not None:  # confirmation points were fitted by no model: not its support
        support, _ = tsdata.split_confirmation(tsdata.to_frame(support))
    variables: dict[str, _Variable] = {}
    loaded, indicial = [], []
    for source in models:
        m = load_model(source)
        (indicial if _is_indicial(m) else loaded).append(m)
    given = grid
    references = covariate_references(loaded, grid, support)
    if references:
        from dataclasses import replace

        grid = replace(grid, fixed={**grid.fixed, **{k: v for k, (v, _) in references.items()}})
    inputs = grid.inputs()
    for model in loaded:
        response = str(getattr(model, "response", ""))
        if not response:
            raise BadInput(f"database: model {model!r} has no response name")
        if not is_name(response):  # it names the database's variables (netCDF, DAVE-ML IDs)
            raise BadInput(
                f"database: model response {response!r}: expected a variable name"
                " (a letter or _, then letters, digits, _)"
            )
        needed = model_variables(model)
        rates = [v for v in needed if v in RATES and v not in inputs]
        missing = [v for v in needed if v not in inputs and v not in RATES]
        if missing:
            raise BadInput(
                f"database: model of {response} needs {missing[0]!r}, which is neither a"
                f" [grid.{missing[0]}] dimension nor a [fixed] value in {grid.source}"
            )
        value = variables.setdefault(response, _Variable(response, response, "value", None))
        value.models.append(model)
        if _is_linear(model):
            _add_linear(model, value, rates, variables, level)
        else:
            value.parts.append(_OpaquePart(model, level or 0.95, tuple(rates)))
    tables: list[_Table] = []
    for model in indicial:
        tables += _indicial_tables(model, given, variables, level)
    support_obj = make_support(loaded + indicial, inputs - set(references), support)
    attrs = _provenance(loaded + indicial, given, provenance, level)
    for k, (v, why) in references.items():
        attrs[f"reference_{k}"] = float(v)
        attrs[f"reference_{k}_source"] = why
    return DatabasePlan(grid, list(variables.values()), support_obj, level, attrs, tables)


def covariate_references(
    models: Sequence[Any], grid: Grid, support: Any = None
) -> dict[str, tuple[float, str]]:
    """Reference values of the covariates the models use that the grid neither tabulates nor
    fixes: ``{name: (value, where it comes from)}`` (see the module doc). Rates and factors
    are left to the caller (a rate becomes a damping derivative; a factor must be given)."""
    inputs = grid.inputs()
    frame = None if support is None else tsdata.to_frame(support)
    out: dict[str, tuple[float, str]] = {}
    for m in models:
        for v in model_variables(m):
            if v in inputs or v in RATES or v in out:
                continue
            if tsdata.variable_role(frame, v) == "factor":
                continue
            if v == "sweep":
                out[v] = (0.0, "no approach direction (the mean of the up and down branches)")
            elif frame is not None and v in frame.columns and frame[v].notna().any():
                n = int(frame[v].notna().sum())
                out[v] = (float(frame[v].mean()), f"mean of the {n} tunnel points")
            elif v in ((getattr(m, "info", None) or {}).get("means") or {}):
                out[v] = (float(m.info["means"][v]), "mean over the model's fitted points")
            elif v in (getattr(m, "ranges", None) or {}):
                lo, hi = m.ranges[v]
                out[v] = (0.5 * (float(lo) + float(hi)), "midpoint of the model's fitted range")
    return out


def _is_indicial(model: Any) -> bool:
    return hasattr(model, "to_xarray") and all(hasattr(model, k) for k in ("a", "b", "static"))


@dataclass
class _Table:
    """A variable tabulated on one grid dimension (an indicial model's a, b, C_q over alpha),
    broadcast over the others; evaluated at cells by the one table lookup
    (:func:`tunnelsid.tables.lookup`: linear, exact at the nodes, held at the ends)."""

    name: str
    dim: str
    x: np.ndarray
    y: np.ndarray
    attrs: dict[str, Any]

    def evaluate(self, cells: Mapping[str, np.ndarray]) -> np.ndarray:
        if isinstance(cells, BlockCells):
            y = lookup([self.x], self.y, [cells.column(self.dim)])
            return np.broadcast_to(y, cells.shape).reshape(-1)
        return lookup([self.x], self.y, [cells[self.dim]])


@dataclass
class _TablePart:
    """A value part from a table with a standard deviation: y +- z std (normal quantile)."""

    mean: _Table
    std: _Table | None
    z: float

    def evaluate(self, cells: Mapping[str, np.ndarray], n: int, bounds: bool):
        y = self.mean.evaluate(cells)
        if not bounds:
            return y, None
        return y, self.z * (self.std.evaluate(cells) if self.std else np.zeros(n))


def _indicial_tables(model: Any, grid: Grid, variables: dict, level) -> list[_Table]:
    """The indicial model's ``to_xarray`` tables on the grid's alpha breakpoints.

    Its static part becomes the value of the response only when no static model of that
    response was given (a static model and the indicial static part would count twice).
    """
    if "alpha" not in grid.names:
        raise BadInput(
            f"database: the indicial model of {model.response} is tabulated on alpha;"
            " the grid needs [grid.alpha]"
        )
    alpha = grid.dim("alpha").values
    tab = model.to_xarray(alpha, **grid.fixed)
    out = []
    for name, da in tab.data_vars.items():
        if da.dims != ("alpha",):
            raise BadInput(f"database: indicial table {name} is not on alpha alone")
        out.append(
            _Table(str(name), "alpha", alpha, np.asarray(da.values, dtype=float), dict(da.attrs))
        )
    response = str(model.response)
    static = f"{response}_static"
    if response not in variables and static in tab:
        std = next((t for t in out if t.name == f"{static}_std"), None)
        mean = next(t for t in out if t.name == static)
        z = float(stats.norm.ppf(0.5 + (level or 0.95) / 2.0))
        var = _Variable(response, response, "value", None, [_TablePart(mean, std, z)], [model])
        variables[response] = var
    return out


def _add_linear(model, value: _Variable, rates, variables, level) -> None:
    terms = list(model.terms)
    coef = np.asarray(model.coefficients, dtype=float)
    cov = np.asarray(model.covariance, dtype=float)
    lev = 0.95 if level is None else float(level)
    rate_set = set(rates)
    static_idx = [j for j, term in enumerate(terms) if not rate_set & set(term.variables)]
    first = not value.parts  # the noise of a new point enters once, from the first model
    if static_idx or first:
        value.parts.append(
            _LinearPart(
                [terms[j] for j in static_idx],
                coef[static_idx],
                covariance_factor(cov[np.ix_(static_idx, static_idx)]),
                BoundRule.of(model, "prediction" if first else "confidence"),
                first,
                (getattr(model, "info", None) or {}).get("weights"),
                lev,
            )
        )
    # a damping derivative's bounds: x' Cov x of its coefficients at the model's t_dof (the
    # model error is measured on the values, not on their derivatives)
    derivative = BoundRule.plain(model)
    for rate in rates:
        idx = [j for j, term in enumerate(terms) if rate in term.variables]
        for j in idx:
            term = terms[j]
            other = rate_set & set(term.variables) - {rate}
            if (
                term.power_of(rate) != 1
                or other
                or any(f.var == rate and f.knot is not None for f in term.factors)
            ):
                raise BadInput(
                    f"database: term {str(term)!r} of {model.response} is not linear in {rate};"
                    f" put {rate} on the grid ([grid.{rate}]) to tabulate it"
                )
        name = f"{model.response}_{rate}"
        var = variables.setdefault(name, _Variable(name, model.response, "derivative", rate))
        var.models.append(model)
        var.parts.append(
            _LinearPart(
                [_strip(terms[j], rate) for j in idx],
                coef[idx],
                covariance_factor(cov[np.ix_(idx, idx)]),
                derivative,
                False,
                level=lev,
            )
        )


def _provenance(models, grid: Grid, provenance, level) -> dict[str, Any]:
    prov = dict(provenance or {})
    attrs: dict[str, Any] = {
        "title": "tunnelsid aerodynamic database",
        "Conventions": tsdata.CONVENTIONS,
        "history": tsdata.history_line(
            f"database of {len(list(models))} models on a {' x '.join(map(str, grid.shape))}"
            f" grid ({', '.join(grid.names)})"
        ),
        "tunnelsid_version": __version__,
        "created": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "campaign": str(prov.pop("campaign", "")),
        "responses": ", ".join(dict.fromkeys(str(m.response) for m in models)),
        "grid": json.dumps(grid.to_dict()),
        "interval_level": float(level) if level is not None else "none",
    }
    for k, v in grid.reference.items():
        attrs[{"S": "reference_area_m2", "b": "reference_span_m", "c": "reference_chord_m"}[k]] = v
    for k, v in grid.fixed.items():
        attrs[f"fixed_{k}"] = float(v)
    for k, v in prov.items():
        attrs[str(k)] = v if isinstance(v, (str, int, float)) else json.dumps(v, default=str)
    return attrs


# --------------------------------------------------------------------------------------
# building in memory and streaming to disk
# --------------------------------------------------------------------------------------
def build_database(
    models: Sequence[Any] | Any,
    grid: Any,
    *,
    level: float | None = 0.95,
    provenance: Mapping[str, Any] | None = None,
    support: Any = None,
) -> xr.Dataset:
    """Evaluate ``models`` on ``grid`` into an in-memory database (see the module docstring).

    ``level=None`` skips the interval bounds. For grids larger than memory use
    :func:`write_database` (same result, streamed block by block).
    """
    plan = plan_database(models, grid, level=level, provenance=provenance, support=support)
    shape = plan.grid.shape
    arrays = {
        n: np.empty(shape, dtype=np.int8 if n == "extrapolated" else float) for n in plan.names
    }
    for block in plan.grid.blocks():
        for n, v in plan.evaluate_block(block).items():
            arrays[n][block] = v
    return _assemble(plan, arrays)


def _assemble(plan: DatabasePlan, arrays: Mapping[str, np.ndarray]) -> xr.Dataset:
    dims = plan.grid.names
    vattrs = plan.variable_attrs()
    data_vars = {n: (dims, arrays[n], vattrs[n]) for n in plan.names}
    coords = {k: (d, v, a) for k, (d, v, a) in plan.coords().items()}
    return xr.Dataset(data_vars, coords=coords, attrs=dict(plan.attrs))


def write_database(
    models: Sequence[Any] | Any,
    grid: Any,
    path: str | os.PathLike,
    *,
    format: str | None = None,
    level: float | None = 0.95,
    provenance: Mapping[str, Any] | None = None,
    support: Any = None,
    progress: Callable[[int, int], None] | None = None,
    client: Any = None,
    force: bool = False,
) -> Path:
    """Evaluate ``models`` on ``grid`` block by block straight into a netCDF or zarr store.

    Memory stays at one block (``[evaluation] chunk_cells`` cells) whatever the grid size.
    The store appears complete or not at all (written beside, then renamed). ``progress``
    is called with (cells done, cells total) after each block (or group of blocks).
    ``client``: a ``distributed.Client``; a zarr store is then filled by the cluster's
    workers in parallel (each writes whole chunks; the workers must see ``path``).
    An existing ``path`` that is not an earlier database of that format is refused before
    anything is computed, unless ``force`` (:func:`tunnelsid.outputs.check_output`).
    """
    path = Path(path)
    fmt = format or ("zarr" if path.suffix.lower() == ".zarr" else "netcdf")
    if fmt in ("netcdf", "zarr"):
        check_output(path, fmt, force=force, what="database output")
    plan = plan_database(models, grid, level=level, provenance=provenance, support=support)
    if fmt == "netcdf":
        if client is not None:
            raise BadInput(f"database output {path}: parallel writes need a .zarr store")
        _stream_netcdf(plan, path, progress)
    elif fmt == "zarr":
        _stream_zarr(plan, path, progress, client, force)
    else:
        raise BadInput(f"database output {path}: format {fmt!r}, expected netcdf or zarr")
    return path


def _nc_attr(value: Any) -> Any:
    if isinstance(value, (str, int, float, np.ndarray, np.generic)):
        return value
    return json.dumps(json_plain(value, nonfinite="keep"))


#: Serialises this package's netCDF/HDF5 file access between threads of one process (dask
#: workers run as threads with processes=False). The HDF5 C library is not thread-safe and
#: xarray does not lock metadata reads; taken before xarray's own lock, never after it.
NETCDF_IO_LOCK = threading.RLock()


def _netcdf_lock():
    """xarray's lock around netCDF4/HDF5 calls, so direct netCDF4 writes respect it too."""
    try:
        from xarray.backends.netCDF4_ import NETCDF4_PYTHON_LOCK

        return NETCDF4_PYTHON_LOCK
    except ImportError:  # pragma: no cover - other xarray layouts
        return threading.Lock()


def _stream_netcdf(plan: DatabasePlan, path: Path, progress) -> None:
    import netCDF4

    grid = plan.grid
    vattrs = plan.variable_attrs()
    blocks = grid.blocks()
    # HDF5 chunks: the [grid.<dim>] chunk lengths if given, else the evaluation block shape,
    # so that every block write fills whole chunks (no read-modify-write of a huge chunk)
    block_shape = tuple(s.stop - s.start for s in blocks[0])
    chunks = tuple(d.chunk or b for d, b in zip(grid.dims, block_shape, strict=True))
    total, done = grid.n_cells, 0
    xr_lock = _netcdf_lock()

    class _Both:
        def __enter__(self):
            NETCDF_IO_LOCK.acquire()
            xr_lock.acquire()

        def __exit__(self, *exc):
            xr_lock.release()
            NETCDF_IO_LOCK.release()

    lock = _Both()
    with tsdata.atomic_path(path) as tmp:
        with lock:
            nc = netCDF4.Dataset(tmp, "w", format="NETCDF4")
        try:
            with lock:
                for d in grid.dims:
                    nc.createDimension(d.name, d.size)
                for name, (dim, values, attrs) in plan.coords().items():
                    v = nc.createVariable(name, "f8", (dim,))
                    v[:] = values
                    v.setncatts(attrs)
                for name in plan.names:
                    dtype = "i1" if name == "extrapolated" else "f8"
                    v = nc.createVariable(name, dtype, grid.names, chunksizes=chunks)
                    v.setncatts({k: _nc_attr(a) for k, a in vattrs[name].items()})
                nc.setncatts({k: _nc_attr(a) for k, a in plan.attrs.items()})
            for block in blocks:
                values = plan.evaluate_block(block)  # numerics outside the lock
                with lock:
                    for name, arr in values.items():
                        nc.variables[name][block] = arr
                done += arr.size
                if progress is not None:
                    progress(done, total)
        finally:
            with lock:
                nc.close()


def _zarr_template(plan: DatabasePlan, blocks: list[tuple[slice, ...]]) -> xr.Dataset:
    """The store's layout, lazily zero: zarr chunks are the evaluation blocks' shape, so
    every block write (from any worker) fills whole chunks of its own."""
    import dask.array as da

    grid = plan.grid
    chunk = tuple(s.stop - s.start for s in blocks[0])
    vattrs = plan.variable_attrs()
    template = {
        n: (
            grid.names,
            da.zeros(grid.shape, chunks=chunk, dtype=np.int8 if n == "extrapolated" else float),
            vattrs[n],
        )
        for n in plan.names
    }
    coords = {k: (d, v, a) for k, (d, v, a) in plan.coords().items()}
    return xr.Dataset(template, coords=coords, attrs=dict(plan.attrs))


def write_zarr_blocks(plan: DatabasePlan, store: str, blocks: list[tuple[slice, ...]]) -> int:
    """Evaluate ``blocks`` and write them into their regions of an existing zarr ``store``;
    returns the number of cells written (the dask task of a parallel build)."""
    names = plan.grid.names
    cells = 0
    for block in blocks:
        values = plan.evaluate_block(block)
        region = {d: s for d, s in zip(names, block, strict=True)}
        part = xr.Dataset({n: (names, v) for n, v in values.items()})
        part.to_zarr(store, region=region, zarr_format=2, consolidated=False)
        cells += next(iter(values.values())).size
    return cells


def _stream_zarr(
    plan: DatabasePlan, path: Path, progress, client: Any = None, force: bool = False
) -> None:
    grid = plan.grid
    blocks = grid.blocks()
    total, done = grid.n_cells, 0
    with atomic_dir(path, kind="zarr", force=force) as tmp:
        # metadata (consolidated) first; the region writes below only fill chunks
        _zarr_template(plan, blocks).to_zarr(
            tmp, compute=False, mode="w", zarr_format=2, consolidated=True
        )
        if client is None:
            for block in blocks:
                done += write_zarr_blocks(plan, str(tmp), [block])
                if progress is not None:
                    progress(done, total)
            return
        from distributed import as_completed

        n_tasks = max(1, min(len(blocks), 4 * _n_workers(client)))
        groups = [blocks[k::n_tasks] for k in range(n_tasks)]
        shared = client.scatter(plan, broadcast=True)
        futures = [
            client.submit(write_zarr_blocks, shared, str(tmp), g, pure=False) for g in groups
        ]
        for fut in as_completed(futures):
            done += fut.result()
            if progress is not None:
                progress(done, total)


def _n_workers(client: Any) -> int:
    try:
        return max(1, len(client.scheduler_info().get("workers", {})))
    except Exception:  # noqa: BLE001 - any client that cannot say: one task per block group
        return 1


__all__ = [
    "DatabasePlan",
    "build_database",
    "load_model",
    "plan_database",
    "write_database",
    "write_zarr_blocks",
]
