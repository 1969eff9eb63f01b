"""Bad points: named by externally studentised residuals with a Bonferroni bound, set aside
in the diagnosis's tests, never credited as an effect or a region; fit --exclude-outliers.

Tables are generated as in tests/test_replicates.py (measured factors, jittered replicates,
no ``_set`` columns); the spike is 12 noise sigmas, as a balance glitch gives.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from test_replicates import SIGMA, chi2_bounds, foreign_table, truth

import tunnelsid as ts
from tunnelsid.cli import main

FACTORS = ["alpha", "beta", "de"]
TERMS = "1,alpha,alpha^2,beta,de,alpha*beta"


def spiked(seed: int = 1, at_replicate: bool = False):
    df, nom = foreign_table(seed)
    # row of a replicated setting (the first 4 nominal settings repeat) or of a single one
    repeated = np.array(
        [any(np.all(nom[i] == nom[j]) for j in range(len(nom)) if j != i) for i in range(len(nom))]
    )
    row = int(np.flatnonzero(repeated if at_replicate else ~repeated)[3])
    df.loc[row, "CL"] += 12 * SIGMA
    return df, row


@pytest.mark.parametrize("at_replicate", [False, True])
def test_a_spike_is_named_and_no_effect_or_region_is_credited_for_it(at_replicate):
    df, row = spiked(at_replicate=at_replicate)
    model = ts.fit(df, response="CL", terms="1,alpha,alpha^2,beta,de,alpha*beta")
    d = ts.diagnose(df, model)
    out = d.to_json()
    assert [o["row"] for o in out["outliers"]] == [row]
    o = out["outliers"][0]
    assert o["point"] == int(df.point[row]) and o["p_value"] < d.level
    assert o["residual"] == pytest.approx(12 * SIGMA, abs=5 * SIGMA)
    assert not any(s["significant"] for s in out["suggestions"]), d.summary()
    assert out["worst"] == []
    # the noise comes from the replicates without the spike
    lo, hi = chi2_bounds(d.lack_of_fit["df_pe"])
    assert lo < d.noise_sigma < hi
    assert f"point {o['point']}" in d.statement and "set aside" in d.statement
    assert "outliers" in d.summary()


def test_a_region_is_not_named_for_one_point_but_for_a_local_misfit():
    from tunnelsid.diagnose.core import worst_regions

    df, row = spiked()
    model = ts.fit(df, response="CL", terms="1,alpha,alpha^2,beta,de,alpha*beta")
    e = df.CL.to_numpy() - model.predict(df)
    assert abs(e[row]) > 8 * SIGMA
    assert worst_regions(df, e, FACTORS, SIGMA, 0.01, sigma_df=14) == []
    local = e + np.where(df.alpha > 14, 4 * SIGMA, 0.0)  # a missed stall shape
    flagged = worst_regions(df, local, FACTORS, SIGMA, 0.01, sigma_df=14)
    assert flagged and flagged[0]["where"]["alpha"][0] >= 12


@pytest.mark.parametrize("seed", [2, 3, 4, 5])
def test_noise_only_tables_flag_nothing(seed):
    df, _ = foreign_table(seed)
    model = ts.fit(df, response="CL", terms="1,alpha,alpha^2,beta,de,alpha*beta")
    assert model.info["n_outliers"] == 0
    d = ts.diagnose(df, model)
    assert d.outliers == [] and d.worst == []
    assert d.at_noise_floor, d.summary()


def test_fit_exclude_outliers_refits_without_them_and_the_history_records_it(tmp_path, capsys):
    df, row = spiked()
    path = tmp_path / "points.csv"
    df.to_csv(path, index=False)
    code = main(
        [
            "fit",
            str(path),
            "--response",
            "CL",
            "--factors",
            ",".join(FACTORS),
            "--max-order",
            "2",
            "--exclude-outliers",
            "--json",
        ]
    )
    assert code == 0
    out = json.loads(capsys.readouterr().out)
    excluded = out["info"]["excluded_outliers"]
    assert [e["row"] for e in excluded] == [row] and excluded[0]["point"] == int(df.point[row])
    assert out["n_points"] == len(df) - 1
    assert out["history"][-1]["label"] == "all points"
    lo, hi = chi2_bounds(out["info"]["df_pure_error"])
    assert lo < out["noise_sigma"] < hi
    plain = ts.fit(df, response="CL", factors=FACTORS, max_order=2)
    assert plain.rms_fit > out["rms_fit"]


def test_the_report_marks_the_outliers(tmp_path):
    df, row = spiked()
    model = ts.fit(df, response="CL", terms="1,alpha,alpha^2,beta,de,alpha*beta")
    from tunnelsid.report import write_diagnosis

    path = write_diagnosis(ts.diagnose(df, model), tmp_path / "r.html")
    html = path.read_text(encoding="utf-8")
    assert "outlier (set aside)" in html and "Outliers (set aside in the tests" in html


def facility_table(seed: int, decimals: int | None = None):
    """foreign_table with what another facility's file holds: a NaN reading, two spikes
    of 15 sigma and a channel frozen for 5 points (4 repeats of the reading before).
    Returns the table and the rows that are wrong."""
    df, _ = foreign_table(seed)
    rng = np.random.default_rng(seed + 100)
    rows = rng.choice(np.arange(2, len(df) - 6), 3, replace=False)
    df.loc[rows[0], "CL"] = np.nan
    spikes = [r for r in range(len(df)) if r not in range(rows[1], rows[1] + 5)]
    spikes = rng.choice([r for r in spikes if r != rows[0]], 2, replace=False)
    df.loc[spikes, "CL"] += 15 * SIGMA * rng.choice([-1.0, 1.0], 2)
    stuck = [r for r in range(rows[1] + 1, rows[1] + 5) if r not in spikes and r != rows[0]]
    df.loc[stuck, "CL"] = df.loc[rows[1], "CL"]
    if decimals is not None:
        df["CL"] = df["CL"].round(decimals)
    return df, sorted({*map(int, spikes), *stuck})


def test_outliers_after_a_nan_row_are_named_by_the_datas_rows():
    # a NaN row left out by exclude_nonfinite shifts the fitted rows; the MOF fit names
    # (and fit --exclude-outliers sets aside) the data's own rows, not their neighbours
    df, row = spiked()
    df.loc[row - 5, "CL"] = np.nan
    model = ts.fit(df, "CL", factors=FACTORS, max_order=2, exclude_nonfinite=True)
    assert model.info["outlier_rows"] == [row]
    assert [o["row"] for o in model.info["outliers"]] == [row]
    clean = ts.fit(
        df, "CL", factors=FACTORS, max_order=2, exclude_nonfinite=True, exclude_outliers=True
    )
    assert [e["row"] for e in clean.info["excluded_outliers"]] == [row]


@pytest.mark.parametrize("fit", ["terms", "mof"])
def test_outliers_and_stuck_readings_after_confirmation_points_are_the_datas_rows(fit):
    # confirmation points ahead of the bad rows are held out of the fit: the fitted rows
    # shift, the rows named (in one fit, and set aside by exclude_outliers) must not
    df, wrong = facility_table(4, decimals=5)
    df["confirmation"] = 0
    df.loc[[0, 1], "confirmation"] = 1  # rows ahead of every bad row (they start at 2)
    how = {"terms": TERMS} if fit == "terms" else {"factors": FACTORS, "max_order": 2}
    model = ts.fit(df, "CL", exclude_nonfinite=True, **how)
    named = [*model.info["outlier_rows"], *(st["row"] for st in model.info["stuck_readings"])]
    assert named and set(named) <= set(wrong)
    assert model.confirmation["n"] == 2
    clean = ts.fit(df, "CL", exclude_nonfinite=True, exclude_outliers=True, **how)
    assert sorted(e["row"] for e in clean.info["excluded_outliers"]) == wrong


def test_a_frozen_channel_is_named_and_set_aside_with_the_spikes():
    df, wrong = facility_table(4, decimals=5)
    model = ts.fit(df, "CL", terms="1,alpha,alpha^2,beta,de,alpha*beta", exclude_nonfinite=True)
    frozen = [st["row"] for st in model.info["stuck_readings"]]
    assert frozen and set(frozen) <= set(wrong)
    assert "stuck readings" in model.summary()
    clean = ts.fit(
        df,
        "CL",
        terms="1,alpha,alpha^2,beta,de,alpha*beta",
        exclude_nonfinite=True,
        exclude_outliers=True,
    )
    assert sorted(e["row"] for e in clean.info["excluded_outliers"]) == wrong
    assert not clean.info["n_outliers"] and not clean.info["stuck_readings"]
    lo, hi = chi2_bounds(clean.dof)
    assert lo < clean.sigma < hi


def test_a_response_that_is_noise_at_the_tables_resolution_has_no_stuck_readings():
    # CY at beta = 0 written to 4 decimals: equal neighbours are what the rounding gives
    rng = np.random.default_rng(2)
    df = foreign_table(2)[0]
    df["CY"] = np.round(rng.normal(0.0, 1e-4, len(df)), 4)
    model = ts.fit(df, "CY", terms="1,alpha")
    assert model.info["stuck_readings"] == []


def test_prediction_and_confidence_bounds_hold_on_a_facilitys_table_with_bad_points():
    # 60 tables with a NaN, two spikes and a frozen channel, MOF fits with
    # exclude_nonfinite and exclude_outliers: at one random point of each, the counts
    # inside the 95 % and the 50 % bounds lie in their Binomial(60, level) bands (0.1 %
    # each side; the 50 % band catches bounds too wide). Set aside by shifted rows (the NaN
    # row) and in one round, the bad points kept widened the prediction bounds (60 of 60
    # inside) and biased the mean.
    from scipy import stats

    trials = 60
    rng = np.random.default_rng(9)
    held = {(kind, level): 0 for kind in ("prediction", "confidence") for level in (0.95, 0.5)}
    for seed in range(trials):
        df, _ = facility_table(seed)
        model = ts.fit(
            df,
            "CL",
            factors=FACTORS,
            max_order=2,
            exclude_nonfinite=True,
            exclude_outliers=True,
        )
        at = {"alpha": [rng.uniform(-4, 18)], "beta": [rng.uniform(-8, 8)]}
        at["de"] = [rng.uniform(-15, 15)]
        true = float(truth(at["alpha"][0], at["beta"][0], at["de"][0]))
        value = {"prediction": true + rng.normal(0.0, SIGMA), "confidence": true}
        for kind, level in held:
            lo, hi = model.interval(at, level, kind)
            held[kind, level] += int(lo[0] <= value[kind] <= hi[0])
    for (kind, level), count in held.items():
        low, high = (int(stats.binom.ppf(q, trials, level)) for q in (0.001, 0.999))
        assert low <= count <= high, (kind, level, count, (low, high))
