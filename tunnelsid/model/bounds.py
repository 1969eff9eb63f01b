"""The bounds of a linear model's predictions: the model error the leave-one-out errors show,
the noise of a new point and the one rule every bound follows (:class:`BoundRule`).

    s^2(x) = x' Cov x + s_x^2 + tau^2,     half width t_nu(x) s(x)

``Model.interval``, the confirmation tests and the database cells use it.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy import stats


def t_quantile(dof: int, level: float) -> float:
    """The two-sided Student-t quantile t_{dof} of an interval at ``level`` (dof >= 1)."""
    return float(stats.t.ppf(0.5 + level / 2.0, max(int(dof), 1)))


#: Level of the lack-of-fit test below which the bounds take their noise from the pure
#: error and their model error from it (a pretest: where it passes, the residual pools both).
LOF_LEVEL = 0.05


def _model_dof(model: Any) -> int:
    """N - p of a linear model (its ``dof``, else from ``n_points`` and ``terms``)."""
    dof = getattr(model, "dof", None)
    return int(getattr(model, "n_points", 0)) - len(model.terms) if dof is None else int(dof)


def noise_at(sigma: float, weights: Mapping[str, Any] | None, frame: Any) -> float | np.ndarray:
    """The standard deviation of a new measurement's noise at each row of ``frame`` for a
    model whose point of weight 1 has noise ``sigma``: sigma for equal weights, else sigma
    / sqrt(w(x)) by the fit's own weight rule ``weights`` (``info['weights']``; a variance
    model in qbar at the rows' qbar, :func:`tunnelsid.model.weights.noise_scale`)."""
    from .weights import noise_scale

    if (weights or {}).get("source", "equal") == "equal":
        return sigma
    scale, _ = noise_scale(dict(weights), frame)
    return sigma if scale is None else sigma * scale


def loo_moments(resid: np.ndarray, one_minus_h: np.ndarray) -> np.ndarray:
    """The sums :func:`model_error` takes the spread of the leave-one-out errors from, with
    u_i = (e_i / (1 - h_i))^2: [sum u_i^2, sum u_i e_i^2, sum e_i^4] (chunk-additive)."""
    e2 = np.asarray(resid, dtype=float) ** 2
    u = e2 / np.asarray(one_minus_h, dtype=float) ** 2
    return np.array([float(u @ u), float(u @ e2), float(e2 @ e2)])


def model_error(
    press: float | None,
    n: int,
    inflation: float,
    sigma: float,
    noise_sigma: float | None,
    lack_of_fit: dict[str, Any] | None = None,
    *,
    dof: int | None = None,
    moments: np.ndarray | None = None,
) -> dict[str, Any] | None:
    """The model error the leave-one-out errors show beyond noise and estimation, and the
    noise estimate and degrees of freedom of each kind of bound (None without PRESS).

    A leave-one-out error e_i / (1 - h_i) has expectation sigma^2 / (1 - h_i) + b_(i)^2,
    b_(i) the model's bias at x_i when fitted without it, so with L = PRESS / N and m =
    ``inflation`` (the mean of 1 / (1 - h_i) over the N points)

        tau^2 = max(L - m s_n^2, 0)

    estimates the mean squared bias at points the fit did not see. Per kind of bound
    (``confidence``, ``prediction``) the dict holds ``<kind>_sigma`` s_n (the noise
    estimate its tau^2 and a new point's noise rest on), ``<kind>_dof`` (its dof),
    ``<kind>_variance`` tau^2 and ``<kind>_variance_dof`` (the dof :class:`BoundRule`
    gives tau^2, None when it is 0):

    - with replicates (a lack-of-fit test) the confidence bounds take s_n = s_pe, the pure
      error with df_pe dof (the bias is then separated from the noise); when that test
      rejects the model's form (p < :data:`LOF_LEVEL`) so do the prediction bounds
      (``source`` ``replicates``); else the prediction bounds take the residual s with N - p
      dof, which pools the noise and the bias at the fitted points (the classical pooling
      when the lack of fit is not significant);
    - without replicates both take the residual: the noise and the bias cannot be told
      apart, and the bounds of the mean hold the truth only where the model's form is
      right (``confidence_honest`` false, the summary says so).

    The dof of tau^2 is Satterthwaite's for it, nu_tau = 2 tau^4 / var(tau^2), so that
    :class:`BoundRule`'s sum adds 2 tau^4 / nu_tau = var(tau^2); var(tau^2) comes from the
    spread of the leave-one-out errors (``moments``, :func:`loo_moments`): tau^2 is the mean of
    d_i = u_i - c e_i^2 over the points, u_i = (e_i / (1 - h_i))^2, c = m N / (N - p) with
    the residual s_n (s^2 = sum e^2 / (N - p) is then part of each d_i), var(tau^2) =
    var(d) / N; with the pure error, d_i = u_i and var(tau^2) = var(u) / N + m^2 2 s_pe^4 /
    df_pe (s_pe independent of the between-setting errors). A bias in a few points (a stall
    break) spreads the u_i and lowers nu_tau; a right model's tau^2 is zero up to sampling,
    and its share of the bound with it. Without ``moments`` tau^2 is taken as known."""
    if press is None or not np.isfinite(press) or n == 0 or not sigma > 0:
        return None
    loo = float(press) / n
    dof = n - 1 if dof is None else int(dof)
    pe = bool(noise_sigma and lack_of_fit)
    df_pe = int(lack_of_fit["df_pe"]) if pe else 0

    def kind(s_n: float, dof_n: int, pure: bool) -> dict[str, Any]:
        tau2 = max(loo - s_n**2 * inflation, 0.0)
        nu = None
        if tau2 > 0 and moments is not None and n > 1:
            uu, ue, ee = (float(x) for x in moments)
            if pure:
                var = (uu / n - loo**2) / n + inflation**2 * 2.0 * s_n**4 / max(df_pe, 1)
            else:  # mean d = L - c rss / N = L - m s^2
                c = inflation * n / max(dof, 1)
                mean_d = loo - inflation * s_n**2
                var = ((uu - 2.0 * c * ue + c**2 * ee) / n - mean_d**2) / n
            if var > 0:
                nu = float(2.0 * tau2**2 / var)
        return {
            "sigma": float(s_n),
            "dof": int(dof_n),
            "variance": float(tau2),
            "variance_dof": nu,
        }

    residual = kind(sigma, dof, False)
    confidence = prediction = residual
    source = "residual (no replicates)"
    if pe:
        confidence = kind(float(noise_sigma), df_pe, True)
        source = "residual (lack of fit not significant)"
        if lack_of_fit["p"] < LOF_LEVEL:
            prediction, source = confidence, "replicates"
    out: dict[str, Any] = {"loo_mean_square": loo, "inflation": inflation}
    for name, k in (("prediction", prediction), ("confidence", confidence)):
        out.update({f"{name}_{key}": value for key, value in k.items()})
    out.update(confidence_honest=pe, source=source)
    return out


@dataclass(frozen=True)
class BoundRule:
    """The one rule of a linear model's bounds of one kind (confidence or prediction):

        s^2(x) = x' Cov x + s_x^2 + tau^2,     half width t_nu(x) s(x)

    with Cov the model's covariance (s^2 (X'X)^-1, s the residual sigma), s_x the noise of a
    new point (0 for confidence; ``sigma`` s_n, or s_n / sqrt(w(x)) for a weighted fit) and
    tau^2 the model error (:func:`model_error`). ``Model.interval``, the confirmation tests
    and the database all use it.

    The dof nu(x) is Satterthwaite's over the estimated parts, treated as independent:
    x' Cov x (resting on s^2, dof ``cov_dof``), the new point's noise s_x^2 (dof ``dof``; one
    part with x' Cov x when s_n is the residual s), tau^2 (dof ``tau2_dof``) and the weight
    rule's parameters (``log_noise_var``, the variance they add to log s_x^2):

        var(s^2) = 2 (x' Cov x)^2 / cov_dof + 2 s_x^4 / dof + 2 tau^4 / tau2_dof
                   + s_x^4 log_noise_var     (2 (x' Cov x + s_x^2)^2 / dof when shared),
        nu = 2 s^4 / var(s^2),

    at least 1 (as :func:`t_quantile`); nu = dof when nothing else is estimated.

    x' Cov x keeps the residual s^2 even where the pure error s_pe is the bounds' noise and
    tau^2 carries the bias: s^2 then holds the bias at the fitted points too, but the
    leave-one-out tau^2 understates the bias at new points where a model's form fails in
    one region (measured on the stall's and the F-16's Cm: by 10-50 %), and scaling x' Cov
    x by s_pe^2 / s^2 lowered their coverage from 92-96 % to 91-93 % of nominal 95 %
    (``benchmarks/bench_coverage.py``)."""

    sigma: float  # s_n, the noise of a new point of weight 1
    dof: float  # of s_n^2
    cov_dof: float | None = None  # of x' Cov x; None: s_n is the residual s (shared)
    tau2: float = 0.0
    tau2_dof: float = np.inf

    @classmethod
    def of(cls, model: Any, kind: str = "prediction") -> BoundRule:
        """The rule of ``model``'s bounds of ``kind`` (``info['model_error']``; a model
        without one, or written before its dofs were recorded: the residual dof, tau^2
        known)."""
        s = float(getattr(model, "sigma", 0.0) or 0.0)
        dof = float(_model_dof(model))
        me = (getattr(model, "info", None) or {}).get("model_error") or {}
        tau2 = float(me.get(f"{kind}_variance") or 0.0)
        sigma = float(me.get(f"{kind}_sigma") or s)
        if me.get(f"{kind}_dof") is None:
            return cls(sigma, dof, None if sigma == s else dof, tau2)
        nu = me.get(f"{kind}_variance_dof")
        shared = sigma == s and float(me[f"{kind}_dof"]) == dof
        return cls(
            sigma,
            float(me[f"{kind}_dof"]),
            None if shared else dof,
            tau2,
            np.inf if nu is None else float(nu),
        )

    @classmethod
    def plain(cls, model: Any) -> BoundRule:
        """x' Cov x as it is at the model's residual t_dof, no model error (the bounds of
        its damping derivatives)."""
        return cls(float(getattr(model, "sigma", 0.0) or 0.0), float(_model_dof(model)))

    def variance(self, cov_var: np.ndarray, noise_var: float | np.ndarray = 0.0) -> np.ndarray:
        """s^2 = x' Cov x + s_x^2 + tau^2 from ``cov_var`` x' Cov x and ``noise_var``
        s_x^2."""
        return np.asarray(cov_var, dtype=float) + noise_var + self.tau2

    def dof_at(
        self,
        cov_var: np.ndarray,
        noise_var: float | np.ndarray = 0.0,
        log_noise_var: float | np.ndarray = 0.0,
    ) -> float | np.ndarray:
        """The Satterthwaite dof nu of s^2 at each point (see the class)."""
        extra = np.asarray(log_noise_var, dtype=float)
        shared = self.cov_dof is None or self.cov_dof == self.dof
        if shared and not self.tau2 and not np.any(extra):
            return self.dof
        b = np.asarray(cov_var, dtype=float)
        nv = np.asarray(noise_var, dtype=float)
        if shared:
            spread = 2.0 * (b + nv) ** 2 / max(self.dof, 1.0)
        else:
            spread = 2.0 * b**2 / max(self.cov_dof, 1.0) + 2.0 * nv**2 / max(self.dof, 1.0)
        spread = spread + 2.0 * self.tau2**2 / self.tau2_dof
        if np.any(extra):
            with np.errstate(invalid="ignore"):
                spread = spread + np.where(nv > 0, nv**2 * extra, 0.0)
        v = b + nv + self.tau2
        with np.errstate(divide="ignore", invalid="ignore"):
            nu = np.where(spread > 0, 2.0 * v**2 / spread, np.inf)
        return np.maximum(nu, 1.0)

    def t(
        self,
        level: float,
        cov_var: np.ndarray,
        noise_var: float | np.ndarray = 0.0,
        log_noise_var: float | np.ndarray = 0.0,
    ) -> float | np.ndarray:
        """The two-sided t quantile at ``level`` and :meth:`dof_at`."""
        nu = self.dof_at(cov_var, noise_var, log_noise_var)
        if np.ndim(nu) == 0 and float(nu).is_integer():
            return t_quantile(int(nu), level)
        t = stats.t.ppf(0.5 + level / 2.0, np.maximum(nu, 1.0))
        return float(t) if np.ndim(t) == 0 else t
