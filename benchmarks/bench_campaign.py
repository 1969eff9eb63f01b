"""Campaign benchmarks, on the in-process simulated tunnel (virtual clock, fast servos):

1. per-point overhead of the durable runner (journal transactions with synchronous=FULL,
   raw samples written atomically, reduction, points table) over a bare loop doing the same
   rig work (set, wait, acquire) and nothing else: ratio and milliseconds per point;
2. reduction throughput: ``reduce_points`` (nonlinear calibration iteration, tares, axes,
   per-sample statistics) against a bare linear inversion of the same bridges with numpy;
3. journal state changes per second (each one a committed, fsynced transaction).

    python benchmarks/bench_campaign.py [--points 40]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests"))  # the fast simulated rig the tests use

from conftest import SIM_RIG as SIM  # noqa: E402
from conftest import fast_rig_text  # noqa: E402

from tunnelsid.campaign import Journal, run_campaign  # noqa: E402
from tunnelsid.reduce import BRIDGES, Calibration, ReductionConfig, reduce_points  # noqa: E402
from tunnelsid.rig import load_rig_file, open_rig  # noqa: E402


def matrix(n: int) -> pd.DataFrame:
    rng = np.random.default_rng(1)
    return pd.DataFrame(
        {
            "alpha": rng.uniform(-4, 16, n).round(2),
            "beta": rng.uniform(-6, 6, n).round(2),
            "run_order": np.arange(1, n + 1),
        }
    )


def bench_runner(n: int, tmp: Path) -> None:
    rig_file = tmp / "fast.toml"
    rig_file.write_text(fast_rig_text(), encoding="utf-8")
    m = matrix(n)
    m.to_csv(tmp / "m.csv", index=False)
    campaign = tmp / "c.toml"
    campaign.write_text(
        f'[campaign]\nrig = "{rig_file}"\n[design]\nmatrix = "m.csv"\n[conditions]\nqbar = 800.0\n'
        "[acquisition]\nsamples = 100\nrate = 500.0\n[tares]\nmode = 'off'\n",
        encoding="utf-8",
    )
    # bare: the same rig work (the rig's own settle rule, as the campaign gives no settle
    # keys), nothing recorded (zeros at start and end as the runner does)
    rig = open_rig(rig_file)
    t0 = time.perf_counter()
    for sp in [{"alpha": 0.0, "beta": 0.0, "qbar": 0.0}]:
        rig.set(sp).wait(timeout=60)
        rig.acquire(0.2, 500.0)
    for _, row in m.iterrows():
        rig.set({"qbar": 800.0, "alpha": row.alpha, "beta": row.beta}).wait(timeout=60)
        rig.acquire(0.2, 500.0)
    rig.set({"alpha": 0.0, "beta": 0.0, "qbar": 0.0}).wait(timeout=60)
    rig.acquire(0.2, 500.0)
    bare = time.perf_counter() - t0
    rig.close()
    t0 = time.perf_counter()
    run_campaign(campaign, tmp / "out", progress=False)
    total = time.perf_counter() - t0
    with Journal(tmp / "out" / "journal.sqlite") as j:
        t = j.db.execute("SELECT MIN(t_commanded), MAX(t_reduced), COUNT(*) FROM steps").fetchone()
    ours, steps = t[1] - t[0], t[2]
    print(
        f"runner vs bare rig loop, {n} points ({steps} steps): {ours:.2f} s vs {bare:.2f} s,"
        f" ratio {ours / bare:.2f}; durable overhead {1e3 * (ours - bare) / steps:.0f} ms per"
        f" step (journal, raw file, reduction); start-up and final tables {total - ours:.2f} s"
    )


def bench_reduction(n_points: int = 400, n_samples: int = 100) -> None:
    cfg_rig = load_rig_file(SIM)
    cal = Calibration.from_mapping(cfg_rig.balance)
    rng = np.random.default_rng(2)
    F = cal.capacity * rng.uniform(-0.5, 0.5, (n_points, n_samples, 6))
    R = cal.bridges(F)
    raw = {b: (("point", "sample"), R[..., j]) for j, b in enumerate(BRIDGES)}
    import xarray as xr

    ds = xr.Dataset(raw)
    ds["alpha"] = (("point", "sample"), rng.uniform(-4, 20, (n_points, n_samples)))
    ds["beta"] = (("point", "sample"), np.zeros((n_points, n_samples)))
    ds["qbar"] = (("point", "sample"), np.full((n_points, n_samples), 1200.0))
    m = cfg_rig.model
    cfg = ReductionConfig(calibration=cal, S=m["S"], c=m["c"], b=m["b"], mrc=m["mrc"], zeros=False)
    cfg = ReductionConfig(**{**cfg.__dict__, "tares": "off"})
    t0 = time.perf_counter()
    reduce_points(ds, cfg)
    ours = time.perf_counter() - t0
    t0 = time.perf_counter()
    C1inv = np.linalg.inv(cal.C1)
    loads = R @ C1inv.T
    loads.mean(axis=1), loads.std(axis=1)
    bare = time.perf_counter() - t0
    print(
        f"reduce_points, {n_points} points x {n_samples} samples: {ours * 1e3:.0f} ms"
        f" ({n_points / ours:.0f} points/s); bare linear inversion {bare * 1e3:.1f} ms,"
        f" ratio {ours / bare:.1f} (the chain adds the C2 iteration, axes, 12 coefficients)"
    )


def bench_journal(tmp: Path, n: int = 200) -> None:
    with Journal(tmp / "j.sqlite", create=True) as j:
        j.add_steps([{"kind": "data", "setpoints": {"alpha": 0.0}} for _ in range(n)])
        t0 = time.perf_counter()
        for i in range(n):
            j.commanded(i, 0)
        dt = time.perf_counter() - t0
    print(f"journal: {n / dt:.0f} committed state changes per second (synchronous=FULL)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=40)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        bench_runner(args.points, Path(tmp))
        bench_reduction()
        bench_journal(Path(tmp))


if __name__ == "__main__":
    main()
