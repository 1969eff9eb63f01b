"""The frequency response of dynamic runs: oscillation components, the transfer function.

In-phase and out-of-phase components (per run of a forced oscillation at omega): the Fourier
coefficients of alpha and C at omega, from a least-squares fit of ``[1, sin wt, cos wt]``
over the run after the first ``skip_cycles`` cycles (the lag state starts at 0), give the
frequency response ``H(j omega) = C_hat / alpha_hat``; ``in_phase = Re H``, ``out_of_phase =
Im H`` (per deg; ``_rad`` columns per rad). With ``alpha = alpha0 + A sin wt`` this is
``C = C0 + A (in_phase sin wt + out_of_phase cos wt)``; ``damping = out_of_phase / k`` is
the classical damping sum ``C_q + C_alpha_dot`` per deg of ``q l/V`` (the unit of the
indicial model's C_q; ``damping_rad`` per rad), k = omega l / V.

Transfer function at one alpha_0, pure pitch (q = alpha_dot), alpha in deg, s in 1/s::

    C(s) / alpha(s) = (p1 s^2 + p2 s + p3) / (s + p4)

For the indicial model linearised at alpha_0 (deficiency term subtracted, as in
``tunnelsid.model.indicial``): ``p1 = (l/V) C_q``, ``p2 = C_alpha + p1 b - a``,
``p3 = C_alpha b``, ``p4 = b``; back: ``b = p4``, ``C_alpha = p3/p4`` (the static slope,
per deg), ``C_q = p1 V/l`` (per deg, q in deg/s), ``a = p3/p4 + p1 p4 - p2`` (1/deg). With the
opposite sign convention for the deficiency term a changes sign.

Finite Fourier transforms ``X(w) = int_0^T x(t) e^{-jwt} dt`` at chosen frequencies:

- :func:`fourier_transform` (offline, high accuracy): x interpolated by cubics through the
  samples (one-sided at the ends), each interval integrated exactly (16-point Gauss-Legendre
  on the cubic times the exponential), so the error is O(dt^4) for smooth x and there is no
  leakage from the ends beyond the record's own;
- :class:`RecursiveFourier` (real time): the trapezoid sum updated sample by sample,
  ``S_n = S_{n-1} + x_n e^{-jw t_n}``, ``X_n = dt (S_n - (x_0 e_0 + x_n e_n)/2)``, the
  phasor ``e_n`` advanced by one complex rotation per sample (recomputed exactly every 1024
  samples); memory is fixed by the number of signals and frequencies, whatever the length.

Real-time frequency-domain estimation of a multi-frequency run (:class:`LagEstimator`, e.g.
a Schroeder sweep): after every cycle of its lowest frequency, :func:`lag_fit` solves the
run's frequency-domain model equation (the indicial model linear about the run's alpha0,
transformed exactly, boundary terms included) for a, b, C_alpha, C_q and C0 at the
selected frequencies and the mean, with residual-based error bounds. The equation is
linear in every parameter but b and its regressors are transforms of the inputs only
(alpha, alpha_dot, q), so the output noise does not bias it as it biases the classical
``(s + p4) C = ...`` equation error, where C appears among the regressors; b is found by
a one-dimensional search (variable projection), which makes it the frequency-domain output
error of that model. :class:`OscillationEstimator` does the same for a single-frequency
forced oscillation: the least-squares sinusoid ``C = c0 + s sin wt + c cos wt`` from the
recursive transforms of 1, alpha and C at 0, w and 2w (the Gram matrix from the transform
of 1), giving the in-phase and out-of-phase components and their residual-based standard
errors after every cycle (after the first ``skip_cycles``, as :func:`oscillation_components`
does, whose post-run values they equal at the end of the run).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd
from scipy.optimize import least_squares, minimize_scalar

from ..errors import BadInput
from .indicial import DEG, DynamicRun, IndicialModel, dynamic_runs

# -- frequency response of a run -------------------------------------------------------------


def _sinusoid_fit(t: np.ndarray, y: np.ndarray, omegas: Sequence[float]):
    """Least squares ``y = c0 + sum_i (s_i sin w_i t + c_i cos w_i t)``: complex amplitudes
    ``s_i + j c_i`` (so y = Im(amp e^{jwt}) + c0), their standard errors and the rss."""
    cols = [np.ones_like(t)]
    for w in omegas:
        cols += [np.sin(w * t), np.cos(w * t)]
    X = np.column_stack(cols)
    theta, *_ = np.linalg.lstsq(X, y, rcond=None)
    v = y - X @ theta
    dof = max(y.size - X.shape[1], 1)
    cov = float(v @ v) / dof * np.linalg.pinv(X.T @ X)
    amp = theta[1::2] + 1j * theta[2::2]
    se = np.sqrt(np.diag(cov)[1::2] + np.diag(cov)[2::2])
    return amp, se, float(v @ v), theta[0]


def oscillation_frequency(t: np.ndarray, alpha: np.ndarray) -> float:
    """The frequency (rad/s) of a sinusoidal alpha(t): FFT peak refined by least squares."""
    x = alpha - alpha.mean()
    n = x.size
    nfft = 1 << int(np.ceil(np.log2(8 * n)))
    dt = float(np.mean(np.diff(t)))
    spec = np.abs(np.fft.rfft(x * np.hanning(n), nfft))
    spec[0] = 0.0
    k = int(np.argmax(spec))
    w0 = 2 * np.pi * k / (nfft * dt)
    dw = 2 * np.pi / (nfft * dt) * 2
    res = minimize_scalar(
        lambda w: _sinusoid_fit(t, alpha, [w])[2],
        bounds=(max(w0 - dw, 1e-6), w0 + dw),
        method="bounded",
        options={"xatol": 1e-9},
    )
    return float(res.x)


def _run_omega(run: DynamicRun) -> float | None:
    """The oscillation frequency (rad/s) the run records (omega, frequency_hz or k), if any."""
    for name, to_omega in (
        ("omega", 1.0),
        ("frequency_hz", 2 * np.pi),
        ("frequency", 2 * np.pi),
        ("k", 1.0 / run.l_over_V),
    ):
        if name in run.columns and np.isfinite(run[name][0]) and run[name][0] > 0:
            return float(run[name][0] * to_omega)
    return None


def _is_oscillation(run: DynamicRun, omega: float) -> bool:
    """True when one sinusoid explains > 95 % of alpha's variance over the run."""
    a = run["alpha"]
    _, _, rss, _ = _sinusoid_fit(run.time, a, [omega])
    tss = float(np.sum((a - a.mean()) ** 2))
    return tss > 0 and rss < 0.05 * tss


def oscillation_components(
    data: Any,
    response: str,
    *,
    skip_cycles: float = 1.0,
    l: float | None = None,
    V: float | None = None,
) -> pd.DataFrame:
    """In-phase and out-of-phase components of ``response`` for every forced-oscillation run.

    Columns: run, alpha0 (deg), amplitude (deg), omega (rad/s), frequency (Hz), k,
    in_phase, out_of_phase (per deg), in_phase_rad, out_of_phase_rad (per rad), their
    ``_std``, damping (= out_of_phase / k, per deg) and damping_rad. Runs that are not a
    single sinusoid (ramps, sweeps) are left out. The first ``skip_cycles`` cycles are not
    used (the lag transient from x = 0).
    """
    runs = dynamic_runs(data, [response], l=l, V=V)
    rows = []
    for run in runs:
        omega = _run_omega(run) or oscillation_frequency(run.time, run["alpha"])
        if not (omega > 0 and _is_oscillation(run, omega)):
            continue
        keep = run.time >= skip_cycles * 2 * np.pi / omega
        if keep.sum() < 8:
            keep = np.ones_like(run.time, dtype=bool)
        t, a, y = run.time[keep], run["alpha"][keep], run[response][keep]
        amp_a, _, _, a0 = _sinusoid_fit(t, a, [omega])
        amp_c, se_c, _, _ = _sinusoid_fit(t, y, [omega])
        H = amp_c[0] / amp_a[0]
        # alpha = a0 + Im(amp_a e^{jwt}); C - C0 = Im(H amp_a e^{jwt}): H is C per deg of alpha
        se = float(se_c[0] / abs(amp_a[0]) / math.sqrt(2))
        k = omega * run.l_over_V
        rows.append(
            {
                "run": run.run,
                "alpha0": float(a0),
                "amplitude": float(abs(amp_a[0])),
                "omega": float(omega),
                "frequency": float(omega / (2 * np.pi)),
                "k": float(k),
                "in_phase": float(H.real),
                "out_of_phase": float(H.imag),
                "in_phase_std": se,
                "out_of_phase_std": se,
                "in_phase_rad": float(H.real / DEG),
                "out_of_phase_rad": float(H.imag / DEG),
                "damping": float(H.imag / k),
                "damping_rad": float(H.imag / DEG / k),
            }
        )
    return pd.DataFrame(rows)


# -- the transfer-function form --------------------------------------------------------------


@dataclass
class TransferFunction:
    """``C(s)/alpha(s) = (p1 s^2 + p2 s + p3) / (s + p4)`` at ``alpha0`` (alpha in deg)."""

    alpha0: float
    p: np.ndarray
    std_errors: np.ndarray | None
    l: float
    V: float
    rms_fit: float | None = None
    n_frequencies: int = 0

    def response(self, omega: np.ndarray) -> np.ndarray:
        """H(j omega), C per deg."""
        s = 1j * np.asarray(omega, dtype=float)
        p1, p2, p3, p4 = self.p
        return (p1 * s**2 + p2 * s + p3) / (s + p4)

    def indicial(self) -> dict[str, float]:
        """The mapping to (a, b, C_alpha, C_q) with their standard errors (delta method)."""
        values, jac = _tf_to_indicial(self.p, self.l / self.V)
        out = dict(zip(("a", "b", "C_alpha", "C_q"), map(float, values), strict=True))
        if self.std_errors is not None:
            cov = np.diag(self.std_errors**2) if self.std_errors.ndim == 1 else self.std_errors
            se = np.sqrt(np.clip(np.diag(jac @ cov @ jac.T), 0.0, None))
            out.update(
                {
                    f"{k}_std": float(s)
                    for k, s in zip(("a", "b", "C_alpha", "C_q"), se, strict=True)
                }
            )
        return out

    def to_json(self) -> dict[str, Any]:
        return {
            "alpha0": float(self.alpha0),
            "form": "C(s)/alpha(s) = (p1 s^2 + p2 s + p3) / (s + p4), alpha in deg",
            "p": [float(x) for x in self.p],
            "std_errors": None if self.std_errors is None else [float(x) for x in self.std_errors],
            "indicial": self.indicial(),
            "units": {"a": "1/deg", "b": "1/s", "C_alpha": "1/deg", "C_q": "1/deg"},
            "rms_fit": self.rms_fit,
            "n_frequencies": int(self.n_frequencies),
        }


def _tf_to_indicial(p: np.ndarray, lv: float) -> tuple[np.ndarray, np.ndarray]:
    p1, p2, p3, p4 = p
    a = p3 / p4 + p1 * p4 - p2
    c_alpha = p3 / p4
    c_q = p1 / lv
    values = np.array([a, p4, c_alpha, c_q])
    jac = np.array(
        [
            [p4, -1.0, 1.0 / p4, -p3 / p4**2 + p1],
            [0.0, 0.0, 0.0, 1.0],
            [0.0, 0.0, 1.0 / p4, -p3 / p4**2],
            [1.0 / lv, 0.0, 0.0, 0.0],
        ]
    )
    return values, jac


def transfer_function(model: IndicialModel, alpha0: float, **fixed: float) -> TransferFunction:
    """The transfer function of ``model`` linearised at ``alpha0`` (deg), pure pitch."""
    cols = {
        "alpha": np.array([float(alpha0)]),
        **{k: np.array([float(v)]) for k, v in fixed.items()},
    }
    eps = 1e-4
    lo = {**cols, "alpha": cols["alpha"] - eps}
    hi = {**cols, "alpha": cols["alpha"] + eps}
    c_alpha = float((model.static.evaluate(hi, 1) - model.static.evaluate(lo, 1))[0] / (2 * eps))
    lv = model.l / model.V
    p1 = lv * float(model.q.evaluate(cols, 1)[0])
    a = float(model.a.evaluate(cols, 1)[0]) if model.a.terms else 0.0
    b = float(model.b.evaluate(cols, 1)[0]) if model.b.terms else 1.0
    p = np.array([p1, c_alpha + p1 * b - a, c_alpha * b, b])
    return TransferFunction(float(alpha0), p, None, model.l, model.V)


def fit_transfer_function(
    data: Any,
    response: str,
    *,
    alpha0: float | None = None,
    skip_cycles: float = 1.0,
    l: float | None = None,
    V: float | None = None,
) -> TransferFunction:
    """Frequency-domain output error for the transfer function at one alpha_0.

    The frequency response at each oscillation run's omega (``oscillation_components``) is
    fitted by ``min sum |H_k - H(j w_k; p)|^2 / s_k^2`` (Gauss-Newton / trust region), started
    from the equation-error solution of ``s H = p1 s^2 + p2 s + p3 - p4 H``. Runs at an
    alpha0 more than 1 deg from ``alpha0`` (default: the median) are left out. Needs at
    least two frequencies; standard errors from ``s^2 (J'J)^-1``.
    """
    comp = oscillation_components(data, response, skip_cycles=skip_cycles, l=l, V=V)
    if comp.empty:
        raise BadInput("transfer function: no forced-oscillation run in the data")
    a0 = float(np.median(comp["alpha0"])) if alpha0 is None else float(alpha0)
    comp = comp[np.abs(comp["alpha0"] - a0) <= 1.0]
    if comp["omega"].round(6).nunique() < 2:
        raise BadInput(
            f"transfer function at alpha0 = {a0:g}: needs runs at two or more frequencies"
        )
    runs = dynamic_runs(data, [response], l=l, V=V)
    lv = runs[0].l_over_V
    w = comp["omega"].to_numpy()
    H = comp["in_phase"].to_numpy() + 1j * comp["out_of_phase"].to_numpy()
    sk = np.maximum(comp["in_phase_std"].to_numpy(), 1e-12)
    s = 1j * w
    A = np.column_stack([s**2, s, np.ones_like(s), -H]) / sk[:, None]
    rhs = s * H / sk
    A_r = np.vstack([A.real, A.imag])
    p0, *_ = np.linalg.lstsq(A_r, np.concatenate([rhs.real, rhs.imag]), rcond=None)

    def resid(p):
        e = (H - (p[0] * s**2 + p[1] * s + p[2]) / (s + p[3])) / sk
        return np.concatenate([e.real, e.imag])

    sol = least_squares(resid, p0, method="lm" if 2 * w.size > 4 else "trf")
    J = sol.jac
    dof = 2 * w.size - 4
    s2 = float(sol.fun @ sol.fun) / dof if dof > 0 else 1.0
    try:
        cov = s2 * np.linalg.inv(J.T @ J)
        se = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    except np.linalg.LinAlgError:
        se = None
    fitted = (sol.x[0] * s**2 + sol.x[1] * s + sol.x[2]) / (s + sol.x[3])
    return TransferFunction(
        alpha0=a0,
        p=sol.x,
        std_errors=se,
        l=runs[0].l,
        V=runs[0].l / lv,
        rms_fit=float(np.sqrt(np.mean(np.abs(H - fitted) ** 2))),
        n_frequencies=int(w.size),
    )


# -- finite Fourier transforms ---------------------------------------------------------------

_GL_S, _GL_W = np.polynomial.legendre.leggauss(16)
_GL_S, _GL_W = 0.5 * (_GL_S + 1.0), 0.5 * _GL_W  # on [0, 1]
_STENCILS = {"first": (0, 1, 2, 3), "interior": (-1, 0, 1, 2), "last": (-2, -1, 0, 1)}


def _cubic_weights(theta: np.ndarray, offsets: Sequence[int]) -> np.ndarray:
    """``w_i(theta) = int_0^1 L_i(s) e^{-j theta s} ds`` for the Lagrange cubics L_i through
    the nodes ``offsets`` (in samples from the interval's start); shape (m, 4)."""
    o = np.asarray(offsets, dtype=float)
    L = np.ones((4, _GL_S.size))
    for i in range(4):
        for k in range(4):
            if k != i:
                L[i] *= (_GL_S - o[k]) / (o[i] - o[k])
    phase = np.exp(-1j * np.outer(theta, _GL_S))  # (m, g)
    return (phase * _GL_W) @ L.T


def _uniform_step(t: np.ndarray) -> float:
    t = np.asarray(t, dtype=float).ravel()
    if t.size < 2:
        raise BadInput("Fourier transform: needs at least two samples")
    h = np.diff(t)
    dt = float(np.mean(h))
    if not (dt > 0 and np.ptp(h) <= 1e-6 * dt):
        raise BadInput("Fourier transform: the samples must be uniformly spaced in time")
    return dt


def fourier_transform(t: np.ndarray, x: np.ndarray, omegas: Sequence[float]) -> np.ndarray:
    """``int_{t_0}^{t_N} x(t) e^{-j w t} dt`` (w in rad/s) of uniformly sampled signals.

    ``x``: shape (n,) or (k, n) over the n sample times ``t`` (s); returns (m,) or (k, m)
    complex. x is the piecewise cubic through the samples (the first and last intervals use
    the one-sided cubic), integrated exactly per interval: error O(dt^4) for smooth x. With
    fewer than 4 samples the trapezoid rule is used.
    """
    t = np.asarray(t, dtype=float).ravel()
    x = np.asarray(x, dtype=float)
    one = x.ndim == 1
    X = np.atleast_2d(x)
    if X.shape[1] != t.size:
        raise BadInput(f"Fourier transform: {X.shape[1]} values for {t.size} sample times")
    w = np.atleast_1d(np.asarray(omegas, dtype=float))
    dt = _uniform_step(t)
    n = t.size
    theta = w * dt
    c = np.zeros((w.size, n), dtype=complex)
    if n < 4:
        c[:, :] = 1.0
        c[:, 0] = c[:, -1] = 0.5
    else:
        N = n - 1  # intervals
        for kind, rows in (("first", [0]), ("interior", range(1, N - 1)), ("last", [N - 1])):
            offsets = _STENCILS[kind]
            wts = _cubic_weights(theta, offsets) * np.exp(1j * np.outer(theta, offsets))
            rows = np.asarray(list(rows), dtype=int)
            if rows.size == 0:
                continue
            for i, o in enumerate(offsets):
                np.add.at(c, (slice(None), rows + o), wts[:, i : i + 1])
    E = np.exp(-1j * np.outer(w, t)) * c
    out = dt * (X @ E.T)
    return out[0] if one else out


class RecursiveFourier:
    """Finite Fourier transforms of ``n_signals`` signals at fixed frequencies, updated one
    sample at a time (trapezoid rule; see the module docstring). O(n_signals x m) memory
    and work per sample, independent of the record length."""

    RENORMALISE = 1024

    def __init__(self, omegas: Sequence[float], dt: float, n_signals: int, t0: float = 0.0) -> None:
        self.omegas = np.asarray(omegas, dtype=float).ravel()
        if not (np.isfinite(dt) and dt > 0):
            raise BadInput(f"recursive Fourier transform: sample interval {dt!r} must be > 0 s")
        self.dt = float(dt)
        self.t0 = float(t0)
        self.n = 0  # samples taken
        self.sums = np.zeros((n_signals, self.omegas.size), dtype=complex)
        self._rotation = np.exp(-1j * self.omegas * self.dt)
        self._phase = np.exp(-1j * self.omegas * self.t0)  # e^{-jw t_n} of the next sample
        self.first = np.zeros(n_signals)
        self.last = np.zeros(n_signals)

    @property
    def time(self) -> float:
        """Time of the last sample taken (s)."""
        return self.t0 + (self.n - 1) * self.dt

    def phase_at(self, k: int) -> np.ndarray:
        """``e^{-j w t_k}`` of sample k."""
        return np.exp(-1j * self.omegas * (self.t0 + k * self.dt))

    def update(self, x: np.ndarray) -> None:
        """Take the next sample (one value per signal)."""
        x = np.asarray(x, dtype=float)
        if self.n == 0:
            self.first = x.copy()
        self.sums += x[:, None] * self._phase[None, :]
        self.last = x.copy()
        self.n += 1
        if self.n % self.RENORMALISE == 0:
            self._phase = self.phase_at(self.n)
        else:
            self._phase = self._phase * self._rotation

    def transform(self) -> np.ndarray:
        """Trapezoid ``int_{t0}^{t_n} x e^{-jwt} dt`` of every signal, shape (n_signals, m)."""
        if self.n < 2:
            return np.zeros_like(self.sums)
        ends = self.first[:, None] * self.phase_at(0) + self.last[:, None] * self.phase_at(
            self.n - 1
        )
        return self.dt * (self.sums - 0.5 * ends)


def noise_covariance(omegas: np.ndarray, dt: float, n: int) -> np.ndarray:
    """Covariance of the transformed white noise of unit variance per sample over n samples
    at ``omegas``, for the real-stacked equations (real parts of every frequency, then the
    imaginary parts of those above 0).

    With ``N_i = dt sum_n e_n e^{-j w_i t_n}``: ``E[N_i conj(N_k)] = dt^2 G(w_i - w_k)`` and
    ``E[N_i N_k] = dt^2 G(w_i + w_k)``, ``G(v) = sum_n e^{-j v t_n}`` (a geometric series);
    then ``Cov(Re_i, Re_k) = Re(K + P)/2``, ``Cov(Im_i, Im_k) = Re(K - P)/2``,
    ``Cov(Re_i, Im_k) = Im(P - K)/2``. Over whole periods of harmonics this is
    ``n dt^2 / 2`` times the identity (the mean's row twice that); inside a period the
    frequencies overlap and this says by how much.
    """
    w = np.asarray(omegas, dtype=float)

    def G(v: np.ndarray) -> np.ndarray:
        one = 1 - np.exp(-1j * v * dt)
        with np.errstate(divide="ignore", invalid="ignore"):
            g = (1 - np.exp(-1j * v * dt * n)) / one
        return np.where(np.abs(one) < 1e-12, n, g)

    K = G(w[:, None] - w[None, :])
    P = G(w[:, None] + w[None, :])
    pos = w > 0
    rr = 0.5 * (K + P).real
    ii = 0.5 * (K - P).real[pos][:, pos]
    ri = 0.5 * (P - K).imag[:, pos]
    return dt**2 * np.block([[rr, ri], [ri.T, ii]])


def lag_fit(
    transforms: np.ndarray,
    end_phase: np.ndarray,
    omegas: np.ndarray,
    l_over_V: float,
    *,
    noise: np.ndarray | None = None,
    b_range: tuple[float, float] | None = None,
) -> dict[str, Any] | None:
    """Frequency-domain fit of one run's linear indicial model at the chosen frequencies.

    ``transforms``: the finite Fourier transforms over [0, T] of (1, alpha, alpha_dot, q, C)
    at ``omegas`` (rad/s), shape (5, m); ``end_phase`` = e^{-jwT}. The model
    ``C = C0 + C_alpha alpha + (l/V) C_q q - x``, ``x' = -b x + a alpha_dot``, x(0) = 0,
    transforms exactly into::

        C(w) = C0 E(w) + C_alpha A(w) + (l/V) C_q Q(w) - a (Adot(w) - xi e^{-jwT}) / (jw + b)

    (xi = x(T)/a, the state left at the end): for a given b it is linear in
    (C0, C_alpha, C_q, a, a xi), with regressors made of the *inputs* only, so the noise of C
    stays in the equation's left side and the estimate has no errors-in-variables bias. b
    minimises the residual sum of squares over the real and imaginary parts (a log grid, then
    a bounded scalar search: variable projection). The covariance is residual-based: with
    ``noise`` the equations' noise covariance up to a factor (:func:`noise_covariance`,
    what a record shorter than the frequencies' spacing needs), ``s^2 (J'J)^-1 J' Sigma J
    (J'J)^-1`` with J the Jacobian in all six parameters at the optimum and
    ``s^2 = |e|^2 / trace((I - H) Sigma)``; without it (frequencies orthogonal over the
    record) ``s^2 (J'J)^-1``, ``s^2 = |e|^2 / (2m - 6)`` (w = 0, the mean, counts once).
    Needs four or more frequencies above 0; give w = 0 too for C0. Returns the parameters
    (a 1/deg, b 1/s, C_alpha 1/deg, C_q 1/deg, C0), their standard errors and covariance,
    the transfer-function p and the residual rms, or None when the fit is singular.
    """
    from scipy.optimize import minimize_scalar

    E, A, Ad, Q, C = transforms
    w = np.asarray(omegas, dtype=float)
    if np.count_nonzero(w > 0) < 4:
        return None
    jw = 1j * w
    lv = float(l_over_V)

    def regressors(b: float) -> np.ndarray:
        D = jw + b
        return np.column_stack([E, A, lv * Q, -Ad / D, end_phase / D])

    pos = w > 0

    def real(Z: np.ndarray) -> np.ndarray:  # real parts, then imaginary parts above w = 0
        return np.concatenate([Z.real, Z.imag[pos]], axis=0)

    y = real(C)
    # variable projection: project out the b-independent columns (1, alpha, q) once; per b
    # only the two lag columns are new, and the cost is a 2 x 2 solve
    Qf, _ = np.linalg.qr(real(np.column_stack([E, A, lv * Q])))
    yp = y - Qf @ (Qf.T @ y)
    ypy = float(yp @ yp) or 1.0

    def cost(bs: np.ndarray) -> np.ndarray:
        D = jw[None, :] + np.asarray(bs, dtype=float)[:, None]  # (nb, m)
        L = np.stack([-Ad[None, :] / D, end_phase[None, :] / D], axis=-1)  # (nb, m, 2)
        Lr = np.concatenate([L.real, L.imag[:, pos]], axis=1)  # (nb, r, 2)
        Lp = Lr - np.einsum("rk,bkj->brj", Qf, np.einsum("rk,brj->bkj", Qf, Lr))
        G = np.einsum("bri,brj->bij", Lp, Lp)
        g = np.einsum("bri,r->bi", Lp, yp)
        with np.errstate(all="ignore"):
            c = np.linalg.solve(G + 1e-300 * np.eye(2), g[..., None])[..., 0]
        out = (ypy - np.einsum("bi,bi->b", c, g)) / ypy
        return np.where(np.isfinite(out), out, np.inf)

    lo, hi = b_range or (0.05 * float(w[pos].min()), 50.0 * float(w.max()))
    grid = np.geomspace(lo, hi, 41)
    costs = cost(grid)
    i = int(np.argmin(costs))
    res = minimize_scalar(
        lambda lb: float(cost(np.array([np.exp(lb)]))[0]),
        bounds=(np.log(grid[max(i - 1, 0)]), np.log(grid[min(i + 1, grid.size - 1)])),
        method="bounded",
        options={"xatol": 1e-7},
    )
    b = float(np.exp(res.x)) if res.fun <= costs[i] else float(grid[i])
    try:
        theta, *_ = np.linalg.lstsq(real(regressors(b)), y, rcond=None)
    except np.linalg.LinAlgError:
        return None
    Z = regressors(b)
    D = jw + b
    dmodel_db = (theta[3] * Ad - theta[4] * end_phase) / D**2
    J = real(np.column_stack([Z, dmodel_db]))
    e = y - real(Z) @ theta
    dof = y.size - J.shape[1]
    if dof <= 0:
        return None
    try:
        JtJ_inv = np.linalg.inv(J.T @ J)
    except np.linalg.LinAlgError:
        return None
    if noise is None:
        s2 = float(e @ e) / dof
        cov = s2 * JtJ_inv
    else:
        H = J @ JtJ_inv @ J.T
        s2 = float(e @ e) / float(np.trace(noise) - np.sum(H * noise))
        cov = s2 * JtJ_inv @ (J.T @ noise @ J) @ JtJ_inv
        cov = 0.5 * (cov + cov.T)
    c0, c_alpha, c_q, a, _ = theta
    names = ("a", "b", "C_alpha", "C_q", "C0")
    # parameter order in J: C0, C_alpha, C_q, a, a*xi, b
    order = [3, 5, 1, 2, 0]
    cov_named = cov[np.ix_(order, order)]
    values = np.array([a, b, c_alpha, c_q, c0])
    p = np.array([lv * c_q, c_alpha + lv * c_q * b - a, c_alpha * b, b])
    # p from (a, b, C_alpha, C_q): delta method
    jac_p = np.array(
        [
            [0.0, 0.0, 0.0, lv, 0.0],
            [-1.0, lv * c_q, 1.0, lv * b, 0.0],
            [0.0, c_alpha, b, 0.0, 0.0],
            [0.0, 1.0, 0.0, 0.0, 0.0],
        ]
    )
    cov_p = jac_p @ cov_named @ jac_p.T
    se = np.sqrt(np.clip(np.diag(cov_named), 0.0, None))
    return {
        "parameters": dict(zip(names, map(float, values), strict=True)),
        "std_errors": dict(zip(names, map(float, se), strict=True)),
        "covariance": [[float(x) for x in row] for row in cov_named],
        "p": [float(x) for x in p],
        "p_std_errors": [float(x) for x in np.sqrt(np.clip(np.diag(cov_p), 0.0, None))],
        "residual_rms": float(np.sqrt(float(e @ e) / dof)),
        "n_frequencies": int(np.count_nonzero(pos)),
    }


class LagEstimator:
    """Real-time frequency-domain estimation of a multi-frequency run's linear indicial model
    (:func:`lag_fit` on the :class:`RecursiveFourier` transforms). Feed samples with
    :meth:`update`; an estimate is made after every ``cycle`` s (default: one period of the
    lowest frequency) and returned (None between)."""

    kind = "indicial"

    def __init__(
        self,
        omegas: Sequence[float],
        dt: float,
        l_over_V: float,
        *,
        t0: float = 0.0,
        cycle: float | None = None,
    ) -> None:
        w = np.asarray(omegas, dtype=float).ravel()
        if w.size < 4 or np.any(w <= 0):
            raise BadInput("lag estimator: needs four or more frequencies > 0 rad/s")
        self.omegas = np.concatenate([[0.0], w])  # the mean too: it fixes C0
        self.l_over_V = float(l_over_V)
        self.cycle = float(cycle) if cycle else 2 * np.pi / float(w.min())
        self.ft = RecursiveFourier(self.omegas, dt, 5, t0)  # 1, alpha, alpha_dot, q, C
        self._next = t0 + self.cycle
        self.estimates: list[dict[str, Any]] = []

    def update(self, alpha: float, alpha_dot: float, q: float, C: float) -> dict | None:
        self.ft.update(np.array([1.0, alpha, alpha_dot, q, C]))
        if self.ft.time + 0.5 * self.ft.dt >= self._next:
            self._next += self.cycle
            return self.estimate()
        return None

    def estimate(self) -> dict[str, Any] | None:
        """The estimate from the samples so far (recorded in ``estimates``)."""
        ft = self.ft
        if ft.n < 8:
            return None
        noise = noise_covariance(self.omegas, ft.dt, ft.n)
        fit = lag_fit(
            ft.transform(), ft.phase_at(ft.n - 1), self.omegas, self.l_over_V, noise=noise
        )
        if fit is None:
            return None
        est = {"time": float(ft.time), "n_samples": int(ft.n), **fit}
        self.estimates.append(est)
        return est


class OscillationEstimator:
    """Real-time in-phase and out-of-phase components of a forced oscillation at ``omega``
    (rad/s), see the module docstring; an estimate after every cycle once ``skip_cycles``
    cycles have passed (the samples before are not used, as in
    :func:`oscillation_components`)."""

    kind = "oscillation"

    def __init__(
        self,
        omega: float,
        dt: float,
        l_over_V: float,
        *,
        t0: float = 0.0,
        skip_cycles: float = 1.0,
    ) -> None:
        if not (np.isfinite(omega) and omega > 0):
            raise BadInput(f"oscillation estimator: omega {omega!r} must be > 0 rad/s")
        self.omega = float(omega)
        self.dt = float(dt)
        self.k = self.omega * float(l_over_V)
        self.period = 2 * np.pi / self.omega
        self.start = t0 + skip_cycles * self.period - 1e-9 * self.period
        self.ft: RecursiveFourier | None = None
        self._next = 0.0
        self._squares = np.zeros(2)  # sum alpha^2, sum C^2
        self.estimates: list[dict[str, Any]] = []

    def update(self, t: float, alpha: float, C: float) -> dict | None:
        if t < self.start:
            return None
        if self.ft is None:
            self.ft = RecursiveFourier([0.0, self.omega, 2 * self.omega], self.dt, 3, t)
            self._next = t + self.period
        self.ft.update(np.array([1.0, alpha, C]))
        self._squares += np.array([alpha * alpha, C * C])
        if self.ft.time + 0.5 * self.dt >= self._next:
            self._next += self.period
            return self.estimate()
        return None

    def _fit(self, G: np.ndarray, xty: np.ndarray, yty: float, n: int):
        theta = np.linalg.solve(G, xty)
        rss = max(yty - float(theta @ xty), 0.0)
        cov = rss / max(n - 3, 1) * np.linalg.inv(G)
        return theta, cov

    def estimate(self) -> dict[str, Any] | None:
        """The least-squares sinusoids of alpha and C over the cycles so far."""
        ft = self.ft
        if ft is None or ft.n < 8:
            return None
        n = ft.n
        S1, Sa, Sc = ft.sums  # sum x e^{-j w t} at (0, w, 2w)
        cos_sum, sin_sum = S1[1].real, -S1[1].imag
        cos2, sin2 = S1[2].real, -S1[2].imag
        # columns [1, sin wt, cos wt], as oscillation_components
        G = np.array(
            [
                [n, sin_sum, cos_sum],
                [sin_sum, 0.5 * (n - cos2), 0.5 * sin2],
                [cos_sum, 0.5 * sin2, 0.5 * (n + cos2)],
            ]
        )

        def xty(S: np.ndarray) -> np.ndarray:
            return np.array([S[0].real, -S[1].imag, S[1].real])

        try:
            th_a, _ = self._fit(G, xty(Sa), self._squares[0], n)
            th_c, cov_c = self._fit(G, xty(Sc), self._squares[1], n)
        except np.linalg.LinAlgError:
            return None
        amp_a = th_a[1] + 1j * th_a[2]
        amp_c = th_c[1] + 1j * th_c[2]
        if abs(amp_a) == 0:
            return None
        H = amp_c / amp_a
        se = float(np.sqrt(cov_c[1, 1] + cov_c[2, 2]) / abs(amp_a) / math.sqrt(2))
        est = {
            "time": float(ft.time),
            "n_samples": int(n),
            "parameters": {
                "in_phase": float(H.real),
                "out_of_phase": float(H.imag),
                "damping": float(H.imag / self.k),
            },
            "std_errors": {"in_phase": se, "out_of_phase": se, "damping": se / self.k},
            "alpha0": float(th_a[0]),
            "amplitude": float(abs(amp_a)),
        }
        self.estimates.append(est)
        return est


def run_frequencies(run: DynamicRun, max_frequencies: int = 50) -> tuple[str, np.ndarray]:
    """What a run excites: ``("sweep", harmonics)`` for a multisine/Schroeder sweep (from its
    f0, f_min, f_max), ``("oscillation", [omega])`` for a single-frequency oscillation, else
    ``("spectrum", w)``: the harmonics of 1/T where |A(w)| is at least 5 % of its largest
    (at most ``max_frequencies``, the strongest). An oscillation spans two cycles at least
    (a ramp looks like half a sinusoid). Frequencies in rad/s."""
    cols = run.columns
    if all(k in cols and np.isfinite(cols[k][0]) and cols[k][0] > 0 for k in ("f0", "f_max")):
        f0 = float(cols["f0"][0])
        f_min = float(cols["f_min"][0]) if "f_min" in cols else f0
        h = np.arange(
            max(1, math.ceil(f_min / f0 - 1e-9)), math.floor(cols["f_max"][0] / f0 + 1e-9) + 1
        )
        return "sweep", 2 * np.pi * f0 * h[:max_frequencies]
    omega = _run_omega(run) or oscillation_frequency(run.time, run["alpha"])
    T = float(run.time[-1] - run.time[0])
    if omega > 0 and omega * T >= 2 * (2 * np.pi) and _is_oscillation(run, omega):
        return "oscillation", np.array([omega])  # two cycles at least: not a ramp
    dt = float(np.mean(np.diff(run.time)))
    w = 2 * np.pi / T * np.arange(1, int(0.1 / (dt / T)) + 1)  # up to a tenth of the rate
    mag = np.abs(fourier_transform(run.time, run["alpha"] - run["alpha"].mean(), w))
    keep = np.flatnonzero(mag >= 0.05 * mag.max())
    keep = keep[np.argsort(-mag[keep])][:max_frequencies]
    return "spectrum", np.sort(w[keep])


def realtime_estimates(run: DynamicRun, response: str) -> dict[str, Any] | None:
    """Run the real-time estimator of ``run``'s kind over its samples one at a time (as they
    arrive from the rig) and return every per-cycle estimate; None for a run that is
    neither a sweep nor a single-frequency oscillation (a ramp)."""
    kind, w = run_frequencies(run)
    dt = _uniform_step(run.time)
    t, a, ad, q, C = run.time, run["alpha"], run["alpha_dot"], run["q"], run[response]
    if kind == "sweep" and w.size >= 4:
        est: Any = LagEstimator(w, dt, run.l_over_V, t0=float(t[0]))
        for k in range(run.n):
            est.update(a[k], ad[k], q[k], C[k])
    elif kind == "oscillation":
        est = OscillationEstimator(float(w[0]), dt, run.l_over_V, t0=float(t[0]))
        for k in range(run.n):
            est.update(t[k], a[k], C[k])
    else:
        return None
    if est.ft is not None and (not est.estimates or est.estimates[-1]["n_samples"] < est.ft.n):
        est.estimate()  # the end of the run
    if not est.estimates:
        return None
    return {
        "run": int(run.run),
        "kind": est.kind,
        "response": response,
        "frequencies_hz": [float(x / (2 * np.pi)) for x in w],
        "estimates": est.estimates,
    }
