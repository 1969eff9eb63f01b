"""D-, I- and A-optimal exact designs by coordinate exchange (Meyer & Nachtsheim, 1995).

Each pass visits every run and every factor and moves that one coordinate to the value that
most improves the criterion: a level for a discrete factor, else the best of a grid over the
feasible interval (the box cut by the linear constraints at that point), refined by two
finer local grids. Repeated points are allowed (I-optimal designs need centre replicates).
Random restarts; the best design is kept.

Replacing run f_o by f_n in M = X'X with A = M^-1, d_n = f_n'A f_n, d_o = f_o'A f_o and
d_on = f_o'A f_n:

- D: det(M') / det(M) = (1 + d_n)(1 - d_o) + d_on^2                 (Fedorov's delta)
- I/A: trace(W M'^-1) = trace(W A) - a_n'W a_n / (1 + d_n) + v'W v / (1 - d_o + d_on^2 / (1 + d_n))
  with a_n = A f_n, v = A f_o - a_n d_on / (1 + d_n) (two Sherman-Morrison steps); W = M_R
  (region moments) for I, the identity for A.

Hard-to-change factors are moved one whole plot at a time (every run of the plot together).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import BadInput
from .coded import CodedModel
from .space import FactorSpace

CRITERIA = ("d", "i", "a")
_LOCAL = np.linspace(-1.0, 1.0, 9)  # local refinement grid, in units of the current width
_RIDGE = 1e-8  # keeps A defined for a singular random start; negligible against X'X ~ N


@dataclass
class ExchangeResult:
    U: np.ndarray  # coded runs (new ones only)
    value: float  # criterion: -ln det(X'X) for D, trace(W (X'X)^-1) for I and A
    starts: int
    passes: int


def criterion_value(M: np.ndarray, criterion: str, W: np.ndarray | None) -> float:
    """-ln det M (D) or trace(W M^-1) (I, A); +inf when M is singular."""
    if criterion == "d":
        sign, ld = np.linalg.slogdet(M)
        return -float(ld) if sign > 0 else np.inf
    try:
        L = np.linalg.cholesky(M)
    except np.linalg.LinAlgError:
        return np.inf
    Minv = np.linalg.inv(L).T @ np.linalg.inv(L)
    return float(np.trace(Minv if W is None else W @ Minv))


_GRID = {21: np.linspace(-1.0, 1.0, 21)}  # constant: the default coordinate grid


def _full_grid(n_grid: int) -> np.ndarray:
    return _GRID[n_grid] if n_grid in _GRID else np.linspace(-1.0, 1.0, n_grid)


def _candidates(space: FactorSpace, u: np.ndarray, j: int, n_grid: int) -> np.ndarray:
    f = space.factors[j]
    if f.is_discrete:
        return f.coded_levels
    lo, hi = space.interval(u, j)
    if hi < lo:
        return np.array([u[j]])
    if lo == -1.0 and hi == 1.0 and n_grid % 2:
        return _full_grid(n_grid)  # holds -1, 0 and 1 already
    base = np.linspace(lo, hi, n_grid)
    fixed = np.array([-1.0, 0.0, 1.0])
    return np.unique(np.r_[base, fixed[(fixed >= lo) & (fixed <= hi)]])


class _Exchanger:
    """State of one coordinate-exchange run: runs U, information M, its inverse A."""

    def __init__(self, model, space, U, criterion, W, fixed_M, whole_plot, n_grid):
        self.model, self.space, self.U = model, space, U
        self.criterion, self.W, self.n_grid = criterion, W, n_grid
        self.fixed_M = fixed_M
        self.F = model(U)
        self.whole_plot = whole_plot
        self.htc = [j for j, f in enumerate(space.factors) if f.hard_to_change]
        self.etc = [j for j in range(space.k) if j not in self.htc or whole_plot is None]
        self.refresh()

    def refresh(self) -> None:
        p = self.model.p
        self.M = self.F.T @ self.F + self.fixed_M + _RIDGE * np.eye(p)
        self.A = np.linalg.inv(self.M)
        self._value = criterion_value(self.M, self.criterion, self.W)

    def value(self) -> float:
        return self._value

    def gains(self, f_o: np.ndarray, Fn: np.ndarray) -> np.ndarray:
        """Improvement of the criterion (larger is better) for replacing f_o by each row of Fn."""
        A = self.A
        a_o = A @ f_o
        a_n = Fn @ A
        d_o = float(f_o @ a_o)
        d_n = np.einsum("ij,ij->i", a_n, Fn)
        d_on = a_n @ f_o
        ratio = (1 + d_n) * (1 - d_o) + d_on**2
        bad = ratio <= 1e-10
        if self.criterion == "d":
            g = np.log(np.where(bad, 1.0, ratio))
        else:
            W = self.W
            v = a_o[None, :] - a_n * (d_on / (1 + d_n))[:, None]
            denom = 1 - d_o + d_on**2 / (1 + d_n)
            if W is None:
                t1 = np.einsum("ij,ij->i", a_n, a_n)
                t2 = np.einsum("ij,ij->i", v, v)
            else:
                t1 = np.einsum("ij,jk,ik->i", a_n, W, a_n)
                t2 = np.einsum("ij,jk,ik->i", v, W, v)
            g = t1 / (1 + d_n) - t2 / np.where(bad, 1.0, denom)
        g[bad] = -np.inf
        return g

    def accept(self, i: int, u_new: np.ndarray, gain: float) -> None:
        f_new = self.model(u_new[None, :])[0]
        f_old = self.F[i].copy()
        self.U[i] = u_new
        self.F[i] = f_new
        self.M += np.outer(f_new, f_new) - np.outer(f_old, f_old)
        self.A = np.linalg.inv(self.M)
        self._value -= gain

    def row_pass(self, i: int, width: float | None) -> bool:
        """Best single-coordinate move of run i (grid, or local grid of half-width ``width``)."""
        u = self.U[i]
        cands, cols = [], []
        for j in self.etc:
            f = self.space.factors[j]
            if width is None:
                c = _candidates(self.space, u, j, self.n_grid)
            else:
                if f.is_discrete:
                    continue
                lo, hi = self.space.interval(u, j)
                c = np.clip(u[j] + width * _LOCAL, lo, hi)
            c = c[np.abs(c - u[j]) > 1e-12]
            if c.size:
                cands.append(c)
                cols.append(np.full(c.size, j))
        if not cands:
            return False
        vals, js = np.concatenate(cands), np.concatenate(cols)
        Un = np.repeat(u[None, :], len(vals), axis=0)
        Un[np.arange(len(vals)), js] = vals
        ok = self.space.feasible(Un)
        if not ok.any():
            return False
        Un = Un[ok]
        g = self.gains(self.F[i], self.model(Un))
        b = int(np.argmax(g))
        if g[b] > 1e-10 * max(1.0, abs(self.value())):
            self.accept(i, Un[b].copy(), float(g[b]))
            return True
        return False

    def point_pass(self, i: int, C: np.ndarray, FC: np.ndarray) -> bool:
        """Fedorov exchange: replace run i by the best point of the candidate list C."""
        g = self.gains(self.F[i], FC)
        b = int(np.argmax(g))
        if g[b] > 1e-10 * max(1.0, abs(self.value())):
            self.accept(i, C[b].copy(), float(g[b]))
            return True
        return False

    def plot_pass(self, w: int) -> bool:
        """Move one hard-to-change coordinate of every run of whole plot ``w``."""
        rows = np.flatnonzero(self.whole_plot == w)
        improved = False
        for j in self.htc:
            u0 = self.U[rows[0]]
            f = self.space.factors[j]
            if f.is_discrete:
                cands = f.coded_levels
            else:
                lo, hi = -1.0, 1.0
                for r in rows:
                    a, b = self.space.interval(self.U[r], j)
                    lo, hi = max(lo, a), min(hi, b)
                cands = np.unique(
                    np.r_[np.linspace(lo, hi, self.n_grid), 0.0 if lo <= 0 <= hi else lo]
                )
            base = self.value()
            best, best_c = base, None
            for c in cands:
                if abs(c - u0[j]) < 1e-12:
                    continue
                Un = self.U[rows].copy()
                Un[:, j] = c
                if not self.space.feasible(Un).all():
                    continue
                Fn = self.model(Un)
                M = self.M - self.F[rows].T @ self.F[rows] + Fn.T @ Fn
                val = criterion_value(M, self.criterion, self.W)
                if val < best - 1e-10 * max(1.0, abs(best)):
                    best, best_c = val, c
            if best_c is not None:
                self.U[rows, j] = best_c
                self.F[rows] = self.model(self.U[rows])
                self.refresh()
                improved = True
        return improved


def _start(
    space: FactorSpace, n: int, rng: np.random.Generator, whole_plot: np.ndarray | None
) -> np.ndarray:
    U = space.sample(n, rng, quasi=False)
    if whole_plot is None:
        return U
    htc = [j for j, f in enumerate(space.factors) if f.hard_to_change]
    for w in np.unique(whole_plot):
        rows = np.flatnonzero(whole_plot == w)
        for _ in range(200):
            centre = space.sample(1, rng, quasi=False)[0]
            trial = space.sample(4 * len(rows) + 16, rng, quasi=False)
            trial[:, htc] = centre[htc]
            trial = trial[space.feasible(trial)]
            if len(trial) >= len(rows):
                U[rows] = trial[: len(rows)]
                break
        else:
            raise BadInput("split-plot: cannot place whole plots inside the constraints")
    return U


def coordinate_exchange(
    model: CodedModel,
    space: FactorSpace,
    n: int,
    criterion: str = "d",
    *,
    rng: np.random.Generator,
    starts: int = 8,
    W: np.ndarray | None = None,
    fixed: np.ndarray | None = None,
    whole_plot: np.ndarray | None = None,
    n_grid: int = 21,
    max_passes: int = 30,
    candidates: np.ndarray | None = None,
) -> ExchangeResult:
    """An exact ``n``-run design optimal for ``criterion`` (d, i or a) by coordinate exchange.

    ``fixed``: coded runs already in the matrix (augmentation); they count in X'X but do not
    move. ``whole_plot``: a whole-plot label per new run; hard-to-change factors then take
    one value per whole plot. ``W``: region moments for the I criterion.
    """
    criterion = criterion.lower()
    if criterion not in CRITERIA:
        raise BadInput(f"criterion {criterion!r}: expected one of d, i, a")
    if criterion == "i" and W is None:
        raise BadInput("criterion i needs the region moments W")
    p = model.p
    fixed_M = np.zeros((p, p)) if fixed is None or not len(fixed) else model(fixed).T @ model(fixed)
    n_fixed = 0 if fixed is None else len(fixed)
    if n + n_fixed < p:
        raise BadInput(f"design: {n + n_fixed} runs are fewer than the {p} model parameters")
    if whole_plot is not None and not space.hard_to_change:
        whole_plot = None
    if candidates is None:
        candidates = default_candidates(model, space)
    seeds: list[np.ndarray] = []
    C = candidates if len(candidates) and whole_plot is None else None
    if C is not None:
        # phase 1: many cheap point-exchange (Fedorov) searches over the candidate list,
        # from random subsets of it; the best few seed the coordinate exchange
        FC = model(C)
        found = []
        for _ in range(4 * max(1, starts)):
            pick = rng.choice(len(C), n, replace=len(C) < n)
            ex = _Exchanger(model, space, C[pick].copy(), criterion, W, fixed_M, None, n_grid)
            for _ in range(max_passes):
                moved = False
                for i in rng.permutation(n):
                    moved |= ex.point_pass(int(i), C, FC)
                ex.refresh()
                if not moved:
                    break
            found.append((ex.value(), ex.U.copy()))
        found.sort(key=lambda t: t[0])
        seeds = [u for _, u in found[: max(1, starts // 2)]]
    best: ExchangeResult | None = None
    for s in range(max(1, starts)):
        U0 = seeds[s] if s < len(seeds) else _start(space, n, rng, whole_plot)
        ex = _Exchanger(model, space, U0, criterion, W, fixed_M, whole_plot, n_grid)
        passes = 0
        while passes < max_passes:
            passes += 1
            changed = False
            if whole_plot is not None:
                for w in rng.permutation(np.unique(whole_plot)):
                    changed |= ex.plot_pass(int(w))
            for i in rng.permutation(n):
                while ex.row_pass(int(i), None):
                    changed = True
            if not changed:
                # polish continuous coordinates on finer local grids
                width = 2.0 / (n_grid - 1)
                for _ in range(3):
                    for i in range(n):
                        changed |= ex.row_pass(i, width)
                    width /= 4.0
                ex.refresh()
                if not changed:
                    break
            ex.refresh()
            if passes >= 2 and not np.isfinite(
                criterion_value(ex.F.T @ ex.F + fixed_M, criterion, W)
            ):
                break  # still singular after two passes: this start cannot estimate the model
        M = ex.F.T @ ex.F + fixed_M
        value = criterion_value(M, criterion, W)
        if best is None or value < best.value:
            best = ExchangeResult(ex.U.copy(), value, s + 1, passes)
    assert best is not None
    if not np.isfinite(best.value):
        raise BadInput(
            "design: no start reached a matrix that estimates the model; "
            "the region or the levels cannot support these terms"
        )
    best.U = _tidy(best.U)
    return best


def _tidy(U: np.ndarray) -> np.ndarray:
    """Snap coordinates within 1e-9 of -1, 0 or 1 exactly there (so replicates are exact)."""
    U = U.copy()
    for v in (-1.0, 0.0, 1.0):
        U[np.abs(U - v) < 1e-9] = v
    return U


def default_candidates(model: CodedModel, space: FactorSpace, limit: int = 5000) -> np.ndarray:
    """Candidate list for point exchange: the product of Lobatto points and 0 (levels for
    discrete factors) inside the constraints, plus the vertices of the cut box."""
    from .merit import factor_points

    per = [
        p if f.is_discrete else np.unique(np.r_[p, 0.0])
        for p, f in zip(
            (factor_points(model, space, j, dense=False) for j in range(space.k)),
            space.factors,
            strict=True,
        )
    ]
    if float(np.prod([len(p) for p in per])) > limit:
        return np.empty((0, space.k))
    pts = [space.grid(per)]
    if space.constraints:
        pts.append(space.vertices())
    return np.unique(np.round(np.concatenate(pts), 12), axis=0)
