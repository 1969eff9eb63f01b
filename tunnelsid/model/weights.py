"""Unequal noise: per-point weights for weighted least squares and weighted tests.

One rule (:func:`noise_weights`), used by every fit and by the diagnosis:

1. **Standard errors of the point means**, where the table records the response's sample
   spread ``<R>_std`` and the sample count (``<R>_n``, ``n_samples`` or ``samples``):
   se_i^2 = s_i^2 / n_i. Bartlett's test of equal variances over the points (s_i^2 with
   n_i - 1 degrees of freedom) decides; when it rejects at ``level``, w_i = 1 / se_i^2.
2. Else a **variance model in qbar**, when the replicate groups (two or more points each,
   at least three groups, qbar differing between them by 20 % or more) show it: the
   likelihood-ratio test of sigma_g = c qbar_g^k against equal variances
   (:func:`variance_trend`); when it rejects at ``level``, w_i = qbar_i^(-2 k_hat) (force
   noise over qbar gives k = -1). Where qbar does not differ, the Brown-Forsythe test
   (Levene's test on absolute deviations from the group medians) across the groups says
   whether the noise is unequal, and the weights stay equal (nothing to model it in).
3. Else equal weights.

Weights are normalised to mean 1, so sigma and the noise from replicates of a weighted fit
are those of a point of average weight; ``info`` names the test, its p-value and the source.
The campaign's point tables carry ``<R>_std`` (the spread of the samples within a point) but
no sample count, so their weights come from step 2 or are equal.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pandas as pd
from scipy import stats

from ..errors import BadInput

#: Level of the tests that decide the noise is unequal.
WEIGHT_LEVEL = 0.01
#: Columns holding the number of samples averaged into each point.
COUNT_COLUMNS = ("n_samples", "samples")
#: The variable a variance model is built in.
VARIANCE_VARIABLE = "qbar"


def bartlett(variances: np.ndarray, dof: np.ndarray) -> tuple[float, float]:
    """Bartlett's statistic and p-value for k variance estimates s_i^2 with v_i dof:
    T = (V ln s_p^2 - sum v_i ln s_i^2) / (1 + (sum 1/v_i - 1/V) / (3 (k - 1))), V = sum v_i,
    s_p^2 = sum v_i s_i^2 / V; T ~ chi2(k - 1) under equal variances."""
    s2 = np.asarray(variances, dtype=float)
    v = np.asarray(dof, dtype=float)
    k = s2.size
    V = float(v.sum())
    sp2 = float(np.sum(v * s2) / V)
    c = 1.0 + (float(np.sum(1.0 / v)) - 1.0 / V) / (3.0 * (k - 1))
    T = (V * np.log(sp2) - float(np.sum(v * np.log(s2)))) / c
    return float(T), float(stats.chi2.sf(T, k - 1))


def brown_forsythe(y: np.ndarray, groups: np.ndarray) -> tuple[float, float, int] | None:
    """Brown-Forsythe test over the groups with >= 2 points: the one-way ANOVA F of
    z = |y - median_g| across the groups (G - 1, N - G dof). (F, p, number of groups), None
    with fewer than 3 groups."""
    codes, _ = pd.factorize(np.asarray(groups))
    counts = np.bincount(codes)
    use = counts[codes] >= 2
    if np.sum(counts >= 2) < 3:
        return None
    yy, g = np.asarray(y, dtype=float)[use], pd.factorize(codes[use])[0]
    med = pd.Series(yy).groupby(g).median().to_numpy()
    z = np.abs(yy - med[g])
    n_g = np.bincount(g)
    G, N = n_g.size, yy.size
    zbar_g = np.bincount(g, weights=z) / n_g
    within = float(np.sum((z - zbar_g[g]) ** 2)) / (N - G)
    if within <= 0:
        return None
    F = float(np.sum(n_g * (zbar_g - float(z.mean())) ** 2)) / (G - 1) / within
    return float(F), float(stats.f.sf(F, G - 1, N - G)), int(G)


def variance_trend(
    variances: np.ndarray, dof: np.ndarray, x: np.ndarray
) -> tuple[float, float, float]:
    """Likelihood-ratio test of the variance model sigma_g^2 = c exp(2 k x_g) against equal
    variances, for group variances s_g^2 with v_g dof (normal theory, as Bartlett's test):
    l(c, k) = -1/2 sum v_g (log sigma_g^2 + s_g^2 / sigma_g^2), c profiled out
    (c = sum v_g s_g^2 exp(-2 k x_g) / V); LR = 2 (l(k_hat) - l(0)) ~ chi2(1). With
    x = log qbar, force noise over qbar gives k = -1. Returns (LR, p, k_hat)."""
    from scipy.optimize import minimize_scalar

    s2 = np.asarray(variances, dtype=float)
    v = np.asarray(dof, dtype=float)
    x = np.asarray(x, dtype=float) - float(np.mean(x))
    V = float(v.sum())

    def nll(k: float) -> float:
        c = float(np.sum(v * s2 * np.exp(-2.0 * k * x)) / V)
        return 0.5 * (V * np.log(c) + 2.0 * k * float(np.sum(v * x)) + V)

    best = minimize_scalar(nll, bounds=(-4.0, 4.0), method="bounded")
    lr = max(2.0 * (nll(0.0) - float(best.fun)), 0.0)
    return float(lr), float(stats.chi2.sf(lr, 1)), float(best.x)


def noise_weights(
    frame: Any,
    response: str,
    groups: np.ndarray | None = None,
    *,
    level: float = WEIGHT_LEVEL,
) -> tuple[np.ndarray | None, dict[str, Any]]:
    """Weights 1/variance (mean 1) of the points of ``frame`` by the rule of this module,
    or None for equal weights; and the ``info`` saying which source and test decided."""
    df = frame
    std_col = f"{response}_std"
    count_col = next((c for c in (f"{response}_n", *COUNT_COLUMNS) if c in df.columns), None)
    if std_col in df.columns and count_col is not None:
        s = df[std_col].to_numpy(dtype=float)
        m = df[count_col].to_numpy(dtype=float)
        if np.all(np.isfinite(s)) and np.all(s > 0) and np.all(m >= 2):
            _, p = bartlett(s**2, m - 1)
            info = {"test": "Bartlett", "p_value": p, "column": std_col, "count": count_col}
            if p < level:
                w = m / s**2
                return w / w.mean(), {
                    **info,
                    "source": "standard errors of the point means",
                    "mean_inverse_variance": float(w.mean()),
                }
            return None, {**info, "source": "equal"}
    if groups is None:
        return None, {"source": "equal", "test": None, "reason": "no replicate groups"}
    y = df[response].to_numpy(dtype=float)
    q = None
    if VARIANCE_VARIABLE in df.columns:
        q = df[VARIANCE_VARIABLE].to_numpy(dtype=float)
        if not (np.all(np.isfinite(q)) and np.all(q > 0)):
            raise BadInput(f"{VARIANCE_VARIABLE}: must be positive and finite to weight points")
    codes, _ = pd.factorize(np.asarray(groups))
    counts = np.bincount(codes)
    g = np.flatnonzero(counts >= 2)
    lq = None
    if q is not None and g.size >= 3:
        lq = np.log(np.bincount(codes, weights=q)[g] / counts[g])
        if np.ptp(lq) < np.log(1.2):
            lq = None  # qbar hardly differs between the groups: no trend to test
    mean_y = np.bincount(codes, weights=y) / counts
    ss = np.bincount(codes, weights=(y - mean_y[codes]) ** 2)
    dof = counts[g] - 1
    s2 = ss[g] / dof
    if lq is not None and np.all(s2 > 0):
        _, p, k = variance_trend(s2, dof, lq)
        info: dict[str, Any] = {
            "test": "likelihood ratio of sigma = c qbar^k (replicate groups)",
            "p_value": p,
            "n_groups": int(g.size),
        }
        if p >= level:
            return None, {**info, "source": "equal"}
        w = q ** (-2.0 * k)
        mean_w = float(w.mean())
        # the exponent's standard error from the expected information of the profile
        # likelihood: I(k) = 2 sum v_g (x_g - xbar_v)^2, x = log qbar, xbar_v v-weighted
        # (> 0: qbar differs between the groups by 20 % or more, checked above)
        xc = lq - float(np.sum(dof * lq) / np.sum(dof))
        k_se = float(1.0 / np.sqrt(2.0 * float(np.sum(dof * xc**2))))
        return w / mean_w, {
            **info,
            "source": "variance model in qbar",
            "model": "sigma = c qbar^k",
            "exponent": k,
            "exponent_std_error": k_se,
            # the qbar of a point of weight 1, whose noise is the model's sigma
            "qbar_reference": float(mean_w ** (-1.0 / (2.0 * k))) if k else float(q.mean()),
        }
    bf = brown_forsythe(y, groups)
    if bf is None:
        return None, {
            "source": "equal",
            "test": None,
            "reason": "fewer than 3 replicate groups to test the noise for equality",
        }
    _, p, n_groups = bf
    info = {"test": "Brown-Forsythe", "p_value": p, "n_groups": n_groups}
    if p >= level:
        return None, {**info, "source": "equal"}
    why = "no qbar column" if q is None else "qbar hardly differs between the groups"
    return None, {**info, "source": "equal", "reason": f"unequal noise, but {why}"}


def noise_scale(info: dict[str, Any] | None, frame: Any) -> tuple[np.ndarray | None, str]:
    """The noise of a new point at each row of ``frame`` (anything columns are read from by
    name) relative to a weighted model's
    ``sigma`` (that of a point of weight 1): 1 / sqrt(w(x)) with the fit's own weight rule
    and normaliser, and a sentence saying at what noise the bounds are.

    - variance model in qbar: (qbar / qbar_reference)^k at the rows' ``qbar``; where the
      rows have no qbar, at ``qbar_reference`` (a scalar 1, and the sentence says so);
    - standard errors of the point means: se_i sqrt(mean 1/se^2 of the fit) from the rows'
      ``<R>_std`` and sample count, where they have them, else 1 (a point of the fit's
      average weight, the sentence says so);
    - equal or given weights: None (the model's sigma everywhere; given weights cannot be
      extended to new points, the sentence says so).
    """
    info = info or {}
    src = info.get("source", "equal")
    if src == "variance model in qbar":
        k, q_ref = float(info["exponent"]), info.get("qbar_reference")
        if q_ref is None:  # a model written before the reference was recorded
            return None, "noise of a point of the fit's average weight (no qbar reference)"
        if VARIANCE_VARIABLE in getattr(frame, "columns", frame):
            q = np.asarray(frame[VARIANCE_VARIABLE], dtype=float).reshape(-1)
            if not (np.all(np.isfinite(q)) and np.all(q > 0)):
                raise BadInput(f"{VARIANCE_VARIABLE}: must be positive and finite for the bounds")
            return (q / float(q_ref)) ** k, "noise at each point's qbar (sigma = c qbar^k)"
        return (
            None,
            f"noise of a new point at qbar = {float(q_ref):.4g} Pa (sigma = c qbar^{k:.2f});"
            " give qbar for the noise at another dynamic pressure",
        )
    if src == "standard errors of the point means":
        std, count = info.get("column"), info.get("count")
        mean_w = info.get("mean_inverse_variance")
        cols = getattr(frame, "columns", frame)
        if mean_w is not None and std in cols and count in cols:
            s = np.asarray(frame[std], dtype=float).reshape(-1)
            m = np.asarray(frame[count], dtype=float).reshape(-1)
            if np.all(np.isfinite(s)) and np.all(s > 0) and np.all(m >= 1):
                return s / np.sqrt(m) * np.sqrt(float(mean_w)), "noise from each point's own se"
        return None, "noise of a point of the fit's average weight (no se given for new points)"
    if src == "given":
        return None, "noise of a point of weight 1 (given weights are not known at new points)"
    return None, "equal noise"


def log_noise_variance(info: dict[str, Any] | None, frame: Any) -> np.ndarray | float:
    """The variance of log sigma^2(x) / sigma^2 that the weight rule's estimated parameters
    add at each row (0 where nothing is estimated): for the variance model in qbar,
    (2 ln(qbar / qbar_reference))^2 se(k)^2, the delta method on sigma^2 (qbar/q_ref)^(2k)."""
    info = info or {}
    if info.get("source") != "variance model in qbar" or not info.get("exponent_std_error"):
        return 0.0
    q_ref = info.get("qbar_reference")
    if q_ref is None or VARIANCE_VARIABLE not in getattr(frame, "columns", frame):
        return 0.0
    q = np.asarray(frame[VARIANCE_VARIABLE], dtype=float).reshape(-1)
    log_ratio = 2.0 * np.log(q / float(q_ref))
    with np.errstate(invalid="ignore"):  # at q_ref the noise rests on no exponent: 0
        out = (log_ratio * float(info["exponent_std_error"])) ** 2
    return np.where(log_ratio == 0.0, 0.0, out)


def weights_text(info: dict[str, Any] | None) -> str:
    """One line for summaries: which weights and which test decided."""
    if not info:
        return "equal weights"
    test = info.get("test")
    tested = f" ({test} p = {info['p_value']:.2g})" if test else ""
    src = info.get("source")
    if src == "standard errors of the point means":
        return f"weighted least squares: 1/se^2 of the point means ({info['column']}){tested}"
    if src == "variance model in qbar":
        return (
            f"weighted least squares: noise sigma = c qbar^{info['exponent']:.2f} from the"
            f" replicate groups{tested}; tests weighted"
        )
    if src == "given":
        return "weighted least squares: weights given"
    reason = info.get("reason")
    return "equal weights" + tested + (f"; {reason}" if reason else "")
