"""Least-squares models on explicit terms, and the Model object every fit returns.

``y = X theta + v``; theta = (X'X)^-1 X'y computed by QR, covariance s^2 (X'X)^-1 (Klein &
Morelli Eq. 23), PSE = rss/N + 2 sigma_max^2 p / N.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from scipy import stats

from .. import data as tsdata
from ..errors import BadInput
from ..terms import Term, design_matrix, parse_terms, term_variables
from ..validate import json_plain, numbers, optional_number, value_ranges
from . import stats as mstats
from .bounds import LOF_LEVEL, BoundRule, loo_moments, model_error, noise_at


@dataclass
class Model:
    """A fitted linear-in-parameters model ``response = sum_j coefficients[j] * terms[j]``.

    Carries its statistics; ``summary()`` prints them, ``to_json()`` gives the CONVENTIONS
    shape. ``covariance`` is s^2 (X'X)^-1 for white residuals (replaced by the
    coloured-residual estimate when ``info['covariance'] == 'coloured'``).
    """

    response: str
    terms: list[Term]
    coefficients: np.ndarray
    covariance: np.ndarray
    n_points: int
    rms_fit: float
    pse: float
    r2: float
    r2_adj: float
    sigma: float
    noise_sigma: float | None = None
    press: float | None = None
    lack_of_fit: dict | None = None
    ranges: dict[str, list[float]] = field(default_factory=dict)
    info: dict[str, Any] = field(default_factory=dict)
    history: list[dict[str, Any]] = field(default_factory=list)
    #: statistics on held-out confirmation points (tunnelsid.model.confirmation), or None
    confirmation: dict[str, Any] | None = None

    # -- evaluation -------------------------------------------------------------------
    @property
    def variables(self) -> list[str]:
        return term_variables(self.terms)

    @property
    def std_errors(self) -> np.ndarray:
        return np.sqrt(np.clip(np.diag(self.covariance), 0.0, None))

    @property
    def dof(self) -> int:
        return self.n_points - len(self.terms)

    def design_matrix(self, data: Any) -> np.ndarray:
        return design_matrix(self.terms, _table(data))

    def predict(self, data: Any) -> np.ndarray:
        """Model values at every row of ``data``."""
        return self.design_matrix(data) @ self.coefficients

    @property
    def std_errors_coloured(self) -> np.ndarray | None:
        """Standard errors corrected for coloured residuals (Eq. 25), None if not computed."""
        se = self.info.get("std_errors_coloured")
        return None if se is None else np.asarray(se, dtype=float)

    def _covariance(self, coloured: bool) -> np.ndarray:
        if not coloured:
            return self.covariance
        cov = self.info.get("covariance_coloured")
        if cov is None:
            raise BadInput("this model carries no coloured-residual covariance")
        return np.asarray(cov, dtype=float)

    def interval(
        self, data: Any, level: float = 0.95, kind: str = "prediction", *, coloured: bool = False
    ) -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper bounds: confidence (of the mean) or prediction (of a new point).

        yhat -+ t s with s and t of :meth:`interval_parts` (the one bound rule,
        :class:`BoundRule`); ``coloured`` uses the Eq. 25 covariance.
        """
        y, s, t = self.interval_parts(data, level, kind, coloured=coloured)
        half = t * s
        return y - half, y + half

    def interval_parts(
        self, data: Any, level: float = 0.95, kind: str = "prediction", *, coloured: bool = False
    ) -> tuple[np.ndarray, np.ndarray, float | np.ndarray]:
        """(yhat, s, t) at every row of ``data``: the bound is yhat -+ t s with

            s^2 = x' Cov x + tau^2 (+ s_x^2 for prediction)

        by :class:`BoundRule` (tau^2 the model error the leave-one-out errors show, s_x the
        noise of a new point there, :meth:`noise_at`) and t at the Satterthwaite dof of that
        sum (:meth:`BoundRule.dof_at`)."""
        if kind not in ("prediction", "confidence"):
            raise BadInput(f"interval kind {kind!r}: expected prediction or confidence")
        if not 0 < level < 1:
            raise BadInput(f"interval level {level}: must be between 0 and 1")
        X = self.design_matrix(data)
        cov_var = covariance_variance(X, covariance_factor(self._covariance(coloured)))
        rule = self.bound_rule(kind)
        noise_var: float | np.ndarray = 0.0
        log_noise_var: float | np.ndarray = 0.0
        if kind == "prediction":
            from .weights import log_noise_variance

            noise_var = np.asarray(self.noise_at(data), dtype=float) ** 2
            log_noise_var = log_noise_variance(self.info.get("weights"), _table(data))
        s = np.sqrt(rule.variance(cov_var, noise_var))
        return X @ self.coefficients, s, rule.t(level, cov_var, noise_var, log_noise_var)

    def bound_rule(self, kind: str = "prediction") -> BoundRule:
        """The :class:`BoundRule` of this model's bounds of ``kind``."""
        return BoundRule.of(self, kind)

    def model_error_variance(self, kind: str = "prediction") -> float:
        """tau^2 the bounds of ``kind`` add for the model's form (:func:`model_error`,
        ``info['model_error']``; 0 for a model that carries none)."""
        return self.bound_rule(kind).tau2

    def noise_at(self, data: Any) -> float | np.ndarray:
        """The standard deviation of a new measurement's noise at each row of ``data``
        (:func:`noise_at` of :attr:`prediction_sigma` and the fit's weight rule), so that
        a prediction interval at low dynamic pressure is as wide as the noise there."""
        return noise_at(self.prediction_sigma, self.info.get("weights"), _table(data))

    @property
    def prediction_sigma(self) -> float:
        """The noise sigma of a new point (of weight 1) in the prediction bounds: the
        replicates' pure error where the model error is separated from it
        (``info['model_error']``, :func:`model_error`), else the residual sigma."""
        return self.bound_rule("prediction").sigma

    def diagnostics(self, data: Any, weights: str | np.ndarray | None = "auto") -> Any:
        """Per-point residual diagnostics on ``data`` (a pandas DataFrame, one row per point).

        Columns: ``fitted``, ``residual``, ``leverage`` h = w x'(X'X)^-1 x (the hat-matrix
        diagonal on the fitting data), ``studentised`` sqrt(w) e/(s sqrt(1-h)),
        ``studentised_external`` (s with the point deleted), ``cooks``, ``outlier`` (flagged
        by :func:`tunnelsid.model.stats.outlier_test`: Bonferroni over the points). With a
        weighted model, ``weights`` (as in :func:`fit_terms`; ``"auto"`` applies the model's
        replicate rule and :mod:`tunnelsid.model.weights` to ``data``) studentise as the fit
        did.
        """
        import pandas as pd

        frame = tsdata.to_frame(_table(data))
        if self.response not in frame.columns:
            raise BadInput(f"data has no column {self.response!r}")
        X = design_matrix(self.terms, frame)
        y = frame[self.response].to_numpy(dtype=float)
        w = None
        weighted = (self.info.get("weights") or {}).get("source", "equal") != "equal"
        if not (isinstance(weights, str) and weights == "auto"):
            w, _ = resolve_weights(frame, self.response, weights, None, np.ones(len(y), bool))
        elif weighted:
            info = self.info
            gv = replicate_group_vars(
                frame,
                self.terms,
                info.get("replicate_factors_named"),
                info.get("replicate_forced") or (),
            )
            groups = (
                tsdata.replicate_groups(frame, gv, info.get("replicate_tolerance")) if gv else None
            )
            w, _ = resolve_weights(frame, self.response, weights, groups, np.ones(len(y), bool))
        sw = np.ones(y.size) if w is None else np.sqrt(w)
        fitted = X @ self.coefficients
        e = y - fitted
        ew, Xw = e * sw, X * sw[:, None]
        s2 = self.sigma**2
        xtx_inv = self.covariance / s2 if s2 > 0 else np.zeros_like(self.covariance)
        h = np.einsum("ij,jk,ik->i", Xw, xtx_inv, Xw)
        one_h = np.clip(1.0 - h, 1e-300, None)
        dof = self.dof
        with np.errstate(divide="ignore", invalid="ignore"):
            r = ew / np.sqrt(s2 * one_h)
            s2_del = np.clip((dof * s2 - ew**2 / one_h) / max(dof - 1, 1), 0.0, None)
            t = ew / np.sqrt(s2_del * one_h)
            cooks = r**2 * h / (len(self.terms) * one_h)
        flagged = [o["row"] for o in mstats.outlier_test(X, y, weights=w)]
        return pd.DataFrame(
            {
                "fitted": fitted,
                "residual": e,
                "leverage": h,
                "studentised": r,
                "studentised_external": t,
                "cooks": cooks,
                "outlier": np.isin(np.arange(len(frame)), flagged),
            }
        )

    # -- serialisation ------------------------------------------------------------------
    def to_json(self) -> dict[str, Any]:
        """The CONVENTIONS model shape (plain JSON types)."""
        return {
            "response": self.response,
            "terms": [str(t) for t in self.terms],
            "coefficients": [float(c) for c in self.coefficients],
            "std_errors": [float(s) for s in self.std_errors],
            "n_points": int(self.n_points),
            "rms_fit": float(self.rms_fit),
            "pse": float(self.pse),
            "r2": float(self.r2),
            "r2_adj": float(self.r2_adj),
            "sigma": float(self.sigma),
            "noise_sigma": None if self.noise_sigma is None else float(self.noise_sigma),
            "press": None if self.press is None else float(self.press),
            "lack_of_fit": self.lack_of_fit,
            "covariance": [[float(x) for x in row] for row in self.covariance],
            "ranges": {k: [float(a), float(b)] for k, (a, b) in self.ranges.items()},
            "info": json_plain(self.info),
            "history": json_plain(self.history),
            "confirmation": json_plain(self.confirmation),
        }

    @classmethod
    def from_json(cls, obj: dict[str, Any] | str | os.PathLike) -> Model:
        """Rebuild a model from ``to_json()`` output, a JSON string or a file path."""
        obj, what = tsdata.read_json_object(obj, "model")
        for key in ("response", "terms", "coefficients"):
            if key not in obj:
                raise BadInput(f"{what}: missing key {key!r}")
        if not isinstance(obj["response"], str) or not obj["response"]:
            raise BadInput(f"{what}: response: expected a name, got {obj['response']!r}")
        if not isinstance(obj["terms"], list) or not all(isinstance(t, str) for t in obj["terms"]):
            raise BadInput(f"{what}: terms: expected a list of term strings")
        terms = parse_terms(list(obj["terms"]))
        coefficients = obj["coefficients"]
        if isinstance(coefficients, list) and len(coefficients) != len(terms):
            raise BadInput(f"{what}: {len(terms)} terms but {len(coefficients)} coefficients")
        coef = np.asarray(numbers(coefficients, f"{what}: coefficients"), dtype=float)
        p = len(terms)
        if "covariance" in obj and obj["covariance"] is not None:
            rows = obj["covariance"]
            if not isinstance(rows, list) or len(rows) != p:
                raise BadInput(f"{what}: covariance: expected {p} rows of {p} numbers")
            cov = np.array(
                [
                    numbers(r, f"{what}: covariance[{i}]", size=p, finite=False)
                    for i, r in enumerate(rows)
                ]
            ).reshape(p, p)
        else:
            se = obj.get("std_errors")
            se = (
                np.zeros(p)
                if se is None
                else numbers(se, f"{what}: std_errors", size=p, finite=False)
            )
            cov = np.diag(np.asarray(se, dtype=float) ** 2)
        stat = {
            k: optional_number(obj.get(k), f"{what}: {k}")
            for k in ("rms_fit", "pse", "r2", "r2_adj", "sigma")
        }
        n_points = obj.get("n_points", 0)
        if isinstance(n_points, bool) or not isinstance(n_points, int) or n_points < 0:
            raise BadInput(f"{what}: n_points: expected a count, got {n_points!r}")
        rms = stat["rms_fit"]
        return cls(
            response=str(obj["response"]),
            terms=terms,
            coefficients=coef,
            covariance=cov,
            n_points=n_points,
            rms_fit=rms,
            pse=stat["pse"],
            r2=stat["r2"],
            r2_adj=stat["r2_adj"],
            sigma=rms if obj.get("sigma") is None else stat["sigma"],
            noise_sigma=obj.get("noise_sigma"),
            press=obj.get("press"),
            lack_of_fit=obj.get("lack_of_fit"),
            ranges=value_ranges(obj.get("ranges"), f"{what}: ranges"),
            info=dict(obj.get("info") or {}),
            history=list(obj.get("history") or []),
            confirmation=obj.get("confirmation"),
        )

    def save(self, path: str | os.PathLike) -> Path:
        """Write ``to_json()`` to ``path`` atomically."""
        return tsdata.write_text(path, json.dumps(self.to_json(), indent=2) + "\n")

    def summary(self) -> str:
        """A statsmodels-style table of terms, coefficients and fit statistics."""
        info = self.info
        lines = [
            f"Model for {self.response}: {len(self.terms)} terms, {self.n_points} points"
            f" ({info.get('method', 'least squares')})",
            f"  rms fit {self.rms_fit:.4g}   PSE {self.pse:.4g}   R^2 {self.r2:.5f}"
            f"   adj R^2 {self.r2_adj:.5f}",
            (
                f"  {tsdata.NO_REPLICATES}"
                if self.noise_sigma is None
                else f"  noise sigma from replicates: {self.noise_sigma:.4g}"
                f" ({info.get('df_pure_error', '?')} pure-error dof)"
            ),
        ]
        if info.get("press_rms") is not None:
            lines.append(f"  PRESS rms (leave-one-out) {info['press_rms']:.4g}")
        me = info.get("model_error")
        if me:
            lines.append("  " + model_error_line(me))
        if info.get("weights"):
            from .weights import weights_text

            lines.append(f"  {weights_text(info['weights'])}")
        sel = info.get("selection")
        if sel:
            nb = sel["noise_bound"]
            lines.append(
                f"  PSE bound sigma_max^2 {nb['sigma_max2']:.4g} ({nb['rule']}, noise from"
                f" {nb['source']}); {sel['n_orthogonal_functions']} orthogonal functions"
                + (f", pruned {', '.join(sel['pruned_terms'])}" if sel["pruned_terms"] else "")
            )
            if sel.get("unsupported_candidates"):
                lv = ", ".join(f"{f} {n}" for f, n in sel.get("distinct_levels", {}).items())
                lines.append(
                    f"  {len(sel['unsupported_candidates'])} candidates left out: more powers"
                    f" than the distinct levels support ({lv} levels)"
                )
            for a in sel.get("aliases", [])[:6]:
                lines.append(
                    f"  aliased by the design: {a['term']} ~ {', '.join(a['aliases'][:4])}"
                    f" (|r| >= {min(abs(r) for r in a['correlation'][:4]):.3f}; the data cannot"
                    " tell them apart)"
                )
        if self.lack_of_fit:
            lof = self.lack_of_fit
            lines.append(f"  lack of fit: F = {lof['F']:.3g}, p = {lof['p']:.3g}")
        if self.confirmation:
            lines.append("  " + confirmation_line(self.confirmation))
        rc = info.get("residual_correlation")
        if rc:
            lines.append(
                f"  residual lag-1 correlation {rc['rho1']:.3f} ({rc['order']} order,"
                f" {rc['lags']} lags in the coloured standard errors)"
            )
        col = info.get("collinearity")
        if col and col.get("max_vif") is not None:
            lines.append(
                f"  max VIF {col['max_vif']:.3g}   condition number {col['condition_number']:.3g}"
            )
            for dep in col.get("dependencies", []):
                lines.append(
                    f"  near-dependency (index {dep['condition_index']:.0f}): "
                    + ", ".join(dep["terms"])
                )
        if info.get("n_outliers"):
            shown = ", ".join(
                f"row {o['row']} (t {o['studentised']:+.1f}, p {o['p_value']:.2g})"
                for o in info.get("outliers", [])[:8]
            )
            lines.append(
                f"  {info['n_outliers']} outliers (externally studentised, Bonferroni over the"
                f" points at {mstats.OUTLIER_LEVEL:g}): {shown}"
            )
        if info.get("stuck_readings"):
            st = info["stuck_readings"]
            first = sorted({x["first_row"] for x in st})
            lines.append(
                f"  {len(st)} stuck readings (the same value as the point before, improbable at"
                f" this noise and resolution; runs after rows {', '.join(map(str, first[:8]))}):"
                " exclude_outliers / --exclude-outliers sets them aside"
            )
        if info.get("excluded_outliers"):
            lines.append(f"  fitted {info.get('label', 'without outliers')}, set aside as outliers")
        se_c = self.std_errors_coloured
        vif = (col or {}).get("vif", {})
        lines.append(
            f"  {'term':<28}{'coefficient':>14}{'std error':>12}{'coloured':>11}{'t':>9}{'VIF':>10}"
        )
        for j, (t, c, s) in enumerate(
            zip(self.terms, self.coefficients, self.std_errors, strict=True)
        ):
            tval = c / s if s > 0 else np.inf
            sc = f"{se_c[j]:>11.3g}" if se_c is not None and j < len(se_c) else f"{'-':>11}"
            v = vif.get(str(t))
            vs = f"{v:>10.3g}" if v is not None else f"{'':>10}"
            lines.append(f"  {str(t):<28}{c:>14.6g}{s:>12.3g}{sc}{tval:>9.1f}{vs}")
        return "\n".join(lines)

    def __str__(self) -> str:
        return self.summary()


def confirmation_line(c: dict[str, Any]) -> str:
    """One line stating a model's confirmation statistics (``Model.confirmation``)."""
    if not c.get("n"):
        return "confirmation: no usable confirmation points"
    text = (
        f"confirmation ({c['n']} held-out points): rms {c['rms']:.4g} (the intervals claim"
        f" {c['expected_rms']:.4g}), {100 * c['coverage_95']:.0f} % inside the 95 %"
        " prediction intervals"
    )
    if c.get("p_value") is not None:
        text += f"; joint test p = {c['p_value']:.2g}, coverage test p = {c['p_coverage']:.2g}"
    if c.get("fails_between_points"):
        text += ": the model FAILS between the tested points"
    return text


def model_error_line(me: dict[str, Any]) -> str:
    """One line stating the model error the bounds carry (``info['model_error']``)."""
    pred, conf = me.get("prediction_variance") or 0.0, me.get("confidence_variance") or 0.0
    if me.get("source") == "residual (lack of fit not significant)":
        text = (
            f"model error in the bounds (leave-one-out): rms {np.sqrt(conf):.3g} beyond the"
            f" pure error in the confidence bounds, {np.sqrt(pred):.3g} beyond the residual in"
            f" the prediction bounds (lack of fit not significant, p >= {LOF_LEVEL:g})"
        )
    elif me.get("confidence_honest"):
        text = (
            f"model error in the bounds (leave-one-out, beyond the pure error): rms"
            f" {np.sqrt(conf):.3g}; prediction bounds add the replicates' noise sigma"
            f" {me['prediction_sigma']:.4g}"
        )
    else:
        text = (
            f"model error in the bounds (leave-one-out, beyond the residual): rms"
            f" {np.sqrt(pred):.3g}; no replicates: the confidence bounds of the mean hold the"
            " truth only where the model's form is right (the noise and the model error"
            " cannot be told apart)"
        )
    return text


def covariance_factor(cov: np.ndarray) -> np.ndarray:
    """A with A A' = Cov (symmetric eigen-factor, robust to a singular Cov)."""
    cov = 0.5 * (np.asarray(cov, dtype=float) + np.asarray(cov, dtype=float).T)
    w, v = np.linalg.eigh(cov)
    keep = w > max(float(w.max(initial=0.0)), 0.0) * 1e-14
    return v[:, keep] * np.sqrt(w[keep])


def covariance_variance(X: np.ndarray, factor: np.ndarray) -> np.ndarray:
    """x' Cov x at each row x of ``X``, with ``factor`` A (A A' = Cov,
    :func:`covariance_factor`) so that x' Cov x = |A' x|^2. Works on X' (terms x rows): BLAS
    runs along the long axis."""
    Z = factor.T @ np.asarray(X).T
    return np.einsum("ji,ji->i", Z, Z)


def _table(data: Any):
    """Data as something columns can be read from (DataFrame or Dataset), loaded if a path."""
    if isinstance(data, (str, os.PathLike)):
        return tsdata.load(data)
    return data


def finite_rows(
    data: Any, columns: Sequence[str], *, exclude_nonfinite: bool = False
) -> np.ndarray:
    """Boolean mask of rows where all ``columns`` are finite.

    Without ``exclude_nonfinite``, any non-finite row is a :class:`BadInput` naming the columns.
    """
    df = tsdata.to_frame(data)
    missing = [c for c in columns if c not in df.columns]
    if missing:
        raise BadInput(f"data has no column {missing[0]!r}")
    for c in columns:
        if not (pd.api.types.is_numeric_dtype(df[c]) or pd.api.types.is_bool_dtype(df[c])):
            try:
                df[c].to_numpy(dtype=float)
            except (TypeError, ValueError):
                raise BadInput(f"column {c!r} is not numeric (e.g. {df[c].iloc[0]!r})") from None
    values = df[list(columns)].to_numpy(dtype=float)
    ok = np.all(np.isfinite(values), axis=1)
    if not ok.all() and not exclude_nonfinite:
        bad_cols = [
            c for c, col in zip(columns, values.T, strict=True) if not np.isfinite(col).all()
        ]
        raise BadInput(
            f"{int((~ok).sum())} rows have NaN or inf in {', '.join(bad_cols)}"
            " (exclude them explicitly with exclude_nonfinite=True / --drop-nonfinite)"
        )
    return ok


def replicate_pure_error(
    frame: Any,
    y: np.ndarray,
    X: np.ndarray,
    terms: Sequence[Term],
    group_vars: Sequence[str],
    tolerance: float | Mapping[str, float] | None = None,
    weights: np.ndarray | None = None,
    *,
    groups: np.ndarray | None = None,
) -> tuple[float, int]:
    """Pure-error SS and df of a model's terms on ``frame``: replicate groups over
    ``group_vars`` within ``tolerance`` (:func:`tunnelsid.data.replicate_groups`), the
    columns of ``X`` whose terms use other variables (covariates) regressed out within the
    groups (:func:`tunnelsid.data.pure_error`), weighted by ``weights``; ``groups``: the
    labels when already formed. (0, 0) without replicates."""
    if not group_vars:
        return 0.0, 0
    if groups is None:
        groups = tsdata.replicate_groups(frame, group_vars, tolerance)
    covar = [j for j, t in enumerate(terms) if set(t.variables) - set(group_vars)]
    return tsdata.pure_error(y, groups, X[:, covar] if covar else None, weights)


def lack_of_fit(
    rss: float, dof: int, ss_pe: float, df_pe: int
) -> tuple[float | None, dict[str, Any] | None]:
    """(noise sigma, lack-of-fit test) from a model's residual SS with ``dof`` degrees of
    freedom and the pure error: sigma = sqrt(SS_pe / df_pe); F = (SS_lof / df_lof) /
    (SS_pe / df_pe) with SS_lof = RSS - SS_pe, df_lof = dof - df_pe. (None, None) without
    replicates; no test when df_lof <= 0."""
    if df_pe <= 0 or ss_pe <= 0:
        return None, None
    sigma_pe = float(np.sqrt(ss_pe / df_pe))
    df_lof = dof - df_pe
    if df_lof <= 0:
        return sigma_pe, None
    ss_lof = max(rss - ss_pe, 0.0)
    F = (ss_lof / df_lof) / (ss_pe / df_pe)
    return sigma_pe, {
        "F": float(F),
        "p": float(stats.f.sf(F, df_lof, df_pe)),
        "df_lof": int(df_lof),
        "df_pe": int(df_pe),
        "ss_lof": float(ss_lof),
        "ss_pe": float(ss_pe),
    }


def _flag_outliers(
    X: np.ndarray, y: np.ndarray, external: np.ndarray, dof: int, weights: np.ndarray | None
) -> list:
    """:func:`tunnelsid.model.stats.outlier_test`, run only when the fit's own externally
    studentised residuals already flag a point (no second QR for clean data)."""
    t = np.abs(np.nan_to_num(np.asarray(external, dtype=float)))
    if t.size == 0 or dof < 4:
        return []
    p = y.size * 2.0 * float(stats.t.sf(float(t.max()), dof - 1))
    return mstats.outlier_test(X, y, weights=weights) if p < mstats.OUTLIER_LEVEL else []


def _tolerance_json(tolerance: Any) -> Any:
    if tolerance is None:
        return None
    if isinstance(tolerance, Mapping):
        return {str(k): float(v) for k, v in tolerance.items()}
    return float(tolerance)


def predicted_squared_error(rss: float, n: int, p: int, sigma_max2: float) -> float:
    """PSE = rss/N + 2 sigma_max^2 p / N (Morelli 1995)."""
    return rss / n + 2.0 * sigma_max2 * p / n


def prepare(
    data: Any,
    response: str,
    terms: Sequence[str | Term] | str,
    *,
    exclude_nonfinite: bool = False,
) -> tuple[Any, np.ndarray, list[Term], np.ndarray, np.ndarray]:
    """Validated inputs of a least-squares fit: (frame, row mask, terms, X, y).

    Raises :class:`BadInput` for a missing column, NaN/inf rows (unless excluded), a term that
    is zero or constant over the data, and fewer points than terms.
    """
    table = _table(data)
    terms = parse_terms(terms)
    if not terms:
        raise BadInput("terms: the model needs at least one term")
    variables = term_variables(terms)
    mask = finite_rows(table, [response, *variables], exclude_nonfinite=exclude_nonfinite)
    frame = tsdata.to_frame(table).loc[mask].reset_index(drop=True)
    y = frame[response].to_numpy(dtype=float)
    X = design_matrix(terms, frame)
    check_terms(terms, X.shape[0], np.linalg.norm(X, axis=0))
    has_const = any(u.is_constant for u in terms)
    for j, t in enumerate(terms):
        if not t.is_constant and np.ptp(X[:, j]) == 0 and has_const:
            raise BadInput(f"term {str(t)!r} is constant over the data (collinear with '1')")
    return frame, mask, terms, X, y


def check_terms(terms: Sequence[Term], n: int, col_norm: np.ndarray) -> None:
    """BadInput for fewer points ``n`` than terms or a term zero at every point (its
    column's norm ``col_norm`` is 0)."""
    if n < len(terms):
        raise BadInput(
            f"{n} points cannot fit {len(terms)} terms (need at least as many points as terms)"
        )
    for j, t in enumerate(terms):
        if col_norm[j] == 0:
            raise BadInput(f"term {str(t)!r} is zero at every point")


def check_rank(terms: Sequence[Term], R: np.ndarray, col_norm: np.ndarray) -> None:
    """BadInput naming a term that is a linear combination of the others: |R_jj| below
    1e-10 of its column's norm (R of the QR of X, or accumulated chunk by chunk)."""
    rel = np.abs(np.diag(R)[: len(terms)]) / np.where(col_norm > 0, col_norm, 1.0)
    if np.any(rel < 1e-10):
        j = int(np.argmin(rel))
        raise BadInput(
            f"term {str(terms[j])!r} is a linear combination of the others over this data"
        )


def _qr_checked(X: np.ndarray, terms: Sequence[Term]) -> tuple[np.ndarray, np.ndarray]:
    """Thin QR of X; a column that is a combination of the others is a BadInput."""
    Q, R = np.linalg.qr(X)
    check_rank(terms, R, np.linalg.norm(X, axis=0))
    return Q, R


def fit_terms(
    data: Any,
    response: str,
    terms: Sequence[str | Term] | str,
    *,
    exclude_nonfinite: bool = False,
    sigma_max2: float | None = None,
    method: str = "least squares",
    replicate_factors: Sequence[str] | None = None,
    replicate_tolerance: float | Mapping[str, float] | None = None,
    replicate_forced: Sequence[str] = (),
    weights: str | np.ndarray | None = "auto",
    data_rows: np.ndarray | None = None,
) -> Model:
    """Least squares on explicit terms, with the statistics every fit carries.

    Replicate groups (pure error, lack of fit, ``noise_sigma``) are formed over
    ``replicate_factors`` when given, else over ``data.design_factors`` of the term
    variables (``replicate_forced`` always among them), within ``replicate_tolerance``
    (see :func:`tunnelsid.data.replicate_groups`: a fraction of each factor's range, or a
    mapping factor -> tolerance in its units).

    ``weights``: ``"auto"`` (the rule of :mod:`tunnelsid.model.weights`: standard errors of
    the point means, else a variance model in qbar when the replicate groups show unequal
    noise, else equal), None (equal), a column name or an array (1 / relative variance, one
    per row of ``data``). Weighted fits work on sqrt(w) X, sqrt(w) y (weights of mean 1):
    residual statistics, pure error, tests and ``sigma`` are those of a point of average
    weight; ``model.info['weights']`` says which weights and which test decided.

    theta = R^-1 Q'y from the QR of X; covariance s^2 (X'X)^-1 (Eq. 23). ``model.info`` holds
    the coloured-residual standard errors (Eq. 25), collinearity diagnostics, outliers and
    leverage summary (see :mod:`tunnelsid.model.stats`). Confirmation points in ``data``
    (``tunnelsid.data.split_confirmation``) are not fitted: ``model.confirmation`` holds how
    the model predicts them. Flagged points (``info['outliers']``, ``stuck_readings``) are
    named by their row of ``data`` as given, or by ``data_rows`` (the row each row of
    ``data`` stands for, e.g. in a table with rows set aside).
    """
    data = _table(data)
    rows = fitted_rows(data, data_rows)
    data, held_out = tsdata.split_confirmation(data)
    frame, mask, terms, X, y = prepare(data, response, terms, exclude_nonfinite=exclude_nonfinite)
    group_vars = replicate_group_vars(frame, terms, replicate_factors, replicate_forced)
    groups = tsdata.replicate_groups(frame, group_vars, replicate_tolerance) if group_vars else None
    model = fit_prepared(
        frame,
        mask,
        response,
        terms,
        X,
        y,
        groups,
        sigma_max2=sigma_max2,
        method=method,
        replicate_factors=replicate_factors,
        replicate_tolerance=replicate_tolerance,
        replicate_forced=replicate_forced,
        weights=weights,
        data_rows=rows[mask],
    )
    from .confirmation import attach_confirmation

    return attach_confirmation(model, held_out)


def fitted_rows(data: Any, data_rows: np.ndarray | None = None) -> np.ndarray:
    """The row of the data as given (``data_rows``: the row each row of ``data`` stands
    for; default 0..N-1) of each row of ``data`` a fit may use: all but its confirmation
    points (:func:`tunnelsid.data.confirmation_mask`)."""
    n = len(tsdata.to_frame(data))
    rows = np.arange(n) if data_rows is None else np.asarray(data_rows, dtype=int).ravel()
    if rows.size != n:
        raise BadInput(f"data_rows: {rows.size} rows for a table of {n}")
    return rows[~tsdata.confirmation_mask(data)]


def fit_prepared(
    frame: Any,
    mask: np.ndarray,
    response: str,
    terms: list[Term],
    X: np.ndarray,
    y: np.ndarray,
    groups: np.ndarray | None,
    *,
    sigma_max2: float | None = None,
    method: str = "least squares",
    replicate_factors: Sequence[str] | None = None,
    replicate_tolerance: float | Mapping[str, float] | None = None,
    replicate_forced: Sequence[str] = (),
    weights: str | np.ndarray | None = "auto",
    data_rows: np.ndarray | None = None,
) -> Model:
    """The least-squares fit of :func:`fit_terms` on inputs already validated by
    :func:`prepare` (``frame`` its fitted rows, ``mask`` which data rows they are) and the
    replicate ``groups`` of those rows already formed (None: no replicate factors);
    ``data_rows``: the row of the data as given of each fitted row (default the rows of
    ``mask``), the one index flagged points are named by."""
    w, winfo = resolve_weights(frame, response, weights, groups, mask)
    sw = np.ones(len(y)) if w is None else np.sqrt(w)
    Q, R = _qr_checked(X * sw[:, None], terms)
    theta = np.linalg.solve(R, Q.T @ (y * sw))
    p = X.shape[1]
    Rinv = np.linalg.solve(R, np.eye(p))
    xtx_inv = Rinv @ Rinv.T
    return assemble(
        frame,
        mask,
        response,
        terms,
        X,
        y,
        theta,
        xtx_inv,
        Q,
        sigma_max2=sigma_max2,
        method=method,
        R=R,
        replicate_factors=replicate_factors,
        replicate_tolerance=replicate_tolerance,
        replicate_forced=replicate_forced,
        groups=groups,
        weights=w,
        weights_info=winfo,
        data_rows=data_rows,
    )


def replicate_group_vars(
    frame: Any,
    terms: Sequence[Term],
    replicate_factors: Sequence[str] | None = None,
    replicate_forced: Sequence[str] = (),
) -> list[str]:
    """The columns whose settings group replicates for a model on ``terms``: the named
    ``replicate_factors``, else :func:`tunnelsid.data.design_factors` of the terms'
    variables (``replicate_forced`` always among them)."""
    if replicate_factors is None:
        return tsdata.design_factors(frame, term_variables(terms), replicate_forced)
    missing = [v for v in replicate_factors if v not in frame.columns]
    if missing:
        raise BadInput(f"replicate_factors: data has no column {missing[0]!r}")
    return list(dict.fromkeys(replicate_factors))


def resolve_weights(
    frame: Any,
    response: str,
    weights: str | np.ndarray | None,
    groups: np.ndarray | None,
    mask: np.ndarray,
) -> tuple[np.ndarray | None, dict[str, Any]]:
    """Weights (mean 1) of the fitted rows and their ``info`` (see :func:`fit_terms`)."""
    from .weights import noise_weights

    if weights is None or weights is False:
        return None, {"source": "equal", "test": None, "reason": "weights off"}
    if isinstance(weights, str) and weights == "auto":
        return noise_weights(frame, response, groups)
    if isinstance(weights, str):
        if weights not in frame.columns:
            raise BadInput(f"weights: data has no column {weights!r}")
        w, info = frame[weights].to_numpy(dtype=float), {"source": "given", "column": weights}
    else:
        w = np.asarray(weights, dtype=float).ravel()
        if w.size == mask.size:
            w = w[mask]
        info = {"source": "given"}
        if w.size != len(frame):
            raise BadInput(f"weights: {w.size} values for {len(frame)} rows")
    if not (np.all(np.isfinite(w)) and np.all(w > 0)):
        bad = w[~(np.isfinite(w) & (w > 0))][0]
        raise BadInput(f"weights: must be positive and finite (got {bad!r})")
    return w / w.mean(), {**info, "test": None}


def assemble(
    frame: Any,
    mask: np.ndarray,
    response: str,
    terms: list[Term],
    X: np.ndarray,
    y: np.ndarray,
    theta: np.ndarray,
    xtx_inv: np.ndarray,
    Q: np.ndarray | None = None,
    *,
    sigma_max2: float | None = None,
    method: str = "least squares",
    covariance: np.ndarray | None = None,
    R: np.ndarray | None = None,
    replicate_factors: Sequence[str] | None = None,
    replicate_tolerance: float | Mapping[str, float] | None = None,
    replicate_forced: Sequence[str] = (),
    groups: np.ndarray | None = None,
    weights: np.ndarray | None = None,
    weights_info: dict[str, Any] | None = None,
    data_rows: np.ndarray | None = None,
) -> Model:
    """The :class:`Model` of coefficients ``theta`` on ``X``, with every statistic.

    The one place statistics are computed: rms, PSE, R^2, adjusted R^2, PRESS, pure error and
    lack of fit, coloured standard errors, collinearity, studentised residuals. ``covariance``
    replaces s^2 (X'X)^-1 (mixed estimation); ``Q`` (thin Q of sqrt(w) X) gives the hat
    matrix; ``groups`` the replicate groups when already formed; ``weights`` (mean 1) make
    every statistic that of the weighted residuals sqrt(w) e; ``data_rows`` (default the
    rows of ``mask``) name the flagged points by their row of the data as given.
    """
    n, p = X.shape
    variables = term_variables(terms)
    sw = np.ones(n) if weights is None else np.sqrt(np.asarray(weights, dtype=float))
    Xw, yw = X * sw[:, None], y * sw
    resid = yw - Xw @ theta
    rss = float(resid @ resid)
    dof = n - p
    s2 = rss / dof if dof > 0 else np.nan
    has_const = any(t.is_constant for t in terms)
    ybar = float(np.sum(sw**2 * y) / np.sum(sw**2))
    tss = float(np.sum(sw**2 * (y - ybar) ** 2)) if has_const else float(yw @ yw)
    if Q is None:
        Q, R = np.linalg.qr(Xw)
    infl = mstats.influence(Q, resid, dof)
    press = mstats.press(resid, infl["leverage"])

    # noise from replicates (the one rule: tunnelsid.data.design_factors, replicate_groups
    # within tolerance, pure_error with the covariate terms regressed out within groups)
    group_vars = replicate_group_vars(frame, terms, replicate_factors, replicate_forced)
    pure = replicate_pure_error(
        frame, y, X, terms, group_vars, replicate_tolerance, weights, groups=groups
    )
    fields, noise_info = summary_statistics(
        terms, rss, n, tss, xtx_inv, pure, sigma_max2=sigma_max2, covariance=covariance
    )
    ranges = {v: [float(frame[v].min()), float(frame[v].max())] for v in variables}
    means = {v: float(frame[v].mean()) for v in variables}

    order, order_by = mstats.acquisition_order(frame)
    rows = np.flatnonzero(mask) if data_rows is None else np.asarray(data_rows, dtype=int)
    info: dict[str, Any] = {
        "method": method,
        "means": means,  # of each variable over the fitted points (covariate references)
        **noise_info,
        "n_excluded": int((~mask).sum()),
        "replicate_factors": group_vars,
        "replicate_factors_named": None if replicate_factors is None else group_vars,
        "replicate_forced": [f for f in replicate_forced if f in group_vars],
        "replicate_tolerance": _tolerance_json(replicate_tolerance),
        "press_rms": None if press is None else float(np.sqrt(press / n)),
        "model_error": model_error(
            press,
            n,
            float(np.mean(1.0 / infl["one_minus_leverage"])) if n else 0.0,
            fields["sigma"],
            fields["noise_sigma"],
            fields["lack_of_fit"],
            dof=dof,
            moments=None if press is None else loo_moments(resid, infl["one_minus_leverage"]),
        ),
        "max_leverage": float(np.max(infl["leverage"])) if n else None,
        **mstats.outliers(_flag_outliers(X, y, infl["external"], dof, weights), rows),
        "weights": dict(weights_info or {"source": "equal", "test": None}),
        "stuck_readings": [
            {**st, "row": int(rows[st["row"]]), "first_row": int(rows[st["first_row"]])}
            for st in mstats.stuck_readings(y, order, fields["sigma"])
        ],
    }
    if dof > 0:
        cov_c, cinfo = mstats.coloured_covariance(Xw[order], resid[order], xtx_inv)
        if covariance is not None:  # keep the prior's information: scale by the ratio
            ratio = np.sqrt(
                np.clip(np.diag(cov_c), 0, None) / np.clip(np.diag(s2 * xtx_inv), 1e-300, None)
            )
            cov_c = covariance * np.outer(ratio, ratio)
        info["std_errors_coloured"] = [float(x) for x in np.sqrt(np.clip(np.diag(cov_c), 0, None))]
        info["covariance_coloured"] = cov_c
        info["residual_correlation"] = {**cinfo, "order": order_by}
    info["collinearity"] = mstats.collinearity(Xw, terms, R)
    return Model(response, list(terms), theta, **fields, press=press, ranges=ranges, info=info)


def summary_statistics(
    terms: Sequence[Term],
    rss: float,
    n: int,
    tss: float,
    xtx_inv: np.ndarray,
    pure_error: tuple[float, int] = (0.0, 0),
    *,
    sigma_max2: float | None = None,
    covariance: np.ndarray | None = None,
) -> tuple[dict[str, Any], dict[str, Any]]:
    """The statistics of a fit that need only sums: the one rule for every fitter (in
    memory, streamed, from sufficient statistics).

    s^2 = rss / (N - p); covariance s^2 (X'X)^-1 (Eq. 23) unless ``covariance`` is given;
    R^2 = 1 - rss / tss with ``tss`` about the mean when the terms hold the constant (else
    sum y^2), adjusted by (N - [constant]) / (N - p); noise sigma and lack of fit from the
    ``pure_error`` (SS_pe, df_pe) of the replicates (:func:`lack_of_fit`); PSE with
    ``sigma_max2`` (given), else the pure-error variance, else s^2. Returns the
    :class:`Model` fields and the ``info`` keys ``sigma_max2``, ``sigma_max2_source``,
    ``df_pure_error``, ``noise``."""
    p = len(terms)
    dof = n - p
    ss_pe, df_pe = pure_error
    s2 = rss / dof if dof > 0 else np.nan
    cov = (s2 if np.isfinite(s2) else 0.0) * xtx_inv if covariance is None else covariance
    has_const = any(t.is_constant for t in terms)
    r2 = 1.0 - rss / tss if tss > 0 else 1.0
    r2_adj = 1.0 - (1.0 - r2) * (n - int(has_const)) / dof if dof > 0 else np.nan
    sigma_pe, lof = lack_of_fit(rss, dof, ss_pe, df_pe)
    if sigma_max2 is None:
        sigma_max2, bound = (
            (sigma_pe**2, "replicates") if sigma_pe is not None else (float(s2), "residual")
        )
    else:
        bound = "given"
    pse = predicted_squared_error(rss, n, p, float(sigma_max2) if np.isfinite(sigma_max2) else 0.0)
    fields = {
        "covariance": cov,
        "n_points": int(n),
        "rms_fit": float(np.sqrt(rss / n)),
        "pse": float(pse),
        "r2": float(r2),
        "r2_adj": float(r2_adj),
        "sigma": float(np.sqrt(s2)) if np.isfinite(s2) else 0.0,
        "noise_sigma": sigma_pe,
        "lack_of_fit": lof,
    }
    info = {
        "sigma_max2": float(sigma_max2) if np.isfinite(sigma_max2) else None,
        "sigma_max2_source": bound,
        "df_pure_error": int(df_pe),
        "noise": "replicates" if sigma_pe is not None else tsdata.NO_REPLICATES,
    }
    return fields, info
