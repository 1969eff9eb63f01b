"""Statistics every least-squares fit reports (Klein & Morelli, ch. 5).

Pure functions on the regressor matrix ``X`` (N, p), the response and the residuals:

- :func:`coloured_covariance`: coefficient covariance for coloured residuals (Eq. 25),
  ``(X'X)^-1 X' R_vv X (X'X)^-1`` with R_vv the Toeplitz matrix of the residual
  autocovariance in acquisition order;
- :func:`collinearity`: VIFs from the correlation matrix of the centred regressors (the
  constant handled by centring), condition indices and variance-decomposition proportions
  (Belsley) of the unit-length-scaled X;
- :func:`influence`: leverage (hat-matrix diagonal), internally and externally studentised
  residuals, Cook's distance, points over 3 sigma;
- :func:`press`: PRESS = sum (e_i / (1 - h_ii))^2, leave-one-out from the hat matrix.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

#: Externally studentised residuals beyond this are reported as outliers (sigma units).
OUTLIER_SIGMA = 3.0
#: Condition index above which a near-dependency is reported (Belsley: 30).
CONDITION_LIMIT = 30.0
#: At most this many outliers are listed in Model.info (all are in point diagnostics).
MAX_LISTED = 50


def acquisition_order(frame: Any) -> tuple[np.ndarray, str]:
    """Row order of acquisition: by ``time``, else ``run_order``, else as stored."""
    for col in ("time", "run_order"):
        if hasattr(frame, "columns") and col in frame.columns:
            x = np.asarray(frame[col], dtype=float)
            if np.all(np.isfinite(x)):
                return np.argsort(x, kind="stable"), col
    return np.arange(len(frame)), "row"


def autocovariance(v: np.ndarray, max_lag: int) -> np.ndarray:
    """Sample autocovariance r_k = (1/N) sum_i v_i v_{i+k}, k = 0..max_lag (by FFT)."""
    n = v.size
    max_lag = int(min(max_lag, n - 1))
    if max_lag < 64:
        return np.array([float(v[: n - k] @ v[k:]) / n for k in range(max_lag + 1)])
    size = 1 << int(np.ceil(np.log2(2 * n)))
    f = np.fft.rfft(v, size)
    return np.fft.irfft(f * np.conj(f), size)[: max_lag + 1] / n


def correlation_lags(v: np.ndarray, max_lag: int | None = None) -> int:
    """Lags of the residual autocorrelation to keep: up to the last lag before rho_k first
    falls inside the white-noise band |rho| < 2/sqrt(N); at most ``max_lag`` (N/4, <= 500)."""
    n = v.size
    if max_lag is None:
        max_lag = int(min(max(n // 4, 1), 500))
    max_lag = max(0, min(max_lag, n - 1))
    if max_lag == 0:
        return 0
    r = autocovariance(v, min(max_lag, 8))  # usually enough; the FFT only when it is not
    if r.size - 1 < max_lag and np.all(np.abs(r[1:] / r[0]) >= 2.0 / np.sqrt(n)):
        r = autocovariance(v, max_lag)
    if r[0] <= 0:
        return 0
    rho = r / r[0]
    band = 2.0 / np.sqrt(n)
    inside = np.flatnonzero(np.abs(rho[1:]) < band)
    return int(inside[0]) if inside.size else int(r.size - 1)


def coloured_covariance(
    X: np.ndarray,
    resid: np.ndarray,
    xtx_inv: np.ndarray,
    *,
    max_lag: int | None = None,
) -> tuple[np.ndarray, dict[str, Any]]:
    """Eq. 25: Cov = (X'X)^-1 X' R_vv X (X'X)^-1, rows of X and resid in acquisition order.

    R_vv[i, j] = r_|i-j|, the residual autocovariance, kept (untapered, as in Eq. 25) up to the
    lag where the autocorrelation becomes indistinguishable from white (see
    :func:`correlation_lags`); summing all N lags would cancel, since X'v = 0 for least-squares
    residuals. If the truncated matrix is not positive semi-definite the Bartlett taper
    1 - k/(L+1) is applied instead. The autocovariance is scaled by N/(N-p), so that with
    L = 0 this is exactly the white-residual covariance s^2 (X'X)^-1 of Eq. 23.
    """
    n, p = X.shape
    L = correlation_lags(resid, max_lag)
    r = autocovariance(resid, L) * (n / max(n - p, 1))
    base = r[0] * (X.T @ X)
    lagged = [X[: n - k].T @ X[k:] for k in range(1, L + 1)]
    taper = "none"
    middle = base + sum((r[k] * (C + C.T) for k, C in enumerate(lagged, 1)), np.zeros((p, p)))
    if L and np.linalg.eigvalsh(0.5 * (middle + middle.T))[0] < 0:
        taper = "bartlett"
        middle = base + sum(
            ((1.0 - k / (L + 1.0)) * r[k] * (C + C.T) for k, C in enumerate(lagged, 1)),
            np.zeros((p, p)),
        )
    cov = xtx_inv @ middle @ xtx_inv
    cov = 0.5 * (cov + cov.T)
    rho1 = float(r[1] / r[0]) if L >= 1 and r[0] > 0 else _lag1(resid)
    return cov, {"lags": int(L), "rho1": rho1, "taper": taper}


def _lag1(v: np.ndarray) -> float:
    if v.size < 2:
        return 0.0
    r0 = float(v @ v)
    return float(v[:-1] @ v[1:]) / r0 if r0 > 0 else 0.0


def collinearity(
    X: np.ndarray, terms: Sequence[Any], R: np.ndarray | None = None
) -> dict[str, Any]:
    """VIF, condition indices and variance-decomposition proportions of the regressors.

    VIF_j = 1 / (1 - R_j^2) from regressing column j on the others *with* the constant:
    the diagonal of the inverse correlation matrix of the centred columns (the constant has
    no VIF). Without a constant in the model the columns are scaled but not centred.
    Condition indices eta_k = mu_max / mu_k from the SVD of X with unit-length columns;
    proportion pi_jk = (v_jk / mu_k)^2 / sum_k (v_jk / mu_k)^2 (Belsley, Kuh & Welsch).
    Everything follows from R of X = QR (p x p): pass it to skip the QR of X.
    """
    p = X.shape[1] if R is None else R.shape[1]
    names = [str(t) for t in terms]
    if R is None:
        R = np.linalg.qr(X, mode="r")
    const = [j for j, t in enumerate(terms) if getattr(t, "is_constant", False)]
    others = [j for j in range(p) if j not in const]
    vif: list[float | None] = [None] * p
    if others:
        # R of [1, others]: its trailing block is R of the others with the mean removed
        Rp = np.linalg.qr(R[:, const[:1] + others], mode="r")
        R22 = Rp[len(const[:1]) :, len(const[:1]) :]
        norm = np.linalg.norm(R22, axis=0)
        d = np.abs(np.diag(R22))
        if np.all(d > 1e-12 * np.where(norm > 0, norm, 1.0)):
            Rinv = np.linalg.solve(R22, np.eye(R22.shape[0]))
            diag = np.einsum("ij,ij->i", Rinv, Rinv) * norm**2
            for j, v in zip(others, diag, strict=True):
                vif[j] = float(v)
        else:
            for j in others:
                vif[j] = float("inf")
    norm = np.linalg.norm(R, axis=0)
    norm = np.where(norm > 0, norm, 1.0)
    _, mu, Vt = np.linalg.svd(R / norm)
    mu_safe = np.where(mu > 0, mu, np.finfo(float).tiny)
    ci = mu[0] / mu_safe
    phi = (Vt.T / mu_safe[None, :]) ** 2  # (p terms, p components)
    vdp = phi / phi.sum(axis=1, keepdims=True)
    dependencies = []
    for k in range(p):
        if ci[k] > CONDITION_LIMIT:
            involved = [names[j] for j in range(p) if vdp[j, k] > 0.5]
            if len(involved) >= 2:
                dependencies.append({"condition_index": float(ci[k]), "terms": involved})
    finite_vif = [v for v in vif if v is not None]
    return {
        "vif": {names[j]: vif[j] for j in others},
        "max_vif": max(finite_vif) if finite_vif else None,
        "condition_indices": [float(c) for c in ci],
        "condition_number": float(ci[-1]) if p else 1.0,
        "variance_proportions": [[float(x) for x in row] for row in vdp],
        "dependencies": dependencies,
    }


def influence(Q: np.ndarray, resid: np.ndarray, dof: int) -> dict[str, np.ndarray]:
    """Leverage and studentised residuals from the thin Q of X = QR.

    h_ii = |Q_i|^2; internal r_i = e_i / (s sqrt(1 - h_ii)); external (deleted)
    t_i = e_i / (s_(i) sqrt(1 - h_ii)) with s_(i)^2 = ((N-p) s^2 - e_i^2/(1-h_ii)) / (N-p-1);
    Cook's D_i = r_i^2 h_ii / (p (1 - h_ii)).
    """
    n, p = Q.shape
    h = np.einsum("ij,ij->i", Q, Q)
    rss = float(resid @ resid)
    one_h = np.clip(1.0 - h, 1e-300, None)
    with np.errstate(divide="ignore", invalid="ignore"):
        s2 = rss / dof if dof > 0 else np.nan
        internal = resid / np.sqrt(s2 * one_h)
        if dof > 1:
            s2_del = np.clip((rss - resid**2 / one_h) / (dof - 1), 0.0, None)
            external = resid / np.sqrt(s2_del * one_h)
        else:
            external = np.full(n, np.nan)
        cooks = internal**2 * h / (p * one_h)
    exact = h > 1 - 1e-10  # points the fit passes through: residual is zero by construction
    internal[exact] = np.nan
    external[exact] = np.nan
    return {"leverage": h, "studentised": internal, "external": external, "cooks": cooks}


def press(resid: np.ndarray, leverage: np.ndarray) -> float | None:
    """PRESS = sum (e_i / (1 - h_ii))^2 (None if a point has leverage 1)."""
    if np.any(leverage >= 1 - 1e-10):
        return None
    return float(np.sum((resid / (1.0 - leverage)) ** 2))


def outliers(external: np.ndarray, index: np.ndarray | None = None) -> dict[str, Any]:
    """Points whose externally studentised residual exceeds 3 in magnitude."""
    t = np.nan_to_num(external, nan=0.0)
    bad = np.flatnonzero(np.abs(t) > OUTLIER_SIGMA)
    bad = bad[np.argsort(-np.abs(t[bad]))]
    idx = np.arange(t.size) if index is None else np.asarray(index)
    return {
        "n_outliers": int(bad.size),
        "outliers": [{"index": int(idx[i]), "t": float(t[i])} for i in bad[:MAX_LISTED]],
    }
