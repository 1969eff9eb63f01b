"""Benchmark: streamed fits at 1e6-1e8 rows, on one process and on dask workers, and the
database support test on 1e7 cells.

    python benchmarks/bench_scale.py [--n 1000000 10000000] [--huge] [--workers 2]
                                     [--support-cells 10000000] [--skip-cluster] [--repeat R]

The data are generated chunk by chunk (a dask-backed Dataset whose every 2^18-row chunk is
drawn from its own seed), so no size ever exists in memory: 5 factors, total order 4 (126
candidates), a 12-term truth with noise, a monotone ``time``. Each measurement runs in a
fresh subprocess and reports its wall time and its peak resident memory above the
interpreter's after imports (``ru_maxrss``), so the numbers do not leak into each other;
``--repeat R`` runs the fit and the baseline R times each, interleaved, and compares the
best of each (every run is printed).

- ``fit``: ``ts.fit(dataset, ...)`` streamed (scan, statistics, rows passes), in process;
- ``baseline``: the same chunks (read once each, as the fit reads them) turned into the
  candidate matrix and one Gram product X'X accumulated chunk by chunk (the least any fit
  on these candidates must do);
  target: fit <= 2x baseline; peak memory flat in N (< 1 GB at 1e8);
- ``cluster``: the streamed fit on a LocalCluster of 1 and of ``--workers`` single-threaded
  worker processes (127.0.0.1), each having imported the package before the clock starts;
  target: >= 1.6x speed-up with 2 workers where the machine has 2 free cores besides the
  client's (the cores and load averages are printed; a shared machine makes this noisy);
- ``support``: the convex-hull support (extrapolation) test of a database on
  ``--support-cells`` cells from 1e5 support points in 3 inputs; target < 1 GB.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from bench_model import RANGES, SIGMA, TRUTH_SCALED  # noqa: E402 - the same truth as bench_model

CHUNK = 1 << 18
FACTORS = list(RANGES)


def _chunk(i: int, rows: int, start: int) -> dict[str, np.ndarray]:
    """Chunk ``i``: its own seed, so any worker generates the same rows."""
    from tunnelsid.terms import parse_term

    rng = np.random.default_rng([20261218, i])
    cols = {f: rng.uniform(lo, hi, rows) for f, (lo, hi) in RANGES.items()}
    y = np.zeros(rows)
    for text, c in TRUTH_SCALED.items():
        t = parse_term(text)
        scale = np.prod([RANGES[f.var][1] ** f.power for f in t.factors]) if t.factors else 1.0
        y += c / scale * t.evaluate(cols, rows)
    cols["CZ"] = y + rng.normal(0, SIGMA, rows)
    cols["time"] = (start + np.arange(rows)) * 1e-3
    return cols


def generated(n: int):
    """A dask-backed point table of ``n`` rows, generated chunk by chunk where computed."""
    import dask
    import dask.array as da
    import xarray as xr

    names = [*FACTORS, "CZ", "time"]
    blocks = {c: [] for c in names}
    for i, start in enumerate(range(0, n, CHUNK)):
        rows = min(CHUNK, n - start)
        part = dask.delayed(_chunk, pure=True)(i, rows, start)
        for c in names:
            blocks[c].append(da.from_delayed(part[c], (rows,), dtype=float))
    return xr.Dataset({c: ("point", da.concatenate(b)) for c, b in blocks.items()})


def _rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def case_fit(n: int, scheduler: str | None = None) -> dict:
    import tunnelsid as ts
    import tunnelsid.model.streaming  # noqa: F401 - imported before the clock, as the baseline's

    ds = generated(n)
    base = _rss_mib()
    t0, c0 = time.perf_counter(), time.process_time()
    model = ts.fit(ds, "CZ", factors=FACTORS, max_order=4, scheduler=scheduler, noise_sigma=SIGMA)
    wall = time.perf_counter() - t0
    return {
        "wall_s": wall,
        "cpu_s": time.process_time() - c0,
        "peak_above_start_mib": _rss_mib() - base,
        "terms": len(model.terms),
        "passes": model.info["streamed"]["passes"],
    }


def case_baseline(n: int) -> dict:
    from tunnelsid.chunked import open_chunked
    from tunnelsid.model.candidates import CandidateBasis
    from tunnelsid.model.sufficient import CHUNK_ROWS

    basis = CandidateBasis.build(FACTORS, 4, RANGES)
    ds = generated(n)
    base = _rss_mib()
    t0, c0 = time.perf_counter(), time.process_time()
    G = np.zeros((basis.n_candidates, basis.n_candidates))
    X = np.empty((CHUNK_ROWS, basis.n_candidates), order="F")  # as the accumulator's block
    t_gen = 0.0
    for chunk in open_chunked(ds).chunks:  # the fit's chunks, read as the fit reads them
        g0 = time.perf_counter()
        part = chunk.load(FACTORS)
        t_gen += time.perf_counter() - g0
        for a in range(0, part[FACTORS[0]].size, CHUNK_ROWS):
            block = {c: v[a : a + CHUNK_ROWS] for c, v in part.items()}
            rows = block[FACTORS[0]].size
            basis.evaluate(block, out=X[:rows])
            G += X[:rows].T @ X[:rows]
    wall = time.perf_counter() - t0
    return {
        "wall_s": wall,
        "cpu_s": time.process_time() - c0,
        "generate_s": t_gen,
        "peak_above_start_mib": _rss_mib() - base,
    }


def case_cluster(n: int, workers: int) -> dict:
    from distributed import Client, LocalCluster

    with (
        LocalCluster(
            n_workers=workers,
            threads_per_worker=1,
            processes=True,
            host="127.0.0.1",
            dashboard_address=None,
        ) as cluster,
        Client(cluster) as client,
    ):
        import tunnelsid as ts

        client.wait_for_workers(workers)
        # every worker imports the package and the generator before the clock, as here
        client.run(lambda: bool(__import__("tunnelsid.model.streaming") and _chunk(0, 1, 0)))
        ds = generated(n)
        t0 = time.perf_counter()
        ts.fit(ds, "CZ", factors=FACTORS, max_order=4, scheduler=client, noise_sigma=SIGMA)
        return {"wall_s": time.perf_counter() - t0, "workers": workers}


def case_support(cells: int, points: int) -> dict:
    from tunnelsid.database import write_database
    from tunnelsid.model import Model
    from tunnelsid.terms import parse_terms

    rng = np.random.default_rng(3)
    pts = {
        "alpha": rng.uniform(-4, 20, points),
        "beta": rng.uniform(-10, 10, points),
        "mach": rng.uniform(0.2, 0.8, points),
    }
    # support shaped like a tunnel envelope: beta range shrinks at high alpha
    keep = np.abs(pts["beta"]) <= 10 - 0.3 * np.clip(pts["alpha"], 0, None)
    support = {k: v[keep] for k, v in pts.items()}
    terms = parse_terms(["1", "alpha", "beta", "mach"])
    model = Model(
        "CL",
        terms,
        np.array([0.1, 0.08, 0.0, 0.05]),
        np.eye(4) * 1e-8,
        1000,
        0.01,
        1e-4,
        0.99,
        0.99,
        0.01,
        ranges={"alpha": [-4, 20], "beta": [-10, 10], "mach": [0.2, 0.8]},
    )
    side = round(cells ** (1 / 3))
    grid = {
        "grid": {
            "alpha": {"start": -6, "stop": 22, "num": side},
            "beta": {"start": -12, "stop": 12, "num": side},
            "mach": {"start": 0.1, "stop": 0.9, "num": side},
        }
    }
    import tempfile

    import pandas as pd

    base = _rss_mib()
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        write_database(
            [model], grid, os.path.join(tmp, "db.nc"), support=pd.DataFrame(support), level=None
        )
    return {
        "wall_s": time.perf_counter() - t0,
        "cells": side**3,
        "support_points": int(keep.sum()),
        "peak_above_start_mib": _rss_mib() - base,
    }


CASES = {
    "fit": case_fit,
    "baseline": case_baseline,
    "cluster": case_cluster,
    "support": case_support,
}


def _load() -> str:
    return "load average " + " ".join(f"{x:.1f}" for x in os.getloadavg())


def run_case(name: str, *args) -> dict:
    """One case in a fresh interpreter (clean peak memory)."""
    cmd = [sys.executable, __file__, "--case", name, *map(str, args)]
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
    out = subprocess.run(cmd, check=True, capture_output=True, text=True, env=env)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--n", type=float, nargs="+", default=[1e6, 1e7])
    p.add_argument("--huge", action="store_true", help="also N = 1e8 (about 20 min here)")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument(
        "--repeat",
        type=int,
        default=1,
        help="runs of the fit and the baseline, interleaved;"
        " the best of each is compared (load only ever adds time)",
    )
    p.add_argument("--cluster-n", type=float, default=4e6, help="rows for the worker scaling")
    p.add_argument("--skip-cluster", action="store_true")
    p.add_argument("--support-cells", type=float, default=1e7)
    p.add_argument("--support-points", type=float, default=1e5)
    p.add_argument("--case", nargs="+", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.case:
        name, *rest = args.case
        fn = CASES[name]
        vals = [int(float(v)) if v.replace(".", "").replace("e", "").isdigit() else v for v in rest]
        print(json.dumps(fn(*vals)))
        return
    cores = os.cpu_count()
    print(f"cores {cores}, {_load()} (on a shared machine timings are noisy)")
    sizes = [int(n) for n in args.n] + ([int(1e8)] if args.huge else [])
    for n in sizes:
        fits, bases = [], []
        for _ in range(args.repeat):  # interleaved: a change of load hits both alike
            fits.append(run_case("fit", n))
            bases.append(run_case("baseline", n))
        fit = min(fits, key=lambda r: r["wall_s"])
        base = min(bases, key=lambda r: r["wall_s"])
        print(
            f"N = {n:.0e}: streamed fit {fit['wall_s']:.1f} s ({fit['passes']} passes,"
            f" {fit['terms']} terms), peak +{max(r['peak_above_start_mib'] for r in fits):.0f}"
            f" MiB; candidates + one Gram product {base['wall_s']:.1f} s"
            f" (of which generating the chunks {base['generate_s']:.1f} s),"
            f" peak +{max(r['peak_above_start_mib'] for r in bases):.0f} MiB"
        )
        if args.repeat > 1:
            print(
                f"  best of {args.repeat}, interleaved: fit "
                + " ".join(f"{r['wall_s']:.1f}" for r in fits)
                + " s; baseline "
                + " ".join(f"{r['wall_s']:.1f}" for r in bases)
                + " s"
            )
        ratio = fit["wall_s"] / base["wall_s"]
        cpu = min(r["cpu_s"] for r in fits) / min(r["cpu_s"] for r in bases)
        print(
            f"RATIO time fit / (candidates + Gram) = {ratio:.2f} (target <= 2; CPU time"
            f" {fit['cpu_s']:.1f} s / {base['cpu_s']:.1f} s, best CPU ratio {cpu:.2f});"
            f" {_load()}"
        )
    if not args.skip_cluster:
        n = int(args.cluster_n)
        one = run_case("cluster", n, 1)
        many = run_case("cluster", n, args.workers)
        print(
            f"N = {n:.0e} on a LocalCluster: 1 worker {one['wall_s']:.1f} s,"
            f" {args.workers} workers {many['wall_s']:.1f} s"
        )
        print(
            f"RATIO speed-up {args.workers} workers / 1 = {one['wall_s'] / many['wall_s']:.2f}"
            f" (target >= 1.6 with {args.workers} free cores; this machine has {cores});"
            f" {_load()}"
        )
    sup = run_case("support", int(args.support_cells), int(args.support_points))
    print(
        f"support test: {sup['cells']:.2e} cells, {sup['support_points']} points (3 inputs):"
        f" {sup['wall_s']:.1f} s, peak +{sup['peak_above_start_mib']:.0f} MiB (target < 1024)"
    )


if __name__ == "__main__":
    main()
