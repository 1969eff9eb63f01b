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

The candidates are :class:`~tunnelsid.model.candidates.CandidateBasis`; the selection
engine (noise bound, path, pruning, local search) is :mod:`tunnelsid.model.selection`.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from ..errors import BadInput
from ..terms import Term, column_getter, parse_terms
from .candidates import CandidateBasis
from .selection import Selection, bound_noise, select_terms

__all__ = ["CHUNK_ROWS", "CandidateBasis", "Selection", "SufficientStatistics"]

#: Rows evaluated at once when accumulating (bounds the working memory to CHUNK_ROWS x
#: candidates doubles).
CHUNK_ROWS = 32768


class SufficientStatistics:
    """Cross-products of the candidate regressors and the response, accumulated chunk by chunk.

    ``method="gram"`` accumulates G = [X z]'[X z] with one BLAS matrix product per chunk (fast);
    ``method="qr"`` keeps the triangular R of [X z] updated by a QR of [R; chunk] (Householder,
    never squares the condition number; for high orders). Both give the same selection.
    The response is shifted by a fixed ``z_shift`` (the first chunk's mean) so that a large
    mean does not cancel the residual. Replicate groups are not its business: the noise
    (pure error by the one rule of :mod:`tunnelsid.replicates`, e.g. a streamed
    :class:`~tunnelsid.replicates.SettingCells`) is given to :meth:`select` / :meth:`fit`.
    """

    def __init__(
        self,
        basis: CandidateBasis | None,
        response: str,
        *,
        method: str = "gram",
        z_shift: float | None = None,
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
        self.chunk_rows = int(chunk_rows)
        self._acc: np.ndarray | None = None
        self.n = 0
        self.sum_z = 0.0  # of z - z_shift
        self.lo: np.ndarray | None = None
        self.hi: np.ndarray | None = None
        if basis is not None:
            self._start(basis)

    def _start(self, basis: CandidateBasis) -> None:
        self._basis = basis
        m = basis.n_candidates + 1
        self._acc = np.zeros((m, m))
        self.lo = np.full(len(basis.factors), np.inf)
        self.hi = np.full(len(basis.factors), -np.inf)

    def fresh(self) -> SufficientStatistics:
        """An empty accumulator on the same candidates (the basis object shared, with its
        compiled terms), method, response shift and slice length."""
        if self._basis is None:
            return copy.deepcopy(self)
        return SufficientStatistics(
            self._basis,
            self.response,
            method=self.method,
            z_shift=self.z_shift,
            chunk_rows=self.chunk_rows,
        )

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
        # one block for every slice (columns contiguous): a fresh 33 MB block per slice is
        # fresh pages per slice where the allocator returns freed memory at once (dask's
        # workers run with MALLOC_TRIM_THRESHOLD_=65536)
        block = np.empty((min(step, n), self.n_candidates + 1), order="F")
        for start in range(0, n, step):
            part = {v: x[start : start + step] for v, x in cols.items()}
            m = part[self.response].size
            A = block[:m]
            self.basis.evaluate(part, out=A[:, :-1])
            A[:, -1] = part[self.response] - self.z_shift
            self._add_rows(A)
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
        c = self.basis.constant_index()
        m = self.n_candidates + 1
        T = np.eye(m)
        T[c, -1] = d
        self._acc = T.T @ self._acc @ T if self.method == "gram" else self._acc @ T
        self.sum_z += self.n * d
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

    def response_ss(self) -> float:
        """sum (z - zbar)^2 from the statistics."""
        zz = self.gram[-1, -1]
        return float(max(zz - self.sum_z**2 / self.n, 0.0)) if self.n else 0.0

    # -- selection --------------------------------------------------------------------------
    def select(self, **options: Any) -> Selection:
        """MOF selection with PSE stopping from the accumulated statistics: the options of
        :func:`tunnelsid.model.selection.select_terms` (the bound's noise, in order of
        preference: ``sigma_max2``; ``noise_var``, the replicates' pure error; the residual
        variance of the full candidate model with at least 10 degrees of freedom; Morelli's
        response-variance bound; ``levels`` restricting the candidates)."""
        return select_terms(self, **options)

    def fit(self, *, pure_error: tuple[float, int] | None = None, **select_options: Any):
        """A :class:`~tunnelsid.model.Model` from the statistics alone (no PRESS or residuals).

        Coefficients and covariance s^2 (X'X)^-1 (Eq. 23) of the selected physical terms,
        the statistics of :func:`tunnelsid.model.linear.summary_statistics`;
        ``pure_error`` (SS_pe, df_pe) of the replicate groups, when known, gives the noise
        for the bound, ``noise_sigma`` and the lack-of-fit test;
        ``info['from_sufficient_statistics'] = True``. With the data at hand prefer
        :func:`tunnelsid.model.fit_mof`, which refits through ``fit_terms``.
        """
        from .linear import Model, summary_statistics

        ss_pe, df_pe = pure_error or (0.0, 0)
        if "noise_var" not in select_options:
            select_options = {**bound_noise(None, (ss_pe, df_pe)), **select_options}
        sel = self.select(**select_options)
        n = self.n
        mean = (self.z_shift or 0.0) + self.sum_z / n
        has_const = any(t.is_constant for t in sel.terms)
        tss = self.response_ss() + (0.0 if has_const else n * mean**2)
        fields, noise_info = summary_statistics(
            sel.terms,
            sel.rss,
            n,
            tss,
            sel.covariance,
            (ss_pe, df_pe),
            sigma_max2=sel.bound.sigma_max2,
        )
        ranges = {
            f: [float(a), float(b)]
            for f, a, b in zip(self.basis.factors, self.lo, self.hi, strict=True)
            if any(f in t.variables for t in sel.terms)
        }
        return Model(
            response=self.response,
            terms=sel.terms,
            coefficients=sel.coefficients,
            **fields,
            press=None,
            ranges=ranges,
            info={
                "method": "MOF",
                "from_sufficient_statistics": True,
                "accumulation": self.method,
                **noise_info,
                "sigma_max2_source": sel.bound.source,
                "candidates": self.basis.to_json(),
                "selection": sel.info(),
            },
        )
