"""Sufficient statistics for term selection: one Gram matrix (or R of one QR) of ``[X z]``.

Everything multivariate-orthogonal-function (MOF) selection needs lives in the cross-product
matrix of the candidate regressors ``X`` and the response ``z``: the fit-error reduction of
any candidate after any subset, the residual of any subset, the coefficients and their
covariance. :class:`SufficientStatistics` accumulates that matrix chunk by chunk (data larger
than memory) or point by point (the live model of a campaign), and selects terms from it
without touching the data again::

    stats = SufficientStatistics.for_factors(["alpha", "beta"], "CL", max_order=3,
                                             ranges={"alpha": (-4, 20), "beta": (-10, 10)})
    for chunk in chunks:            # DataFrame, Dataset or mapping of arrays
        stats.update(chunk)
    sel = stats.select()            # Selection: terms in physical units, PSE path, noise bound
    model = stats.fit()             # Model built from the statistics alone

Candidates are the monomials of the factors centred and scaled to [-1, 1],
``s = (x - centre) / half_range`` (Morelli 1995), fixed when the accumulator is created (from
``ranges``, else from the first chunk) so that chunks add up. Any ``B`` with ``B'B = G``
is "virtual data": least squares on the columns of ``B`` gives exactly the residuals and
coefficients of least squares on the full data, so selection costs O(M^3) after the one
O(N M^2) pass. Selected scaled monomials are mapped back exactly to ordinary polynomials in
physical units, then physical terms the data does not support are pruned by PSE with a refit.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np
from scipy import stats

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

#: Relative residual norm below which a candidate counts as a linear combination of the terms
#: already chosen (|p_k| / |x_k| after orthogonalisation).
COLLINEAR_TOL = 1e-6

#: Morelli's five-standard-deviation bound: sigma_max^2 <= 25 sigma^2 (caps the multiplier).
MORELLI_MULTIPLIER = 25.0

NOISE_BOUNDS = ("bonferroni", "5sigma", "sigma")

#: Two candidates whose parts not explained by the rest of the model correlate at least this
#: much are aliased by the design: the distinct part of one is under sqrt(1 - r^2) = 14 % of
#: its spread, so the data cannot tell which of them is at work.
ALIAS_CORRELATION = 0.99

#: Rows evaluated at once when accumulating (bounds the working memory to CHUNK_ROWS x
#: candidates doubles).
CHUNK_ROWS = 32768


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

    def to_json(self) -> dict[str, Any]:
        return {
            "factors": list(self.factors),
            "centre": [float(c) for c in self.centre],
            "half_range": [float(h) for h in self.half_range],
            "n_candidates": self.n_candidates,
            "extra": [str(t) for t in self.extra],
        }


@dataclass
class NoiseBound:
    """The sigma_max^2 used by PSE and where it came from."""

    sigma_max2: float
    source: str  # replicates | full-model residual | response variance | given
    rule: str  # bonferroni | 5sigma | sigma | morelli-no-estimate | given
    noise_var: float | None = None
    noise_dof: int | None = None
    multiplier: float | None = None
    alpha: float | None = None
    n_tests: int | None = None

    def to_json(self) -> dict[str, Any]:
        return {
            "sigma_max2": float(self.sigma_max2),
            "source": self.source,
            "rule": self.rule,
            "noise_var": None if self.noise_var is None else float(self.noise_var),
            "noise_dof": self.noise_dof,
            "multiplier": self.multiplier,
            "alpha": self.alpha,
            "n_tests": self.n_tests,
        }


def noise_bound(
    noise_var: float | None,
    noise_dof: int | None,
    source: str,
    *,
    rule: str = "bonferroni",
    alpha: float = 0.05,
    n_tests: int = 1,
    response_ss: float | None = None,
    n_points: int | None = None,
) -> NoiseBound:
    """sigma_max^2 for PSE = rss/N + 2 sigma_max^2 p / N.

    Adding a term lowers PSE exactly when its error reduction exceeds 2 sigma_max^2, i.e. when
    its partial F = delta_rss / s^2 exceeds 2 sigma_max^2 / s^2. The rules:

    - ``bonferroni`` (default): 2 sigma_max^2 / s^2 = F_{1-alpha/m}(1, dof), m = candidates
      tested, so a pure-noise candidate enters with family-wise probability <= alpha; capped at
      Morelli's 25 s^2 (a noise estimate with very few degrees of freedom).
    - ``5sigma``: Morelli's sigma_max^2 = 25 s^2.
    - ``sigma``: sigma_max^2 = s^2 (Mallows' Cp / AIC; lets many noise terms in).

    Without a noise estimate: Morelli's sigma_max^2 = sum (z - zbar)^2 / (2N).
    """
    if rule not in NOISE_BOUNDS:
        raise BadInput(f"noise_bound {rule!r}: expected one of {', '.join(NOISE_BOUNDS)}")
    if not 0 < alpha < 1:
        raise BadInput(f"alpha {alpha}: must be between 0 and 1")
    if noise_var is None or not np.isfinite(noise_var) or noise_var <= 0:
        if response_ss is None or not n_points:
            raise BadInput("no noise estimate and no response variance for the PSE bound")
        return NoiseBound(
            sigma_max2=float(response_ss) / (2.0 * n_points),
            source="response variance",
            rule="morelli-no-estimate",
        )
    if rule == "sigma":
        mult = 1.0
    elif rule == "5sigma":
        mult = MORELLI_MULTIPLIER
    else:
        m = max(int(n_tests), 1)
        dof = noise_dof if noise_dof and noise_dof > 0 else None
        q = alpha / m
        f = stats.chi2.isf(q, 1) if dof is None else stats.f.isf(q, 1, dof)
        mult = float(min(0.5 * f, MORELLI_MULTIPLIER))
    return NoiseBound(
        sigma_max2=mult * float(noise_var),
        source=source,
        rule=rule,
        noise_var=float(noise_var),
        noise_dof=None if noise_dof is None else int(noise_dof),
        multiplier=mult,
        alpha=float(alpha) if rule == "bonferroni" else None,
        n_tests=int(n_tests) if rule == "bonferroni" else None,
    )


@dataclass
class Selection:
    """Result of MOF selection from sufficient statistics.

    ``terms`` / ``coefficients``: the final model in physical units (after pruning);
    ``path``: the greedy order of the scaled orthogonal functions with rss and PSE after each;
    ``n_scaled``: how many of them PSE kept; ``pruned``: physical terms removed after mapping.
    """

    terms: list[Term]
    coefficients: np.ndarray
    covariance: np.ndarray
    rss: float
    n_points: int
    bound: NoiseBound
    path: list[dict[str, Any]]
    n_scaled: int
    scaled_terms: list[str]
    expanded_terms: list[Term]
    expanded_coefficients: np.ndarray
    pruned: list[str]
    pse: float
    refinement: list[dict[str, Any]] = field(default_factory=list)
    start: str = "orthogonal functions"
    aliases: list[dict[str, Any]] = field(default_factory=list)
    unsupported: list[str] = field(default_factory=list)
    levels: dict[str, int] = field(default_factory=dict)

    def info(self) -> dict[str, Any]:
        """What ``Model.info['selection']`` records."""
        return {
            "aliases": self.aliases,
            "unsupported_candidates": self.unsupported,
            "distinct_levels": self.levels,
            "noise_bound": self.bound.to_json(),
            "n_orthogonal_functions": self.n_scaled,
            "orthogonal_functions": self.scaled_terms,
            "expanded_terms": [str(t) for t in self.expanded_terms],
            "expanded_coefficients": [float(c) for c in self.expanded_coefficients],
            "pruned_terms": self.pruned,
            "refinement": self.refinement,
            "search_start": self.start,
            "path": self.path,
        }


class SufficientStatistics:
    """Cross-products of the candidate regressors and the response, accumulated chunk by chunk.

    ``method="gram"`` accumulates G = [X z]'[X z] with one BLAS matrix product per chunk (fast);
    ``method="qr"`` keeps the triangular R of [X z] updated by a QR of [R; chunk] (Householder,
    never squares the condition number; for high orders). Both give the same selection.
    The response is shifted by a fixed ``z_shift`` (the first chunk's mean) so that a large
    mean does not cancel the residual. Optionally accumulates pure error within replicate
    groups keyed on the commanded values of ``replicate_factors``.
    """

    def __init__(
        self,
        basis: CandidateBasis | None,
        response: str,
        *,
        method: str = "gram",
        z_shift: float | None = None,
        replicate_factors: Sequence[str] = (),
        build: Mapping[str, Any] | None = None,
        chunk_rows: int = CHUNK_ROWS,
    ) -> None:
        if method not in ("gram", "qr"):
            raise BadInput(f"method {method!r}: expected gram or qr")
        if basis is None and build is None:
            raise BadInput("SufficientStatistics: give a candidate basis or the factors")
        if int(chunk_rows) < 1:
            raise BadInput(f"chunk_rows {chunk_rows}: must be at least 1")
        self._basis = basis
        self._build = dict(build or {})  # CandidateBasis.build arguments but the ranges
        self.response = response
        self.method = method
        self.z_shift = z_shift
        self.replicate_factors = tuple(replicate_factors)
        self.chunk_rows = int(chunk_rows)
        self._acc: np.ndarray | None = None
        self.n = 0
        self.sum_z = 0.0  # of z - z_shift
        self.lo: np.ndarray | None = None
        self.hi: np.ndarray | None = None
        self._groups: dict[tuple, list[float]] = {}  # key -> [count, mean, M2] (Welford)
        if basis is not None:
            self._start(basis)

    def _start(self, basis: CandidateBasis) -> None:
        self._basis = basis
        m = basis.n_candidates + 1
        self._acc = np.zeros((m, m))
        self.lo = np.full(len(basis.factors), np.inf)
        self.hi = np.full(len(basis.factors), -np.inf)

    @property
    def basis(self) -> CandidateBasis:
        """The candidates; without ``ranges`` they are fixed by the first chunk added."""
        if self._basis is None:
            raise BadInput(
                "SufficientStatistics: no ranges were given and no data added yet, so the"
                " candidate scaling is not fixed"
            )
        return self._basis

    @classmethod
    def for_factors(
        cls,
        factors: Sequence[str],
        response: str,
        max_order: int = 3,
        *,
        ranges: Mapping[str, Sequence[float]] | None = None,
        per_factor: Mapping[str, int] | None = None,
        extra: Sequence[str | Term] = (),
        extra_scale: Sequence[float] | None = None,
        method: str = "gram",
        z_shift: float | None = None,
        replicate_factors: Sequence[str] = (),
        chunk_rows: int = CHUNK_ROWS,
    ) -> SufficientStatistics:
        """An empty accumulator for MOF candidates over ``factors`` scaled by ``ranges``.

        Without ``ranges`` the scaling is fixed by the first chunk's factor ranges (then every
        accumulator to be merged must see the same first chunk or be given ``ranges``).
        """
        args = {
            "factors": list(factors),
            "max_order": max_order,
            "per_factor": per_factor,
            "extra": list(extra),
            "extra_scale": extra_scale,
        }
        basis = None if ranges is None else CandidateBasis.build(ranges=ranges, **args)
        if ranges is None:  # check the arguments now, with a nominal range
            CandidateBasis.build(ranges={f: (0.0, 1.0) for f in factors}, **args)
        return cls(
            basis,
            response,
            method=method,
            z_shift=z_shift,
            replicate_factors=replicate_factors,
            build=None if basis is not None else args,
            chunk_rows=chunk_rows,
        )

    @property
    def n_candidates(self) -> int:
        return self.basis.n_candidates

    # -- accumulation -----------------------------------------------------------------
    def update(self, chunk: Any, *, exclude_nonfinite: bool = False) -> int:
        """Add the rows of ``chunk`` (DataFrame, Dataset or mapping of arrays, scalars allowed).

        Rows with NaN or inf in a needed column raise :class:`BadInput` unless
        ``exclude_nonfinite``; returns the number of rows added. A chunk longer than
        ``chunk_rows`` is added in slices of that many rows (bounded working memory).
        """
        get = column_getter(chunk)
        factors = self._basis.factors if self._basis is not None else self._build["factors"]
        extra_vars = (
            self._basis.variables
            if self._basis is not None
            else [v for t in parse_terms(list(self._build["extra"])) for v in t.variables]
        )
        names = list(dict.fromkeys([self.response, *factors, *extra_vars]))
        cols = {v: np.atleast_1d(get(v)) for v in names}
        extra_cols = {}
        for f in self.replicate_factors:
            key = f"{f}_set"
            try:
                extra_cols[f] = np.atleast_1d(get(key))
            except BadInput:
                extra_cols[f] = cols[f] if f in cols else np.atleast_1d(get(f))
        n = cols[self.response].size
        ok = np.ones(n, dtype=bool)
        for v, x in cols.items():
            if x.size != n:
                raise BadInput(f"chunk: column {v!r} has {x.size} rows, expected {n}")
            ok &= np.isfinite(x)
        if not ok.all():
            if not exclude_nonfinite:
                bad = [v for v, x in cols.items() if not np.isfinite(x).all()]
                raise BadInput(
                    f"{int((~ok).sum())} rows have NaN or inf in {', '.join(bad)}"
                    " (exclude them explicitly with exclude_nonfinite=True)"
                )
            cols = {v: x[ok] for v, x in cols.items()}
            extra_cols = {v: x[ok] for v, x in extra_cols.items()}
            n = int(ok.sum())
        if n == 0:
            return 0
        if self._basis is None:  # no ranges given: the first chunk fixes the scaling
            ranges = {f: (float(cols[f].min()), float(cols[f].max())) for f in factors}
            self._start(CandidateBasis.build(ranges=ranges, **self._build))
        z = cols[self.response]
        if self.z_shift is None:
            self.z_shift = float(np.mean(z))
        step = self.chunk_rows
        for start in range(0, n, step):
            part = {v: x[start : start + step] for v, x in cols.items()}
            m = part[self.response].size
            A = np.empty((m, self.n_candidates + 1), order="F")  # columns contiguous
            self.basis.evaluate(part, out=A[:, :-1])
            A[:, -1] = part[self.response] - self.z_shift
            self._add_rows(A)
            if self.replicate_factors:
                self._add_groups(
                    {v: x[start : start + step] for v, x in extra_cols.items()}, A[:, -1]
                )
        for i, f in enumerate(self.basis.factors):
            self.lo[i] = min(self.lo[i], float(cols[f].min()))
            self.hi[i] = max(self.hi[i], float(cols[f].max()))
        return n

    def update_matrix(self, X_scaled: np.ndarray, z: np.ndarray) -> None:
        """Add rows given directly as the scaled candidate matrix and the response."""
        X_scaled = np.atleast_2d(np.asarray(X_scaled, dtype=float))
        z = np.atleast_1d(np.asarray(z, dtype=float))
        if X_scaled.shape != (z.size, self.n_candidates):
            raise BadInput(f"update_matrix: X must be ({z.size}, {self.n_candidates})")
        if self.z_shift is None:
            self.z_shift = float(np.mean(z))
        self._add_rows(np.column_stack([X_scaled, z - self.z_shift]))

    def _add_rows(self, A: np.ndarray) -> None:
        if self.method == "gram":
            self._acc += A.T @ A
        else:
            stacked = np.vstack([self._acc, A])
            self._acc = np.linalg.qr(stacked, mode="r")[: A.shape[1]]
            if self._acc.shape[0] < A.shape[1]:
                pad = np.zeros((A.shape[1] - self._acc.shape[0], A.shape[1]))
                self._acc = np.vstack([self._acc, pad])
        self.n += A.shape[0]
        self.sum_z += float(A[:, -1].sum())

    def _add_groups(self, cols: Mapping[str, np.ndarray], z: np.ndarray) -> None:
        keys = []
        for i, f in enumerate(self.basis.factors):
            if f in cols:
                s = (cols[f] - self.basis.centre[i]) / self.basis.half_range[i]
                keys.append(np.round(s * 1e6).astype(np.int64))
        for f in self.replicate_factors:
            if f not in self.basis.factors:
                x = cols[f]
                keys.append(np.round(x * 1e6).astype(np.int64))
        K = np.column_stack(keys)
        uniq, inv = np.unique(K, axis=0, return_inverse=True)
        inv = inv.ravel()
        cnt = np.bincount(inv)
        mean = np.bincount(inv, weights=z) / cnt
        m2 = np.bincount(inv, weights=(z - mean[inv]) ** 2)
        for g, key in enumerate(map(tuple, uniq)):
            self._merge_group(key, float(cnt[g]), float(mean[g]), float(m2[g]))

    def _merge_group(self, key: tuple, nb: float, mb: float, m2b: float) -> None:
        """Chan's parallel update of one group's count, mean and M2."""
        if key in self._groups:
            na, ma, m2a = self._groups[key]
            nt = na + nb
            d = mb - ma
            self._groups[key] = [nt, ma + d * nb / nt, m2a + m2b + d * d * na * nb / nt]
        else:
            self._groups[key] = [nb, mb, m2b]

    def shifted(self, z_shift: float) -> SufficientStatistics:
        """This accumulator re-expressed for the response shift ``z_shift`` (in place).

        z - s' = (z - s) + (s - s') * 1: with the constant candidate c, the accumulated
        [X z-s] becomes [X z-s] T, T = I + (s - s') e_c e_z'; G' = T' G T, R' = R T (still
        triangular: only the last column changes). Exact up to rounding.
        """
        if self.z_shift is None or self.n == 0 or z_shift == self.z_shift:
            self.z_shift = float(z_shift)
            return self
        d = float(self.z_shift) - float(z_shift)
        c = _constant_index(self.basis)
        m = self.n_candidates + 1
        T = np.eye(m)
        T[c, -1] = d
        self._acc = T.T @ self._acc @ T if self.method == "gram" else self._acc @ T
        self.sum_z += self.n * d
        self._groups = {k: [g[0], g[1] + d, g[2]] for k, g in self._groups.items()}
        self.z_shift = float(z_shift)
        return self

    def merge(self, other: SufficientStatistics) -> SufficientStatistics:
        """Add another accumulator built on the same basis (parallel chunks). A different
        response shift (each accumulator's default is its first chunk's mean) is converted
        exactly to this one's (:meth:`shifted`)."""
        if other.n == 0:
            return self
        if self._basis is None:  # still empty: take the other's scaling
            self._start(other.basis)
        if other.basis is not self.basis and (
            other.basis.exponents != self.basis.exponents
            or not np.array_equal(other.basis.centre, self.basis.centre)
            or not np.array_equal(other.basis.half_range, self.basis.half_range)
            or other.basis.extra != self.basis.extra
            or not np.array_equal(other.basis.extra_scale, self.basis.extra_scale)
        ):
            raise BadInput(
                "merge: the accumulators use different candidate bases (give the same ranges)"
            )
        if other.method != self.method:
            raise BadInput(f"merge: accumulation methods differ ({self.method}, {other.method})")
        if self.n == 0:
            self.z_shift = other.z_shift
        if other.z_shift != self.z_shift:
            other = copy.deepcopy(other).shifted(self.z_shift)
        if self.method == "gram":
            self._acc += other._acc
        else:
            m = self._acc.shape[1]
            self._acc = np.linalg.qr(np.vstack([self._acc, other._acc]), mode="r")[:m]
        self.n += other.n
        self.sum_z += other.sum_z
        self.lo = np.minimum(self.lo, other.lo)
        self.hi = np.maximum(self.hi, other.hi)
        for key, (nb, mb, m2b) in other._groups.items():
            self._merge_group(key, nb, mb, m2b)
        return self

    # -- derived quantities ---------------------------------------------------------------
    @property
    def gram(self) -> np.ndarray:
        """G = [X z]'[X z] (z shifted by ``z_shift``)."""
        return self._acc.copy() if self.method == "gram" else self._acc.T @ self._acc

    def virtual_data(self) -> np.ndarray:
        """A matrix B with B'B = G: least squares on its columns equals least squares on the data.

        From QR it is R itself; from the Gram matrix, diag(sqrt(w)) V' of G's eigen-
        decomposition (exact also when G is singular, e.g. a factor with fewer levels than
        its order).
        """
        if self.method == "qr":
            return self._acc.copy()
        G = 0.5 * (self._acc + self._acc.T)
        d = np.sqrt(np.clip(np.diag(G), 0.0, None))
        d = np.where(d > 0, d, 1.0)
        w, V = np.linalg.eigh(G / np.outer(d, d))
        w = np.clip(w, 0.0, None)
        return (np.sqrt(w)[:, None] * V.T) * d[None, :]

    def levels(self) -> dict[str, np.ndarray]:
        """Distinct levels (physical units) of each factor among the replicate groups' keys
        (commanded values); empty without replicate factors."""
        if not self._groups:
            return {}
        K = np.array(list(self._groups), dtype=float)
        keyed = [i for i, f in enumerate(self.basis.factors) if f in self.replicate_factors]
        out = {}
        for col, i in enumerate(keyed):  # the group keys: keyed factors first (_add_groups)
            s = np.unique(K[:, col]) / 1e6
            out[self.basis.factors[i]] = self.basis.centre[i] + self.basis.half_range[i] * s
        return out

    def pure_error(self) -> tuple[float, int]:
        """Pure-error sum of squares and degrees of freedom from the accumulated groups."""
        if not self._groups:
            return 0.0, 0
        ss = sum(g[2] for g in self._groups.values())
        dof = int(sum(g[0] for g in self._groups.values()) - len(self._groups))
        return float(ss), dof

    def response_ss(self) -> float:
        """sum (z - zbar)^2 from the statistics."""
        zz = self.gram[-1, -1]
        return float(max(zz - self.sum_z**2 / self.n, 0.0)) if self.n else 0.0

    # -- selection --------------------------------------------------------------------------
    def select(
        self,
        *,
        sigma_max2: float | None = None,
        noise_var: float | None = None,
        noise_dof: int | None = None,
        noise_source: str = "given",
        noise_bound: str = "bonferroni",
        alpha: float = 0.05,
        force: Sequence[str | Term] = ("1",),
        max_terms: int | None = None,
        prune: bool = True,
        refine: bool = True,
        levels: Mapping[str, Sequence[float]] | None = None,
    ) -> Selection:
        """MOF selection with PSE stopping from the accumulated statistics.

        Noise for the bound, in order of preference: ``sigma_max2`` given; ``noise_var``
        given (e.g. pure error computed from the data); pure error of the accumulated
        replicate groups; the residual variance of the full candidate model (when it leaves
        at least 10 degrees of freedom); else Morelli's response-variance bound.
        ``levels``: distinct levels per factor (default: those of the replicate groups, when
        accumulated) restricting the candidates (:meth:`CandidateBasis.supported`).
        """
        return select_terms(
            self,
            levels=levels,
            sigma_max2=sigma_max2,
            noise_var=noise_var,
            noise_dof=noise_dof,
            noise_source=noise_source,
            noise_bound=noise_bound,
            alpha=alpha,
            force=force,
            max_terms=max_terms,
            prune=prune,
            refine=refine,
        )

    def fit(self, **select_options: Any):
        """A :class:`~tunnelsid.model.Model` from the statistics alone (no PRESS or residuals).

        Coefficients and covariance s^2 (X'X)^-1 (Eq. 23) of the selected physical terms;
        ``info['from_sufficient_statistics'] = True``. With the data at hand prefer
        :func:`tunnelsid.model.fit_mof`, which refits through ``fit_terms``.
        """
        from .linear import Model

        sel = self.select(**select_options)
        n, p = self.n, len(sel.terms)
        dof = n - p
        s2 = sel.rss / dof if dof > 0 else float("nan")
        cov = sel.covariance * (s2 if np.isfinite(s2) else 0.0)
        tss = self.response_ss()
        r2 = 1.0 - sel.rss / tss if tss > 0 else 1.0
        r2_adj = 1.0 - (1.0 - r2) * (n - 1) / dof if dof > 0 else float("nan")
        ss_pe, df_pe = self.pure_error()
        sigma_pe = float(np.sqrt(ss_pe / df_pe)) if df_pe > 0 and ss_pe > 0 else None
        lof = None
        if sigma_pe is not None and dof - df_pe > 0:
            ss_lof = max(sel.rss - ss_pe, 0.0)
            F = (ss_lof / (dof - df_pe)) / (ss_pe / df_pe)
            lof = {
                "F": float(F),
                "p": float(stats.f.sf(F, dof - df_pe, df_pe)),
                "df_lof": int(dof - df_pe),
                "df_pe": int(df_pe),
                "ss_lof": float(ss_lof),
                "ss_pe": float(ss_pe),
            }
        ranges = {
            f: [float(a), float(b)]
            for f, a, b in zip(self.basis.factors, self.lo, self.hi, strict=True)
            if any(f in t.variables for t in sel.terms)
        }
        return Model(
            response=self.response,
            terms=sel.terms,
            coefficients=sel.coefficients,
            covariance=cov,
            n_points=n,
            rms_fit=float(np.sqrt(sel.rss / n)),
            pse=sel.pse,
            r2=float(r2),
            r2_adj=float(r2_adj),
            sigma=float(np.sqrt(s2)) if np.isfinite(s2) else 0.0,
            noise_sigma=sigma_pe,
            press=None,
            lack_of_fit=lof,
            ranges=ranges,
            info={
                "method": "MOF",
                "from_sufficient_statistics": True,
                "accumulation": self.method,
                "sigma_max2": sel.bound.sigma_max2,
                "sigma_max2_source": sel.bound.source,
                "candidates": self.basis.to_json(),
                "selection": sel.info(),
            },
        )


# -- the selection engine (pure functions on virtual data) ------------------------------------
def forward_path(
    B: np.ndarray,
    forced: Sequence[int],
    max_terms: int,
    tol: float = COLLINEAR_TOL,
) -> tuple[list[int], list[float], list[float]]:
    """Greedy forward selection of orthogonal functions on virtual data ``B = [X z]``.

    Candidates are orthogonalised against those chosen by modified Gram-Schmidt, applied twice
    per step ("twice is enough": stays orthogonal to working precision). The candidate with the
    largest error reduction (z.p_k)^2 / (p_k.p_k) enters next; one whose relative residual
    |p_k|/|x_k| is below ``tol`` is a combination of those chosen and never enters.
    Returns the order of entry, the rss after each entry and each entry's error reduction.
    """
    X = B[:, :-1].astype(float, copy=True)
    z = B[:, -1].astype(float, copy=True)
    norms = np.linalg.norm(X, axis=0)
    alive = norms > 0
    W = np.divide(X, np.where(alive, norms, 1.0)[None, :])
    order: list[int] = []
    rss: list[float] = []
    err: list[float] = []

    def enter(k: int) -> float:
        nonlocal z
        q = W[:, k] / np.linalg.norm(W[:, k])
        gain = float((q @ z) ** 2)
        for _ in range(2):
            W[:] -= np.outer(q, q @ W)
            z = z - q * (q @ z)
        alive[k] = False
        order.append(k)
        rss.append(float(z @ z))
        err.append(gain)
        return gain

    for k in forced:
        if not alive[k] or np.linalg.norm(W[:, k]) < tol:
            raise BadInput(f"forced candidate {k} is zero or collinear over the data")
        enter(k)
    while len(order) < max_terms:
        d2 = np.einsum("ij,ij->j", W, W)
        ok = alive & (d2 > tol * tol)
        if not ok.any():
            break
        c = W.T @ z
        gain = np.where(ok, c * c / np.where(ok, d2, 1.0), -1.0)
        enter(_first_best(gain))
    return order, rss, err


def _first_best(gain: np.ndarray, rel: float = 1e-9) -> int:
    """Index of the largest gain; among gains equal to it within ``rel`` (candidates that are
    the same function over these data, e.g. s^3 = s at three levels) the first, i.e. the
    lowest-order candidate."""
    top = float(np.max(gain))
    return int(np.flatnonzero(gain >= top - rel * abs(top))[0])


def subset_fit(
    B: np.ndarray, cols: Sequence[int], z: np.ndarray
) -> tuple[np.ndarray, np.ndarray, float]:
    """Least squares of z on columns ``cols`` of virtual data B (column-equilibrated QR).

    Returns coefficients, the unscaled covariance (X'X)^-1 and the rss.
    """
    X = B[:, list(cols)]
    scale = np.linalg.norm(X, axis=0)
    scale = np.where(scale > 0, scale, 1.0)
    Q, R = np.linalg.qr(X / scale)
    if R.shape[0] < R.shape[1] or np.min(np.abs(np.diag(R)), initial=1.0) < COLLINEAR_TOL**2:
        # a rank-deficient subset (a physical expansion the data cannot separate): minimum-
        # norm solution; the pruning removes such terms first (their rise in rss is ~0)
        Xs = X / scale
        theta_s, *_ = np.linalg.lstsq(Xs, z, rcond=None)
        e = z - Xs @ theta_s
        return theta_s / scale, np.linalg.pinv(Xs.T @ Xs) / np.outer(scale, scale), float(e @ e)
    qz = Q.T @ z
    theta = np.linalg.solve(R, qz) / scale
    Rinv = np.linalg.solve(R, np.eye(R.shape[0]))
    cov = (Rinv @ Rinv.T) / np.outer(scale, scale)
    rss = float(max(z @ z - qz @ qz, 0.0))
    return theta, cov, rss


def backward_prune(
    B: np.ndarray,
    cols: list[int],
    z: np.ndarray,
    keep: set[int],
    threshold: float,
) -> tuple[list[int], list[int]]:
    """Remove, one at a time with a refit, the term whose removal raises rss least, while that
    rise is below ``threshold`` (= 2 sigma_max^2, i.e. while PSE falls). Returns kept, removed.
    """
    cols = list(cols)
    removed: list[int] = []
    while True:
        free = [i for i, c in enumerate(cols) if c not in keep]
        if not free:
            break
        theta, cov, _ = subset_fit(B, cols, z)
        diag = np.diag(cov)
        rise = np.array([theta[i] ** 2 / diag[i] if diag[i] > 0 else np.inf for i in free])
        i = int(np.argmin(rise))
        if rise[i] >= threshold:
            break
        removed.append(cols.pop(free[i]))
    return cols, removed


def refine_physical(
    B: np.ndarray,
    cols: list[int],
    z: np.ndarray,
    keep: set[int],
    threshold: float,
    allowed: Sequence[int],
    tol: float = COLLINEAR_TOL,
    max_moves: int = 200,
    max_terms: int | None = None,
) -> tuple[list[int], list[dict[str, Any]]]:
    """Local search on PSE = rss/N + threshold p/N over physical terms, from ``cols``.

    Moves, each taken only if it lowers PSE: add the candidate of largest error reduction
    (if > ``threshold`` = 2 sigma_max^2), remove the term of smallest rise (if < threshold),
    swap one term for one candidate when that lowers rss at the same size. PSE falls strictly
    with every move, so the search ends. Returns the terms and the moves made.
    """
    X = B[:, :-1]
    norms = np.linalg.norm(X, axis=0)
    cols = list(cols)
    moves: list[dict[str, Any]] = []

    def residuals(model: list[int]) -> tuple[np.ndarray, np.ndarray, float]:
        if model:
            Xm = X[:, model] / np.where(norms[model] > 0, norms[model], 1.0)
            Q, _ = np.linalg.qr(Xm)
            W = X[:, allowed] - Q @ (Q.T @ X[:, allowed])
            W -= Q @ (Q.T @ W)  # twice: candidates nearly in the span stay exact
            r = z - Q @ (Q.T @ z)
        else:
            W, r = X[:, allowed].copy(), z.copy()
        return W, r, float(r @ r)

    def best_addition(model: list[int]) -> tuple[int | None, float, float]:
        W, r, rss = residuals(model)
        d2 = np.einsum("ij,ij->j", W, W)
        ok = (d2 > (tol * norms[allowed]) ** 2) & (norms[allowed] > 0)
        ok &= ~np.isin(allowed, model)
        if not ok.any():
            return None, 0.0, rss
        c = W.T @ r
        gain = np.where(ok, c * c / np.where(ok, d2, 1.0), -1.0)
        k = _first_best(gain)
        return int(allowed[k]), float(gain[k]), rss

    for _ in range(max_moves):
        j, gain, rss = best_addition(cols)
        room = max_terms is None or len(cols) < max_terms
        if j is not None and gain > threshold and room:
            cols.append(j)
            moves.append({"add": j, "rss_change": -gain})
            continue
        free = [i for i, c in enumerate(cols) if c not in keep]
        if free:
            theta, cov, _ = subset_fit(B, cols, z)
            diag = np.diag(cov)
            rise = np.array([theta[i] ** 2 / diag[i] if diag[i] > 0 else np.inf for i in free])
            i = int(np.argmin(rise))
            if rise[i] < threshold:
                moves.append({"remove": cols[free[i]], "rss_change": float(rise[i])})
                cols.pop(free[i])
                continue
        best = None
        for i in free:
            rest = cols[:i] + cols[i + 1 :]
            k, g, rss_rest = best_addition(rest)
            if k is not None and k != cols[i] and rss_rest - g < rss * (1 - 1e-9):
                if best is None or rss_rest - g < best[2]:
                    best = (i, k, rss_rest - g)
        if best is None:
            break
        i, k, new_rss = best
        moves.append({"swap": cols[i], "for": k, "rss_change": new_rss - rss})
        cols[i] = k
    return cols, moves


def select_terms(
    ss: SufficientStatistics,
    *,
    sigma_max2: float | None = None,
    noise_var: float | None = None,
    noise_dof: int | None = None,
    noise_source: str = "given",
    noise_bound: str = "bonferroni",
    alpha: float = 0.05,
    force: Sequence[str | Term] = ("1",),
    max_terms: int | None = None,
    prune: bool = True,
    refine: bool = True,
    levels: Mapping[str, Sequence[float]] | None = None,
) -> Selection:
    """MOF: greedy orthogonal-function selection in scaled factors, PSE stop at the global
    minimum of the path, exact expansion to physical monomials, PSE pruning with refit, then
    (``refine``) a PSE local search over all physical monomials from that model and from the
    greedy path over the physical monomials; the lower PSE wins (``search_start``).

    Only candidates the factors' distinct ``levels`` support take part
    (:meth:`CandidateBasis.supported`; default the levels of the replicate groups); the
    candidates left out are listed in ``unsupported``, and candidates the design cannot tell
    apart from a chosen term (:func:`alias_groups`) in ``aliases``."""
    basis = ss.basis
    n = ss.n
    M = basis.n_candidates
    if n < 2:
        raise BadInput(f"{n} points: MOF selection needs at least 2")
    physical = basis.terms
    index = {t: j for j, t in enumerate(physical)}
    forced = []
    for t in parse_terms(list(force)) if force else []:
        if t not in index:
            raise BadInput(f"forced term {str(t)!r} is not a candidate")
        forced.append(index[t])
    B = ss.virtual_data()
    lv = ss.levels() if levels is None else dict(levels)
    supported = basis.supported(lv) if lv else np.ones(M, dtype=bool)
    supported[forced] = True
    B[:, :-1][:, ~supported] = 0.0  # an unsupported candidate never enters
    allowed = [j for j in range(M) if supported[j]]
    const_forced = any(physical[j].is_constant for j in forced)
    if not const_forced and ss.z_shift:
        # without the constant in the model the shift must come back before selection
        B[:, -1] = B[:, -1] + ss.z_shift * B[:, _constant_index(basis)]
    z = B[:, -1]
    limit = min(M, n - 1) if max_terms is None else min(int(max_terms), M, n - 1)
    if limit < len(forced):
        raise BadInput(f"{n} points cannot fit the {len(forced)} forced terms")

    # noise estimate for the bound
    tss = ss.response_ss()
    if sigma_max2 is not None:
        if not np.isfinite(sigma_max2) or sigma_max2 < 0:
            raise BadInput(f"sigma_max2 {sigma_max2}: must be a non-negative number")
        bound = NoiseBound(float(sigma_max2), "given", "given")
    else:
        if noise_var is None:
            ss_pe, df_pe = ss.pure_error()
            if df_pe > 0 and ss_pe > 0:
                noise_var, noise_dof, noise_source = ss_pe / df_pe, df_pe, "replicates"
        if noise_var is None or noise_var <= 0:
            full = forward_path(B, forced, min(M, n - 1))
            rank = len(full[0])
            dof_full = n - rank
            if dof_full >= 10 and full[1][-1] > 0:
                noise_var, noise_dof = full[1][-1] / dof_full, dof_full
                noise_source = "full-model residual"
            else:
                noise_var, noise_dof = None, None
        bound = noise_bound_for(
            noise_var,
            noise_dof,
            noise_source,
            noise_bound,
            alpha,
            max(len(allowed) - len(forced), 1),
            tss,
            n,
        )
        if bound.source == "response variance":
            limit = min(limit, max(n // 2, len(forced)))

    order, rss, err = forward_path(B, forced, limit)
    p_count = np.arange(1, len(order) + 1)
    pse = np.asarray(rss) / n + 2.0 * bound.sigma_max2 * p_count / n
    first = len(forced) - 1 if forced else 0
    k_best = first + int(np.argmin(pse[first:]))
    chosen = order[: k_best + 1]
    path = [
        {
            "function": basis.scaled_label(j),
            "error_reduction": err[i] / n,
            "rms_fit": float(np.sqrt(rss[i] / n)),
            "pse": float(pse[i]),
        }
        for i, j in enumerate(order[: min(len(order), k_best + 1 + 10)])
    ]

    # exact map to physical monomials: s^a = sum_b T[b, a] x^b, so the orthogonal-function
    # model sum_a theta_a s^a is sum_b (T theta)_b x^b over the expansion's terms
    P = basis.physical_in_scaled()
    T = basis.scaled_in_physical()
    closure = sorted({b for j in chosen for b in np.flatnonzero(T[:, j])})
    theta_s, _, _ = subset_fit(B, chosen, z)
    expanded = T[np.ix_(closure, chosen)] @ theta_s
    if const_forced:
        expanded[closure.index(_constant_index(basis))] += ss.z_shift or 0.0
    Bp = B[:, :-1] @ P  # virtual data of the physical monomials
    Bp[:, ~supported] = 0.0
    keep = set(forced)
    moves: list[dict[str, Any]] = []
    start = "orthogonal functions"
    threshold = 2.0 * bound.sigma_max2
    if prune:
        kept, removed = backward_prune(Bp, closure, z, keep, threshold)
        if refine:
            Bz = np.column_stack([Bp, z])
            every = allowed
            kept, moves = refine_physical(Bz, kept, z, keep, threshold, every, max_terms=limit)
            # a second start: the greedy path over the physical monomials themselves
            p_order, p_rss, _ = forward_path(Bz, forced, limit)
            p_pse = np.asarray(p_rss) + threshold * np.arange(1, len(p_order) + 1)
            p_best = first + int(np.argmin(p_pse[first:]))
            alt, alt_moves = refine_physical(
                Bz, p_order[: p_best + 1], z, keep, threshold, every, max_terms=limit
            )

            def score(cols: list[int]) -> tuple[float, int]:
                return subset_fit(Bp, cols, z)[2] + threshold * len(cols), len(cols)

            if score(alt) < score(kept) and (
                score(kept)[0] - score(alt)[0] > 1e-9 * max(score(kept)[0], 1e-300)
            ):
                kept, moves, start = alt, alt_moves, "physical monomials"
    else:
        kept, removed = closure, []
    kept = sorted(kept)
    theta, cov, rss_final = subset_fit(Bp, kept, z)
    terms = [physical[j] for j in kept]
    if const_forced:  # the response was shifted: the shift goes into the constant
        theta[[i for i, t in enumerate(terms) if t.is_constant][0]] += ss.z_shift or 0.0
    aliases = alias_groups(B, kept, allowed, basis)
    return Selection(
        aliases=aliases,
        unsupported=[str(physical[j]) for j in range(M) if not supported[j]],
        levels={f: int(np.unique(v).size) for f, v in lv.items()},
        terms=terms,
        coefficients=theta,
        covariance=cov,
        rss=rss_final,
        n_points=n,
        bound=bound,
        path=path,
        n_scaled=len(chosen),
        scaled_terms=[basis.scaled_label(j) for j in chosen],
        expanded_terms=[physical[j] for j in closure],
        expanded_coefficients=expanded,
        refinement=[
            {
                k: (str(physical[v]) if k in ("add", "remove", "swap", "for") else float(v))
                for k, v in mv.items()
            }
            for mv in moves
        ],
        pruned=[str(physical[j]) for j in removed],
        pse=float(rss_final / n + 2.0 * bound.sigma_max2 * len(kept) / n),
        start=start,
    )


def alias_groups(
    B: np.ndarray,
    kept: Sequence[int],
    allowed: Sequence[int],
    basis: CandidateBasis,
    limit: float = ALIAS_CORRELATION,
) -> list[dict[str, Any]]:
    """Candidates the design cannot tell apart from a chosen term, given the rest of the model.

    For each chosen term i (not the constant) the candidates j outside the model whose parts
    orthogonal to the other chosen terms correlate with i's part at |r| >= ``limit``: either
    would fit the same; the selection kept i (the larger error reduction or, at a tie, the
    lower order) and reports j instead of choosing between them silently. Computed on the
    virtual data ``B`` of the scaled candidates (B'B = G), so O(M^2 p^2) without the data.
    """
    X = B[:, :-1]
    out: list[dict[str, Any]] = []
    others = [j for j in allowed if j not in set(kept)]
    if not others:
        return out
    for i in kept:
        if basis.physical_term(i).is_constant:
            continue
        rest = [k for k in kept if k != i]
        cols = [i, *others]
        R = X[:, cols].copy()
        if rest:
            Q, _ = np.linalg.qr(X[:, rest])
            for _ in range(2):
                R -= Q @ (Q.T @ R)
        norm = np.linalg.norm(R, axis=0)
        scale = np.linalg.norm(X[:, cols], axis=0)
        if norm[0] <= COLLINEAR_TOL * max(scale[0], 1e-300):
            continue
        live = norm[1:] > COLLINEAR_TOL * np.where(scale[1:] > 0, scale[1:], 1.0)
        r = np.zeros(len(others))
        r[live] = (R[:, 1:][:, live].T @ R[:, 0]) / (norm[1:][live] * norm[0])
        hits = np.flatnonzero(np.abs(r) >= limit)
        if hits.size:
            hits = hits[np.argsort(-np.abs(r[hits]))]
            out.append(
                {
                    "term": str(basis.physical_term(i)),
                    "aliases": [str(basis.physical_term(others[h])) for h in hits],
                    "correlation": [float(r[h]) for h in hits],
                }
            )
    return out


def _constant_index(basis: CandidateBasis) -> int:
    zero = (0,) * len(basis.factors)
    if zero not in basis.exponents:
        raise BadInput("the candidates have no constant")
    return basis.exponents.index(zero)


def noise_bound_for(
    noise_var: float | None,
    noise_dof: int | None,
    source: str,
    rule: str,
    alpha: float,
    n_tests: int,
    tss: float,
    n: int,
) -> NoiseBound:
    """:func:`noise_bound` with the response sum of squares as the no-estimate fallback."""
    return noise_bound(
        noise_var,
        noise_dof,
        source,
        rule=rule,
        alpha=alpha,
        n_tests=n_tests,
        response_ss=tss,
        n_points=n,
    )
