"""MOF term selection on virtual data: the noise bound, the greedy orthogonal-function path
with PSE stopping, the exact map to physical monomials, pruning and the PSE local search.

Everything here is a pure function of virtual data ``B`` with ``B'B = G``, the Gram matrix of
the scaled candidates and the response (:class:`~tunnelsid.model.sufficient.SufficientStatistics`
accumulates it): least squares on the columns of ``B`` gives exactly the residuals and
coefficients of least squares on the full data, so selection costs O(M^3) after the one
O(N M^2) pass over the data.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy import stats

from ..errors import BadInput
from ..terms import Term, parse_terms
from .candidates import CandidateBasis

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
    ss: Any,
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
    (:meth:`CandidateBasis.supported`; none left out without ``levels``); the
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
    lv = dict(levels or {})
    supported = basis.supported(lv) if lv else np.ones(M, dtype=bool)
    supported[forced] = True
    B[:, :-1][:, ~supported] = 0.0  # an unsupported candidate never enters
    allowed = [j for j in range(M) if supported[j]]
    const_forced = any(physical[j].is_constant for j in forced)
    if not const_forced and ss.z_shift:
        # without the constant in the model the shift must come back before selection
        B[:, -1] = B[:, -1] + ss.z_shift * B[:, basis.constant_index()]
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
        expanded[closure.index(basis.constant_index())] += ss.z_shift or 0.0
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


def bound_noise(noise_sigma: float | None, pure_error: tuple[float, int]) -> dict[str, Any]:
    """The noise options of :func:`select_terms` for a given ``noise_sigma`` (balance
    repeatability), else the replicates' pure error (SS_pe, df_pe) when it has a degree of
    freedom and a positive sum, else none (the selection's own fallbacks)."""
    ss_pe, df_pe = pure_error
    if noise_sigma is not None:
        return {"noise_var": float(noise_sigma) ** 2, "noise_source": "given noise sigma"}
    if df_pe > 0 and ss_pe > 0:
        return {"noise_var": ss_pe / df_pe, "noise_dof": df_pe, "noise_source": "replicates"}
    return {}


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
