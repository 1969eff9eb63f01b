"""The data-reduction steps, one pure function each (../shared/reference/tunnel.md).

Conventions, frozen by the hand-computed vectors in tests/test_reduce.py:

- balance components in the order NF, AF, SF, RM, PM, YM (N, N*m) at the balance moment
  centre (BMC), in model body axes (x forward, y right, z down): NF = -Z (up positive),
  AF = -X (aft positive), SF = Y, RM, PM, YM about x, y, z (right-hand rule);
- bridge outputs ``R = C1 F + C2 h(F)`` in mV/V, ``h(F) = [F_i F_j for i <= j]`` row-major;
- angles in degrees at every boundary, radians only inside a function;
- gravity in body axes for a model pitched by alpha on the sting and yawed by beta about the
  tunnel vertical: ``g_b = g [-sin a, 0, cos a]`` (a yaw about the vertical does not change
  the gravity direction in body axes). The metric part weighs ``W`` N with its CG at ``cg``
  (m, body axes, from the BMC);
- moment transfer ``M_mrc = M_bmc - r x F`` with ``r`` the MRC position minus the BMC
  position (m, body axes);
- wind axes: ``L = N cos a - A sin a``, ``D = (A cos a + N sin a) cos b - Y sin b``,
  ``Yw = (A cos a + N sin a) sin b + Y cos b``; stability-axis moments
  ``l_s = l cos a + n sin a``, ``n_s = n cos a - l sin a``.

Every array argument broadcasts: a trailing axis of 6 (or 3) holds the components.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..errors import BadInput

COMPONENTS = ("NF", "AF", "SF", "RM", "PM", "YM")
BRIDGES = tuple(f"bridge_{c}" for c in COMPONENTS)
_IU = np.triu_indices(6)  # row-major i <= j: (0,0), (0,1), ..., (0,5), (1,1), ...


def h_terms(F: np.ndarray) -> np.ndarray:
    """The 21 second-order products ``F_i F_j`` (i <= j, row-major) of loads ``(..., 6)``."""
    F = np.asarray(F, dtype=float)
    return F[..., _IU[0]] * F[..., _IU[1]]


@dataclass(frozen=True)
class Calibration:
    """A six-component balance calibration: ``R = C1 F + C2 h(F)`` (mV/V)."""

    C1: np.ndarray
    C2: np.ndarray
    capacity: np.ndarray

    @classmethod
    def from_mapping(cls, table: Mapping[str, Any], what: str = "balance") -> Calibration:
        """Build from the rig file's ``[balance]`` table (or a campaign's calibration)."""
        if not isinstance(table, Mapping):
            raise BadInput(f"{what}: expected a table with C1, C2 and capacity")

        def arr(key: str, shape: tuple[int, ...], default: Any = None) -> np.ndarray:
            if key not in table:
                if default is not None:
                    return np.asarray(default, dtype=float)
                raise BadInput(f"{what}.{key}: missing")
            try:
                a = np.asarray(table[key], dtype=float)
            except (TypeError, ValueError):
                raise BadInput(f"{what}.{key}: expected numbers") from None
            if a.shape != shape:
                raise BadInput(f"{what}.{key}: expected shape {shape}, got {a.shape}")
            if not np.all(np.isfinite(a)):
                raise BadInput(f"{what}.{key}: holds NaN or inf")
            return a

        C1 = arr("C1", (6, 6))
        C2 = arr("C2", (6, 21), np.zeros((6, 21)))
        cap = arr("capacity", (6,))
        if np.any(cap <= 0):
            raise BadInput(f"{what}.capacity: every component must be > 0")
        if np.linalg.cond(C1) > 1e12:
            raise BadInput(f"{what}.C1: singular (the six bridges do not resolve six loads)")
        return cls(C1=C1, C2=C2, capacity=cap)

    def bridges(self, F: np.ndarray) -> np.ndarray:
        """Bridge outputs (mV/V) of loads ``F (..., 6)``: the forward calibration."""
        F = np.asarray(F, dtype=float)
        return F @ self.C1.T + h_terms(F) @ self.C2.T

    def to_dict(self) -> dict[str, Any]:
        return {
            "C1": self.C1.tolist(),
            "C2": self.C2.tolist(),
            "capacity": self.capacity.tolist(),
        }


def subtract_zeros(R: np.ndarray, R0: np.ndarray) -> np.ndarray:
    """Step 1: bridge outputs minus the wind-off zeros (both mV/V, trailing axis 6)."""
    return np.asarray(R, dtype=float) - np.asarray(R0, dtype=float)


def loads_from_bridges(
    dR: np.ndarray, cal: Calibration, *, rel_tol: float = 1e-5, max_iter: int = 50
) -> tuple[np.ndarray, int]:
    """Step 2: loads from bridge outputs by ``F(k+1) = C1^-1 [dR - C2 h(F(k))]``.

    Iterates until every component changes by less than ``rel_tol`` of its capacity.
    Returns ``(F, iterations)``; raises BadInput when the iteration does not converge
    (loads far beyond the calibrated range).
    """
    dR = np.asarray(dR, dtype=float)
    C1inv_T = np.linalg.inv(cal.C1).T
    F = dR @ C1inv_T
    if not np.any(cal.C2):
        return F, 1
    tol = rel_tol * cal.capacity
    for k in range(2, max_iter + 1):
        F_new = (dR - h_terms(F) @ cal.C2.T) @ C1inv_T
        change = np.abs(F_new - F)
        F = F_new
        if not np.all(np.isfinite(F)):
            break
        if np.all(change < tol):
            return F, k
    raise BadInput(
        "balance loads: the calibration iteration did not converge "
        "(bridge outputs far outside the calibrated range?)"
    )


def gravity_direction(alpha: np.ndarray, beta: np.ndarray | None = None) -> np.ndarray:
    """Unit gravity vector in body axes at the model attitude (deg): ``[-sin a, 0, cos a]``.

    ``beta`` is a yaw about the tunnel vertical and leaves it unchanged (accepted so a
    different support kinematics can replace this one function).
    """
    a = np.radians(np.asarray(alpha, dtype=float))
    if beta is not None:
        a = a + 0.0 * np.asarray(beta, dtype=float)
    return np.stack([-np.sin(a), np.zeros_like(a), np.cos(a)], axis=-1)


def body_to_balance(F: np.ndarray, M: np.ndarray) -> np.ndarray:
    """Body-axis force (X, Y, Z) and moment (l, m, n) at the BMC as NF, AF, SF, RM, PM, YM."""
    F = np.asarray(F, dtype=float)
    M = np.asarray(M, dtype=float)
    return np.concatenate([-F[..., 2:3], -F[..., 0:1], F[..., 1:2], M], axis=-1)


def balance_to_body(loads: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """NF, AF, SF, RM, PM, YM as body-axis force (X, Y, Z) and moment (l, m, n) at the BMC."""
    loads = np.asarray(loads, dtype=float)
    F = np.stack([-loads[..., 1], loads[..., 2], -loads[..., 0]], axis=-1)
    return F, loads[..., 3:6].copy()


def weight_loads(W: float, cg: np.ndarray, alpha: np.ndarray, beta=None) -> np.ndarray:
    """Balance loads (NF..YM) of the metric part's weight ``W`` (N) with its CG at ``cg``."""
    Fg = W * gravity_direction(alpha, beta)
    Mg = np.cross(np.asarray(cg, dtype=float), Fg)
    return body_to_balance(Fg, Mg)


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
