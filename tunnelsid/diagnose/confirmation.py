"""Does the model hold between the tested points? The diagnosis of confirmation points.

The statistics and the two tests (joint F on the prediction-scaled errors, binomial on the
coverage of the 95 % prediction intervals) are :mod:`tunnelsid.model.confirmation`'s. When
they reject, the diagnosis says where (the confirmation points outside their intervals, and
the boxes of the factor space where sum (e_i / s_pred,i)^2 exceeds chi2_{n_box} at the
family-wise level, Bonferroni over the boxes: ``worst_regions`` on the scaled errors with
sigma = 1) and what to do: more levels of the factors involved, augmentation there, or a
local basis (splines, a partitioned model).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import pandas as pd

from .. import data as tsdata
from ..model.confirmation import confirmation_errors, confirmation_statistics
from ..model.mof import factor_levels
from ..terms import format_number


def assess_confirmation(
    model: Any,
    held_out: pd.DataFrame,
    fit_frame: pd.DataFrame,
    *,
    level: float,
    source: str = "campaign",
) -> dict[str, Any]:
    """The confirmation statistics of ``model`` plus, when it fails between the tested
    points, ``regions`` (boxes of flagged scaled error), ``levels`` (distinct settings of
    each model factor in the fitted points), ``advice`` (what to do) and ``statement``."""
    from .core import region_text, worst_regions

    out = confirmation_statistics(model, held_out, level=level, source=source)
    factors = [v for v in model.variables if v in fit_frame.columns]
    factors = [v for v in factors if tsdata.variable_role(fit_frame, v) == "factor"] or factors
    levels = {f: np.sort(v[np.isfinite(v)]) for f, v in factor_levels(fit_frame, factors).items()}
    out["levels"] = {f: int(v.size) for f, v in levels.items()}
    out["regions"] = []
    out["advice"] = []
    if out["n"] and out["fails_between_points"]:
        errors = confirmation_errors(model, held_out)
        z = errors["z"].to_numpy(dtype=float)
        z = np.where(np.isfinite(z), z, 1e6)
        out["regions"] = [
            {
                "where": {k: [_round(a), _round(b)] for k, (a, b) in w["where"].items()},
                "rms_scaled": w["rms"],  # rms of e / s_pred: about 1 where the bounds hold
                "n_points": w["n_points"],
                "p_value": w["p_value"],
            }
            for w in worst_regions(errors, z, factors, 1.0, level)
        ]
        out["advice"] = _advice(out, factors, model, levels, errors, z)
    out["statement"] = _statement(out, region_text)
    return out


def _round(x: float) -> float:
    return float(f"{x:.4g}")


def _focus(c: dict[str, Any], factors: Sequence[str], z: np.ndarray) -> list[str]:
    """The factors along which the scaled errors concentrate: those of the flagged boxes
    whose rms scaled error exceeds 1.25 x the overall one (else the worst box's)."""
    if not c["regions"]:
        return sorted(factors, key=lambda f: c["levels"].get(f, 0))[:1]
    overall = float(np.sqrt(np.mean(np.square(z))))
    strong = [r for r in c["regions"] if r["rms_scaled"] > 1.25 * overall] or c["regions"][:1]
    return list(dict.fromkeys(f for r in strong for f in r["where"]))


def _worst_gap(levels: np.ndarray, x: np.ndarray, z: np.ndarray) -> tuple[float, float] | None:
    """The interval between adjacent tested levels holding the most scaled error."""
    if levels.size < 2:
        return None
    k = np.clip(np.searchsorted(levels, x) - 1, 0, levels.size - 2)
    load = np.bincount(k, weights=np.square(z), minlength=levels.size - 1)
    j = int(np.argmax(load))
    return float(levels[j]), float(levels[j + 1])


def _advice(c, factors, model, levels, errors: pd.DataFrame, z: np.ndarray) -> list[str]:
    """What to do, most specific first: levels where the errors are, augmentation there, a
    local basis."""
    focus = _focus(c, factors, z)[:2]
    out = []
    gaps = {}
    for f in focus:
        gap = _worst_gap(levels[f], errors[f].to_numpy(dtype=float), z)
        power = max((t.power_of(f) for t in model.terms), default=0)
        text = f"test more levels of {f}: the fitted points test {levels[f].size} levels of {f}"
        if gap is not None:
            gaps[f] = gap
            a, b = (format_number(_round(v)) for v in gap)
            text += f" and the confirmation errors are largest between {f} = {a} and {b}"
        out.append(text + f" (the model uses up to {f}^{power}; a fit sees nothing between)")
    where = dict(c["regions"][0]["where"]) if c["regions"] else {}
    box = ", ".join(f"{k} {format_number(a)} .. {format_number(b)}" for k, (a, b) in where.items())
    if box:
        out.append(
            f"augment the design in {box}, where the confirmation errors are largest (the"
            " campaign's [stop] augment, tunnelsid.design.augment, or the database strategy)"
        )
    for f in focus[:1]:
        if f in gaps:
            knot = format_number(_round(0.5 * sum(gaps[f])))
            out.append(
                f"give the model a local basis in {f}: spline terms with a knot near {knot}"
                f" (tunnelsid fit --knots {f}={knot}) or a partitioned model split there"
            )
    return out


def _statement(c: dict[str, Any], region_text) -> str:
    if not c["n"]:
        return "No usable confirmation point (every one lacks a value the model needs)."
    cov = 100 * c["coverage_95"]
    claim = (
        f"rms error {c['rms']:.3g} against the {c['expected_rms']:.3g} its intervals claim"
        if c["expected_rms"] is not None
        else f"rms error {c['rms']:.3g}"
    )
    tests = ""
    if c["p_value"] is not None:
        tests = f"; joint test p = {c['p_value']:.2g}, coverage test p = {c['p_coverage']:.2g}"
    if not c["fails_between_points"]:
        return (
            f"Between the tested points the model holds its bounds: {cov:.0f} % of {c['n']}"
            f" confirmation points inside their 95 % prediction intervals ({claim}{tests})."
        )
    n_out = c["n"] - c["n_inside_95"]
    text = (
        f"The model fails between the tested points: {n_out} of {c['n']} confirmation points"
        f" lie outside their 95 % prediction intervals (coverage {cov:.0f} %, {claim}{tests})"
    )
    worst = [o for o in c["outside"][:3]]
    if worst:
        text += "; worst at " + "; ".join(
            (f"point {o['point']} " if o.get("point") is not None else "")
            + "("
            + ", ".join(f"{k} {format_number(round(v, 3))}" for k, v in o["where"].items())
            + ")"
            for o in worst
        )
    if c["regions"]:
        text += "; the errors concentrate in " + region_text(c["regions"][0]["where"])
    text += ". Its 95 % bounds do not hold there."
    if c["advice"]:
        text += " What to do: " + "; or ".join(c["advice"]) + "."
    return text
