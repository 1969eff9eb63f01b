"""Replicate grouping (tunnelsid.data.replicate_groups) is linear in N.

Three tables per N, 3 measured factors at the default tolerance (0.5 % of each range):

1. ``replicated``: N / 4 settings each taken 4 times, jittered by 1e-4 of the range (groups
   to find, touching cells to merge);
2. ``no replicates``: uniform random points at N = 1e6 and above where almost every cell is
   its own (the 3-D hash and the neighbour lookups run);
3. ``never repeats``: one factor 2.5 tolerances apart from point to point (a time-like
   column with its tolerance given): found from that factor alone, the fast path.

Prints seconds and seconds per million rows; linear scaling keeps the last column flat
(against one ``np.argsort`` of a column, an N log N reference, in the same process).

    python benchmarks/bench_replicates.py [--max-n 10000000]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tunnelsid.data import replicate_groups  # noqa: E402

FACTORS = ["alpha", "beta", "de"]


def tables(n: int, rng: np.random.Generator) -> dict[str, pd.DataFrame]:
    settings = rng.uniform(0.0, 1.0, (n // 4, 3))
    rep = np.repeat(settings, 4, axis=0) + rng.normal(0.0, 1e-4, (4 * (n // 4), 3))
    never = rng.uniform(0.0, 1.0, (n, 3))
    never[:, 0] = np.arange(n, dtype=float)  # 1 apart, tolerance 0.4 below (a time-like column)
    return {
        "replicated": pd.DataFrame(rep, columns=FACTORS),
        "no replicates": pd.DataFrame(rng.uniform(0.0, 1.0, (n, 3)), columns=FACTORS),
        "never repeats": pd.DataFrame(never, columns=FACTORS),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--max-n", type=int, default=10_000_000)
    args = p.parse_args()
    rng = np.random.default_rng(0)
    print(f"{'N':>10} {'table':<15} {'groups':>10} {'s':>8} {'s per 1e6':>10} {'argsort s':>10}")
    n = 100_000
    while n <= args.max_n:
        for name, df in tables(n, rng).items():
            t0 = time.perf_counter()
            tol = {"alpha": 0.4} if name == "never repeats" else None
            labels = replicate_groups(df, FACTORS, tol)
            dt = time.perf_counter() - t0
            t0 = time.perf_counter()
            np.argsort(df["alpha"].to_numpy())
            ref = time.perf_counter() - t0
            groups = int(labels.max()) + 1
            print(f"{n:>10} {name:<15} {groups:>10} {dt:>8.2f} {dt / n * 1e6:>10.2f} {ref:>10.2f}")
        n *= 10


if __name__ == "__main__":
    main()
