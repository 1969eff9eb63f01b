"""The sequential database strategy: rounds of augmentation chosen by the live models.

A database campaign starts from a space-filling design (distinct levels enough for every
order and knot searched), then, each time the planned points are done:

1. fits the competing models of every response on the points so far (confirmation points
   held out, :func:`tunnelsid.data.split_confirmation`): MOF at two orders, each with and
   without the local smooth basis (``tunnelsid.model.fit_mof(splines=...)``); the best by
   leave-one-out (PRESS) error is the round's model;
2. judges it: the confirmation rms (``tunnelsid.model.confirmation``) and the largest 95 %
   prediction-interval half width over the region, against the campaign's targets;
3. when a target is unmet and budget is left, adds points where the score
   ``sum_r (v_r(x) + d_r(x)^2 / s_r^2)`` is largest: ``v_r`` the scaled prediction
   variance ``x'(X'X)^-1 x`` of response r's best model, ``d_r`` the spread (standard
   deviation) of the predictions of the models still competing (:func:`competing`: not
   significantly worse than the best by PRESS), ``s_r`` the best model's residual
   standard deviation. Points are taken greedily: after each one the best model's
   ``(X'X)^-1`` is updated (Sherman-Morrison) and the disagreement at every candidate is
   damped by the variance reduction there, so a batch spreads over the places the models
   cannot agree on instead of piling onto one.

:func:`plan_round` is one round as the runner takes it (steps 1-3 with the budget rules);
pure functions of point tables and models, the runner owns the journal and the tunnel.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd

from .. import data as tsdata
from ..errors import BadInput
from ..terms import design_matrix
from .config import LiveSettings, StopRules

#: Fewest confirmation points a confirmation-rms target is judged on.
MIN_CONFIRMATION = 5
#: Largest mean leverage p / N of a member of the model family (p terms, N points).
MAX_MEAN_LEVERAGE = 0.2


@dataclass
class Round:
    """One round's verdict: per response the best model and how it stands against targets."""

    n_points: int
    n_confirmation: int
    responses: dict[str, dict[str, Any]] = field(default_factory=dict)
    targets_met: bool = False
    unmet: list[str] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        return {
            "n_points": self.n_points,
            "n_confirmation": self.n_confirmation,
            "targets_met": self.targets_met,
            "unmet": list(self.unmet),
            "responses": self.responses,
        }

    def text(self) -> str:
        """The progress-line form: 'CL conf rms 1.2e-03 (95 %), PI 2.1e-03; ...'."""
        parts = []
        for r, s in self.responses.items():
            c = s.get("confirmation_rms")
            cov = s.get("coverage_95")
            conf = (
                ""
                if c is None
                else f" conf rms {c:.2g}" + ("" if cov is None else f" ({100 * cov:.0f} % in PI)")
            )
            parts.append(f"{r}{conf} PI +-{s['max_half_width']:.2g}")
        return "; ".join(parts)


def term_cap(n_points: int, n_factors: int) -> int:
    """The most terms a strategy model may have on ``n_points`` fitted points: mean leverage
    p / N <= ``MAX_MEAN_LEVERAGE``, but never fewer than a linear model plus two."""
    return max(n_factors + 2, int(n_points * MAX_MEAN_LEVERAGE))


def fit_family(
    frame: Any,
    response: str,
    factors: Sequence[str],
    *,
    max_order: int,
    splines: Mapping[str, int] | None = None,
) -> dict[str, Any]:
    """The competing models of ``response``: MOF at ``max_order`` and ``max_order`` - 1,
    each with and without the local basis ``splines`` (:func:`tunnelsid.model.fit_mof`).
    A member the data cannot support yet (too few points) is left out. Each has at most
    ``MAX_MEAN_LEVERAGE`` x N terms (N fitted points): with lack of fit far above the
    replicate noise (a truth no candidate family holds, e.g. tabulated data with kinks) PSE
    would add terms until the model interpolates, and the leave-one-out error that ranks
    the members means little once points dominate their own fit."""
    from ..model import fit_mof

    fit_rows, _ = tsdata.split_confirmation(frame)
    n = int(fit_rows.sizes["point"]) if hasattr(fit_rows, "sizes") else len(fit_rows)
    cap = term_cap(n, len(factors))
    orders = sorted({max(1, int(max_order) - 1), int(max_order)})
    variants: list[tuple[str, dict[str, Any]]] = []
    for k in orders:
        variants.append((f"MOF order {k}", {"max_order": k}))
        if splines:
            local = ",".join(f"{f}^{o}" for f, o in splines.items())
            variants.append(
                (f"MOF order {k} + local {local}", {"max_order": k, "splines": splines})
            )
    out = {}
    for name, kw in variants:
        try:
            out[name] = fit_mof(frame, response, list(factors), max_terms=cap, **kw)
        except BadInput:
            continue
    return out


def best_of(family: Mapping[str, Any]) -> str:
    """The member with the smallest leave-one-out (PRESS) rms; fewer terms break ties."""
    if not family:
        raise BadInput("no model could be fitted to the points so far")

    def key(name: str) -> tuple[float, int]:
        m = family[name]
        press = m.info.get("press_rms")
        return (float(press) if press is not None else np.inf, len(m.terms))

    return min(family, key=key)


def competing(family: Mapping[str, Any], level: float = 0.05) -> list[str]:
    """The members not significantly worse than the best: PRESS_k / PRESS_best (sums of
    squared leave-one-out errors, N each) below F_{1-level}(N, N). A model the data have
    already refuted does not get to send the tunnel to where it swings most."""
    from scipy import stats

    best = family[best_of(family)]
    p0 = best.press
    if p0 is None or not p0 > 0:
        return [best_of(family)]
    limit = float(stats.f.ppf(1.0 - level, best.n_points, best.n_points))
    return [k for k, m in family.items() if m.press is not None and m.press / p0 <= limit]


def judge(
    families: Mapping[str, Mapping[str, Any]],
    held_out: pd.DataFrame | None,
    candidates: pd.DataFrame,
    *,
    confirmation_rms: Mapping[str, float] | None = None,
    interval_target: Mapping[str, float] | None = None,
    n_points: int = 0,
) -> Round:
    """The round's verdict on each response's best model.

    ``confirmation_rms`` {response: rms}: met when the best model's rms error on at least
    :data:`MIN_CONFIRMATION` confirmation points is at most the target;
    ``interval_target`` {response: half width}: met when the largest 95 % prediction
    half width over ``candidates`` (the test region) is at most it. Every target given
    must be met; with none, the round never stops the campaign.
    """
    conf_t = dict(confirmation_rms or {})
    pi_t = dict(interval_target or {})
    rnd = Round(n_points=n_points, n_confirmation=0 if held_out is None else len(held_out))
    for r, family in families.items():
        name = best_of(family)
        m = family[name]
        lo, hi = m.interval(candidates, 0.95, "prediction")
        half = 0.5 * (hi - lo)
        entry: dict[str, Any] = {
            "model": name,
            "terms": len(m.terms),
            "press_rms": m.info.get("press_rms"),
            "sigma": float(m.sigma),
            "max_half_width": float(np.max(half)),
            "mean_half_width": float(np.mean(half)),
            "confirmation_rms": None,
            "coverage_95": None,
            "n_confirmation": 0,
            "family": {k: len(v.terms) for k, v in family.items()},
        }
        if held_out is not None and r in held_out.columns:
            from ..model.confirmation import confirmation_statistics

            c = confirmation_statistics(m, held_out)
            entry.update(
                confirmation_rms=c["rms"], coverage_95=c["coverage_95"], n_confirmation=c["n"]
            )
        rnd.responses[r] = entry
    for r, target in conf_t.items():
        e = rnd.responses.get(r)
        ok = (
            e is not None
            and e["n_confirmation"] >= MIN_CONFIRMATION
            and e["confirmation_rms"] is not None
            and e["confirmation_rms"] <= target
        )
        if not ok:
            rnd.unmet.append(f"{r} confirmation rms")
    for r, target in pi_t.items():
        e = rnd.responses.get(r)
        if e is None or not e["max_half_width"] <= target:
            rnd.unmet.append(f"{r} prediction interval")
    rnd.targets_met = bool(conf_t or pi_t) and not rnd.unmet
    return rnd


def choose_points(
    families: Mapping[str, Mapping[str, Any]],
    candidates: pd.DataFrame,
    n: int,
    factors: Sequence[str],
) -> tuple[pd.DataFrame, dict[str, Any]]:
    """``n`` candidate points of highest score (module docstring), chosen greedily.

    Returns the points (factor columns) and what drove the choice: per point its score and
    the share of it from the models' disagreement.
    """
    if n < 1:
        raise BadInput(f"augment: {n} points asked for; expected at least 1")
    cand = tsdata.to_frame(candidates).reset_index(drop=True)
    m_c = len(cand)
    parts = []
    for family in families.values():
        best = family[best_of(family)]
        s2 = best.sigma**2
        if not s2 > 0 or not np.all(np.isfinite(best.covariance)):
            continue
        A = np.asarray(best.covariance, dtype=float) / s2  # (X'X)^-1
        Xc = design_matrix(best.terms, cand)
        v = np.einsum("ij,jk,ik->i", Xc, A, Xc)
        rivals = competing(family)
        preds = np.array([family[k].predict(cand) for k in rivals])
        d2 = preds.var(axis=0) / s2 if len(rivals) > 1 else np.zeros(m_c)
        parts.append({"A": A, "X": Xc, "v0": v.copy(), "v": v, "d2": d2})
    if not parts:
        raise BadInput("augment: no response has a model with residual degrees of freedom")
    chosen: list[int] = []
    info: list[dict[str, float]] = []
    for _ in range(min(n, m_c)):
        score = np.zeros(m_c)
        dis = np.zeros(m_c)
        for p in parts:
            damp = np.clip(p["v"] / np.where(p["v0"] > 0, p["v0"], 1.0), 0.0, 1.0)
            score += p["v"] + p["d2"] * damp
            dis += p["d2"] * damp
        score[chosen] = -np.inf
        j = int(np.argmax(score))
        chosen.append(j)
        info.append({"score": float(score[j]), "disagreement": float(dis[j] / score[j])})
        for p in parts:
            A, X = p["A"], p["X"]
            a = A @ X[j]
            denom = 1.0 + float(X[j] @ a)
            p["A"] = A - np.outer(a, a) / denom
            p["v"] = p["v"] - (X @ a) ** 2 / denom
    points = cand.loc[chosen, list(factors)].reset_index(drop=True)
    return points, {"points": info}


def check_start(
    matrix: pd.DataFrame, factors: Sequence[str], max_order: int, splines: Mapping[str, int]
) -> None:
    """BadInput unless the start design has the distinct levels the search needs: p + 1
    for order p in every factor, and for a local basis of order k in a factor k + 3 (two
    levels below a knot and k + 1 above it, :func:`tunnelsid.model.splines.data_knots`)."""
    for f in factors:
        need = int(max_order) + 1
        if f in splines:
            need = max(need, int(splines[f]) + 3)
        have = int(np.unique(np.round(matrix[f].to_numpy(dtype=float), 9)).size)
        if have < need:
            raise BadInput(
                f"design: factor {f!r} has {have} distinct levels; the sequential strategy"
                f" searches order {max_order}"
                + (f" and a local basis of order {splines[f]}" if f in splines else "")
                + f" and needs at least {need} (use a space-filling start: kind = sobol)"
            )


@dataclass
class RoundPlan:
    """What one round decides: its verdict, then either the strategy's end (``status``) or
    the points to add (factor columns) and what drove their choice."""

    verdict: Round
    status: str | None = None
    points: pd.DataFrame | None = None
    choice: dict[str, Any] = field(default_factory=dict)


def plan_round(
    frame: pd.DataFrame,
    candidates: pd.DataFrame,
    factors: Sequence[str],
    live: LiveSettings,
    stop: StopRules,
    rounds: int,
) -> RoundPlan:
    """One round on the points so far (``frame``, confirmation points included) after
    ``rounds`` rounds: fit every response's family on the fit points, judge it on the
    held-out ones (:func:`judge`), then end ("targets met"; "budget spent, targets not met:
    ..." when ``stop.augment_rounds`` rounds are done, ``stop.max_points`` is reached or
    ``stop.augment`` is 0) or choose ``min(stop.augment, points left in the budget)``
    candidates (:func:`choose_points`)."""
    fit_frame, held_out = tsdata.split_confirmation(frame)
    families = {
        r: fit_family(fit_frame, r, factors, max_order=live.max_order, splines=live.splines)
        for r in live.responses
        if r in fit_frame.columns
    }
    families = {r: f for r, f in families.items() if f}
    n_done = len(frame)
    verdict = judge(
        families,
        held_out,
        candidates,
        confirmation_rms=stop.confirmation_rms,
        interval_target=stop.interval_target,
        n_points=n_done,
    )
    budget = (stop.max_points - n_done) if stop.max_points is not None else stop.augment
    if verdict.targets_met:
        return RoundPlan(verdict, status="targets met")
    if rounds >= stop.augment_rounds or budget <= 0 or stop.augment <= 0:
        return RoundPlan(
            verdict, status="budget spent, targets not met: " + ", ".join(verdict.unmet)
        )
    points, why = choose_points(families, candidates, min(stop.augment, budget), factors)
    return RoundPlan(verdict, points=points, choice=why)
