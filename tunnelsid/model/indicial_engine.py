"""Numerics of the indicial (first-order lag) state: exact discretisation, scans, statistics.

The state ``x_dot = -b x + u`` with ``u = a(alpha) alpha_dot`` (1/s) is discretised exactly
for ``b`` held over each sample interval h and ``u`` linear between samples (first-order
hold)::

    x[k+1] = phi x[k] + (g0 - g1) u[k] + g1 u[k+1]
    phi = exp(-z),  g0 = h (1 - e^-z) / z,  g1 = h (z - 1 + e^-z) / z^2,   z = b h

The linear recurrence is solved with cumulative sums in blocks (``state_scan``), so a run of
20,000 samples costs a few vectorised passes rather than a Python loop per sample.

Also here: residual autocovariance with its lag window, the coloured-residual covariance
``(S'S)^-1 S' R_vv S (S'S)^-1`` (Morelli & Klein Eq. 16-17 / Eq. 25) and a stepwise
regression whose partial F uses that covariance, so serially correlated residuals of a time
history do not let spurious terms in.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy import signal

#: |b h| is clipped here: exp(-300) is zero for every practical purpose.
_Z_CLIP = 300.0
#: below this |z| the phi-functions use their Taylor series (truncation < 1e-13).
_Z_SERIES = 1e-2


@dataclass(frozen=True)
class Discretisation:
    """Per-interval coefficients of the exact first-order-hold discretisation and their
    derivatives with respect to b (for the output-error sensitivities)."""

    h: np.ndarray  # interval, s
    z: np.ndarray  # b h, clipped
    phi: np.ndarray
    g_now: np.ndarray  # g0 - g1, multiplies u[k]
    g_next: np.ndarray  # g1, multiplies u[k+1]
    dphi_db: np.ndarray
    dg_now_db: np.ndarray
    dg_next_db: np.ndarray


def discretise(h: np.ndarray, b: np.ndarray | float) -> Discretisation:
    """Exact discretisation of ``x_dot = -b x + u`` over intervals ``h`` (s), ``b`` in 1/s."""
    h = np.asarray(h, dtype=float)
    b = np.broadcast_to(np.asarray(b, dtype=float), h.shape)
    z = np.clip(b * h, -_Z_CLIP, _Z_CLIP)
    small = np.abs(z) < _Z_SERIES
    zs = np.where(small, 1.0, z) if small.any() else z  # safe divisor where the series is used
    ez = np.exp(-zs)
    em1 = np.expm1(-zs)  # e^-z - 1 without cancellation
    z2 = zs * zs
    e1 = -em1 / zs
    e2 = (zs + em1) / z2
    de1 = (zs * ez + em1) / z2
    de2 = -em1 / z2 - 2.0 * (zs + em1) / (z2 * zs)
    if small.any():
        zz = z[small]
        e1[small] = 1 - zz / 2 + zz**2 / 6 - zz**3 / 24 + zz**4 / 120
        e2[small] = 0.5 - zz / 6 + zz**2 / 24 - zz**3 / 120 + zz**4 / 720
        de1[small] = -0.5 + zz / 3 - zz**2 / 8 + zz**3 / 30 - zz**4 / 144
        de2[small] = -1 / 6 + zz / 12 - zz**2 / 40 + zz**3 / 180 - zz**4 / 1008
    phi = ez if not small.any() else np.exp(-z)
    g0, g1 = h * e1, h * e2
    h2 = h * h
    return Discretisation(
        h=h,
        z=z,
        phi=phi,
        g_now=g0 - g1,
        g_next=g1,
        dphi_db=-h * phi,
        dg_now_db=h2 * (de1 - de2),
        dg_next_db=h2 * de2,
    )


def state_scan(z: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Solve ``x[k+1] = exp(-z[k]) x[k] + w[..., k]`` with ``x[..., 0] = 0``.

    ``z`` has shape (n-1,), ``w`` shape (m, n-1); returns x of shape (m, n). Within a block
    where the cumulative |z| stays below 300, ``x[k+1] = e^{L_k} (x_s + sum_{j<=k} w_j
    e^{-L_j})`` with ``L_k = -sum_{i=s..k} z_i``; blocks are chained through their last state.
    """
    w = np.atleast_2d(np.asarray(w, dtype=float))
    m, n1 = w.shape
    x = np.zeros((m, n1 + 1))
    if n1 == 0:
        return x
    block = (np.cumsum(np.abs(z)) // _Z_CLIP).astype(np.int64)
    cuts = np.flatnonzero(np.diff(block)) + 1
    starts = np.concatenate(([0], cuts))
    ends = np.concatenate((cuts, [n1]))
    for s, e in zip(starts, ends, strict=True):
        L = -np.cumsum(z[s:e])
        acc = np.cumsum(w[:, s:e] * np.exp(-L), axis=1)
        x[:, s + 1 : e + 1] = np.exp(L) * (x[:, s : s + 1] + acc)
    return x


def forcing(d: Discretisation, u: np.ndarray) -> np.ndarray:
    """Per-interval forcing ``(g0 - g1) u[k] + g1 u[k+1]`` for inputs u of shape (m, n)."""
    u = np.atleast_2d(u)
    return d.g_now * u[:, :-1] + d.g_next * u[:, 1:]


# -- residual statistics ---------------------------------------------------------------------


def residual_autocovariance(
    residuals: Sequence[np.ndarray], max_lag: int | None = None
) -> tuple[np.ndarray, int]:
    """Pooled autocovariance r(k) of per-run residuals and the lag window K used.

    r(k) = sum_runs sum_i v_i v_{i+k} / N (runs never correlate with each other). K is five
    times the first lag where |r(k)/r(0)| falls inside the white-noise band 2/sqrt(N),
    capped at a quarter of the shortest run; the returned r holds the Parzen-weighted
    r(k) w(k/(K+1)) for k = 0..K (w = 1 - 6x^2 + 6x^3 to x = 1/2, then 2(1-x)^3), whose
    non-negative spectral window keeps the Toeplitz matrix positive semi-definite. For AR(1)
    residuals this recovers the long-run variance to within 2-3 % (Bartlett at 3x: 9 %).
    """
    runs = [np.asarray(v, dtype=float) for v in residuals if np.size(v)]
    n_total = sum(v.size for v in runs)
    shortest = min(v.size for v in runs)
    cap = max(1, shortest // 4) if max_lag is None else max(1, min(max_lag, shortest - 1))
    r = np.zeros(cap + 1)
    for v in runs:
        nfft = 1 << int(np.ceil(np.log2(2 * v.size)))
        f = np.fft.rfft(v, nfft)
        r += np.fft.irfft(f * np.conj(f), nfft)[: cap + 1]
    r /= n_total
    if r[0] <= 0:
        return r[:1], 0
    rho = r / r[0]
    band = 2.0 / np.sqrt(n_total)
    inside = np.flatnonzero(np.abs(rho[1:]) < band)
    first = int(inside[0]) + 1 if inside.size else cap
    K = int(min(cap, 5 * first))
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


# -- stepwise regression with coloured partial F ---------------------------------------------


@dataclass
class StepwiseResult:
    selected: list[int]
    coefficients: np.ndarray
    steps: list[dict]


def stepwise(
    gram: np.ndarray,
    xty: np.ndarray,
    middle: np.ndarray,
    *,
    forced: Sequence[int],
    candidates: Sequence[int],
    f_enter: float,
    f_remove: float,
    start: Sequence[int] = (),
) -> StepwiseResult:
    """Stepwise regression from sufficient statistics (Klein & Morelli Eq. 20-26).

    ``gram = X'X``, ``xty = X'y``, ``middle = X' R_vv X`` (coloured-residual middle matrix from
    the residuals of the full candidate model). The partial F of term j in a model A is
    ``theta_j^2 / var_j`` with ``var = (X_A'X_A)^-1 middle_A (X_A'X_A)^-1``. At each step the
    candidate with the largest partial F enters if F > f_enter; then any term whose partial F
    is below f_remove leaves (the weakest first). Forced columns never leave.
    """
    forced = list(dict.fromkeys(forced))
    pool = [c for c in dict.fromkeys(candidates) if c not in forced]
    model = forced + [c for c in start if c in pool]
    steps: list[dict] = []
    seen: set[tuple[int, ...]] = {tuple(sorted(model))}

    def partial_f(cols: list[int]) -> tuple[np.ndarray, np.ndarray]:
        if not cols:
            return np.zeros(0), np.zeros(0)
        A = gram[np.ix_(cols, cols)]
        try:
            A_inv = np.linalg.inv(A)
        except np.linalg.LinAlgError:
            return np.zeros(len(cols)), np.zeros(len(cols))
        theta = A_inv @ xty[cols]
        var = np.diag(sandwich(A_inv, middle[np.ix_(cols, cols)]))
        with np.errstate(divide="ignore", invalid="ignore"):
            F = np.where(var > 0, theta**2 / var, 0.0)
        return theta, F

    for _ in range(4 * len(pool) + 4):
        best, best_f = None, f_enter
        for c in pool:
            if c in model:
                continue
            _, F = partial_f(model + [c])
            if F.size and F[-1] > best_f:
                best, best_f = c, float(F[-1])
        changed = False
        if best is not None and tuple(sorted(model + [best])) not in seen:
            model.append(best)
            seen.add(tuple(sorted(model)))
            steps.append({"enter": best, "F": best_f})
            changed = True
        while True:
            _, F = partial_f(model)
            free = [i for i, c in enumerate(model) if c not in forced]
            if not free:
                break
            worst = min(free, key=lambda i: F[i])
            if F[worst] >= f_remove:
                break
            steps.append({"remove": model[worst], "F": float(F[worst])})
            model.pop(worst)
            seen.add(tuple(sorted(model)))
            changed = True
        if not changed:
            break
    theta, _ = partial_f(model)
    return StepwiseResult(selected=model, coefficients=theta, steps=steps)
