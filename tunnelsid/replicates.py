"""The one replicate-grouping and pure-error rule, as pure numerics on arrays.

:func:`tunnelsid.data.replicate_groups` and :func:`tunnelsid.data.pure_error` (point tables
in memory) and the streamed fits (:mod:`tunnelsid.model.streaming`, chunk by chunk) both
use these pieces, so the two give the same groups and the same pure error:

1. a tolerance per factor (:func:`setting_tolerance`): commanded or integer-valued columns
   group when equal (``EXACT_FRACTION`` of the range), measured ones within a fraction of
   the range or a multiple of the median readback spread;
2. every point falls in a cell of one tolerance per factor (:func:`setting_cells`,
   anchored at the factor's smallest value): the tolerance-quantised key;
3. occupied cells that touch (in every measured factor the same or the next cell) form one
   group, unless the group spreads over more than two tolerances in a measured factor (a
   chain of closely spaced settings, a continuum: its points stand alone)
   (:func:`link_cells`, on the distinct cells only, so linear in N);
4. pure error is the pooled within-group sum of squares of the response with covariates
   regressed out within the groups (:func:`pure_error_from_within`), df = N - G - rank.

:class:`SettingCells` accumulates per-cell counts, means and cross products chunk by chunk
(cells grouped by a 64-bit hash of their integer coordinates) and merges exactly, so a
streamed fit applies steps 3 and 4 to the whole data without holding its rows.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import pandas as pd

from .errors import BadInput

#: Measured factor values within this fraction of the factor's range (max - min over the
#: table) of each other are one setting, when the table records no readback spread.
REPLICATE_FRACTION = 0.005
#: With a readback spread ``<factor>_std`` (standard deviation of the samples within a
#: point), values within this many median spreads of each other are one setting.
READBACK_SIGMAS = 3.0
#: Commanded values (``<factor>_set``) and integer-valued columns (labels, the sweep
#: direction, blocks) group when equal to this fraction of their range.
EXACT_FRACTION = 1e-6
#: Relative size (to a covariate's norm) of its part within the groups below which it adds
#: no rank (it does not vary within any group).
COVARIATE_RANK_TOL = 1e-8


def setting_tolerance(
    span: float,
    exact: bool,
    *,
    absolute: float | None = None,
    fraction: float | None = None,
    spread: float | None = None,
) -> float:
    """The tolerance (the factor's units) within which two values are one setting.

    ``exact`` (commanded or integer-valued columns): ``EXACT_FRACTION * span``; else the
    ``absolute`` tolerance when given, else ``fraction * span``, else ``READBACK_SIGMAS *
    spread`` (the median readback standard deviation, when recorded and positive), else
    ``REPLICATE_FRACTION * span``. Never below 1e-12."""
    if exact:
        tol = EXACT_FRACTION * span
    elif absolute is not None:
        tol = float(absolute)
    elif fraction is not None:
        tol = float(fraction) * span
    elif spread is not None and spread > 0:
        tol = READBACK_SIGMAS * float(spread)
    else:
        tol = REPLICATE_FRACTION * span
    return tol if tol > 0 else 1e-12


def setting_cells(x: np.ndarray, lo: float, tol: float, exact: bool) -> np.ndarray:
    """Integer cell of each value: round((x - lo) / tol) for exact columns (equal values
    share it), floor((x - lo) / tol) for measured ones (neighbours are linked later);
    ``lo`` is the factor's smallest finite value over the data. Non-finite x give 0."""
    x = np.asarray(x, dtype=float)
    fin = np.isfinite(x)
    scaled = x - lo if fin.all() else np.where(fin, x, lo) - lo
    scaled /= tol
    cells = np.round(scaled, out=scaled) if exact else np.floor(scaled, out=scaled)
    return cells.astype(np.int64)


def cell_keys(cells: np.ndarray, linked: np.ndarray) -> tuple[np.ndarray, list[int] | None]:
    """One int64 key per row of ``cells`` (n, k), and the key offsets of the touching cells
    (half of them: the graph is undirected), or None when no factor is measured."""
    cells = np.asarray(cells, dtype=np.int64)
    linked = np.asarray(linked, dtype=bool)
    cells = cells - cells.min(axis=0, initial=0)
    span = cells.max(axis=0, initial=0) + 2  # room for the +1 neighbour
    if float(np.prod(span.astype(float))) >= 2.0**62:  # keys would overflow: compress
        # coordinates far apart never touch; a cell whose neighbour is absent keeps its own
        # code, so ranks of (c, c + 1) pairs keep adjacency
        comp = np.empty_like(cells)
        for d in range(cells.shape[1]):
            u = np.unique(cells[:, d])
            gap = np.diff(u) > 1 if linked[d] else np.ones(max(u.size - 1, 0), dtype=bool)
            rank = np.concatenate([[0], np.cumsum(np.where(gap, 2, 1))])
            comp[:, d] = rank[np.searchsorted(u, cells[:, d])]
        cells = comp
        span = cells.max(axis=0, initial=0) + 2
        if float(np.prod(span.astype(float))) >= 2.0**62:
            raise BadInput(
                "replicate groups: too many distinct settings for the tolerance (make"
                " --replicate-tolerance larger or name fewer replicate factors)"
            )
    strides = np.ones(cells.shape[1], dtype=np.int64)
    for d in range(cells.shape[1] - 2, -1, -1):
        strides[d] = strides[d + 1] * span[d + 1]
    key = cells @ strides
    dims = np.flatnonzero(linked)
    if dims.size == 0:
        return key, None
    offsets = []
    for steps in itertools.product((-1, 0, 1), repeat=dims.size):
        if any(steps) and next(s for s in steps if s) > 0:  # the first non-zero step is +1
            offsets.append(int(np.dot(steps, strides[dims])))
    return key, offsets


def never_repeats(coordinate: np.ndarray, exact: bool, counts: np.ndarray | None = None) -> bool:
    """Whether a factor never repeats within its tolerance: no two points share its cell
    and (measured) none lies in the next cell. ``coordinate``: the factor's cell of each
    point, or of each distinct multi-factor cell with its point ``counts``. Then every
    point stands alone (no two points share or touch a cell in every factor)."""
    if counts is not None and np.any(counts > 1):
        return False
    uniq = pd.unique(np.asarray(coordinate))
    if uniq.size < len(coordinate):
        return False
    return exact or not bool(pd.Index(uniq).isin(uniq + 1).any())


def link_cells(
    cells: np.ndarray,
    linked: np.ndarray,
    tol: np.ndarray,
    lo: np.ndarray | None = None,
    hi: np.ndarray | None = None,
    *,
    ranges: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]] | None = None,
) -> np.ndarray:
    """Group label of each of the m distinct occupied ``cells`` (m, k): touching cells are
    one group (connected components); -1 for the cells of a group spreading over more than
    two tolerances in a measured factor (its points stand alone). ``lo`` / ``hi`` (m, k):
    each cell's smallest and largest value of each factor (needed for measured factors),
    or ``ranges(rows)``: those of the given cells (only the cells of linked groups)."""
    cells = np.asarray(cells, dtype=np.int64)
    linked = np.asarray(linked, dtype=bool)
    m = len(cells)
    labels = np.arange(m, dtype=np.int64)
    if m < 2 or not linked.any():
        return labels
    i, j = touching_pairs(cells, linked)
    if not i.size:
        return labels
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    # components among the cells that touch another (each group labelled by its first cell)
    nodes, ends = np.unique(np.concatenate([i, j]), return_inverse=True)
    ends = ends.ravel()
    graph = coo_matrix((np.ones(i.size), (ends[: i.size], ends[i.size :])), shape=(nodes.size,) * 2)
    n_comp, comp = connected_components(graph, directed=False)
    first = np.full(n_comp, m, dtype=np.int64)
    np.minimum.at(first, comp, nodes)
    labels[nodes] = first[comp]
    # only a group of several cells (the nodes') can spread over more than two tolerances
    several = nodes
    lo_s, hi_s = ranges(several) if ranges is not None else (lo[several], hi[several])
    g = n_comp
    chained = np.zeros(g, dtype=bool)
    for d in np.flatnonzero(linked):
        gmin = np.full(g, np.inf)
        gmax = np.full(g, -np.inf)
        np.minimum.at(gmin, comp, lo_s[:, d])
        np.maximum.at(gmax, comp, hi_s[:, d])
        chained |= gmax - gmin > 2.0 * float(tol[d]) * (1 + 1e-9)
    labels[nodes[chained[comp]]] = -1
    return labels


#: Rows sharing a coarse cell of a diagonal grid (:func:`touching_pairs`) are tested pair
#: by pair when at most this many share it; more (dense settings) go to the side-2 grids.
RUN_CAP = 4


def touching_pairs(cells: np.ndarray, linked: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pairs (i, j) of rows of ``cells`` (m, k) that touch (equal in the exact factors, at
    most one cell apart in every measured one), enough to connect every group of touching
    rows: the graph of the pairs has the components of the touching graph.

    Two touching rows share a cell of side L + 1 in one of the L + 1 grids shifted by
    t = 0..L along all L measured factors at once (Chan's shifted grids): along one factor
    the values a and a + 1 are split only by the shift t = L - (a mod (L + 1)), so at most
    L shifts split the pair in some factor and one of the L + 1 keeps it whole. The rows
    sharing a coarse cell are found by one sort of the coarse cells' hashes per grid (a
    hash shared by different coarse cells only adds candidates); those of a run of at most
    :data:`RUN_CAP` rows are tested pair by pair, the rows of longer runs (dense settings)
    are paired among themselves by :func:`_side2_pairs`. A touching pair is either tested
    in the grid that keeps it whole or has both rows there, so the components are exact."""
    cells = np.asarray(cells, dtype=np.int64)
    linked = np.asarray(linked, dtype=bool)
    m, k = cells.shape
    none = np.zeros(0, dtype=np.intp)
    lin = np.flatnonzero(linked)
    if m < 2 or lin.size == 0:
        return _side2_pairs(cells, linked) if m >= 2 else (none, none)
    side = lin.size + 1
    mult = _mix((np.arange(k, dtype=np.uint64) + np.uint64(1)) * _M1) | np.uint64(1)
    cols = np.asfortranarray(cells)  # column by column: no (m, k) temporaries
    code = np.zeros(m, dtype=np.uint64)  # the coarse cells of the grid t = 0, hashed
    rems = []  # each measured factor's cell modulo the side
    for d in range(k):
        col = cols[:, d] - cols[:, d].min()
        if linked[d]:
            q = col // side
            rems.append((col - q * side).astype(np.uint8))
            col = q
        with np.errstate(over="ignore"):
            code += col.view(np.uint64) * mult[d]
    # the grid t steps a measured factor's coarse cell up by one where its remainder is at
    # least side - t; with few factors the code's step is looked up from all the remainders
    table = side**lin.size <= 1 << 16
    if table:
        combo = np.zeros(m, dtype=np.int64)
        for r in rems:
            combo *= side
            combo += r
        combos = np.arange(side**lin.size)
        digits = [(combos // side ** (lin.size - 1 - b)) % side for b in range(lin.size)]
    bits = int(m - 1).bit_length()
    index = np.uint64((1 << bits) - 1)
    rows = np.arange(m, dtype=np.uint64)
    grid = np.empty(m, dtype=np.uint64)
    tagged = np.empty(m, dtype=np.uint64)
    top = np.empty(m, dtype=np.uint64)
    dense = np.zeros(m, dtype=bool)  # rows of a run longer than RUN_CAP in some grid
    out_i, out_j = [], []
    for t in range(side):
        with np.errstate(over="ignore"):
            if table:
                step = np.zeros(combos.size, dtype=np.uint64)
                for r, d in zip(digits, lin, strict=True):
                    step[r >= side - t] += mult[d]
                np.add(code, np.take(step, combo), out=grid)
            else:
                grid[:] = code
                for r, d in zip(rems, lin, strict=True):
                    grid[r >= side - t] += mult[d]
        tagged = _coarse_hash(grid, out=tagged)
        tagged &= ~index
        tagged |= rows
        tagged.sort()
        np.bitwise_and(tagged, ~index, out=top)
        same = np.flatnonzero(top[1:] == top[:-1])  # positions a, a + 1 share a hash
        if not same.size:
            continue
        joined = np.zeros(m, dtype=bool)  # position a shares its hash with a + 1
        joined[same] = True
        inrun = joined.copy()
        inrun[same + 1] = True
        pos = np.flatnonzero(inrun)  # positions in runs of two or more
        cont = np.zeros(pos.size, dtype=bool)
        cont[1:] = joined[pos[1:] - 1]
        run = np.cumsum(~cont) - 1
        length = np.bincount(run)[run]
        who = (tagged[pos] & index).astype(np.intp)
        dense[who[length > RUN_CAP]] = True
        short = length <= RUN_CAP
        for lag in range(1, RUN_CAP):
            a = np.flatnonzero(short[:-lag] & (run[lag:] == run[:-lag]))
            if not a.size:
                break
            out_i.append(who[a])
            out_j.append(who[a + lag])
    i = np.concatenate(out_i) if out_i else none
    j = np.concatenate(out_j) if out_j else none
    touch = np.ones(i.size, dtype=bool)
    for d in range(k):
        gap = np.abs(cols[i, d] - cols[j, d])
        touch &= gap <= 1 if linked[d] else gap == 0
    i, j = i[touch], j[touch]
    if dense.any():
        rows_d = np.flatnonzero(dense)
        di, dj = _side2_pairs(cells[rows_d], linked)
        i, j = np.concatenate([i, rows_d[di]]), np.concatenate([j, rows_d[dj]])
    return i, j


def _side2_pairs(cells: np.ndarray, linked: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`touching_pairs` for dense rows, by 2^L grids of side 2.

    Two cells touch exactly when they share a cell of side 2 in one of the 2^L grids shifted
    by 0 or 1 along each of the L measured factors (along a factor, values c and c + 1 share
    floor(c / 2) or floor((c + 1) / 2)); the rows sharing a coarse cell are found by one sort
    per grid, consecutive ones paired. Coarse cells are hashed (a linear code updated by one
    addition per grid, then :func:`_coarse_hash`); a hash shared by different coarse cells
    is detected and those rows are grouped exactly."""
    cells = np.asarray(cells, dtype=np.int64)
    m, k = cells.shape
    none = np.zeros(0, dtype=np.intp)
    if m < 2:
        return none, none
    c = cells - cells.min(axis=0)
    lin = np.flatnonzero(linked)
    low = c.copy()
    low[:, lin] >>= 1  # every measured factor's coarse cell in the unshifted grid
    mult = _mix((np.arange(k, dtype=np.uint64) + np.uint64(1)) * _M1) | np.uint64(1)
    with np.errstate(over="ignore"):
        code = (low.view(np.uint64) * mult).sum(axis=1, dtype=np.uint64)
        # ... and shifted by one: the code changes by 0 or the factor's multiplier
        step = (((c[:, lin] + 1) >> 1) - low[:, lin]).view(np.uint64) * mult[lin]
    bits = int(m - 1).bit_length()
    index = np.uint64((1 << bits) - 1)
    rows = np.arange(m, dtype=np.uint64)
    shift = np.zeros(k, dtype=np.int64)  # the grid's shift along each factor
    out_i, out_j = [], []

    def coarse(r: np.ndarray) -> np.ndarray:  # the coarse cells of rows r in this grid
        out = c[r].copy()
        out[:, lin] = (out[:, lin] + shift[lin]) >> 1
        return out

    for s in range(1 << lin.size):  # Gray code: one factor's shift changes per grid
        if s:
            b = (s & -s).bit_length() - 1
            shift[lin[b]] = (s ^ (s >> 1)) >> b & 1
            with np.errstate(over="ignore"):
                code = code + step[:, b] if shift[lin[b]] else code - step[:, b]
        tagged = _coarse_hash(code)
        tagged &= ~index
        tagged |= rows
        tagged.sort()
        top = tagged & ~index
        same = np.flatnonzero(top[1:] == top[:-1])
        if not same.size:
            continue
        i = (tagged[same] & index).astype(np.intp)
        j = (tagged[same + 1] & index).astype(np.intp)
        good = np.all(coarse(i) == coarse(j), axis=1)
        if not good.all():  # a hash shared by different coarse cells: group those exactly
            run = np.cumsum(np.r_[True, top[1:] != top[:-1]])
            bad = np.isin(run, run[same[~good]])
            who = (tagged[bad] & index).astype(np.intp)
            _, code_of = np.unique(coarse(who), axis=0, return_inverse=True)
            order = np.argsort(code_of.ravel(), kind="stable")
            twin = np.flatnonzero(np.diff(code_of.ravel()[order]) == 0)
            i = np.concatenate([i[good], who[order[twin]]])
            j = np.concatenate([j[good], who[order[twin + 1]]])
        out_i.append(i)
        out_j.append(j)
    if not out_i:
        return none, none
    return np.concatenate(out_i), np.concatenate(out_j)


def _coarse_hash(code: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """The coarse cells' linear code made non-linear (one xor-shift and one multiply: the
    top bits of the result order the cells); ``out``: where to write it."""
    out = np.right_shift(code, np.uint64(29), out=out)
    np.bitwise_xor(out, code, out=out)
    with np.errstate(over="ignore"):
        return np.multiply(out, _M2, out=out)


def pure_error_from_within(within: np.ndarray, norms: np.ndarray, df: int) -> tuple[float, int]:
    """(SS_pe, df_pe) from the pooled within-group cross products ``within`` of
    [response, covariates] (v - group mean, summed over groups) and ``df`` = N - G.

    The covariates are regressed out of the response within the groups (Frisch-Waugh):
    SS_pe = W_yy - w_cy' W_cc^-1 w_cy over the covariates that vary within the groups
    (their residual, after the covariates before them, above ``COVARIATE_RANK_TOL`` of
    their ``norms``, the root sum of squares over the points), and df_pe falls by their
    number. (0, 0) when no degree of freedom is left."""
    W = 0.5 * (np.asarray(within, dtype=float) + np.asarray(within, dtype=float).T)
    ss = float(W[0, 0])
    q = W.shape[0] - 1
    if q and df > 0:
        ref = np.where(np.asarray(norms, dtype=float) > 0, norms, 1.0)
        keep = _varying(W[1:, 1:], ref)
        if keep.any():
            sub = W[1:, 1:][np.ix_(keep, keep)]
            good = _varying(sub, ref[keep])  # again on the kept ones, as QR twice
            idx = np.flatnonzero(keep)[good]
            w_cc, w_cy = W[1:, 1:][np.ix_(idx, idx)], W[1:, 0][idx]
            coef = np.linalg.lstsq(w_cc, w_cy, rcond=None)[0]
            ss = float(max(ss - w_cy @ coef, 0.0))
            df -= int(idx.size)
    if df <= 0:
        return 0.0, 0
    return ss, int(df)


def _varying(w_cc: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """Covariates whose within-group part, after those before them, is above the rank
    tolerance: |R_jj| of R'R = W_cc (a QR of any B with B'B = W_cc)."""
    lam, V = np.linalg.eigh(0.5 * (w_cc + w_cc.T))
    B = np.sqrt(np.clip(lam, 0.0, None))[:, None] * V.T
    R = np.linalg.qr(B, mode="r")
    return np.abs(np.diag(R)) > COVARIATE_RANK_TOL * ref


# -- streaming: mergeable per-cell moments ----------------------------------------------------
_M1 = np.uint64(0x9E3779B97F4A7C15)
_M2 = np.uint64(0xBF58476D1CE4E5B9)
_M3 = np.uint64(0x94D049BB133111EB)


def _mix(h: np.ndarray) -> np.ndarray:
    """The splitmix64 finaliser (a bijection of uint64)."""
    h = (h ^ (h >> np.uint64(30))) * _M2
    h = (h ^ (h >> np.uint64(27))) * _M3
    return h ^ (h >> np.uint64(31))


def key_hash(keys: np.ndarray) -> np.ndarray:
    """A 64-bit hash of each row of integer ``keys`` (N, k): rows are grouped by a 1-D sort
    instead of a sort of rows (the keys themselves are compared to rule out a collision)."""
    k = np.asarray(keys, dtype=np.int64).view(np.uint64)  # column by column: any order
    h = np.full(k.shape[0], np.uint64(0x243F6A8885A308D3))
    with np.errstate(over="ignore"):
        for j in range(k.shape[1]):
            h = _mix(h * _M1 + k[:, j])
    return h.view(np.int64)


def _member(h: np.ndarray, sorted_values: np.ndarray) -> np.ndarray:
    """Which entries of ``h`` are among ``sorted_values`` (sorted, unique; few)."""
    i = np.clip(np.searchsorted(sorted_values, h), 0, max(sorted_values.size - 1, 0))
    return sorted_values[i] == h if sorted_values.size else np.zeros(h.size, dtype=bool)


#: At most this many occupied cells (distinct settings) are tracked by default.
CELL_CAP = 1 << 20
#: The per-cell arrays of :class:`SettingCells`, in the order :meth:`SettingCells._grouped`
#: takes them.
_CELL_FIELDS = ("cells", "count", "mean", "m2", "lo", "hi")


class _Grouping:
    """The groups of occupied cells and their pooled moments (steps 3 and 4 of the rule),
    from ``cells`` (m, k), ``count`` (m,), ``sumsq``, ``lost`` and ``take`` (the rows of
    the other per-cell arrays); a cell may be listed more than once (in several parts of
    :class:`CellParts`): equal cells touch, so they are one group, pooled alike."""

    cells: np.ndarray
    count: np.ndarray
    sumsq: np.ndarray
    lost: str | None
    repeated: bool = False  # a cell may be listed more than once

    def take(self, field: str, rows: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def groups(self, linked: np.ndarray, tol: np.ndarray) -> np.ndarray:
        """Group label of each cell (:func:`link_cells`; -1: its points stand alone); when
        some factor never repeats (:func:`never_repeats`) every cell is its own group."""
        linked = np.asarray(linked, dtype=bool)
        for d in range(self.cells.shape[1]):
            if never_repeats(self.cells[:, d], not linked[d], self.count):
                return np.arange(len(self.count), dtype=np.int64)
        if not linked.any() and self.repeated:  # no linking: equal cells of two parts
            return np.unique(self.cells, axis=0, return_inverse=True)[1].ravel().astype(np.int64)
        return link_cells(
            self.cells, linked, tol, ranges=lambda r: (self.take("lo", r), self.take("hi", r))
        )

    def group_moments(
        self, linked: np.ndarray, tol: np.ndarray, *, singles: bool = True
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(count, mean (G, m), pooled within-group cross products (m, m)) of the groups;
        the cells of chained groups are left out (their points stand alone), and without
        ``singles`` the groups of one point (which add nothing to the pure error)."""
        labels = self.groups(linked, tol)
        keep = labels >= 0
        if not singles:
            cells_in = np.bincount(labels[keep], minlength=len(labels))
            keep &= (self.count > 1) | (cells_in[np.where(keep, labels, 0)] > 1)
        inv, uniq = pd.factorize(labels[keep])
        rows = np.flatnonzero(keep)
        cnt_in, mean_in = self.count[rows], self.take("mean", rows)
        g, m = uniq.size, mean_in.shape[1]
        cnt = np.bincount(inv, weights=cnt_in, minlength=g)
        mean = (
            np.column_stack(
                [np.bincount(inv, weights=cnt_in * mean_in[:, j], minlength=g) for j in range(m)]
            ).reshape(g, m)
            / np.where(cnt > 0, cnt, 1.0)[:, None]
        )
        d = (mean_in - mean[inv]) * np.sqrt(cnt_in)[:, None]
        within = self.take("m2", rows).sum(axis=0) + d.T @ d
        return cnt, mean, within

    def pure_error(self, linked: np.ndarray, tol: np.ndarray) -> tuple[float, int]:
        """(SS_pe, df_pe) of the first value with the others (covariates) regressed out
        within the groups, as :func:`tunnelsid.data.pure_error`; (0, 0) when lost."""
        if self.lost or not len(self.count):
            return 0.0, 0
        cnt, _, within = self.group_moments(linked, tol, singles=False)
        df = int(round(cnt.sum())) - len(cnt)
        return pure_error_from_within(within, np.sqrt(self.sumsq[1:]), df)

    def group_means(self, linked: np.ndarray, tol: np.ndarray) -> np.ndarray | None:
        """The mean of the first value in each group (a factor's levels), or None when a
        group was chained (its points' own values are not kept) or cells were lost."""
        if self.lost:
            return None
        labels = self.groups(linked, tol)
        if (labels < 0).any():
            return None
        _, mean, _ = self.group_moments(linked, tol)
        return mean[:, 0]


@dataclass
class SettingCells(_Grouping):
    """Per occupied cell (the tolerance-quantised key of :func:`setting_cells`): its
    coordinates, count, the mean of values v (the response, then covariates), their
    within-cell cross products, and the smallest and largest grouping value per factor.
    Cells are keyed by a hash of their coordinates (:func:`key_hash`); ``merge`` adds
    another chunk's cells exactly (Chan's update). ``lost`` says why cells stopped being
    tracked: more than ``cap`` of them (bounded memory), or a hash collision."""

    hash: np.ndarray  # (G,) int64, unique (in no order)
    cells: np.ndarray  # (G, k) int64 coordinates
    count: np.ndarray  # (G,)
    mean: np.ndarray  # (G, m)
    m2: np.ndarray  # (G, m, m) sum over the cell of (v - mean)(v - mean)'
    lo: np.ndarray  # (G, k)
    hi: np.ndarray  # (G, k)
    sumsq: np.ndarray  # (m,) sum of v^2 over every point given (covariate norms)
    lost: str | None = None
    cap: int = CELL_CAP

    @classmethod
    def of(
        cls, cells: np.ndarray, values: np.ndarray, x: np.ndarray, cap: int = CELL_CAP
    ) -> SettingCells:
        """The cells of points with coordinates ``cells`` (n, k), values ``values`` (n, m)
        and grouping values ``x`` (n, k). Few possible cells (the coordinates' box holds at
        most 2 n): the points are added up by the cell's index in the box, else grouped by
        a sort of their cells' hashes."""
        cells = np.asarray(cells, dtype=np.int64).reshape(len(cells), -1)
        n, k = cells.shape
        v = np.asarray(values, dtype=float).reshape(n, -1)
        x = np.asarray(x, dtype=float).reshape(n, k)
        m = v.shape[1]
        sumsq = (v * v).sum(0)
        if n == 0:
            return cls._grouped(cells, np.ones(0), v, None, x, x, sumsq, cap)
        c0 = cells.min(axis=0)
        span = cells.max(axis=0) - c0 + 1
        if float(np.prod(span.astype(float))) > 2.0 * n:
            return cls._grouped(cells, np.ones(n), v, None, x, x, sumsq, cap)
        box = (cells - c0) @ np.cumprod(np.r_[1, span[:0:-1]])[::-1]  # row-major index
        size = int(np.prod(span))
        cnt = np.bincount(box, minlength=size).astype(float)
        occupied = np.flatnonzero(cnt)
        if occupied.size > cap:
            return cls.untracked(f"more than {cap} distinct settings", k, m)
        safe = np.where(cnt > 0, cnt, 1.0)
        sums = np.column_stack([np.bincount(box, v[:, j], size) for j in range(m)])
        d = v - np.take(sums / safe[:, None], box, axis=0)  # two passes: exact deviations
        m2 = np.empty((occupied.size, m, m))
        for i in range(m):
            for j in range(i, m):
                m2[:, i, j] = m2[:, j, i] = np.bincount(box, d[:, i] * d[:, j], size)[occupied]
        lo, hi = np.full((size, k), np.inf), np.full((size, k), -np.inf)
        for j in range(k):
            np.minimum.at(lo[:, j], box, x[:, j])
            np.maximum.at(hi[:, j], box, x[:, j])
        mean = sums[occupied] / cnt[occupied, None]
        cnt, lo, hi = cnt[occupied], lo[occupied], hi[occupied]
        coords = np.column_stack(np.unravel_index(occupied, tuple(span))) + c0
        return cls._grouped(coords, cnt, mean, m2, lo, hi, sumsq, cap)

    @classmethod
    def _grouped(cls, cells, cnt_in, mean_in, m2_in, lo, hi, sumsq, cap, *, h=None):
        """The cells of rows (cells, counts, means, cross products ``m2_in``, None for
        single points, and value ranges) that may repeat a cell; ``h``: the cells' hashes
        (else computed). Rows are grouped by hash, the cells compared to rule out a
        collision (then the cells are lost); rows that repeat no cell are kept as they are,
        in no order (nothing to add up: scattered settings cost one sort of the hashes)."""
        h = key_hash(cells) if h is None else h
        k, m = cells.shape[1], mean_in.shape[1]
        hs = np.sort(h)
        first = np.ones(hs.size, dtype=bool)
        first[1:] = hs[1:] != hs[:-1]
        g = int(np.count_nonzero(first))
        if g > cap:
            return cls.untracked(f"more than {cap} distinct settings", k, m)
        if g == hs.size:
            m2 = np.zeros((hs.size, m, m)) if m2_in is None else m2_in
            return cls(h, cells, cnt_in, mean_in, m2, lo, hi, sumsq, cap=cap)
        twice = np.unique(hs[1:][~first[1:]])  # the hashes of rows that repeat a cell
        rep = _member(h, twice) if 8 * twice.size < hs.size else None
        if rep is not None and 4 * np.count_nonzero(rep) < hs.size:
            # few rows repeat a cell: add those up, keep the others as they are
            m2 = np.zeros((hs.size, m, m)) if m2_in is None else m2_in
            rows = cls(h, cells, cnt_in, mean_in, m2, lo, hi, sumsq, cap=cap)
            return cls._few_repeats([rows], rep, sumsq, cap)
        order = np.argsort(h)
        starts = np.flatnonzero(first)

        def sort(v: np.ndarray) -> np.ndarray:  # rows in hash order (take: a fast gather)
            return np.take(v, order, axis=0)

        inv = np.empty(hs.size, dtype=np.int64)
        inv[order] = np.cumsum(first) - 1
        lead_cells = np.take(cells, order[starts], axis=0)  # one row of each cell
        if not np.array_equal(np.take(lead_cells, inv, axis=0), cells):
            return cls.untracked("a hash collision between two settings", k, m)

        def total(v: np.ndarray) -> np.ndarray:  # sums over each cell's rows
            return np.add.reduceat(sort(v), starts, axis=0)

        cnt = total(cnt_in)
        mean = total(cnt_in[:, None] * mean_in) / cnt[:, None]
        # Chan's pairwise update: M2 = sum M2_parts + sum_parts n_i (mean_i - mean)(...)'
        d = (mean_in - np.take(mean, inv, axis=0)) * np.sqrt(cnt_in)[:, None]
        outer = d[:, :, None] * d[:, None, :]
        m2 = total(outer if m2_in is None else m2_in + outer)
        glo = np.minimum.reduceat(sort(lo), starts, axis=0)
        ghi = np.maximum.reduceat(sort(hi), starts, axis=0)
        return cls(hs[starts], lead_cells, cnt, mean, m2, glo, ghi, sumsq, cap=cap)

    @classmethod
    def untracked(cls, why: str, k: int = 1, m: int = 1) -> SettingCells:
        e = np.zeros(0)
        return cls(
            e.astype(np.int64),
            np.zeros((0, k), dtype=np.int64),
            e,
            np.zeros((0, m)),
            np.zeros((0, m, m)),
            np.zeros((0, k)),
            np.zeros((0, k)),
            np.zeros(m),
            why,
        )

    @staticmethod
    def distinct(parts: list[SettingCells]) -> int:
        """How many distinct cells ``parts`` hold together (their hashes counted)."""
        if not parts:
            return 0
        both = np.sort(np.concatenate([c.hash for c in parts]))
        return int(both.size and 1 + np.count_nonzero(both[1:] != both[:-1]))

    def merge(self, other: SettingCells) -> SettingCells:
        return SettingCells.merge_all([self, other])

    @staticmethod
    def merge_all(parts: Sequence[SettingCells]) -> SettingCells:
        """The cells of ``parts`` (in order) together, grouped by hash and copied once;
        untracked (the first part's reason) when a part is, or beyond the cap."""
        first = parts[0]
        k, m = first.cells.shape[1], first.mean.shape[1]
        lost = next((p.lost for p in parts if p.lost), None)
        if lost:
            return SettingCells.untracked(lost, k, m)
        if len(parts) == 1:
            return first
        cap = first.cap
        sumsq = sum(p.sumsq for p in parts)
        h = np.concatenate([p.hash for p in parts])
        hs = np.sort(h)
        again = hs[1:] == hs[:-1]
        if h.size - int(np.count_nonzero(again)) > cap:
            return SettingCells.untracked(f"more than {cap} distinct settings", k, m)
        if not again.any():  # no cell in two parts
            return SettingCells._joined(parts, [None] * len(parts), None, sumsq, cap)
        rep = _member(h, np.unique(hs[1:][again]))
        if 4 * np.count_nonzero(rep) < h.size:
            return SettingCells._few_repeats(parts, rep, sumsq, cap)
        every = SettingCells._joined(parts, [None] * len(parts), None, sumsq, cap)
        return SettingCells._grouped(
            *(getattr(every, f) for f in _CELL_FIELDS), sumsq, cap, h=every.hash
        )

    @classmethod
    def _few_repeats(
        cls, parts: Sequence[SettingCells], rep: np.ndarray, sumsq: np.ndarray, cap: int
    ) -> SettingCells:
        """``parts`` (their rows in order) whose rows ``rep`` share cells with others: those
        added up (:meth:`_grouped`), the others kept as they are."""
        ends = np.cumsum([len(p.hash) for p in parts])[:-1]
        masks = np.split(rep, ends)
        few = cls._joined(parts, masks, None, sumsq, cap)
        added = cls._grouped(*(getattr(few, f) for f in _CELL_FIELDS), sumsq, cap, h=few.hash)
        if added.lost:
            return added
        return cls._joined(parts, [~r for r in masks], added, sumsq, cap)

    @classmethod
    def _joined(
        cls,
        parts: Sequence[SettingCells],
        keep: Sequence[np.ndarray | None],
        added: SettingCells | None,
        sumsq: np.ndarray,
        cap: int,
    ) -> SettingCells:
        """The rows ``keep`` (a mask per part, None: all) of ``parts``, then ``added``'s,
        written once into new arrays (no hash is looked at)."""
        tail = [] if added is None else [added]
        rows = [None if w is None else np.flatnonzero(w) for w in keep]
        sizes = [len(p.hash) if r is None else r.size for p, r in zip(parts, rows, strict=True)]
        total = sum(sizes) + sum(len(a.hash) for a in tail)
        out = []
        for f in ("hash", *_CELL_FIELDS):
            like = getattr(parts[0], f)
            arr = np.empty((total, *like.shape[1:]), dtype=like.dtype)
            a = 0
            for p, r, size in zip(parts, rows, sizes, strict=True):
                if r is None:
                    arr[a : a + size] = getattr(p, f)
                else:  # a gather of whole rows
                    np.take(getattr(p, f), r, axis=0, out=arr[a : a + size])
                a += size
            for t in tail:
                arr[a:] = getattr(t, f)
            out.append(arr)
        return cls(*out, sumsq, cap=cap)

    def row_groups(self, cells: np.ndarray, linked: np.ndarray, tol: np.ndarray) -> np.ndarray:
        """The group label of rows with coordinates ``cells`` (n, k) among these cells (-1:
        the row stands alone, or its cell is not one of them)."""
        labels = self.groups(linked, tol)
        h1 = key_hash(np.asarray(cells, dtype=np.int64).reshape(len(cells), -1))
        order = np.argsort(self.hash)
        hs = self.hash[order]
        i = np.clip(np.searchsorted(hs, h1), 0, max(len(hs) - 1, 0))
        found = hs[i] == h1 if len(hs) else np.zeros(len(h1), dtype=bool)
        return np.where(found, labels[order[i]] if len(hs) else -1, -1)

    def take(self, field: str, rows: np.ndarray) -> np.ndarray:
        """The ``rows`` of one per-cell array (``lo``, ``hi``, ``mean``, ``m2``)."""
        return getattr(self, field)[rows]


@dataclass
class CellParts(_Grouping):
    """:class:`SettingCells` of consecutive chunks, merged lazily: :meth:`merge` lists the
    parts, concatenated and grouped once (:meth:`SettingCells.merge_all`) when together
    they hold more than the cap of cells (bounded memory) or when :meth:`total` is asked
    for, instead of at every merge of an ordered tree of chunks. The groups and the pure
    error (:class:`_Grouping`) are found on the parts as they are: only the cells'
    coordinates and counts are concatenated, the other values gathered for the cells of
    groups; a cell in several parts is one group with itself, pooled as merged cells."""

    parts: list[SettingCells]

    @property
    def repeated(self) -> bool:  # type: ignore[override]
        """Whether a cell may be listed more than once (in two parts)."""
        return len(self.parts) > 1

    @property
    def lost(self) -> str | None:  # type: ignore[override]
        """Why the cells are not tracked (the first part's reason), or None."""
        return next((p.lost for p in self.parts if p.lost), None)

    def merge(self, other: CellParts) -> CellParts:
        parts = self.parts + other.parts
        if any(p.lost for p in parts) or sum(len(p.hash) for p in parts) > parts[0].cap:
            parts = [SettingCells.merge_all(parts)]
        return CellParts(parts)

    def total(self) -> SettingCells:
        """All the parts' cells as one :class:`SettingCells`."""
        return SettingCells.merge_all(self.parts)

    @cached_property
    def cells(self) -> np.ndarray:  # type: ignore[override]
        if len(self.parts) == 1:
            return self.parts[0].cells
        k = self.parts[0].cells.shape[1]
        out = np.empty((sum(len(p.hash) for p in self.parts), k), dtype=np.int64, order="F")
        for (a, b), p in zip(self._spans, self.parts, strict=True):
            out[a:b] = p.cells
        return out

    @cached_property
    def count(self) -> np.ndarray:  # type: ignore[override]
        return np.concatenate([p.count for p in self.parts])

    @property
    def sumsq(self) -> np.ndarray:  # type: ignore[override]
        return sum(p.sumsq for p in self.parts)

    @cached_property
    def _spans(self) -> list[tuple[int, int]]:
        ends = np.cumsum([len(p.hash) for p in self.parts])
        return list(zip(np.r_[0, ends[:-1]].tolist(), ends.tolist(), strict=True))

    def take(self, field: str, rows: np.ndarray) -> np.ndarray:
        """The ``rows`` (of the parts listed in order) of one per-cell array."""
        if len(self.parts) == 1:
            return self.parts[0].take(field, rows)
        like = getattr(self.parts[0], field)
        out = np.empty((len(rows), *like.shape[1:]), dtype=like.dtype)
        for (a, b), p in zip(self._spans, self.parts, strict=True):
            sel = (rows >= a) & (rows < b)
            out[sel] = getattr(p, field)[rows[sel] - a]
        return out
