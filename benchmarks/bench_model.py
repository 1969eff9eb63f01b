"""Benchmark: MOF term selection at scale against one QR of the candidate matrix and peers.

    python benchmarks/bench_model.py [--n 1000000] [--skip-peers]

N points, 5 factors, total order 4 (126 candidates), a 12-term truth with noise. Measures in
one run and prints:

- the whole ``fit_mof`` (DataFrame in, Model with statistics out) vs one
  ``numpy.linalg.qr`` of the candidate matrix (the cost of touching the data once); target
  <= 2x;
- the fit's peak traced memory (tracemalloc, numpy allocations) vs the candidate matrix's
  size; target <= 3x;
- scikit-learn's OrthogonalMatchingPursuit on the same candidate matrix (default stop and the
  oracle stop at the true number of terms): time and true terms recovered;
- SysIdentPy's FROLS (NFIR, polynomial degree 4, AIC stop) on a subsample (``--frols-n``;
  it re-runs selection per model size and would take hours at 1,000,000) when importable
  (its numpy pin conflicts with this venv: install it with ``pip install --no-deps --target
  DIR sysidentpy matplotlib ...`` and put DIR on PYTHONPATH).

The factor ranges are symmetric about zero so that the truth's physical terms are also the
scaled candidates every method sees (recovery is then comparable term for term).
"""

from __future__ import annotations

import argparse
import gc
import time
import tracemalloc

import numpy as np
import pandas as pd

from tunnelsid.model import SufficientStatistics, fit_mof
from tunnelsid.model.candidates import CandidateBasis
from tunnelsid.terms import parse_term

RANGES = {
    "alpha": (-10.0, 10.0),
    "beta": (-10.0, 10.0),
    "de": (-25.0, 25.0),
    "da": (-20.0, 20.0),
    "dr": (-30.0, 30.0),
}
# coefficients per scaled unit (term value at the range edge), converted to physical below
TRUTH_SCALED = {
    "1": 0.05,
    "alpha": 0.8,
    "alpha^2": -0.12,
    "alpha*beta": 0.06,
    "de": -0.3,
    "alpha*de": 0.05,
    "beta*da": 0.04,
    "dr": 0.07,
    "alpha^2*de": -0.03,
    "alpha^4": 0.02,
    "alpha^3*de": 0.015,
    "beta^2*dr^2": 0.01,
}
SIGMA = 0.02


def make_data(n: int, seed: int = 1) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    df = pd.DataFrame({f: rng.uniform(lo, hi, n) for f, (lo, hi) in RANGES.items()})
    y = np.zeros(n)
    for text, c in TRUTH_SCALED.items():
        t = parse_term(text)
        scale = np.prod([RANGES[f.var][1] ** f.power for f in t.factors]) if t.factors else 1.0
        y += c / scale * t.evaluate(df)
    df["CZ"] = y + rng.normal(0, SIGMA, n)
    return df


def recovered(selected: set) -> str:
    """How many true terms a selection holds (terms compared as Terms, order-insensitive)."""
    true = {parse_term(t) for t in TRUTH_SCALED}
    selected = {parse_term(str(t)) for t in selected}
    return f"{len(true & selected)}/{len(true)} true, {len(selected - true)} spurious"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1_000_000)
    ap.add_argument("--skip-peers", action="store_true")
    ap.add_argument(
        "--frols-n",
        type=int,
        default=20_000,
        help="points for SysIdentPy FROLS (and MOF beside it): at 20,000 it already takes"
        " ~100x MOF's time, at 1,000,000 it would run for hours",
    )
    ap.add_argument(
        "--threads",
        type=int,
        default=1,
        help="BLAS threads for every method alike (default 1: the machine is shared)",
    )
    args = ap.parse_args()
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        run(args)
        return
    with threadpool_limits(args.threads):
        run(args)


def run(args: argparse.Namespace) -> None:
    factors = list(RANGES)
    df = make_data(args.n)
    print(f"N = {args.n:,}, factors {factors}, total order 4, BLAS threads {args.threads}")

    # 1. the whole MOF fit (time without tracing; then peak memory with tracing)
    t0 = time.perf_counter()
    model = fit_mof(df, "CZ", factors, max_order=4)
    t_fit = time.perf_counter() - t0
    gc.collect()
    tracemalloc.start()
    fit_mof(df, "CZ", factors, max_order=4)
    _, peak_fit = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    sel = {str(t) for t in model.terms}
    print(f"MOF fit: {t_fit:.2f} s, {len(model.terms)} terms, {recovered(sel)}")
    # the selection alone (one pass accumulating the Gram matrix, then MOF from it), the part
    # comparable with OMP; the rest of the fit is the refit with every statistic
    t0 = time.perf_counter()
    acc = SufficientStatistics.for_factors(factors, "CZ", 4, ranges=RANGES)
    cols = {c: df[c].to_numpy() for c in [*factors, "CZ"]}
    for start in range(0, args.n, 32768):
        acc.update({c: v[start : start + 32768] for c, v in cols.items()})
    acc.select()
    t_sel = time.perf_counter() - t0
    print(f"  of which selection from sufficient statistics: {t_sel:.2f} s")
    print(f"  noise bound: {model.info['selection']['noise_bound']}")

    # 2. the baseline: one QR of the candidate matrix
    basis = CandidateBasis.build(factors, 4, {f: RANGES[f] for f in factors})
    X = basis.evaluate({f: df[f].to_numpy() for f in factors})
    M = X.shape[1]
    gc.collect()
    t0 = time.perf_counter()
    np.linalg.qr(X)
    t_qr = time.perf_counter() - t0
    gc.collect()
    print(f"numpy.linalg.qr of the {X.shape[0]:,} x {M} candidate matrix: {t_qr:.2f} s")
    print(
        f"RATIO time  fit / qr     = {t_fit / t_qr:.2f}  (target <= 2)\n"
        f"RATIO memory fit / matrix = {peak_fit / X.nbytes:.2f}  (target <= 3;"
        f" peak {peak_fit / 2**20:.0f} MiB, matrix {X.nbytes / 2**20:.0f} MiB)"
    )
    if args.skip_peers:
        return

    # 3. scikit-learn OMP on the same candidates
    from sklearn.linear_model import OrthogonalMatchingPursuit

    y = df["CZ"].to_numpy()
    names = [str(t) for t in basis.terms]
    for label, k in (("default stop", None), ("oracle stop", len(TRUTH_SCALED))):
        omp = OrthogonalMatchingPursuit(n_nonzero_coefs=k, fit_intercept=False)
        t0 = time.perf_counter()
        omp.fit(X, y)
        t_omp = time.perf_counter() - t0
        got = {names[j] for j in np.flatnonzero(omp.coef_)}
        print(
            f"sklearn OMP ({label}): {t_omp:.2f} s = {t_omp / t_sel:.2f} x MOF selection,"
            f" {recovered(got)}; no standard errors, no noise bound"
        )
    del X
    gc.collect()

    # 4. SysIdentPy FROLS, when it can be imported
    try:
        from sysidentpy.basis_function import Polynomial
        from sysidentpy.model_structure_selection import FROLS
    except ImportError as exc:
        print(f"SysIdentPy FROLS: not run ({exc.__class__.__name__}: {exc})")
        return
    sub = df.iloc[: min(args.frols_n, len(df))]
    t0 = time.perf_counter()
    fit_mof(sub, "CZ", factors, max_order=4)
    t_sub = time.perf_counter() - t0
    xs = np.column_stack([sub[f].to_numpy() / RANGES[f][1] for f in factors])
    # FROLS regresses y(k) on x(k-1): shift the response one sample so the map is static
    ys = sub["CZ"].to_numpy()
    yk = np.concatenate([[0.0], ys[:-1]])[:, None]
    frols = FROLS(
        order_selection=True,
        n_info_values=30,
        info_criteria="aic",
        xlag=[[1]] * len(factors),
        ylag=1,
        model_type="NFIR",
        basis_function=Polynomial(degree=4),
    )
    t0 = time.perf_counter()
    try:
        frols.fit(X=xs, y=yk)
    except MemoryError:
        print("SysIdentPy FROLS: out of memory")
        return
    t_fr = time.perf_counter() - t0
    got = set()
    for row in frols.final_model:
        parts = [int(c) for c in row if int(c) != 0]
        powers: dict[str, int] = {}
        for code in parts:  # codes 1001.. are inputs x1(k-1), x2(k-1), ...
            f = factors[code // 1000 - 2] if code >= 2000 else None
            if f is not None:
                powers[f] = powers.get(f, 0) + 1
        got.add("*".join(f if p == 1 else f"{f}^{p}" for f, p in powers.items()) if powers else "1")
    print(
        f"SysIdentPy FROLS on the first {len(sub):,} points: {t_fr:.2f} s ="
        f" {t_fr / t_sub:.1f} x MOF on the same points ({t_sub:.2f} s), {recovered(got)}"
    )


if __name__ == "__main__":
    main()
