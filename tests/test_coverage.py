"""The printed bounds hold a known truth as often as they claim, at random points inside
the fitted range, on truths outside the candidate polynomials.

Each trial is an independent table (a Latin hypercube over alpha, beta, de with centre and
repeated points for the pure error) fitted by MOF, and one random point of the fitted box;
the count of trials whose bound holds it must lie in the Binomial(trials, level) band
(0.1 % each side) that an honest bound gives.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from scipy import stats

import tunnelsid as ts

RANGES = {"alpha": (-4.0, 20.0), "beta": (-10.0, 10.0), "de": (-10.0, 10.0)}
SIGMA = 0.002


def stall_lift(df: pd.DataFrame) -> np.ndarray:
    """The smooth-stall truth's CL (tunnelsid.rig.stall): no polynomial of order 3."""
    from tunnelsid.rig.stall import smooth_stall

    return smooth_stall({k: df[k].to_numpy(dtype=float) for k in RANGES})["CL"]


def lhs_table(rng: np.random.Generator, n: int = 60, repeats: int = 6) -> pd.DataFrame:
    """n Latin-hypercube settings, ``repeats`` centre points and ``repeats`` repeated ones."""
    u = (rng.permuted(np.tile(np.arange(n), (3, 1)), axis=1).T + rng.uniform(size=(n, 3))) / n
    df = pd.DataFrame(
        {k: lo + (hi - lo) * u[:, i] for i, (k, (lo, hi)) in enumerate(RANGES.items())}
    )
    centre = pd.DataFrame({k: [0.5 * (lo + hi)] * repeats for k, (lo, hi) in RANGES.items()})
    again = df.iloc[rng.choice(n, repeats, replace=False)]
    return pd.concat([df, centre, again], ignore_index=True)


def band(n: int, level: float, tail: float = 0.001) -> tuple[int, int]:
    return int(stats.binom.ppf(tail, n, level)), int(stats.binom.isf(tail, n, level))


def random_point(rng: np.random.Generator, df: pd.DataFrame) -> pd.DataFrame:
    return pd.DataFrame({k: [rng.uniform(df[k].min(), df[k].max())] for k in RANGES})


def test_confidence_bounds_hold_a_truth_the_candidates_miss_with_the_model_error():
    # A cubic cannot follow the stall: the replicates' lack of fit shows it, and the
    # leave-one-out errors beyond the pure error (model.info["model_error"]) measure it.
    # Bounds of the mean without that term held the truth about one time in two.
    trials = 120
    rng = np.random.default_rng(7)
    held = {"confidence": 0, "prediction": 0}
    for _ in range(trials):
        df = lhs_table(rng)
        df["CL"] = stall_lift(df) + rng.normal(0.0, SIGMA, len(df))
        model = ts.fit(df, "CL", factors=list(RANGES), max_order=3)
        assert model.info["model_error"]["confidence_honest"]
        at = random_point(rng, df)
        truth = stall_lift(at)
        new = truth + rng.normal(0.0, SIGMA, 1)
        for kind, value in (("confidence", truth), ("prediction", new)):
            lo, hi = model.interval(at, 0.95, kind)
            held[kind] += int(lo[0] <= value[0] <= hi[0])
    low, high = band(trials, 0.95)
    assert all(low <= c <= high for c in held.values()), (held, (low, high))


def test_without_replicates_the_confidence_bounds_say_they_assume_the_models_form():
    rng = np.random.default_rng(3)
    df = lhs_table(rng, repeats=0)
    df["CL"] = stall_lift(df) + rng.normal(0.0, SIGMA, len(df))
    model = ts.fit(df, "CL", factors=list(RANGES), max_order=3)
    me = model.to_json()["info"]["model_error"]
    assert me["confidence_honest"] is False and me["source"] == "residual (no replicates)"
    assert "hold the truth only where the model's form is right" in model.summary()


def test_a_right_model_adds_no_model_error_beyond_sampling():
    # the leave-one-out excess of a right model is sampling error: its rms is a small
    # fraction of the noise (here under a third of sigma in every one of 20 tables)
    rng = np.random.default_rng(5)
    for _ in range(20):
        df = lhs_table(rng, repeats=0)
        df["CL"] = 0.1 + 0.08 * df.alpha - 0.0006 * df.beta**2 + rng.normal(0, SIGMA, len(df))
        model = ts.fit(df, "CL", terms=["1", "alpha", "beta^2"])
        assert np.sqrt(model.info["model_error"]["prediction_variance"]) < SIGMA / 3


def test_the_database_and_the_confirmation_points_use_the_models_own_bound_rule():
    # a stall table with replicates: the prediction bounds rest on the pure error (df_pe
    # dof), x' Cov x on the residual (N - p) and tau^2 on its own dof; the database cells
    # and the confirmation points get exactly Model.interval's bounds
    from tunnelsid.database import build_database
    from tunnelsid.model.confirmation import confirmation_errors

    rng = np.random.default_rng(21)
    df = lhs_table(rng)
    df["CL"] = stall_lift(df) + rng.normal(0.0, SIGMA, len(df))
    model = ts.fit(df, "CL", factors=list(RANGES), max_order=3)
    rule = model.bound_rule("prediction")
    assert model.lack_of_fit["p"] < 0.05 and rule.dof == model.lack_of_fit["df_pe"]
    assert rule.cov_dof == model.dof and rule.tau2 > 0 and np.isfinite(rule.tau2_dof)
    grid = {"grid": {k: {"values": [lo, 0.5 * (lo + hi), hi]} for k, (lo, hi) in RANGES.items()}}
    db = build_database([model], grid)
    cells = db[list(RANGES)].to_dataframe().reset_index()[list(RANGES)]
    lo, hi = model.interval(cells, 0.95, "prediction")
    np.testing.assert_allclose(db["CL_lower"].values.ravel(), lo, rtol=1e-12)
    np.testing.assert_allclose(db["CL_upper"].values.ravel(), hi, rtol=1e-12)
    at = random_point(rng, df).assign(CL=0.5)
    e = confirmation_errors(model, at)
    lo1, hi1 = model.interval(at, 0.95, "prediction")
    assert e.lower[0] == pytest.approx(lo1[0], rel=1e-12)
    assert e.upper[0] == pytest.approx(hi1[0], rel=1e-12)
