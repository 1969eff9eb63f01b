"""Fits of point tables larger than memory, streamed chunk by chunk (in process or on dask).

:func:`fit_streamed` is :func:`~tunnelsid.model.fit_mof` / :func:`~tunnelsid.model.fit_terms`
for a :class:`~tunnelsid.chunked.ChunkedTable`; it never holds more than one chunk's rows
(and never the N x p regressor matrix). Passes over the data, each a map over the chunks and
an exact, ordered merge of small partial results:

1. **scan**: usable rows, ranges of the columns, the response's sum, the extra candidates'
   mean squares, distinct values of the columns that may define replicate groups, whether
   ``time`` / ``run_order`` increase along the stream;
2. **statistics**: the candidates' Gram matrix (:class:`SufficientStatistics`) for MOF, or
   R of the QR of [X y] on explicit terms, and the replicate groups' count, mean and M2 of
   the response; the terms are selected (MOF) and the coefficients solved from these alone;
3. **rows**: residuals, leverage h = x'(X'X)^-1 x, PRESS, externally studentised residuals
   (outliers), X'X of the terms, the residual autocovariance r_0..r_Lmax and the lag products
   C_k = sum x_i x_{i+k}' for k <= 8 across chunk seams, pure error of the response less the
   covariate terms;
4. only when the residuals stay correlated beyond 8 lags: C_k up to the lag Eq. 25 keeps.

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

import copy
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy import stats

from .. import data as tsdata
from ..chunked import ChunkedTable
from ..errors import BadInput
from ..terms import Term, design_matrix, parse_terms, term_variables
from . import stats as mstats
from .candidates import CandidateBasis
from .linear import Model, predicted_squared_error
from .sufficient import CHUNK_ROWS, SufficientStatistics

#: Lag products C_k accumulated in the rows pass; more lags need one more pass.
PROBE_LAGS = 8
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
#: Externally studentised residuals above this (with the selection's rss) are kept as
#: outlier candidates and re-tested with the final rss (outliers are |t| > 3).
CANDIDATE_T = 2.5


# -- small mergeable partial results ---------------------------------------------------------
_M1 = np.uint64(0x9E3779B97F4A7C15)
_M2 = np.uint64(0xBF58476D1CE4E5B9)
_M3 = np.uint64(0x94D049BB133111EB)


def _mix(h: np.ndarray) -> np.ndarray:
    """The splitmix64 finaliser (a bijection of uint64)."""
    h = (h ^ (h >> np.uint64(30))) * _M2
    h = (h ^ (h >> np.uint64(27))) * _M3
    return h ^ (h >> np.uint64(31))


def key_hashes(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two independent 64-bit hashes of each row of integer ``keys`` (N, k): the first
    groups the rows (a 1-D sort instead of a sort of rows), the second detects the
    (~G^2 / 2^65) chance that two different keys share the first."""
    k = np.ascontiguousarray(keys, dtype=np.int64).view(np.uint64)
    h1 = np.full(k.shape[0], np.uint64(0x243F6A8885A308D3))
    h2 = np.full(k.shape[0], np.uint64(0x13198A2E03707344))
    with np.errstate(over="ignore"):
        for j in range(k.shape[1]):
            h1 = _mix(h1 * _M1 + k[:, j])
            h2 = _mix((h2 ^ _mix(k[:, j] + _M3)) * _M2)
    return h1.view(np.int64), h2.view(np.int64)


@dataclass
class GroupMoments:
    """Count and mean of values (the response, then covariates) per replicate group, and
    the pooled within-group cross products W = sum_g sum_i (v_i - vbar_g)(v_i - vbar_g)',
    groups keyed by hashes of their integer keys (:func:`key_hashes`). ``lost`` says why
    groups stopped being tracked: more than ``cap`` of them (bounded memory), or a hash
    collision."""

    hash: np.ndarray  # (G,) int64, sorted unique
    check: np.ndarray  # (G,) int64, the second hash
    count: np.ndarray  # (G,)
    mean: np.ndarray  # (G, m)
    within: np.ndarray  # (m, m)
    sumsq: np.ndarray  # (m,) sum of v^2 (the covariates' scale for the rank test)
    lost: str | None = None
    cap: int = GROUP_CAP

    @classmethod
    def of(cls, keys: np.ndarray, values: np.ndarray, cap: int = GROUP_CAP) -> GroupMoments:
        v = np.asarray(values, dtype=float).reshape(len(keys), -1)
        h1, h2 = key_hashes(keys)
        m = v.shape[1]
        return cls._grouped(h1, h2, np.ones(len(v)), v, np.zeros((m, m)), (v * v).sum(0), cap)

    @classmethod
    def _grouped(cls, h1, h2, cnt_in, mean_in, within, sumsq, cap: int) -> GroupMoments:
        uniq, first, inv = np.unique(h1, return_index=True, return_inverse=True)
        inv = inv.ravel()
        m = mean_in.shape[1]
        if len(uniq) > cap:
            return cls.untracked(f"more than {cap} distinct settings", m)
        check = h2[first]
        if not np.array_equal(check[inv], h2):
            return cls.untracked("a hash collision between two settings", m)
        cnt = np.bincount(inv, weights=cnt_in, minlength=len(uniq))
        mean = (
            np.column_stack(
                [
                    np.bincount(inv, weights=cnt_in * mean_in[:, j], minlength=len(uniq))
                    for j in range(m)
                ]
            )
            / cnt[:, None]
        )
        # Chan's pairwise update: W = sum W_parts + sum_parts n_i (mean_i - mean)(...)'
        d = (mean_in - mean[inv]) * np.sqrt(cnt_in)[:, None]
        return cls(uniq, check, cnt, mean, within + d.T @ d, sumsq, cap=cap)

    @classmethod
    def untracked(cls, why: str, m: int = 1) -> GroupMoments:
        z = np.zeros(0)
        return cls(
            z.astype(np.int64),
            z.astype(np.int64),
            z,
            np.zeros((0, m)),
            np.zeros((m, m)),
            np.zeros(m),
            why,
        )

    def merge(self, other: GroupMoments) -> GroupMoments:
        if self.lost or other.lost:
            return GroupMoments.untracked(self.lost or other.lost, self.mean.shape[1])
        return GroupMoments._grouped(
            np.concatenate([self.hash, other.hash]),
            np.concatenate([self.check, other.check]),
            np.concatenate([self.count, other.count]),
            np.concatenate([self.mean, other.mean]),
            self.within + other.within,
            self.sumsq + other.sumsq,
            self.cap,
        )

    def pure_error(self) -> tuple[float, int]:
        """(SS_pe, df_pe) as :func:`tunnelsid.data.pure_error`: the within-group SS of the
        first value, the others (covariates) regressed out within the groups first (their
        rank taken from the pooled cross products, 1e-8 of each one's norm), df = N - G -
        rank."""
        if self.lost or not len(self.count):
            return 0.0, 0
        W = 0.5 * (self.within + self.within.T)
        df = int(round(self.count.sum())) - len(self.count)
        ss = float(W[0, 0])
        if W.shape[0] > 1 and df > 0:
            ref = np.sqrt(self.sumsq[1:])
            # a factor B with B'B = W_cc, then the Frisch-Waugh residual of y on the kept part
            w_cc, w_cy = W[1:, 1:], W[1:, 0]
            lam, V = np.linalg.eigh(w_cc)
            B = np.sqrt(np.clip(lam, 0.0, None))[:, None] * V.T
            _, R = np.linalg.qr(B)
            keep = np.abs(np.diag(R)) > 1e-8 * np.where(ref > 0, ref, 1.0)
            if keep.any():
                sub = w_cc[np.ix_(keep, keep)]
                coef = np.linalg.lstsq(sub, w_cy[keep], rcond=None)[0]
                ss = float(max(ss - w_cy[keep] @ coef, 0.0))
                df -= int(keep.sum())
        if df <= 0:
            return 0.0, 0
        return ss, int(df)


@dataclass
class Scan:
    """Pass 1: what the data holds before anything is fitted."""

    n_rows: int = 0  # rows less the confirmation points
    n_ok: int = 0
    held_out: int = 0
    held_rows: dict[str, np.ndarray] = field(default_factory=dict)  # confirmation points
    lo: dict[str, float] = field(default_factory=dict)
    hi: dict[str, float] = field(default_factory=dict)
    sum_z: float = 0.0
    extra_ss: np.ndarray | None = None
    distinct: dict[str, np.ndarray | None] = field(default_factory=dict)
    order: dict[str, list] = field(default_factory=dict)  # col -> [first, last, increasing, finite]
    ok_per_chunk: list[int] = field(default_factory=list)

    def merge(self, other: Scan) -> Scan:
        self.n_rows += other.n_rows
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
        self.n_ok += other.n_ok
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
        return self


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
    groups: GroupMoments | None = None

    def merge(self, b: RowStats) -> RowStats:
        """``self`` followed by ``b`` in acquisition order (lag products across the seam)."""
        if b.n == 0:
            return self
        if self.n == 0:
            return b
        L, K = self.max_lag, self.x_lags
        auto = self.auto + b.auto
        w = np.concatenate([self.tail_e, b.head_e])
        a = self.tail_e.size
        for k in range(1, L + 1):  # pairs i in the tail of self, i + k in the head of b
            lo, hi = max(a - k, 0), min(a, w.size - k)
            if lo < hi:
                auto[k] += float(w[lo:hi] @ w[lo + k : hi + k])
        out = RowStats(self.p, L, K)
        out.n = self.n + b.n
        out.rss, out.tss, out.press = self.rss + b.rss, self.tss + b.tss, self.press + b.press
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
    key_columns: list[str] = field(default_factory=list)  # replicate keys (<f>_set or f)
    key_scale: list[float] = field(default_factory=list)
    level_keys: list[tuple[str, int]] = field(default_factory=list)  # MOF factor, key index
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

    def keys(self, cols: Mapping[str, np.ndarray], ok: np.ndarray) -> np.ndarray:
        """Replicate-group keys, the rule of :func:`tunnelsid.data.replicate_groups` with the
        spans of the whole data: round(x / (1e-6 span))."""
        return np.column_stack(
            [
                np.round(cols[c][ok] / s).astype(np.int64)
                for c, s in zip(self.key_columns, self.key_scale, strict=True)
            ]
        )


def _scan(cols: dict[str, np.ndarray], prob: _Problem, label: str) -> Scan:
    ok = prob.finite(cols, label)
    held_mask = prob.held_out(cols, label)
    held = int(held_mask.sum())
    out = Scan(n_rows=int(ok.size) - held, n_ok=int(ok.sum()), ok_per_chunk=[int(ok.sum())])
    out.held_out = held
    if held:
        out.held_rows = {c: cols[c][held_mask] for c in prob.columns()}
    if not out.n_ok:
        return out
    for c, x in cols.items():
        xo = x[ok]
        fin = xo[np.isfinite(xo)]
        if fin.size:
            out.lo[c], out.hi[c] = float(fin.min()), float(fin.max())
    out.sum_z = float(cols[prob.response][ok].sum())
    if prob.extra:
        sub = {v: x[ok] for v, x in cols.items()}
        out.extra_ss = np.array([float(np.sum(t.evaluate(sub, out.n_ok) ** 2)) for t in prob.extra])
    for c in prob.group_candidates:
        x = cols[c][ok]
        u = np.unique(np.round(x[np.isfinite(x)], 9))
        out.distinct[c] = None if u.size > DISTINCT_CAP else u
    for c in prob.order_columns:
        x = cols[c][ok]
        fin = bool(np.all(np.isfinite(x)))
        inc = bool(np.all(np.diff(x) >= 0)) if fin else False
        out.order[c] = [float(x[0]), float(x[-1]), inc, fin]
    return out


def _statistics(
    cols: dict[str, np.ndarray], prob: _Problem, acc: SufficientStatistics, label: str
) -> tuple[SufficientStatistics, GroupMoments | None]:
    ok = prob.finite(cols, label)
    acc = copy.deepcopy(acc)  # the empty template is shared by every chunk's task
    acc.update({v: cols[v][ok] for v in prob.needed})
    groups, levels = None, {}
    if prob.key_columns:
        K = prob.keys(cols, ok)
        groups = GroupMoments.of(K, cols[prob.response][ok] - acc.z_shift)
        for f, i in prob.level_keys:  # a factor's levels: its groups alone, valued at the
            x = cols[prob.key_columns[i]][ok]  # mean commanded setting (mof.factor_levels)
            levels[f] = GroupMoments.of(K[:, i : i + 1], x, cap=LEVELS_CAP)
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
    groups: bool = True  # replicate groups still tracked after the statistics pass


def _rows(cols: dict[str, np.ndarray], prob: _Problem, fit: _Fitted, offset: int, label: str):
    ok = prob.finite(cols, label)
    sub = {v: x[ok] for v, x in cols.items()}
    n = int(ok.sum())
    p = len(fit.terms)
    out = RowStats(p, fit.max_lag, fit.x_lags)
    if n == 0:
        return out
    X = design_matrix(fit.terms, sub)
    K = fit.x_lags
    out.n = n
    out.head_x, out.tail_x = X[:K].copy(), X[-K:].copy() if K else X[:0]
    if K:
        out.lagged = np.stack(
            [X[: n - k].T @ X[k:] if k < n else np.zeros((p, p)) for k in range(1, K + 1)]
        )
    out.xtx = X.T @ X
    if fit.rows_only_lags:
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
    out.max_h = float(h.max())
    u2 = e**2 / one_h
    cand = np.flatnonzero((u2 > fit.t_cut2) & (h <= 1 - 1e-10))
    out.candidates = [(offset + int(i), float(e[i] / np.sqrt(one_h[i])), float(e[i])) for i in cand]
    L = fit.max_lag
    out.auto = _autocorrelation_sums(e, L)
    out.head_e, out.tail_e = e[:L].copy(), (e[-L:].copy() if L else e[:0])
    if prob.key_columns and fit.groups:  # the response, then the covariate terms' columns
        values = np.column_stack([y, X[:, fit.covar_terms]]) if fit.covar_terms else y
        out.groups = GroupMoments.of(prob.keys(cols, ok), values)
    return out


def _autocorrelation_sums(e: np.ndarray, max_lag: int) -> np.ndarray:
    """s_k = sum_i e_i e_{i+k}, k = 0..max_lag (zero beyond the chunk), by FFT as in
    :func:`tunnelsid.model.stats.residual_autocovariance`."""
    n = e.size
    out = np.zeros(max_lag + 1)
    top = min(max_lag, n - 1)
    if top < 0:
        return out
    nfft = 1 << int(np.ceil(np.log2(2 * n)))
    f = np.fft.rfft(e, nfft)
    out[: top + 1] = np.fft.irfft(f * np.conj(f), nfft)[: top + 1]
    return out


# -- running the passes ---------------------------------------------------------------------
def _run(
    table: ChunkedTable,
    columns: list[str],
    task: Callable[..., Any],
    args: Sequence[Any],
    client: Any,
    *,
    per_chunk: Callable[[int], Sequence[Any]] = lambda i: (),
    progress: Callable[[str, int, int], None] | None = None,
    name: str = "",
) -> Any:
    """``task(chunk_columns, *args, *per_chunk(i), label)`` for every chunk, merged in order."""
    merged = None
    total = len(table.chunks)

    def fold(acc, part):
        return part if acc is None else _merge(acc, part)

    if client is None:
        for i, chunk in enumerate(table.chunks):
            part = task(chunk.load(columns), *args, *per_chunk(i), chunk.label)
            merged = fold(merged, part)
            if progress:
                progress(name, i + 1, total)
        return merged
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
            pending[nxt_submit] = client.submit(
                task, data, *shared, *per_chunk(nxt_submit), chunk.label, pure=False
            )
            loading[nxt_submit] = data  # held until its task is done
            nxt_submit += 1
        finished = wait(list(pending.values()), return_when="FIRST_COMPLETED").done
        for i in [i for i, f in pending.items() if f in finished]:
            done[i] = pending.pop(i).result()
            loading.pop(i).release()
        while nxt_merge in done:  # merge in chunk order: the result does not depend on timing
            merged = fold(merged, done.pop(nxt_merge))
            nxt_merge += 1
            if progress:
                progress(name, nxt_merge, total)
    return merged


def _n_workers(client: Any) -> int:
    try:
        return max(1, len(client.scheduler_info().get("workers", {})))
    except Exception:  # noqa: BLE001 - a client that cannot say: one worker
        return 1


def _merge(a: Any, b: Any) -> Any:
    if isinstance(a, tuple):  # (SufficientStatistics, GroupMoments | None, levels)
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
    max_order: int = 3,
    per_factor: Mapping[str, int] | None = None,
    sigma_max2: float | None = None,
    exclude_nonfinite: bool = False,
    noise_sigma: float | None = None,
    noise_bound: str = "bonferroni",
    alpha: float = 0.05,
    force: Sequence[str | Term] = ("1",),
    candidates: Sequence[str | Term] = (),
    max_terms: int | None = None,
    prune: bool = True,
    refine: bool = True,
    method: str = "gram",
    chunk_rows: int = CHUNK_ROWS,
    replicate_factors: Sequence[str] | None = None,
    client: Any = None,
    progress: Callable[[str, int, int], None] | None = None,
) -> Model:
    """MOF over ``factors`` (options of :func:`~tunnelsid.model.fit_mof`) or least squares
    on ``terms`` (of :func:`~tunnelsid.model.fit_terms`), streamed over ``table``."""
    if (factors is None) == (terms is None):
        raise BadInput("fit: give either factors (MOF selection) or terms, not both")
    mof = factors is not None
    if mof:
        factors = list(factors)
        extra = parse_terms(list(candidates)) if candidates else []
        needed = list(dict.fromkeys([response, *factors, *(v for t in extra for v in t.variables)]))
        fixed_terms: list[Term] = []
    else:
        fixed_terms = parse_terms(terms)
        if not fixed_terms:
            raise BadInput("terms: the model needs at least one term")
        extra = []
        needed = [response, *term_variables(fixed_terms)]
    table.require(needed)
    cols = table.columns
    sweep = ["sweep"] if "sweep" in cols else []
    order_cols = [c for c in ("time", "run_order") if c in cols]
    if replicate_factors is None:
        base = [*factors, *sweep] if mof else [*term_variables(fixed_terms), *sweep]
        cand = list(base) + [c for c in cols if c in tsdata.FACTOR_NAMES or c.startswith("d_")]
        cand += [c[:-4] for c in cols if c.endswith("_set") and c[:-4] in cols]
        cand = [c for c in dict.fromkeys(cand) if c in cols]
        # the MOF factors always split groups: only the other candidates are counted
        counted = [c for c in cand if f"{c}_set" not in cols and not (mof and c in base)]
    else:
        base, cand, counted = [], [v for v in replicate_factors if v in cols], []
    prob = _Problem(
        response,
        needed,
        exclude_nonfinite,
        group_candidates=counted,
        order_columns=order_cols,
        extra=extra,
        confirmation=tsdata.CONFIRMATION in cols,
    )
    key_cols = list(dict.fromkeys(f"{c}_set" if f"{c}_set" in cols else c for c in cand))
    scan_cols = prob.columns(*counted, *order_cols, *key_cols)

    # pass 1: the scan
    scan = _run(table, scan_cols, _scan, (prob,), client, progress=progress, name="scan")
    n = scan.n_ok
    if n < 2:
        raise BadInput(f"{n} usable points: a fit needs at least 2")
    # design factors (data.design_factors): a _set twin, or repeated values
    if replicate_factors is None:
        chosen = []
        for c in cand:
            d = scan.distinct.get(c, "twin")
            if isinstance(d, str) or (d is not None and d.size <= 0.8 * n):
                chosen.append(c)
        group_vars = list(dict.fromkeys([*base, *chosen])) if mof else chosen
    else:
        group_vars = cand
    key_cols = [f"{c}_set" if f"{c}_set" in cols else c for c in group_vars]
    prob.key_columns = key_cols
    prob.key_scale = []
    for c in key_cols:
        span = scan.hi.get(c, 0.0) - scan.lo.get(c, 0.0)
        prob.key_scale.append(span * 1e-6 if span > 0 else 1e-9)
    if mof:
        prob.level_keys = [
            (f, key_cols.index(f"{f}_set" if f"{f}_set" in cols else f)) for f in factors
        ]
    stat_cols = prob.columns(*key_cols)
    mean_y = scan.sum_z / n

    # pass 2: the statistics
    if mof:
        ranges = {f: (scan.lo[f], scan.hi[f]) for f in factors}
        extra_scale = None
        if extra:
            rms = np.sqrt(scan.extra_ss / n)
            for t, r in zip(extra, rms, strict=True):
                if r == 0:
                    raise BadInput(f"candidate {str(t)!r} is zero at every point")
            extra_scale = [float(r) for r in rms]
        basis = CandidateBasis.build(factors, max_order, ranges, per_factor, extra, extra_scale)
    else:
        basis = _term_basis(fixed_terms, scan, n)
    empty = SufficientStatistics(
        basis, response, method=method if mof else "qr", z_shift=mean_y, chunk_rows=chunk_rows
    )
    acc, groups, level_groups = _run(
        table, stat_cols, _statistics, (prob, empty), client, progress=progress, name="statistics"
    )
    # levels (mof.factor_levels) where tracked; a factor with more than LEVELS_CAP levels
    # supports every power and hinge of the candidates, so it is left unrestricted
    levels = {f: np.sort(g.mean[:, 0]) for f, g in level_groups.items() if not g.lost}
    noise_var = noise_dof = None
    source = "replicates"
    ss_pe, df_pe = groups.pure_error() if groups is not None else (0.0, 0)
    if mof:
        if noise_sigma is not None:
            if not np.isfinite(noise_sigma) or noise_sigma <= 0:
                raise BadInput(f"noise_sigma {noise_sigma}: must be a positive number")
            noise_var, source = float(noise_sigma) ** 2, "given noise sigma"
        elif df_pe > 0 and ss_pe > 0:
            noise_var, noise_dof = ss_pe / df_pe, df_pe
        sel = acc.select(
            sigma_max2=sigma_max2,
            noise_var=noise_var,
            noise_dof=noise_dof,
            noise_source=source,
            noise_bound=noise_bound,
            alpha=alpha,
            force=force,
            max_terms=max_terms,
            prune=prune,
            refine=refine,
            levels=levels,
        )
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
        (CANDIDATE_T**2) * s2_del_est,
        covar_terms,
        max_lag,
        min(PROBE_LAGS, max_lag),
        groups=groups is not None and not groups.lost,
    )
    offsets = np.concatenate([[0], np.cumsum(scan.ok_per_chunk)[:-1]]).astype(int)
    row_cols = prob.columns(*key_cols)

    # pass 3: the rows
    rows = _run(
        table,
        row_cols,
        _rows,
        (prob, fit),
        client,
        per_chunk=lambda i: (int(offsets[i]),),
        progress=progress,
        name="rows",
    )
    passes = 3
    r_auto = rows.auto / n
    r_win, L = mstats.parzen_window(r_auto, n) if max_lag else (r_auto[:1], 0)
    lagged = list(rows.lagged[:L]) if L and rows.lagged is not None else []
    if L > fit.x_lags:  # pass 4: the lag products the window needs beyond the probe
        fit4 = _Fitted(
            model_terms, fit.theta, chol_inv, mean_y, np.inf, [], max_lag, L, rows_only_lags=True
        )
        lag_rows = _run(
            table,
            prob.columns(),
            _rows,
            (prob, fit4),
            client,
            per_chunk=lambda i: (int(offsets[i]),),
            progress=progress,
            name="lags",
        )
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
        sel_info=(sel if mof else None),
        sigma_max2=(sel.bound.sigma_max2 if mof else sigma_max2),
        mof_info=(
            {**basis.to_json(), "max_order": int(max_order), "per_factor": dict(per_factor or {})}
            if mof
            else None
        ),
        order_cols=order_cols,
        groups_lost=None if groups is None else groups.lost,
        named=replicate_factors is not None,
        passes=passes,
        client=client,
        dof=dof,
    )


def _term_basis(terms: list[Term], scan: Scan, n: int) -> CandidateBasis:
    """Explicit terms as 'extra' candidates of a basis with no polynomial part but the
    constant slot unused: the statistics pass then accumulates R of [X y]."""
    return CandidateBasis((), (), np.zeros(0), np.zeros(0), tuple(terms), np.ones(len(terms)))


def _solve_terms(acc: SufficientStatistics, terms: list[Term], n: int):
    """theta, (X'X)^-1 and rss from R of [X y - shift] (the checks of ``fit_terms``)."""
    p = len(terms)
    if n < p:
        raise BadInput(f"{n} points cannot fit {p} terms (need at least as many points as terms)")
    R = acc.virtual_data()
    Rx, rz = R[:p, :p], R[:p, p]
    G = acc.gram
    col_norm = np.sqrt(np.clip(np.diag(G)[:p], 0.0, None))
    has_const = any(t.is_constant for t in terms)
    for j, t in enumerate(terms):
        if col_norm[j] == 0:
            raise BadInput(f"term {str(t)!r} is zero at every point")
    rel = np.abs(np.diag(Rx)) / np.where(col_norm > 0, col_norm, 1.0)
    if np.any(rel < 1e-10):
        j = int(np.argmin(rel))
        raise BadInput(
            f"term {str(terms[j])!r} is a linear combination of the others over this data"
        )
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
    sel_info: Any,
    sigma_max2: float | None,
    mof_info: dict | None,
    order_cols: list[str],
    groups_lost: str | None,
    named: bool = False,
    passes: int,
    client: Any,
    dof: int,
) -> Model:
    """The statistics of :func:`tunnelsid.model.linear.assemble` from the streamed moments."""
    n, p = rows.n, len(terms)
    rss = rows.rss
    s2 = rss / dof if dof > 0 else np.nan
    cov = (s2 if np.isfinite(s2) else 0.0) * xtx_inv
    has_const = any(t.is_constant for t in terms)
    theta = fit.theta
    if has_const:
        tss = rows.tss
    else:
        tss = rows.tss + n * fit.mean_y**2  # sum y^2 = sum (y - ybar)^2 + n ybar^2
    r2 = 1.0 - rss / tss if tss > 0 else 1.0
    r2_adj = 1.0 - (1.0 - r2) * (n - int(has_const)) / dof if dof > 0 else np.nan
    press = None if rows.exact else rows.press

    sigma_pe, lof = None, None
    ss_pe, df_pe = 0.0, 0
    if rows.groups is not None and not rows.groups.lost:
        ss_pe, df_pe = rows.groups.pure_error()
        if df_pe > 0:
            sigma_pe = float(np.sqrt(ss_pe / df_pe))
            df_lof = dof - df_pe
            if df_lof > 0 and ss_pe > 0:
                ss_lof = max(rss - ss_pe, 0.0)
                F = (ss_lof / df_lof) / (ss_pe / df_pe)
                lof = {
                    "F": float(F),
                    "p": float(stats.f.sf(F, df_lof, df_pe)),
                    "df_lof": int(df_lof),
                    "df_pe": int(df_pe),
                    "ss_lof": ss_lof,
                    "ss_pe": ss_pe,
                }
    if sigma_max2 is None:
        sigma_max2, bound = (
            (sigma_pe**2, "replicates") if sigma_pe is not None else (float(s2), "residual")
        )
    else:
        bound = "given"
    pse = predicted_squared_error(rss, n, p, float(sigma_max2) if np.isfinite(sigma_max2) else 0.0)
    variables = term_variables(terms)
    ranges = {v: [float(scan.lo[v]), float(scan.hi[v])] for v in variables}

    # outliers (the Bonferroni rule of stats.outlier_test, without its refit between
    # flagged points): t_i^2 = u_i^2 (dof - 1) / (rss - u_i^2), u = e / sqrt(1 - h), flagged
    # when N 2 P(T_{dof-1} > |t_i|) < OUTLIER_LEVEL; only the candidates can be
    flagged = []
    if dof - 1 >= 3 and rows.candidates:
        for i, u, e_i in rows.candidates:
            with np.errstate(divide="ignore", invalid="ignore"):
                t = u / np.sqrt(max((rss - u**2) / (dof - 1), 1e-300))
            p_val = min(1.0, n * 2.0 * float(stats.t.sf(abs(t), dof - 1)))
            if p_val < mstats.OUTLIER_LEVEL:
                flagged.append(
                    {"row": int(i), "residual": e_i, "studentised": float(t), "p_value": p_val}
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
        "method": "MOF" if mof_info is not None else "least squares",
        "sigma_max2": float(sigma_max2) if np.isfinite(sigma_max2) else None,
        "sigma_max2_source": bound,
        "n_excluded": int(scan.n_rows - n),
        "replicate_factors": group_vars,
        "replicate_factors_named": group_vars if (named or mof_info is not None) else None,
        "replicate_forced": [],
        "replicate_tolerance": None,
        "df_pure_error": int(df_pe),
        "noise": "replicates" if sigma_pe is not None else tsdata.NO_REPLICATES,
        "press_rms": None if press is None else float(np.sqrt(press / n)),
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
    if sel_info is not None:
        info["sigma_max2_source"] = sel_info.bound.source
        info["candidates"] = mof_info
        info["selection"] = sel_info.info()
    model = Model(
        response=response,
        terms=list(terms),
        coefficients=theta,
        covariance=cov,
        n_points=n,
        rms_fit=float(np.sqrt(rss / n)),
        pse=float(pse),
        r2=float(r2),
        r2_adj=float(r2_adj),
        sigma=float(np.sqrt(s2)) if np.isfinite(s2) else 0.0,
        noise_sigma=sigma_pe,
        press=press,
        lack_of_fit=lof,
        ranges=ranges,
        info=info,
    )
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
