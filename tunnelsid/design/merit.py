"""Figures of merit of a test matrix, computed before a single point is run.

All in coded units (u in [-1, 1]) for the model's terms f(u), with X the N x p regressor
matrix of the runs and M = X'X / N:

- D-efficiency  ``(det M / det M*)^(1/p)``, M* the continuous D-optimal design on the region
  (found by the multiplicative algorithm, w_i <- w_i d(u_i)/p, on a candidate set that holds
  the known support points, certified by the equivalence theorem: max d <= p (1 + gap)).
- G-efficiency  ``p / max_u N f(u)'(X'X)^-1 f(u)`` over the region.
- I criterion   ``trace((X'X)^-1 M_R)``: the prediction variance averaged over the region in
  units of sigma^2, M_R = mean of f f' over the region (exact moments on the box; a Sobol
  estimate when constraints cut it).
- A criterion   ``trace((X'X)^-1)`` (sum of coefficient variances / sigma^2).
- VIF           diagonal of the inverse correlation matrix of the non-constant regressors.
- condition number of X with unit-length columns (Belsley scaling).
- degrees of freedom: pure error N - n_distinct, lack of fit n_distinct - p.
- power of the t test of each coefficient for an effect of given size and noise.

The region is the box of the ranges cut by the constraints; a factor with discrete levels
contributes only its levels (so the D-efficiency of a design on levels is relative to the
best continuous design on those levels). For named models (linear, interaction, quadratic,
cubic) D- and G-efficiency, the I criterion and the degrees of freedom are the same in coded
and natural units; the A criterion, VIFs, condition number and power are those of the coded
model's coefficients (the MDOE convention). An explicit term list is taken in coded units.
Check-standard runs count as runs: they are data.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy import optimize, stats

from ..errors import BadInput
from .coded import CodedModel
from .space import FactorSpace

#: Sobol points used to estimate region moments where constraints cut the box.
MOMENT_SAMPLES = 1 << 14


@dataclass(frozen=True)
class Region:
    """What the figures need to know about the region: moments and search points."""

    moments: np.ndarray  # M_R, p x p
    moments_method: str  # "exact" | "quasi-random (n=...)"
    search: np.ndarray  # coded points for the max-variance search (feasible)
    continuous: tuple[int, ...]  # factor indices that are continuous


def lobatto(degree: int) -> np.ndarray:
    """Gauss-Lobatto points on [-1, 1]: the 1-D D-optimal support for a degree-d polynomial.

    They are +-1 and the roots of P_d'(u) (P_d the Legendre polynomial).
    """
    if degree <= 0:
        return np.array([0.0])
    if degree == 1:
        return np.array([-1.0, 1.0])
    inner = np.polynomial.legendre.Legendre.basis(degree).deriv().roots().real
    return np.unique(np.round(np.concatenate([[-1.0, 1.0], inner]), 14))


def factor_points(model: CodedModel, space: FactorSpace, j: int, dense: bool) -> np.ndarray:
    """Candidate coded values of factor j: its levels, or Lobatto points (+ knots, + a grid)."""
    f = space.factors[j]
    if f.is_discrete:
        return f.coded_levels
    deg = max(model.degree(j), 1)
    pts = [lobatto(deg), [k for k in model.knots(j) if -1 < k < 1]]
    if dense:
        pts.append(np.linspace(-1, 1, 2 * deg + 3))
    return np.unique(np.round(np.concatenate([np.asarray(p, float) for p in pts]), 12))


def region(model: CodedModel, space: FactorSpace, seed: int = 0) -> Region:
    """Region moments M_R and the point set searched for the largest prediction variance."""
    rng = np.random.default_rng(seed)
    cont = tuple(j for j, f in enumerate(space.factors) if not f.is_discrete)
    if not space.constraints:
        M_R = _box_moments(model, space)
        method = "exact"
    else:
        U = space.sample(MOMENT_SAMPLES, rng)
        F = model(U)
        M_R = F.T @ F / len(U)
        method = f"quasi-random (n={len(U)})"
    per = [factor_points(model, space, j, dense=True) for j in range(space.k)]
    while np.prod([len(p) for p in per], dtype=float) > 20000:
        per = [
            p if len(p) <= 3 else p[::2] if len(p) % 2 else np.unique(np.r_[p[::2], p[-1]])
            for p in per
        ]
        if all(len(p) <= 3 for p in per):
            break
    pts = [space.grid(per), space.vertices()]
    pts.append(space.sample(2048, rng))
    search = np.unique(np.round(np.concatenate(pts), 12), axis=0)
    return Region(M_R, method, search, cont)


def _box_moments(model: CodedModel, space: FactorSpace) -> np.ndarray:
    """Exact mean of f f' over the box (levels averaged for discrete factors).

    Every term is a product of one-factor functions, so each moment is a product over the
    factors of 1-D integrals of piecewise polynomials; Gauss-Legendre on each piece between
    hinge knots integrates them exactly.
    """
    p = model.p
    M = np.ones((p, p))
    for j, f in enumerate(space.factors):
        if f.is_discrete:
            u = f.coded_levels
            w = np.full(len(u), 1.0 / len(u))
        else:
            edges = np.unique(np.r_[-1.0, [k for k in model.knots(j) if -1 < k < 1], 1.0])
            deg = 2 * model.degree(j)
            x, wx = np.polynomial.legendre.leggauss(max(deg // 2 + 1, 2))
            us, ws = [], []
            for a, b in itertools.pairwise(edges):
                us.append(0.5 * (b - a) * x + 0.5 * (a + b))
                ws.append(0.5 * (b - a) * wx / 2.0)  # /2: mean over [-1, 1]
            u, w = np.concatenate(us), np.concatenate(ws)
        G = model.univariate(j, u)
        M *= (G * w[:, None]).T @ G
    return M


# -- continuous D-optimum ------------------------------------------------------------------
@dataclass(frozen=True)
class ContinuousOptimum:
    """The continuous D-optimal design on a candidate set: support, weights, log det M*."""

    support: np.ndarray
    weights: np.ndarray
    logdet: float
    gap: float  # equivalence-theorem bound: (det M_true* / det M*)^(1/p) <= 1 + gap


def continuous_d_optimum(
    F: np.ndarray,
    points: np.ndarray,
    *,
    tol: float = 1e-4,
    max_iter: int = 3000,
    w0: np.ndarray | None = None,
) -> ContinuousOptimum:
    """Approximate D-optimal weights on candidate rows F by a cocktail of two updates.

    Each iteration takes a multiplicative step w_i <- w_i d(u_i) / p (Silvey, Titterington)
    and a vertex-exchange step moving weight delta from the support point of least d to the
    point of largest d, with the exact best delta = (d_i - d_j) / (2 (d_i d_j - d_ij^2))
    (Boehning). Points that cannot carry weight in the optimum (d(u) < h p, Harman &
    Pronzato 2007) are dropped. Stops when max d / p - 1 < tol; then
    ln det M* - ln det M <= max d - p bounds the gap. ``w0``: warm-start weights.
    """
    n, p = F.shape
    keep = np.arange(n)
    w = np.full(n, 1.0 / n) if w0 is None else np.maximum(np.asarray(w0, float), 1e-12)
    w = w / w.sum()
    eps = np.inf
    L = None
    for it in range(max_iter):
        Fk = F[keep]
        M = (Fk * w[:, None]).T @ Fk
        try:
            L = np.linalg.cholesky(M)
        except np.linalg.LinAlgError:
            raise BadInput(
                "the region cannot support the model: the information matrix is singular "
                "(too few distinct levels for the model's powers?)"
            ) from None
        Z = np.linalg.solve(L, Fk.T)
        d = np.sum(Z * Z, axis=0)
        eps = d.max() / p - 1.0
        if eps < tol:
            break
        # vertex exchange: from the supporting point of least d to the point of largest d
        i = int(np.argmax(d))
        support = np.flatnonzero(w > 1e-12)
        j = int(support[np.argmin(d[support])])
        if i != j:
            dij = float(Z[:, i] @ Z[:, j])
            den = 2.0 * (d[i] * d[j] - dij**2)
            delta = (d[i] - d[j]) / den if den > 0 else w[j]
            delta = float(np.clip(delta, 0.0, w[j]))
            w[i] += delta
            w[j] -= delta
        w = w * d / p
        w /= w.sum()
        if it % 10 == 9 and len(keep) > p:
            h = 1 + eps / 2 - np.sqrt(eps * (4 + eps - 4 / p)) / 2
            alive = d >= h * p
            if alive.sum() >= p and not alive.all():
                keep, w = keep[alive], w[alive] / w[alive].sum()
    assert L is not None
    logdet = 2.0 * float(np.sum(np.log(np.diag(L))))
    return ContinuousOptimum(points[keep], w, logdet, float(np.exp(max(eps, 0.0)) - 1.0))


def polish_support(
    model: CodedModel, space: FactorSpace, opt: ContinuousOptimum, max_iter: int = 150
) -> ContinuousOptimum:
    """Move the support points and weights of a continuous design to raise ln det M.

    Maximises ln det sum_i w_i f(u_i) f(u_i)' over the continuous coordinates of the support
    (inside the box; discrete factors stay on their levels) and the weights (w = softmax(z))
    by L-BFGS-B with the gradients d lndet / dz_i = w_i (d_i - p) and
    d lndet / du_i = 2 w_i J_i' M^-1 f_i (J_i = df/du by central differences).
    Only for regions without constraints (a moved point must stay feasible).
    """
    cont = [j for j, f in enumerate(space.factors) if not f.is_discrete]
    if space.constraints or not cont:
        return opt
    order = np.argsort(opt.weights)[::-1][: 3 * model.p]  # the points that carry the weight
    keep = order[opt.weights[order] > 1e-4]
    U0, w0 = opt.support[keep], opt.weights[keep] / opt.weights[keep].sum()
    m, kc, p = len(U0), len(cont), model.p
    h = 1e-6

    def unpack(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        U = U0.copy()
        U[:, cont] = x[: m * kc].reshape(m, kc)
        z = x[m * kc :]
        w = np.exp(z - z.max())
        return U, w / w.sum()

    def objective(x: np.ndarray) -> tuple[float, np.ndarray]:
        U, w = unpack(x)
        F = model(U)
        M = (F * w[:, None]).T @ F
        sign, ld = np.linalg.slogdet(M)
        if sign <= 0:
            return 1e10, np.zeros_like(x)
        Minv = np.linalg.inv(M)
        G = F @ Minv  # rows M^-1 f_i
        d = np.sum(G * F, axis=1)
        gu = np.zeros((m, kc))
        for c, j in enumerate(cont):
            Up, Um = U.copy(), U.copy()
            Up[:, j] += h
            Um[:, j] -= h
            J = (model(Up) - model(Um)) / (2 * h)
            gu[:, c] = 2 * w * np.sum(J * G, axis=1)
        gz = w * (d - p)
        return -float(ld), -np.concatenate([gu.ravel(), gz])

    x0 = np.concatenate([U0[:, cont].ravel(), np.log(w0)])
    bounds = [(-1.0, 1.0)] * (m * kc) + [(None, None)] * m
    res = optimize.minimize(
        objective, x0, jac=True, method="L-BFGS-B", bounds=bounds, options={"maxiter": max_iter}
    )
    if not np.isfinite(res.fun) or -res.fun <= opt.logdet:
        return opt
    U, w = unpack(res.x)
    return ContinuousOptimum(U, w, -float(res.fun), opt.gap)


def d_optimum(
    model: CodedModel,
    space: FactorSpace,
    extra: np.ndarray | None = None,
    seed: int = 0,
    search: np.ndarray | None = None,
    rounds: int = 4,
) -> ContinuousOptimum:
    """The continuous D-optimum for ``model`` over the region of ``space``.

    Candidates: the product of Lobatto points (levels for discrete factors), the vertices of
    the constrained box, Sobol points where constraints cut the box, and ``extra`` points
    (the exact design itself, so that its efficiency can never exceed 1). With ``search``
    (points spread over the region) the optimum is certified over the whole region, not just
    the candidates: the point of largest d(u) = f'M*^-1 f (searched, then polished) joins the
    candidates until max d <= p (1 + 3e-4) (at most ``rounds`` times), and ``gap`` is
    exp(max d / p - 1) - 1 over the region (equivalence theorem: ln det M_true* - ln det M*
    <= max d - p), an upper bound on how far det(M*)^(1/p) may be below the true optimum.
    """
    per = [factor_points(model, space, j, dense=False) for j in range(space.k)]
    pts = [space.grid(per)]
    if space.constraints:
        pts.append(space.vertices())
        pts.append(space.sample(1024, np.random.default_rng(seed)))
    if extra is not None and len(extra):
        pts.append(np.atleast_2d(extra))
    U = np.unique(np.round(np.concatenate(pts), 12), axis=0)
    tol = 1e-4 if len(U) * model.p**2 < 2e5 else 1e-3  # big cubic problems: 0.1 % is plenty
    opt = continuous_d_optimum(model(U), U, tol=tol)
    if search is None or not len(search):
        return opt
    p = model.p
    for r in range(rounds + 1):
        Fs = model(opt.support)
        Minv = np.linalg.inv((Fs * opt.weights[:, None]).T @ Fs)
        F = model(search)
        d = np.einsum("ij,jk,ik->i", F, Minv, F)
        dmax, where = max_prediction_variance(model, space, Minv, search)
        gap = float(np.exp(max(dmax / p - 1.0, 0.0)) - 1.0)
        opt = ContinuousOptimum(opt.support, opt.weights, opt.logdet, max(gap, opt.gap))
        if dmax <= p * (1 + 3e-4) or r == rounds:
            break
        new = np.vstack([where[None, :], search[np.argsort(d)[::-1][: 2 * p]]])
        # warm start: the current support and weights, a little weight on the new points
        U = np.vstack([opt.support, new])
        w0 = np.r_[0.9 * opt.weights, np.full(len(new), 0.1 / len(new))]
        opt = continuous_d_optimum(model(U), U, w0=w0, tol=tol)
        if r == rounds - 1 or dmax <= p * (1 + 3e-3):
            # near the end: move the support off the candidate points, then re-weight over
            # the moved and the old points together so the weights are optimal again
            moved = polish_support(model, space, opt)
            if moved is not opt:
                U = np.vstack([moved.support, opt.support])
                w0 = np.r_[0.5 * moved.weights, 0.5 * opt.weights]
                opt = continuous_d_optimum(model(U), U, w0=w0, tol=tol)
    return opt


# -- exact-design figures ------------------------------------------------------------------
def logdet_normalised(F: np.ndarray) -> float:
    """ln det(X'X / N); -inf when singular."""
    sign, ld = np.linalg.slogdet(F.T @ F / len(F))
    return float(ld) if sign > 0 else -np.inf


def max_prediction_variance(
    model: CodedModel,
    space: FactorSpace,
    XtX_inv: np.ndarray,
    search: np.ndarray,
    n_starts: int = 10,
) -> tuple[float, np.ndarray]:
    """max over the region of f(u)'(X'X)^-1 f(u), searched on ``search`` then polished.

    The best ``n_starts`` distinct search points are refined by a bounded quasi-Newton search
    over the continuous factors (discrete ones held at their level); a refined point counts
    only if it is inside every constraint.
    """
    F = model(search)
    v = np.einsum("ij,jk,ik->i", F, XtX_inv, F)
    order = np.argsort(v)[::-1]
    best, where = float(v[order[0]]), search[order[0]]
    cont = [j for j, f in enumerate(space.factors) if not f.is_discrete]
    if not cont:
        return best, where
    starts: list[int] = []
    for i in order:  # the best few search points at least 0.25 apart (distinct local maxima)
        if all(np.max(np.abs(search[i] - search[j])) > 0.25 for j in starts):
            starts.append(int(i))
        if len(starts) == n_starts:
            break
    for i in starts:
        u0 = search[i].copy()

        def neg(x, u0=u0):
            u = u0.copy()
            u[cont] = x
            f = model(u[None, :])[0]
            return -float(f @ XtX_inv @ f)

        res = optimize.minimize(neg, u0[cont], method="L-BFGS-B", bounds=[(-1, 1)] * len(cont))
        u = u0.copy()
        u[cont] = res.x
        if -res.fun > best and space.feasible(u[None, :])[0]:
            best, where = float(-res.fun), u
    return best, where


def vifs(F: np.ndarray, model: CodedModel) -> dict[str, float]:
    """Variance inflation factors of the non-constant terms.

    With a constant in the model: VIF_j = [R^-1]_jj, R the correlation matrix of the centred
    regressors (= 1 / (1 - R_j^2) of regressing term j on the others). Without one: the
    uncentred form [(X'X)^-1]_jj x_j'x_j.
    """
    names = [str(t) for t in model.terms]
    idx = [i for i, t in enumerate(model.terms) if not t.is_constant]
    if not idx:
        return {}
    X = F[:, idx]
    if model.has_constant:
        Xc = X - X.mean(axis=0)
        norm = np.sqrt(np.sum(Xc**2, axis=0))
        if np.any(norm < 1e-12):
            return {names[i]: float("inf") for i in idx}
        R = (Xc / norm).T @ (Xc / norm)
    else:
        norm = np.sqrt(np.sum(X**2, axis=0))
        R = (X / norm).T @ (X / norm)
    try:
        Rinv = np.linalg.inv(R)
    except np.linalg.LinAlgError:
        return {names[i]: float("inf") for i in idx}
    return {names[i]: float(Rinv[n, n]) for n, i in enumerate(idx)}


def condition_number(F: np.ndarray) -> float:
    """cond(X S), S scaling each column to unit length (Belsley, Kuh & Welsch)."""
    norm = np.sqrt(np.sum(F**2, axis=0))
    norm[norm == 0] = 1.0
    s = np.linalg.svd(F / norm, compute_uv=False)
    return float(s[0] / s[-1]) if s[-1] > 0 else float("inf")


def distinct_points(U: np.ndarray) -> int:
    return int(len(np.unique(np.round(U, 9), axis=0)))


def term_spans(model: CodedModel, search: np.ndarray) -> np.ndarray:
    """max - min of each term over the region (the change a unit coefficient produces)."""
    F = model(search)
    return F.max(axis=0) - F.min(axis=0)


def power_table(
    XtX_inv: np.ndarray,
    n_runs: int,
    spans: np.ndarray,
    terms: list[str],
    effect: float,
    sigma: float,
    alpha: float = 0.05,
    target: float = 0.8,
) -> dict[str, Any]:
    """Power of the two-sided t test of each coefficient for a given effect.

    ``effect`` is the change in the response, across the region, that a term must be found
    to make: coefficient beta = effect / span(term). With c = [(X'X)^-1]_jj the noncentrality
    is delta = beta / (sigma sqrt(c)) and the power P(|T| > t_{1-alpha/2, nu}) for T ~
    noncentral t(nu = N - p, delta) (a z test with sigma known when nu = 0).
    ``runs_needed`` is the smallest N', replicating this design's proportions (c scales as
    N / N'), at which every term reaches ``target``.
    """
    p = len(terms)
    c = np.diag(XtX_inv)

    def powers(n: int) -> np.ndarray:
        scale = n_runs / n
        out = np.zeros(p)
        nu = n - p
        for j in range(p):
            if spans[j] <= 0:
                out[j] = np.nan
                continue
            delta = effect / spans[j] / (sigma * np.sqrt(c[j] * scale))
            if nu > 0:
                tc = stats.t.ppf(1 - alpha / 2, nu)
                out[j] = stats.nct.sf(tc, nu, delta) + stats.nct.cdf(-tc, nu, delta)
            else:
                zc = stats.norm.ppf(1 - alpha / 2)
                out[j] = stats.norm.sf(zc - delta) + stats.norm.cdf(-zc - delta)
        return out

    pw = powers(n_runs)
    finite = pw[np.isfinite(pw)]
    needed = None
    for n in range(p + 1, 100 * max(n_runs, p) + 1):
        q = powers(n)
        if np.all(q[np.isfinite(q)] >= target):
            needed = n
            break
    return {
        "effect": effect,
        "sigma": sigma,
        "alpha": alpha,
        "target": target,
        "df": n_runs - p,
        "by_term": {
            t: (None if not np.isfinite(v) else float(v)) for t, v in zip(terms, pw, strict=True)
        },
        "min": float(finite.min()) if finite.size else None,
        "runs_needed": needed,
    }


def figures_of_merit(
    model: CodedModel,
    space: FactorSpace,
    U: np.ndarray,
    *,
    reg: Region | None = None,
    power: dict[str, float] | None = None,
    seed: int = 0,
) -> dict[str, Any]:
    """Every figure of merit of the coded runs ``U`` (n, k) for ``model``."""
    n, p = len(U), model.p
    if n < p:
        raise BadInput(f"design: {n} runs are fewer than the {p} model parameters")
    F = model(U)
    XtX = F.T @ F
    rank = np.linalg.matrix_rank(F)
    if rank < p:
        raise BadInput(
            f"design: the matrix cannot estimate the model (rank {rank} of {p} terms); "
            "add runs, levels or centre points"
        )
    XtX_inv = np.linalg.inv(XtX)
    reg = reg or region(model, space, seed)
    opt = d_optimum(model, space, extra=U, seed=seed, search=reg.search)
    ld = logdet_normalised(F)
    d_eff = float(np.exp((ld - opt.logdet) / p))
    vmax, where = max_prediction_variance(model, space, XtX_inv, np.vstack([reg.search, U]))
    v = vifs(F, model)
    n_distinct = distinct_points(U)
    out: dict[str, Any] = {
        "n_runs": n,
        "n_parameters": p,
        "d_efficiency": d_eff,
        "d_criterion": float(np.exp(ld / p)),
        "d_optimum": float(np.exp(opt.logdet / p)),
        "d_optimum_gap": opt.gap,
        "g_efficiency": float(p / (n * vmax)),
        "max_prediction_variance": float(vmax),
        "max_variance_at": [float(x) for x in where],
        "i_criterion": float(np.trace(XtX_inv @ reg.moments)),
        "i_moments": reg.moments_method,
        "a_criterion": float(np.trace(XtX_inv)),
        "max_vif": float(max(v.values())) if v else 1.0,
        "vif": v,
        "condition_number": condition_number(F),
        "df_pure_error": n - n_distinct,
        "df_lack_of_fit": n_distinct - p,
        "df_residual": n - p,
    }
    if power:
        out["power"] = power_table(
            XtX_inv, n, term_spans(model, reg.search), [str(t) for t in model.terms], **power
        )
    return out
