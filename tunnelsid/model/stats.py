"""Statistics every least-squares fit reports (Klein & Morelli, ch. 5).

Pure functions on the regressor matrix ``X`` (N, p), the response and the residuals:

- the one coloured-residual (HAC) covariance: :func:`residual_autocovariance` (pooled
  over runs, Parzen lag window), :func:`coloured_middle` ``sum S' R_vv S`` and
  :func:`sandwich`; :func:`coloured_covariance` (Eq. 25) ``(X'X)^-1 X' R_vv X (X'X)^-1``
  for a least-squares fit with rows in acquisition order; the indicial models use the same
  pieces on their output sensitivities (Eq. 16-17);
- :func:`collinearity`: VIFs from the correlation matrix of the centred regressors (the
  constant handled by centring), condition indices and variance-decomposition proportions
  (Belsley) of the unit-length-scaled X;
- :func:`influence`: leverage (hat-matrix diagonal), internally and externally studentised
  residuals, Cook's distance;
- :func:`outlier_test`: bad points by externally studentised residuals, Bonferroni bound;
- :func:`press`: PRESS = sum (e_i / (1 - h_ii))^2, leave-one-out from the hat matrix.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from scipy import signal

#: Family-wise level of the outlier test (Bonferroni over the points; see outlier_test).
OUTLIER_LEVEL = 0.01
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


def residual_autocovariance(
    residuals: Sequence[np.ndarray], max_lag: int | None = None
) -> tuple[np.ndarray, int]:
    """Pooled autocovariance r(k) of per-run residuals and the lag window K used.

    r(k) = sum_runs sum_i v_i v_{i+k} / N (runs never correlate with each other). K is five
    times the last lag before |r(k)/r(0)| first falls inside the white-noise band 2/sqrt(N)
    (0, the white covariance, when lag 1 is already inside), capped at a quarter of the
    shortest run (or ``max_lag``); the returned r holds the Parzen-weighted
    r(k) w(k/(K+1)) for k = 0..K (w = 1 - 6x^2 + 6x^3 to x = 1/2, then 2(1-x)^3), whose
    non-negative spectral window keeps the Toeplitz matrix positive semi-definite. For AR(1)
    residuals this recovers the long-run variance to within 2-3 % (Bartlett at 3x: 9 %).
    """
    runs = [np.asarray(v, dtype=float) for v in residuals if np.size(v)]
    n_total = sum(v.size for v in runs)
    shortest = min(v.size for v in runs)
    cap = max(1, shortest // 4) if max_lag is None else max(1, min(max_lag, shortest - 1))
    r = sum(lag_products(v, cap) for v in runs) / n_total
    return parzen_window(r, n_total)


def lag_products(v: np.ndarray, max_lag: int) -> np.ndarray:
    """s_k = sum_i v_i v_{i+k} for k = 0..max_lag (0 where k reaches past the series), by
    FFT (zero-padded to at least the length plus the lags: no wrap-around into them)."""
    from scipy import fft

    v = np.asarray(v, dtype=float)
    out = np.zeros(max_lag + 1)
    top = min(max_lag, v.size - 1)
    if top < 0:
        return out
    nfft = fft.next_fast_len(v.size + top + 1, real=True)
    f = fft.rfft(v, nfft)
    out[: top + 1] = fft.irfft(f.real**2 + f.imag**2, nfft)[: top + 1]
    return out


def parzen_window(r: np.ndarray, n_total: int) -> tuple[np.ndarray, int]:
    """The lag window of :func:`residual_autocovariance` applied to the raw pooled
    autocovariance r(0..cap) of ``n_total`` residuals (a streamed fit accumulates r chunk by
    chunk): K = 5 x the last lag before the white-noise band, at most cap, Parzen weights."""
    cap = r.size - 1
    if r[0] <= 0:
        return r[:1], 0
    rho = r / r[0]
    band = 2.0 / np.sqrt(n_total)
    inside = np.flatnonzero(np.abs(rho[1:]) < band)
    first = int(inside[0]) + 1 if inside.size else cap
    K = int(min(cap, 5 * (first - 1)))
    x = np.arange(K + 1) / (K + 1.0)
    weights = np.where(x <= 0.5, 1.0 - 6.0 * x**2 + 6.0 * x**3, 2.0 * (1.0 - x) ** 3)
    return r[: K + 1] * weights, K


def toeplitz_product(r: np.ndarray, X: np.ndarray) -> np.ndarray:
    """``R_vv X`` for the symmetric Toeplitz R_vv with first row r (r[0..K]), X of shape (n, p)."""
    if r.size == 1:
        return r[0] * X
    kernel = np.concatenate((r[:0:-1], r))
    return signal.fftconvolve(X, kernel[:, None], mode="same", axes=0)


def coloured_middle(r: np.ndarray, blocks: Sequence[np.ndarray]) -> np.ndarray:
    """``sum_runs S_run' R_vv S_run`` for the per-run sensitivity/regressor blocks.

    Short lag windows use the lagged products ``r_0 S'S + sum_k r_k (S_k' S + S' S_k)``
    directly; long ones the FFT convolution."""
    p = blocks[0].shape[1]
    G = np.zeros((p, p))
    K = r.size - 1
    for S in blocks:
        if K <= 32:
            G += r[0] * (S.T @ S)
            for k in range(1, min(K, S.shape[0] - 1) + 1):
                C = S[k:].T @ S[:-k]
                G += r[k] * (C + C.T)
        else:
            G += S.T @ toeplitz_product(r, S)
    return 0.5 * (G + G.T)


def sandwich(info_inv: np.ndarray, middle: np.ndarray) -> np.ndarray:
    """``A^-1 G A^-1``, symmetrised."""
    cov = info_inv @ middle @ info_inv
    return 0.5 * (cov + cov.T)


def coloured_covariance(
    X: np.ndarray,
    resid: np.ndarray,
    xtx_inv: np.ndarray,
    *,
    max_lag: int | None = None,
) -> tuple[np.ndarray, dict[str, Any]]:
    """Eq. 25: Cov = (X'X)^-1 X' R_vv X (X'X)^-1, rows of X and resid in acquisition order.

    R_vv is the Toeplitz matrix of the Parzen-windowed residual autocovariance of
    :func:`residual_autocovariance` (the one coloured-residual rule, shared with the indicial
    models), scaled by N/(N-p) so that white residuals (lag window 0) give exactly the
    white-residual covariance s^2 (X'X)^-1 of Eq. 23.
    """
    n, p = X.shape
    r, K = residual_autocovariance([resid], max_lag)
    r = r * (n / max(n - p, 1))
    cov = sandwich(xtx_inv, coloured_middle(r, [X]))
    rho1 = _lag1(resid)
    return cov, {"lags": int(K), "rho1": rho1, "window": "parzen"}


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
    Cook's D_i = r_i^2 h_ii / (p (1 - h_ii)); ``one_minus_leverage`` 1 - h_ii clipped at
    1e-300 (the one clip every 1 / (1 - h) uses).
    """
    n, p = Q.shape
    h = np.einsum("ij,ij->i", Q, Q)
    rss = float(resid @ resid)
    one_h = np.clip(1.0 - h, 1e-300, None)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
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
    cooks[exact] = np.nan
    return {
        "leverage": h,
        "one_minus_leverage": one_h,  # 1 - h_ii, clipped above 0
        "studentised": internal,
        "external": external,
        "cooks": cooks,
    }


def press(resid: np.ndarray, leverage: np.ndarray) -> float | None:
    """PRESS = sum (e_i / (1 - h_ii))^2 (None if a point has leverage 1)."""
    if np.any(leverage >= 1 - 1e-10):
        return None
    return float(np.sum((resid / (1.0 - leverage)) ** 2))


def outlier_test(
    X: np.ndarray,
    y: np.ndarray,
    *,
    level: float = OUTLIER_LEVEL,
    max_outliers: int | None = None,
    weights: np.ndarray | None = None,
) -> list[dict[str, Any]]:
    """Bad points: externally studentised residuals with a Bonferroni bound over the points.

    t_i = e_i / (s_(i) sqrt(1 - h_ii)), s_(i)^2 = (RSS - e_i^2 / (1 - h_ii)) / (N - p - 1),
    is Student-t with N - p - 1 dof for a point of the model's noise; the largest |t_i| is
    flagged when N * 2 P(T > |t_i|) < ``level`` (family-wise over the N points), then the
    test is repeated on the points left (so one spike does not mask another), at most
    ``max_outliers`` times (default N // 10) and while N - p - 1 >= 3. ``weights`` (1 /
    relative variance) studentise in the weighted fit. Returns one dict per flagged point,
    worst first: ``row`` (index into ``y``), ``residual`` (y - fit of the points left),
    ``studentised`` t_i, ``p_value`` (Bonferroni-adjusted).
    """
    from scipy import stats as sstats

    X = np.asarray(X, dtype=float)
    y = np.asarray(y, dtype=float)
    n = y.size
    sw = np.ones(n) if weights is None else np.sqrt(np.asarray(weights, dtype=float))
    limit = max(n // 10, 1) if max_outliers is None else int(max_outliers)
    keep = np.ones(n, dtype=bool)
    out: list[dict[str, Any]] = []
    while len(out) < limit:
        idx = np.flatnonzero(keep)
        Xw, yw = X[idx] * sw[idx, None], y[idx] * sw[idx]
        Q, R = np.linalg.qr(Xw)
        rank = int(np.sum(np.abs(np.diag(R)) > 1e-10 * max(np.abs(np.diag(R)).max(), 1e-300)))
        dof = idx.size - rank
        if dof - 1 < 3:
            break
        ew = yw - Q @ (Q.T @ yw)
        h = np.sum(Q * Q, axis=1)
        one_h = 1.0 - h
        ok = one_h > 1e-10
        rss = float(ew @ ew)
        s2_del = np.clip((rss - ew**2 / np.where(ok, one_h, 1.0)) / (dof - 1), 1e-300, None)
        t = np.where(ok, ew / np.sqrt(s2_del * np.where(ok, one_h, 1.0)), 0.0)
        j = int(np.argmax(np.abs(t)))
        p = min(1.0, n * 2.0 * float(sstats.t.sf(abs(t[j]), dof - 1)))
        if not p < level:
            break
        row = int(idx[j])
        out.append(
            {
                "row": row,
                "residual": float(ew[j] / sw[row]),
                "studentised": float(t[j]),
                "p_value": p,
            }
        )
        keep[row] = False
    return out


def stuck_readings(
    y: np.ndarray, order: np.ndarray, sigma: float, *, level: float = OUTLIER_LEVEL
) -> list[dict[str, Any]]:
    """Readings of a frozen channel: runs of consecutive points (in acquisition ``order``)
    whose response is the very same number.

    Two readings with noise sigma agree to the data's resolution q (:func:`resolution`:
    the decimal step its values are written in) with probability about
    q / (2 sqrt(pi) sigma); a run of k equal readings has probability (that)^(k - 1). A run
    is flagged when N times it is below ``level`` (Bonferroni over the N points a run can
    start at); its repeats (all but the first, the last reading before the channel froze)
    are returned, rows of ``y``: ``row``, ``first_row``, ``run`` (k), ``value``,
    ``p_value``. Coarsely rounded tables
    need longer runs; a response that is noise about a constant at the resolution is
    never flagged."""
    y = np.asarray(y, dtype=float)
    n = y.size
    if n < 3 or np.unique(y).size < 2 or not sigma > 0:
        return []
    q = resolution(y)
    agree = min(1.0, q / (2.0 * np.sqrt(np.pi) * sigma))
    yo = y[np.asarray(order)]
    out: list[dict[str, Any]] = []
    start = 0
    for i in range(1, n + 1):
        if i < n and yo[i] == yo[start]:
            continue
        k = i - start
        if k >= 2:
            p = min(1.0, n * agree ** (k - 1))
            if p < level:
                first = int(order[start])
                out += [
                    {
                        "row": int(order[j]),
                        "first_row": first,
                        "run": int(k),
                        "value": float(yo[start]),
                        "p_value": float(p),
                    }
                    for j in range(start + 1, i)
                ]
        start = i
    return out


def resolution(values: np.ndarray) -> float:
    """The step values are written in: 10^-d for the fewest decimals d <= 15 that hold
    every finite value exactly (a table rounded to 4 decimals: 1e-4), else the spacing of
    doubles at the largest |value| (full precision)."""
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return 0.0
    top = float(np.max(np.abs(v)))
    for d in range(16):
        scaled = v * 10.0**d
        tol = 8.0 * np.finfo(float).eps * np.maximum(1.0, np.abs(scaled))
        if np.all(np.abs(scaled - np.round(scaled)) <= tol):
            return 10.0**-d
        if 10.0**-d < 1e3 * np.spacing(top):
            break
    return float(np.spacing(top))


def outliers(flagged: Sequence[dict[str, Any]], index: np.ndarray | None = None) -> dict[str, Any]:
    """``Model.info`` entries of :func:`outlier_test`'s points (rows mapped by ``index``)."""
    idx = None if index is None else np.asarray(index)
    rows = [
        {**f, "row": int(f["row"] if idx is None else idx[f["row"]])} for f in flagged[:MAX_LISTED]
    ]
    every = [int(f["row"] if idx is None else idx[f["row"]]) for f in flagged]
    return {"n_outliers": len(flagged), "outliers": rows, "outlier_rows": every}
