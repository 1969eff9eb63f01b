"""Numerics of the indicial (first-order lag) state: exact discretisation and scans.

The state ``x_dot = -b x + u`` with ``u = a(alpha) alpha_dot`` (1/s) is discretised exactly
for ``b`` held over each sample interval h and ``u`` linear between samples (first-order
hold)::

    x[k+1] = phi x[k] + (g0 - g1) u[k] + g1 u[k+1]
    phi = exp(-z),  g0 = h (1 - e^-z) / z,  g1 = h (z - 1 + e^-z) / z^2,   z = b h

The linear recurrence is solved with cumulative sums in blocks (``state_scan``), so a run of
20,000 samples costs a few vectorised passes rather than a Python loop per sample.

"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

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
