"""The experiment-design stage: test matrices and their figures of merit."""

from __future__ import annotations

import numpy as np
import pytest

import tunnelsid as ts
from tunnelsid.design import design
from tunnelsid.errors import BadInput


def spec(kind: str, factors: dict | None = None, **design_keys) -> dict:
    factors = factors or {
        "alpha": {"range": [-4.0, 20.0], "units": "deg"},
        "beta": {"range": [-10.0, 10.0], "units": "deg"},
        "de": {"range": [-10.0, 10.0], "units": "deg"},
    }
    return {"factors": factors, "design": {"kind": kind, "seed": 3, **design_keys}}


def test_two_level_factorial_is_d_and_g_optimal_for_the_linear_model():
    # X'X = N I for the 2^k factorial; the continuous optimum has M* = I (equivalence
    # theorem: f'f = p at every vertex), so both efficiencies are exactly 1.
    d = design(spec("full-factorial", model="linear"))
    f = d.figures
    assert f["n_runs"] == 8
    assert f["d_efficiency"] == pytest.approx(1.0, abs=1e-9)
    assert f["g_efficiency"] == pytest.approx(1.0, abs=1e-9)
    assert f["max_vif"] == pytest.approx(1.0, abs=1e-12)
    assert f["condition_number"] == pytest.approx(1.0, abs=1e-12)
    # average variance over the cube: trace((X'X)^-1 M_R) = (1 + 3 * 1/3) / 8
    assert f["i_criterion"] == pytest.approx(2.0 / 8.0, rel=1e-12)


def test_package_function_and_module_both_build_designs():
    d = ts.design(spec("full-factorial", model="linear"))
    assert len(d.matrix) == 8
    import tunnelsid.design

    assert len(tunnelsid.design(spec("full-factorial", model="linear"), replicates=1).matrix) == 16


def test_face_centred_ccd_vifs_match_the_hand_computation():
    # k = 3 face-centred CCD, one centre point: 15 runs. Each squared column is 1 at 8 cube
    # + 2 axial runs: mean 2/3, variance 10/15 - 4/9 = 2/9; two squared columns share the 8
    # cube runs: covariance 8/15 - 4/9 = 4/45, correlation r = 0.4. The VIF of one of three
    # equicorrelated columns is (1 + r) / ((1 - r)(1 + 2r)) = 1.4 / 1.08; linear and
    # interaction columns are orthogonal to everything (VIF 1).
    d = design(spec("ccd", ccd_type="face-centred", center_points=1, model="quadratic"))
    v = d.figures["vif"]
    assert d.figures["n_runs"] == 15
    for name in ("alpha^2", "beta^2", "de^2"):
        assert v[name] == pytest.approx(1.4 / 1.08, rel=1e-10)
    for name in ("alpha", "beta", "de", "alpha*beta", "alpha*de", "beta*de"):
        assert v[name] == pytest.approx(1.0, rel=1e-10)


@pytest.mark.parametrize(("k", "certified"), [(2, 0.4746), (3, 0.4745), (4, 0.4886)])
def test_continuous_quadratic_d_optimum_matches_the_certified_values(k, certified):
    # modeling.md: det(M*)^(1/p) for the full quadratic on [-1,1]^k, given to 4 decimals,
    # so agreement to 1e-4 (plus the algorithm's certified gap, < 1e-4) is the test.
    from tunnelsid.design.coded import compile_terms
    from tunnelsid.design.merit import d_optimum
    from tunnelsid.design.space import space_from_spec
    from tunnelsid.terms import model_terms

    names = [f"x{i}" for i in range(k)]
    space = space_from_spec({n: {"range": [0.0, 1.0]} for n in names})
    model = compile_terms(model_terms(names, "quadratic"), space)
    opt = d_optimum(model, space)
    assert opt.gap < 1e-4
    assert np.exp(opt.logdet / model.p) == pytest.approx(certified, abs=1.5e-4)


def test_latin_hypercube_puts_one_point_in_every_stratum_of_every_factor():
    n = 17
    d = design(spec("lhs", runs=n, model="linear"))
    for name, (lo, hi) in d.factors.ranges.items():
        x = d.matrix[name].to_numpy()
        strata = np.floor((x - lo) / (hi - lo) * n).astype(int)
        assert sorted(strata) == list(range(n))


def test_latin_hypercube_is_more_maximin_than_a_random_one():
    from scipy.spatial.distance import pdist

    d = design(spec("lhs", runs=20, model="linear"))
    rng = np.random.default_rng(0)
    rand = [
        pdist(np.column_stack([rng.permutation(20) for _ in range(3)]) / 20).min()
        for _ in range(50)
    ]
    U = d.coded
    assert pdist((U + 1) / 2).min() > np.quantile(rand, 0.9)


def test_optimal_design_honours_every_constraint_at_every_run():
    s = spec(
        "d-optimal",
        runs=16,
        model="quadratic",
        constraints=["abs(beta) <= 4 if alpha >= 12", "alpha + de <= 22"],
    )
    d = design(s)
    m = d.matrix
    assert (np.abs(m.beta[m.alpha >= 12]) <= 4 + 1e-9).all()
    assert (m.alpha + m.de <= 22 + 1e-9).all()
    # the optimum uses the region: some runs sit on the cut corner
    assert np.isclose(m.alpha + m.de, 22, atol=1e-6).any()
    assert d.figures["i_moments"].startswith("quasi-random")
    assert 0 < d.figures["d_efficiency"] <= 1.0


def test_sobol_points_respect_constraints_and_the_region_cut():
    d = design(spec("sobol", runs=32, model="linear", constraints=["alpha + 2*beta <= 10"]))
    m = d.matrix
    assert len(m) == 32
    assert (m.alpha + 2 * m.beta <= 10 + 1e-9).all()


def test_same_seed_same_matrix_other_seed_other_order():
    f = {"alpha": {"range": [-4.0, 20.0]}, "beta": {"range": [-10.0, 10.0]}}
    s = spec("d-optimal", f, runs=9, model="quadratic")
    a, b = design(s), design(s)
    assert a.matrix.equals(b.matrix)
    s2 = spec("d-optimal", f, runs=9, model="quadratic")
    s2["design"]["seed"] = 4
    assert not design(s2).matrix.equals(a.matrix)


def test_split_plot_keeps_each_whole_plot_contiguous_and_hard_factor_constant():
    factors = {
        "alpha": {"range": [-4.0, 20.0]},
        "beta": {"range": [-10.0, 10.0]},
        "flap": {"range": [0.0, 30.0], "levels": [0.0, 15.0, 30.0], "hard_to_change": True},
    }
    d = design(spec("full-factorial", factors, levels=3, replicates=1, model="quadratic"))
    m = d.matrix
    assert "whole_plot" in m
    # each whole plot occupies one unbroken stretch of the run order
    changes = np.count_nonzero(np.diff(m.whole_plot.to_numpy()))
    assert changes == m.whole_plot.nunique() - 1
    assert (m.groupby("whole_plot").flap.nunique() == 1).all()
    # 3 configurations x 2 replicates = 6 whole plots, so only 5 configuration changes
    assert m.whole_plot.nunique() == 6


def test_optimal_split_plot_moves_the_hard_factor_per_whole_plot_only():
    factors = {
        "alpha": {"range": [-4.0, 20.0]},
        "beta": {"range": [-10.0, 10.0]},
        "flap": {"range": [0.0, 30.0], "hard_to_change": True},
    }
    d = design(spec("d-optimal", factors, runs=16, whole_plots=4, model="quadratic"))
    m = d.matrix
    assert m.whole_plot.nunique() == 4
    assert (m.groupby("whole_plot").flap.nunique() == 1).all()
    assert np.count_nonzero(np.diff(m.whole_plot.to_numpy())) == 3
    # whole-plot terms 1, flap, flap^2 leave 4 - 3 = 1 df for whole-plot error
    assert d.figures["whole_plots"] == 4 and d.figures["df_whole_plot_error"] == 1


def test_replicates_blocks_and_check_standards_at_block_start_and_end():
    d = design(
        spec("ccd", ccd_type="face-centred", replicates=1, blocks=2, check_standard={"alpha": 0})
    )
    m = d.matrix
    assert len(m) == 2 * 14 + 4
    for _, blk in m.groupby("block"):
        assert blk.check_standard.iloc[0] == 1 and blk.check_standard.iloc[-1] == 1
        assert blk.check_standard.iloc[1:-1].sum() == 0
        assert (blk[blk.check_standard == 1][["alpha", "beta", "de"]].to_numpy() == [0, 0, 0]).all()
    # one replicate per block: each block holds every design point once
    design_runs = m[m.check_standard == 0]
    assert (design_runs.groupby("block").point.nunique() == 14).all()
    # 14 points twice + 4 check standards: pure-error df = 32 - 15 distinct points
    assert d.figures["df_pure_error"] == 32 - 15
    assert set(m.replicate[m.check_standard == 1]) == {0, 1, 2, 3}
    assert m.run_order.tolist() == list(range(1, 33))


def test_blocking_without_replicates_keeps_block_effects_orthogonal_to_a_factorial():
    # a 2^3 factorial in 2 blocks: the best split confounds blocks with alpha*beta*de only,
    # so every main effect and two-factor interaction is balanced within each block.
    d = design(spec("full-factorial", blocks=2, model="interaction"))
    m = d.matrix
    for _, blk in m.groupby("block"):
        assert len(blk) == 4
        for name in ("alpha", "beta", "de"):
            assert blk[name].mean() == pytest.approx(m[name].mean())


def test_travel_order_shortens_travel_and_reports_its_cost_in_randomisation():
    d = design(spec("full-factorial", levels=3, model="quadratic", order="travel"))
    order = d.info["order"]
    assert order["method"] == "travel"
    # 27 grid points one coded unit apart: no path beats 26 moves of one unit (axes move
    # together, so a move costs its largest coded step); a random order needs ~40
    assert order["travel"] == pytest.approx(26.0)
    assert order["travel_random_mean"] > 35
    assert abs(order["max_rank_correlation"]["rho"]) > 0.3
    r = design(spec("full-factorial", levels=3, model="quadratic"))
    assert abs(r.info["order"]["max_rank_correlation"]["rho"]) < abs(
        order["max_rank_correlation"]["rho"]
    )


def test_fractional_factorial_resolution_from_generators_and_from_search():
    f5 = {n: {"range": [0.0, 1.0]} for n in ("a", "b", "c", "d", "e")}
    half = design(spec("fractional-factorial", f5, runs=16))
    assert half.info["resolution"] == 5 and half.figures["n_runs"] == 16
    quarter = design(spec("fractional-factorial", f5, generators=["D = AB", "E = AC"]))
    assert quarter.info["resolution"] == 3
    assert sorted(quarter.info["defining_relation"]) == sorted(["a*b*d", "a*c*e", "b*c*d*e"])
    # generated columns equal the products they alias
    m = quarter.coded
    assert np.array_equal(m[:, 3], m[:, 0] * m[:, 1])


def test_rotatable_ccd_axial_distance_and_inscribed_stays_in_range():
    d = design(spec("ccd", ccd_type="inscribed", center_points=2))
    assert d.info["axial_distance"] == pytest.approx(8**0.25)
    assert np.abs(d.coded).max() == pytest.approx(1.0)
    with pytest.raises(BadInput, match="outside its range"):
        design(spec("ccd", ccd_type="circumscribed"))
    f = {
        "alpha": {"range": [0.0, 10.0], "limits": [-5.0, 15.0]},
        "beta": {"range": [-5, 5], "limits": [-10, 10]},
    }
    c = design(spec("ccd", f, ccd_type="circumscribed", center_points=1))
    assert c.matrix.alpha.max() == pytest.approx(5 + 5 * 4**0.25)


def test_box_behnken_three_factors():
    d = design(spec("box-behnken", center_points=3))
    assert d.figures["n_runs"] == 15
    assert (np.sum(d.coded == 0, axis=1)[:12] >= 1).all()


def test_i_optimal_15_runs_beats_the_face_centred_ccd_with_one_centre_point():
    f = {n: {"range": [-1.0, 1.0]} for n in ("a", "b", "c")}
    fcd = design(spec("ccd", f, ccd_type="face-centred", center_points=1))
    iopt = design(spec("i-optimal", f, runs=15, model="quadratic"))
    assert iopt.figures["i_criterion"] <= fcd.figures["i_criterion"] * (1 + 1e-9)
    # I-optimal designs put weight on the centre
    assert (np.abs(iopt.coded).max(axis=1) < 0.5).sum() >= 1


def test_augment_adds_runs_where_the_variance_is_highest():
    from tunnelsid.design import augment

    d = design(spec("d-optimal", runs=10, model="quadratic"))
    new = augment(d.matrix, d, 4, "d")
    assert len(new) == 4
    assert new.run_order.tolist() == [len(d.matrix) + i for i in range(1, 5)]
    assert (new.block == d.matrix.block.max() + 1).all()
    both = np.vstack([d.coded, d.factors.code(new[d.factors.names].to_numpy())])
    from tunnelsid.design.coded import compile_terms

    model = compile_terms(d.terms, d.factors)
    F0, F1 = model(d.coded), model(both)
    assert np.linalg.slogdet(F1.T @ F1)[1] > np.linalg.slogdet(F0.T @ F0)[1]
    # the first new run sits where the old matrix predicted worst, near its max variance
    assert new.variance_before.max() >= 0.5 * d.figures["max_prediction_variance"]


def test_power_grows_with_replicates_and_runs_needed_reaches_the_target():
    base = spec(
        "ccd", ccd_type="face-centred", center_points=2, power={"effect": 0.01, "sigma": 0.006}
    )
    p0 = design(base).figures["power"]
    base["design"]["replicates"] = 1
    p1 = design(base).figures["power"]
    assert p1["min"] > p0["min"]
    assert 0 < p0["min"] < p0["by_term"]["alpha"] <= 1
    # replicating the design halves every coefficient variance exactly, so the 32-run power
    # meets the target exactly when runs_needed (computed for scaled copies) is <= 32
    assert p0["min"] < p0["target"] and p0["runs_needed"] > 16
    assert (p1["min"] >= p1["target"]) == (p0["runs_needed"] <= 32)
    assert p1["runs_needed"] == p0["runs_needed"]


def test_matrix_saves_as_csv_and_netcdf(tmp_path):
    from tunnelsid.data import load

    d = design(spec("ccd", ccd_type="face-centred", replicates=1))
    d.save(tmp_path / "m.csv")
    d.save(tmp_path / "m.nc")
    csv = load(tmp_path / "m.csv")
    nc = load(tmp_path / "m.nc")
    assert np.allclose(csv["alpha"].values, d.matrix.alpha)
    assert np.allclose(nc["alpha"].values, d.matrix.alpha)
    assert nc["alpha"].attrs["units"] == "degree"
    cols = list(d.matrix.columns)
    assert cols[:6] == ["alpha", "beta", "de", "run_order", "block", "replicate"]


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"factors": {"alpha": {"range": [5.0, 5.0]}}}, "empty range"),
        ({"design": {"kind": "taguchi"}}, "unknown kind"),
        ({"design": {"kind": "d-optimal", "runs": 4, "model": "quadratic"}}, "fewer runs"),
        ({"design": {"kind": "d-optimal", "constraints": ["alpha >= 30"]}}, "no setting"),
        ({"design": {"kind": "d-optimal", "centre_point": 1}}, "unknown key"),
        ({"design": {"kind": "d-optimal", "model": "alpha,gamma"}}, "not a factor"),
        ({"design": {"kind": "ccd", "runs": 20}}, "this ccd design has 14 runs"),
        ({"design": {"kind": "d-optimal", "power": {"effect": 0.1}}}, "power.sigma"),
    ],
)
def test_bad_specs_raise_one_line_bad_input(change, message):
    s = spec("d-optimal")
    for key, val in change.items():
        if key == "factors":
            s["factors"] = {**s["factors"], **val}
        else:
            s["design"] = {"seed": 1, **val}
    with pytest.raises(BadInput, match=message) as exc:
        design(s)
    assert "\n" not in str(exc.value)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("alpha*beta <= 3", "not linear"),
        ("alpha + gamma <= 3", "not a factor"),
        ("abs(beta) >= 3", "not a convex"),
        ("alpha == 3", "equality"),
        ("alpha <= 3 <= 5", "one comparison"),
        ("alpha + <= 4", "unexpected"),
    ],
)
def test_constraint_text_errors_name_the_problem(text, message):
    with pytest.raises(BadInput, match=message):
        design(spec("d-optimal", runs=12, constraints=[text]))


def test_constraint_parser_reads_linear_forms_in_natural_units():
    from tunnelsid.design.space import parse_constraint, space_from_spec

    space = space_from_spec(spec("d-optimal")["factors"])
    c = parse_constraint("2*alpha - (beta + 4)/2 >= -3 if de > 0", space.factors)
    X = np.array([[0.0, 0.0, 5.0], [-4.0, 10.0, 5.0], [-4.0, 10.0, -5.0]])
    # 2*0 - 2 = -2 >= -3 holds; 2*(-4) - 7 = -15 fails where de > 0, holds where de < 0
    assert c.satisfied(space.code(X)).tolist() == [True, False, True]


def test_levels_too_few_for_the_model_are_refused():
    f = {"alpha": {"range": [0.0, 10.0], "levels": 2}, "beta": {"range": [0.0, 5.0]}}
    with pytest.raises(BadInput):
        design(spec("d-optimal", f, runs=10, model="quadratic"))


def test_discrete_levels_are_honoured_by_optimal_designs():
    f = {
        "alpha": {"range": [0.0, 12.0], "levels": [0.0, 4.0, 8.0, 12.0]},
        "beta": {"range": [-5.0, 5.0]},
    }
    d = design(spec("i-optimal", f, runs=12, model="quadratic"))
    assert set(d.matrix.alpha) <= {0.0, 4.0, 8.0, 12.0}
    assert d.figures["i_moments"] == "exact"


def test_spec_as_toml_text_and_as_path_and_factors_inside_design(tmp_path):
    text = (
        "[factors.alpha]\nrange = [0.0, 10.0]\n[factors.beta]\nrange = [-5.0, 5.0]\n"
        '[design]\nkind = "ccd"\nccd_type = "face-centred"\ncenter_points = 2\n'
    )
    a = design(text)
    path = tmp_path / "s.toml"
    path.write_text(text)
    b = design(str(path))
    nested = {
        "design": {
            "kind": "ccd",
            "ccd_type": "face-centred",
            "center_points": 2,
            "factors": {"alpha": {"range": [0.0, 10.0]}, "beta": {"range": [-5.0, 5.0]}},
        }
    }
    c = design(nested)
    assert a.matrix.equals(b.matrix) and a.matrix.equals(c.matrix)
    with pytest.raises(BadInput, match="no such file"):
        design(str(tmp_path / "missing.toml"))


def test_one_factor_at_a_time_sweeps_hold_the_others_at_baseline():
    f = {"alpha": {"range": [-4.0, 20.0], "baseline": 0.0}, "beta": {"range": [-10.0, 10.0]}}
    d = design(spec("ofat", f, points_per_sweep=5, model="linear"))
    m = d.matrix
    assert len(m) == 10 and d.info["order"]["method"] == "standard"
    alpha_sweep, beta_sweep = m.iloc[:5], m.iloc[5:]
    assert alpha_sweep.alpha.tolist() == [-4.0, 2.0, 8.0, 14.0, 20.0]
    assert (alpha_sweep.beta == 0.0).all()
    assert beta_sweep.beta.tolist() == [-10.0, -5.0, 0.0, 5.0, 10.0]
    assert (beta_sweep.alpha == 0.0).all()


def test_hinge_terms_in_an_explicit_model_get_runs_on_both_sides_of_the_knot():
    f = {"alpha": {"range": [-4.0, 20.0]}}
    d = design(spec("d-optimal", f, runs=8, model=["1", "alpha", "max(alpha-12,0)"]))
    a = d.matrix.alpha
    assert (a < 12).any() and (a > 12).any()
    assert 0 < d.figures["d_efficiency"] <= 1 + 1e-12


def test_i_augmentation_lowers_the_average_prediction_variance():
    from tunnelsid.design import augment
    from tunnelsid.design.coded import compile_terms
    from tunnelsid.design.merit import region

    d = design(spec("d-optimal", runs=11, model="quadratic"))
    new = augment(d.matrix, d, 3, criterion="i")
    model = compile_terms(d.terms, d.factors)
    W = region(model, d.factors).moments
    both = np.vstack([d.coded, d.factors.code(new[d.factors.names].to_numpy())])

    def avg_var(U):
        F = model(U)
        return np.trace(np.linalg.solve(F.T @ F, W))

    assert avg_var(both) < avg_var(d.coded)
    assert avg_var(both) < d.figures["i_criterion"] * 11 / 14 * 1.05


def test_assess_scores_a_legacy_polar_set_against_the_optimal_matrix():
    from tunnelsid.design import assess

    f = {"alpha": {"range": [-4.0, 20.0]}, "beta": {"range": [-10.0, 10.0]}}
    polars = design(
        spec("ofat", f, polar="alpha", points_per_sweep=7, model="quadratic")
    ).matrix  # beta sweeps at 7 values: 49 runs
    opt = design(spec("d-optimal", f, runs=len(polars), model="quadratic"))
    legacy = assess(polars[["alpha", "beta"]], opt)
    assert legacy["n_runs"] == 49 and legacy["n_outside_region"] == 0
    assert legacy["d_efficiency"] < opt.figures["d_efficiency"]
    # same matrix, same figures as the design that made it
    again = assess(opt.matrix, opt)
    assert again["d_efficiency"] == pytest.approx(opt.figures["d_efficiency"], rel=1e-9)
    assert again["i_criterion"] == pytest.approx(opt.figures["i_criterion"], rel=1e-9)
