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
from scipy import stats

from ..errors import BadInput
from ..terms import Term, column_getter, parse_terms
from .candidates import CandidateBasis
from .selection import Selection, select_terms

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
        c = self.basis.constant_index()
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
