"""Unequal noise: coefficient noise that grows as qbar falls (force noise over qbar).

Tables as in tests/test_replicates.py (measured factors, jittered replicates, no ``_set``
columns), with qbar varied over the test and sigma_i = SIGMA * Q_REF / qbar_i.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from test_replicates import JITTER, SIGMA, chi2_bounds, truth

import tunnelsid as ts
from tunnelsid.model.weights import bartlett, brown_forsythe

Q_REF = 2000.0  # Pa: where the noise is SIGMA
FACTORS = ["alpha", "beta", "de"]
TERMS = "1,alpha,alpha^2,beta,de,alpha*beta"


def qbar_table(seed: int = 13, samples: bool = False) -> tuple[pd.DataFrame, np.ndarray]:
    """60 settings at qbar 600 .. 6000 Pa, 4 of them repeated (at low and high qbar)."""
    rng = np.random.default_rng(seed)
    n_unique = 60
    nominal = rng.uniform([-4.0, -8.0, -15.0], [18.0, 8.0, 15.0], (n_unique, 3))
    qbar = rng.choice([600.0, 1500.0, 3000.0, 6000.0], n_unique)
    qbar[:4] = [600.0, 600.0, 6000.0, 6000.0]
    idx = np.concatenate([np.arange(n_unique), np.repeat(np.arange(4), [4, 4, 3, 3])])
    meas = nominal[idx] + rng.normal(0.0, JITTER, (idx.size, 3))
    df = pd.DataFrame(meas, columns=FACTORS)
    df["qbar"] = qbar[idx] * (1 + rng.normal(0, 1e-3, idx.size))
    sigma = SIGMA * Q_REF / qbar[idx]
    df["CL"] = truth(df.alpha, df.beta, df.de) + rng.normal(0.0, 1.0, idx.size) * sigma
    if samples:  # per-point spread of 50 samples whose mean is the point
        n_s = 50
        df["CL_std"] = sigma * np.sqrt(n_s) * np.sqrt(rng.chisquare(n_s - 1, idx.size) / (n_s - 1))
        df["n_samples"] = n_s
    return df, sigma


def test_bartlett_and_brown_forsythe_match_scipy():
    from scipy import stats

    rng = np.random.default_rng(0)
    groups = [rng.normal(0, s, k) for s, k in ((1, 5), (2, 6), (1.5, 4), (3, 7))]
    T, p = bartlett(
        np.array([np.var(g, ddof=1) for g in groups]), np.array([len(g) - 1 for g in groups])
    )
    ref = stats.bartlett(*groups)
    assert T == pytest.approx(ref.statistic) and p == pytest.approx(ref.pvalue)
    labels = np.concatenate([np.full(len(g), i) for i, g in enumerate(groups)])
    F, p, G = brown_forsythe(np.concatenate(groups), labels)
    ref = stats.levene(*groups, center="median")
    assert (F, p, G) == (pytest.approx(ref.statistic), pytest.approx(ref.pvalue), 4)


def test_replicate_groups_show_the_qbar_noise_and_the_fit_is_weighted():
    df, sigma = qbar_table()
    model = ts.fit(df, response="CL", terms=TERMS)
    w = model.info["weights"]
    assert w["source"] == "variance model in qbar" and w["test"].startswith("likelihood ratio")
    assert w["p_value"] < 0.01 and -2.0 < w["exponent"] < -0.5
    assert "weighted least squares" in model.summary()
    # the noise of a point of average weight, from the weighted pure error: its truth is
    # sum_g (n_g - 1) w_g sigma_g^2 / df for the weights used
    weights = df.qbar.to_numpy() ** (-2 * w["exponent"])
    weights /= weights.mean()
    groups = ts.data.replicate_groups(df, FACTORS)
    df_pe = model.info["df_pure_error"]
    n_g = np.bincount(groups)[groups]  # group size of each point
    # a group of n_g points at one qbar adds (n_g - 1) w sigma^2 to the expected SS_pe
    true_var = float(np.sum(((n_g - 1) / n_g * weights * sigma**2)[n_g > 1])) / df_pe
    lo, hi = chi2_bounds(df_pe, np.sqrt(true_var))
    assert lo < model.noise_sigma < hi
    # the weighted fit is closer to the truth than equal weights over the test region
    plain = ts.fit(df, response="CL", terms=TERMS, weights=None)
    grid = pd.DataFrame(
        np.random.default_rng(1).uniform([-4, -8, -15], [18, 8, 15], (400, 3)), columns=FACTORS
    )
    err = lambda m: np.sqrt(np.mean((m.predict(grid) - truth(grid.alpha, grid.beta, grid.de)) ** 2))  # noqa: E731
    assert err(model) < err(plain)


def test_the_diagnosis_tests_weighted_and_credits_nothing_to_the_low_qbar_noise():
    df, _ = qbar_table()
    model = ts.fit(df, response="CL", factors=FACTORS, max_order=2)
    assert model.info["weights"]["source"] == "variance model in qbar"
    d = ts.diagnose(df, model)
    assert d.weights["source"] == "variance model in qbar"
    assert d.outliers == [] and d.worst == []
    assert d.at_noise_floor, d.summary()
    assert "likelihood ratio" in d.summary()
    assert d.to_json()["weights"]["source"] == "variance model in qbar"


def test_standard_errors_of_the_point_means_weight_the_fit_where_recorded():
    df, sigma = qbar_table(samples=True)
    model = ts.fit(df, response="CL", terms=TERMS)
    w = model.info["weights"]
    assert w["source"] == "standard errors of the point means" and w["test"] == "Bartlett"
    assert w["count"] == "n_samples"


def test_equal_noise_keeps_equal_weights():
    from test_replicates import foreign_table

    df, _ = foreign_table(2)
    df["qbar"] = np.random.default_rng(2).choice([800.0, 3000.0], len(df))
    model = ts.fit(df, response="CL", terms=TERMS)
    assert model.info["weights"]["source"] == "equal"
    assert model.info["weights"]["test"].startswith("likelihood ratio")


def test_a_spike_on_a_qbar_noise_table_is_named_and_the_rest_weighted():
    """Everything at once, as another facility's table arrives: measured factors with
    jittered replicates, force noise over qbar and one 12-sigma balance glitch at a
    high-qbar point (where it is 12 of that point's own sigmas)."""
    df, sigma = qbar_table()
    row = int(np.flatnonzero(df.qbar.to_numpy() > 5000)[5])
    df.loc[row, "CL"] += 12 * sigma[row]
    model = ts.fit(df, response="CL", factors=FACTORS, max_order=2)
    d = ts.diagnose(df, model)
    assert [o["row"] for o in d.outliers] == [row]
    assert d.weights["source"] == "variance model in qbar"
    assert not any(s.significant for s in d.suggestions) and d.worst == []


def test_the_weights_option_of_fit_and_diagnose(tmp_path, capsys):
    import json

    from tunnelsid.cli import main

    df, _ = qbar_table()
    path = tmp_path / "points.csv"
    df.to_csv(path, index=False)
    common = [str(path), "--response", "CL", "--terms", TERMS, "--json"]
    assert main(["fit", *common, "-o", str(tmp_path / "m.json")]) == 0
    auto = json.loads(capsys.readouterr().out)
    assert auto["info"]["weights"]["source"] == "variance model in qbar"
    assert main(["fit", *common, "--weights", "none"]) == 0
    off = json.loads(capsys.readouterr().out)
    assert off["info"]["weights"]["source"] == "equal"
    assert off["coefficients"] != auto["coefficients"]
    assert main(["fit", *common, "--weights", "nope"]) == 2
    assert "data has no column 'nope'" in capsys.readouterr().err
    model = str(tmp_path / "m.json")
    assert main(["diagnose", str(path), "--model", model, "--weights", "none", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["weights"]["source"] == "equal"


def test_point_diagnostics_of_a_weighted_model_studentise_as_the_fit():
    df, sigma = qbar_table()
    model = ts.fit(df, response="CL", terms=TERMS)
    d = model.diagnostics(df)
    # weighted studentised residuals have one scale: low- and high-qbar points alike
    t = d["studentised"].to_numpy()
    low, high = df.qbar.to_numpy() < 1000, df.qbar.to_numpy() > 5000
    assert 0.5 < np.std(t[low]) / np.std(t[high]) < 2.0
    plain = ts.fit(df, response="CL", terms=TERMS, weights=None).diagnostics(df)
    tp = plain["studentised"].to_numpy()
    assert np.std(tp[low]) / np.std(tp[high]) > 4.0


def _band(n: int, level: float, tail: float = 0.001) -> tuple[int, int]:
    """Counts inside a level-bound that n independent trials give with probability
    1 - 2 tail when the bound is honest (Binomial(n, level) quantiles)."""
    from scipy import stats

    return int(stats.binom.ppf(tail, n, level)), int(stats.binom.isf(tail, n, level))


def test_prediction_bounds_of_a_qbar_noise_fit_hold_new_points_at_low_and_high_qbar():
    # the 95 % prediction interval of a weighted fit is that of a new point at its own qbar:
    # sigma (qbar / qbar_reference)^k, the exponent's uncertainty carried by the t's dof.
    # 200 independent tables, one new measurement at 600 Pa and one at 6000 Pa from each:
    # each count inside must lie in the Binomial(200, 0.95) band (0.1 % each side); the
    # noise of a point of average weight would put the 600 Pa point outside 2 times in 3.
    trials = 200
    inside = {600.0: 0, 6000.0: 0}
    for seed in range(trials):
        df, _ = qbar_table(seed)
        model = ts.fit(df, response="CL", terms=TERMS)
        rng = np.random.default_rng(10_000 + seed)
        new = pd.DataFrame(
            {
                "alpha": rng.uniform(-4, 18, 2),
                "beta": rng.uniform(-8, 8, 2),
                "de": rng.uniform(-15, 15, 2),
                "qbar": list(inside),
            }
        )
        y = truth(new.alpha, new.beta, new.de) + rng.normal(0, 1, 2) * SIGMA * Q_REF / new.qbar
        lo, hi = model.interval(new, 0.95, "prediction")
        for q, ok in zip(inside, (y >= lo) & (y <= hi), strict=True):
            inside[q] += int(ok)
    low, high = _band(trials, 0.95)
    assert all(low <= c <= high for c in inside.values()), (inside, (low, high))


def test_a_database_of_a_weighted_fit_states_the_qbar_of_its_prediction_bounds():
    from tunnelsid.database import build_database

    df, _ = qbar_table()
    model = ts.fit(df, response="CL", terms=TERMS)
    q_ref = model.info["weights"]["qbar_reference"]
    grid = {
        "grid": {
            "alpha": {"values": [0.0, 8.0]},
            "beta": {"values": [0.0, 4.0]},
            "de": {"values": [-5.0, 5.0]},
        }
    }
    at_ref = build_database([model], grid)
    low_q = build_database([model], {**grid, "fixed": {"qbar": 600.0}})
    cells = at_ref[["alpha", "beta", "de"]].to_dataframe().reset_index()
    for db, q in ((at_ref, q_ref), (low_q, 600.0)):
        lo, hi = model.interval(cells.assign(qbar=q), 0.95, "prediction")
        np.testing.assert_allclose(db["CL_upper"].values.ravel(), hi, rtol=1e-10)
        np.testing.assert_allclose(db["CL_lower"].values.ravel(), lo, rtol=1e-10)
    assert f"qbar = {q_ref:.4g} Pa" in at_ref["CL_upper"].attrs["prediction_noise"]
    assert "each point's qbar" in low_q["CL_upper"].attrs["prediction_noise"]


def test_a_bound_is_never_nan_however_uncertain_the_noise_exponent():
    # The t of a qbar-noise model's prediction bound takes the exponent's uncertainty into
    # its dof (Satterthwaite); an exponent known not at all (se inf, as a hand-written
    # model may say) at the reference qbar, where the noise rests on no exponent, once gave
    # 0 * inf = NaN, and elsewhere dof 0 (t NaN). The bound stays finite: at q_ref the t
    # of a known exponent, elsewhere t_1 (the least dof a t quantile takes).
    from scipy import stats

    df, _ = qbar_table()
    model = ts.fit(df, response="CL", terms=TERMS)
    w = model.info["weights"]
    q_ref = w["qbar_reference"]
    at = pd.DataFrame({"alpha": [4.0] * 3, "beta": [0.0] * 3, "de": [0.0] * 3})
    at["qbar"] = [q_ref, 600.0, 6000.0]
    w["exponent_std_error"] = 0.0  # the exponent known
    _, s0, t0 = model.interval_parts(at, 0.95, "prediction")
    w["exponent_std_error"] = float("inf")
    _, s, t = model.interval_parts(at, 0.95, "prediction")
    lo, hi = model.interval(at, 0.95, "prediction")
    assert np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))
    np.testing.assert_allclose(s, s0, rtol=1e-12)  # the variance does not change, its t does
    assert t[0] == pytest.approx(t0[0], rel=1e-12)
    np.testing.assert_allclose(t[1:], stats.t.ppf(0.975, 1), rtol=1e-12)
