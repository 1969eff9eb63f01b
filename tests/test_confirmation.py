"""Confirmation points: never in any fit, and statistics whose bounds mean what they say.

The coverage and test numbers are checked against the closed form of a straight-line fit,
s_pred^2 = s^2 (1 + 1/n + (x0 - xbar)^2 / Sxx), and against repeated experiments in which the
model is right (the 95 % intervals must then hold 95 % of new points, and the joint test
must reject at its nominal rate).
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from scipy import stats

import tunnelsid as ts
from tunnelsid.data import split_confirmation
from tunnelsid.errors import BadInput
from tunnelsid.model import fit_mixed, fit_stepwise, fit_terms
from tunnelsid.model.confirmation import confirmation_errors, confirmation_statistics

SIGMA = 0.01


def table(n: int, seed: int, *, n_conf: int = 0, truth=None) -> pd.DataFrame:
    """Points over alpha -4..20, beta -10..10 with CL = truth + N(0, SIGMA); the last
    ``n_conf`` rows are marked as confirmation points."""
    rng = np.random.default_rng(seed)
    a = rng.uniform(-4, 20, n)
    b = rng.uniform(-10, 10, n)
    truth = truth or (lambda a, b: 0.1 + 0.08 * a - 0.001 * a**2 + 0.002 * b)
    df = pd.DataFrame({"alpha": a, "beta": b, "CL": truth(a, b) + rng.normal(0, SIGMA, n)})
    df["confirmation"] = (np.arange(n) >= n - n_conf).astype(int)
    return df


def test_split_confirmation_is_the_one_rule_and_refuses_other_marks():
    df = table(20, 1, n_conf=5)
    fit, held = split_confirmation(df)
    assert len(fit) == 15 and len(held) == 5 and (held.confirmation == 1).all()
    ds = ts.load(df)
    fit_ds, held_ds = split_confirmation(ds)
    assert fit_ds.sizes["point"] == 15 and len(held_ds) == 5
    same, none = split_confirmation(df.drop(columns="confirmation"))
    assert none is None and len(same) == 20
    _, both = split_confirmation(df, confirm=table(3, 2))
    assert len(both) == 8
    bad = df.assign(confirmation=df.confirmation * 2)
    with pytest.raises(BadInput, match="'confirmation' row 16: '2'"):
        split_confirmation(bad)


@pytest.mark.parametrize(
    "fitter",
    [
        lambda d: ts.fit(d, "CL", terms=["1", "alpha", "alpha^2", "beta"]),
        lambda d: ts.fit(d, "CL", factors=["alpha", "beta"], max_order=3),
        lambda d: fit_stepwise(d, "CL", factors=["alpha", "beta"], max_order=2),
        lambda d: fit_mixed(d, "CL", ["1", "alpha", "beta"], priors={"beta": (0.002, 1e-3)}),
    ],
    ids=["terms", "mof", "stepwise", "mixed"],
)
def test_a_fit_on_data_with_confirmation_points_equals_the_fit_without_them(fitter):
    df = table(60, 3, n_conf=12)
    with_conf = fitter(df)
    without = fitter(df[df.confirmation == 0].drop(columns="confirmation"))
    assert [str(t) for t in with_conf.terms] == [str(t) for t in without.terms]
    np.testing.assert_array_equal(with_conf.coefficients, without.coefficients)
    np.testing.assert_array_equal(with_conf.covariance, without.covariance)
    assert with_conf.n_points == without.n_points == 48
    assert without.confirmation is None
    assert with_conf.confirmation["n"] == 12


def test_a_users_confirmation_table_is_held_out_and_reported():
    df = table(40, 4)
    conf = table(10, 5)
    m = ts.fit(df, "CL", terms=["1", "alpha", "alpha^2", "beta"], confirm=conf)
    plain = ts.fit(df, "CL", terms=["1", "alpha", "alpha^2", "beta"])
    np.testing.assert_array_equal(m.coefficients, plain.coefficients)
    assert m.confirmation["n"] == 10 and m.confirmation["source"] == "table"
    again = ts.Model.from_json(m.to_json())
    assert again.confirmation == m.to_json()["confirmation"]
    assert "confirmation (10 held-out points)" in m.summary()


def test_coverage_and_prediction_errors_follow_the_straight_line_closed_form():
    rng = np.random.default_rng(11)
    x = np.linspace(0, 10, 25)
    y = 1.0 + 0.5 * x + rng.normal(0, 0.2, x.size)
    x0 = np.array([0.5, 3.3, 7.7, 9.9, 12.0])  # 12 extrapolates: a wider interval
    y0 = 1.0 + 0.5 * x0 + np.array([0.1, -0.6, 0.05, 0.9, 0.0])
    m = fit_terms(pd.DataFrame({"x": x, "y": y}), "y", ["1", "x"])
    conf = pd.DataFrame({"x": x0, "y": y0})
    # closed form of the straight line
    n = x.size
    b1 = np.sum((x - x.mean()) * (y - y.mean())) / np.sum((x - x.mean()) ** 2)
    b0 = y.mean() - b1 * x.mean()
    resid = y - b0 - b1 * x
    s = np.sqrt(np.sum(resid**2) / (n - 2))
    # the model error the leave-one-out errors show beyond the noise (bounds.model_error)
    h = 1 / n + (x - x.mean()) ** 2 / np.sum((x - x.mean()) ** 2)
    tau2 = max(np.mean((resid / (1 - h)) ** 2) - s**2 * np.mean(1 / (1 - h)), 0.0)
    s_pred = np.sqrt(s**2 * (1 + 1 / n + (x0 - x.mean()) ** 2 / np.sum((x - x.mean()) ** 2)) + tau2)
    e = y0 - (b0 + b1 * x0)
    # t at the Satterthwaite dof of s_pred^2: its s^2 part on n - 2 dof, tau^2 on the
    # dof the model gives it (bounds.model_error, tested in test_model_stats)
    nu_tau = m.info["model_error"]["prediction_variance_dof"] if tau2 else np.inf
    nu = 2 * s_pred**4 / (2 * (s_pred**2 - tau2) ** 2 / (n - 2) + 2 * tau2**2 / nu_tau)
    inside = np.abs(e) <= stats.t.ppf(0.975, nu) * s_pred
    errors = confirmation_errors(m, conf)
    np.testing.assert_allclose(errors.s_pred, s_pred, rtol=1e-10)
    np.testing.assert_allclose(errors.error, e, rtol=1e-10, atol=1e-12)
    assert errors.inside.tolist() == inside.tolist()
    c = confirmation_statistics(m, conf)
    assert c["n"] == 5 and c["n_inside_95"] == int(inside.sum())
    assert c["coverage_95"] == pytest.approx(inside.mean())
    assert c["rms"] == pytest.approx(np.sqrt(np.mean(e**2)))
    assert c["chi2"] == pytest.approx(np.sum((e / s_pred) ** 2))
    assert c["p_coverage"] == pytest.approx(stats.binom.cdf(inside.sum(), 5, 0.95))
    # the joint test: e' V^-1 e / n with V = s^2 (I + X0 (X'X)^-1 X0') + tau^2 I against
    # F(n0, nu) at the Satterthwaite dof of the points' mean s_pred^2 (n - 2 when tau = 0)
    X, X0 = np.column_stack([np.ones(n), x]), np.column_stack([np.ones(5), x0])
    V = s**2 * (np.eye(5) + X0 @ np.linalg.inv(X.T @ X) @ X0.T) + tau2 * np.eye(5)
    F = e @ np.linalg.solve(V, e) / 5
    v = np.mean(s_pred**2)
    nu_mean = 2 * v**2 / (2 * (v - tau2) ** 2 / (n - 2) + 2 * tau2**2 / nu_tau)
    assert c["F"] == pytest.approx(F)
    assert c["p_value"] == pytest.approx(stats.f.sf(F, 5, nu_mean), rel=1e-9)
    listed = [o["where"]["x"] for o in c["outside"]]
    assert listed == sorted(x0[~inside], key=lambda v: -abs(e[x0 == v][0] / s_pred[x0 == v][0]))


def test_with_the_right_model_the_intervals_hold_95_percent_and_the_test_rejects_at_its_level():
    reps, n_fit, n_conf = 200, 24, 10
    rng = np.random.default_rng(2)
    coverage, p = [], []
    for _ in range(reps):
        x = rng.uniform(-1, 1, n_fit + n_conf)
        y = 0.3 - 0.7 * x + 0.4 * x**2 + rng.normal(0, 0.05, x.size)
        df = pd.DataFrame({"x": x, "y": y, "confirmation": np.r_[np.zeros(n_fit), np.ones(n_conf)]})
        c = fit_terms(df, "y", ["1", "x", "x^2"]).confirmation
        coverage.append(c["coverage_95"])
        p.append(c["p_value"])
    coverage, p = np.array(coverage), np.array(p)
    # the mean coverage is 0.95 within 4 standard errors of its own scatter over repetitions
    assert abs(coverage.mean() - 0.95) < 4 * coverage.std(ddof=1) / np.sqrt(reps)
    # p is uniform under a right model: rejections at 5 % are Binomial(reps, 0.05)
    rejected = int((p < 0.05).sum())
    lo, hi = stats.binom.ppf([0.0005, 0.9995], reps, 0.05)
    assert lo <= rejected <= hi


def test_a_model_right_at_its_levels_fails_between_them():
    """Two levels of x, replicated: a straight line fits the level means to the noise, and
    only points between the levels show the curvature it misses."""
    rng = np.random.default_rng(8)
    x = np.repeat([-1.0, 1.0], 10)
    truth = lambda x: 1.0 + x - 0.5 * x**2  # noqa: E731
    df = pd.DataFrame({"x": x, "y": truth(x) + rng.normal(0, 0.02, x.size)})
    xc = np.linspace(-0.9, 0.9, 8)
    conf = pd.DataFrame({"x": xc, "y": truth(xc) + rng.normal(0, 0.02, xc.size)})
    m = ts.fit(df, "y", terms=["1", "x"], confirm=conf)
    assert m.lack_of_fit is None or m.lack_of_fit["p"] > 0.01  # in-sample: nothing to see
    c = m.confirmation
    assert c["fails_between_points"] and c["p_value"] < 1e-6
    assert c["coverage_95"] < 0.5 and c["rms"] > 5 * c["expected_rms"]
