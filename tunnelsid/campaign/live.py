"""The live model: refit as the campaign runs, report PSE and where the prediction variance
is highest, and decide the stop rules (sequential MDOE).

Every ``live.every`` data points the model terms are fitted by ``tunnelsid.model.fit_terms``
(the one least-squares fit: its PSE, noise from replicates, covariance) on the points so far.
The scaled prediction variance ``v(x) = x' (X'X)^-1 x`` is evaluated over a quasi-random
cover of the factor box; its maximum says where the next points help most.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import pandas as pd
import xarray as xr

from ..errors import BadInput
from ..terms import Term, design_matrix, model_terms


def live_terms(model: Any, factors: Sequence[str], design_obj: Any = None) -> list[Term]:
    """The live model's terms: the design's model, a named model, or an explicit list."""
    if model == "design":
        terms = getattr(design_obj, "terms", None)
        if terms:
            return list(terms)
        return model_terms(list(factors), "quadratic")
    return model_terms(list(factors), model)


def candidate_points(
    ranges: Mapping[str, Sequence[float]], design_obj: Any = None, n: int = 512, seed: int = 0
) -> pd.DataFrame:
    """Points covering the test region, for the variance search: the design's own feasible
    region sample (constraints honoured) when there is a Design, else a scrambled Sobol cover
    of the factor box plus its corners."""
    space = getattr(design_obj, "factors", None)
    if space is not None and hasattr(space, "sample"):
        U = space.sample(n, np.random.default_rng(seed))
        return pd.DataFrame(space.decode(U), columns=list(space.names))
    from scipy.stats import qmc

    names = list(ranges)
    lo = np.array([ranges[k][0] for k in names], dtype=float)
    hi = np.array([ranges[k][1] for k in names], dtype=float)
    u = qmc.Sobol(d=len(names), scramble=True, seed=seed).random(n)
    corners = np.array(np.meshgrid(*[[0.0, 1.0]] * len(names))).reshape(len(names), -1).T
    return pd.DataFrame(lo + np.vstack([u, corners]) * (hi - lo), columns=names)


def live_fit(
    data: xr.Dataset | pd.DataFrame,
    responses: Sequence[str],
    terms: Sequence[Term],
    candidates: pd.DataFrame,
) -> dict[str, Any]:
    """Fit every response on the points so far; the variance search over ``candidates``.

    Returns ``{"n_points", "models": {response: {pse, rms_fit, noise_sigma, r2, ...}},
    "max_variance": {"where": {factor: value}, "v": x'(X'X)^-1 x}}``; a response that cannot
    be fitted yet (too few points) carries ``{"error": "..."}``.
    """
    from ..model import fit_terms

    frame = data if isinstance(data, pd.DataFrame) else _frame(data)
    out: dict[str, Any] = {"n_points": int(len(frame)), "models": {}, "max_variance": None}
    models = {}
    for r in responses:
        if r not in frame.columns:
            out["models"][r] = {"error": f"no column {r!r}"}
            continue
        try:
            m = fit_terms(frame, r, list(terms), exclude_nonfinite=True)
        except BadInput as exc:
            out["models"][r] = {"error": str(exc)}
            continue
        models[r] = m
        out["models"][r] = {
            "pse": m.pse,
            "rms_fit": m.rms_fit,
            "noise_sigma": m.noise_sigma,
            "r2": m.r2,
            "n_points": m.n_points,
            "terms": [str(t) for t in m.terms],
        }
    if models:
        X = design_matrix(list(terms), frame)
        X = X[np.all(np.isfinite(X), axis=1)]
        try:
            xtx_inv = np.linalg.inv(X.T @ X)
        except np.linalg.LinAlgError:
            xtx_inv = None
        if xtx_inv is not None:
            cand = candidates
            Xc = design_matrix(list(terms), cand)
            v = np.einsum("ij,jk,ik->i", Xc, xtx_inv, Xc)
            i = int(np.argmax(v))
            out["max_variance"] = {
                "where": {k: float(cand.iloc[i][k]) for k in cand.columns},
                "v": float(v[i]),
                "v_mean": float(np.mean(v)),
            }
    return out


def targets_met(report: Mapping[str, Any], targets: Mapping[str, float]) -> bool:
    """True when every targeted response has a fitted model with PSE <= its target."""
    if not targets:
        return False
    for r, target in targets.items():
        m = report.get("models", {}).get(r)
        if not m or "pse" not in m or not (m["pse"] <= target):
            return False
    return True


def _frame(ds: xr.Dataset) -> pd.DataFrame:
    return pd.DataFrame({str(k): v.values for k, v in ds.data_vars.items() if v.dims == ("point",)})
