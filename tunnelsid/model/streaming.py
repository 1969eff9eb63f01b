"""Fits of point tables larger than memory, streamed chunk by chunk (in process or on dask).

:func:`fit_streamed` is :func:`~tunnelsid.model.fit_mof` / :func:`~tunnelsid.model.fit_terms`
for a :class:`~tunnelsid.chunked.ChunkedTable`; it never holds more than one chunk's rows
(and never the N x p regressor matrix). Passes over the data, each a map over the chunks and
an exact, ordered merge of small partial results:

1. **scan**: usable rows, ranges of the columns, the response's sum, the extra candidates'
   mean squares, distinct values of the variables that may define replicate groups
   (:func:`tunnelsid.data.design_factor_rule`), which grouping columns are integer-valued,
   the readback spreads' distinct values (their exact median), whether ``time`` /
   ``run_order`` increase along the stream;
2. **statistics**: the candidates' Gram matrix (:class:`SufficientStatistics`) for MOF, or
   R of the QR of [X y] on explicit terms, and the replicate cells
   (:class:`tunnelsid.replicates.SettingCells`: the one rule of
   :func:`tunnelsid.data.replicate_groups`, cells of one tolerance hashed chunk by chunk,
   touching cells linked once at the end) with the count, mean and cross products of the
   response and the covariates; the terms are selected (MOF) and the coefficients solved
   from these alone;
3. **rows**: residuals, leverage h = x'(X'X)^-1 x, PRESS, externally studentised residuals
   (outliers), X'X of the terms, the residual autocovariance r_0..r_Lmax and the lag products
   C_k = sum x_i x_{i+k}' for k <= :data:`PROBE_LAGS` across chunk seams (every chunk:
   residuals rarely look white in every chunk when the whole data's do not); the replicate
   cells again only when
   the selected model's covariate terms differ from the candidates' (pure error of the
   response less the covariate terms);
4. only when the window takes more than :data:`PROBE_LAGS` lags: C_k up to the lag Eq. 25
   keeps.

The model carries the same terms, coefficients and statistics as the in-memory fit to
rounding (``tests/test_model_streaming.py``), plus ``info['streamed']``. Differences, by
design: the acquisition order is the stream's order (the in-memory fit sorts by ``time``;
the same when ``time`` increases along the stream, otherwise recorded in
``info['residual_correlation']['order']``); a column other than the model's factors counts
as a replicate-defining factor only if it has fewer than :data:`DISTINCT_CAP` distinct
values; replicate groups beyond :data:`GROUP_CAP` distinct settings are not tracked (no
pure error, recorded in ``info['streamed']['replicates']``).

``client``: a ``distributed.Client``; each chunk's partial result is computed on the
workers (which must see the files) and merged here in chunk order, so the result does not
depend on the number of workers or the order tasks finish.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy import stats

from .. import data as tsdata
from ..chunked import ChunkedTable
from ..errors import BadInput
from ..replicates import CellParts, SettingCells, setting_cells, setting_tolerance
from ..terms import CompiledTerms, Term, design_matrix, parse_terms, term_variables
from . import stats as mstats
from .bounds import loo_moments, model_error
from .candidates import CandidateBasis
from .linear import (
    Model,
    _tolerance_json,
    check_rank,
    check_terms,
    summary_statistics,
)
from .mof import MofOptions
from .sufficient import CHUNK_ROWS, SufficientStatistics

#: Lag products C_k accumulated in the rows pass; more lags need one more pass. The window
#: (:func:`tunnelsid.model.stats.parzen_window`) takes 5 x (the last lag before the white-noise
#: band) lags, or all of them: 0, 5, 10, ... or the cap, so a sixth to ninth lag would only
#: serve caps of 6 to 9 (fewer than 40 rows).
PROBE_LAGS = 5
#: Residual autocovariance lags a streamed fit accumulates (the in-memory rule's cap is N/4;
#: a window reaching further is capped here and says so in ``residual_correlation``).
STREAM_LAGS = 2048
#: A column with more distinct values than this is not taken for a replicate factor.
DISTINCT_CAP = 1 << 20
#: At most this many replicate groups (distinct settings) are tracked.
GROUP_CAP = 1 << 20
#: Distinct levels of a factor tracked (more support every candidate power and hinge).
LEVELS_CAP = 1 << 16
#: At most this many confirmation points (held-out rows, kept in memory) in a streamed fit.
CONFIRMATION_CAP = 100_000
#: Outlier candidates are kept from this fraction of the least |u| / s a flagged point can
#: have (a margin for the selection's rss against the final one) and re-tested with the
#: final rss: how many are kept falls with N instead of growing with it.
CANDIDATE_FRACTION = 0.9


# -- small mergeable partial results ---------------------------------------------------------
@dataclass
class Scan:
    """Pass 1: what the data holds before anything is fitted."""

    held_out: int = 0
    held_rows: dict[str, np.ndarray] = field(default_factory=dict)  # confirmation points
    lo: dict[str, float] = field(default_factory=dict)
    hi: dict[str, float] = field(default_factory=dict)
    sum_z: float = 0.0
    extra_ss: np.ndarray | None = None
    distinct: dict[str, np.ndarray | None] = field(default_factory=dict)
    order: dict[str, list] = field(default_factory=dict)  # col -> [first, last, increasing, finite]
    ok_per_chunk: list[int] = field(default_factory=list)
    rows_per_chunk: list[int] = field(default_factory=list)  # every row read
    integer: dict[str, bool] = field(default_factory=dict)  # every finite value an integer
    spreads: dict[str, tuple | None] = field(default_factory=dict)  # <f>_std: (values, counts)

    def merge(self, other: Scan) -> Scan:
        self.held_out += other.held_out
        if other.held_rows:
            if self.held_out > CONFIRMATION_CAP:
                raise BadInput(
                    f"more than {CONFIRMATION_CAP} confirmation points: hold fewer out of a"
                    " streamed fit (their statistics are computed in memory)"
                )
            self.held_rows = {
                c: np.concatenate([self.held_rows.get(c, np.zeros(0)), v])
                for c, v in other.held_rows.items()
            }
        for c, v in other.lo.items():
            self.lo[c] = min(self.lo.get(c, np.inf), v)
            self.hi[c] = max(self.hi.get(c, -np.inf), other.hi[c])
        self.sum_z += other.sum_z
        if other.extra_ss is not None:
            self.extra_ss = (
                other.extra_ss if self.extra_ss is None else self.extra_ss + other.extra_ss
            )
        for c, d in other.distinct.items():
            mine = self.distinct.get(c, np.zeros(0))
            if mine is None or d is None:
                self.distinct[c] = None
            else:
                u = np.union1d(mine, d)
                self.distinct[c] = None if u.size > DISTINCT_CAP else u
        for c, (first, last, inc, fin) in other.order.items():
            if c not in self.order:
                self.order[c] = [first, last, inc, fin]
                continue
            a = self.order[c]
            if a[1] is not None and first is not None:
                inc = inc and first >= a[1]
            a[1] = last if last is not None else a[1]
            a[0] = a[0] if a[0] is not None else first
            a[2] = a[2] and inc
            a[3] = a[3] and fin
        self.ok_per_chunk += other.ok_per_chunk
        self.rows_per_chunk += other.rows_per_chunk
        for c, v in other.integer.items():
            self.integer[c] = self.integer.get(c, True) and v
        for c, d in other.spreads.items():
            mine = self.spreads.get(c, (np.zeros(0), np.zeros(0)))
            if mine is None or d is None:
                self.spreads[c] = None
                continue
            u, inv = np.unique(np.concatenate([mine[0], d[0]]), return_inverse=True)
            counts = np.bincount(inv.ravel(), weights=np.concatenate([mine[1], d[1]]))
            self.spreads[c] = None if u.size > DISTINCT_CAP else (u, counts)
        return self

    @property
    def n_ok(self) -> int:
        """The rows fitted."""
        return sum(self.ok_per_chunk)

    @property
    def n_rows(self) -> int:
        """The rows read, less the confirmation points."""
        return sum(self.rows_per_chunk) - self.held_out

    def median(self, column: str) -> float | None:
        """The median of a spread column over the fitted rows (exact: from its distinct
        values and their counts), None when it has no finite value."""
        d = self.spreads.get(column)
        if d is None:
            raise BadInput(
                f"column {column!r} has more than {DISTINCT_CAP} distinct values: a streamed"
                " fit cannot take its median for the replicate tolerance (give"
                " replicate_tolerance / --replicate-tolerance)"
            )
        values, counts = d
        total = counts.sum()
        if not total:
            return None
        cum = np.cumsum(counts)
        lo = values[np.searchsorted(cum, (total - 1) // 2 + 1)]
        hi = values[np.searchsorted(cum, total // 2 + 1)]
        return float(0.5 * (lo + hi))


@dataclass
class RowStats:
    """Pass 3 (and 4): the statistics that need every row, mergeable in chunk order."""

    p: int
    max_lag: int
    x_lags: int
    n: int = 0
    rss: float = 0.0
    tss: float = 0.0
    press: float = 0.0
    inflation: float = 0.0  # sum_i 1 / (1 - h_i) (bounds.model_error)
    loo_moments: np.ndarray = field(default_factory=lambda: np.zeros(3))  # bounds.loo_moments
    exact: bool = False
    max_h: float = -np.inf
    xtx: np.ndarray | None = None
    auto: np.ndarray | None = None  # sum_i e_i e_{i+k}, k = 0..max_lag
    lagged: np.ndarray | None = None  # (x_lags, p, p): sum_i x_i x_{i+k}'
    head_e: np.ndarray = field(default_factory=lambda: np.zeros(0))
    tail_e: np.ndarray = field(default_factory=lambda: np.zeros(0))
    head_x: np.ndarray | None = None
    tail_x: np.ndarray | None = None
    candidates: list[tuple[int, float, float]] = field(default_factory=list)  # (i, u, e)
    groups: CellParts | None = None

    def merge(self, b: RowStats) -> RowStats:
        """``self`` followed by ``b`` in acquisition order (lag products across the seam)."""
        if b.n == 0:
            return self
        if self.n == 0:
            return b
        L, K = self.max_lag, self.x_lags
        # pairs i in the tail of self, i + k in the head of b: the lag products of the two
        # together less those within each
        t, h = self.tail_e, b.head_e
        seam = mstats.lag_products(np.concatenate([t, h]), L)
        seam -= mstats.lag_products(t, L) + mstats.lag_products(h, L)
        seam[0] = 0.0
        auto = self.auto + b.auto + seam
        out = RowStats(self.p, L, K)
        out.n = self.n + b.n
        out.rss, out.tss, out.press = self.rss + b.rss, self.tss + b.tss, self.press + b.press
        out.inflation = self.inflation + b.inflation
        out.loo_moments = self.loo_moments + b.loo_moments
        out.exact = self.exact or b.exact
        out.max_h = max(self.max_h, b.max_h)
        out.xtx = self.xtx + b.xtx
        out.auto = auto
        if K:
            lagged = self.lagged + b.lagged
            W = np.concatenate([self.tail_x, b.head_x])
            a = self.tail_x.shape[0]
            for k in range(1, K + 1):
                lo = max(a - k, 0)
                hi = min(a, W.shape[0] - k)
                if lo < hi:
                    lagged[k - 1] += W[lo:hi].T @ W[lo + k : hi + k]
            out.lagged = lagged
            out.head_x = np.concatenate([self.head_x, b.head_x])[:K]
            out.tail_x = np.concatenate([self.tail_x, b.tail_x])[-K:]
        out.head_e = np.concatenate([self.head_e, b.head_e])[:L]
        out.tail_e = np.concatenate([self.tail_e, b.tail_e])[-L:] if L else np.zeros(0)
        out.candidates = self.candidates + b.candidates
        if self.groups is not None and b.groups is not None:
            out.groups = self.groups.merge(b.groups)
        return out


# -- the problem ----------------------------------------------------------------------------
@dataclass
class _Problem:
    """What every pass needs to know, sent to the workers once per pass."""

    response: str
    needed: list[str]  # columns whose non-finite rows are excluded
    exclude_nonfinite: bool
    group_candidates: list[str] = field(default_factory=list)  # distinct-count in the scan
    order_columns: list[str] = field(default_factory=list)
    extra: list[Term] = field(default_factory=list)
    integer_columns: list[str] = field(default_factory=list)  # integer-valued? in the scan
    spread_columns: list[str] = field(default_factory=list)  # <f>_std: median in the scan
    key_columns: list[str] = field(default_factory=list)  # replicate keys (<f>_set or f)
    key_lo: list[float] = field(default_factory=list)  # smallest value (the cells' anchor)
    key_tol: list[float] = field(default_factory=list)  # the one tolerance rule
    key_exact: list[bool] = field(default_factory=list)
    covariates: list[Term] = field(default_factory=list)  # regressed out within the groups
    level_keys: list[tuple[str, int, float]] = field(default_factory=list)  # f, key, tol
    confirmation: bool = False  # the data has a confirmation column: those rows held out

    def columns(self, *more: str) -> list[str]:
        confirm = [tsdata.CONFIRMATION] if self.confirmation else []
        return list(dict.fromkeys([*self.needed, *confirm, *more]))

    def held_out(self, cols: Mapping[str, np.ndarray], label: str) -> np.ndarray:
        """Confirmation points (the rule of :func:`tunnelsid.data.confirmation_mask`)."""
        if not self.confirmation:
            return np.zeros(cols[self.response].size, dtype=bool)
        x = cols[tsdata.CONFIRMATION]
        bad = ~np.isin(x, (0.0, 1.0))
        if bad.any():
            raise BadInput(
                f"column {tsdata.CONFIRMATION!r} ({label}): {x[np.flatnonzero(bad)[0]]!r}"
                " (expected 1 for a confirmation point, 0 for a fitted one)"
            )
        return x == 1.0

    def finite(self, cols: Mapping[str, np.ndarray], label: str) -> np.ndarray:
        """The rows fitted: not confirmation points, finite in every needed column."""
        held = self.held_out(cols, label)
        ok = ~held
        for v in self.needed:
            ok &= np.isfinite(cols[v])
        if not (ok | held).all() and not self.exclude_nonfinite:
            bad = [v for v in self.needed if not np.isfinite(cols[v][~held]).all()]
            raise BadInput(
                f"{int((~(ok | held)).sum())} rows have NaN or inf in {', '.join(bad)} ({label})"
                " (exclude them explicitly with exclude_nonfinite=True / --drop-nonfinite)"
            )
        return ok

    @property
    def linked(self) -> np.ndarray:
        """Which key columns are measured (touching cells link)."""
        return ~np.asarray(self.key_exact, dtype=bool)

    def cells(self, sub: Mapping[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(cells, x, fin) of the fitted rows ``sub``: the tolerance-quantised keys of
        :func:`tunnelsid.replicates.setting_cells` (the rule of
        :func:`tunnelsid.data.replicate_groups`, anchored and scaled by the whole data's
        smallest value and tolerance), the key values, and which fitted rows have every key
        finite (the others stand alone)."""
        keys = [sub[c] for c in self.key_columns]
        fin = np.ones(keys[0].size, dtype=bool)
        for v in keys:
            fin &= np.isfinite(v)
        if not fin.all():
            keys = [v[fin] for v in keys]
        x = np.column_stack(keys)
        cells = np.empty(x.shape, dtype=np.int64, order="F")  # column by column
        for d, (lo, tol, exact) in enumerate(
            zip(self.key_lo, self.key_tol, self.key_exact, strict=True)
        ):
            cells[:, d] = setting_cells(keys[d], lo, tol, exact)
        return cells, x, fin

    def group_cells(self, sub: Mapping[str, np.ndarray], values: np.ndarray) -> SettingCells:
        """The replicate cells of the fitted rows ``sub`` with ``values`` (n_ok, m) per row."""
        cells, x, fin = self.cells(sub)
        v = np.asarray(values, dtype=float).reshape(len(fin), -1)
        out = SettingCells.of(cells, v if fin.all() else v[fin], x, cap=GROUP_CAP)
        out.sumsq = (v * v).sum(0)  # every fitted row: the covariates' norms
        return out


def _fitted_rows(cols: Mapping[str, np.ndarray], ok: np.ndarray) -> dict[str, np.ndarray]:
    """The columns at the fitted rows (the chunk's own arrays when every row is fitted)."""
    return dict(cols) if ok.all() else {v: x[ok] for v, x in cols.items()}


def _scan(cols: dict[str, np.ndarray], prob: _Problem, label: str) -> Scan:
    ok = prob.finite(cols, label)
    held_mask = prob.held_out(cols, label)
    held = int(held_mask.sum())
    out = Scan(
        ok_per_chunk=[int(ok.sum())],
        rows_per_chunk=[int(ok.size)],
    )
    out.held_out = held
    if held:
        out.held_rows = {c: cols[c][held_mask] for c in prob.columns()}
    if not out.n_ok:
        return out
    sub = _fitted_rows(cols, ok)
    for c, x in sub.items():
        fin = x if np.isfinite(x).all() else x[np.isfinite(x)]
        if fin.size:
            out.lo[c], out.hi[c] = float(fin.min()), float(fin.max())
    out.sum_z = float(sub[prob.response].sum())
    if prob.extra:
        out.extra_ss = np.array([float(np.sum(t.evaluate(sub, out.n_ok) ** 2)) for t in prob.extra])
    for c in prob.group_candidates:
        u = tsdata.distinct_values(sub[c])
        out.distinct[c] = None if u.size > DISTINCT_CAP else u
    for c in prob.integer_columns:
        x = sub[c]
        x = x[np.isfinite(x)]
        out.integer[c] = bool(np.all(x == np.round(x)))
    for c in prob.spread_columns:
        x = sub[c]
        u, counts = np.unique(x[np.isfinite(x)], return_counts=True)
        out.spreads[c] = None if u.size > DISTINCT_CAP else (u, counts.astype(float))
    for c in prob.order_columns:
        x = sub[c]
        fin = bool(np.all(np.isfinite(x)))
        inc = bool(np.all(np.diff(x) >= 0)) if fin else False
        out.order[c] = [float(x[0]), float(x[-1]), inc, fin]
    return out


def _statistics(
    cols: dict[str, np.ndarray],
    prob: _Problem,
    acc: SufficientStatistics,
    lost: tuple[str | None, dict[str, str | None]],
    label: str,
) -> tuple[SufficientStatistics, CellParts | None, dict[str, SettingCells]]:
    """``lost``: why the cells merged so far stopped being tracked (then this chunk's are
    not formed), for the replicate cells and each factor's levels."""
    ok = prob.finite(cols, label)
    acc = acc.fresh()  # the empty template is shared by every chunk's task
    sub = _fitted_rows(cols, ok)
    acc.update({v: sub[v] for v in prob.needed})
    groups, levels = None, {}
    k, m = len(prob.key_columns), 1 + len(prob.covariates)
    if prob.key_columns and lost[0]:
        groups = CellParts([SettingCells.untracked(lost[0], k, m)])
    elif prob.key_columns:
        z = sub[prob.response] - acc.z_shift
        covar = design_matrix(prob.covariates, sub) if prob.covariates else np.zeros((z.size, 0))
        groups = CellParts([prob.group_cells(sub, np.column_stack([z, covar]))])
    for f, i, tol in prob.level_keys:  # a factor's levels: its groups alone, valued at
        if lost[1].get(f):  # the mean setting (mof.factor_levels)
            levels[f] = SettingCells.untracked(lost[1][f])
        else:
            x = sub[prob.key_columns[i]]
            x = x if np.isfinite(x).all() else x[np.isfinite(x)]
            exact = prob.key_exact[i]
            cells = setting_cells(x, prob.key_lo[i], tol, exact)[:, None]
            own = SettingCells.of(cells, x, x, cap=LEVELS_CAP)
            # a chain (settings closer than the tolerance spreading over more than two of
            # it) only grows as chunks merge, and leaves the factor unrestricted: the later
            # chunks need not form its cells
            if not own.lost and (own.groups(~np.array([exact]), np.array([tol])) < 0).any():
                own = SettingCells.untracked("its settings form a chain")
            levels[f] = own
    return acc, groups, levels


@dataclass
class _Fitted:
    """The coefficients and what the rows pass needs from the statistics pass."""

    terms: list[Term]
    theta: np.ndarray
    chol_inv: np.ndarray  # L with L L' = (X'X)^-1: h = |x' L|^2
    mean_y: float
    t_cut2: float  # e^2/(1-h) above which a row is an outlier candidate
    covar_terms: list[int]
    max_lag: int
    x_lags: int
    rows_only_lags: bool = False  # pass 4: only the lag products
    groups: bool = True  # the rows pass forms the replicate groups (covariate terms)


def _rows(cols: dict[str, np.ndarray], prob: _Problem, fit: _Fitted, offset: int, label: str):
    ok = prob.finite(cols, label)
    sub = _fitted_rows(cols, ok)
    n = int(ok.sum())
    p = len(fit.terms)
    out = RowStats(p, fit.max_lag, fit.x_lags)
    if n == 0:
        return out
    # columns written whole (Fortran order): the terms are evaluated column by column
    X = CompiledTerms(fit.terms).evaluate(sub, n, out=np.empty((n, p), order="F"))
    K = fit.x_lags
    out.n = n
    out.head_x, out.tail_x = X[:K].copy(), X[-K:].copy() if K else X[:0]
    out.xtx = X.T @ X

    def lag_products() -> np.ndarray:
        return np.stack(
            [X[: n - k].T @ X[k:] if k < n else np.zeros((p, p)) for k in range(1, K + 1)]
        )

    if fit.rows_only_lags:
        out.lagged = lag_products() if K else None
        out.auto = np.zeros(fit.max_lag + 1)
        return out
    y = sub[prob.response]
    e = y - X @ fit.theta
    Z = X @ fit.chol_inv
    h = np.einsum("ij,ij->i", Z, Z)
    one_h = np.clip(1.0 - h, 1e-300, None)
    out.rss = float(e @ e)
    out.tss = float(np.sum((y - fit.mean_y) ** 2))
    out.exact = bool(np.any(h >= 1 - 1e-10))
    out.press = float(np.sum((e / (1.0 - h)) ** 2)) if not out.exact else 0.0
    out.inflation = float(np.sum(1.0 / one_h))
    if not out.exact:  # no PRESS (a point of leverage 1): no model error either
        out.loo_moments = loo_moments(e, one_h)
    out.max_h = float(h.max())
    u2 = e**2 / one_h
    cand = np.flatnonzero((u2 > fit.t_cut2) & (h <= 1 - 1e-10))
    if cand.size:
        where = np.flatnonzero(ok)  # the chunk's rows of the fitted rows
        out.candidates = [
            (offset + int(where[i]), float(e[i] / np.sqrt(one_h[i])), float(e[i])) for i in cand
        ]
    L = fit.max_lag
    out.auto = mstats.lag_products(e, L)
    out.head_e, out.tail_e = e[:L].copy(), (e[-L:].copy() if L else e[:0])
    if K:
        out.lagged = lag_products()
    if prob.key_columns and fit.groups:  # the response, then the covariate terms' columns
        cells = prob.group_cells(sub, np.column_stack([y, X[:, fit.covar_terms]]))
        out.groups = CellParts([cells])
    return out


# -- running the passes ---------------------------------------------------------------------
def _run(
    table: ChunkedTable,
    columns: list[str],
    task: Callable[..., Any],
    args: Sequence[Any],
    client: Any,
    *,
    per_chunk: Callable[[int, Any], Sequence[Any]] = lambda i, merged: (),
    progress: Callable[[str, int, int], None] | None = None,
    name: str = "",
) -> Any:
    """``task(chunk_columns, *args, *per_chunk(i, merged), label)`` for every chunk, merged
    in chunk order: ``merged`` holds the partial results of consecutive runs of the chunks
    before i (on a cluster, of those merged when chunk i is sent), and a run merges with the
    one before it when they are as long (a binary counter: each row's partial result is
    merged about log2(chunks) times, the result independent of timing and of workers)."""
    total = len(table.chunks)
    runs: list[list] = []  # [chunks, partial result] of consecutive chunks, in order

    def fold(part):
        size = 1
        while runs and runs[-1][0] == size:
            size += runs[-1][0]
            part = _merge(runs.pop()[1], part)
        runs.append([size, part])
        _settle(runs)

    def merged() -> list:
        return [r[1] for r in runs]

    def result():
        out = runs[0][1]
        for _, part in runs[1:]:
            out = _merge(out, part)
        return out

    if client is None:
        for i, chunk in enumerate(table.chunks):
            fold(task(chunk.load(columns), *args, *per_chunk(i, merged()), chunk.label))
            if progress:
                progress(name, i + 1, total)
        return result()
    from distributed import wait

    shared = client.scatter(list(args), broadcast=True, hash=False)
    window = 2 * _n_workers(client) + 1  # chunks in flight: bounded memory on the workers
    pending: dict[int, Any] = {}
    loading: dict[int, Any] = {}
    done: dict[int, Any] = {}
    nxt_submit = nxt_merge = 0
    while nxt_merge < total:
        while nxt_submit < total and len(pending) + len(done) < window:
            chunk = table.chunks[nxt_submit]
            data = client.compute(chunk.delayed(columns))
            extra = per_chunk(nxt_submit, merged())
            pending[nxt_submit] = client.submit(
                task, data, *shared, *extra, chunk.label, pure=False
            )
            loading[nxt_submit] = data  # held until its task is done
            nxt_submit += 1
        finished = wait(list(pending.values()), return_when="FIRST_COMPLETED").done
        for i in [i for i, f in pending.items() if f in finished]:
            done[i] = pending.pop(i).result()
            loading.pop(i).release()
        while nxt_merge in done:  # merge in chunk order: the result does not depend on timing
            fold(done.pop(nxt_merge))
            nxt_merge += 1
            if progress:
                progress(name, nxt_merge, total)
    return result()


def _settle(runs: list[list]) -> None:
    """The statistics pass's replicate cells are lost as soon as the runs together hold
    more than their cap of distinct settings, not only when two runs merge: no run keeps
    them (bounded memory) and later chunks form none."""
    parts = [r[1] for r in runs]
    if not parts or not isinstance(parts[0], tuple):
        return
    groups = [c for _, g, _ in parts if g is not None for c in g.parts]
    if not groups or any(g.lost for g in groups):
        return
    cap = groups[0].cap
    if sum(len(g.hash) for g in groups) > cap and SettingCells.distinct(groups) > cap:
        k, m = groups[0].cells.shape[1], groups[0].mean.shape[1]
        lost = CellParts([SettingCells.untracked(f"more than {cap} distinct settings", k, m)])
        for r in runs:
            acc, g, levels = r[1]
            r[1] = (acc, None if g is None else lost, levels)


def _lost(merged: list[tuple]) -> tuple[str | None, dict[str, str | None]]:
    """Why the statistics pass's cells merged so far (``merged``: partial results in chunk
    order) are not tracked, the first reason (as merging them gives), for the replicate
    cells and each factor's levels: the later chunks need not form theirs."""
    groups = next((g.lost for _, g, _ in merged if g is not None and g.lost), None)
    levels: dict[str, str | None] = {}
    for _, _, parts in merged:
        for f, g in parts.items():
            levels[f] = levels.get(f) or g.lost
    return groups, levels


def _n_workers(client: Any) -> int:
    try:
        return max(1, len(client.scheduler_info().get("workers", {})))
    except Exception:  # noqa: BLE001 - a client that cannot say: one worker
        return 1


def _merge(a: Any, b: Any) -> Any:
    if isinstance(a, tuple):  # (SufficientStatistics, CellParts | None, levels)
        acc = a[0].merge(b[0])
        groups = a[1].merge(b[1]) if a[1] is not None and b[1] is not None else None
        return acc, groups, {f: g.merge(b[2][f]) for f, g in a[2].items()}
    return a.merge(b)


# -- the fit --------------------------------------------------------------------------------
def fit_streamed(
    table: ChunkedTable,
    response: str,
    *,
    factors: Sequence[str] | None = None,
    terms: Sequence[str | Term] | str | None = None,
    sigma_max2: float | None = None,
    exclude_nonfinite: bool = False,
    chunk_rows: int = CHUNK_ROWS,
    replicate_factors: Sequence[str] | None = None,
    replicate_tolerance: float | Mapping[str, float] | None = None,
    client: Any = None,
    progress: Callable[[str, int, int], None] | None = None,
    **mof_options: Any,
) -> Model:
    """MOF over ``factors`` or least squares on ``terms`` (the options of
    :func:`~tunnelsid.model.fit_terms`), streamed over ``table``; ``mof_options`` are the
    selection's (:class:`~tunnelsid.model.mof.MofOptions`: ``max_order``, ``per_factor``,
    ``candidates``, ``noise_sigma``, ``noise_bound``, ``alpha``, ``force``, ``max_terms``,
    ``prune``, ``refine``, ``method``), as :func:`~tunnelsid.model.fit_mof` takes them."""
    if (factors is None) == (terms is None):
        raise BadInput("fit: give either factors (MOF selection) or terms, not both")
    mof = factors is not None
    if mof:
        opts = MofOptions.of(factors, sigma_max2=sigma_max2, **mof_options)
        factors, extra = list(opts.factors), list(opts.candidates)
        needed = opts.needed(response)
        fixed_terms: list[Term] = []
    else:
        if mof_options:
            raise BadInput(f"fit: {next(iter(mof_options))!r} is an option of MOF selection")
        fixed_terms = parse_terms(terms)
        if not fixed_terms:
            raise BadInput("terms: the model needs at least one term")
        extra = []
        needed = [response, *term_variables(fixed_terms)]
    table.require(needed)
    cols = table.columns
    order_cols = [c for c in ("time", "run_order") if c in cols]
    tsdata.check_tolerance(replicate_tolerance, cols)
    first = table.chunks[0].table if table.chunks else None

    def role(v: str) -> str:
        return tsdata.variable_role(first, v)

    # design factors (data.design_factor_rule): a variable that is no factor and has no
    # commanded twin counts when its values repeat, counted in the scan
    variables = list(factors) if mof else term_variables(fixed_terms)
    if replicate_factors is None:
        counted = [
            v for v in variables if not mof and f"{v}_set" not in cols and role(v) != "factor"
        ]
    else:
        counted = []
        missing = [v for v in replicate_factors if v not in cols]
        if missing:
            raise BadInput(f"replicate_factors: data has no column {missing[0]!r}")
    prob = _Problem(
        response,
        needed,
        exclude_nonfinite,
        group_candidates=counted,
        order_columns=order_cols,
        extra=extra,
        confirmation=tsdata.CONFIRMATION in cols,
    )
    every = tsdata.design_factor_rule(cols, variables, variables if mof else (), role, bool)
    if replicate_factors is not None:
        every = list(dict.fromkeys(replicate_factors))
    key_cols = list(dict.fromkeys(tsdata.grouping_column_name(cols, c) for c in every))
    prob.integer_columns = key_cols
    prob.spread_columns = [f"{c}_std" for c in every if f"{c}_std" in cols]
    scan_cols = prob.columns(*counted, *order_cols, *key_cols, *prob.spread_columns)

    # pass 1: the scan
    scan = _run(table, scan_cols, _scan, (prob,), client, progress=progress, name="scan")
    n = scan.n_ok
    if n < 2:
        raise BadInput(f"{n} usable points: a fit needs at least 2")
    if replicate_factors is None:
        group_vars = tsdata.design_factor_rule(
            cols,
            variables,
            variables if mof else (),
            role,
            lambda v: scan.distinct.get(v) is not None and scan.distinct[v].size <= 0.8 * n,
        )
    else:
        group_vars = every
    _replicate_keys(prob, scan, cols, group_vars, replicate_tolerance)
    if mof:
        prob.level_keys = [
            (f, group_vars.index(f), _key_tolerance(scan, cols, f, None)) for f in factors
        ]
    key_cols = prob.key_columns
    stat_cols = prob.columns(*key_cols)
    mean_y = scan.sum_z / n

    # pass 2: the statistics (and the replicate cells, the candidate covariates with them)
    if mof:
        ranges = {f: (scan.lo[f], scan.hi[f]) for f in factors}
        basis = opts.basis(ranges, extra, list(scan.extra_ss) if extra else [], n)
        prob.covariates = [t for t in extra if set(t.variables) - set(group_vars)]
    else:
        basis = _term_basis(fixed_terms)
        prob.covariates = [t for t in fixed_terms if set(t.variables) - set(group_vars)]
    empty = SufficientStatistics(
        basis, response, method=opts.method if mof else "qr", z_shift=mean_y, chunk_rows=chunk_rows
    )
    acc, groups, level_groups = _run(
        table,
        stat_cols,
        _statistics,
        (prob, empty),
        client,
        per_chunk=lambda i, merged: (_lost(merged),),
        progress=progress,
        name="statistics",
    )
    # levels (mof.factor_levels) where tracked; a factor with more than LEVELS_CAP levels
    # supports every power and hinge of the candidates, so it is left unrestricted
    levels = {}
    for f, i, tol in prob.level_keys:
        means = level_groups[f].group_means(prob.linked[i : i + 1], np.array([tol]))
        if means is not None:
            levels[f] = np.sort(means)
    pure = (0.0, 0) if groups is None else groups.pure_error(prob.linked, np.array(prob.key_tol))
    if mof:
        sel = opts.select(acc, pure, levels)
        model_terms, theta, xtx_inv = sel.terms, sel.coefficients, sel.covariance
        rss_est = sel.rss
    else:
        model_terms, theta, xtx_inv, rss_est = _solve_terms(acc, fixed_terms, n)
    p = len(model_terms)
    dof = n - p
    covar_terms = [j for j, t in enumerate(model_terms) if set(t.variables) - set(group_vars)]
    max_lag = min(max(1, n // 4), STREAM_LAGS, n - 1)  # residual_autocovariance's cap
    w, V = np.linalg.eigh(0.5 * (xtx_inv + xtx_inv.T))
    chol_inv = V * np.sqrt(np.clip(w, 0.0, None))  # L L' = (X'X)^-1
    s2_del_est = rss_est / max(dof - 1, 1)
    fit = _Fitted(
        model_terms,
        np.asarray(theta, dtype=float),
        chol_inv,
        mean_y,
        _candidate_cut(n, dof) ** 2 * s2_del_est,
        covar_terms,
        max_lag,
        min(PROBE_LAGS, max_lag),
        groups=groups is not None
        and not groups.lost
        and [model_terms[j] for j in covar_terms] != prob.covariates,
    )
    # outliers are named by rows of the data as given (NaN rows and confirmation points
    # counted)
    offsets = np.concatenate([[0], np.cumsum(scan.rows_per_chunk)[:-1]]).astype(int)
    row_cols = prob.columns(*key_cols)

    def rows_pass(fitted: _Fitted, columns: list[str], name: str) -> RowStats:
        return _run(
            table,
            columns,
            _rows,
            (prob, fitted),
            client,
            per_chunk=lambda i, merged: (int(offsets[i]),),
            progress=progress,
            name=name,
        )

    # pass 3: the rows
    rows = rows_pass(fit, row_cols, "rows")
    passes = 3
    r_auto = rows.auto / n
    r_win, L = mstats.parzen_window(r_auto, n) if max_lag else (r_auto[:1], 0)
    lagged = list(rows.lagged[:L]) if L and rows.lagged is not None else []
    if L > fit.x_lags:  # pass 4: the lag products the window needs beyond the probe
        fit4 = _Fitted(
            model_terms, fit.theta, chol_inv, mean_y, np.inf, [], max_lag, L, rows_only_lags=True
        )
        lag_rows = rows_pass(fit4, prob.columns(), "lags")
        lagged = list(lag_rows.lagged[:L])
        passes = 4
    r_auto = (r_win, L, bool(max_lag < max(1, n // 4) and L == max_lag))
    return _assemble_streamed(
        table,
        response,
        model_terms,
        fit,
        rows,
        scan,
        r_auto,
        lagged,
        xtx_inv,
        group_vars,
        pure=(
            rows.groups.pure_error(prob.linked, np.array(prob.key_tol))
            if rows.groups is not None
            else pure
        ),
        selection=((opts, sel, basis) if mof else None),
        sigma_max2=(sel.bound.sigma_max2 if mof else sigma_max2),
        replicate_tolerance=replicate_tolerance,
        order_cols=order_cols,
        groups_lost=None if groups is None else groups.lost,
        named=replicate_factors is not None,
        passes=passes,
        client=client,
        dof=dof,
    )


def _candidate_cut(n: int, dof: int) -> float:
    """|u| / s (u = e / sqrt(1 - h), s^2 = rss / (dof - 1)) above which a residual may be an
    outlier by the Bonferroni rule of :func:`tunnelsid.model.stats.outlier_test`: its
    externally studentised t^2 = (dof - 1) a / (1 - a), a = u^2 / rss, exceeds the critical
    t_c at n points only if (u / s)^2 = (dof - 1) a > t_c^2 (dof - 1) / (dof - 1 + t_c^2);
    CANDIDATE_FRACTION of that."""
    if dof - 1 < 3:
        return np.inf  # no outlier test
    t_c = float(stats.t.isf(mstats.OUTLIER_LEVEL / (2.0 * n), dof - 1))
    return CANDIDATE_FRACTION * t_c * float(np.sqrt((dof - 1) / (dof - 1 + t_c**2)))


def _key_tolerance(
    scan: Scan, cols: Sequence[str], f: str, tolerance: float | Mapping[str, float] | None
) -> float:
    """The one tolerance rule (:func:`tunnelsid.replicates.setting_tolerance`, as
    :func:`tunnelsid.data.replicate_tolerance`) from the scan's ranges, integer flags and
    the exact median readback spread."""
    c = tsdata.grouping_column_name(cols, f)
    span = scan.hi[c] - scan.lo[c] if c in scan.lo else 0.0
    exact = tsdata.grouping_is_exact(cols, f, c in scan.lo and scan.integer.get(c, False))
    mapping = isinstance(tolerance, Mapping)
    absolute = tolerance.get(f) if mapping else None
    fraction = None if mapping else tolerance
    spread = None
    if not exact and absolute is None and fraction is None and f"{f}_std" in cols:
        spread = scan.median(f"{f}_std")
    return setting_tolerance(span, exact, absolute=absolute, fraction=fraction, spread=spread)


def _replicate_keys(
    prob: _Problem,
    scan: Scan,
    cols: Sequence[str],
    group_vars: Sequence[str],
    tolerance: float | Mapping[str, float] | None,
) -> None:
    """The key columns of the replicate cells with their anchors, tolerances and kinds."""
    prob.key_columns = [tsdata.grouping_column_name(cols, f) for f in group_vars]
    prob.key_lo = [scan.lo.get(c, 0.0) for c in prob.key_columns]
    prob.key_tol = [_key_tolerance(scan, cols, f, tolerance) for f in group_vars]
    prob.key_exact = [
        tsdata.grouping_is_exact(cols, f, c in scan.lo and scan.integer.get(c, False))
        for f, c in zip(group_vars, prob.key_columns, strict=True)
    ]


def _term_basis(terms: list[Term]) -> CandidateBasis:
    """Explicit terms as 'extra' candidates of a basis with no polynomial part but the
    constant slot unused: the statistics pass then accumulates R of [X y]."""
    return CandidateBasis((), (), np.zeros(0), np.zeros(0), tuple(terms), np.ones(len(terms)))


def _solve_terms(acc: SufficientStatistics, terms: list[Term], n: int):
    """theta, (X'X)^-1 and rss from R of [X y - shift] (the checks of ``fit_terms``)."""
    p = len(terms)
    G = acc.gram
    col_norm = np.sqrt(np.clip(np.diag(G)[:p], 0.0, None))
    check_terms(terms, n, col_norm)
    R = acc.virtual_data()
    Rx, rz = R[:p, :p], R[:p, p]
    check_rank(terms, Rx, col_norm)
    has_const = any(t.is_constant for t in terms)
    theta = np.linalg.solve(Rx, rz)
    Rinv = np.linalg.solve(Rx, np.eye(p))
    xtx_inv = Rinv @ Rinv.T
    if acc.z_shift:
        if not has_const:
            # no constant to absorb the shift: solve for y itself (shift times X'1 / X'X)
            raise BadInput("terms without the constant '1' cannot be fitted streamed")
        c = next(j for j, t in enumerate(terms) if t.is_constant)
        theta[c] += acc.z_shift
    rss = float(R[p, p] ** 2) if R.shape[0] > p else 0.0
    return terms, theta, xtx_inv, rss


def _assemble_streamed(
    table: ChunkedTable,
    response: str,
    terms: list[Term],
    fit: _Fitted,
    rows: RowStats,
    scan: Scan,
    r_auto: tuple[np.ndarray, int, bool],
    lagged: list[np.ndarray],
    xtx_inv: np.ndarray,
    group_vars: list[str],
    *,
    pure: tuple[float, int],
    selection: tuple | None,
    sigma_max2: float | None,
    replicate_tolerance: Any,
    order_cols: list[str],
    groups_lost: str | None,
    named: bool = False,
    passes: int,
    client: Any,
    dof: int,
) -> Model:
    """The statistics of :func:`tunnelsid.model.linear.assemble` from the streamed moments
    (those that need only sums by :func:`tunnelsid.model.linear.summary_statistics`)."""
    n, p = rows.n, len(terms)
    rss = rows.rss
    has_const = any(t.is_constant for t in terms)
    theta = fit.theta
    # sum y^2 = sum (y - ybar)^2 + n ybar^2 for a model without the constant
    tss = rows.tss if has_const else rows.tss + n * fit.mean_y**2
    press = None if rows.exact else rows.press
    fields, noise_info = summary_statistics(
        terms, rss, n, tss, xtx_inv, pure, sigma_max2=sigma_max2
    )
    variables = term_variables(terms)
    ranges = {v: [float(scan.lo[v]), float(scan.hi[v])] for v in variables}

    # outliers (the Bonferroni rule of stats.outlier_test, without its refit between
    # flagged points): t_i^2 = u_i^2 (dof - 1) / (rss - u_i^2), u = e / sqrt(1 - h), flagged
    # when N 2 P(T_{dof-1} > |t_i|) < OUTLIER_LEVEL; only the candidates can be
    flagged = []
    if dof - 1 >= 3 and rows.candidates:
        rows_i, u, e = (np.array(c) for c in zip(*rows.candidates, strict=True))
        with np.errstate(divide="ignore", invalid="ignore"):
            t = u / np.sqrt(np.maximum((rss - u**2) / (dof - 1), 1e-300))
        p_val = np.minimum(1.0, n * 2.0 * stats.t.sf(np.abs(t), dof - 1))
        for k in np.flatnonzero(p_val < mstats.OUTLIER_LEVEL):
            flagged.append(
                {
                    "row": int(rows_i[k]),
                    "residual": float(e[k]),
                    "studentised": float(t[k]),
                    "p_value": float(p_val[k]),
                }
            )
        flagged.sort(key=lambda f: -abs(f["studentised"]))
    outl = mstats.outliers(flagged)

    order_by = "row"
    for c in order_cols:
        first, last, inc, fin = scan.order[c]
        if fin:
            order_by = c if inc else f"stream (not sorted by {c})"
            break
    info: dict[str, Any] = {
        "method": "MOF" if selection is not None else "least squares",
        **noise_info,
        "n_excluded": int(scan.n_rows - n),
        "replicate_factors": group_vars,
        "replicate_factors_named": group_vars if (named or selection is not None) else None,
        "replicate_forced": [],
        "replicate_tolerance": _tolerance_json(replicate_tolerance),
        "press_rms": None if press is None else float(np.sqrt(press / n)),
        "model_error": model_error(
            press,
            n,
            rows.inflation / n,
            fields["sigma"],
            fields["noise_sigma"],
            fields["lack_of_fit"],
            dof=dof,
            moments=rows.loo_moments,
        ),
        "max_leverage": float(rows.max_h) if n else None,
        **outl,
        "weights": {"source": "equal", "test": None},
    }
    if dof > 0:
        r_win, L, capped = r_auto
        r = r_win * (n / max(n - p, 1))
        middle = r[0] * rows.xtx + sum(
            (r[k] * (C + C.T) for k, C in enumerate(lagged, 1)), np.zeros((p, p))
        )
        cov_c = mstats.sandwich(xtx_inv, 0.5 * (middle + middle.T))
        s0, s1 = rows.auto[0], rows.auto[1] if rows.auto.size > 1 else 0.0
        cinfo = {"lags": int(L), "rho1": float(s1 / s0) if s0 > 0 else 0.0, "window": "parzen"}
        if capped:
            cinfo["window_capped_at"] = int(L)  # a streamed fit keeps STREAM_LAGS lags at most
        info["std_errors_coloured"] = [float(x) for x in np.sqrt(np.clip(np.diag(cov_c), 0, None))]
        info["covariance_coloured"] = cov_c
        info["residual_correlation"] = {**cinfo, "order": order_by}
    info["collinearity"] = mstats.collinearity(np.zeros((0, p)), terms, _gram_root(rows.xtx))
    info["streamed"] = {
        "chunks": len(table.chunks),
        "passes": passes,
        "source": table.description,
        "scheduler": _scheduler_name(client),
        "replicates": f"not tracked ({groups_lost})" if groups_lost else "tracked",
        "confirmation_points_held_out": int(scan.held_out),
    }
    if selection is not None:
        opts, sel, basis = selection
        opts.record(info, sel, basis)
    model = Model(response, list(terms), theta, **fields, press=press, ranges=ranges, info=info)
    if scan.held_rows:
        import pandas as pd

        from .confirmation import attach_confirmation

        attach_confirmation(model, pd.DataFrame(scan.held_rows))
    return model


def _gram_root(G: np.ndarray) -> np.ndarray:
    """R with R'R = G (Cholesky; the symmetric root when G is singular)."""
    try:
        return np.linalg.cholesky(G).T
    except np.linalg.LinAlgError:
        w, V = np.linalg.eigh(0.5 * (G + G.T))
        return np.sqrt(np.clip(w, 0.0, None))[:, None] * V.T


def _scheduler_name(client: Any) -> str:
    if client is None:
        return "in process"
    try:
        return str(client.scheduler.address)
    except AttributeError:
        return "dask"
