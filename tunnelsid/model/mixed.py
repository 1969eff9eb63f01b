"""Mixed estimation: least squares with prior information (Klein & Morelli Eq. 28).

Measurements ``y = X theta + v`` (Cov v = sigma^2 I) and prior information
``d = A theta + zeta`` (Cov zeta = Sigma_d) combine into

    theta = (X'X / sigma^2 + A' Sigma_d^-1 A)^-1 (X'y / sigma^2 + A' Sigma_d^-1 d)
    Cov theta = (X'X / sigma^2 + A' Sigma_d^-1 A)^-1

computed as one least-squares problem on the stacked, whitened system (QR, never the normal
equations). sigma^2 comes from the ordinary fit's residual unless given. Typical use: a
derivative known from an earlier test or from theory where the new data barely excite it.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from .. import data as tsdata
from ..errors import BadInput
from ..terms import Term, parse_term
from .linear import Model, _table, assemble, prepare


def prior_system(
    terms: Sequence[Term], priors: Mapping[str | Term, tuple[float, float]]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A, d and Cov(zeta) for independent priors ``{term: (value, std)}`` on coefficients."""
    p = len(terms)
    rows, d, var = [], [], []
    for key, spec in priors.items():
        t = parse_term(key)
        if t not in terms:
            raise BadInput(f"prior on {str(t)!r}: not one of the model terms")
        try:
            value, std = (float(v) for v in spec)
        except (TypeError, ValueError):
            raise BadInput(f"prior on {str(t)!r}: expected (value, standard deviation)") from None
        if not np.isfinite(value) or not np.isfinite(std) or std <= 0:
            raise BadInput(f"prior on {str(t)!r}: value finite and standard deviation > 0")
        row = np.zeros(p)
        row[list(terms).index(t)] = 1.0
        rows.append(row)
        d.append(value)
        var.append(std**2)
    return np.array(rows).reshape(-1, p), np.array(d), np.diag(var)


def fit_mixed(
    data: Any,
    response: str,
    terms: Sequence[str | Term] | str,
    priors: Mapping[str | Term, tuple[float, float]] | None = None,
    *,
    A: np.ndarray | None = None,
    d: np.ndarray | None = None,
    prior_cov: np.ndarray | None = None,
    sigma2: float | None = None,
    exclude_nonfinite: bool = False,
) -> Model:
    """Least squares on ``terms`` combined with prior information (Eq. 28).

    Give ``priors={"de": (-0.02, 0.002)}`` (value, std on a coefficient) or the general form
    ``A`` (q, p), ``d`` (q,), ``prior_cov`` (q, q). ``model.info['mixed']`` records the prior
    and each coefficient's variance relative to the data-only fit.
    """
    data, held_out = tsdata.split_confirmation(_table(data))
    frame, mask, terms, X, y = prepare(data, response, terms, exclude_nonfinite=exclude_nonfinite)
    n, p = X.shape
    if priors:
        if A is not None:
            raise BadInput("mixed estimation: give priors or A/d/prior_cov, not both")
        A, d, prior_cov = prior_system(terms, priors)
    if A is None or d is None:
        raise BadInput("mixed estimation: no prior information given")
    A = np.atleast_2d(np.asarray(A, dtype=float))
    d = np.atleast_1d(np.asarray(d, dtype=float))
    q = d.size
    if A.shape != (q, p):
        raise BadInput(f"mixed estimation: A must be ({q}, {p}) for {p} terms")
    S = np.eye(q) if prior_cov is None else np.asarray(prior_cov, dtype=float)
    if S.ndim == 1:
        S = np.diag(S)
    if S.shape != (q, q):
        raise BadInput(f"mixed estimation: prior_cov must be ({q}, {q})")
    try:
        Lc = np.linalg.cholesky(S)
    except np.linalg.LinAlgError:
        raise BadInput("mixed estimation: prior_cov is not positive definite") from None
    Q, R = np.linalg.qr(X)
    Rinv = np.linalg.solve(R, np.eye(p))
    xtx_inv = Rinv @ Rinv.T
    if sigma2 is None:
        if n <= p:
            raise BadInput(f"mixed estimation: {n} points leave no residual to estimate sigma")
        theta_ols = Rinv @ (Q.T @ y)
        e = y - X @ theta_ols
        sigma2 = float(e @ e) / (n - p)
    if not np.isfinite(sigma2) or sigma2 <= 0:
        raise BadInput(f"mixed estimation: sigma^2 {sigma2} must be positive")
    s = np.sqrt(sigma2)
    Aw = np.linalg.solve(Lc, A)  # Sigma^-1/2 A
    dw = np.linalg.solve(Lc, d)
    stacked = np.vstack([X / s, Aw])
    rhs = np.concatenate([y / s, dw])
    Qs, Rs = np.linalg.qr(stacked)
    theta = np.linalg.solve(Rs, Qs.T @ rhs)
    Rsi = np.linalg.solve(Rs, np.eye(p))
    cov = Rsi @ Rsi.T
    model = assemble(
        frame, mask, response, terms, X, y, theta, xtx_inv, Q, method="mixed", covariance=cov, R=R
    )
    var_ols = sigma2 * np.diag(xtx_inv)
    model.info["mixed"] = {
        "A": A,
        "d": d,
        "prior_cov": S,
        "sigma2": float(sigma2),
        "ols_std_errors": [float(v) for v in np.sqrt(var_ols)],
        # Var(mixed) / Var(data alone): 1 = the prior adds nothing, 0 = the prior decides
        "variance_ratio": [float(v) for v in np.diag(cov) / var_ols],
    }
    from .confirmation import attach_confirmation

    return attach_confirmation(model, held_out)
