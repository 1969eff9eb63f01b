"""Local smooth bases in MOF selection, level support and aliasing (issue 12, part B)."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
from scipy.stats import qmc

from tunnelsid.errors import BadInput
from tunnelsid.model import fit_mof
from tunnelsid.model.splines import data_knots, local_basis
from tunnelsid.rig.stall import ALPHA_STALL, smooth_stall

FACTORS = ["alpha", "beta", "de"]
LO, HI = np.array([-4.0, -10.0, -10.0]), np.array([20.0, 10.0, 10.0])
SIGMA = 1e-3  # CL noise of the synthetic measurements


def _table(U: np.ndarray) -> pd.DataFrame:
    df = pd.DataFrame(LO + U * (HI - LO), columns=FACTORS)
    df["CL"] = smooth_stall(df)["CL"]
    return df


def _stall_data(n: int = 128, seed: int = 3) -> tuple[pd.DataFrame, pd.DataFrame]:
    rng = np.random.default_rng(seed)
    train = _table(qmc.Sobol(3, seed=seed).random(n))
    train["CL"] += rng.normal(0.0, SIGMA, n)
    test = _table(rng.random((2000, 3)))
    return train, test


def test_a_stall_is_followed_by_a_few_hinge_terms_between_the_tested_points():
    train, test = _stall_data()
    poly = fit_mof(train, "CL", FACTORS, max_order=4, noise_sigma=SIGMA)
    local = fit_mof(train, "CL", FACTORS, max_order=3, splines={"alpha": 3}, noise_sigma=SIGMA)
    err_poly = np.sqrt(np.mean((poly.predict(test) - test["CL"]) ** 2))
    err_local = np.sqrt(np.mean((local.predict(test) - test["CL"]) ** 2))
    # the quartic misses the stall by many noise sigmas; the local basis is below one noise
    # sigma between the points (estimation error alone is sigma sqrt(p/N) ~ 0.3 sigma)
    assert err_poly > 5 * SIGMA
    assert err_local < SIGMA
    hinges = [t for t in local.terms if any(f.is_hinge for f in t.factors)]
    assert 1 <= len(hinges) <= 10 and len(local.terms) <= 16
    knots = {f.knot for t in hinges for f in t.factors if f.is_hinge}
    assert any(abs(k - ALPHA_STALL) <= 4.0 for k in knots)
    assert local.info["candidates"]["splines"]["alpha"]["order"] == 3
    # the 95 % prediction intervals hold the truth at about the nominal rate
    lo, hi = local.interval(test)
    inside = np.mean((test["CL"] >= lo) & (test["CL"] <= hi))
    assert 0.9 <= inside <= 1.0


def test_knots_come_from_the_levels_and_leave_every_power_supported_on_both_sides():
    levels = np.arange(-4.0, 21.0, 2.0)  # 13 levels
    knots = data_knots(levels, 3)
    assert knots and all(np.sum(levels > c) >= 4 and np.sum(levels <= c) >= 2 for c in knots)
    assert data_knots([0.0, 1.0, 2.0, 3.0], 3) == []  # too few levels for a cubic hinge
    terms = [str(t) for t in local_basis("alpha", levels, 1, others=["de"])]
    assert f"max(alpha-{knots[0]:g},0)" in terms or any("max(alpha" in t for t in terms)
    assert any(t.endswith("*de") for t in terms)
    with pytest.raises(BadInput, match="spline order"):
        local_basis("alpha", levels, 4)
    with pytest.raises(BadInput, match="splines"):
        fit_mof(_stall_data(32)[0], "CL", FACTORS, splines={"mach": 2})


def test_selection_never_picks_a_power_its_distinct_levels_cannot_support():
    rng = np.random.default_rng(5)
    n = 90
    de_set = rng.choice([-10.0, 0.0, 10.0], n)
    alpha = rng.uniform(-4.0, 20.0, n)
    df = pd.DataFrame(
        {
            "alpha": alpha,
            "de_set": de_set,
            "de": de_set + rng.normal(0.0, 0.01, n),  # measured: every value distinct
        }
    )
    df["beta"] = 0.0
    df["CL"] = smooth_stall(df)["CL"] + 2e-5 * df["de"] ** 3 + rng.normal(0.0, SIGMA, n)
    m = fit_mof(df, "CL", ["alpha", "de"], max_order=4, noise_sigma=SIGMA)
    sel = m.info["selection"]
    assert sel["distinct_levels"]["de"] == 3
    assert {"de^3", "de^4", "alpha*de^3"} <= set(sel["unsupported_candidates"])
    assert all(t.power_of("de") <= 2 for t in m.terms)
    assert "left out" in m.summary()


def test_candidates_aliased_by_a_fractional_design_are_reported_not_silently_chosen():
    # 2^(3-1) with I = alpha*beta*de: de is aliased with alpha*beta
    half = np.array([[-1, -1, 1], [1, -1, -1], [-1, 1, -1], [1, 1, 1]], dtype=float)
    U = np.vstack([half] * 3)
    rng = np.random.default_rng(2)
    df = pd.DataFrame(U * [12.0, 10.0, 10.0] + [8.0, 0.0, 0.0], columns=FACTORS)
    df["CL"] = 0.07 * df["alpha"] + 0.012 * df["de"] + rng.normal(0.0, SIGMA, len(df))
    m = fit_mof(df, "CL", FACTORS, max_order=2, noise_sigma=SIGMA)
    aliases = {a["term"]: a["aliases"] for a in m.info["selection"]["aliases"]}
    chosen = {str(t) for t in m.terms}
    assert "alpha" in chosen
    pair = {"de", "alpha*beta"}
    assert pair & chosen  # one of the two carries the effect...
    kept = (pair & chosen).pop()
    assert (pair - {kept}).pop() in aliases[kept]  # ...and the other is named beside it
    assert "beta*de" in aliases["alpha"]
    assert "aliased by the design" in m.summary()


def test_fit_command_takes_a_local_basis_and_refuses_a_bad_order(tmp_path, capsys):
    from tunnelsid.cli import main

    train, _ = _stall_data(64)
    path = tmp_path / "stall.csv"
    train.to_csv(path, index=False)
    argv = ["fit", str(path), "--response", "CL", "--factors", "alpha,beta,de"]
    assert main([*argv, "--local", "alpha=3", "--noise-sigma", str(SIGMA), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert any(t.startswith("max(alpha") for t in out["terms"])
    assert out["info"]["candidates"]["splines"]["alpha"]["knots"]
    assert main([*argv, "--local", "alpha=5"]) == 2
    assert "splines.alpha = 5" in capsys.readouterr().err


def test_accumulated_statistics_restricted_by_the_factor_levels_drop_unsupported_powers():
    from tunnelsid.model import SufficientStatistics
    from tunnelsid.model.mof import factor_levels

    rng = np.random.default_rng(8)
    n = 60
    frame = pd.DataFrame(
        {"alpha_set": rng.uniform(-4, 20, n), "de_set": rng.choice([-5.0, 5.0, 10.0], n)}
    )
    frame["alpha"] = frame["alpha_set"] + rng.normal(0, 0.003, n)
    frame["de"] = frame["de_set"] + rng.normal(0, 0.01, n)
    frame["CL"] = 0.07 * frame["alpha"] + 0.01 * frame["de"] + rng.normal(0, SIGMA, n)
    ss = SufficientStatistics.for_factors(
        ["alpha", "de"], "CL", 3, ranges={"alpha": (-4, 20), "de": (-5, 10)}
    )
    ss.update(frame)
    levels = factor_levels(frame, ["de"])  # one per replicate group of de alone
    assert np.allclose(np.sort(levels["de"]), [-5.0, 5.0, 10.0])
    sel = ss.select(levels=levels)
    assert "de^3" in sel.unsupported and "alpha*de^2" not in sel.unsupported
    assert all(t.power_of("de") <= 2 for t in sel.terms)
