"""Confirmation statistics: how a model predicts points it was not fitted to.

In-sample statistics (rms fit, PSE, PRESS, lack of fit on replicates) cannot see the error
of a model between the levels of a design. Confirmation points (held out of every fit, see
``tunnelsid.data.split_confirmation``) can: at each one the error ``e_i = y_i - yhat_i`` is
compared with the model's own 95 % prediction interval ``yhat_i +- t s_pred,i``,
``s_pred,i^2 = x_i' Cov x_i + s_x^2 + tau^2`` (:class:`tunnelsid.model.bounds.BoundRule`).

Two tests of "the errors are larger than the model's prediction intervals allow":

- joint: ``F = e' V^-1 e / n`` with ``V = X_c Cov X_c' + S`` the covariance of the
  confirmation errors under the model (they share the estimated coefficients; ``S`` the
  noise variances of the points, s^2 I for equal weights, plus the model error tau^2 I the
  intervals carry, :func:`tunnelsid.model.bounds.model_error`). With a correct model
  and normal noise ``F ~ F(n, dof)`` (s^2 is independent of the errors), dof that of the
  bounds' noise estimate (the residual's, or the pure error's);
  with a model error or a weight rule in the bounds, the Satterthwaite dof of the bounds'
  variance at the points' mean variance components (:meth:`BoundRule.dof_at`, approximate);
  ``sum (e_i / s_pred,i)^2`` is the chi-square of the issue's wording, reported as ``chi2``;
- coverage: the count of points inside their 95 % intervals against Binomial(n, 0.95),
  one-sided (too few inside); approximate, since the errors are weakly correlated.

The model "fails between the tested points" when either p-value is below ``level``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pandas as pd
from scipy import stats

from .. import data as tsdata
from ..errors import BadInput
from ..terms import design_matrix

#: Nominal level of the prediction intervals the coverage is counted in.
COVERAGE_LEVEL = 0.95
#: Default significance level of the two tests.
TEST_LEVEL = 0.01
#: At most this many points outside their interval are listed in the statistics.
MAX_LISTED = 10


def confirmation_errors(model: Any, rows: Any) -> pd.DataFrame:
    """Per confirmation point: the model's variables, ``observed``, ``predicted``, ``error``,
    ``s_pred`` (prediction standard error), ``s_noise`` (the noise of a new point there,
    :meth:`~tunnelsid.model.linear.Model.noise_at`), ``lower``/``upper`` (95 % prediction interval),
    ``z = error / s_pred`` and ``inside``. Rows with a non-finite value in the response or a
    model variable are dropped (``attrs["n_excluded"]`` counts them)."""
    frame = tsdata.to_frame(rows).reset_index(drop=True)
    needed = [model.response, *model.variables]
    missing = [c for c in needed if c not in frame.columns]
    if missing:
        raise BadInput(f"confirmation points: no column {missing[0]!r} (the model needs it)")
    values = frame[needed].to_numpy(dtype=float)
    ok = np.all(np.isfinite(values), axis=1)
    frame = frame.loc[ok].reset_index(drop=True)
    y = frame[model.response].to_numpy(dtype=float)
    predicted, s_pred, t = model.interval_parts(frame, COVERAGE_LEVEL, "prediction")
    lower, upper = predicted - t * s_pred, predicted + t * s_pred
    e = y - predicted
    with np.errstate(divide="ignore", invalid="ignore"):
        z = np.where(s_pred > 0, e / s_pred, np.inf * np.sign(e))
    out = frame[[v for v in model.variables]].copy()
    for label in ("matrix_point", "point"):  # the dataset's point id, the test matrix's
        if label in frame.columns and label not in out.columns:
            out.insert(0, label, frame[label].to_numpy())
    out["observed"] = y
    out["predicted"] = predicted
    out["error"] = e
    out["s_pred"] = s_pred
    out["s_noise"] = np.broadcast_to(np.asarray(model.noise_at(frame), dtype=float), y.shape)
    out["lower"] = lower
    out["upper"] = upper
    out["z"] = z
    out["inside"] = (y >= lower) & (y <= upper)
    out.attrs["n_excluded"] = int((~ok).sum())
    return out


def confirmation_statistics(
    model: Any, rows: Any, *, level: float = TEST_LEVEL, source: str = "campaign"
) -> dict[str, Any]:
    """The confirmation statistics of ``model`` on held-out ``rows`` (plain JSON types).

    Keys: ``n``, ``n_excluded``, ``rms`` (rms error), ``max_abs_error``, ``expected_rms``
    (sqrt of the mean s_pred^2: the rms error the model's own intervals claim),
    ``coverage_95`` (fraction inside the 95 % prediction intervals), ``n_inside_95``,
    ``chi2`` (sum z_i^2), ``F``, ``df`` ([n, dof]), ``p_value`` (joint test),
    ``p_coverage`` (binomial, too few inside), ``level``, ``fails_between_points``,
    ``outside`` (up to 10 points outside their interval, largest |z| first: ``index``,
    ``point`` and ``matrix_point`` (the dataset's and the test matrix's ids, where the data
    has them), ``where`` {variable: value}, ``error``, ``z``) and ``source``.
    """
    errors = confirmation_errors(model, rows)
    n = len(errors)
    out: dict[str, Any] = {
        "n": n,
        "n_excluded": int(errors.attrs.get("n_excluded", 0)),
        "source": source,
        "level": float(level),
        "rms": None,
        "max_abs_error": None,
        "expected_rms": None,
        "coverage_95": None,
        "n_inside_95": 0,
        "chi2": None,
        "F": None,
        "df": [n, int(model.dof)],
        "p_value": None,
        "p_coverage": None,
        "fails_between_points": False,
        "outside": [],
    }
    if n == 0:
        return out
    e = errors["error"].to_numpy(dtype=float)
    s_pred = errors["s_pred"].to_numpy(dtype=float)
    inside = int(errors["inside"].sum())
    out.update(
        rms=float(np.sqrt(np.mean(e**2))),
        max_abs_error=float(np.max(np.abs(e))),
        expected_rms=float(np.sqrt(np.mean(s_pred**2))),
        coverage_95=inside / n,
        n_inside_95=inside,
        p_coverage=float(stats.binom.cdf(inside, n, COVERAGE_LEVEL)),
    )
    if model.dof > 0 and model.sigma > 0:
        z = errors["z"].to_numpy(dtype=float)
        out["chi2"] = float(np.sum(z**2))
        Xc = design_matrix(model.terms, errors)
        s_noise = errors["s_noise"].to_numpy(dtype=float)
        rule = model.bound_rule("prediction")
        cov = np.asarray(model.covariance, dtype=float)
        V = Xc @ cov @ Xc.T + np.diag(s_noise**2 + rule.tau2)
        F = float(e @ np.linalg.solve(V, e)) / n
        # the reference's second dof: the Satterthwaite dof of the bounds' variance at the
        # points' mean variance components (the residual dof when nothing else is estimated)
        dof = float(
            rule.dof_at(
                float(np.mean(np.einsum("ij,jk,ik->i", Xc, cov, Xc))),
                float(np.mean(s_noise**2)),
                float(np.mean(_log_noise_variance(model, errors))),
            )
        )
        out["F"] = F
        out["df"] = [n, int(dof) if dof.is_integer() else round(dof, 1)]
        out["p_value"] = float(stats.f.sf(F, n, dof))
    p = [v for v in (out["p_value"], out["p_coverage"]) if v is not None]
    out["fails_between_points"] = bool(p and min(p) < level)
    order = np.argsort(-np.abs(errors["z"].to_numpy(dtype=float)))
    for i in order:
        row = errors.iloc[int(i)]
        if bool(row["inside"]) or len(out["outside"]) >= MAX_LISTED:
            continue
        out["outside"].append(
            {
                "index": int(i),
                "point": int(row["point"]) if "point" in errors.columns else None,
                "matrix_point": (
                    int(row["matrix_point"]) if "matrix_point" in errors.columns else None
                ),
                "where": {v: float(row[v]) for v in model.variables},
                "error": float(row["error"]),
                "z": float(row["z"]) if np.isfinite(row["z"]) else None,
            }
        )
    return out


def _log_noise_variance(model: Any, rows: pd.DataFrame) -> np.ndarray | float:
    """What a weighted model's estimated weight rule adds to var(log s_x^2) at ``rows``."""
    from .weights import log_noise_variance

    return log_noise_variance((getattr(model, "info", None) or {}).get("weights"), rows)


def attach_confirmation(model: Any, rows: pd.DataFrame | None, *, source: str = "campaign") -> Any:
    """``model`` with ``model.confirmation`` set from held-out ``rows`` (None: unchanged)."""
    if rows is not None and len(rows):
        model.confirmation = confirmation_statistics(model, rows, source=source)
    return model
