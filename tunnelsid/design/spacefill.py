"""Space-filling designs in coded units: maximin Latin hypercube, Sobol and Halton points."""

from __future__ import annotations

import warnings

import numpy as np
from scipy.spatial.distance import pdist
from scipy.stats import qmc

from ..errors import BadInput
from .space import FactorSpace


def _phi(U: np.ndarray, q: float = 15.0) -> float:
    """Morris-Mitchell phi_q = (sum d_ij^-q)^(1/q): smaller is more maximin."""
    d = pdist(U)
    if np.any(d == 0):
        return np.inf
    dmin = d.min()
    return float(dmin**-1 * np.sum((d / dmin) ** -q) ** (1.0 / q))


def maximin_lhs(n: int, k: int, rng: np.random.Generator, iterations: int = 4000) -> np.ndarray:
    """A Latin hypercube with one point in each of the n strata of every factor.

    Points sit at stratum centres u = 2 (s + 1/2) / n - 1; the column permutations are
    improved by random swaps of two entries in one column, kept when they lower the
    Morris-Mitchell criterion phi_15 (so the smallest distance between points grows).
    """
    S = np.column_stack([rng.permutation(n) for _ in range(k)])
    if n < 3:
        return 2.0 * (S + 0.5) / n - 1.0
    U = 2.0 * (S + 0.5) / n - 1.0
    best = _phi(U)
    for _ in range(iterations):
        j = rng.integers(k)
        a, b = rng.choice(n, 2, replace=False)
        U[[a, b], j] = U[[b, a], j]
        val = _phi(U)
        if val <= best:
            best = val
        else:
            U[[a, b], j] = U[[b, a], j]
    return U


def lhs(space: FactorSpace, n: int, rng: np.random.Generator) -> np.ndarray:
    """Maximin LHS over the factor space; a discrete factor's strata map onto its levels
    (each level used n/L times, rounded)."""
    if space.constraints:
        raise BadInput(
            "design.kind = 'lhs': Latin strata cannot be kept inside constraints; "
            "use sobol or halton (their points inside the region) or an optimal design"
        )
    U = maximin_lhs(n, space.k, rng, iterations=min(4000, 200 * n))
    for j, f in enumerate(space.factors):
        if f.is_discrete:
            lv = f.coded_levels
            U[:, j] = lv[np.minimum(((U[:, j] + 1) / 2 * len(lv)).astype(int), len(lv) - 1)]
    return U


def low_discrepancy(space: FactorSpace, n: int, kind: str, rng: np.random.Generator) -> np.ndarray:
    """The first n points of a scrambled Sobol or Halton sequence that fall in the region."""
    out: list[np.ndarray] = []
    m = n
    for _ in range(10):
        engine = (qmc.Sobol if kind == "sobol" else qmc.Halton)(space.k, scramble=True, seed=rng)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # Sobol balance warning for n not a power of 2
            raw = engine.random(m)
        U = space.from_unit(raw)
        U = U[space.feasible(U)]
        if len(U) >= n:
            return U[:n]
        out.append(U)
        frac = max(len(U) / m, 1e-3)
        m = int(np.ceil(1.2 * n / frac))
    raise BadInput(f"design.kind = {kind!r}: the constrained region holds too few points")


def confirmation_points(space: FactorSpace, n: int, seed: int = 1) -> np.ndarray:
    """``n`` confirmation points spread over the region (coded units): the first ``n``
    points of a scrambled Sobol sequence inside the constraints, discrete factors at their
    levels, continuous ones anywhere in their range (between a design's levels)."""
    if n < 1:
        raise BadInput(f"confirmation points: n = {n!r}: expected at least 1")
    return low_discrepancy(space, int(n), "sobol", np.random.default_rng(seed))
