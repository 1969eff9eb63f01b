"""The data-reduction steps, one pure function each (../shared/reference/tunnel.md).

Conventions, frozen by the hand-computed vectors in tests/test_reduce.py:

- the balance physics (components NF..YM in body axes at the balance moment centre, the
  calibration ``R = C1 F + C2 h(F)`` and its inverse, gravity and weight loads) is
  :mod:`tunnelsid.balance`, shared with the safety layer and the simulated tunnel; its names
  are re-exported here as reduction steps;
- angles in degrees at every boundary, radians only inside a function;
- moment transfer ``M_mrc = M_bmc - r x F`` with ``r`` the MRC position minus the BMC
  position (m, body axes);
- wind axes: ``L = N cos a - A sin a``, ``D = (A cos a + N sin a) cos b - Y sin b``,
  ``Yw = (A cos a + N sin a) sin b + Y cos b``; stability-axis moments
  ``l_s = l cos a + n sin a``, ``n_s = n cos a - l sin a``.

Every array argument broadcasts: a trailing axis of 6 (or 3) holds the components.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..balance import (  # noqa: F401  (the balance physics, re-exported as reduction steps)
    BRIDGES,
    COMPONENTS,
    Calibration,
    balance_to_body,
    body_to_balance,
    gravity_direction,
    h_terms,
    loads_from_bridges,
    weight_loads,
)
from ..errors import BadInput


def subtract_zeros(R: np.ndarray, R0: np.ndarray) -> np.ndarray:
    """Step 1: bridge outputs minus the wind-off zeros (both mV/V, trailing axis 6)."""
    return np.asarray(R, dtype=float) - np.asarray(R0, dtype=float)


@dataclass(frozen=True)
class WeightTare:
    """Weight tare from W and the CG: ``tare(att) = F_g(att) - F_g(att0)`` in balance loads."""

    W: float
    cg: tuple[float, float, float]
    alpha0: float = 0.0
    beta0: float = 0.0
    rms: float | None = None
    n_points: int = 0

    def weight(self, alpha: np.ndarray, beta=None) -> np.ndarray:
        """Balance loads of the weight at the attitude: ``F_g(att)``."""
        return weight_loads(self.W, np.asarray(self.cg), alpha, beta)

    def zero_loads(self) -> np.ndarray:
        """The weight's balance loads at the zero attitude, ``F_g(att0)``."""
        return self.weight(self.alpha0, self.beta0)

    def loads(self, alpha: np.ndarray, beta=None) -> np.ndarray:
        """The tare relative to the zeros: ``F_g(att) - F_g(att0)``."""
        return self.weight(alpha, beta) - self.zero_loads()

    def describe(self) -> dict[str, Any]:
        return {
            "mode": "fit",
            "W": self.W,
            "cg": list(self.cg),
            "alpha0": self.alpha0,
            "beta0": self.beta0,
            "rms": self.rms,
            "n_points": self.n_points,
        }


@dataclass(frozen=True)
class TarePolar:
    """Wind-off tare polar: loads (after zeros) tabulated against alpha, linearly interpolated.

    No gravity model at all: what the balance read wind-off at each alpha is what is removed.
    Outside the tabulated range the end values are held.
    """

    alpha: np.ndarray
    loads_table: np.ndarray = field(repr=False)

    def loads(self, alpha: np.ndarray, beta=None) -> np.ndarray:
        alpha = np.asarray(alpha, dtype=float)
        order = np.argsort(self.alpha)
        a, t = self.alpha[order], self.loads_table[order]
        return np.stack([np.interp(alpha, a, t[:, j]) for j in range(6)], axis=-1)

    def describe(self) -> dict[str, Any]:
        return {"mode": "polar", "alpha": self.alpha.tolist(), "n_points": int(self.alpha.size)}


def fit_weight_tare(
    tare_loads: np.ndarray,
    alpha: np.ndarray,
    beta: np.ndarray | None = None,
    *,
    alpha0: float = 0.0,
    beta0: float = 0.0,
    absolute: bool = False,
) -> WeightTare:
    """Fit W and the CG to wind-off tare loads (zeros taken at ``alpha0, beta0`` removed).

    The model ``tare = F_g(att) - F_g(att0)`` is linear in ``p = [W, W x, W y, W z]``:
    force = W dg, moment = (W cg) x dg with dg = g(att) - g(att0). Least squares on all six
    components; needs at least two distinct attitudes. ``absolute``: the loads are total
    loads (zeros referred to no load), ``tare = F_g(att)`` and dg = g(att).
    """
    T = np.atleast_2d(np.asarray(tare_loads, dtype=float))
    alpha = np.atleast_1d(np.asarray(alpha, dtype=float))
    if T.shape != (alpha.size, 6):
        raise BadInput(f"tares: {alpha.size} attitudes but loads of shape {T.shape}")
    dg = gravity_direction(alpha) - (0.0 if absolute else gravity_direction(alpha0))  # (n, 3)
    if np.ptp(alpha) == 0 or not np.any(np.abs(dg) > 1e-9):
        raise BadInput("tares: the wind-off tare points need at least two distinct alphas")
    n = alpha.size
    A = np.zeros((n, 6, 4))
    # force rows (X, Y, Z) -> balance NF = -Z, AF = -X, SF = Y
    A[:, 0, 0] = -dg[:, 2]
    A[:, 1, 0] = -dg[:, 0]
    A[:, 2, 0] = dg[:, 1]
    # moment (c x dg) with c = p[1:4]: row i of the cross-product matrix of -dg
    # c x d = [c_y d_z - c_z d_y, c_z d_x - c_x d_z, c_x d_y - c_y d_x]
    A[:, 3, 2], A[:, 3, 3] = dg[:, 2], -dg[:, 1]
    A[:, 4, 3], A[:, 4, 1] = dg[:, 0], -dg[:, 2]
    A[:, 5, 1], A[:, 5, 2] = dg[:, 1], -dg[:, 0]
    p, *_ = np.linalg.lstsq(A.reshape(-1, 4), T.reshape(-1), rcond=None)
    W = float(p[0])
    cg = tuple(float(c / W) for c in p[1:]) if abs(W) > 1e-12 else (0.0, 0.0, 0.0)
    resid = T.reshape(-1) - A.reshape(-1, 4) @ p
    return WeightTare(
        W=W,
        cg=cg,  # type: ignore[arg-type]
        alpha0=float(alpha0),
        beta0=float(beta0),
        rms=float(np.sqrt(np.mean(resid**2))),
        n_points=int(n),
    )


def remove_tares(loads: np.ndarray, tare: Any, alpha: np.ndarray, beta=None) -> np.ndarray:
    """Step 3: ``F_aero = F_meas - [F_g(att) - F_g(att0)]`` with a WeightTare or TarePolar."""
    return np.asarray(loads, dtype=float) - tare.loads(alpha, beta)


def transfer_moments(F: np.ndarray, M: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Step 4: ``M_mrc = M_bmc - r x F`` (r: MRC minus BMC position, m, body axes)."""
    F = np.asarray(F, dtype=float)
    return np.asarray(M, dtype=float) - np.cross(np.broadcast_to(r, F.shape), F)


def wind_axes(F: np.ndarray, alpha: np.ndarray, beta: np.ndarray) -> np.ndarray:
    """Step 5: body force (X, Y, Z) as lift, drag, wind-axis side force ``(..., 3)``."""
    F = np.asarray(F, dtype=float)
    a = np.radians(np.asarray(alpha, dtype=float))
    b = np.radians(np.asarray(beta, dtype=float))
    A, Y, N = -F[..., 0], F[..., 1], -F[..., 2]
    L = N * np.cos(a) - A * np.sin(a)
    D = (A * np.cos(a) + N * np.sin(a)) * np.cos(b) - Y * np.sin(b)
    Yw = (A * np.cos(a) + N * np.sin(a)) * np.sin(b) + Y * np.cos(b)
    return np.stack([L, D, Yw], axis=-1)


def stability_moments(M: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """Step 5: body moments (l, m, n) in stability axes: l_s = l cos a + n sin a, ..."""
    M = np.asarray(M, dtype=float)
    a = np.radians(np.asarray(alpha, dtype=float))
    l, m, n = M[..., 0], M[..., 1], M[..., 2]
    return np.stack([l * np.cos(a) + n * np.sin(a), m, n * np.cos(a) - l * np.sin(a)], axis=-1)


def blockage_q(q: np.ndarray, eps: np.ndarray) -> np.ndarray:
    """Step 7a: blockage-corrected dynamic pressure ``q_c = q_u (1 + eps)^2``."""
    return np.asarray(q, dtype=float) * (1.0 + np.asarray(eps, dtype=float)) ** 2


def wake_blockage(CD_u: np.ndarray, S: float, C: float) -> np.ndarray:
    """Wake blockage of a streamlined body, Maskell-type ``eps_wb = S / (4 C) CD_u``."""
    return S / (4.0 * C) * np.asarray(CD_u, dtype=float)


def lift_interference(CL: np.ndarray, delta: float, S: float, C: float) -> np.ndarray:
    """Step 7b: upwash angle ``d_alpha = delta (S/C) C_L`` in degrees."""
    return np.degrees(delta * (S / C) * np.asarray(CL, dtype=float))
