"""The one coloured-residual (HAC) covariance (tunnelsid.model.stats), used by least-squares
fits and indicial models alike, against the textbook formula written out densely here:
Cov = (X'X)^-1 X' R_vv X (X'X)^-1, R_vv[i, j] = w(|i-j|/(K+1)) r(|i-j|) (Klein & Morelli
Eq. 5.75 / seed Eq. 25), r(k) = (1/N) sum_i v_i v_(i+k), w the Parzen window."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import block_diag, toeplitz

from tunnelsid.model import stats


def parzen(x: float) -> float:
    return 1 - 6 * x**2 + 6 * x**3 if x <= 0.5 else 2 * (1 - x) ** 3


def textbook_r_vv(runs: list[np.ndarray], K: int) -> np.ndarray:
    """Block-diagonal R_vv (runs do not correlate) from the pooled, windowed autocovariance,
    by explicit loops."""
    n_total = sum(v.size for v in runs)
    r = np.zeros(K + 1)
    for k in range(K + 1):
        r[k] = sum(sum(v[i] * v[i + k] for i in range(v.size - k)) for v in runs) / n_total
        r[k] *= parzen(k / (K + 1))
    blocks = []
    for v in runs:
        col = np.zeros(v.size)
        col[: K + 1] = r[: v.size]
        blocks.append(toeplitz(col))
    return block_diag(*blocks)


def ar1(rng, n: int, phi: float) -> np.ndarray:
    e = rng.standard_normal(n)
    for i in range(1, n):
        e[i] = phi * e[i - 1] + np.sqrt(1 - phi**2) * e[i]
    return e


def regression(rng, n: int, phi: float):
    t = np.linspace(0, 1, n)
    X = np.column_stack([np.ones(n), t, np.sin(7 * t)])
    y = X @ [1.0, 2.0, -0.5] + 0.1 * ar1(rng, n, phi)
    xtx_inv = np.linalg.inv(X.T @ X)
    v = y - X @ (xtx_inv @ X.T @ y)
    return X, v, xtx_inv


@pytest.mark.parametrize(("phi", "n"), [(0.6, 300), (0.95, 400)])  # short and long windows
def test_coloured_covariance_equals_the_dense_textbook_formula(phi, n):
    X, v, xtx_inv = regression(np.random.default_rng(1), n, phi)
    cov, info = stats.coloured_covariance(X, v, xtx_inv)
    K = info["lags"]
    assert K > 0 if phi == 0.6 else K > 32  # the lagged-product and the FFT paths
    p = X.shape[1]
    R = textbook_r_vv([v], K) * n / (n - p)
    expected = xtx_inv @ X.T @ R @ X @ xtx_inv
    np.testing.assert_allclose(cov, expected, rtol=1e-10, atol=1e-14 * np.abs(expected).max())


def test_white_residuals_give_exactly_the_white_covariance():
    rng = np.random.default_rng(3)
    for _ in range(20):
        X, v, xtx_inv = regression(rng, 200, 0.0)
        cov, info = stats.coloured_covariance(X, v, xtx_inv)
        if info["lags"] == 0:  # lag 1 inside the white-noise band (95 % of the time)
            s2 = v @ v / (200 - 3)
            np.testing.assert_allclose(cov, s2 * xtx_inv, rtol=1e-12)
            return
    pytest.fail("no white-looking residuals in 20 draws")


def test_pooled_runs_match_the_block_diagonal_textbook_formula():
    """The indicial models' form: per-run sensitivity blocks, one pooled autocovariance."""
    rng = np.random.default_rng(5)
    runs = [0.01 * ar1(rng, n, 0.8) for n in (150, 220, 180)]
    S = [rng.standard_normal((v.size, 2)) for v in runs]
    r, K = stats.residual_autocovariance(runs)
    assert 0 < K <= 150 // 4
    middle = stats.coloured_middle(r, S)
    Sall = np.vstack(S)
    np.testing.assert_allclose(middle, Sall.T @ textbook_r_vv(runs, K) @ Sall, rtol=1e-10)


def test_the_window_tracks_the_long_run_variance_of_ar1_noise():
    # the variance of a mean of AR(1) noise is (1 + phi)/(1 - phi) / N times the white one
    rng = np.random.default_rng(7)
    phi, n = 0.8, 4000
    X = np.ones((n, 1))
    ratios = []
    for _ in range(30):
        v = ar1(rng, n, phi)
        v = v - v.mean()
        cov, _ = stats.coloured_covariance(X, v, np.array([[1.0 / n]]))
        ratios.append(cov[0, 0] / (np.var(v) / n))
    # 30 draws: the mean ratio's scatter is a few %; the Parzen window's bias about 3 %
    assert np.mean(ratios) == pytest.approx((1 + phi) / (1 - phi), rel=0.1)
