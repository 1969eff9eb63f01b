"""Internal strain-gage balance physics, shared by the reduction, the safety layer and the
simulated tunnel (one forward model, one inverse, one set of axes).

Conventions (frozen by the hand-computed vectors in tests/test_reduce.py):

- components in the order NF, AF, SF, RM, PM, YM (N, N*m) at the balance moment centre
  (BMC), in model body axes (x forward, y right, z down): NF = -Z (up positive), AF = -X
  (aft positive), SF = Y, RM, PM, YM about x, y, z (right-hand rule);
- bridge outputs ``R = C1 F + C2 h(F)`` in mV/V, ``h(F) = [F_i F_j for i <= j]`` row-major;
- the unloaded bridge outputs (zeros) drift with balance temperature:
  ``R_0(T) = zero + zero_drift (T - T_ref)``;
- gravity in body axes for a model pitched by alpha on the sting and yawed by beta about the
  tunnel vertical: ``g_b = g [-sin a, 0, cos a]``; a metric part of weight ``W`` (N) with its
  CG at ``cg`` (m, body axes, from the BMC) puts ``F_g = W g_b`` and ``M_g = cg x F_g`` on
  the balance.

Every array argument broadcasts: a trailing axis of 6 (or 3) holds the components.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from .errors import BadInput
from .terms import Term, design_matrix, parse_terms

COMPONENTS = ("NF", "AF", "SF", "RM", "PM", "YM")
BRIDGES = tuple(f"bridge_{c}" for c in COMPONENTS)
_IU = np.triu_indices(6)  # row-major i <= j: (0,0), (0,1), ..., (0,5), (1,1), ...


def h_terms(F: np.ndarray) -> np.ndarray:
    """The 21 second-order products ``F_i F_j`` (i <= j, row-major) of loads ``(..., 6)``."""
    F = np.asarray(F, dtype=float)
    return F[..., _IU[0]] * F[..., _IU[1]]


def _load_columns(F: np.ndarray) -> dict[str, np.ndarray]:
    F2 = np.atleast_2d(F)
    return {c: F2[:, i] for i, c in enumerate(COMPONENTS)}


@dataclass(frozen=True)
class Calibration:
    """A six-component balance calibration: ``R = C1 F + C2 h(F) + C3 x(F)`` (mV/V).

    ``x(F)`` are optional higher-order terms (``extra_terms``, in the term syntax over the
    component names, e.g. ``NF^3``, ``NF^2*PM``) with their coefficients ``C3`` (6 x k); a
    rig file's ``[balance]`` without them is the classic ``C1``/``C2`` form.
    """

    C1: np.ndarray
    C2: np.ndarray
    capacity: np.ndarray
    extra_terms: tuple[Term, ...] = ()
    C3: np.ndarray | None = None
    #: 1-sigma uncertainty of the loads this calibration gives (6; N, N*m), or None
    uncertainty: np.ndarray | None = None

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
        extra: tuple[Term, ...] = ()
        C3 = None
        if "extra_terms" in table:
            raw = table["extra_terms"]
            if not isinstance(raw, list) or not all(isinstance(t, str) for t in raw):
                raise BadInput(f"{what}.extra_terms: expected a list of term strings")
            extra = tuple(parse_terms(raw))
            unknown = sorted({v for t in extra for v in t.variables} - set(COMPONENTS))
            if unknown:
                raise BadInput(f"{what}.extra_terms: {unknown[0]!r} is not a balance component")
            bad = [str(t) for t in extra if t.degree < 3]
            if bad:
                raise BadInput(
                    f"{what}.extra_terms: {bad[0]!r} is of order < 3 (it belongs in C1 or C2)"
                )
            C3 = arr("C3", (6, len(extra)))
        unc = arr("uncertainty", (6,)) if "uncertainty" in table else None
        if unc is not None and np.any(unc < 0):
            raise BadInput(f"{what}.uncertainty: every component must be >= 0")
        return cls(C1=C1, C2=C2, capacity=cap, extra_terms=extra, C3=C3, uncertainty=unc)

    def nonlinear(self, F: np.ndarray) -> np.ndarray:
        """The bridge outputs of the nonlinear terms alone, ``C2 h(F) + C3 x(F)`` (mV/V)."""
        F = np.asarray(F, dtype=float)
        out = h_terms(F) @ self.C2.T
        if self.extra_terms:
            X = design_matrix(list(self.extra_terms), _load_columns(F.reshape(-1, 6)))
            out = out + (X @ self.C3.T).reshape(out.shape)
        return out

    def bridges(self, F: np.ndarray) -> np.ndarray:
        """Bridge outputs (mV/V) of loads ``F (..., 6)``: the forward calibration."""
        F = np.asarray(F, dtype=float)
        return F @ self.C1.T + self.nonlinear(F)

    @property
    def is_linear(self) -> bool:
        return not np.any(self.C2) and not (self.extra_terms and np.any(self.C3))

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "C1": self.C1.tolist(),
            "C2": self.C2.tolist(),
            "capacity": self.capacity.tolist(),
        }
        if self.extra_terms:
            out["extra_terms"] = [str(t) for t in self.extra_terms]
            out["C3"] = np.asarray(self.C3).tolist()
        if self.uncertainty is not None:
            out["uncertainty"] = np.asarray(self.uncertainty).tolist()
        return out


def invert_bridges(
    dR: np.ndarray, cal: Calibration, *, rel_tol: float = 1e-5, max_iter: int = 50
) -> tuple[np.ndarray, np.ndarray, int]:
    """Loads from bridge outputs (zeros removed) by ``F(k+1) = C1^-1 [dR - N(F(k))]``, with
    ``N(F) = C2 h(F) + C3 x(F)`` the nonlinear terms (:meth:`Calibration.nonlinear`).

    Each row iterates until every component changes by less than ``rel_tol`` of its
    capacity. Returns ``(F, converged, iterations)``: ``converged`` is a boolean per row
    (False where the iteration diverged, i.e. bridge outputs far outside the calibrated
    range); rows with a non-finite input stay NaN and count as converged (nothing to solve).
    """
    dR = np.asarray(dR, dtype=float)
    C1inv_T = np.linalg.inv(cal.C1).T
    F = dR @ C1inv_T
    finite = np.all(np.isfinite(dR), axis=-1)
    if cal.is_linear:
        return F, np.ones(finite.shape, dtype=bool), 1
    tol = rel_tol * cal.capacity
    done = ~finite
    with np.errstate(over="ignore", invalid="ignore"):
        for k in range(2, max_iter + 1):
            F_new = (dR - cal.nonlinear(F)) @ C1inv_T
            settled = np.all(np.abs(F_new - F) < tol, axis=-1)
            F = np.where(done[..., None], F, F_new)
            done = done | settled
            if np.all(done):
                return F, np.ones(finite.shape, dtype=bool), k
    converged = done & np.all(np.isfinite(F) | ~finite[..., None], axis=-1)
    return F, converged, max_iter


def loads_from_bridges(
    dR: np.ndarray, cal: Calibration, *, rel_tol: float = 1e-5, max_iter: int = 50
) -> tuple[np.ndarray, int]:
    """Loads (N, N*m) from bridge outputs with the zeros removed (mV/V), the reduction's form.

    :func:`invert_bridges`, raising BadInput when any row does not converge. Returns
    ``(F, iterations)``.
    """
    F, converged, k = invert_bridges(dR, cal, rel_tol=rel_tol, max_iter=max_iter)
    if not np.all(converged):
        raise BadInput(
            "balance loads: the calibration iteration did not converge "
            "(bridge outputs far outside the calibrated range?)"
        )
    return F, k


def bridge_zeros(
    zero: np.ndarray, zero_drift: np.ndarray, T_ref: float, T_balance: np.ndarray | float
) -> np.ndarray:
    """Unloaded bridge outputs (mV/V) at balance temperature ``T_balance`` (K):
    ``R_0 = zero + zero_drift (T_balance - T_ref)``, shape ``(..., 6)``."""
    dT = np.asarray(T_balance, dtype=float) - float(T_ref)
    return np.asarray(zero, dtype=float) + np.asarray(zero_drift, dtype=float) * dT[..., None]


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
