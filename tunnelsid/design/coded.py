"""Model terms evaluated in coded factor units, fast enough for exchange algorithms.

A design is optimised for the model written in coded units u in [-1, 1]: a term ``alpha^2``
means u_alpha^2, and a hinge ``max(alpha-12,0)`` means ``max(u_alpha - u_12, 0)`` (the factor
half-range drops out as a column scale, which no design criterion sees).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from ..errors import BadInput
from ..terms import Term
from .space import FactorSpace


@dataclass(frozen=True)
class CodedModel:
    """Terms compiled against a factor space: ``f(u)`` for coded points ``u``.

    ``exponents[t, j]`` holds the plain power of factor j in term t; ``hinges`` lists
    ``(t, j, power, coded_knot, direction)`` for the spline factors.
    """

    terms: tuple[Term, ...]
    exponents: np.ndarray
    hinges: tuple[tuple[int, int, int, float, int], ...]

    @cached_property
    def _int_exponents(self) -> tuple[np.ndarray, list[int]]:
        E = self.exponents.astype(int)
        return E, [int(E[:, j].max()) if E.size else 0 for j in range(E.shape[1])]

    @property
    def p(self) -> int:
        return len(self.terms)

    def __call__(self, U: np.ndarray) -> np.ndarray:
        """Regressor rows F[i, t] = f_t(U[i]) for coded points U (n, k)."""
        U = np.atleast_2d(np.asarray(U, dtype=float))
        E, tops = self._int_exponents
        F = np.ones((len(U), self.p))
        for j in range(U.shape[1]):
            col, top = E[:, j], tops[j]
            if top == 0:
                continue
            P = np.ones((len(U), top + 1))
            for e in range(1, top + 1):
                P[:, e] = P[:, e - 1] * U[:, j]
            F *= P[:, col]
        for t, j, power, knot, direction in self.hinges:
            base = np.maximum(direction * (U[:, j] - knot), 0.0)
            F[:, t] *= base**power
        return F

    def univariate(self, j: int, u: np.ndarray) -> np.ndarray:
        """The factor-j part of every term at coded values u: G[i, t] (1 where t lacks j)."""
        u = np.asarray(u, dtype=float)
        G = u[:, None] ** self.exponents[None, :, j]
        for t, jj, power, knot, direction in self.hinges:
            if jj == j:
                G[:, t] *= np.maximum(direction * (u - knot), 0.0) ** power
        return G

    def knots(self, j: int) -> list[float]:
        return sorted({h[3] for h in self.hinges if h[1] == j})

    def degree(self, j: int) -> int:
        """Highest total power of factor j in any term (hinges included)."""
        deg = int(self.exponents[:, j].max()) if self.p else 0
        extra = [0] * self.p
        for t, jj, power, _, _ in self.hinges:
            if jj == j:
                extra[t] += power
        return max(
            deg, max((int(self.exponents[t, j]) + extra[t] for t in range(self.p)), default=0)
        )

    @property
    def has_constant(self) -> bool:
        return any(t.is_constant for t in self.terms)


def compile_terms(terms: Sequence[Term], space: FactorSpace) -> CodedModel:
    """Compile model terms for a factor space; every variable must be a factor."""
    names = space.names
    E = np.zeros((len(terms), space.k), dtype=float)
    hinges = []
    for t, term in enumerate(terms):
        for f in term.factors:
            if f.var not in names:
                raise BadInput(
                    f"model term {str(term)!r} uses {f.var!r}, which is not a factor "
                    f"(factors: {', '.join(names)})"
                )
            j = names.index(f.var)
            if f.knot is None:
                E[t, j] += f.power
            else:
                fac = space.factors[j]
                hinges.append((t, j, f.power, (f.knot - fac.mid) / fac.half, f.direction))
    return CodedModel(tuple(terms), E, tuple(hinges))
