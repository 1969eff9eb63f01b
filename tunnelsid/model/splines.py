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
