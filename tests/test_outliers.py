"""Bad points: named by externally studentised residuals with a Bonferroni bound, set aside
in the diagnosis's tests, never credited as an effect or a region; fit --exclude-outliers.

Tables are generated as in tests/test_replicates.py (measured factors, jittered replicates,
no ``_set`` columns); the spike is 12 noise sigmas, as a balance glitch gives.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from test_replicates import SIGMA, chi2_bounds, foreign_table

import tunnelsid as ts
from tunnelsid.cli import main

FACTORS = ["alpha", "beta", "de"]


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
