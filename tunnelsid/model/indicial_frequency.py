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
