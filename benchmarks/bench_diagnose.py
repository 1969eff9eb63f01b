"""Benchmark of the diagnosis: time against baselines measured in the same run.

    python benchmarks/bench_diagnose.py [--quick]

Prints, for static point tables of growing size and for dynamic time histories:
- the whole diagnosis time over one least-squares fit of the model (fit_terms), and
- the projection-based candidate screening against refitting every candidate group of the
  first greedy step with fit_terms (the naive way), on the same candidates.
Targets: the whole diagnosis (greedy steps, knot refinement, tests, PRESS) faster than one
naive refit per candidate group searched (ratio < 1); screening at least 10x faster than
naive refits.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import pandas as pd

from tunnelsid.diagnose import diagnose
from tunnelsid.diagnose.search import Searcher, build_families
from tunnelsid.model import fit_terms


def static_points(n: int, seed: int = 1) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    base = pd.DataFrame(
        {
            "alpha": rng.choice(np.arange(-4.0, 20.1, 1.0), n),
            "beta": rng.choice(np.arange(-10.0, 10.1, 2.5), n),
            "de": rng.choice([-20.0, -10.0, 0.0, 10.0, 20.0], n),
        }
    )
    base["time"] = 10.0 * np.arange(n)
    base["qbar"] = 2000 + rng.normal(0, 10, n)
    base["T_balance"] = 20 + rng.normal(0, 1, n)
    base["block"] = 1 + (np.arange(n) * 4) // n
    a, d = base.alpha, base.de
    base["Cm"] = (
        0.02 - 0.01 * a - 0.015 * d + 2e-4 * a * d - 0.004 * np.maximum(a - 14, 0)
    ) + rng.normal(0, 1e-3, n)
    return base


def dynamic_runs(n_runs: int, n_samples: int, seed: int = 2) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    frames = []
    for run in range(n_runs):
        t = np.arange(n_samples) * 0.005
        w = 1.0 + run
        alpha = 8 - 4 * np.cos(w * t)
        alpha_dot = 4 * w * np.sin(w * t)
        cl = 0.2 + 0.085 * alpha - 0.002 * alpha_dot + rng.normal(0, 2e-3, n_samples)
        frames.append(
            pd.DataFrame(
                {"run": run + 1, "time": t, "alpha": alpha, "alpha_dot": alpha_dot, "CL": cl}
            )
        )
    return pd.concat(frames, ignore_index=True)


def clock(f, repeat: int = 1) -> float:
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        f()
        best = min(best, time.perf_counter() - t0)
    return best


def screening_vs_naive(
    df: pd.DataFrame, response: str, terms: list[str]
) -> tuple[float, float, int]:
    model = fit_terms(df, response, terms)
    fams = build_families(df, response, model.terms)
    groups = [g for f in fams for g in f.groups]

    def screen():
        s = Searcher(df, response, model.terms)
        for g in groups:
            s._reduction(s.Q0, s.r0, g)

    def naive():
        for g in groups:
            try:
                fit_terms(df, response, list(model.terms) + [t for t in g if t not in model.terms])
            except Exception:  # noqa: BLE001 - a collinear candidate counts as tried
                pass

    return clock(screen), clock(naive), len(groups)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="smaller sizes")
    args = ap.parse_args()
    sizes = [1_000, 10_000] if args.quick else [1_000, 10_000, 100_000]
    terms = ["1", "alpha", "de", "alpha*de", "beta"]
    print("static point tables (Cm, 5-term model, 3 factors, 4 covariates)")
    for n in sizes:
        df = static_points(n)
        model = fit_terms(df, "Cm", terms)
        t_fit = clock(lambda df=df: fit_terms(df, "Cm", terms), repeat=3)
        t0 = time.perf_counter()
        d = diagnose(df, model)
        t_diag = time.perf_counter() - t0
        print(
            f"  N = {n:>7}: diagnosis {t_diag:7.3f} s = {t_diag / t_fit:7.1f} fits"
            f" ({d.n_candidates} candidate groups: {t_diag / t_fit / d.n_candidates:.2f} of one"
            f" refit per candidate, target < 1; top: {d.suggestions[0].effect})"
        )
    df = static_points(2_000)
    t_screen, t_naive, m = screening_vs_naive(df, "Cm", terms)
    print(
        f"  screening {m} candidate groups at N = 2000: {t_screen:.3f} s vs naive refits"
        f" {t_naive:.3f} s -> {t_naive / t_screen:.1f}x faster (target >= 10x)"
    )
    runs, samples = (4, 5_000) if args.quick else (10, 20_000)
    dyn = dynamic_runs(runs, samples)
    model = fit_terms(dyn, "CL", ["1", "alpha"])
    t_fit = clock(lambda: fit_terms(dyn, "CL", ["1", "alpha"]), repeat=3)
    t_diag = clock(lambda: diagnose(dyn, model))
    print(
        f"dynamic: {runs} runs x {samples} samples: diagnosis {t_diag:.2f} s ="
        f" {t_diag / t_fit:.1f} fits (lag states and rates included)"
    )


if __name__ == "__main__":
    main()
