"""Databases from partitioned models, indicial models and increments over imported tables."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from tunnelsid.database import (
    IncrementModel,
    build_database,
    export,
    fit_increment,
    load_model,
    load_prior,
)
from tunnelsid.errors import BadInput
from tunnelsid.model import fit_terms


# -- partitioned models -----------------------------------------------------------------
def test_partitioned_model_evaluates_region_by_region_with_the_union_of_boxes_as_support():
    partitioned = pytest.importorskip("tunnelsid.model.partitioned")
    rng = np.random.default_rng(5)
    a = np.r_[-4.0, 24.0, rng.uniform(-4, 24, 398)]  # data reach both ends of the range
    df = pd.DataFrame({"alpha": a, "de": rng.uniform(-10, 10, 400)})
    # a stall at 12 deg: two different polynomials below and above
    df["CL"] = np.where(a < 12, 0.08 * a, 0.96 + 0.01 * (a - 12) - 0.002 * (a - 12) ** 2)
    df["CL"] += 0.01 * df.de + rng.normal(0, 1e-3, 400)
    model = partitioned.fit_partitioned(
        df, "CL", [{"alpha": [-4, 12]}, {"alpha": [12, 24]}], terms=["1", "alpha", "alpha^2", "de"]
    )
    grid = {"grid": {"alpha": {"start": -8, "stop": 28, "step": 2}, "de": {"values": [0, 5]}}}
    db = build_database([model], grid)
    cells = pd.DataFrame(
        {"alpha": np.repeat(db.alpha.values, 2), "de": np.tile(db.de.values, db.alpha.size)}
    )
    np.testing.assert_allclose(db.CL.values.ravel(), model.predict(cells), rtol=1e-13)
    lo, hi = model.interval(cells, 0.95, "prediction")
    np.testing.assert_allclose(db.CL_lower.values.ravel(), lo, rtol=1e-13)
    # support: the union of the two regions' data ranges, joined at the shared bound 12
    flagged = db.alpha.values[db.extrapolated.isel(de=0).values == 1]
    assert set(flagged) == {-8.0, -6.0, 26.0, 28.0}
    assert (
        model.regions[0].model.ranges["alpha"][1] < 12 < model.regions[1].model.ranges["alpha"][0]
    )
    # and the JSON round trip through load_model
    again = load_model(json.dumps(model.to_json()))
    np.testing.assert_allclose(build_database([again], grid).CL, db.CL, rtol=1e-15)


# -- indicial models ----------------------------------------------------------------------
INDICIAL_JSON = {
    "response": "CL",
    "l": 0.5,
    "V": 30.0,
    "static": {"terms": ["1", "alpha"], "coefficients": [0.1, 0.08]},
    "a": {"terms": ["1", "alpha"], "coefficients": [0.02, 0.001]},
    "b": {"terms": ["1"], "coefficients": [12.0]},
    "q": {"terms": ["1", "alpha^2"], "coefficients": [3.0, -0.01]},
    "rms_fit": 0.001,
}


def test_indicial_model_tables_broadcast_on_the_grid_and_give_the_static_value():
    pytest.importorskip("tunnelsid.model.indicial")
    model = load_model(json.dumps(INDICIAL_JSON))
    grid = {"grid": {"alpha": {"values": [0.0, 5.0, 10.0]}, "beta": {"values": [-5.0, 5.0]}}}
    db = build_database([model], grid)
    alpha = db.alpha.values
    np.testing.assert_allclose(db.CL_a.isel(beta=1), 0.02 + 0.001 * alpha)
    np.testing.assert_allclose(db.CL_b.isel(beta=0), 12.0)
    np.testing.assert_allclose(db.CL_q.isel(beta=0), 3.0 - 0.01 * alpha**2)
    np.testing.assert_allclose(db.CL.isel(beta=0), 0.1 + 0.08 * alpha)  # from the static part
    assert db.CL_a.dims == ("alpha", "beta") and db.CL_b.attrs["units"] == "1/s"


def test_static_model_wins_over_the_indicial_static_part():
    pytest.importorskip("tunnelsid.model.indicial")
    rng = np.random.default_rng(1)
    df = pd.DataFrame({"alpha": rng.uniform(0, 10, 50)})
    df["CL"] = 0.2 + 0.07 * df.alpha + rng.normal(0, 1e-3, 50)
    static = fit_terms(df, "CL", ["1", "alpha"])
    grid = {"grid": {"alpha": {"values": [0.0, 5.0, 10.0]}}}
    db = build_database([static, load_model(json.dumps(INDICIAL_JSON))], grid)
    np.testing.assert_allclose(db.CL, static.predict({"alpha": db.alpha.values}))
    np.testing.assert_allclose(db.CL_static, 0.1 + 0.08 * db.alpha)


def test_indicial_model_needs_an_alpha_grid():
    pytest.importorskip("tunnelsid.model.indicial")
    with pytest.raises(BadInput, match="needs \\[grid.alpha\\]"):
        build_database(
            [load_model(json.dumps(INDICIAL_JSON))], {"grid": {"beta": {"values": [0, 1]}}}
        )


# -- increments over imported tables --------------------------------------------------------
def old_table_model() -> object:
    """The trusted old database's CL(alpha, de): a model of an older campaign."""
    rng = np.random.default_rng(2)
    df = pd.DataFrame({"alpha": rng.uniform(-4, 20, 200), "de": rng.uniform(-10, 10, 200)})
    df["CL"] = 0.1 + 0.08 * df.alpha - 0.001 * df.alpha**2 + 0.01 * df.de
    df["CL"] += rng.normal(0, 1e-4, 200)
    return fit_terms(df, "CL", ["1", "alpha", "alpha^2", "de"])


TABLE_GRID = {
    "grid": {
        "alpha": {"start": -4, "stop": 20, "step": 2},
        "de": {"start": -10, "stop": 10, "step": 5},
    },
    "reference": {"S": 0.5, "b": 1.5, "c": 0.35},
}


def new_tunnel_points(table_db, n: int = 80, seed: int = 7, noise: float = 1e-3):
    """New points at grid nodes (where every table format is exact): table + hidden effect."""
    rng = np.random.default_rng(seed)
    ia = rng.integers(0, table_db.sizes["alpha"], n)
    ie = rng.integers(0, table_db.sizes["de"], n)
    df = pd.DataFrame({"alpha": table_db.alpha.values[ia], "de": table_db.de.values[ie]})
    table = table_db.CL.values[ia, ie]
    df["CL"] = table + 0.02 - 0.0004 * df.alpha * df.de + rng.normal(0, noise, n)
    return df


@pytest.fixture(scope="module")
def table_db():
    return build_database([old_table_model()], TABLE_GRID)


@pytest.mark.parametrize("fmt, suffix", [("netcdf", ".nc"), ("jsbsim", ".xml"), ("daveml", ".dml")])
def test_increment_over_an_imported_table_recovers_the_hidden_effect(
    tmp_path, table_db, fmt, suffix
):
    if fmt == "daveml":
        pytest.importorskip("tunnelsid.database.daveml")
    path = export(table_db, fmt, tmp_path / f"old{suffix}")
    prior = load_prior(path)
    assert "CL" in prior.responses and set(prior.inputs) >= {"alpha", "de"}
    data = new_tunnel_points(table_db)
    model = fit_increment(data, prior, "CL", ["1", "alpha*de"])
    coef = dict(zip(map(str, model.terms), model.increment.coefficients, strict=True))
    se = dict(zip(map(str, model.terms), model.increment.std_errors, strict=True))
    # the increment is estimated from 80 points with noise 1e-3: within 4 standard errors
    assert abs(coef["1"] - 0.02) < 4 * se["1"]
    assert abs(coef["alpha*de"] + 0.0004) < 4 * se["alpha*de"]
    assert model.increment.rms_fit < 1.5e-3  # the table explains everything else
    # C = table + increment, at the tunnel points
    np.testing.assert_allclose(
        model.predict(data), prior(data)["CL"] + model.increment.predict(data), rtol=1e-14
    )


def test_increment_model_builds_a_database_and_round_trips_as_json(tmp_path, table_db):
    path = export(table_db, "netcdf", tmp_path / "old.nc")
    data = new_tunnel_points(table_db)
    model = fit_increment(data, path, "CL", ["1", "alpha*de"])
    grid = {"grid": {"alpha": {"values": [0.0, 10.0]}, "de": {"values": [-5.0, 5.0]}}}
    db = build_database([model], grid)
    cells = pd.DataFrame({"alpha": [0.0, 0, 10, 10], "de": [-5.0, 5, -5, 5]})
    np.testing.assert_allclose(db.CL.values.ravel(), model.predict(cells), rtol=1e-13)
    lo, hi = model.interval(cells)
    np.testing.assert_allclose(db.CL_upper.values.ravel(), hi, rtol=1e-13)
    saved = model.save(tmp_path / "CL_increment.json")
    again = load_model(saved)
    assert isinstance(again, IncrementModel)
    np.testing.assert_allclose(again.predict(cells), model.predict(cells), rtol=1e-15)


def test_increment_over_the_nasa_f16_daveml_database_recovers_a_hidden_effect(f16_dml):
    pytest.importorskip("tunnelsid.database.daveml")
    # static tunnel points: no body rates; vt only scales the (zero) rate terms
    prior = load_prior(f16_dml, fixed={"vt": 500.0, "p": 0.0, "q": 0.0, "r": 0.0})
    assert {"alpha", "beta", "de", "da", "dr"} == set(prior.inputs)
    assert {"CX", "CY", "CZ", "Cl", "Cm", "Cn"} <= set(prior.responses)
    rng = np.random.default_rng(4)
    n = 120
    data = pd.DataFrame(
        {
            "alpha": rng.uniform(-5, 30, n),
            "beta": rng.uniform(-10, 10, n),
            "de": rng.uniform(-20, 20, n),
            "da": 0.0,
            "dr": 0.0,
        }
    )
    # the F-16 Cm plus a nose-down increment growing with alpha (a hidden strake effect)
    data["Cm"] = prior(data)["Cm"] - 0.0015 * data.alpha + rng.normal(0, 5e-4, n)
    model = fit_increment(data, prior, "Cm", ["alpha"])
    slope, se = model.increment.coefficients[0], model.increment.std_errors[0]
    assert abs(slope + 0.0015) < 4 * se  # noise 5e-4 over 120 points: se ~ 3e-6
    assert model.increment.rms_fit < 6e-4
    grid = {
        "grid": {
            "alpha": {"values": [0.0, 10.0, 20.0]},
            "beta": {"values": [0.0]},
            "de": {"values": [0.0]},
        },
        "fixed": {"da": 0.0, "dr": 0.0},
    }
    db = build_database([model], grid)
    cells = pd.DataFrame({"alpha": [0.0, 10, 20], "beta": 0.0, "de": 0.0, "da": 0.0, "dr": 0.0})
    np.testing.assert_allclose(db.Cm.values.ravel(), model.predict(cells), rtol=1e-12)


def test_prior_of_an_unknown_kind_is_refused(tmp_path):
    path = tmp_path / "old.txt"
    path.write_text("x")
    with pytest.raises(BadInput, match="kind None"):
        load_prior(path)
