"""Statistics every fit reports, checked against brute force and Monte Carlo."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from tunnelsid.errors import BadInput
from tunnelsid.model import Model, fit_mof, fit_terms

TERMS = ["1", "alpha", "alpha^2", "alpha*beta"]


def _table(seed: int, n: int = 40, sigma: float = 0.01) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    a = rng.uniform(-4, 20, n)
    b = rng.uniform(-10, 10, n)
    y = 0.1 + 0.08 * a - 0.001 * a**2 + 0.002 * a * b + rng.normal(0, sigma, n)
    return pd.DataFrame({"alpha": a, "beta": b, "CL": y})


def _X(df: pd.DataFrame) -> np.ndarray:
    a, b = df.alpha.to_numpy(), df.beta.to_numpy()
    return np.column_stack([np.ones(len(df)), a, a**2, a * b])


def test_press_and_deleted_residuals_equal_brute_force_leave_one_out():
    df = _table(1)
    df.loc[7, "CL"] += 0.08  # one wild point, 8 sigma
    m = fit_terms(df, "CL", TERMS)
    X, y = _X(df), df.CL.to_numpy()
    loo, t_ext = [], []
    for i in range(len(df)):
        keep = np.arange(len(df)) != i
        th, *_ = np.linalg.lstsq(X[keep], y[keep], rcond=None)
        e = y[keep] - X[keep] @ th
        s_del = np.sqrt(e @ e / (keep.sum() - X.shape[1]))
        xtx_inv = np.linalg.inv(X[keep].T @ X[keep])
        pred = y[i] - X[i] @ th
        loo.append(pred)
        # deleted residual over its standard error = externally studentised residual
        t_ext.append(pred / (s_del * np.sqrt(1 + X[i] @ xtx_inv @ X[i])))
    assert m.press == pytest.approx(np.sum(np.square(loo)), rel=1e-9)
    d = m.diagnostics(df)
    np.testing.assert_allclose(d["studentised_external"], t_ext, rtol=1e-8)
    assert m.info["n_outliers"] >= 1 and m.info["outliers"][0]["row"] == 7
    assert bool(d["outlier"].iloc[7])


def test_vif_includes_the_constant_and_matches_regression_on_the_others():
    df = _table(2)
    m = fit_terms(df, "CL", TERMS)
    X = _X(df)
    vif = m.info["collinearity"]["vif"]
    assert "1" not in vif  # the constant has no VIF
    for j, name in enumerate(TERMS[1:], start=1):
        others = np.delete(X, j, axis=1)  # keeps the constant column
        th, *_ = np.linalg.lstsq(others, X[:, j], rcond=None)
        e = X[:, j] - others @ th
        r2 = 1 - e @ e / np.sum((X[:, j] - X[:, j].mean()) ** 2)
        assert vif[name] == pytest.approx(1 / (1 - r2), rel=1e-8)
    # alpha and alpha^2 over [-4, 20] are strongly correlated; alpha*beta is not
    assert vif["alpha^2"] > 5 and vif["alpha*beta"] < 2


def test_condition_indices_name_a_near_dependency():
    rng = np.random.default_rng(3)
    n = 60
    a = rng.uniform(0, 10, n)
    de = a + rng.normal(0, 0.01, n)  # elevator scheduled with alpha: near-collinear
    df = pd.DataFrame({"alpha": a, "de": de, "Cm": 0.1 * a - 0.05 * de + rng.normal(0, 1e-3, n)})
    m = fit_terms(df, "Cm", ["1", "alpha", "de"])
    col = m.info["collinearity"]
    assert col["condition_number"] > 100
    assert any(set(d["terms"]) >= {"alpha", "de"} for d in col["dependencies"])
    vdp = np.array(col["variance_proportions"])
    np.testing.assert_allclose(vdp.sum(axis=1), 1.0)  # proportions per term sum to one


def test_r2_and_adjusted_r2_follow_their_definitions():
    df = _table(4)
    m = fit_terms(df, "CL", TERMS)
    e = df.CL - m.predict(df)
    tss = np.sum((df.CL - df.CL.mean()) ** 2)
    r2 = 1 - np.sum(e**2) / tss
    assert m.r2 == pytest.approx(r2, rel=1e-12)
    assert m.r2_adj == pytest.approx(1 - (1 - r2) * (len(df) - 1) / (len(df) - 4), rel=1e-12)


def test_prediction_intervals_cover_new_points_at_their_level():
    df = _table(5, n=60)
    m = fit_terms(df, "CL", TERMS)
    new = _table(6, n=4000)
    lo, hi = m.interval(new, 0.95, "prediction")
    cover = np.mean((new.CL >= lo) & (new.CL <= hi))
    # for one fitted model coverage is conditional on its estimates; +-2.5 % is ~5 binomial
    # standard errors of 4000 draws plus the spread from the 60-point fit
    assert 0.925 <= cover <= 0.975
    clo, chi = m.interval(new, 0.95, "confidence")
    assert np.all(chi - clo < hi - lo)


def test_coloured_standard_errors_track_the_true_spread_under_correlated_noise():
    # a slow alpha sweep with AR(1) noise (rho 0.9): white standard errors understate the
    # scatter of the estimates several times; Eq. 25 must come close to the Monte Carlo value.
    n, reps, rho, sd = 300, 300, 0.9, 0.01
    t = np.arange(n)
    alpha = 8 + 12 * np.sin(2 * np.pi * t / n)
    X = np.column_stack([np.ones(n), alpha])
    rng = np.random.default_rng(8)
    slopes, white, coloured = [], [], []
    for r in range(reps):
        w = rng.normal(0, sd, n)
        v = np.empty(n)
        v[0] = w[0] / np.sqrt(1 - rho**2)
        for i in range(1, n):
            v[i] = rho * v[i - 1] + w[i]
        y = 0.1 + 0.08 * alpha + v
        if r < 40:  # statistics from the package on a subset (the fit is the slow part)
            m = fit_terms(pd.DataFrame({"alpha": alpha, "CL": y, "time": t}), "CL", ["1", "alpha"])
            white.append(m.std_errors[1])
            coloured.append(m.std_errors_coloured[1])
        slopes.append(np.linalg.lstsq(X, y, rcond=None)[0][1])
    true_sd = np.std(slopes)
    assert np.mean(white) < 0.5 * true_sd
    # the residual autocorrelation of a 300-point fit is biased low at rho 0.9, so Eq. 25
    # recovers ~80 % of the true spread (Monte Carlo); white gives ~22 %
    assert 0.7 * true_sd < np.mean(coloured) < 1.3 * true_sd


def test_lack_of_fit_against_pure_error_detects_a_missing_term():
    rng = np.random.default_rng(9)
    base = pd.DataFrame({"alpha": np.repeat(np.linspace(-4, 20, 9), 3)})
    base["CL"] = 0.1 + 0.08 * base.alpha - 0.002 * base.alpha**2
    base["CL"] += rng.normal(0, 0.005, len(base))
    wrong = fit_terms(base, "CL", ["1", "alpha"])
    right = fit_terms(base, "CL", ["1", "alpha", "alpha^2"])
    assert wrong.lack_of_fit["p"] < 1e-6
    assert right.lack_of_fit["p"] > 0.01
    assert right.lack_of_fit["df_pe"] == 18 and right.noise_sigma == pytest.approx(0.005, rel=0.4)


def test_json_round_trip_keeps_statistics():
    df = _table(10)
    m = fit_terms(df, "CL", TERMS)
    again = Model.from_json(m.to_json())
    np.testing.assert_allclose(again.std_errors_coloured, m.std_errors_coloured)
    np.testing.assert_allclose(again.predict(df), m.predict(df))
    a, b = again.interval(df, coloured=True)
    assert np.all(b > a)
    assert "coloured" in m.summary() and "VIF" in m.summary()


def test_collinear_and_constant_columns_are_bad_input():
    df = _table(11)
    df["two_alpha"] = 2 * df.alpha
    df["flat"] = 3.0
    with pytest.raises(BadInput, match="linear combination"):
        fit_terms(df, "CL", ["1", "alpha", "two_alpha"])
    with pytest.raises(BadInput, match="constant over the data"):
        fit_terms(df, "CL", ["1", "alpha", "flat"])


def test_hysteresis_between_sweep_directions_is_lack_of_fit_not_noise():
    rng = np.random.default_rng(12)
    alpha = np.tile(np.linspace(0, 20, 11), 4)
    sweep = np.repeat([1, -1, 1, -1], 11)
    # the up and down sweeps differ by 0.02 past alpha = 10; noise 0.002
    y = 0.08 * alpha + 0.01 * sweep * (alpha > 10) + rng.normal(0, 0.002, alpha.size)
    df = pd.DataFrame({"alpha": alpha, "sweep": sweep, "CL": y})
    m = fit_terms(df, "CL", ["1", "alpha"])
    assert "sweep" in m.info["replicate_factors"]
    assert m.noise_sigma == pytest.approx(0.002, rel=0.5)  # within a direction only
    assert m.lack_of_fit["p"] < 1e-6
    mof = fit_mof(df, "CL", ["alpha"], max_order=2)
    assert mof.info["selection"]["noise_bound"]["noise_var"] ** 0.5 == pytest.approx(0.002, rel=0.5)


def test_the_one_interval_rule_is_t_times_the_root_of_x_cov_x_plus_noise():
    from scipy import stats as st

    from tunnelsid.model.bounds import BoundRule
    from tunnelsid.model.linear import covariance_factor, covariance_variance

    rng = np.random.default_rng(1)
    A = rng.normal(size=(4, 4))
    cov = A @ A.T * 1e-4
    X = rng.normal(size=(50, 4))
    xcx = np.einsum("ij,jk,ik->i", X, cov, X)
    cv = covariance_variance(X, covariance_factor(cov))
    np.testing.assert_allclose(cv, xcx, rtol=1e-12)
    rule = BoundRule(0.03, 20)  # the residual's sigma and dof, nothing else estimated
    np.testing.assert_allclose(rule.variance(cv, 0.03**2), xcx + 0.03**2, rtol=1e-12)
    assert rule.t(0.95, cv, 0.03**2) == st.t.ppf(0.975, 20)
    np.testing.assert_allclose(rule.variance(cv), xcx, rtol=1e-12)


def test_the_bounds_dof_is_satterthwaites_over_the_estimated_parts():
    # x' Cov x on the residual (30 dof), the noise of a new point on the pure error (4 dof),
    # tau^2 with 12: nu = 2 s^4 / (2 b^2 / 30 + 2 s_x^4 / 4 + 2 tau^4 / 12)
    from scipy import stats as st

    from tunnelsid.model.bounds import BoundRule

    rule = BoundRule(0.02, 4, cov_dof=30, tau2=0.01**2, tau2_dof=12)
    b = np.array([1e-6, 1e-4, 1e-3])
    v = b + 0.02**2 + 0.01**2
    nu = 2 * v**2 / (2 * b**2 / 30 + 2 * 0.02**4 / 4 + 2 * 0.01**4 / 12)
    np.testing.assert_allclose(rule.dof_at(b, 0.02**2), nu, rtol=1e-12)
    np.testing.assert_allclose(rule.t(0.95, b, 0.02**2), st.t.ppf(0.975, nu), rtol=1e-12)
    # one estimate under both parts (the residual): (b + s_x^2) together, its dof alone
    shared = BoundRule(0.02, 30)
    assert shared.dof_at(b, 0.02**2) == 30
    # a confidence bound on the pure error's tau^2 (no new point's noise)
    conf = BoundRule(0.02, 4, cov_dof=30, tau2=0.01**2, tau2_dof=12)
    vc = b + 0.01**2
    np.testing.assert_allclose(
        conf.dof_at(b), 2 * vc**2 / (2 * b**2 / 30 + 2 * 0.01**4 / 12), rtol=1e-12
    )


def test_the_model_errors_dof_comes_from_the_spread_of_the_leave_one_out_errors():
    # tau^2 = mean d_i, d_i = u_i - c e_i^2 (u = (e / (1 - h))^2, c = m N / (N - p)) with
    # the residual's noise; Satterthwaite's dof for it nu = 2 tau^4 / (var(d) / N)
    rng = np.random.default_rng(4)
    x = rng.uniform(-4, 20, 80)
    df = pd.DataFrame({"alpha": x, "CL": np.tanh((x - 8) / 3) + rng.normal(0, 0.01, x.size)})
    model = fit_terms(df, "CL", "1,alpha,alpha^2", replicate_factors=[])  # no replicates
    me = model.info["model_error"]
    X = model.design_matrix(df)
    e = df.CL.to_numpy() - X @ model.coefficients
    h = np.einsum("ij,jk,ik->i", X, model.covariance / model.sigma**2, X)
    n, p = X.shape
    m = np.mean(1 / (1 - h))
    d = (e / (1 - h)) ** 2 - m * n / (n - p) * e**2
    assert me["prediction_variance"] == pytest.approx(d.mean(), rel=1e-9)
    assert me["prediction_variance_dof"] == pytest.approx(2 * d.mean() ** 2 / (d.var() / n))
    assert me["prediction_dof"] == n - p and me["confidence_dof"] == n - p


def test_the_model_errors_dof_matches_how_much_tau2_varies_between_repeated_campaigns():
    # The bound adds 2 tau^4 / nu for the uncertainty of tau^2: over repeated tables of one
    # truth that must be var(tau^2). 300 repeats: the sd of tau^2 is known to ~4 %, the
    # median of the per-fit estimates sqrt(2 tau^4 / nu) to ~10 % (they spread with tau^2).
    rng = np.random.default_rng(0)
    taus, implied = [], []
    for _ in range(300):
        x = rng.uniform(-4, 20, 60)
        y = np.tanh((x - 8) / 6) + rng.normal(0, 0.03, x.size)
        model = fit_terms(pd.DataFrame({"alpha": x, "CL": y}), "CL", "1,alpha,alpha^2")
        me = model.info["model_error"]
        taus.append(me["prediction_variance"])
        if nu := me["prediction_variance_dof"]:
            implied.append(np.sqrt(2 * me["prediction_variance"] ** 2 / nu))
    assert len(implied) > 280  # tau^2 > 0: the quadratic misses the tanh
    assert np.median(implied) / np.std(taus) == pytest.approx(1.0, abs=0.3)
