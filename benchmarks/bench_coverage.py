"""Coverage of the printed bounds: how often the 95 % bounds hold a known truth.

Seeded trials over several truths, each trial an independent table over alpha -4..20,
beta -10..10, de -10..10 (a Latin hypercube of 60 settings; ``--replicates`` adds 6 centre
points and 6 repeats of Latin-hypercube settings, the pure error) fitted by MOF (max order
3), then ``--points`` random points of the fitted box: the fraction of the confidence bounds
(of the mean) holding the truth and of the prediction bounds holding a new measurement
(truth plus noise). The truths:

- ``poly``: a cubic the candidates hold (the model's form is right);
- ``stall``: the smooth-stall CL and Cm (``tunnelsid.rig.stall``), a logistic break;
- ``tanh``: 0.5 tanh((alpha - 8) / 4) + 0.01 de, a smooth saturation;
- ``absbeta``: 0.08 alpha + 0.004 |beta|, a kink at beta = 0;
- ``f16``: the F-16 tables' Cm (linear between breakpoints, ``tunnelsid.rig.f16``).

The points of one trial share its fit, so the binomial standard error sqrt(0.95 0.05 / n)
over the n = trials x points counts understates the spread; the one over the trials
(``se``, printed) is the conservative one. Wall time: about 1 s per 10 trials and truth.

Measured (200 trials x 20 points, seed 1; CI and PI in %, with and without replicates):
poly 97.7 / 94.9 and 95.7 / 94.9, stall CL 96.0 / 95.8 and 46.9 / 98.9, stall Cm 92.5 /
92.9 and 68.7 / 95.1, tanh 97.4 / 97.4 and 39.2 / 99.9, |beta| 98.6 / 97.3 and 34.3 / 96.6,
F-16 Cm 93.2 / 93.4 and 38.0 / 95.1. Without replicates the bounds of the mean assume the
model's form (``confidence_honest`` false); where the form fails in one region (the stall's
and the F-16's Cm) the leave-one-out model error understates the bias at new points.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pandas as pd

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import tunnelsid as ts  # noqa: E402

RANGES = {"alpha": (-4.0, 20.0), "beta": (-10.0, 10.0), "de": (-10.0, 10.0)}
SIGMA = 0.002


def _stall(name: str) -> Callable[[pd.DataFrame], np.ndarray]:
    from tunnelsid.rig.stall import smooth_stall

    return lambda df: smooth_stall({k: df[k].to_numpy(dtype=float) for k in RANGES})[name]


def _f16(df: pd.DataFrame) -> np.ndarray:
    from tunnelsid.rig import f16

    return f16.coefficients(df.alpha.to_numpy(), df.beta.to_numpy(), df.de.to_numpy())["Cm"]


TRUTHS: dict[str, Callable[[pd.DataFrame], np.ndarray]] = {
    "poly": lambda df: (
        0.1 + 0.08 * df.alpha - 0.0006 * df.beta**2 + 0.012 * df.de - 2e-5 * df.alpha**3
    ).to_numpy(),
    "stall CL": _stall("CL"),
    "stall Cm": _stall("Cm"),
    "tanh": lambda df: (0.5 * np.tanh((df.alpha - 8.0) / 4.0) + 0.01 * df.de).to_numpy(),
    "absbeta": lambda df: (0.08 * df.alpha + 0.004 * np.abs(df.beta)).to_numpy(),
    "f16 Cm": _f16,
}


def table(rng: np.random.Generator, replicates: bool, n: int = 60, repeats: int = 6):
    """n Latin-hypercube settings (plus centre points and repeats with ``replicates``)."""
    u = (rng.permuted(np.tile(np.arange(n), (3, 1)), axis=1).T + rng.uniform(size=(n, 3))) / n
    df = pd.DataFrame(
        {k: lo + (hi - lo) * u[:, i] for i, (k, (lo, hi)) in enumerate(RANGES.items())}
    )
    if not replicates:
        return df
    centre = pd.DataFrame({k: [0.5 * (lo + hi)] * repeats for k, (lo, hi) in RANGES.items()})
    again = df.iloc[rng.choice(n, repeats, replace=False)]
    return pd.concat([df, centre, again], ignore_index=True)


def trials(truth, replicates: bool, n_trials: int, n_points: int, seed: int) -> dict[str, float]:
    """Coverage of the 95 % confidence and prediction bounds over the trials."""
    rng = np.random.default_rng(seed)
    inside = {"confidence": [], "prediction": []}
    for _ in range(n_trials):
        df = table(rng, replicates)
        df["y"] = truth(df) + rng.normal(0.0, SIGMA, len(df))
        model = ts.fit(df, "y", factors=list(RANGES), max_order=3)
        at = pd.DataFrame({k: rng.uniform(df[k].min(), df[k].max(), n_points) for k in RANGES})
        true = truth(at)
        new = true + rng.normal(0.0, SIGMA, n_points)
        for kind, value in (("confidence", true), ("prediction", new)):
            lo, hi = model.interval(at, 0.95, kind)
            inside[kind].append(np.mean((lo <= value) & (value <= hi)))
    out = {}
    for kind, per_trial in inside.items():
        v = np.asarray(per_trial)
        out[kind] = float(v.mean())
        out[f"{kind} se"] = float(v.std(ddof=1) / np.sqrt(v.size))
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--trials", type=int, default=100)
    ap.add_argument("--points", type=int, default=20, help="random points per trial")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--truth", action="append", choices=list(TRUTHS), help="default: all")
    ap.add_argument(
        "--replicates", choices=("yes", "no", "both"), default="both", help="pure error or not"
    )
    args = ap.parse_args()
    reps = {"yes": [True], "no": [False], "both": [True, False]}[args.replicates]
    rows = []
    t0 = time.perf_counter()
    for name in args.truth or list(TRUTHS):
        for r in reps:
            c = trials(TRUTHS[name], r, args.trials, args.points, args.seed)
            rows.append(
                {
                    "truth": name,
                    "replicates": "yes" if r else "no",
                    "CI 95": c["confidence"],
                    "CI se": c["confidence se"],
                    "PI 95": c["prediction"],
                    "PI se": c["prediction se"],
                }
            )
    print(
        f"bench_coverage: {args.trials} trials x {args.points} points, seed {args.seed},"
        f" noise sigma {SIGMA}; {time.perf_counter() - t0:.0f} s"
    )
    with pd.option_context("display.width", 200, "display.float_format", "{:.3f}".format):
        print(pd.DataFrame(rows).to_string(index=False))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
