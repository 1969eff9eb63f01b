"""The live model: refit as the campaign runs, report PSE and where the prediction variance
is highest, and decide the stop rules (sequential MDOE).

Every ``live.every`` data points each response is refitted: by ``tunnelsid.model.fit_terms``
on the model terms (its PSE, noise from replicates, covariance), or by MOF selection from
sufficient statistics accumulated point by point (``tunnelsid.model.SufficientStatistics``).
The scaled prediction variance ``v(x) = x' (X'X)^-1 x`` of the model is evaluated over a
quasi-random cover of the test region; its maximum says where the next points help most.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import pandas as pd

from .. import data as tsdata
from ..errors import BadInput
from ..model.confirmation import confirmation_statistics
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


class LiveModel:
    """The campaign's running model of each response, fed one reduced point at a time.

    ``method="terms"``: least squares (``tunnelsid.model.fit_terms``) on ``terms`` over the
    points so far. ``method="mof"``: one ``tunnelsid.model.SufficientStatistics`` accumulator
    per response (candidates up to ``max_order`` in the factors, scaled by ``ranges``),
    updated point by point and refitted from the accumulated statistics (MOF selection with
    PSE). Both take the noise from the one replicate rule (``tunnelsid.data.design_factors``,
    ``replicate_groups``, ``pure_error``) on the points so far.
    """

    def __init__(
        self,
        responses: Sequence[str],
        factors: Sequence[str],
        terms: Sequence[Term],
        candidates: pd.DataFrame,
        *,
        method: str = "terms",
        max_order: int = 3,
        ranges: Mapping[str, Sequence[float]] | None = None,
    ) -> None:
        if method not in ("terms", "mof"):
            raise BadInput(f"live.method {method!r}: expected terms or mof")
        self.responses = list(responses)
        self.factors = list(factors)
        self.terms = list(terms)
        self.candidates = candidates
        self.method = method
        self.rows: list[dict[str, Any]] = []
        self.stats: dict[str, Any] = {}
        if method == "mof":
            from ..model import SufficientStatistics

            self.stats = {
                r: SufficientStatistics.for_factors(
                    self.factors,
                    r,
                    max_order,
                    ranges=dict(ranges or {}),
                )
                for r in self.responses
            }

    def add(self, row: Mapping[str, Any]) -> None:
        """Take in one reduced data point (a row of the campaign dataset); a confirmation
        point is kept for the confirmation statistics and never enters a fit."""
        self.rows.append(dict(row))
        if int(row.get(tsdata.CONFIRMATION) or 0) == 1:
            return
        for r, acc in self.stats.items():
            if r in row and row[r] is not None and np.isfinite(row[r]):
                acc.update({k: [v] for k, v in row.items() if isinstance(v, (int, float))})

    def report(self) -> dict[str, Any]:
        """Fit every response on the points so far; where the prediction variance peaks.

        ``{"n_points", "n_confirmation", "method", "models": {response: {pse, rms_fit,
        noise_sigma, r2, n_points, terms, confirmation}}, "max_variance": {"response",
        "where": {factor: value}, "v", "v_mean", "std"}}``; ``confirmation`` is null or
        ``{n, rms, expected_rms, coverage_95, p_value, p_coverage, fails_between_points}`` on
        the confirmation points taken so far; a response that cannot be fitted yet carries
        ``{"error": ...}``.
        ``v = x' (X'X)^-1 x`` of the response's model over the candidate points (the design
        region); ``std = sigma sqrt(v)`` at its maximum.
        """
        frame = pd.DataFrame(self.rows)
        fit_frame, held_out = tsdata.split_confirmation(frame)
        out: dict[str, Any] = {
            "n_points": len(self.rows),
            "n_confirmation": 0 if held_out is None else len(held_out),
            "method": self.method,
            "models": {},
            "max_variance": None,
        }
        models = {}
        for r in self.responses:
            try:
                m = self._fit(fit_frame, r)
                conf = None
                if held_out is not None and r in held_out.columns:
                    c = confirmation_statistics(m, held_out)
                    keys = ("n", "rms", "expected_rms", "coverage_95", "p_value", "p_coverage")
                    conf = {k: c[k] for k in (*keys, "fails_between_points")}
            except BadInput as exc:
                out["models"][r] = {"error": str(exc)}
                continue
            models[r] = m
            out["models"][r] = {
                "pse": float(m.pse),
                "rms_fit": float(m.rms_fit),
                "noise_sigma": m.noise_sigma,
                "r2": float(m.r2),
                "n_points": int(m.n_points),
                "terms": [str(t) for t in m.terms],
                "confirmation": conf,
            }
        for r, m in models.items():  # the first response with a model
            v = self._scaled_variance(m, fit_frame)
            if v is None:
                continue
            i = int(np.argmax(v))
            out["max_variance"] = {
                "response": r,
                "where": {k: float(self.candidates.iloc[i][k]) for k in self.factors},
                "v": float(v[i]),
                "v_mean": float(np.mean(v)),
                "std": float(m.sigma * np.sqrt(v[i])),
            }
            break
        return out

    def _scaled_variance(self, m: Any, frame: pd.DataFrame) -> np.ndarray | None:
        """``v(x) = x' (X'X)^-1 x`` over the candidates (prediction variance / sigma^2)."""
        if m.sigma > 0 and np.all(np.isfinite(m.covariance)):
            xtx_inv = m.covariance / m.sigma**2
        else:  # an exact fit (no residual dof): the data's own X'X
            X = design_matrix(list(m.terms), frame)
            X = X[np.all(np.isfinite(X), axis=1)]
            xtx_inv = np.linalg.pinv(X.T @ X)
        Xc = design_matrix(list(m.terms), self.candidates)
        v = np.einsum("ij,jk,ik->i", Xc, xtx_inv, Xc)
        return v if np.all(np.isfinite(v)) else None

    def _fit_mof(self, acc: Any, frame: pd.DataFrame, response: str):
        """MOF from the accumulator, with the noise bound, noise and lack of fit from the
        replicates of the points so far."""
        return acc.fit(pure_error=_live_pure_error(frame, response, self.factors))

    def _fit(self, frame: pd.DataFrame, response: str):
        if self.method == "mof":
            acc = self.stats[response]
            if acc.n < 3:
                raise BadInput(f"{acc.n} points: too few for a model yet")
            return self._fit_mof(acc, frame, response)
        from ..model import fit_terms

        if response not in frame.columns:
            raise BadInput(f"no column {response!r}")
        return fit_terms(frame, response, self.terms, exclude_nonfinite=True)


def _live_pure_error(frame: pd.DataFrame, response: str, factors: Sequence[str]):
    """Pure-error SS and df of the points so far (the one rule of tunnelsid.data)."""
    from .. import data as tsdata

    cols = [response, *factors]
    if any(c not in frame.columns for c in cols):
        return 0.0, 0
    ok = np.all(np.isfinite(frame[cols].to_numpy(dtype=float)), axis=1)
    rows = frame.loc[ok].reset_index(drop=True)
    gv = tsdata.design_factors(rows, factors, factors)
    groups = tsdata.replicate_groups(rows, gv)
    return tsdata.pure_error(rows[response].to_numpy(dtype=float), groups)


def targets_met(report: Mapping[str, Any], targets: Mapping[str, float]) -> bool:
    """True when every targeted response has a fitted model with PSE <= its target."""
    if not targets:
        return False
    for r, target in targets.items():
        m = report.get("models", {}).get(r)
        if not m or "pse" not in m or not (m["pse"] <= target):
            return False
    return True
