"""Identification of indicial models from dynamic runs (the seed's two stages, and a
frequency-domain cross-check).

1. Equation error: for constant b the model is linear in the other parameters (the lag
   regressors are the inputs ``term(alpha) alpha_dot`` filtered by the exact state
   recursion); b is chosen on a log grid refined by a bounded scalar search, then stepwise
   regression (partial F from the coloured-residual covariance) picks the terms of
   C_static (unless given), C_q and a; terms of b(alpha) enter by the same test on their
   linearised regressors ``d C / d b_j``.
2. Output error, maximum likelihood: Gauss-Newton (modified Newton-Raphson) on
   ``J = 1/2 sum v^2 / R + N/2 ln R`` with the Fisher information ``M = S'S / R`` from the
   output sensitivities S (exact derivatives of the discrete recursion), R re-estimated from
   the residuals each iteration, step halving when J rises. Error bounds: the coloured
   residual covariance ``M^-1 (S' R_vv S / R^2) M^-1`` (Eq. 16-17, ``tunnelsid.model.stats``);
   the white one is kept too.
3. :func:`frequency_domain_output_error`: the same structure fitted by output error in the
   frequency domain (the runs' excited frequencies and the mean, finite Fourier transforms of
   residuals and sensitivities), residual-based error bounds: a cross-check of the
   time-domain model on the frequencies the runs excite.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.linalg
from scipy import signal

from ..errors import BadInput
from ..terms import Term, design_matrix, parse_terms, polynomial_terms, term_variables
from ..validate import finite_or_none
from . import indicial_lag as lag
from . import stats as mstats
from .indicial import (
    PARTS,
    DynamicRun,
    IndicialModel,
    Part,
    dynamic_runs,
    part_from_json,
)
from .linear import Model

# -- identification --------------------------------------------------------------------------


@dataclass
class _RunTerms:
    """Per-run regressors: static X_s (n, ps), damping Q (n, pq) = (l/V) q X_q,
    lag inputs U (pa, n) = X_a alpha_dot, b terms at mid-interval Xb (n-1, pb), h."""

    y: np.ndarray
    static: np.ndarray  # fixed static values, or zeros when the static part is identified
    Xs: np.ndarray
    Q: np.ndarray
    U: np.ndarray
    Xb: np.ndarray
    h: np.ndarray


def _run_terms(
    run: DynamicRun, response: str, s_terms, q_terms, a_terms, b_terms, fixed_static
) -> _RunTerms:
    cols = run.columns
    n = run.n
    mid = {k: 0.5 * (v[:-1] + v[1:]) for k, v in cols.items()}

    def X(terms, c, m):
        return design_matrix(terms, c) if terms else np.zeros((m, 0))

    return _RunTerms(
        y=cols[response],
        static=fixed_static(run) if fixed_static else np.zeros(n),
        Xs=X(s_terms, cols, n),
        Q=X(q_terms, cols, n) * (run.l_over_V * cols["q"])[:, None],
        U=(X(a_terms, cols, n) * cols["alpha_dot"][:, None]).T,
        Xb=X(b_terms, mid, n - 1),
        h=np.diff(run.time),
    )


def _lag_regressors(rt: _RunTerms, b: float) -> np.ndarray:
    """States xi_j (n, pa) of x_dot = -b x + U_j for a constant b, so that x = xi @ a.

    With uniform sampling the recursion has constant coefficients: an IIR filter."""
    if rt.U.shape[0] == 0:
        return np.zeros((rt.y.size, 0))
    if np.ptp(rt.h) <= 1e-9 * rt.h[0]:
        d = lag.discretise(rt.h[:1], b)
        w = lag.forcing(d, rt.U)
        x = np.zeros((rt.U.shape[0], rt.y.size))
        x[:, 1:] = signal.lfilter([1.0], [1.0, -float(d.phi[0])], w, axis=1)
        return x.T
    d = lag.discretise(rt.h, b)
    return lag.state_scan(d.z, lag.forcing(d, rt.U)).T


def _response_and_sensitivities(
    rt: _RunTerms, theta: np.ndarray, sizes: tuple[int, int, int, int]
) -> tuple[np.ndarray, np.ndarray]:
    """Model output for one run and dC/dtheta (n, p), theta = [c_s, c_q, c_a, c_b]."""
    ps, pq, pa, pb = sizes
    cs, cq, ca, cb = np.split(theta, np.cumsum([ps, pq, pa]))
    y = rt.static + rt.Xs @ cs + rt.Q @ cq
    if pa == 0:
        return y, np.hstack([rt.Xs, rt.Q])
    b = rt.Xb @ cb
    d = lag.discretise(rt.h, b)
    xi = lag.state_scan(d.z, lag.forcing(d, rt.U))  # (pa, n)
    x = ca @ xi
    y = y - x
    u = ca @ rt.U
    common = d.dphi_db * x[:-1] + d.dg_now_db * u[:-1] + d.dg_next_db * u[1:]
    dx_db = lag.state_scan(d.z, (rt.Xb * common[:, None]).T)  # (pb, n)
    S = np.hstack([rt.Xs, rt.Q, -xi.T, -dx_db.T])
    return y, S


def identify(
    data: Any,
    response: str,
    *,
    static: Model | Sequence[str | Term] | str | Mapping[str, Any] | None = None,
    a_terms: Sequence[str | Term] | str | None = None,
    b_terms: Sequence[str | Term] | str | None = None,
    cq_terms: Sequence[str | Term] | str | None = None,
    max_order: int = 2,
    static_order: int = 3,
    l: float | None = None,
    V: float | None = None,
    f_enter: float = 20.0,
    f_remove: float = 20.0,
    b_range: tuple[float, float] | None = None,
    max_iterations: int = 50,
    max_rounds: int = 4,
    tolerance: float = 1e-9,
) -> IndicialModel:
    """Identify ``C = C_static + (l/V) C_q q - x``, ``x_dot = -b x + a alpha_dot`` from runs.

    ``static``: a :class:`Model` or ``{"terms", "coefficients"}`` (fixed, not identified), a
    list of terms (identified on those terms) or None (terms selected from the alpha
    polynomials up to ``static_order``). ``a_terms``, ``b_terms``, ``cq_terms``: given terms
    are used as they are; None selects them from the alpha polynomials up to ``max_order``.
    ``a_terms=[]`` gives the quasi-steady model ``C_static + (l/V) C_q q``. ``b_range`` (1/s)
    bounds the stage-1 search for b.

    Selection: stage 1 is equation error at the best constant b with stepwise regression
    (partial F on the coloured-residual variance, thresholds ``f_enter``/``f_remove``) over
    the C_static, C_q and a candidates. The structure, now with the candidates of b(alpha),
    is then re-tested by the same stepwise on the output-error linearisation at the ML
    estimate (pseudo-output ``y - y_hat + S theta`` on the sensitivities S), alternating with
    output error, until it no longer changes (at most ``max_rounds`` times).
    """
    if not isinstance(response, str) or not response:
        raise BadInput("indicial: give the response to model (e.g. CL)")
    for name, value in (("max_order", max_order), ("static_order", static_order)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 0:
            raise BadInput(f"indicial: {name} = {value!r} must be an integer >= 0")
    for name, value in (("f_enter", f_enter), ("f_remove", f_remove)):
        if not (np.isfinite(value) and value > 0):
            raise BadInput(f"indicial: {name} = {value!r} must be a positive number")
    if f_remove > f_enter:
        raise BadInput(f"indicial: f_remove = {f_remove:g} above f_enter = {f_enter:g} would cycle")
    runs = dynamic_runs(data, [response], l=l, V=V)

    # -- candidates per part; `given[part]` is None where the part's terms are selected
    fixed_static, static_part = _fixed_static(static, runs)
    alpha_polys = polynomial_terms(["alpha"], max_order)
    given = {
        "static": [] if fixed_static else _given_terms(static),
        "q": _given_terms(cq_terms),
        "a": _given_terms(a_terms),
        "b": _given_terms(b_terms),
    }
    cands = {
        "static": polynomial_terms(["alpha"], static_order)
        if given["static"] is None
        else given["static"],
        "q": alpha_polys if given["q"] is None else given["q"],
        "a": alpha_polys if given["a"] is None else given["a"],
        "b": alpha_polys if given["b"] is None else given["b"],
    }
    if cands["a"] and given["b"] == []:
        raise BadInput("b_terms: a lag (a terms) needs at least one b term, e.g. '1'")
    if not cands["a"]:
        cands["b"] = []
    for v in term_variables(t for ts in cands.values() for t in ts):
        if v not in runs[0].columns:
            raise BadInput(f"DATA: no variable {v!r} (a model term needs it)")
    info: dict[str, Any] = {"method": "equation error (stepwise) + output-error ML"}

    # -- stage 1: equation error at the best constant b, stepwise on C_static, C_q, a
    lin = ("static", "q", "a")
    rts = [
        _run_terms(r, response, cands["static"], cands["q"], cands["a"], [Term()], fixed_static)
        for r in runs
    ]
    b0 = _stage1_b(rts, runs, b_range) if cands["a"] else float("nan")
    info["stage1_b"] = finite_or_none(b0)
    A, yv = _stack_ee(rts, b0)
    theta_full = _lsq(A, yv)
    r_vv, _ = mstats.residual_autocovariance(_split_rows(yv - A @ theta_full, runs))
    labels = [(p, t) for p in lin for t in cands[p]]
    sw = stepwise(
        A.T @ A,
        A.T @ yv,
        mstats.coloured_middle(r_vv, _split_rows(A, runs)),
        forced=_forced(labels, given),
        candidates=range(len(labels)),
        f_enter=f_enter,
        f_remove=f_remove,
    )
    coef = {labels[j]: c for j, c in zip(sw.selected, sw.coefficients, strict=True)}
    if any(p == "a" for p, _ in coef):
        b_terms0 = cands["b"] if given["b"] is not None else [Term()]
        for t, c in zip(b_terms0, _initial_b(b_terms0, runs, b0), strict=True):
            coef[("b", t)] = c
    info["stage1_selection"] = _structure_text(coef)

    # -- stage 2: output error, alternating with stepwise on its linearisation
    rounds = []
    visited = []
    for _ in range(max(1, max_rounds)):
        theta, oe = _output_error_on(coef, runs, response, fixed_static, max_iterations, tolerance)
        coef = theta
        visited.append(frozenset(coef))
        rounds.append({**_structure_text(coef), "iterations": oe["iterations"]})
        if all(given[p] is not None for p in PARTS):
            break
        new = _reselect(coef, cands, given, runs, response, fixed_static, b0, f_enter, f_remove)
        if frozenset(new) in visited:  # unchanged, or back to an earlier one: stop here
            break
        coef = new
    else:
        theta, oe = _output_error_on(coef, runs, response, fixed_static, max_iterations, tolerance)
        coef = theta
    info["selection_rounds"] = rounds

    # -- statistics at the ML estimate
    structure = {p: [t for (q, t) in coef if q == p] for p in PARTS}
    v, S = oe.pop("residuals"), oe.pop("sensitivities")
    info.update(oe)
    resid, Ss = _split_rows(v, runs), _split_rows(S, runs)
    R = float(v @ v / v.size)
    StS = S.T @ S
    norm = np.sqrt(np.diag(StS))
    scaled = StS / np.outer(norm, norm) if np.all(norm > 0) else None
    if scaled is None or np.linalg.cond(scaled) > 1e12:
        raise BadInput(
            "indicial: the parameters are not identifiable from these runs (singular"
            " information matrix); add runs at other frequencies or give fewer terms"
        )
    info_inv = np.linalg.inv(scaled) / np.outer(norm, norm)
    r_oe, K_oe = mstats.residual_autocovariance(resid)
    info["lag_window"] = K_oe
    info["residual_autocorrelation_lag1"] = (
        float(r_oe[1] / r_oe[0]) if r_oe.size > 1 and r_oe[0] > 0 else 0.0
    )
    info["rms_per_run"] = {
        str(r.run): float(np.sqrt(np.mean(e**2))) for r, e in zip(runs, resid, strict=True)
    }
    parts = {p: Part(structure[p], np.array([coef[(p, t)] for t in structure[p]])) for p in PARTS}
    return IndicialModel(
        response=response,
        l=float(runs[0].l),
        V=float(runs[0].V),
        static=static_part if static_part is not None else parts["static"],
        q=parts["q"],
        a=parts["a"],
        b=parts["b"],
        parameters=[f"{p}:{t}" for p in PARTS for t in structure[p]],
        covariance=mstats.sandwich(info_inv, mstats.coloured_middle(r_oe, list(Ss))),
        white_covariance=R * info_inv,
        static_fixed=static_part is not None,
        rms_fit=float(np.sqrt(R)),
        noise_sigma=float(np.sqrt(R)),
        n_runs=len(runs),
        n_samples=int(v.size),
        ranges={
            "alpha": [
                float(min(r["alpha"].min() for r in runs)),
                float(max(r["alpha"].max() for r in runs)),
            ]
        },
        info=info,
    )


def _fixed_static(static: Any, runs: Sequence[DynamicRun]):
    """(function run -> static values, Part) for a fixed static model, else (None, None)."""
    if isinstance(static, Model):
        part = Part(list(static.terms), np.asarray(static.coefficients, dtype=float))
    elif isinstance(static, Mapping):
        part = part_from_json(static, "static")
    else:
        return None, None
    missing = [v for v in term_variables(part.terms) if v not in runs[0].columns]
    if missing:
        raise BadInput(f"static model: the dynamic data has no {missing[0]!r}")
    return (lambda run: part.evaluate(run.columns, run.n)), part


def _forced(labels: Sequence[tuple[str, Term]], given: Mapping[str, Any]) -> list[int]:
    """Columns that never leave: the static constant, b's constant, every given term."""
    return [
        j
        for j, (p, t) in enumerate(labels)
        if given[p] is not None or (p in ("static", "b") and t.is_constant)
    ]


def _structure_text(coef: Mapping[tuple[str, Term], float]) -> dict[str, list[str]]:
    return {p: [str(t) for (q, t) in coef if q == p] for p in PARTS}


def _stage1_b(rts: Sequence[_RunTerms], runs: Sequence[DynamicRun], b_range) -> float:
    """Constant b (1/s) minimising the equation-error rss: a log grid, then a bounded search."""
    from scipy.optimize import minimize_scalar

    # the b-independent columns' cross products once; per b only the lag columns are new
    F = np.vstack([np.hstack([rt.Xs, rt.Q]) for rt in rts])
    y = np.concatenate([rt.y - rt.static for rt in rts])
    FtF, Fty, yty = F.T @ F, F.T @ y, float(y @ y)

    def rss(b0: float) -> float:
        Xi = -np.vstack([_lag_regressors(rt, b0) for rt in rts])
        G = np.block([[FtF, F.T @ Xi], [Xi.T @ F, Xi.T @ Xi]])
        g = np.concatenate([Fty, Xi.T @ y])
        scale = np.sqrt(np.clip(np.diag(G), 1e-300, None))
        theta = np.linalg.lstsq(G / np.outer(scale, scale), g / scale, rcond=1e-12)[0] / scale
        return yty - float(theta @ g)

    h_min = min(float(np.min(r.h)) for r in rts)
    t_max = max(float(r.time[-1]) for r in runs)
    lo, hi = b_range or (0.5 / t_max, 0.5 / h_min)
    if not (0 < lo < hi):
        raise BadInput(f"b_range {b_range!r}: expected 0 < low < high (1/s)")
    grid = np.geomspace(lo, hi, 20)
    values = np.array([rss(b) for b in grid])
    i = int(np.argmin(values))
    bounds = (np.log(grid[max(i - 1, 0)]), np.log(grid[min(i + 1, grid.size - 1)]))
    res = minimize_scalar(
        lambda lb: rss(float(np.exp(lb))), bounds=bounds, method="bounded", options={"xatol": 1e-4}
    )
    return float(np.exp(res.x)) if res.fun <= values[i] else float(grid[i])


def _output_error_on(coef, runs, response, fixed_static, max_iterations, tolerance):
    """Output error on the structure ``coef`` ({(part, term): start value}); returns the
    estimates in the same form and the iteration record."""
    structure = {p: [t for (q, t) in coef if q == p] for p in PARTS}
    rts = [_run_terms(r, response, *(structure[p] for p in PARTS), fixed_static) for r in runs]
    sizes = tuple(len(structure[p]) for p in PARTS)
    theta0 = np.array([coef[(p, t)] for p in PARTS for t in structure[p]])
    theta, record = _output_error(rts, theta0, sizes, max_iterations, tolerance)
    keys = [(p, t) for p in PARTS for t in structure[p]]
    return dict(zip(keys, theta, strict=True)), record


def _reselect(coef, cands, given, runs, response, fixed_static, b0, f_enter, f_remove):
    """Stepwise on the output-error linearisation at ``coef`` over all candidate terms.

    Regressors are the sensitivities S of every candidate (zero coefficient when out of the
    model), the pseudo-output ``y - y_hat + S theta``; the current terms are the start set.
    """
    theta_of = dict(coef)
    if not any(p == "a" for p, _ in coef):
        if not np.isfinite(b0):
            return coef
        theta_of[("b", Term())] = b0  # test the lag terms at the stage-1 rate
    b_list = cands["b"] if any(p == "a" for p, _ in coef) else [Term()]
    full = {**cands, "b": b_list}
    labels = [(p, t) for p in PARTS for t in full[p]]
    theta = np.array([theta_of.get(k, 0.0) for k in labels])
    sizes = tuple(len(full[p]) for p in PARTS)
    rts = [_run_terms(r, response, *(full[p] for p in PARTS), fixed_static) for r in runs]
    zs, Ss = [], []
    for rt in rts:
        yh, S = _response_and_sensitivities(rt, theta, sizes)
        zs.append(rt.y - yh + S @ theta)
        Ss.append(S)
    live = [j for j, k in enumerate(labels) if np.any(np.concatenate([S[:, j] for S in Ss]))]
    Ss = [S[:, live] for S in Ss]
    labels = [labels[j] for j in live]
    S, z = np.vstack(Ss), np.concatenate(zs)
    # the residual colour is taken from the fit with every candidate in (as stage 1 does):
    # misfit the candidates can explain must not inflate the variances that test them
    full_fit = _lsq(S, z)
    r_vv, _ = mstats.residual_autocovariance(_split_rows(z - S @ full_fit, runs))
    forced = _forced(labels, given)
    if any(p == "a" for p, _ in coef):
        forced += [j for j, (p, t) in enumerate(labels) if p == "b" and t.is_constant]
    else:
        forced = [j for j in forced if labels[j][0] != "b"]
    start = [j for j, k in enumerate(labels) if k in coef]
    sw = stepwise(
        S.T @ S,
        S.T @ z,
        mstats.coloured_middle(r_vv, Ss),
        forced=forced,
        candidates=range(len(labels)),
        f_enter=f_enter,
        f_remove=f_remove,
        start=start,
    )
    new = {labels[j]: c for j, c in zip(sw.selected, sw.coefficients, strict=True)}
    if not any(p == "a" for p, _ in new):
        new = {k: c for k, c in new.items() if k[0] != "b"}
    elif not any(p == "b" for p, _ in new):
        new[("b", Term())] = b0
    return new


def _given_terms(x: Sequence[str | Term] | str | None) -> list[Term] | None:
    """None (select the terms), [] (no terms) or the parsed terms."""
    if x is None:
        return None
    if isinstance(x, str) and not x.strip() or (not isinstance(x, str) and len(x) == 0):
        return []
    return parse_terms(x)


def _stack_ee(rts: Sequence[_RunTerms], b0: float) -> tuple[np.ndarray, np.ndarray]:
    """Equation-error regressors [X_s, Q, -xi(b0)] and target y - fixed static, all runs."""
    A = np.vstack([np.hstack([rt.Xs, rt.Q, -_lag_regressors(rt, b0)]) for rt in rts])
    y = np.concatenate([rt.y - rt.static for rt in rts])
    return A, y


def _lsq(A: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Least squares by the normal equations, equilibrated (unit diagonal) and solved by
    Cholesky; the SVD solution when they are ill-conditioned. Tall, thin systems only."""
    if A.shape[1] == 0:
        return np.zeros(0)
    G = A.T @ A
    d = np.sqrt(np.diag(G))
    d = np.where(d > 0, d, 1.0)
    Gs = G / np.outer(d, d)
    try:
        if np.linalg.cond(Gs) < 1e10:
            return scipy.linalg.cho_solve(scipy.linalg.cho_factor(Gs), (A.T @ y) / d) / d
    except np.linalg.LinAlgError:
        pass
    return np.linalg.lstsq(A, y, rcond=None)[0]


def _split_rows(M: np.ndarray, runs: Sequence[DynamicRun]) -> list[np.ndarray]:
    return np.split(M, np.cumsum([r.n for r in runs])[:-1], axis=0)


def _initial_b(b_terms: Sequence[Term], runs: Sequence[DynamicRun], b0: float) -> np.ndarray:
    """Coefficients of b(alpha) closest (least squares over the data) to the constant b0."""
    X = np.vstack([design_matrix(list(b_terms), r.columns) for r in runs])
    coef = _lsq(X, np.full(X.shape[0], b0))
    return coef


def _halving_step(theta: np.ndarray, step: np.ndarray, evaluate: Any, cost: float):
    """The Gauss-Newton step with halving: (lam, theta + lam step, evaluate(it)) for the
    largest lam = 1, 1/2, 1/4, ... above 1e-6 whose cost (the first value ``evaluate``
    returns) is finite and not above ``cost``; None when no such lam exists."""
    lam = 1.0
    while lam > 1e-6:
        trial = theta + lam * step
        result = evaluate(trial)
        if np.isfinite(result[0]) and result[0] <= cost:
            return lam, trial, result
        lam *= 0.5
    return None


def _output_error(rts, theta, sizes, max_iterations, tolerance):
    """Gauss-Newton on J = 1/2 sum v^2/R + N/2 ln R, R = v'v/N re-estimated each iteration.

    The Gauss-Newton step (S'S/R)^-1 S'v/R does not depend on R; the cost compared between
    iterations is N/2 ln(v'v/N), its concentrated form. A step that raises J is halved.
    Returns the estimate, the record, and the residuals and sensitivities at the estimate.
    """
    N = sum(rt.y.size for rt in rts)

    def evaluate(th):
        ys, Ss = zip(*(_response_and_sensitivities(rt, th, sizes) for rt in rts), strict=True)
        v = np.concatenate([rt.y - yh for rt, yh in zip(rts, ys, strict=True)])
        return 0.5 * N * np.log(max(float(v @ v) / N, 1e-300)), v, np.vstack(Ss)

    J, v, S = evaluate(theta)
    history = [float(J)]
    converged = False
    it = 0
    while it < max_iterations:
        it += 1
        step = _lsq(S, v)
        found = _halving_step(theta, step, evaluate, J)
        if found is None:
            converged = True  # no descent along the Gauss-Newton direction: at the minimum
            break
        lam, trial, (J_trial, v_trial, S_trial) = found
        dJ = J - J_trial
        theta, J, v, S = trial, J_trial, v_trial, S_trial
        history.append(float(J))
        scale = np.maximum(np.abs(theta), 1e-12)
        if dJ < tolerance * max(abs(J), 1.0) or np.max(np.abs(lam * step) / scale) < 1e-8:
            converged = True
            break
    record = {"iterations": it, "converged": converged, "cost_history": history}
    return theta, {**record, "residuals": v, "sensitivities": S}


def quasi_steady(data: Any, response: str, **options: Any) -> IndicialModel:
    """The quasi-steady model ``C_static(alpha) + (l/V) C_q(alpha) q`` (no lag state)."""
    options = {**options, "a_terms": [], "b_terms": None}
    model = identify(data, response, **options)
    model.info["method"] = "quasi-steady: stepwise least squares, no lag state"
    return model


# -- frequency-domain output error -----------------------------------------------------------


def frequency_domain_output_error(
    model: IndicialModel,
    data: Any,
    *,
    max_iterations: int = 50,
    tolerance: float = 1e-10,
) -> IndicialModel:
    """``model``'s structure refitted by output error in the frequency domain.

    For every run the frequencies it excites (``indicial_frequency.run_frequencies``: a
    sweep's harmonics, an oscillation's frequency, a ramp's strong harmonics) and w = 0 (the
    mean) are kept. The residuals v = C - C_model(theta) and the output sensitivities S of
    the time-domain model are transformed there by the high-accuracy finite Fourier
    transform (divided by sqrt(T) so every run's noise counts alike); Gauss-Newton
    minimises ``sum |V(w)|^2`` (real and imaginary parts) from the time-domain estimate,
    with step halving. Error bounds are residual-based, ``s^2 (J'J)^-1`` with J the
    transformed sensitivities and ``s^2 = |V|^2 / (n_equations - p)``: noise off the
    excited frequencies does not enter, and frequencies a record spans apart are nearly
    uncorrelated even when the noise is coloured. A fixed static part stays fixed.
    """
    from .indicial_frequency import fourier_transform, run_frequencies

    response = model.response
    runs = model.runs_of(data, [response])
    fixed = model.static_fixed
    terms = {p: ([] if p == "static" and fixed else list(model.part(p).terms)) for p in PARTS}

    def fixed_static(run: DynamicRun) -> np.ndarray:
        return model.static.evaluate(run.columns, run.n)

    rts = [
        _run_terms(r, response, *(terms[p] for p in PARTS), fixed_static if fixed else None)
        for r in runs
    ]
    sizes = tuple(len(terms[p]) for p in PARTS)
    theta = np.concatenate([model.part(p).coefficients for p in PARTS if terms[p]])
    freqs = [np.concatenate([[0.0], run_frequencies(r)[1]]) for r in runs]

    def evaluate(th: np.ndarray):
        res, jac, vs = [], [], []
        for rt, run, w in zip(rts, runs, freqs, strict=True):
            yh, S = _response_and_sensitivities(rt, th, sizes)
            v = rt.y - yh
            T = float(run.time[-1] - run.time[0])
            F = fourier_transform(run.time, np.vstack([v, S.T]), w) / np.sqrt(T)
            pos = w > 0
            res.append(np.concatenate([F[0].real, F[0].imag[pos]]))
            jac.append(np.hstack([F[1:].real, F[1:].imag[:, pos]]).T)
            vs.append(v)
        r = np.concatenate(res)
        return float(r @ r), r, np.vstack(jac), np.concatenate(vs)

    cost, r, J, v = evaluate(theta)
    it, converged = 0, False
    while it < max_iterations:
        it += 1
        step = np.linalg.lstsq(J, r, rcond=None)[0]
        found = _halving_step(theta, step, evaluate, cost)
        if found is None:
            converged = True  # no descent along the Gauss-Newton direction: at the minimum
            break
        _, trial, (c_t, r_t, J_t, v_t) = found
        done = cost - c_t <= tolerance * max(cost, 1e-300)
        theta, cost, r, J, v = trial, c_t, r_t, J_t, v_t
        if done:
            converged = True
            break
    n_eq, p = J.shape
    if n_eq <= p:
        raise BadInput(
            f"frequency-domain fit: {n_eq} equations for {p} parameters; add runs or frequencies"
        )
    norm = np.sqrt(np.einsum("ij,ij->j", J, J))
    if np.any(norm == 0) or np.linalg.cond(J / norm) > 1e10:
        raise BadInput(
            "frequency-domain fit: the parameters are not identifiable at the runs' excited"
            " frequencies; add runs at other frequencies or give fewer terms"
        )
    cov = cost / (n_eq - p) * np.linalg.inv(J.T @ J)
    cov = 0.5 * (cov + cov.T)
    values = dict(zip(PARTS, np.split(theta, np.cumsum(sizes)[:-1]), strict=True))
    parts = {
        p: model.static if (p == "static" and fixed) else Part(terms[p], values[p]) for p in PARTS
    }
    R = float(v @ v / v.size)
    return IndicialModel(
        response=response,
        l=model.l,
        V=model.V,
        static=parts["static"],
        q=parts["q"],
        a=parts["a"],
        b=parts["b"],
        parameters=[f"{p}:{t}" for p in PARTS for t in terms[p]],
        covariance=cov,
        white_covariance=cov,
        static_fixed=fixed,
        rms_fit=float(np.sqrt(R)),
        noise_sigma=float(np.sqrt(R)),
        n_runs=len(runs),
        n_samples=int(v.size),
        ranges=dict(model.ranges),
        info={
            "method": "frequency-domain output error (excited frequencies and the mean)",
            "iterations": it,
            "converged": converged,
            "n_equations": int(n_eq),
            "frequencies_hz": {
                str(run.run): [float(x / (2 * np.pi)) for x in w]
                for run, w in zip(runs, freqs, strict=True)
            },
        },
    )


def compare_models(reference: IndicialModel, other: IndicialModel) -> list[dict[str, Any]]:
    """Parameter by parameter: both estimates, both standard errors and
    ``z = (other - reference) / se_other`` (the cross-check's distance)."""
    rows = []
    for part in PARTS:
        se_r, se_o = reference.std_errors(part), other.std_errors(part)
        if se_o is None:
            continue
        for j, t in enumerate(other.part(part).terms):
            ref = reference.part(part)
            if t not in ref.terms:
                continue
            i = ref.terms.index(t)
            diff = float(other.part(part).coefficients[j] - ref.coefficients[i])
            rows.append(
                {
                    "parameter": f"{part}:{t}",
                    "time_domain": float(ref.coefficients[i]),
                    "time_domain_std": None if se_r is None else float(se_r[i]),
                    "frequency_domain": float(other.part(part).coefficients[j]),
                    "frequency_domain_std": float(se_o[j]),
                    "z": diff / float(se_o[j]) if se_o[j] > 0 else None,
                }
            )
    return rows


# -- stepwise regression with coloured partial F ---------------------------------------------


@dataclass
class StepwiseResult:
    selected: list[int]
    coefficients: np.ndarray
    steps: list[dict]


def stepwise(
    gram: np.ndarray,
    xty: np.ndarray,
    middle: np.ndarray,
    *,
    forced: Sequence[int],
    candidates: Sequence[int],
    f_enter: float,
    f_remove: float,
    start: Sequence[int] = (),
) -> StepwiseResult:
    """Stepwise regression from sufficient statistics (Klein & Morelli Eq. 20-26).

    ``gram = X'X``, ``xty = X'y``, ``middle = X' R_vv X`` (coloured-residual middle matrix from
    the residuals of the full candidate model). The partial F of term j in a model A is
    ``theta_j^2 / var_j`` with ``var = (X_A'X_A)^-1 middle_A (X_A'X_A)^-1``. At each step the
    candidate with the largest partial F enters if F > f_enter; then any term whose partial F
    is below f_remove leaves (the weakest first). Forced columns never leave.
    """
    forced = list(dict.fromkeys(forced))
    pool = [c for c in dict.fromkeys(candidates) if c not in forced]
    model = forced + [c for c in start if c in pool]
    steps: list[dict] = []
    seen: set[tuple[int, ...]] = {tuple(sorted(model))}

    def partial_f(cols: list[int]) -> tuple[np.ndarray, np.ndarray]:
        if not cols:
            return np.zeros(0), np.zeros(0)
        A = gram[np.ix_(cols, cols)]
        try:
            A_inv = np.linalg.inv(A)
        except np.linalg.LinAlgError:
            return np.zeros(len(cols)), np.zeros(len(cols))
        theta = A_inv @ xty[cols]
        var = np.diag(mstats.sandwich(A_inv, middle[np.ix_(cols, cols)]))
        with np.errstate(divide="ignore", invalid="ignore"):
            F = np.where(var > 0, theta**2 / var, 0.0)
        return theta, F

    for _ in range(4 * len(pool) + 4):
        best, best_f = None, f_enter
        for c in pool:
            if c in model:
                continue
            _, F = partial_f(model + [c])
            if F.size and F[-1] > best_f:
                best, best_f = c, float(F[-1])
        changed = False
        if best is not None and tuple(sorted(model + [best])) not in seen:
            model.append(best)
            seen.add(tuple(sorted(model)))
            steps.append({"enter": best, "F": best_f})
            changed = True
        while True:
            _, F = partial_f(model)
            free = [i for i, c in enumerate(model) if c not in forced]
            if not free:
                break
            worst = min(free, key=lambda i: F[i])
            if F[worst] >= f_remove:
                break
            steps.append({"remove": model[worst], "F": float(F[worst])})
            model.pop(worst)
            seen.add(tuple(sorted(model)))
            changed = True
        if not changed:
            break
    theta, _ = partial_f(model)
    return StepwiseResult(selected=model, coefficients=theta, steps=steps)
