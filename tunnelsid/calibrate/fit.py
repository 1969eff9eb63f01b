"""Fit a balance calibration from loadings, in both forms, and check it on held-out loads.

Direct form, per bridge j (AIAA R-091's "bridges from loads" model)::

    R_j = c_j + sum_i C1[j,i] F_i + sum_{k<=l} C2[j,kl] F_k F_l (+ sum C3[j,m] x_m(F))

with the terms chosen by MOF with PSE (``selection = "mof"``; the constant and the six
primary sensitivities are always kept) or all of them (``"all"``), and the collinearity
guards of the model stage (VIF, condition number) reported per bridge. Loads from bridges:

- iterative: the direct model inverted, ``F(k+1) = C1^-1 [dR - N(F(k))]``
  (:func:`tunnelsid.balance.invert_bridges`, what the reduction does);
- non-iterative: per component, a polynomial in the six bridge outputs fitted directly.

Residuals, uncertainties and check-load errors are in percent of each component's capacity.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd

from ..balance import BRIDGES, COMPONENTS, Calibration, invert_bridges
from ..errors import BadInput
from ..model import Model, fit_mof, fit_terms
from ..terms import Term, parse_term, polynomial_terms

ORDERS = {"linear": 1, "quadratic": 2, "cubic": 3}
_H_INDEX = {(i, j): k for k, (i, j) in enumerate((i, j) for i in range(6) for j in range(i, 6))}


def _candidates(factors: tuple[str, ...], order: int) -> list[Term]:
    return polynomial_terms(list(factors), order)


def _fit_one(
    table: pd.DataFrame, response: str, factors: tuple[str, ...], order: int, selection: str
) -> Model:
    if selection == "all":
        return fit_terms(table, response, _candidates(factors, order))
    return fit_mof(table, response, list(factors), max_order=order, force=["1", *factors])


def _coefficient(model: Model, term: Term) -> tuple[float, float]:
    for t, c, s in zip(model.terms, model.coefficients, model.std_errors, strict=True):
        if t == term:
            return float(c), float(s)
    return 0.0, 0.0


def _pct(err: np.ndarray, capacity: np.ndarray) -> np.ndarray:
    return 100.0 * np.asarray(err, dtype=float) / capacity


@dataclass(frozen=True)
class CheckResult:
    """Check loads: applied vs predicted, per component, in % of capacity."""

    n: int
    tolerance_pct: float
    errors_pct: pd.DataFrame  # one row per check load, columns NF..YM (iterative form)
    errors_pct_direct_fit: pd.DataFrame  # the same for the non-iterative form

    @property
    def max_error_pct(self) -> dict[str, float]:
        return {
            c: float(np.abs(self.errors_pct[c]).max()) if self.n else float("nan")
            for c in COMPONENTS
        }

    @property
    def passed(self) -> bool:
        return self.n > 0 and all(v <= self.tolerance_pct for v in self.max_error_pct.values())

    def to_json(self) -> dict[str, Any]:
        return {
            "n": self.n,
            "tolerance_pct_capacity": self.tolerance_pct,
            "max_error_pct_capacity": self.max_error_pct,
            "rms_error_pct_capacity": {
                c: float(np.sqrt(np.mean(self.errors_pct[c] ** 2))) if self.n else None
                for c in COMPONENTS
            },
            "max_error_pct_capacity_non_iterative": {
                c: float(np.abs(self.errors_pct_direct_fit[c]).max()) if self.n else None
                for c in COMPONENTS
            },
            "passed": self.passed,
        }


@dataclass(frozen=True)
class BalanceFit:
    """A fitted balance calibration with its statistics (see the module docstring)."""

    calibration: Calibration
    direct: dict[str, Model]  # bridge name -> R_j(F)
    inverse: dict[str, Model]  # component -> F_c(R), the non-iterative form
    C1_std: np.ndarray
    C2_std: np.ndarray
    C3_std: np.ndarray | None
    intercepts: np.ndarray  # c_j, mV/V: what remained of the zeros
    residual_pct: pd.DataFrame  # per component: rms and max, both forms, on the fitted loads
    prediction_pct: dict[str, float]  # 95 % prediction half-width (mean over loads), % capacity
    check: CheckResult | None
    n_loadings: int
    model: str
    selection: str
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def terms(self) -> dict[str, list[str]]:
        return {b: [str(t) for t in m.terms] for b, m in self.direct.items()}

    def balance_table(self, provenance: dict[str, Any] | None = None) -> dict[str, Any]:
        """The rig file's ``[balance]`` table (C1, C2, extra terms, capacity, uncertainty)."""
        table = {"components": list(COMPONENTS), **self.calibration.to_dict()}
        table["provenance"] = {
            "method": f"tunnelsid calibrate: {self.model} direct model per bridge, "
            f"terms by {self.selection}, loads by the iterative inverse",
            "n_loadings": self.n_loadings,
            "n_check_loads": self.check.n if self.check else 0,
            "check_passed": bool(self.check.passed) if self.check else False,
            "C1_std": self.C1_std.tolist(),
            "C2_std": self.C2_std.tolist(),
            "intercepts": self.intercepts.tolist(),
            **(provenance or {}),
        }
        if self.C3_std is not None:
            table["provenance"]["C3_std"] = self.C3_std.tolist()
        return table

    def to_json(self) -> dict[str, Any]:
        cond = {b: (m.info.get("collinearity") or {}) for b, m in self.direct.items()}
        return {
            "model": self.model,
            "selection": self.selection,
            "n_loadings": self.n_loadings,
            "terms": self.terms,
            "collinearity": {
                b: {"max_vif": c.get("max_vif"), "condition_number": c.get("condition_number")}
                for b, c in cond.items()
            },
            "residual_pct_capacity": self.residual_pct.to_dict(orient="index"),
            "prediction_pct_capacity": self.prediction_pct,
            "uncertainty": dict(
                zip(COMPONENTS, map(float, self.calibration.uncertainty), strict=True)
            ),
            "check_loads": self.check.to_json() if self.check else {"n": 0},
        }

    def summary(self) -> str:
        lines = [
            f"Balance calibration: {self.model} model per bridge, terms by {self.selection}, "
            f"{self.n_loadings} loadings",
        ]
        for b, m in self.direct.items():
            col = m.info.get("collinearity") or {}
            vif = col.get("max_vif")
            lines.append(
                f"  {b}: {len(m.terms)} terms, rms {m.rms_fit:.3g} mV/V"
                + (f", max VIF {vif:.3g}" if vif is not None else "")
            )
        lines.append("  load residuals, % of capacity (rms, iterative | non-iterative):")
        for c in COMPONENTS:
            r = self.residual_pct.loc[c]
            lines.append(f"    {c}: {r['rms_iterative']:.4f} | {r['rms_non_iterative']:.4f}")
        if self.check is not None and self.check.n:
            mx = self.check.max_error_pct
            verdict = "PASS" if self.check.passed else "FAIL"
            lines.append(
                f"  check loads: {self.check.n}, max error % of capacity "
                + ", ".join(f"{c} {mx[c]:.4f}" for c in COMPONENTS)
                + f" -> {verdict} (tolerance {self.check.tolerance_pct:g} %)"
            )
        else:
            lines.append(
                "  check loads: none (the calibration is not verified on independent loads)"
            )
        return "\n".join(lines)


def predict_loads(fit_or_cal: BalanceFit | Calibration, bridges: np.ndarray) -> np.ndarray:
    """Loads (N, N*m) from bridge outputs with zeros removed, by the iterative inverse."""
    cal = fit_or_cal.calibration if isinstance(fit_or_cal, BalanceFit) else fit_or_cal
    F, converged, _ = invert_bridges(bridges, cal)
    if not np.all(converged):
        raise BadInput("calibration: the iterative inverse did not converge on some loadings")
    return F


def fit_calibration(
    loadings: pd.DataFrame,
    capacity: Any,
    *,
    model: str = "quadratic",
    selection: str = "mof",
    tolerance_pct: float = 0.1,
) -> BalanceFit:
    """Fit the calibration from a loadings table (columns NF..YM applied loads, bridge_NF..
    bridge_YM with the zeros removed, ``role`` calibration | check)."""
    if model not in ORDERS:
        raise BadInput(f"calibration model {model!r}: expected one of {', '.join(ORDERS)}")
    if selection not in ("mof", "all"):
        raise BadInput(f"calibration selection {selection!r}: expected mof or all")
    missing = [c for c in (*COMPONENTS, *BRIDGES) if c not in loadings.columns]
    if missing:
        raise BadInput(f"loadings: column {missing[0]!r} missing")
    cap = np.asarray(capacity, dtype=float)
    order = ORDERS[model]
    role = (
        loadings["role"] if "role" in loadings.columns else pd.Series("calibration", loadings.index)
    )
    cal_rows = loadings[role == "calibration"].reset_index(drop=True)
    check_rows = loadings[role == "check"].reset_index(drop=True)
    n_terms = len(_candidates(COMPONENTS, order))
    if len(cal_rows) < n_terms + 1:
        raise BadInput(
            f"loadings: {len(cal_rows)} calibration loadings for a {model} model of {n_terms} "
            "terms per bridge: the schedule is too small"
        )
    F_applied = cal_rows[list(COMPONENTS)].to_numpy(dtype=float)
    rank = np.linalg.matrix_rank(_scaled_terms(F_applied / cap, order))
    if rank < n_terms:
        raise BadInput(
            f"loadings: the schedule is singular for a {model} model ({rank} of {n_terms} "
            "terms can be told apart): load more components together or at more levels"
        )
    direct = {b: _fit_one(cal_rows, b, COMPONENTS, order, selection) for b in BRIDGES}
    C1 = np.zeros((6, 6))
    C1s = np.zeros((6, 6))
    C2 = np.zeros((6, 21))
    C2s = np.zeros((6, 21))
    c0 = np.zeros(6)
    extra = sorted({t for m in direct.values() for t in m.terms if t.degree >= 3}, key=str)
    C3 = np.zeros((6, len(extra))) if extra else None
    C3s = np.zeros((6, len(extra))) if extra else None
    for j, b in enumerate(BRIDGES):
        m = direct[b]
        c0[j] = _coefficient(m, parse_term("1"))[0]
        for i, c in enumerate(COMPONENTS):
            C1[j, i], C1s[j, i] = _coefficient(m, parse_term(c))
        for (k, l_), h in _H_INDEX.items():
            C2[j, h], C2s[j, h] = _coefficient(m, parse_term(f"{COMPONENTS[k]}*{COMPONENTS[l_]}"))
        for q, t in enumerate(extra):
            C3[j, q], C3s[j, q] = _coefficient(m, t)  # type: ignore[index]
    if np.linalg.cond(C1) > 1e12:
        raise BadInput(
            "loadings: the fitted C1 is singular (a bridge does not respond to its load)"
        )
    provisional = Calibration(C1=C1, C2=C2, capacity=cap, extra_terms=tuple(extra), C3=C3)
    R = cal_rows[list(BRIDGES)].to_numpy(dtype=float) - c0
    F_iter = predict_loads(provisional, R)
    inverse = {c: _fit_one(cal_rows, c, BRIDGES, order, selection) for c in COMPONENTS}
    F_direct = np.column_stack([inverse[c].predict(cal_rows) for c in COMPONENTS])
    res_iter = _pct(F_applied - F_iter, cap)
    res_direct = _pct(F_applied - F_direct, cap)
    n = len(cal_rows)
    p_bridge = np.array([len(direct[b].terms) for b in BRIDGES])
    # 1-sigma load uncertainty from the load residuals, with the degrees of freedom the fit used
    unc = np.sqrt(np.sum((F_applied - F_iter) ** 2, axis=0) / np.maximum(n - p_bridge, 1))
    calibration = Calibration(
        C1=C1, C2=C2, capacity=cap, extra_terms=tuple(extra), C3=C3, uncertainty=unc
    )
    residual_pct = pd.DataFrame(
        {
            "rms_iterative": np.sqrt(np.mean(res_iter**2, axis=0)),
            "max_iterative": np.abs(res_iter).max(axis=0),
            "rms_non_iterative": np.sqrt(np.mean(res_direct**2, axis=0)),
            "max_non_iterative": np.abs(res_direct).max(axis=0),
            "uncertainty_pct": 100.0 * unc / cap,
        },
        index=list(COMPONENTS),
    )
    prediction = {}
    for i, c in enumerate(COMPONENTS):
        lo, hi = inverse[c].interval(cal_rows, 0.95, "prediction")
        prediction[c] = float(np.mean(0.5 * (hi - lo)) / cap[i] * 100.0)
    check = None
    if len(check_rows):
        Fc = check_rows[list(COMPONENTS)].to_numpy(dtype=float)
        Rc = check_rows[list(BRIDGES)].to_numpy(dtype=float) - c0
        err = _pct(predict_loads(calibration, Rc) - Fc, cap)
        err_d = _pct(
            np.column_stack([inverse[c].predict(check_rows) for c in COMPONENTS]) - Fc, cap
        )
        check = CheckResult(
            n=len(check_rows),
            tolerance_pct=float(tolerance_pct),
            errors_pct=pd.DataFrame(err, columns=list(COMPONENTS)),
            errors_pct_direct_fit=pd.DataFrame(err_d, columns=list(COMPONENTS)),
        )
    return BalanceFit(
        calibration=calibration,
        direct=direct,
        inverse=inverse,
        C1_std=C1s,
        C2_std=C2s,
        C3_std=C3s,
        intercepts=c0,
        residual_pct=residual_pct,
        prediction_pct=prediction,
        check=check,
        n_loadings=n,
        model=model,
        selection=selection,
    )


def _scaled_terms(u: np.ndarray, order: int) -> np.ndarray:
    """Candidate-term matrix of coded loads (for the singular-schedule check)."""
    from ..terms import design_matrix

    terms = _candidates(COMPONENTS, order)
    return design_matrix(terms, {c: u[:, i] for i, c in enumerate(COMPONENTS)})
