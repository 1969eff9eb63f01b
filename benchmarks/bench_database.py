"""Database benchmarks, ratios measured in one run.

1. Grid evaluation throughput: ``build_database`` (values only, then with prediction bounds
   and the extrapolation flag) against plain numpy evaluation of the same polynomial on the
   same meshgrid (target: values-only at most 1.2x the numpy time).
2. Streaming the same grid into netCDF block by block (write_database) against the
   in-memory build; a 10^7-cell grid streamed with its peak memory.
3. Regeneration of several campaigns with 1 and 2 dask worker processes (LocalCluster).

    python benchmarks/bench_database.py [--cells 4000000] [--campaigns 4]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd
from distributed import Client, LocalCluster

from tunnelsid import data as tsdata
from tunnelsid.database import build_database, write_database
from tunnelsid.model import fit_terms
from tunnelsid.terms import polynomial_terms
from tunnelsid.workflows.regeneration import regenerate


def synthetic(n: int = 400, seed: int = 0) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    df = pd.DataFrame(
        {
            "alpha": rng.uniform(-4, 20, n),
            "beta": rng.uniform(-10, 10, n),
            "de": rng.uniform(-10, 10, n),
        }
    )
    a, b, e = df.alpha, df.beta, df.de
    df["Cm"] = 0.02 - 0.006 * a + 1e-4 * a**2 - 0.02 * e + 1e-4 * a * b + rng.normal(0, 1e-3, n)
    return df


def best_of(fn, repeat: int = 3) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def numpy_polynomial(model, axes: list[np.ndarray], names: list[str]) -> np.ndarray:
    """The same polynomial by hand: sum_j c_j prod_k x_k^p_jk on the full meshgrid."""
    mesh = dict(zip(names, np.meshgrid(*axes, indexing="ij"), strict=True))
    y = np.zeros(mesh[names[0]].shape)
    for c, t in zip(model.coefficients, model.terms, strict=True):
        term = np.full(y.shape, c)
        for f in t.factors:
            term *= mesh[f.var] ** f.power if f.power > 1 else mesh[f.var]
        y += term
    return y


def bench_grid(cells: int) -> None:
    df = synthetic()
    model = fit_terms(df, "Cm", polynomial_terms(["alpha", "beta", "de"], 3))  # 20 terms
    side = round(cells ** (1 / 3))
    axes = [np.linspace(-4, 20, side), np.linspace(-10, 10, side), np.linspace(-10, 10, side)]
    names = ["alpha", "beta", "de"]
    grid = {
        "grid": {n: {"values": a.tolist()} for n, a in zip(names, axes, strict=True)},
        "evaluation": {"chunk_cells": 250_000},
    }
    n = side**3
    t_np = best_of(lambda: numpy_polynomial(model, axes, names))
    t_val = best_of(lambda: build_database([model], grid, level=None))
    t_full = best_of(lambda: build_database([model], grid, level=0.95), repeat=2)
    with tempfile.TemporaryDirectory() as d:
        t_nc = best_of(lambda: write_database([model], grid, Path(d) / "db.nc"), repeat=2)
    ref = numpy_polynomial(model, axes, names)
    got = build_database([model], grid, level=None)["Cm"].values
    err = float(np.max(np.abs(got - ref)))
    print(f"grid of {n:,} cells, {len(model.terms)}-term cubic in 3 factors")
    print(f"  plain numpy polynomial      {t_np:7.3f} s  ({n / t_np / 1e6:6.1f} Mcells/s)")
    print(
        f"  build_database values only  {t_val:7.3f} s  ratio {t_val / t_np:5.2f}x (target <= 1.2)"
    )
    print(f"  + prediction bounds, flag   {t_full:7.3f} s  ratio {t_full / t_np:5.2f}x")
    print(f"  streamed to netCDF          {t_nc:7.3f} s  ratio {t_nc / t_np:5.2f}x")
    print(f"  max |database - numpy|      {err:.2e}")


def bench_stream(cells: int) -> None:
    """A grid larger than comfortable in memory, streamed to netCDF: time and peak memory."""
    import tracemalloc

    df = synthetic()
    model = fit_terms(df, "Cm", polynomial_terms(["alpha", "beta", "de"], 3))
    side = round(cells ** (1 / 3))
    grid = {
        "grid": {
            n: {"start": lo, "stop": hi, "num": side}
            for n, lo, hi in (("alpha", -4, 20), ("beta", -10, 10), ("de", -10, 10))
        },
        "evaluation": {"chunk_cells": 250_000},
    }
    n = side**3
    full = n * 8 * 3 + n  # Cm, Cm_lower, Cm_upper (float64) + extrapolated (int8)
    with tempfile.TemporaryDirectory() as d:
        tracemalloc.start()
        t0 = time.perf_counter()
        path = write_database([model], grid, Path(d) / "big.nc", support=df)
        t = time.perf_counter() - t0
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        size = path.stat().st_size
    print(f"streamed build of {n:,} cells to netCDF (bounds, convex-hull flag)")
    print(f"  {t:7.2f} s  ({n / t / 1e6:.1f} Mcells/s), file {size / 1e6:.0f} MB")
    print(f"  peak traced memory {peak / 1e6:.0f} MB = {peak / full:.3f} x the in-memory database")


def _warm_up() -> None:
    import tunnelsid.database.build  # noqa: F401
    import tunnelsid.model  # noqa: F401


def bench_regeneration(n_campaigns: int, cells: int) -> None:
    side = round(cells ** (1 / 2))
    grid = {
        "grid": {
            "alpha": {"start": -4, "stop": 20, "num": side},
            "de": {"start": -10, "stop": 10, "num": side},
        },
        "fixed": {"beta": 0.0},
        "evaluation": {"chunk_cells": 200_000},
    }
    models = {"Cm": [str(t) for t in polynomial_terms(["alpha", "beta", "de"], 3)]}
    with tempfile.TemporaryDirectory() as d:
        root = Path(d) / "campaigns"
        for k in range(n_campaigns):
            (root / f"c{k}").mkdir(parents=True)
            tsdata.write_table(synthetic(seed=k), root / f"c{k}" / "points.nc")
        times, startup = {}, {}
        for workers in (1, 2):
            t0 = time.perf_counter()
            cluster = LocalCluster(
                n_workers=workers,
                threads_per_worker=1,
                processes=True,
                host="127.0.0.1",
                dashboard_address=None,
            )
            client = Client(cluster)
            client.run(_warm_up)  # imports in every worker before the clock starts
            startup[workers] = time.perf_counter() - t0
            try:
                t0 = time.perf_counter()
                regenerate(
                    root,
                    Path(d) / f"out{workers}",
                    models=models,
                    grid=grid,
                    scheduler=client,
                    progress=False,
                )
                times[workers] = time.perf_counter() - t0
            finally:
                client.close()
                cluster.close()
    print(f"regeneration of {n_campaigns} campaigns, {side * side:,} cells each (dask processes)")
    for w, t in times.items():
        print(f"  {w} worker(s)  {t:7.2f} s   (cluster start-up {startup[w]:.2f} s, not counted)")
    print(f"  speed-up 2 vs 1 workers: {times[1] / times[2]:.2f}x (ideal 2; cores: shared)")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cells", type=int, default=4_000_000)
    p.add_argument("--campaigns", type=int, default=4)
    p.add_argument("--regen-cells", type=int, default=1_000_000)
    p.add_argument("--stream-cells", type=int, default=10_000_000)
    args = p.parse_args()
    bench_grid(args.cells)
    bench_stream(args.stream_cells)
    bench_regeneration(args.campaigns, args.regen_cells)


if __name__ == "__main__":
    main()
