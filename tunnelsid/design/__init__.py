"""Experiment design: MDOE test matrices with honest figures of merit, and dynamic inputs.

``design(spec) -> Design`` builds a test matrix from a CONVENTIONS design spec (dict, TOML
path or TOML text); ``augment(existing, spec_or_design, n_new, criterion)`` proposes the next
runs of a sequential test; :mod:`tunnelsid.design.dynamic` makes forced-oscillation, ramp,
Schroeder-sweep and multisine inputs.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pandas as pd

from .._stage import make_callable
from ..errors import BadInput
from ..validate import json_plain
from .coded import CodedModel, compile_terms
from .core import KINDS, Design, build, load_spec
from .space import FactorSpace, space_from_spec
from .spacefill import confirmation_points

__all__ = [
    "KINDS",
    "Design",
    "FactorSpace",
    "assess",
    "augment",
    "confirmation_points",
    "design",
    "load_spec",
]


def design(spec: Any, **overrides: Any) -> Design:
    """A test matrix and its figures of merit from a design spec (dict, TOML path or text).

    Keyword arguments override keys of the spec's ``[design]`` table, e.g.
    ``design("designs/mdoe_static.toml", seed=2, runs=20)``.
    """
    if overrides:
        spec = load_spec(spec)
        spec = {**spec, "design": {**(spec.get("design") or {}), **overrides}}
    return build(spec)


def _space_model(spec_or_design: Any) -> tuple[FactorSpace, CodedModel]:
    from ..terms import model_terms

    if isinstance(spec_or_design, Design):
        return spec_or_design.factors, compile_terms(spec_or_design.terms, spec_or_design.factors)
    spec = load_spec(spec_or_design)
    table = spec.get("design") or {}
    space = space_from_spec(
        spec.get("factors", table.get("factors")),
        table.get("constraints", spec.get("constraints")),
    )
    terms = model_terms(space.names, table.get("model", "quadratic"))
    return space, compile_terms(terms, space)


def _coded_runs(existing: Any, space: FactorSpace, what: str) -> tuple[pd.DataFrame, np.ndarray]:
    """The factor settings of ``existing`` runs in coded units (``<name>_set`` preferred)."""
    if not isinstance(existing, pd.DataFrame):
        from ..data import to_frame

        existing = to_frame(existing)
    cols = []
    for name in space.names:
        col = f"{name}_set" if f"{name}_set" in existing.columns else name
        if col not in existing.columns:
            raise BadInput(f"{what}: the runs have no column {name!r}")
        cols.append(col)
    X = existing[cols].to_numpy(dtype=float)
    if not np.all(np.isfinite(X)):
        raise BadInput(f"{what}: the runs hold missing or non-finite factor values")
    return existing, (space.code(X) if len(X) else np.empty((0, space.k)))


def assess(matrix: Any, spec_or_design: Any, power: dict | None = None) -> dict[str, Any]:
    """Figures of merit of an existing test matrix (a legacy polar set, a hand-made matrix).

    ``matrix``: a DataFrame, Dataset or CSV/netCDF path with the factor columns; the model
    and region come from the spec or Design. ``power``: ``{"effect", "sigma"[, "alpha",
    "target"]}``. Returns the same figures as ``Design.figures``.
    """
    from .core import _power
    from .merit import figures_of_merit

    space, model = _space_model(spec_or_design)
    _, U = _coded_runs(matrix, space, "assess")
    outside = ~(space.in_box(U, limits=True) & space.feasible(U))
    figs = figures_of_merit(model, space, U, power=_power(power))
    figs["n_outside_region"] = int(outside.sum())
    return json_plain(figs)


def augment(
    existing: pd.DataFrame,
    spec_or_design: Any,
    n_new: int,
    criterion: str = "d",
    *,
    seed: int = 1,
    starts: int = 6,
) -> pd.DataFrame:
    """The ``n_new`` runs that best add to ``existing`` for the D or I criterion.

    ``existing``: the runs taken so far (factor columns; commanded ``<name>_set`` columns are
    used where present). The model and region come from the spec or Design. The new runs are
    chosen by coordinate exchange with the existing ones held fixed in X'X, so they go where
    the prediction variance of the current matrix is highest (D) or where they lower its
    average most (I). Returns only the new runs: factor columns, ``run_order``, ``block``
    (one past the existing), ``replicate``, ``point`` (an existing id where a new run repeats
    an existing point), ``check_standard`` (0) and ``variance_before`` (f'(X'X)^-1 f at the
    new run under the existing matrix, in units of sigma^2; null where it was singular).
    """
    from .merit import region
    from .optimal import coordinate_exchange

    if isinstance(n_new, bool) or not isinstance(n_new, (int, np.integer)) or n_new < 1:
        raise BadInput(f"augment: n_new = {n_new!r}: expected a positive integer")
    criterion = str(criterion).lower()
    if criterion not in ("d", "i"):
        raise BadInput(f"augment: criterion {criterion!r}: expected 'd' or 'i'")
    space, model = _space_model(spec_or_design)
    existing, U_old = _coded_runs(existing, space, "augment")
    rng = np.random.default_rng(seed)
    W = region(model, space, seed).moments if criterion == "i" else None
    res = coordinate_exchange(
        model, space, int(n_new), criterion, rng=rng, starts=starts, W=W, fixed=U_old
    )
    U = res.U
    F_old = model(U_old)
    try:
        A = np.linalg.inv(F_old.T @ F_old) if len(U_old) >= model.p else None
        if A is not None and np.linalg.matrix_rank(F_old) < model.p:
            A = None
    except np.linalg.LinAlgError:
        A = None
    Fn = model(U)
    var_before = np.einsum("ij,jk,ik->i", Fn, A, Fn) if A is not None else np.full(len(U), np.nan)
    out: dict[str, Any] = {}
    Xn = space.decode(U)
    for j, f in enumerate(space.factors):
        x = Xn[:, j]
        if f.is_discrete:
            lv = np.array(f.levels)
            x = lv[np.abs(x[:, None] - lv[None, :]).argmin(axis=1)]
        out[f.name] = np.round(x, 10)
    start = (
        int(existing["run_order"].max())
        if "run_order" in existing.columns and len(existing)
        else len(existing)
    )
    out["run_order"] = np.arange(start + 1, start + 1 + len(U))
    block = int(existing["block"].max()) + 1 if "block" in existing.columns and len(existing) else 1
    out["block"] = np.full(len(U), block)
    # point ids: reuse an existing id where the new run repeats an existing point
    keys_old = [tuple(r) for r in np.round(U_old, 9)]
    ids_old = (
        existing["point"].to_numpy(dtype=int)
        if "point" in existing.columns
        else np.arange(1, len(existing) + 1)
    )
    lookup = {k: int(i) for k, i in zip(keys_old, ids_old, strict=True)}
    counts: dict[int, int] = {}
    for i in ids_old:
        counts[int(i)] = counts.get(int(i), 0) + 1
    next_id = int(ids_old.max()) + 1 if len(ids_old) else 1
    points, reps = [], []
    for r in np.round(U, 9):
        key = tuple(r)
        if key not in lookup:
            lookup[key] = next_id
            next_id += 1
        pid = lookup[key]
        reps.append(counts.get(pid, 0))
        counts[pid] = counts.get(pid, 0) + 1
        points.append(pid)
    out["replicate"] = np.array(reps, dtype=int)
    out["point"] = np.array(points, dtype=int)
    out["check_standard"] = np.zeros(len(U), dtype=int)
    out["variance_before"] = var_before
    return pd.DataFrame(out)


make_callable(__name__, design)  # ts.design(spec) works after `import tunnelsid.design`
