"""The term syntax of CONVENTIONS: parsed (never eval'd), printed canonically, evaluated."""

import numpy as np
import pandas as pd
import pytest
import xarray as xr

from tunnelsid.errors import BadInput
from tunnelsid.terms import (
    design_matrix,
    model_terms,
    parse_term,
    parse_terms,
    polynomial_terms,
)


@pytest.mark.parametrize(
    "text, printed",
    [
        ("1", "1"),
        ("alpha", "alpha"),
        ("alpha^2", "alpha^2"),
        ("alpha*beta", "alpha*beta"),
        ("alpha^2*de", "alpha^2*de"),
        ("alpha*alpha", "alpha^2"),
        ("max(alpha-12,0)^2", "max(alpha-12,0)^2"),
        ("max(alpha - 12.5, 0)", "max(alpha-12.5,0)"),
        ("max(alpha+4,0)", "max(alpha+4,0)"),
        ("max(12-alpha,0)^3", "max(12-alpha,0)^3"),
        ("sweep*max(alpha-10,0)", "sweep*max(alpha-10,0)"),
    ],
)
def test_terms_print_in_the_conventions_form(text, printed):
    assert str(parse_term(text)) == printed
    assert parse_term(printed) == parse_term(text)


def test_term_equality_ignores_factor_order():
    assert parse_term("alpha*de") == parse_term("de*alpha")
    assert hash(parse_term("alpha^2*beta")) == hash(parse_term("beta*alpha^2"))
    assert parse_term("alpha") != parse_term("alpha^2")


def test_comma_inside_parentheses_does_not_split_a_term_list():
    terms = parse_terms("1,alpha,max(alpha-12,0)^2,sweep*max(alpha-10,0)")
    assert [str(t) for t in terms] == ["1", "alpha", "max(alpha-12,0)^2", "sweep*max(alpha-10,0)"]


@pytest.mark.parametrize(
    "bad",
    [
        "",
        "alpha^0",
        "alpha^-1",
        "alpha**2",
        "__import__('os')",
        "alpha+beta",
        "max(alpha,0)",
        "alpha^1.5",
        "(alpha",
        "alpha)",
    ],
)
def test_bad_terms_are_one_line_errors(bad):
    with pytest.raises(BadInput) as err:
        parse_term(bad)
    assert "\n" not in str(err.value)


def test_duplicate_terms_in_a_list_are_refused():
    with pytest.raises(BadInput, match="twice"):
        parse_terms("alpha,beta,alpha")


def test_evaluation_on_frames_datasets_and_dicts_agrees():
    a = np.array([-4.0, 0.0, 10.0, 14.0, 20.0])
    b = np.array([1.0, -2.0, 3.0, 0.5, -1.0])
    terms = parse_terms("1,alpha^2*beta,max(alpha-12,0)^2,max(12-alpha,0)")
    expected = np.column_stack(
        [np.ones(5), a**2 * b, np.maximum(a - 12, 0) ** 2, np.maximum(12 - a, 0)]
    )
    frame = pd.DataFrame({"alpha": a, "beta": b})
    ds = xr.Dataset({"alpha": ("point", a), "beta": ("point", b)})
    for data in (frame, ds, {"alpha": a, "beta": b}):
        np.testing.assert_array_equal(design_matrix(terms, data), expected)


def test_a_missing_column_names_the_column():
    with pytest.raises(BadInput, match="'de'"):
        parse_term("de").evaluate({"alpha": np.zeros(3)})


def test_polynomial_space_counts_match_combinatorics():
    # number of monomials of total order <= d in k variables is C(k + d, d)
    from math import comb

    for k, d in [(1, 4), (2, 3), (3, 2), (5, 4)]:
        names = [f"x{i}" for i in range(k)]
        assert len(polynomial_terms(names, d)) == comb(k + d, d)
    capped = polynomial_terms(["alpha", "de"], 3, per_factor={"de": 1})
    assert all(t.power_of("de") <= 1 for t in capped)
    assert "alpha^3" in [str(t) for t in capped]


def test_named_models():
    assert [str(t) for t in model_terms(["a", "b"], "linear")] == ["1", "a", "b"]
    assert [str(t) for t in model_terms(["a", "b"], "interaction")] == ["1", "a", "b", "a*b"]
    assert len(model_terms(["a", "b", "c"], "quadratic")) == 10
    assert len(model_terms(["a", "b", "c"], "cubic")) == 20
    assert [str(t) for t in model_terms(["a"], ["1", "a^2"])] == ["1", "a^2"]
    with pytest.raises(BadInput, match="quartic"):
        model_terms(["a"], "quartic")


def test_scanned_knots_print_short_and_read_back_as_the_same_term():
    from tunnelsid.terms import Factor, Term

    t = Term((Factor("alpha", 1, 3.8000000000000003, 1),))
    assert str(t) == "max(alpha-3.8,0)"
    assert parse_term(str(t)) == t
    assert str(Term((Factor("T0", 1, 297.15000000000003, -1),))) == "max(297.15-T0,0)"


def test_one_evaluator_gives_the_same_values_on_few_rows_many_rows_and_grid_tables():
    from tunnelsid.terms import CompiledTerms, hinge

    terms = parse_terms(["1", "alpha", "alpha^2*de", "max(alpha-4,0)^2*de", "max(2-de,0)^3"])
    rng = np.random.default_rng(0)
    data = {"alpha": rng.uniform(-4, 20, 300), "de": rng.uniform(-10, 10, 300)}
    a, d = data["alpha"], data["de"]
    expected = np.column_stack(
        [np.ones(300), a, a**2 * d, np.maximum(a - 4, 0) ** 2 * d, np.maximum(2 - d, 0) ** 3]
    )
    compiled = CompiledTerms(terms)
    many = compiled.evaluate(data)  # one in-place product per term
    few = np.vstack(
        [compiled.evaluate({k: v[i : i + 10] for k, v in data.items()}) for i in range(0, 300, 10)]
    )
    np.testing.assert_allclose(many, expected, rtol=1e-13, atol=1e-12)
    np.testing.assert_allclose(few, many, rtol=1e-13, atol=1e-12)  # one product per base
    # a term is the product of its variables' parts (grids use these tables)
    parts = compiled.univariate("alpha", a) * compiled.univariate("de", d)
    np.testing.assert_allclose(parts, many, rtol=1e-13, atol=1e-12)
    # coded units: knots coded like the data, u = (x - 8) / 12
    coded = CompiledTerms(terms, {"alpha": (8.0, 12.0)})
    u = (a - 8.0) / 12.0
    np.testing.assert_allclose(
        coded.evaluate(data)[:, 3], hinge(u, -4 / 12, 1) ** 2 * d, rtol=1e-12
    )
    assert hinge(3.0, 5.0, -1) == 2.0 and hinge(3.0, 5.0, 1) == 0.0
