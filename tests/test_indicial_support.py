"""A known indicial truth simulated independently of tunnelsid (scipy's adaptive ODE solver on
the analytic input), for the indicial tests. No tests here.

Truth (units as in CONVENTIONS): C_static = 0.1 + 0.09 alpha - 0.002 alpha^2 (alpha deg),
C_q = 0.09 /deg (q in deg/s), a(alpha) = 0.012 + 0.0006 alpha (1/deg),
b(alpha) = 9 - 0.2 alpha (1/s), l = 0.25 m, V = 10 m/s (l/V = 0.025 s, so k = 0.025 omega).
"""

from __future__ import annotations

import functools

import numpy as np
import xarray as xr
from scipy.integrate import solve_ivp

from tunnelsid.terms import parse_terms

L_REF, V_REF = 0.25, 10.0
LV = L_REF / V_REF
RATE = 200.0  # Hz
TRUTH = {
    "static": {"terms": ["1", "alpha", "alpha^2"], "coefficients": [0.1, 0.09, -0.002]},
    "q": {"terms": ["1"], "coefficients": [0.09]},
    "a": {"terms": ["1", "alpha"], "coefficients": [0.012, 0.0006]},
    "b": {"terms": ["1", "alpha"], "coefficients": [9.0, -0.2]},
}
TERMS = {p: TRUTH[p]["terms"] for p in TRUTH}
#: A second truth, pitching-moment-like: cubic static part, C_q(alpha), a negative a and
#: quadratic (not linear) alpha-dependence in a and b.
MOMENT_TRUTH = {
    "static": {
        "terms": ["1", "alpha", "alpha^2", "alpha^3"],
        "coefficients": [0.02, -0.01, 0.0006, -2e-5],
    },
    "q": {"terms": ["1", "alpha"], "coefficients": [-0.1, 0.002]},
    "a": {"terms": ["1", "alpha^2"], "coefficients": [-0.004, -3e-5]},
    "b": {"terms": ["1", "alpha^2"], "coefficients": [12.0, -0.02]},
}
#: A linear truth (constant a, b, C_q; linear static part): its transfer function is exact
#: at every alpha0, C(s)/alpha(s) = (p1 s^2 + p2 s + p3) / (s + p4) with LINEAR_TF below.
LINEAR_TRUTH = {
    "static": {"terms": ["1", "alpha"], "coefficients": [0.1, 0.08]},
    "q": {"terms": ["1"], "coefficients": [0.09]},
    "a": {"terms": ["1"], "coefficients": [0.015]},
    "b": {"terms": ["1"], "coefficients": [8.0]},
}
LINEAR_INDICIAL = {"a": 0.015, "b": 8.0, "C_alpha": 0.08, "C_q": 0.09}
TRUTHS = {"lift": TRUTH, "moment": MOMENT_TRUTH, "linear": LINEAR_TRUTH}


def _poly(part, alpha, truth="lift"):
    """The truth polynomial of ``part`` (its terms are in alpha only) at alpha (deg)."""
    alpha = np.asarray(alpha, dtype=float)
    c = TRUTHS[truth][part]["coefficients"]
    terms = parse_terms(TRUTHS[truth][part]["terms"])
    return sum(
        ci * t.evaluate({"alpha": np.atleast_1d(alpha)}) for ci, t in zip(c, terms, strict=True)
    ).reshape(alpha.shape)


def oscillation(alpha0, amplitude, k, cycles=2.0, min_duration=3.0):
    """alpha = alpha0 + A sin(omega t), omega = k V / l, as analytic functions of t."""
    omega = k / LV
    duration = max(min_duration, cycles * 2 * np.pi / omega)

    def alpha(t):
        return alpha0 + amplitude * np.sin(omega * t), amplitude * omega * np.cos(omega * t)

    return (
        alpha,
        duration,
        {"kind": "forced_oscillation", "alpha0": alpha0, "amplitude": amplitude, "k": k},
    )


def ramp(alpha_start, alpha_end, rate, blend=0.1, hold=1.0):
    """A ramp at ``rate`` deg/s with raised-cosine blends of ``blend`` s at both corners."""
    span = alpha_end - alpha_start
    sign = np.sign(span)
    t_ramp = abs(span) / rate  # duration at full rate (between blend mid-points)
    t0 = 0.3

    def rate_of(t):
        # alpha_dot: 0 -> rate over [t0, t0+blend], rate, rate -> 0 over the last blend
        up = np.clip((t - t0) / blend, 0, 1)
        down = np.clip((t - t0 - t_ramp) / blend, 0, 1)
        return sign * rate * (0.5 - 0.5 * np.cos(np.pi * up)) * (0.5 + 0.5 * np.cos(np.pi * down))

    def alpha(t):
        # integral of rate_of, in closed form piecewise
        def integral(tt):
            s1 = np.clip(tt - t0, 0, blend)
            a1 = 0.5 * s1 - 0.5 * blend / np.pi * np.sin(np.pi * s1 / blend)
            s2 = np.clip(tt - t0 - blend, 0, t_ramp - blend)
            s3 = np.clip(tt - t0 - t_ramp, 0, blend)
            a3 = 0.5 * s3 + 0.5 * blend / np.pi * np.sin(np.pi * s3 / blend)
            return a1 + s2 + a3

        return alpha_start + sign * rate * integral(t), rate_of(t)

    duration = t0 + t_ramp + blend + hold
    kind = {"kind": "ramp", "alpha_start": alpha_start, "alpha_end": alpha_end, "rate": rate}
    return alpha, duration, kind


def sweep(alpha0, amplitude, f_min, f_max, duration):
    """A Schroeder sweep of the harmonics of 1/duration in [f_min, f_max] (one period, the
    same phases as tunnelsid.design.dynamic.schroeder_sweep), as analytic functions of t."""
    f0 = 1.0 / duration
    h = np.arange(int(np.ceil(f_min / f0 - 1e-9)), int(np.floor(f_max / f0 + 1e-9)) + 1)
    phi = -np.pi * np.arange(1, h.size + 1) ** 2 / h.size
    grid = np.linspace(0, duration, 4001)
    peak = np.max(np.abs(np.cos(2 * np.pi * f0 * np.outer(grid, h) + phi).sum(axis=1)))
    c = amplitude / peak

    def alpha(t):
        arg = 2 * np.pi * f0 * np.multiply.outer(np.asarray(t, dtype=float), h) + phi
        return (
            alpha0 + c * np.cos(arg).sum(axis=-1),
            -c * (2 * np.pi * f0 * h * np.sin(arg)).sum(axis=-1),
        )

    attrs = {"kind": "schroeder_sweep", "alpha0": alpha0, "f0": f0, "f_min": f_min}
    return alpha, duration, {**attrs, "f_max": f_max}


@functools.lru_cache(maxsize=64)
def _clean(spec, truth="lift"):
    maker, args = spec
    alpha_fn, duration, attrs = {"osc": oscillation, "ramp": ramp, "sweep": sweep}[maker](*args)
    t = np.arange(0.0, duration, 1.0 / RATE)

    def rhs(tt, x):
        al, ad = alpha_fn(tt)
        return [-_poly("b", al, truth) * x[0] + _poly("a", al, truth) * ad]

    sol = solve_ivp(rhs, (0.0, t[-1]), [0.0], t_eval=t, rtol=1e-10, atol=1e-12, max_step=0.01)
    al, ad = alpha_fn(t)
    C = _poly("static", al, truth) + LV * _poly("q", al, truth) * ad - sol.y[0]
    return t, al, ad, C, attrs


TRAIN = (
    ("osc", (5.0, 4.0, 0.05)),
    ("osc", (10.0, 4.0, 0.15)),
    ("osc", (15.0, 4.0, 0.3)),
    ("osc", (5.0, 4.0, 0.25)),
    ("osc", (15.0, 4.0, 0.1)),
    ("ramp", (2.0, 20.0, 40.0)),
    ("ramp", (20.0, 2.0, 40.0)),
)
HELD_OUT = (
    ("osc", (10.0, 6.0, 0.08)),
    ("osc", (8.0, 5.0, 0.4)),
    ("osc", (14.0, 3.0, 0.2)),
    ("ramp", (4.0, 18.0, 25.0)),
    ("ramp", (18.0, 4.0, 60.0)),
)


def dataset(specs=TRAIN, sigma=0.004, seed=0, ar=0.0, truth="lift"):
    """(run, time) Dataset of the truth on ``specs`` with noise of standard deviation
    ``sigma`` on C (AR(1) with coefficient ``ar`` when nonzero), seeded; ``truth`` names
    one of TRUTHS."""
    rng = np.random.default_rng(seed)
    runs = [_clean(s, truth) for s in specs]
    n = max(r[0].size for r in runs)
    shape = (len(runs), n)
    arrs = {k: np.full(shape, np.nan) for k in ("alpha", "alpha_dot", "q", "CL")}
    for i, (t, al, ad, C, _) in enumerate(runs):
        e = rng.standard_normal(t.size)
        if ar:
            for j in range(1, e.size):
                e[j] = ar * e[j - 1] + np.sqrt(1 - ar**2) * e[j]
        arrs["alpha"][i, : t.size] = al
        arrs["alpha_dot"][i, : t.size] = ad
        arrs["q"][i, : t.size] = ad
        arrs["CL"][i, : t.size] = C + sigma * e
    time = np.arange(n) / RATE
    ds = xr.Dataset(
        {k: (("run", "time"), v) for k, v in arrs.items()},
        coords={"run": np.arange(len(runs)), "time": time},
        attrs={"l": L_REF, "V": V_REF},
    )
    ds["kind"] = ("run", [r[4]["kind"] for r in runs])
    for key in ("f0", "f_min", "f_max"):  # a sweep's spectrum, as the tunnel's runs record it
        if any(key in r[4] for r in runs):
            ds[key] = ("run", [float(r[4].get(key, np.nan)) for r in runs])
    return ds


def clean_response(specs):
    """Noise-free truth C per run (list of arrays)."""
    return [_clean(s)[3] for s in specs]
