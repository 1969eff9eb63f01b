"""MOF candidate regressors: monomials of centred, scaled factors, and extra terms.

Candidates are the monomials of the factors centred and scaled to [-1, 1],
``s = (x - centre) / half_range`` (Morelli 1995), fixed when the basis is built so that
chunks add up; extra candidates (hinges, covariates) are used in physical units divided by a
fixed scale. The polynomial set is closed downwards, so scaled and physical monomials map
into each other exactly (:meth:`CandidateBasis.physical_in_scaled`,
:meth:`CandidateBasis.scaled_in_physical`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np

from ..errors import BadInput
from ..terms import (
    CompiledTerms,
    Factor,
    Term,
    _length,
    column_getter,
    parse_terms,
    polynomial_terms,
)


def expand_affine(
    exponents: Sequence[int], offset: Sequence[float], slope: Sequence[float]
) -> dict[tuple[int, ...], float]:
    """Coefficients of prod_i (offset_i + slope_i u_i)^e_i as a polynomial in u (binomial)."""
    k = len(exponents)
    result: dict[tuple[int, ...], float] = {(0,) * k: 1.0}
    for i, e in enumerate(exponents):
        if e == 0:
            continue
        new: dict[tuple[int, ...], float] = {}
        for b, c in result.items():
            for p in range(e + 1):
                coef = math.comb(e, p) * float(slope[i]) ** p * float(offset[i]) ** (e - p)
                if coef == 0.0:
                    continue
                bb = b[:i] + (p,) + b[i + 1 :]
                new[bb] = new.get(bb, 0.0) + c * coef
        result = new
    return result


@dataclass(frozen=True)
class CandidateBasis:
    """Candidate regressors: monomials of centred, scaled factors, then optional extra terms.

    Polynomial candidate j is prod_i s_i^exponents[j][i] with s_i = (x_i - centre_i) /
    half_range_i. Extra candidates (spline hinges, covariates, any :class:`Term`) are used in
    physical units divided by a fixed ``extra_scale``. The polynomial set is closed downwards
    (every lower monomial of a candidate is a candidate), so physical and scaled monomials span
    the same space and map into each other exactly.
    """

    factors: tuple[str, ...]
    exponents: tuple[tuple[int, ...], ...]
    centre: np.ndarray
    half_range: np.ndarray
    extra: tuple[Term, ...] = ()
    extra_scale: np.ndarray = field(default_factory=lambda: np.ones(0))

    @classmethod
    def build(
        cls,
        factors: Sequence[str],
        max_order: int,
        ranges: Mapping[str, Sequence[float]],
        per_factor: Mapping[str, int] | None = None,
        extra: Sequence[str | Term] = (),
        extra_scale: Sequence[float] | None = None,
    ) -> CandidateBasis:
        """Candidates with total order <= ``max_order`` (and ``per_factor`` caps)."""
        factors = tuple(factors)
        if not factors:
            raise BadInput("factors: give at least one factor")
        if len(set(factors)) != len(factors):
            raise BadInput(f"factors {list(factors)}: a factor is given twice")
        if int(max_order) < 1:
            raise BadInput(f"max_order {max_order}: must be at least 1")
        for f in per_factor or {}:
            if f not in factors:
                raise BadInput(f"per_factor: {f!r} is not one of the factors {list(factors)}")
        centre, half = [], []
        for f in factors:
            if f not in ranges:
                raise BadInput(f"ranges: no range for factor {f!r}")
            lo, hi = (float(v) for v in ranges[f])
            if not (np.isfinite(lo) and np.isfinite(hi)) or hi <= lo:
                raise BadInput(
                    f"factor {f!r} does not vary over the data (range [{lo:g}, {hi:g}]);"
                    " drop it from the factors"
                )
            centre.append(0.5 * (lo + hi))
            half.append(0.5 * (hi - lo))
        terms = polynomial_terms(list(factors), int(max_order), per_factor)
        exps = tuple(tuple(t.power_of(f) for f in factors) for t in terms)
        extra_terms = tuple(parse_terms(list(extra))) if extra else ()
        poly = set(terms)
        for t in extra_terms:
            if t in poly:
                raise BadInput(f"candidate {str(t)!r} is already one of the polynomial candidates")
        scale = np.ones(len(extra_terms)) if extra_scale is None else np.asarray(extra_scale)
        if scale.shape != (len(extra_terms),) or np.any(~np.isfinite(scale) | (scale <= 0)):
            raise BadInput("extra_scale: one positive finite scale per extra candidate")
        # a centre within 1e-12 of a half range of zero is zero: no spurious expansion terms
        c = np.asarray(centre)
        h = np.asarray(half)
        c = np.where(np.abs(c) < 1e-12 * h, 0.0, c)
        return cls(factors, exps, c, h, extra_terms, scale.astype(float))

    @property
    def n_poly(self) -> int:
        return len(self.exponents)

    @property
    def n_candidates(self) -> int:
        return len(self.exponents) + len(self.extra)

    @property
    def variables(self) -> list[str]:
        """Columns needed to evaluate the candidates."""
        out = list(self.factors)
        for t in self.extra:
            out += [v for v in t.variables if v not in out]
        return out

    def supported(self, levels: Mapping[str, Sequence[float]]) -> np.ndarray:
        """Mask of the candidates the factors' distinct ``levels`` support.

        A power p of a factor needs at least p + 1 distinct levels (with p the fit through
        p + 1 levels is exact and a higher power only fits the noise of the measured values
        between them); a hinge ``max(x - c, 0)^k`` needs k + 1 distinct levels above its
        knot (``max(c - x, 0)^k`` below). Factors without levels given are not restricted.
        """
        lv = {f: np.unique(np.asarray(v, dtype=float)) for f, v in levels.items()}
        ok = np.ones(self.n_candidates, dtype=bool)
        for j in range(self.n_candidates):
            for f in self.physical_term(j).factors:
                x = lv.get(f.var)
                if x is None:
                    continue
                if f.knot is None:
                    n = x.size
                elif f.direction > 0:
                    n = int(np.sum(x > f.knot + 1e-9 * max(abs(f.knot), 1.0)))
                else:
                    n = int(np.sum(x < f.knot - 1e-9 * max(abs(f.knot), 1.0)))
                if f.power > n - 1:
                    ok[j] = False
        return ok

    def physical_term(self, j: int) -> Term:
        """Candidate j as an ordinary term in physical units."""
        if j >= self.n_poly:
            return self.extra[j - self.n_poly]
        e = self.exponents[j]
        return Term(tuple(Factor(f, p) for f, p in zip(self.factors, e, strict=True) if p))

    def scaled_label(self, j: int) -> str:
        """Candidate j written in the scaled factors, e.g. ``s(alpha)^2*s(de)``."""
        if j >= self.n_poly:
            return str(self.extra[j - self.n_poly])
        parts = [
            f"s({f})" if p == 1 else f"s({f})^{p}"
            for f, p in zip(self.factors, self.exponents[j], strict=True)
            if p
        ]
        return "*".join(parts) if parts else "1"

    @property
    def terms(self) -> list[Term]:
        return [self.physical_term(j) for j in range(self.n_candidates)]

    @cached_property
    def _compiled(self) -> tuple[CompiledTerms, CompiledTerms]:
        """The one term evaluator for the scaled monomials and for the extra terms."""
        coded = {
            f: (float(c), float(h))
            for f, c, h in zip(self.factors, self.centre, self.half_range, strict=True)
        }
        poly = [self.physical_term(j) for j in range(self.n_poly)]
        return CompiledTerms(poly, coded), CompiledTerms(self.extra)

    def evaluate(self, data: Any, out: np.ndarray | None = None) -> np.ndarray:
        """Scaled candidate matrix (n, M) at the rows of ``data``: the monomials of
        s = (x - centre) / half_range, then the extra terms divided by their scales."""
        poly, extra = self._compiled
        n = _length(data) if not self.factors else column_getter(data)(self.factors[0]).size
        if out is None:
            out = np.empty((n, self.n_candidates))
        poly.evaluate(data, n, out=out[:, : self.n_poly])
        if self.extra:
            out[:, self.n_poly :] = extra.evaluate(data, n) / self.extra_scale
        return out

    def physical_in_scaled(self) -> np.ndarray:
        """Matrix P (M, M) with X_physical = X_scaled @ P (x = centre + half_range * s)."""
        M = self.n_candidates
        index = {e: j for j, e in enumerate(self.exponents)}
        P = np.zeros((M, M))
        for j, e in enumerate(self.exponents):
            for a, coef in expand_affine(e, self.centre, self.half_range).items():
                P[index[a], j] = coef
        for j in range(len(self.extra)):
            P[self.n_poly + j, self.n_poly + j] = self.extra_scale[j]
        return P

    def scaled_in_physical(self) -> np.ndarray:
        """Matrix T (M, M) with X_scaled = X_physical @ T (s = (x - centre) / half_range)."""
        M = self.n_candidates
        index = {e: j for j, e in enumerate(self.exponents)}
        T = np.zeros((M, M))
        off, slope = -self.centre / self.half_range, 1.0 / self.half_range
        for j, e in enumerate(self.exponents):
            for b, coef in expand_affine(e, off, slope).items():
                T[index[b], j] = coef
        for j in range(len(self.extra)):
            T[self.n_poly + j, self.n_poly + j] = 1.0 / self.extra_scale[j]
        return T

    def constant_index(self) -> int:
        """Index of the constant candidate (all exponents zero)."""
        zero = (0,) * len(self.factors)
        if zero not in self.exponents:
            raise BadInput("the candidates have no constant")
        return self.exponents.index(zero)

    def to_json(self) -> dict[str, Any]:
        return {
            "factors": list(self.factors),
            "centre": [float(c) for c in self.centre],
            "half_range": [float(h) for h in self.half_range],
            "n_candidates": self.n_candidates,
            "extra": [str(t) for t in self.extra],
        }
