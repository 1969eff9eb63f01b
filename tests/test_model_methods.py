"""Stepwise regression, spline terms, mixed estimation and partitioned models."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from tunnelsid.errors import BadInput
from tunnelsid.model import fit_mof, fit_terms
from tunnelsid.model.mixed import fit_mixed
from tunnelsid.model.partitioned import PartitionedModel, fit_partitioned
from tunnelsid.model.splines import spline_candidates, spline_terms, uniform_knots
from tunnelsid.model.stepwise import fit_stepwise


def _stall(seed: int, n: int = 200, sigma: float = 0.01, jump: float = 0.0) -> pd.DataFrame:
    """CL with a lift-curve break at alpha = 12 deg (a kink), optionally a jump there."""
    rng = np.random.default_rng(seed)
    a = rng.uniform(-4, 30, n)
    b = rng.uniform(-10, 10, n)
    y = 0.1 + 0.08 * a - 0.06 * np.maximum(a - 12, 0) + 0.002 * a * b + jump * (a > 12)
    return pd.DataFrame({"alpha": a, "beta": b, "CL": y + rng.normal(0, sigma, n)})


def test_spline_terms_print_in_the_conventions_form():
    assert [str(t) for t in spline_terms("alpha", [12, 16.5], 2)] == [
        "max(alpha-12,0)^2",
        "max(alpha-16.5,0)^2",
    ]
    assert [str(t) for t in spline_terms("alpha", [-2], 1, direction=-1)] == ["max(-2-alpha,0)"]
    assert len(spline_candidates({"alpha": [10, 15], "beta": [0]}, 1)) == 3
    assert uniform_knots(np.arange(101.0), 3) == [25.0, 50.0, 75.0]
    with pytest.raises(BadInput):
        spline_terms("alpha", [1], 0)


def test_stepwise_finds_the_stall_kink_among_polynomial_and_spline_candidates():
    hits = 0
    for seed in range(10):
        df = _stall(seed)
        cand = ["1", "alpha", "beta", "alpha^2", "beta^2", "alpha*beta", "alpha^3"]
        cand += [str(t) for t in spline_terms("alpha", [8, 12, 16, 20])]
        m = fit_stepwise(df, "CL", cand, f_in=20, f_out=20)
        hits += {str(t) for t in m.terms} == {"1", "alpha", "alpha*beta", "max(alpha-12,0)"}
    # F = 20 is about t = 4.5: a noise candidate enters with probability ~1e-5 per step
    assert hits >= 9
    steps = m.info["stepwise"]["steps"]
    assert all(s["F"] > 20 for s in steps if "enter" in s)


def test_stepwise_removes_a_term_that_later_entries_make_redundant():
    # y depends on x1 + x2; x3 = x1 + x2 + small noise enters first (largest F), then x1 and x2
    # enter and x3 must leave by F-to-remove
    rng = np.random.default_rng(1)
    n = 400
    x1, x2 = rng.normal(size=n), rng.normal(size=n)
    x3 = x1 + x2 + rng.normal(0, 0.3, n)
    df = pd.DataFrame({"x1": x1, "x2": x2, "x3": x3, "y": x1 + x2 + rng.normal(0, 0.05, n)})
    m = fit_stepwise(df, "y", ["1", "x1", "x2", "x3"])
    steps = m.info["stepwise"]["steps"]
    assert steps[0] == {"enter": "x3", "F": pytest.approx(steps[0]["F"])}
    assert any(s.get("remove") == "x3" for s in steps)
    assert {str(t) for t in m.terms} == {"1", "x1", "x2"}


def test_stepwise_rejects_f_out_above_f_in():
    with pytest.raises(BadInput, match="can cycle"):
        fit_stepwise(_stall(0), "CL", ["1", "alpha"], f_in=4, f_out=10)


def test_mof_with_spline_candidates_picks_the_knot():
    df = _stall(3)
    m = fit_mof(
        df, "CL", ["alpha", "beta"], max_order=2, candidates=spline_terms("alpha", [8, 12, 16])
    )
    assert "max(alpha-12,0)" in {str(t) for t in m.terms}
    assert m.rms_fit == pytest.approx(0.01, rel=0.2)  # at the noise floor


def test_mixed_estimation_matches_the_eq28_normal_equations():
    df = _stall(4, n=40)
    terms = ["1", "alpha", "alpha*beta", "max(alpha-12,0)"]
    prior = {"alpha": (0.081, 0.0005)}
    m = fit_mixed(df, "CL", terms, priors=prior)
    ols = fit_terms(df, "CL", terms)
    X = ols.design_matrix(df)
    s2 = ols.sigma**2
    A = np.array([[0.0, 1.0, 0.0, 0.0]])
    info = X.T @ X / s2 + A.T @ A / 0.0005**2
    theta = np.linalg.solve(info, X.T @ df.CL.to_numpy() / s2 + A.T @ [0.081 / 0.0005**2])
    np.testing.assert_allclose(m.coefficients, theta, rtol=1e-9)
    np.testing.assert_allclose(m.covariance, np.linalg.inv(info), rtol=1e-8)
    ratio = m.info["mixed"]["variance_ratio"]
    ols_var = s2 * np.diag(np.linalg.inv(X.T @ X))
    np.testing.assert_allclose(ratio, np.diag(np.linalg.inv(info)) / ols_var, rtol=1e-8)
    # a prior as sharp as the data's own estimate roughly halves Var(alpha)
    assert all(0 < r <= 1 for r in ratio) and 0.3 < ratio[1] < 0.7


def test_mixed_estimation_with_a_sharp_prior_pins_and_a_vague_one_defers():
    df = _stall(5, n=40)
    terms = ["1", "alpha", "alpha*beta", "max(alpha-12,0)"]
    sharp = fit_mixed(df, "CL", terms, priors={"alpha": (0.07, 1e-7)})
    vague = fit_mixed(df, "CL", terms, priors={"alpha": (0.07, 1e3)})
    ols = fit_terms(df, "CL", terms)
    assert sharp.coefficients[1] == pytest.approx(0.07, abs=1e-6)
    np.testing.assert_allclose(vague.coefficients, ols.coefficients, rtol=1e-6)
    with pytest.raises(BadInput, match="not one of the model terms"):
        fit_mixed(df, "CL", terms, priors={"beta": (0.0, 1.0)})


def test_partitioned_model_is_continuous_across_a_kink_and_flags_a_jump():
    regions = [{"alpha": [-4, 12]}, {"alpha": [12, 30]}]
    smooth = fit_partitioned(_stall(6), "CL", regions, factors=["alpha", "beta"], max_order=2)
    (face,) = smooth.continuity
    assert face["factor"] == "alpha" and face["at"] == 12.0 and face["continuous"]
    broken = fit_partitioned(
        _stall(6, jump=0.1), "CL", regions, factors=["alpha", "beta"], max_order=2
    )
    (face,) = broken.continuity
    assert not face["continuous"]
    assert face["max_jump"] == pytest.approx(0.1, abs=0.02)  # the jump, within a few sigma
    # one global model: each row is predicted by its region; at the noise floor everywhere
    df = _stall(7, sigma=0.0, jump=0.1)
    err = broken.predict(df) - df.CL
    assert np.sqrt(np.mean(err**2)) < 0.01
    again = PartitionedModel.from_json(broken.to_json())
    np.testing.assert_allclose(again.predict(df), broken.predict(df))
    assert "JUMP" in broken.summary()


def test_partitioned_region_without_points_is_bad_input():
    with pytest.raises(BadInput, match="region 1"):
        fit_partitioned(
            _stall(8), "CL", [{"alpha": [-4, 30]}, {"alpha": [40, 50]}], factors=["alpha"]
        )
