"""Stepwise regression with F-to-enter and F-to-remove (Klein & Morelli Eq. 20-26).

At each step the candidate with the largest partial F
``F = (rss_p - rss_{p+1}) / s_{p+1}^2`` enters if F > ``f_in``; then the model term with the
smallest partial F ``theta_j^2 / var(theta_j)`` leaves if F < ``f_out``. The 95 % point of
F(1, dof) is about 4 (the default); Klein & Morelli's conservative guide is 20 (a factor 5
on that). Works on virtual data ``B`` with ``B'B = [X z]'[X z]`` (one QR of the candidates):
the data are touched once, every step costs O(M^2 p). The chosen terms are refitted by
``fit_terms``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from .. import data as tsdata
from ..errors import BadInput
from ..terms import Term, design_matrix, parse_terms, polynomial_terms
from .linear import Model, _table, finite_rows, fit_terms
from .selection import COLLINEAR_TOL, subset_fit


def stepwise_path(
    B: np.ndarray,
    forced: Sequence[int],
    n: int,
    *,
    f_in: float = 4.0,
    f_out: float = 4.0,
    max_steps: int | None = None,
) -> tuple[list[int], list[dict[str, Any]]]:
    """Efroymson stepwise selection on virtual data ``B = [X z]`` of ``n`` points.

    Returns the model columns and the steps taken (``{"enter"|"remove": j, "F": ...}``).
    """
    if f_out > f_in:
        raise BadInput(f"stepwise: F-to-remove {f_out} above F-to-enter {f_in} can cycle")
    X, z = B[:, :-1], B[:, -1]
    M = X.shape[1]
    norms = np.linalg.norm(X, axis=0)
    model = list(forced)
    steps: list[dict[str, Any]] = []
    limit = max_steps if max_steps is not None else 4 * M + 10
    for _ in range(limit):
        changed = False
        # forward: residualise every candidate against the model columns
        if model:
            Q, _ = np.linalg.qr(X[:, model])
            W = X - Q @ (Q.T @ X)
            r = z - Q @ (Q.T @ z)
        else:
            W, r = X.copy(), z.copy()
        rss = float(r @ r)
        p = len(model)
        dof = n - p - 1
        exact = rss <= 1e-26 * max(float(z @ z), 1e-300)  # nothing left to explain
        if dof > 0 and not exact:
            d2 = np.einsum("ij,ij->j", W, W)
            ok = (d2 > (COLLINEAR_TOL * norms) ** 2) & (norms > 0)
            ok[model] = False
            if ok.any():
                c = W.T @ r
                gain = np.where(ok, c * c / np.where(ok, d2, 1.0), -1.0)
                j = int(np.argmax(gain))
                rss_new = max(rss - gain[j], 0.0)
                F = gain[j] / (rss_new / dof) if rss_new > 0 else np.inf
                if gain[j] >= 0 and F > f_in:
                    model.append(j)
                    steps.append({"enter": j, "F": float(F)})
                    changed = True
        # backward: the weakest non-forced term leaves if its partial F is below f_out
        free = [i for i, c in enumerate(model) if c not in forced]
        if free and n - len(model) > 0:
            theta, cov, rss_m = subset_fit(B, model, z)
            s2 = rss_m / (n - len(model))
            diag = np.diag(cov) * s2
            Fs = np.array([theta[i] ** 2 / diag[i] if diag[i] > 0 else np.inf for i in free])
            k = int(np.argmin(Fs))
            if Fs[k] < f_out:
                j = model.pop(free[k])
                steps.append({"remove": j, "F": float(Fs[k])})
                changed = True
        if not changed:
            break
    return model, steps


def fit_stepwise(
    data: Any,
    response: str,
    candidates: Sequence[str | Term] | str | None = None,
    *,
    factors: Sequence[str] | None = None,
    max_order: int = 3,
    per_factor: dict[str, int] | None = None,
    f_in: float = 4.0,
    f_out: float = 4.0,
    force: Sequence[str | Term] = ("1",),
    exclude_nonfinite: bool = False,
    max_steps: int | None = None,
) -> Model:
    """Stepwise regression of ``response`` over ``candidates`` (terms, splines included) or
    over the polynomial terms of ``factors`` up to ``max_order``.

    ``model.info['stepwise']`` records F-to-enter/remove and every step taken.
    """
    if candidates is None:
        if not factors:
            raise BadInput("stepwise: give candidate terms or factors")
        cand = polynomial_terms(list(factors), int(max_order), per_factor)
    else:
        cand = parse_terms(candidates)
    forced_terms = parse_terms(list(force)) if force else []
    for t in forced_terms:
        if t not in cand:
            cand.insert(0, t)
    table, held_out = tsdata.split_confirmation(_table(data))
    variables = list(dict.fromkeys(v for t in cand for v in t.variables))
    mask = finite_rows(table, [response, *variables], exclude_nonfinite=exclude_nonfinite)
    frame = tsdata.to_frame(table).loc[mask].reset_index(drop=True)
    n = len(frame)
    X = design_matrix(cand, frame)
    y = frame[response].to_numpy(dtype=float)
    norms = np.linalg.norm(X, axis=0)
    for j, t in enumerate(cand):
        if norms[j] == 0:
            raise BadInput(f"candidate {str(t)!r} is zero at every point")
    shift = float(np.mean(y)) if any(t.is_constant for t in forced_terms) else 0.0
    A = np.column_stack([X / norms, y - shift])
    B = np.linalg.qr(A, mode="r")
    forced = [cand.index(t) for t in forced_terms]
    cols, steps = stepwise_path(B, forced, n, f_in=f_in, f_out=f_out, max_steps=max_steps)
    terms = [cand[j] for j in sorted(cols)]
    model = fit_terms(frame, response, terms, method="stepwise")
    model.info["n_excluded"] = int((~mask).sum())
    model.info["stepwise"] = {
        "f_in": float(f_in),
        "f_out": float(f_out),
        "n_candidates": len(cand),
        "steps": [
            {
                ("enter" if "enter" in s else "remove"): str(cand[s.get("enter", s.get("remove"))]),
                "F": s["F"],
            }
            for s in steps
        ],
    }
    from .confirmation import attach_confirmation

    return attach_confirmation(model, held_out)
