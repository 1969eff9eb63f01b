"""Spline candidates: truncated power functions ``max(x-c,0)^k`` at knots (CONVENTIONS terms).

A spline term of order k is continuous with k-1 continuous derivatives at its knot, so a
polynomial plus hinges at the knots is a regression spline (Klein & Morelli sec. 5.4): the
stall break of CL(alpha) is ``max(alpha-12,0)`` (order 1: a kink) or ``max(alpha-12,0)^2``.
The terms are ordinary :class:`~tunnelsid.terms.Term` objects: they go to ``fit_terms``,
to ``fit_stepwise`` as candidates, and to ``fit_mof(candidates=...)``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from ..errors import BadInput
from ..terms import Factor, Term


def spline_terms(
    variable: str,
    knots: Sequence[float],
    order: int = 1,
    *,
    all_orders: bool = False,
    direction: int = 1,
) -> list[Term]:
    """Hinge terms ``max(variable - knot, 0)^order`` at each knot.

    ``all_orders`` gives orders 1..order at every knot; ``direction=-1`` gives
    ``max(knot - variable, 0)^order`` (a hinge opening downwards).
    """
    if order < 1:
        raise BadInput(f"spline order {order}: must be at least 1")
    if direction not in (1, -1):
        raise BadInput(f"spline direction {direction}: must be +1 or -1")
    out: list[Term] = []
    for c in knots:
        c = float(c)
        if not np.isfinite(c):
            raise BadInput(f"spline knot {c}: must be finite")
        for k in range(1 if all_orders else order, order + 1):
            t = Term((Factor(variable, k, c, direction),))
            if t not in out:
                out.append(t)
    return out


def spline_candidates(knots: Mapping[str, Sequence[float]], order: int = 1) -> list[Term]:
    """Hinge terms for several variables, e.g. ``{"alpha": [10, 15, 20]}``."""
    out: list[Term] = []
    for var, ks in knots.items():
        out += [t for t in spline_terms(var, ks, order) if t not in out]
    return out


def uniform_knots(x: Sequence[float], n_knots: int) -> list[float]:
    """``n_knots`` interior knots at equally spaced quantiles of the data ``x``."""
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)]
    if x.size == 0 or n_knots < 1:
        return []
    q = np.quantile(x, np.linspace(0, 1, n_knots + 2)[1:-1])
    return [float(np.round(v, 6)) for v in np.unique(q)]


#: Interior knots a local basis places per factor at most (each one a candidate location).
MAX_KNOTS = 8


def data_knots(levels: Sequence[float], order: int, n_knots: int = MAX_KNOTS) -> list[float]:
    """Knots for hinges up to ``order`` chosen from the factor's distinct ``levels``.

    At most ``n_knots`` knots at equally spaced quantiles of the distinct levels (so the
    knots follow where the data are), rounded to 1/200 of the span's decade (0.1 deg on a
    24 deg range) and kept only where at least ``order`` + 1 distinct levels lie above the
    knot and 2 at or below it: every power up to ``order`` is supported on each side.
    """
    x = np.unique(np.asarray(levels, dtype=float)[np.isfinite(levels)])
    if x.size < order + 3 or n_knots < 1:
        return []
    span = float(x[-1] - x[0])
    step = 10.0 ** np.floor(np.log10(span / 100.0))
    q = np.quantile(x, np.linspace(0.0, 1.0, n_knots + 2)[1:-1])
    out: list[float] = []
    for c in np.unique(np.round(q / step) * step):
        c = float(np.round(c, 10))
        if np.sum(x > c) >= order + 1 and np.sum(x <= c) >= 2 and c not in out:
            out.append(c)
    return out


def local_basis(
    factor: str,
    levels: Sequence[float],
    order: int = 3,
    *,
    others: Sequence[str] = (),
    n_knots: int = MAX_KNOTS,
) -> list[Term]:
    """Candidate terms of a local smooth basis in ``factor``: truncated powers
    ``max(factor-c,0)^k``, k = 1..``order``, at the :func:`data_knots` of its levels, each
    also times every factor in ``others`` (a stall that changes the elevator's power is
    ``max(alpha-12,0)*de``). With the polynomial candidates this is a regression spline of
    order ``order`` with knots the selection chooses: MOF/PSE keeps the few that pay.
    """
    if order < 1 or order > 3:
        raise BadInput(f"spline order {order} for {factor!r}: expected 1, 2 or 3")
    knots = data_knots(levels, order, n_knots)
    hinges = spline_terms(factor, knots, order, all_orders=True)
    out = list(hinges)
    for other in others:
        if other == factor:
            continue
        partner = Term((Factor(other, 1),))
        out += [h * partner for h in hinges]
    return out
