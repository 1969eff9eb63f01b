"""Benchmark: identify an indicial model from 10 runs of 20,000 samples (target < 10 s).

    python benchmarks/bench_indicial.py [--runs 10] [--samples 20000]

Data: a known truth (C_static quadratic, C_q constant, a(alpha) and b(alpha) linear) simulated
by tunnelsid's exact discretisation at 1 kHz on forced oscillations and ramps, white noise.
Prints the whole identification time (selection + output error + coloured covariance), its
ratio to the 10 s target, the time of one simulation of all runs (the unit of work an
output-error iteration repeats) and how many of those one identification costs, and the
largest parameter error in standard errors.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import xarray as xr

from tunnelsid.model.indicial import IndicialModel, Part, simulate
from tunnelsid.model.indicial_identify import identify
from tunnelsid.terms import parse_terms

TARGET_S = 10.0
TRUTH = {
    "static": (["1", "alpha", "alpha^2"], [0.1, 0.09, -0.002]),
    "q": (["1"], [0.09]),
    "a": (["1", "alpha"], [0.012, 0.0006]),
    "b": (["1", "alpha"], [9.0, -0.2]),
}


def truth() -> IndicialModel:
    p = {k: Part(parse_terms(t), np.array(c)) for k, (t, c) in TRUTH.items()}
    return IndicialModel("CL", 0.25, 10.0, p["static"], p["q"], p["a"], p["b"])


def make_data(n_runs: int, n_samples: int, rate: float = 1000.0, seed: int = 0) -> xr.Dataset:
    rng = np.random.default_rng(seed)
    t = np.arange(n_samples) / rate
    m = truth()
    rows = {k: np.empty((n_runs, n_samples)) for k in ("alpha", "alpha_dot", "q", "CL")}
    for i in range(n_runs):
        if i % 3 == 2:  # a smooth pitch-up/pitch-down cycle (ramp and return)
            w = 2 * np.pi / t[-1]
            al = 2 + 9 * (1 - np.cos(w * t))
            ad = 9 * w * np.sin(w * t)
        else:
            om = 2.0 + 1.5 * i
            al = 10 + 5 * np.sin(om * t)
            ad = 5 * om * np.cos(om * t)
        rows["alpha"][i], rows["alpha_dot"][i], rows["q"][i] = al, ad, ad
        rows["CL"][i] = simulate(m, al, ad, ad, t) + 0.004 * rng.standard_normal(n_samples)
    return xr.Dataset(
        {k: (("run", "time"), v) for k, v in rows.items()},
        coords={"run": np.arange(n_runs), "time": t},
        attrs={"l": 0.25, "V": 10.0},
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--samples", type=int, default=20_000)
    args = ap.parse_args()
    ds = make_data(args.runs, args.samples)
    m = truth()
    t0 = time.perf_counter()
    for i in range(args.runs):
        r = ds.isel(run=i)
        simulate(m, r["alpha"].values, r["alpha_dot"].values, r["q"].values, r["time"].values)
    t_sim = time.perf_counter() - t0

    t0 = time.perf_counter()
    model = identify(ds, "CL")
    t_id = time.perf_counter() - t0
    worst = 0.0
    for part, (terms, coef) in TRUTH.items():
        got = [str(t) for t in model.part(part).terms]
        if got == terms:
            z = np.abs(model.part(part).coefficients - coef) / model.std_errors(part)
            worst = max(worst, float(np.max(z)))
        else:
            print(f"  structure of {part}: {got} (truth {terms})")
    n = args.runs * args.samples
    print(f"indicial identification, {args.runs} runs x {args.samples} samples ({n:,} samples)")
    print(f"  identify (selection + output error + coloured covariance): {t_id:.2f} s")
    print(f"  ratio to the {TARGET_S:g} s target: {t_id / TARGET_S:.2f}  (< 1 meets it)")
    print(
        f"  one simulation of all runs: {t_sim * 1e3:.1f} ms; identify = {t_id / t_sim:.0f} x that"
    )
    print(
        f"  output-error iterations: {model.info['iterations']}, rounds: "
        f"{len(model.info['selection_rounds'])}"
    )
    print(f"  largest |estimate - truth| / std error: {worst:.2f}")


if __name__ == "__main__":
    main()
