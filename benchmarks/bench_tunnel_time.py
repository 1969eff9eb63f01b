"""Tunnel time and accuracy: OFAT polars against the sequential database strategy.

On the simulated tunnel with a smooth-stall truth (``tunnelsid.rig.stall:smooth_stall``,
stall near alpha 14 deg, python truth kind), over alpha -4..20, beta -10..10, de -10..10:

- OFAT: alpha polars at 1 deg over a 5 x 5 beta/de grid (625 points; each polar swept in
  the direction opposite to the last, the fastest OFAT), the database their multilinear
  interpolation (``tunnelsid.tables.lookup``, the one gridded lookup) at the commanded settings;
- the sequential strategy: ``designs/database.toml`` as shipped (Sobol start with
  confirmation points, rounds of augmentation chosen by the live models until the
  confirmation target is met or the budget is spent); the database the best model of the
  final round's family (leave-one-out error).

Printed for CL, CD and Cm: rms error against the truth at random points of the region,
the coverage of the 95 % prediction intervals of new measurements (a third campaign of
``--measured-points`` random points taken in the same tunnel after the others, so each
carries the tunnel's own errors as any new point does: noise, drift, the zeros and the
balance's systematic errors) with the Binomial 99 % band an honest bound gives for that
count, the coverage of the 95 % confidence intervals of the truth itself (which the
tunnel's systematic error, a bias the model rightly reproduces, keeps below 95 %), the
points used (confirmation points included) and the tunnel time, with ratios to OFAT.
Targets (issue 12): points <= 1/3, error <= OFAT's for all three, prediction coverage
90-99 %, tunnel time <= 0.5 x OFAT's.

A new measurement is not the truth plus white noise of the campaign's scatter against the
truth (as this benchmark once counted): that scatter holds the tunnel's systematic error
(for Cm a part linear in alpha of about half the noise), which a new point carries too and
the model reproduces; counting it as noise of the new point double-counted it (Cm 89.4 %).
Measured new points are what a user meets; here they come from a second campaign, a new
occasion in the same tunnel. Their error against the truth is larger than at the fitted
points (Cm sd 6.6e-5 against 4.9e-5 in one run): not the travel between points or where
they lie, but the offsets each wind-off zero gives its block of 20 points (the sd of the
block means about the alpha trend, 4.8e-5 against 2.5e-5 in the sequential campaign), a
between-occasion error that one campaign's 9 blocks estimate poorly, while the bounds' t
takes the N - p dof of independent residuals. So the prediction bounds hold fewer of them
(Cm 87 %, CL 94 %, CD 98 % of 200; the confidence bounds hold the truth
at 93, 98 and 97 % of 2000 random points). The confirmation points, taken between the fitted ones,
show the same excess (Cm rms 7.1e-5 against the 5.8e-5 the bounds claim, 90 % inside), but
20 points cannot make it significant.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
import tomllib
from pathlib import Path

import numpy as np
import pandas as pd
from scipy import stats

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests"))  # the fast simulated rig the tests use

from conftest import SIM_RIG, fast_rig_text  # noqa: E402

from tunnelsid import data as tsdata  # noqa: E402
from tunnelsid.campaign import Journal, run_campaign  # noqa: E402
from tunnelsid.campaign.config import campaign_from_dict  # noqa: E402
from tunnelsid.campaign.sequential import best_of, fit_family  # noqa: E402
from tunnelsid.campaign.timing import measured_occupancy, predict_occupancy  # noqa: E402
from tunnelsid.rig import load_rig_file  # noqa: E402
from tunnelsid.rig.stall import smooth_stall  # noqa: E402
from tunnelsid.tables import lookup  # noqa: E402

RESPONSES = ("CL", "CD", "Cm")
FACTORS = ("alpha", "beta", "de")
RANGES = {"alpha": (-4.0, 20.0), "beta": (-10.0, 10.0), "de": (-10.0, 10.0)}
TRUTH = '[truth]\nkind = "python"\nfunction = "tunnelsid.rig.stall:smooth_stall"\n'


def rig_text(real_rates: bool) -> str:
    text = SIM_RIG.read_text(encoding="utf-8") if real_rates else fast_rig_text()
    text = text.replace("speed = 20.0", "speed = 0.0")
    head, _, tail = text.partition("[truth]\n")
    rest = tail.split("\n", 1)[1] if "\n" in tail else ""  # drop the f16 kind line
    return head + TRUTH + rest


def truth(points: pd.DataFrame) -> dict[str, np.ndarray]:
    t = smooth_stall({f: points[f].to_numpy(dtype=float) for f in FACTORS})
    return {r: np.asarray(t[r], dtype=float) for r in RESPONSES}


def ofat_matrix() -> pd.DataFrame:
    """Alpha polars at 1 deg over a 5 x 5 beta/de grid; alternate polars sweep down."""
    alphas = np.arange(-4.0, 20.0 + 1e-9, 1.0)
    rows = []
    k = 0
    for de in np.linspace(-10, 10, 5):
        for beta in np.linspace(-10, 10, 5):
            sweep = alphas if k % 2 == 0 else alphas[::-1]
            rows += [{"alpha": a, "beta": beta, "de": de} for a in sweep]
            k += 1
    m = pd.DataFrame(rows)
    m["run_order"] = np.arange(1, len(m) + 1)
    return m


def base_campaign(rig: Path, name: str) -> dict:
    raw = tomllib.loads((REPO / "designs" / "database.toml").read_text(encoding="utf-8"))
    raw["campaign"] = {"name": name, "rig": str(rig)}
    return raw


def _run(cfg, folder: Path) -> dict:
    """Run the campaign into ``folder``, resuming it where a killed benchmark left it."""
    resume = (folder / Journal.FILE).exists()
    return run_campaign(cfg, folder, resume=resume, progress=False).to_json()


def run_matrix(tmp: Path, rig: Path, matrix: pd.DataFrame, name: str, stem: str):
    """``matrix`` run as a plain campaign (no confirmation points, live page or stop rule)
    into ``tmp/stem``: (its point table, the folder, the campaign config)."""
    matrix.to_csv(tmp / f"{stem}.csv", index=False)
    raw = base_campaign(rig, name)
    raw["design"] = {"matrix": str(tmp / f"{stem}.csv")}
    for key in ("confirmation", "live", "stop"):
        raw.pop(key, None)
    cfg = campaign_from_dict(raw, tmp / f"{stem}.toml", repr(raw))
    _run(cfg, tmp / stem)
    return tsdata.to_frame(tsdata.load(tmp / stem)), tmp / stem, cfg


def run_ofat(tmp: Path, rig: Path):
    return run_matrix(tmp, rig, ofat_matrix(), "OFAT polars", "ofat")


def run_measured(tmp: Path, rig: Path, points: pd.DataFrame) -> pd.DataFrame:
    """New measurements: ``points`` taken as a plain campaign in the same tunnel."""
    matrix = points.copy()
    matrix["run_order"] = np.arange(1, len(matrix) + 1)
    return run_matrix(tmp, rig, matrix, "new measurements", "measured")[0]


def run_sequential(tmp: Path, rig: Path):
    raw = base_campaign(rig, "sequential")
    cfg = campaign_from_dict(raw, tmp / "sequential.toml", repr(raw))
    result = _run(cfg, tmp / "seq")
    return tsdata.to_frame(tsdata.load(tmp / "seq")), tmp / "seq", result, cfg


def ofat_predict(frame: pd.DataFrame, response: str, at: pd.DataFrame) -> np.ndarray:
    """Multilinear interpolation of the polars on the commanded grid."""
    keys = [f"{f}_set" if f"{f}_set" in frame else f for f in FACTORS]
    grid = frame.groupby(keys)[response].mean()
    axes = [np.unique(np.round(frame[k].to_numpy(dtype=float), 9)) for k in keys]
    table = grid.to_numpy().reshape([len(a) for a in axes])
    return lookup(axes, table, [at[f].to_numpy(dtype=float) for f in FACTORS])


def tunnel_time(folder: Path, rig_real, cfg) -> dict:
    with Journal(folder / Journal.FILE) as j:
        steps = [s for s in j.steps() if s.state == "reduced"]
    measured = measured_occupancy(steps)
    pred = predict_occupancy(steps, rig_real, cfg.acquisition, zero_samples=cfg.zeros.samples)
    return {"measured_s": measured["span_s"], "predicted_real_rates_s": pred["span_s"]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--real-rates", action="store_true", help="run on rigs/sim.toml's rates")
    ap.add_argument("--test-points", type=int, default=2000)
    ap.add_argument(
        "--measured-points", type=int, default=200, help="new measurements for the PI coverage"
    )
    ap.add_argument("--out", default=None, help="keep the campaign folders here")
    args = ap.parse_args()
    tmp = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="bench_tunnel_"))
    tmp.mkdir(parents=True, exist_ok=True)
    rig = tmp / "rig.toml"
    rig.write_text(rig_text(args.real_rates), encoding="utf-8")
    rig_real = load_rig_file(SIM_RIG)

    rng = np.random.default_rng(2024)
    test = pd.DataFrame(
        {f: rng.uniform(*RANGES[f], args.test_points) for f in FACTORS}, columns=list(FACTORS)
    )
    true = truth(test)

    t0 = time.perf_counter()
    ofat, ofat_dir, ofat_cfg = run_ofat(tmp, rig)
    t_ofat = time.perf_counter() - t0
    t0 = time.perf_counter()
    seq, seq_dir, seq_json, seq_cfg = run_sequential(tmp, rig)
    t_seq = time.perf_counter() - t0
    n_meas = args.measured_points
    where = pd.DataFrame({f: rng.uniform(*RANGES[f], n_meas) for f in FACTORS})
    measured = run_measured(tmp, rig, where)
    band = [int(stats.binom.ppf(q, len(measured), 0.95)) for q in (0.005, 0.995)]

    fit_rows, held = tsdata.split_confirmation(seq)
    live = {"max_order": seq_cfg.live.max_order, "splines": seq_cfg.live.splines}
    true_fitted = truth(fit_rows)
    rows = []
    for r in RESPONSES:
        tunnel_error = fit_rows[r].to_numpy(dtype=float) - true_fitted[r]
        offset, scatter = float(tunnel_error.mean()), float(tunnel_error.std(ddof=1))
        fam = fit_family(
            fit_rows, r, list(FACTORS), max_order=live["max_order"], splines=live["splines"]
        )
        name = best_of(fam)
        m = fam[name]
        err_seq = m.predict(test) - true[r]
        err_ofat = ofat_predict(ofat, r, test) - true[r]
        lo, hi = m.interval(measured, 0.95, "prediction")
        new_measurement = measured[r].to_numpy(dtype=float)
        clo, chi = m.interval(test, 0.95, "confidence")
        rows.append(
            {
                "response": r,
                "model": f"{name} ({len(m.terms)} terms)",
                "rms OFAT": np.sqrt(np.mean(err_ofat**2)),
                "rms sequential": np.sqrt(np.mean(err_seq**2)),
                "PI coverage (measured)": np.mean(
                    (new_measurement >= lo) & (new_measurement <= hi)
                ),
                "CI coverage of truth": np.mean((true[r] >= clo) & (true[r] <= chi)),
                "noise sigma (replicates)": m.noise_sigma,
                "tunnel error (offset, scatter)": f"{offset:.1e}, {scatter:.1e}",
            }
        )
    table = pd.DataFrame(rows)
    table["error ratio"] = table["rms sequential"] / table["rms OFAT"]
    occ_ofat = tunnel_time(ofat_dir, rig_real, ofat_cfg)
    occ_seq = tunnel_time(seq_dir, rig_real, seq_cfg)
    key = "measured_s" if args.real_rates else "predicted_real_rates_s"
    n_ofat, n_seq = len(ofat), len(seq)
    print(f"bench_tunnel_time: smooth-stall truth, {args.test_points} random test points")
    print(
        f"  rig: {'rigs/sim.toml rates' if args.real_rates else 'fast servos (tests)'},"
        f" virtual clock; wall {t_ofat:.0f} s (OFAT) and {t_seq:.0f} s (sequential)"
    )
    print(f"  sequential: {seq_json['status']}; rounds:")
    for rd in seq_json.get("strategy", []):
        parts = ", ".join(
            f"{r} conf rms {v['confirmation_rms']:.2g}" if v.get("confirmation_rms") else r
            for r, v in rd["responses"].items()
        )
        print(f"    {rd['n_points']} points: {parts}")
    with pd.option_context("display.width", 200, "display.float_format", "{:.3g}".format):
        print(table.to_string(index=False))
    print(
        f"  PI coverage: {len(measured)} new measurements; an honest 95 % bound holds"
        f" {band[0]}-{band[1]} of them (Binomial, 99 %)"
    )
    print(
        f"  points: OFAT {n_ofat}, sequential {n_seq} ({held is not None and len(held) or 0}"
        f" confirmation) -> ratio {n_seq / n_ofat:.3f} (target <= 0.333)"
    )
    for label, occ in (("OFAT", occ_ofat), ("sequential", occ_seq)):
        print(
            f"  tunnel time {label}: measured on the run's rig {occ['measured_s']:.0f} s,"
            f" predicted for rigs/sim.toml {occ['predicted_real_rates_s']:.0f} s"
        )
    ratio = occ_seq[key] / occ_ofat[key]
    print(
        f"  tunnel time ratio ({'measured' if args.real_rates else 'predicted, real rates'})"
        f" {ratio:.3f} (target <= 0.5)"
    )
    ok = (
        n_seq <= n_ofat / 3
        and bool((table["error ratio"] <= 1.0).all())
        and bool(table["PI coverage (measured)"].between(0.90, 0.99).all())
        and ratio <= 0.5
    )
    print(f"  targets {'met' if ok else 'NOT met'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
