"""MOF selection with PSE stopping: term recovery, noise bounds, sufficient statistics."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

import tunnelsid as ts
from tunnelsid.errors import BadInput
from tunnelsid.model import SufficientStatistics, fit_mof
from tunnelsid.terms import parse_terms

# A lift-like truth in physical units over alpha [-4, 20], beta [-10, 10], de [-20, 20] deg:
# seven terms, none centred at zero in alpha, so the scaled selection must be mapped back and
# pruned to find the physical terms.
TRUTH = {
    "1": 0.12,
    "alpha": 0.075,
    "alpha^2": -0.0012,
    "alpha^3": 2.0e-5,
    "alpha*beta": 0.0006,
    "de": 0.008,
    "alpha*de": -0.0002,
}
RANGES = {"alpha": (-4.0, 20.0), "beta": (-10.0, 10.0), "de": (-20.0, 20.0)}


def _truth(df: pd.DataFrame, truth: dict[str, float] = TRUTH) -> np.ndarray:
    y = np.zeros(len(df))
    for text, c in truth.items():
        y += c * parse_terms([text])[0].evaluate(df)
    return y


def _design(rng: np.random.Generator, n: int, replicates: int = 1) -> pd.DataFrame:
    base = {f: rng.uniform(lo, hi, n) for f, (lo, hi) in RANGES.items()}
    df = pd.DataFrame(base)
    return pd.concat([df] * replicates, ignore_index=True)


def _recovery(model: ts.Model, truth: dict[str, float]) -> tuple[int, int]:
    true = set(parse_terms(list(truth)))
    got = set(model.terms)
    return len(true - got), len(got - true)


def test_mof_finds_all_true_terms_with_at_most_one_spurious_in_90_percent_of_seeds():
    # 150 points, sigma 0.004: the weakest true term (alpha*de) has t ~ 15 in the true model,
    # far above the Bonferroni entry level (F ~ 11, t ~ 3.4) -> identifiable.
    ok, trials, spurious_total = 0, 40, 0
    for seed in range(trials):
        rng = np.random.default_rng(seed)
        df = _design(rng, 150)
        df["CL"] = _truth(df) + rng.normal(0, 0.004, len(df))
        model = fit_mof(df, "CL", ["alpha", "beta", "de"], max_order=3)
        missed, spurious = _recovery(model, TRUTH)
        ok += missed == 0 and spurious <= 1
        spurious_total += spurious
    print(f"\nMOF recovery: {ok}/{trials} seeds exact-or-one-spurious, {spurious_total} spurious")
    assert ok >= 0.9 * trials
    # Bonferroni at 5 % family-wise: well under one spurious term per fit on average
    assert spurious_total <= 0.25 * trials


def test_mof_uses_the_replicate_noise_bound_and_reports_it():
    rng = np.random.default_rng(7)
    df = _design(rng, 60, replicates=3)
    df["CL"] = _truth(df) + rng.normal(0, 0.004, len(df))
    model = fit_mof(df, "CL", ["alpha", "beta", "de"], max_order=3)
    bound = model.info["selection"]["noise_bound"]
    assert bound["source"] == "replicates"
    assert bound["noise_dof"] == 120  # 180 points in 60 groups
    # the pure-error sigma estimates the true 0.004 within its chi-square spread (120 dof)
    assert bound["noise_var"] == pytest.approx(0.004**2, rel=0.35)
    assert model.info["sigma_max2"] == pytest.approx(bound["sigma_max2"])
    assert model.noise_sigma == pytest.approx(0.004, rel=0.2)
    missed, spurious = _recovery(model, TRUTH)
    assert missed == 0 and spurious <= 1


def test_mof_on_pure_noise_rarely_keeps_a_term():
    # family-wise 5 %: over 40 seeds expect ~2 fits with any term; binomial P(> 6) ~ 1 %
    fits_with_terms = 0
    for seed in range(40):
        rng = np.random.default_rng(100 + seed)
        df = _design(rng, 80)
        df["CL"] = 0.3 + rng.normal(0, 0.01, len(df))
        model = fit_mof(df, "CL", ["alpha", "beta", "de"], max_order=3)
        fits_with_terms += len(model.terms) > 1
    print(f"\npure noise: {fits_with_terms}/40 fits kept a term")
    assert fits_with_terms <= 6


def test_chunked_and_point_by_point_statistics_give_the_same_model_as_in_memory():
    rng = np.random.default_rng(3)
    df = _design(rng, 120)
    df["CL"] = _truth(df) + rng.normal(0, 0.004, len(df))
    whole = fit_mof(df, "CL", ["alpha", "beta", "de"], max_order=3)
    ranges = {f: (df[f].min(), df[f].max()) for f in RANGES}
    chunks = SufficientStatistics.for_factors(list(RANGES), "CL", 3, ranges=ranges)
    for idx in np.array_split(np.arange(len(df)), 7):
        chunks.update(df.iloc[idx])
    live = SufficientStatistics.for_factors(list(RANGES), "CL", 3, ranges=ranges, method="qr")
    for _, row in df.iterrows():
        live.update(row.to_dict())
    for acc in (chunks, live):
        model = acc.fit()
        assert acc.n == len(df)
        assert model.terms == whole.terms
        # same least-squares problem: coefficients agree to rounding of the normal equations
        np.testing.assert_allclose(model.coefficients, whole.coefficients, rtol=1e-7, atol=1e-12)
        assert model.rms_fit == pytest.approx(whole.rms_fit, rel=1e-8)
        np.testing.assert_allclose(model.std_errors, whole.std_errors, rtol=1e-6)


def test_merge_of_two_accumulators_equals_one_pass():
    rng = np.random.default_rng(4)
    df = _design(rng, 90)
    df["CL"] = _truth(df) + rng.normal(0, 0.004, len(df))
    ranges = {f: RANGES[f] for f in RANGES}
    one = SufficientStatistics.for_factors(list(RANGES), "CL", 3, ranges=ranges, z_shift=0.5)
    one.update(df)
    a = SufficientStatistics.for_factors(list(RANGES), "CL", 3, ranges=ranges, z_shift=0.5)
    b = SufficientStatistics.for_factors(list(RANGES), "CL", 3, ranges=ranges, z_shift=0.5)
    a.update(df.iloc[:40])
    b.update(df.iloc[40:])
    a.merge(b)
    np.testing.assert_allclose(a.gram, one.gram, rtol=1e-12, atol=1e-9)


def test_mapping_back_to_physical_units_is_exact():
    # an exact cubic in x on [30, 50] (centre 40): scaled selection picks s, s^2, s^3 and the
    # expansion must reproduce the physical coefficients to rounding.
    x = np.linspace(30, 50, 41)
    y = 1.5 - 0.2 * x + 0.01 * x**2 - 1e-4 * x**3
    model = fit_mof(pd.DataFrame({"x": x, "y": y}), "y", ["x"], max_order=4, sigma_max2=1e-20)
    coef = dict(zip(map(str, model.terms), model.coefficients, strict=True))
    assert set(coef) == {"1", "x", "x^2", "x^3"}
    np.testing.assert_allclose(
        [coef["1"], coef["x"], coef["x^2"], coef["x^3"]], [1.5, -0.2, 0.01, -1e-4], rtol=1e-6
    )


def test_candidate_with_too_few_levels_is_skipped_not_fatal():
    # de at three levels: s^3 = s exactly, s^4 = s^2; selection must skip the collinear ones
    rng = np.random.default_rng(5)
    df = pd.DataFrame({"alpha": rng.uniform(0, 10, 60), "de": rng.choice([-10.0, 0.0, 10.0], 60)})
    df["Cm"] = 0.02 - 0.01 * df.alpha + 0.0004 * df.de**2 + rng.normal(0, 1e-3, 60)
    model = fit_mof(df, "Cm", ["alpha", "de"], max_order=4)
    assert {"1", "alpha", "de^2"} <= {str(t) for t in model.terms}


def test_mof_bad_input_is_one_line():
    df = pd.DataFrame({"alpha": [1.0, 2.0, np.nan, 4.0], "beta": 0.0, "CL": [1.0, 2, 3, 4]})
    with pytest.raises(BadInput, match="NaN or inf in alpha"):
        fit_mof(df, "CL", ["alpha"])
    with pytest.raises(BadInput, match="'beta' does not vary"):
        fit_mof(df.dropna(), "CL", ["alpha", "beta"])
    with pytest.raises(BadInput, match="no column 'gamma'"):
        fit_mof(df, "CL", ["gamma"])
    m = fit_mof(df, "CL", ["alpha"], exclude_nonfinite=True, max_order=1)
    assert m.n_points == 3 and m.info["n_excluded"] == 1
    with pytest.raises(BadInput, match="'CL' is not numeric"):
        fit_mof(df.assign(CL=["a", "b", "c", "d"]), "CL", ["alpha"], exclude_nonfinite=True)


def test_expansion_of_the_orthogonal_function_model_to_physical_terms_is_exact():
    rng = np.random.default_rng(12)
    df = _design(rng, 100)
    df["CL"] = _truth(df) + rng.normal(0, 0.004, len(df))
    model = fit_mof(df, "CL", ["alpha", "beta", "de"], max_order=3, prune=False)
    sel = model.info["selection"]
    basis_terms = model.info["candidates"]
    # the orthogonal-function model, fitted directly in the scaled factors
    centre = dict(zip(basis_terms["factors"], basis_terms["centre"], strict=True))
    half = dict(zip(basis_terms["factors"], basis_terms["half_range"], strict=True))
    scaled = pd.DataFrame({f: (df[f] - centre[f]) / half[f] for f in centre})
    funcs = [f.replace("s(", "").replace(")", "") for f in sel["orthogonal_functions"]]
    Xs = np.column_stack([parse_terms([f])[0].evaluate(scaled, len(df)) for f in funcs])
    theta_s, *_ = np.linalg.lstsq(Xs, df.CL.to_numpy(), rcond=None)
    expanded = dict(zip(sel["expanded_terms"], sel["expanded_coefficients"], strict=True))
    y_phys = sum(c * parse_terms([t])[0].evaluate(df, len(df)) for t, c in expanded.items())
    np.testing.assert_allclose(y_phys, Xs @ theta_s, rtol=1e-9, atol=1e-12)


def test_an_accumulator_takes_the_noise_from_the_replicates_pure_error():
    rng = np.random.default_rng(13)
    df = _design(rng, 30, replicates=4)
    for f in RANGES:
        df[f"{f}_set"] = df[f]
        df[f] = df[f] + rng.normal(0, 0.01, len(df))  # readbacks scatter about the setpoint
    df["CL"] = _truth(df) + rng.normal(0, 0.004, len(df))
    acc = SufficientStatistics.for_factors(list(RANGES), "CL", 3, ranges=RANGES)
    for start in range(0, len(df), 17):
        acc.update(df.iloc[start : start + 17])
    groups = ts.data.replicate_groups(df, list(RANGES))
    ss, dof = ts.data.pure_error(df.CL.to_numpy(), groups)
    assert dof == 90
    model = acc.fit(pure_error=(ss, dof))
    assert model.info["selection"]["noise_bound"]["source"] == "replicates"
    assert model.noise_sigma == pytest.approx(np.sqrt(ss / dof), rel=1e-12)
    assert model.info["df_pure_error"] == 90 and model.lack_of_fit["df_pe"] == 90
    assert acc.fit().noise_sigma is None  # no replicates given: no pure error


def test_mof_with_fewer_points_than_candidates_still_selects():
    rng = np.random.default_rng(14)
    df = _design(rng, 15)  # 20 cubic candidates in 3 factors
    df["CL"] = 0.1 + 0.08 * df.alpha + rng.normal(0, 0.004, len(df))
    model = fit_mof(df, "CL", ["alpha", "beta", "de"], max_order=3)
    assert {"1", "alpha"} <= {str(t) for t in model.terms}
    assert model.info["selection"]["noise_bound"]["source"] == "response variance"


def test_a_truth_sparse_in_physical_units_is_found_over_an_off_centre_range():
    # beta^3 over beta in [8, 34] deg (no beta or beta^2 in the truth): in the centred factor
    # it spreads over 1, s, s^2, s^3; the PSE local search over physical monomials must find
    # the three physical terms. Noise 0.002 against a beta^3 swing of 0.78: t ~ 300.
    hits = 0
    for seed in range(10):
        rng = np.random.default_rng(200 + seed)
        df = pd.DataFrame({"beta": rng.uniform(8, 34, 120), "de": rng.uniform(-14, 21, 120)})
        df["Cn"] = 0.05 + 2e-5 * df.beta**3 + 0.001 * df.de**2 + rng.normal(0, 0.002, 120)
        model = fit_mof(df, "Cn", ["beta", "de"], max_order=3)
        hits += {str(t) for t in model.terms} == {"1", "beta^3", "de^2"}
    assert hits >= 9


def test_degenerate_data_give_the_constant_model():
    rng = np.random.default_rng(15)
    flat = pd.DataFrame({"alpha": rng.uniform(0, 10, 30), "CL": np.full(30, 0.5)})
    two = pd.DataFrame({"alpha": [1.0, 2.0], "CL": [0.1, 0.2]})
    for df in (flat, two):
        assert [str(t) for t in fit_mof(df, "CL", ["alpha"], max_order=3).terms] == ["1"]
    from tunnelsid.model import fit_stepwise

    assert [str(t) for t in fit_stepwise(flat, "CL", factors=["alpha"]).terms] == ["1"]


def test_bonferroni_bound_keeps_weak_true_terms_that_5sigma_loses_without_aics_noise_terms():
    # noise 0.012: the weakest true term (alpha*de) has t ~ 5. Morelli's 25 sigma^2 bound
    # needs t > 7 and drops it; sigma_max^2 = sigma^2 (AIC, t > 1.4) lets noise terms in;
    # the Bonferroni bound (t > ~3.3 over 19 candidates) keeps the true ones only.
    outcome = {rule: [0, 0, 0] for rule in ("bonferroni", "5sigma", "sigma")}
    for seed in range(20):
        rng = np.random.default_rng(seed)
        df = _design(rng, 150)
        df["CL"] = _truth(df) + rng.normal(0, 0.012, len(df))
        for rule, tally in outcome.items():
            model = fit_mof(df, "CL", ["alpha", "beta", "de"], max_order=3, noise_bound=rule)
            missed, spurious = _recovery(model, TRUTH)
            tally[0] += missed == 0 and spurious <= 1
            tally[1] += missed > 0
            tally[2] += spurious
    assert outcome["bonferroni"][0] >= 18
    assert outcome["5sigma"][1] >= 15  # a true term lost in most fits
    assert outcome["sigma"][2] >= 20  # more than one noise term per fit on average


def test_two_level_factor_gets_its_linear_term_not_an_equal_higher_power():
    # at two levels de^2 and de are the same function given the constant; the lower order wins
    rng = np.random.default_rng(16)
    df = pd.DataFrame({"de": rng.choice([0.0, 10.0], 80), "alpha": rng.uniform(2, 20, 80)})
    df["Cm"] = 0.01 - 0.01 * df.de + 0.002 * df.alpha * df.de + 0.001 * df.alpha**2
    df["Cm"] += rng.normal(0, 1e-3, 80)
    model = fit_mof(df, "Cm", ["alpha", "de"], max_order=4)
    assert {str(t) for t in model.terms} == {"1", "de", "alpha^2", "alpha*de"}


def test_a_known_noise_sigma_replaces_the_weak_bound_of_a_small_unreplicated_test():
    # 26 points, 20 cubic candidates: no replicates and only 6 residual dof, so the bound falls
    # back to Morelli's response-variance bound (loses terms); the balance's known repeatability
    # restores the recovery
    found_default = found_known = 0
    for seed in range(10):
        rng = np.random.default_rng(seed)
        df = _design(rng, 26)
        df["CL"] = _truth(df) + rng.normal(0, 0.002, len(df))
        default = fit_mof(df, "CL", ["alpha", "beta", "de"], max_order=3)
        known = fit_mof(df, "CL", ["alpha", "beta", "de"], max_order=3, noise_sigma=0.002)
        assert default.info["selection"]["noise_bound"]["source"] == "response variance"
        assert known.info["selection"]["noise_bound"]["source"] == "given noise sigma"
        found_default += _recovery(default, TRUTH) == (0, 0)
        found_known += _recovery(known, TRUTH)[0] == 0 and _recovery(known, TRUTH)[1] <= 1
    assert found_known >= 9 and found_default <= 2
