"""The missing-effect search: candidate families, greedy refits, partial F tests.

Everything is a pure function of a point table (DataFrame) and the model's terms.

A *family* is one physical effect (an interaction of two factors, a break in one factor, a
recorded covariate, the sweep direction, a block label, ...) holding candidate *groups* of
terms. Within a family, groups are added greedily to the model's terms while the predicted
squared error falls (``PSE = RSS/N + 2 sigma_max^2 p / N``, one sigma_max^2 for all families)
and the group's partial F exceeds ``f_enter``. The family's final group is tested by the
partial F

    F = ((RSS_0 - RSS_1) / q) / s^2

with s^2 the pure-error variance from replicates (adjusted for the covariate terms of the
augmented model) where the data has replicates, else the residual mean square of the
augmented model; the p-value is Bonferroni-corrected over the number of candidate groups
searched in all families (``p_value = min(1, m p)``). The p that decides is that of the
family's *first* chosen group (the best single group of the family, the selection the
Bonferroni count covers): the later greedy steps and the knot polishing select further and
would make the group's own p optimistic on pure noise.

Categorical labels with k levels l_1 < ... < l_k (block, run, ...) are represented exactly on
their levels by the terms ``v, max(v-l_2,0), ..., max(v-l_{k-1},0)``: together with the
constant they take any set of values at the k levels, i.e. they span the k-1 indicator
columns, so a block offset is written in the ordinary term syntax and refits on the user's
own data with no added columns.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd
from scipy import stats

from .. import data as tsdata
from ..terms import Factor, Term, design_matrix, format_number, parse_term, term_variables
from . import derived, effects

#: Columns never used as regressors (they label points or are other measurements).
NEVER_REGRESSORS = {"point", "matrix_point", "replicate", "run_order_set"}
#: Column roles (tunnelsid.data.variable_role) that never explain a response.
_NOT_CAUSES = ("response", "spread", "setpoint", "label")
#: Label columns searched as categorical offsets.
CATEGORY_NAMES = ("block", "run", "config", "configuration", "entry", "day")
#: Other measured outputs (never explain one response by another).
OUTPUT_NAMES = set(tsdata.COEFFICIENT_COLUMNS) | {
    "NF",
    "AF",
    "SF",
    "RM",
    "PM",
    "YM",
    "CN",
    "CA",
    "CC",
}


@dataclass
class Family:
    """One physical effect and the candidate groups of terms that could represent it."""

    kind: str  # order | interaction | break | break_coupling | covariate | sweep | category | lag
    variables: tuple[str, ...]
    groups: list[tuple[Term, ...]]
    max_groups: int = 4
    order: int = 0  # for "order" families: the model's own power of the factor


@dataclass
class Result:
    """A family's best group: terms, fit statistics and test."""

    family: Family
    terms: list[Term]
    rss: float
    q: int
    F: float
    df_num: int
    df_den: int
    p_single: float
    denominator: str  # "pure error" | "residual"
    noise_sigma: float | None
    knot: float | None = None
    knot_var: str | None = None
    first_terms: list[Term] | None = None  # the group chosen first (what Bonferroni covers)
    p_first: float | None = None  # partial-F p of the first group added to the model alone
    knots: int = 0  # knots placed by scanning (each counts as a parameter in the PSE)


#: Families whose hinge knots are placed by scanning.
SCANNED = ("break", "break_coupling", "sweep", "covariate")


def _knots(family: Family, group: Sequence[Term]) -> int:
    """Number of scanned knots in a group (hinges of label levels are not scanned)."""
    if family.kind not in SCANNED:
        return 0
    return sum(1 for t in group for f in t.factors if f.is_hinge)


# --------------------------------------------------------------------------------------
# building the candidate families


def _distinct(x: np.ndarray) -> np.ndarray:
    return np.unique(np.round(x[np.isfinite(x)], 9))


def nice_step(span: float, n: int) -> float:
    """A 1-2-5 step close to span / n."""
    raw = span / max(n, 1)
    if raw <= 0:
        return 1.0
    e = math.floor(math.log10(raw))
    for m in (1.0, 2.0, 2.5, 5.0, 10.0):
        if m * 10**e >= raw * 0.999:
            return m * 10**e
    return 10 ** (e + 1)


def knot_grid(x: np.ndarray, n: int = 40, margin: float = 0.1) -> np.ndarray:
    """Knots at multiples of a 1-2-5 step inside [min + margin*span, max - margin*span]."""
    lo, hi = float(np.nanmin(x)), float(np.nanmax(x))
    span = hi - lo
    if span <= 0:
        return np.array([])
    step = nice_step(span, n)
    a, b = lo + margin * span, hi - margin * span
    k0, k1 = math.ceil(a / step - 1e-9), math.floor(b / step + 1e-9)
    knots = np.arange(k0, k1 + 1) * step
    # at least 3 points on each side of a knot, or it fits single points
    ok = [(np.sum(x < c) >= 3 and np.sum(x > c) >= 3) for c in knots]
    return np.round(knots[np.asarray(ok, dtype=bool)], 12) if len(knots) else knots


def _knot_ok(x: np.ndarray, c: float, margin: float = 0.1) -> bool:
    """A knot inside the scanned band (``margin`` of the span in from each end) with at
    least 3 points on each side."""
    lo, hi = float(np.min(x)), float(np.max(x))
    band = margin * (hi - lo)
    if c < lo + band - 1e-9 or c > hi - band + 1e-9:
        return False
    return bool(np.sum(x < c) >= 3 and np.sum(x > c) >= 3)


def hinge(var: str, knot: float, direction: int = 1, power: int = 1) -> Term:
    return Term((Factor(var, power, float(knot), direction),))


def level_basis(var: str, levels: Sequence[float]) -> tuple[Term, ...]:
    """Terms spanning every set of offsets at the levels of a label (see module doc)."""
    levels = sorted(levels)
    out = [parse_term(var)]
    out += [hinge(var, lv, +1, 1) for lv in levels[1:-1]]
    return tuple(out)


def _only_noise(frame: pd.DataFrame, name: str, x: np.ndarray) -> bool:
    """True when a column's spread over the points is within its own measurement noise.

    A readback held at one setting (a rudder at 0, qbar at its set value) varies from point
    to point only by the noise of its point mean, which is far below the spread of its
    samples inside a point (``<name>_std``); such a column carries no information a
    response could depend on, and knots scanned over it fit the noise.
    """
    spread = frame.get(f"{name}_std")
    if spread is None:
        return False
    within = float(np.nanmean(spread.to_numpy(dtype=float)))
    return bool(within > 0 and np.nanstd(x) < 3.0 * within)


def column_roles(
    frame: pd.DataFrame, response: str, model_vars: Sequence[str], exclude: Sequence[str] = ()
) -> dict[str, list[str]]:
    """Sort the data's columns into the roles the search uses.

    Returns ``{"numeric": [...], "sweep": [...], "category": [...]}``; model variables,
    the response, other measured outputs, ``*_set``/``*_std`` twins, ``point`` and
    ``replicate`` labels, constant and non-finite columns are left out.
    """
    skip = set(exclude) | {response} | NEVER_REGRESSORS | OUTPUT_NAMES | set(model_vars)
    cols = [c for c in frame.columns if isinstance(c, str)]
    if "time" in cols:
        skip.add("run_order")
    numeric, sweeps, cats = [], [], []
    for c in cols:
        if c in skip or tsdata.variable_role(frame, c) in _NOT_CAUSES:
            continue
        if not pd.api.types.is_numeric_dtype(frame[c]) or pd.api.types.is_bool_dtype(frame[c]):
            continue
        x = frame[c].to_numpy(dtype=float)
        if not np.all(np.isfinite(x)):
            continue
        levels = _distinct(x)
        if levels.size < 2:
            continue
        if _only_noise(frame, c, x):
            continue
        if c == "sweep":
            sweeps.append(c)
            continue
        integer = np.allclose(levels, np.round(levels))
        few = 3 <= levels.size <= min(12, len(x) // 3)
        if c in CATEGORY_NAMES:
            if levels.size == 2 or few or levels.size <= min(30, len(x) // 4):
                cats.append(c)
            if levels.size > 12:
                numeric.append(c)  # many runs: also a trend
            continue
        numeric.append(c)
        if integer and few and c not in tsdata.FACTOR_NAMES and not c.startswith("d_"):
            cats.append(c)
    return {"numeric": numeric, "sweep": sweeps, "category": cats}


def build_families(
    frame: pd.DataFrame,
    response: str,
    base_terms: Sequence[Term],
    *,
    exclude: Sequence[str] = (),
    knots: int = 40,
    lags: dict[str, list[str]] | None = None,
) -> list[Family]:
    """Every candidate family for the data and the model (see the module doc).

    ``lags`` maps a rate column (``alpha_dot``) to its lag-state columns
    (tunnelsid.diagnose.derived); each becomes an "unsteady lag" family.
    """
    base = list(base_terms)
    have = set(base)
    model_vars = term_variables(base)
    nonconst = [t for t in base if not t.is_constant]
    order = max([t.degree for t in base] + [1])

    def new(ts: Sequence[Term]) -> tuple[Term, ...] | None:
        kept = tuple(t for t in ts if t not in have)
        return kept or None

    fams: list[Family] = []
    for x in model_vars:
        d = max([t.power_of(x) for t in base] + [0])
        groups = [g for g in (new([parse_term(f"{x}^{d + 1}")]),) if g]
        if d + 2 <= 5:
            g = new([parse_term(f"{x}^{d + 2}")])
            if g:
                groups.append(g)
        if groups and _distinct(frame[x].to_numpy(dtype=float)).size > d + 1:
            fams.append(Family("order", (x,), groups, max_groups=2, order=d))
    for i, x in enumerate(model_vars):
        for z in model_vars[i + 1 :]:
            top = min(max(order, 2) + 1, 4)
            groups = []
            for a in range(1, top):
                for b in range(1, top - a + 1):
                    g = new([parse_term(f"{x}^{a}*{z}^{b}")])
                    if g:
                        groups.append(g)
            if groups:
                fams.append(Family("interaction", (x, z), groups, max_groups=3))
    for i, x in enumerate(model_vars):
        for j, z in enumerate(model_vars[i + 1 :], start=i + 1):
            for w in model_vars[j + 1 :]:
                g = new([parse_term(f"{x}*{z}*{w}")])
                if g:
                    fams.append(Family("interaction", (x, z, w), [g], max_groups=1))
    for x in model_vars:
        xv = frame[x].to_numpy(dtype=float)
        if _distinct(xv).size < 6:
            continue
        scan = []
        for c in knot_grid(xv, knots):
            for direction in (1, -1):
                for k in (1, 2):
                    g = new([hinge(x, c, direction, k)])
                    if g:
                        scan.append(g)
        if scan:
            fams.append(Family("break", (x,), scan, max_groups=2))
        for z in model_vars:  # the z derivative changes past a break in x
            if z == x:
                continue
            zt = parse_term(z)
            coupled = []
            for c in knot_grid(xv, knots):
                for direction in (1, -1):
                    g = new([zt * hinge(x, c, direction)])
                    if g:
                        coupled.append(g)
            if coupled:
                fams.append(Family("break_coupling", (x, z), coupled, max_groups=2))

    lags = lags or {}
    lag_cols = [c for cols in lags.values() for c in cols]
    roles = column_roles(frame, response, model_vars, list(exclude) + lag_cols)
    for v in roles["numeric"]:
        vt = parse_term(v)
        groups = [(vt,)]
        if _distinct(frame[v].to_numpy(dtype=float)).size > 2:
            groups.append((parse_term(f"{v}^2"),))
        groups += [(vt * t,) for t in nonconst]
        vv = frame[v].to_numpy(dtype=float)
        if _distinct(vv).size >= 10:  # a drift that starts, a threshold in temperature...
            groups += [(hinge(v, c, d),) for c in knot_grid(vv, knots // 2) for d in (1, -1)]
        fams.append(Family("covariate", (v,), groups, max_groups=3))
    for v in roles["sweep"]:
        vt = parse_term(v)
        groups = [(vt,)] + [(vt * t,) for t in nonconst]
        if _distinct(frame[v].to_numpy(dtype=float)).size > 2:
            groups.append((parse_term(f"{v}^2"),))
        scan = []
        for x in model_vars:
            xv = frame[x].to_numpy(dtype=float)
            if _distinct(xv).size < 6:
                continue
            for c in knot_grid(xv, knots):
                for direction in (1, -1):
                    scan.append((vt * hinge(x, c, direction),))
        fams.append(Family("sweep", (v,), groups + scan, max_groups=3))
    for v in roles["category"]:
        levels = _distinct(frame[v].to_numpy(dtype=float))
        basis = level_basis(v, levels)
        groups = [basis]
        if levels.size <= 8:  # level-dependent slopes only for a few levels
            groups += [tuple(b * t for b in basis) for t in nonconst]
        fams.append(Family("category", (v,), groups, max_groups=2))
    plain = [parse_term(x) for x in model_vars]
    for xd, cols in lags.items():
        zs = [parse_term(c) for c in cols if c not in exclude]
        groups = [(parse_term(xd),)] + [(z,) for z in zs] + [(z * x,) for z in zs for x in plain]
        if groups:
            fams.append(Family("lag", (xd,), groups, max_groups=3))
    return fams


# --------------------------------------------------------------------------------------
# evaluation


class Searcher:
    """Refits of the model's terms plus candidate groups on one point table.

    Holds the base QR and caches of term columns and replicate groups; no global state.
    """

    def __init__(
        self,
        frame: pd.DataFrame,
        response: str,
        base_terms: Sequence[Term],
        *,
        f_enter: float = 4.0,
        min_df_pe: int = 3,
        replicate_factors: Sequence[str] | None = None,
        replicate_forced: Sequence[str] = (),
        replicate_tolerance: float | Mapping[str, float] | None = None,
        weights: np.ndarray | None = None,
    ) -> None:
        self.frame = frame.copy()  # lag states polished during the search are added here
        self.response = response
        self.base = list(base_terms)
        self.base_vars = term_variables(self.base)
        y = frame[response].to_numpy(dtype=float)
        #: weights (1 / relative variance, mean 1): every fit and test works on sqrt(w) rows
        self.weights = None if weights is None else np.asarray(weights, dtype=float)
        self.sw = np.ones(y.size) if weights is None else np.sqrt(self.weights)
        self.y_raw = y
        self.y = y * self.sw
        self.n = self.y.size
        self.f_enter = f_enter
        self.min_df_pe = min_df_pe
        self.replicate_factors = None if replicate_factors is None else list(replicate_factors)
        self.replicate_forced = list(replicate_forced)
        self.replicate_tolerance = replicate_tolerance
        #: runs of time histories (None for point tables): tests allow for coloured residuals
        self.slices = derived.run_slices(frame)
        self._cols: dict[Term, np.ndarray] = {}
        self._groups: dict[tuple[str, ...], tuple[tuple[str, ...], np.ndarray]] = {}
        self._bases: dict[tuple[Term, ...], tuple[np.ndarray, int, np.ndarray]] = {}
        X0 = self.columns(self.base)
        self.Q0, self.p0 = _orth(X0)  # rank of the model's terms on this data
        self.r0 = self.y - self.Q0 @ (self.Q0.T @ self.y)
        self._h0 = np.sum(self.Q0 * self.Q0, axis=1)  # leverage of the model's terms
        self.rss0 = float(self.r0 @ self.r0)
        ss, df = self.pure_error(self.base, [])
        self.df_pe0 = df
        self.s2_pe0 = ss / df if df >= min_df_pe and ss > 0 else None
        self.ss_pe0 = ss

    # columns ---------------------------------------------------------------------------
    def columns(self, terms: Sequence[Term]) -> np.ndarray:
        """The terms' columns at the points, scaled by sqrt(w) in a weighted search."""
        out = np.empty((self.n, len(terms)))
        for j, t in enumerate(terms):
            col = self._cols.get(t)
            if col is None:
                col = design_matrix([t], self.frame)[:, 0] * self.sw
                self._cols[t] = col
            out[:, j] = col
        return out

    def groups_for(self, variables: Sequence[str]) -> tuple[tuple[str, ...], np.ndarray]:
        """Replicate groups for a model in ``variables``: the one rule of tunnelsid.data
        (``design_factors``, or the factors the user named; ``replicate_groups`` within the
        tolerance)."""
        key = tuple(dict.fromkeys(variables))
        if key not in self._groups:
            if self.replicate_factors is not None:
                gv = tuple(self.replicate_factors)
            else:
                gv = tuple(tsdata.design_factors(self.frame, list(key), self.replicate_forced))
            labels = (
                tsdata.replicate_groups(self.frame, gv, self.replicate_tolerance)
                if gv
                else np.arange(self.n)
            )
            self._groups[key] = (gv, labels)
        return self._groups[key]

    def pure_error(self, base: Sequence[Term], extra: Sequence[Term]) -> tuple[float, int]:
        """Pure-error SS and df of the model's terms plus ``extra``
        (:func:`tunnelsid.data.pure_error`): groups of the design factors of all the terms,
        the terms in other variables (time, temperatures, ...) regressed out within groups,
        so a drift does not count as noise."""
        terms = list(base) + list(extra)
        gv, labels = self.groups_for(term_variables(terms))
        cov = [t for t in terms if set(t.variables) - set(gv)]
        C = self.columns(cov) / self.sw[:, None] if cov else None
        return tsdata.pure_error(self.y_raw, labels, C, self.weights)

    # greedy family search ----------------------------------------------------------------
    def search(self, family: Family, sigma_max2: float) -> Result | None:
        """Greedy forward selection of the family's groups with PSE stopping.

        Step 1 uses ``sigma_max2`` (the same for every family); later steps re-estimate the
        noise variance with the chosen terms in (pure error adjusted for them, else the
        residual mean square), since a covariate effect inflates the first estimate. A
        knot placed by scanning counts as one more parameter in the PSE (a hinge term costs
        two), so a break must beat the smooth terms it could imitate.
        """
        n = self.n
        Q, r = self.Q0, self.r0
        rss, p, k = self.rss0, self.p0, 0
        chosen: list[tuple[Term, ...]] = []
        for _step in range(family.max_groups):
            extra = [t for g in chosen for t in g]
            s2 = sigma_max2 if not chosen else self.noise_var(extra, rss, p)
            pse = rss / n + 2.0 * s2 * (p + k) / n

            def pse_with(red, q, g, s2=s2, rss=rss, p=p, k=k) -> float:
                return (rss - red) / n + 2.0 * s2 * (p + k + q + _knots(family, g)) / n

            best = None
            for red, q, g in self._screen(Q, r, [g for g in family.groups if g not in chosen]):
                new_pse = pse_with(red, q, g)
                if best is None or new_pse < best[0]:
                    best = (new_pse, g)
            if best is None:
                break
            g = best[1]
            red, Zq = self._reduction(Q, r, g)
            if Zq is None:
                break
            new_pse = pse_with(red, Zq.shape[1], g)
            if not chosen:
                scanned = g  # the group as scanned: what the Bonferroni count m covers
            if family.kind in SCANNED and len(g) == 1:
                g, red, Zq, _ = self._refine_knot(Q, r, g, red, Zq, new_pse, rss, p, s2)
            if family.kind == "lag":
                g, red, Zq = self._refine_lag(Q, r, g)
            q = Zq.shape[1]
            new_pse = pse_with(red, q, g)
            den = self.noise_var(extra + list(g), rss - red, p + q)
            f_crit = self.f_enter
            if chosen:  # later groups must stand out of what is still unexplained, and
                # out of the best of the pool by chance (5 % Bonferroni over the pool)
                den = max(den, (rss - red) / max(n - p - q, 1))
                pool = max(len(family.groups) - len(chosen), 1)
                f_crit = max(f_crit, float(stats.f.isf(0.05 / pool, q, max(n - p - q, 1))))
            if self.slices is not None:
                den *= self.colour(r - Zq @ (Zq.T @ r))
            if new_pse >= pse or den <= 0 or (red / q) / den < f_crit:
                break
            chosen.append(g)
            Q = np.column_stack([Q, Zq])
            r = r - Zq @ (Zq.T @ r)
            rss, p, k = float(r @ r), p + q, k + _knots(family, g)
        if not chosen:
            return None
        first = list(scanned)
        if family.kind in SCANNED:
            chosen = self._polish(chosen)
        if family.kind == "lag":
            chosen = self._polish_lags(chosen)
        terms = list(dict.fromkeys(t for g in chosen for t in g))
        rss = self._rss(terms)
        result = self.test(family, terms, rss, len(terms))
        result.first_terms = first
        result.p_first = self.conditional_p([], first)
        result.knots = _knots(family, tuple(terms))
        return result

    def _rss(self, extra: Sequence[Term]) -> float:
        r = self._resid(extra)
        return float(r @ r)

    def _resid(self, extra: Sequence[Term]) -> np.ndarray:
        Qb, _ = _orth(self.columns(list(self.base) + list(extra)))
        return self.y - Qb @ (Qb.T @ self.y)

    def press_rms(self, extra: Sequence[Term]) -> float | None:
        """Leave-one-out (PRESS) rms of the model's terms plus ``extra``:
        sqrt(mean((e_i / (1 - h_ii))^2)), the leverage h from the base QR and the added
        orthonormal columns."""
        red, Zq = self._reduction(self.Q0, self.r0, [t for t in extra if t not in self.base])
        e, h = self.r0, self._h0
        if Zq is not None:
            e = self.r0 - Zq @ (Zq.T @ self.r0)
            h = h + np.sum(Zq * Zq, axis=1)
        if np.any(h > 1 - 1e-10):
            return None
        return float(np.sqrt(np.mean((e / (1.0 - h)) ** 2)))

    def colour(self, e: np.ndarray) -> float:
        """Variance inflation of a regression on smooth regressors by coloured residuals.

        For time histories: the ratio of the long-run variance of the residuals ``e`` to
        their variance, the larger of the AR(1) value (1 + rho) / (1 - rho) (rho the lag-1
        autocorrelation within runs) and the batch-means value B var(batch means) / var(e)
        over batches of B = run length / 10 samples (which also sees slow noise under fast
        white noise). F statistics are divided by it. 1 for point tables.
        """
        if self.slices is None:
            return 1.0
        num = sum(float(e[s][1:] @ e[s][:-1]) for s in self.slices)
        den = sum(float(e[s] @ e[s]) for s in self.slices)
        if den <= 0:
            return 1.0
        rho = min(max(num / den, 0.0), 0.999)
        c_ar = (1.0 + rho) / (1.0 - rho)
        means, size = [], []
        for s in self.slices:
            B = max(5, len(s) // 10)
            k = len(s) // B
            if k >= 2:
                means.append(e[s][: k * B].reshape(k, B).mean(axis=1))
                size.append(B)
        if not means:
            return c_ar
        c_bm = sum(B * float(m @ m) for B, m in zip(size, means, strict=True)) / sum(
            m.size for m in means
        )
        c_bm /= den / sum(len(s) for s in self.slices)
        return float(min(max(c_ar, c_bm, 1.0), 2000.0))

    def _polish_lags(self, chosen: list[tuple[Term, ...]]) -> list[tuple[Term, ...]]:
        """Move each lag state's time constant to its best place given the other groups,
        then drop groups whose F-to-remove falls below ``f_enter``."""
        chosen = list(chosen)
        for i, g in enumerate(chosen):
            others = [tt for j, h in enumerate(chosen) if j != i for tt in h]
            Qb, _ = _orth(self.columns(list(self.base) + others))
            rb = self.y - Qb @ (Qb.T @ self.y)
            chosen[i] = self._refine_lag(Qb, rb, g)[0]
        return self._backward(list(dict.fromkeys(chosen)))

    def _refine_lag(self, Q: np.ndarray, r: np.ndarray, g: tuple[Term, ...]):
        """The group with its one lag state moved to the best time constant of a fine log
        grid (9 steps over -15 % .. +18 %, the scan's spacing); new state columns are added
        to the frame. Returns (group, reduction, basis)."""
        best_red, best_Z = self._reduction(Q, r, g)
        best = g
        slices = derived.run_slices(self.frame)
        lag = [(v, m) for v in term_variables(g) if (m := derived.LAG_NAME.match(v))]
        if slices is None or len(lag) != 1:
            return best, best_red, best_Z
        name, m = lag[0]
        xd, ms = f"{m.group('x')}_dot", int(m.group("ms"))
        if xd not in self.frame.columns:
            return best, best_red, best_Z
        t = self.frame["time"].to_numpy(dtype=float)
        u = self.frame[xd].to_numpy(dtype=float)
        for f in np.exp(np.linspace(np.log(0.85), np.log(1.18), 9)):
            new_name = f"{xd}_lag{derived.round_ms(ms * f)}ms"
            if new_name == name:
                continue
            if new_name not in self.frame.columns:
                ms_new = int(derived.LAG_NAME.match(new_name).group("ms"))
                self.frame[new_name] = derived.lagged(u, t, ms_new / 1000.0, slices)
            cand = tuple(_rename(tt, name, new_name) for tt in g)
            red, Zq = self._reduction(Q, r, cand)
            if Zq is not None and red > best_red * (1 + 1e-9):
                best_red, best, best_Z = red, cand, Zq
        return best, best_red, best_Z

    def _backward(self, chosen: list[tuple[Term, ...]]) -> list[tuple[Term, ...]]:
        """Drop the weakest group while its F-to-remove is below ``f_enter``."""
        while len(chosen) > 1:
            terms = [t for g in chosen for t in g]
            rss = self._rss(terms)
            s2 = self.noise_var(terms, rss, self.p0 + len(terms))
            weakest = min(
                range(len(chosen)),
                key=lambda i: self._rss([t for j, g in enumerate(chosen) if j != i for t in g]),
            )
            rest = [t for j, g in enumerate(chosen) if j != weakest for t in g]
            F = (self._rss(rest) - rss) / len(chosen[weakest]) / s2 if s2 > 0 else np.inf
            if F >= self.f_enter:
                break
            chosen.pop(weakest)
        return chosen

    def _polish(self, chosen: list[tuple[Term, ...]]) -> list[tuple[Term, ...]]:
        """Move each hinge knot to its best place given the other chosen groups
        (coordinate descent over the knot grid, then a fine local grid), then drop the
        groups whose F-to-remove falls below ``f_enter``."""
        chosen = list(chosen)
        for _pass in range(3):
            changed = False
            for i, g in enumerate(chosen):
                if len(g) != 1 or _single_hinge(g[0]) is None:
                    continue
                others = [t for j, h in enumerate(chosen) if j != i for t in h]
                Qb, _ = _orth(self.columns(list(self.base) + others))
                rb = self.y - Qb @ (Qb.T @ self.y)
                best_red, _ = self._reduction(Qb, rb, g)
                best = g
                h = _single_hinge(g[0])
                xv = self.frame[h.var].to_numpy(dtype=float)
                coarse = knot_grid(xv)
                for knots in (coarse, None):
                    if knots is None:  # fine grid around the best coarse knot
                        hb = _single_hinge(best[0])
                        step = nice_step(float(np.ptp(xv)), 40)
                        fine = nice_step(float(np.ptp(xv)), 200)
                        knots = (
                            np.round(
                                np.arange(hb.knot - step, hb.knot + step + fine / 2, fine) / fine
                            )
                            * fine
                        )
                    cands = [(_with_knot(g[0], float(c)),) for c in knots if _knot_ok(xv, float(c))]
                    cands = [c for c in cands if c not in chosen]
                    for red, _, cand in self._screen(Qb, rb, cands):
                        if red > best_red * (1 + 1e-9) + 1e-300:
                            best_red, best = red, cand
                if best != g:
                    chosen[i] = best
                    changed = True
            if not changed:
                break
        return self._backward(list(dict.fromkeys(chosen)))

    def noise_var(self, extra: Sequence[Term], rss: float, p: int) -> float:
        """Noise variance with ``extra`` terms in the model: pure error adjusted for the
        covariate terms where replicates allow, else the residual mean square RSS/(N-p)."""
        ss, df = self.pure_error(self.base, extra)
        if df >= self.min_df_pe and ss > 0:
            return ss / df
        return rss / max(self.n - p, 1)

    def _screen(
        self, Q: np.ndarray, r: np.ndarray, groups: Sequence[tuple[Term, ...]]
    ) -> list[tuple[float, int, tuple[Term, ...]]]:
        """(reduction of RSS, rank, group) for each group that adds to span(Q).

        One-term groups are screened together: with r orthogonal to Q, the reduction of
        adding z is (z'r)^2 / (z'z - |Q'z|^2), one product Q'Z for all of them (z_p = z - QQ'z
        is never formed); larger groups one by one. Columns within 1e-6 (relative norm) of
        span(Q) are skipped.
        """
        out = []
        singles = [g for g in groups if len(g) == 1]
        if singles:
            Z = self.columns([g[0] for g in singles])
            G = Q.T @ Z
            ref = np.sum(Z * Z, axis=0)
            nz = ref - np.sum(G * G, axis=0)
            proj = Z.T @ r
            for j, g in enumerate(singles):
                if nz[j] > 1e-12 * max(ref[j], 1e-300):
                    out.append((float(proj[j] ** 2 / nz[j]), 1, g))
        for g in groups:
            if len(g) > 1:
                red, Zq = self._reduction(Q, r, g)
                if Zq is not None:
                    out.append((red, Zq.shape[1], g))
        return out

    def _reduction(
        self, Q: np.ndarray, r: np.ndarray, group: Sequence[Term]
    ) -> tuple[float, np.ndarray | None]:
        Z = self.columns(group)
        Zp = Z - Q @ (Q.T @ Z)
        Zq, rank = _orth(Zp, reference=Z)
        if rank == 0:
            return 0.0, None
        proj = Zq.T @ r
        return float(proj @ proj), Zq

    def _refine_knot(self, Q, r, g, red, Zq, new_pse, rss, p, sigma_max2):
        """Move the knot of a single hinge term to the best of a finer local grid."""
        term = g[0]
        hinges = [f for f in term.factors if f.is_hinge]
        if len(hinges) != 1:
            return g, red, Zq, new_pse
        h = hinges[0]
        xv = self.frame[h.var].to_numpy(dtype=float)
        step = nice_step(float(np.ptp(xv)), 40)
        fine = nice_step(float(np.ptp(xv)), 200)
        best = (new_pse, red, g, Zq)
        knots = [
            float(np.round(c / fine) * fine)
            for c in np.arange(h.knot - step, h.knot + step + fine / 2, fine)
        ]
        cands = [(_with_knot(term, c),) for c in knots if _knot_ok(xv, c)]
        top = max(self._screen(Q, r, cands), key=lambda t: t[0], default=None)
        if top is not None and top[0] > red * (1 + 1e-12):
            red_c, Zc = self._reduction(Q, r, top[2])
            if Zc is not None and Zc.shape[1] == Zq.shape[1]:
                pse_c = (rss - red_c) / self.n + 2.0 * sigma_max2 * (p + Zc.shape[1]) / self.n
                best = (pse_c, red_c, top[2], Zc)
        return best[2], best[1], best[3], best[0]

    def conditional_p(self, given: Sequence[Term], terms: Sequence[Term]) -> float:
        """Partial-F p of ``terms`` added to the model's terms plus ``given`` (unadjusted).

        Used to test a lower-ranked effect once the better-ranked significant ones are in,
        so an effect that only shadows a bigger one is not flagged.
        """
        base = list(self.base) + [t for t in given if t not in self.base]
        new = [t for t in terms if t not in base]
        if not new:
            return 1.0
        key = tuple(base)
        if key not in self._bases:
            Qb, rank_b = _orth(self.columns(base))
            self._bases[key] = (Qb, rank_b, self.y - Qb @ (Qb.T @ self.y))
        Qb, rank_b, rb = self._bases[key]
        red, Zq = self._reduction(Qb, rb, new)
        if Zq is None:
            return 1.0
        q = Zq.shape[1]
        rss1 = float(rb @ rb) - red
        ss_pe, df_pe = self.pure_error(base, new)
        if df_pe >= self.min_df_pe and ss_pe > 0:
            den, df_den = ss_pe / df_pe, df_pe
        else:
            df_den = self.n - rank_b - q
            if df_den <= 0:
                return 1.0
            den = rss1 / df_den
        if den <= 0:
            return 0.0
        c = self.colour(rb - Zq @ (Zq.T @ rb))
        return float(stats.f.sf((red / q) / den / c, q, df_den))

    def test(self, family: Family, terms: list[Term], rss: float, q: int) -> Result:
        """Partial F of ``terms`` added to the model, against pure error where possible."""
        n = self.n
        ss_pe, df_pe = self.pure_error(self.base, terms)
        if df_pe >= self.min_df_pe and ss_pe > 0:
            den, df_den, kind = ss_pe / df_pe, df_pe, "pure error"
            noise = math.sqrt(ss_pe / df_pe)
        else:
            df_den = n - self.p0 - q
            den, kind, noise = (rss / df_den if df_den > 0 else np.nan), "residual", None
        num = max(self.rss0 - rss, 0.0) / max(q, 1)
        if self.slices is not None:
            num /= self.colour(self._resid(terms))
        F = num / den if den and np.isfinite(den) and den > 0 else np.inf
        p = float(stats.f.sf(F, q, df_den)) if np.isfinite(F) and df_den > 0 else 0.0
        knot, knot_var = None, None
        for t in terms:
            for f in t.factors:
                if f.is_hinge and family.kind in SCANNED:
                    knot, knot_var = f.knot, f.var
                    break
            if knot is not None:
                break
        return Result(
            family, terms, rss, q, float(F), q, int(df_den), p, kind, noise, knot, knot_var
        )


def _rename(term: Term, old: str, new: str) -> Term:
    """The term with variable ``old`` replaced by ``new``."""
    return Term(
        tuple(
            Factor(new if f.var == old else f.var, f.power, f.knot, f.direction)
            for f in term.factors
        )
    )


def _single_hinge(term: Term) -> Factor | None:
    hinges = [f for f in term.factors if f.is_hinge]
    return hinges[0] if len(hinges) == 1 else None


def _with_knot(term: Term, knot: float) -> Term:
    """The same term with its one hinge moved to ``knot``."""
    h = _single_hinge(term)
    others = Term(tuple(f for f in term.factors if f is not h))
    return others * Term((Factor(h.var, h.power, round(knot, 12), h.direction),))


def _norm(x: np.ndarray) -> float:
    """Euclidean norm by a plain sum of squares (no BLAS call: cheap under thread load)."""
    return float(np.sqrt(np.sum(x * x)))


def _orth(Z: np.ndarray, reference: np.ndarray | None = None) -> tuple[np.ndarray, int]:
    """Orthonormal basis of the columns of Z that are not (numerically) zero.

    A column counts when its norm is above 1e-8 of the matching ``reference`` column's
    norm (the column before projection), so terms already in the model's span are dropped.
    """
    if Z.size == 0:
        return Z, 0
    if Z.shape[1] == 1:  # one column: a norm, no QR
        nz = _norm(Z)
        nr = _norm(reference if reference is not None else Z) or 1.0
        if nz <= 1e-8 * nr:
            return Z[:, :0], 0
        return Z / nz, 1
    ref = np.sqrt(np.sum((reference if reference is not None else Z) ** 2, axis=0))
    ref = np.where(ref > 0, ref, 1.0)
    Qz, R = np.linalg.qr(Z)
    keep = np.abs(np.diag(R)) > 1e-8 * ref
    if not keep.any():
        return Qz[:, :0], 0
    # re-orthogonalise only the kept columns (drops dependent ones cleanly)
    Qk, Rk = np.linalg.qr(Z[:, keep])
    good = np.abs(np.diag(Rk)) > 1e-8 * ref[keep]
    return Qk[:, good], int(good.sum())


def describe(result: Result) -> tuple[str, str]:
    """The physical effect name and sentence of why for a family's result."""
    fam = result.family
    tvars = term_variables(result.terms)
    if fam.kind == "order":
        x = fam.variables[0]
        return effects.higher_order(x, fam.order)
    if fam.kind == "interaction":
        return effects.interaction(*fam.variables)
    if fam.kind == "break":
        return effects.break_in(fam.variables[0], result.knot if result.knot is not None else 0)
    if fam.kind == "break_coupling":
        x, z = fam.variables
        return effects.coupling_break(x, z, result.knot if result.knot is not None else 0)
    if fam.kind == "lag":
        lag_ms = [int(m.group(1)) for v in tvars if (m := re.search(r"_lag(\d+)ms$", v))]
        return effects.lag(fam.variables[0], lag_ms)
    v = fam.variables[0]
    if fam.kind == "sweep":
        name, why = effects.sweep(result.knot_var, result.knot)
    elif fam.kind == "category":
        name, why = effects.category(v)
    else:
        name, why = effects.covariate(v)
        if result.knot is not None and result.knot_var == v:
            why += f" (its slope changes near {v} = {format_number(result.knot)})"
    return name, effects.with_interactions(why, v, tvars)
