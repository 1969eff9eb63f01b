"""Model terms evaluated in coded factor units, fast enough for exchange algorithms
(by the one term evaluator, :class:`tunnelsid.terms.CompiledTerms`).

A design is optimised for the model written in coded units u in [-1, 1]: a term ``alpha^2``
means u_alpha^2, and a hinge ``max(alpha-12,0)`` means ``max(u_alpha - u_12, 0)`` (the factor
half-range drops out as a column scale, which no design criterion sees).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from ..errors import BadInput
from ..terms import CompiledTerms, Term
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
    names: tuple[str, ...] = ()
    coding: dict[str, tuple[float, float]] = field(default_factory=dict)  # name -> (mid, half)

    @property
    def p(self) -> int:
        return len(self.terms)

    @cached_property
    def _compiled(self) -> CompiledTerms:
        return CompiledTerms(self.terms, self.coding, data_coded=True)

    def __call__(self, U: np.ndarray) -> np.ndarray:
        """Regressor rows F[i, t] = f_t(U[i]) for coded points U (n, k)."""
        U = np.atleast_2d(np.asarray(U, dtype=float))
        cols = {name: U[:, j] for j, name in enumerate(self.names)}
        return self._compiled.evaluate(cols, len(U))

    def univariate(self, j: int, u: np.ndarray) -> np.ndarray:
        """The factor-j part of every term at coded values u: G[i, t] (1 where t lacks j)."""
        return self._compiled.univariate(self.names[j], u)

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
    coding = {f.name: (f.mid, f.half) for f in space.factors}
    return CodedModel(tuple(terms), E, tuple(hinges), tuple(names), coding)
