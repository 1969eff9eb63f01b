"""Databases: covariate terms at a stated reference value (never an error at build or
export), confirmation statistics in the attrs, confirmation points outside the support;
the report states the confirmation."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
import xarray as xr

import tunnelsid as ts
from tunnelsid.database import build_database, export
from tunnelsid.errors import BadInput

GRID = {
    "grid": {
        "alpha": {"values": [-4.0, 0.0, 4.0, 8.0, 12.0]},
        "beta": {"values": [-5.0, 0.0, 5.0]},
    }
}


def points(n: int = 60, seed: int = 0) -> pd.DataFrame:
    """A test with a balance-temperature drift over time and a hysteresis offset."""
    rng = np.random.default_rng(seed)
    a, b = rng.uniform(-4, 12, n), rng.uniform(-5, 5, n)
    t = np.linspace(0.0, 3600.0, n)
    temp = 291.0 + t / 900.0
    sweep = rng.choice([-1, 1], n)
    cl = 0.1 + 0.08 * a + 0.002 * (temp - 291.0) + 0.004 * sweep + rng.normal(0, 5e-4, n)
    cm = -0.01 * a + 3e-7 * t + rng.normal(0, 5e-4, n)
    return pd.DataFrame(
        {"alpha": a, "beta": b, "time": t, "T_balance": temp, "sweep": sweep, "CL": cl, "Cm": cm}
    )


@pytest.fixture(scope="module")
def drift_models():
    df = points()
    cl = ts.fit(df, "CL", terms=["1", "alpha", "T_balance", "sweep"])
    cm = ts.fit(df, "Cm", terms=["1", "alpha", "time", "beta"])
    return df, cl, cm


def test_covariates_are_evaluated_at_stated_references_and_every_export_works(
    drift_models, tmp_path
):
    df, cl, cm = drift_models
    db = build_database([cl, cm], GRID, support=df)
    assert db.attrs["reference_time"] == pytest.approx(df.time.mean())
    assert db.attrs["reference_T_balance"] == pytest.approx(df.T_balance.mean())
    assert db.attrs["reference_sweep"] == 0.0
    assert "mean of the 60 tunnel points" in db.attrs["reference_time_source"]
    assert "up and down" in db.attrs["reference_sweep_source"]
    cells = pd.DataFrame(
        {"alpha": [8.0], "beta": [-5.0], "time": [df.time.mean()], "sweep": [0.0]}
    ).assign(T_balance=df.T_balance.mean())
    assert float(db.CL.sel(alpha=8.0, beta=-5.0)) == pytest.approx(cl.predict(cells)[0])
    assert float(db.Cm.sel(alpha=8.0, beta=-5.0)) == pytest.approx(cm.predict(cells)[0])
    # the covariates are stated conditions, not support dimensions
    assert db.extrapolated.attrs["extrapolation"].endswith(
        "in (alpha, beta) or outside the box of the models' fitted ranges"
    )
    assert int(db.extrapolated.sel(alpha=4.0, beta=0.0)) == 0
    outputs = {}
    for kind, name in (
        ("netcdf", "db.nc"),
        ("zarr", "db.zarr"),
        ("csv", "db.csv"),
        ("daveml", "aero.dml"),
        ("jsbsim", "aero.xml"),
    ):
        extra = {"check_points": df.iloc[::10]} if kind == "daveml" else {}
        outputs[kind] = export(db, kind, tmp_path / name, **extra)
    again = xr.open_dataset(outputs["netcdf"])
    assert again.attrs["reference_time"] == pytest.approx(df.time.mean())
    np.testing.assert_allclose(again.CL.values, db.CL.values)
    table = pd.read_csv(outputs["csv"])
    row = table[(table.alpha == 8.0) & (table.beta == -5.0)]
    assert float(row.CL.iloc[0]) == pytest.approx(float(db.CL.sel(alpha=8.0, beta=-5.0)))
    assert "CL" in (tmp_path / "aero.dml").read_text() and (tmp_path / "aero.xml").exists()


def test_without_tunnel_points_the_reference_is_the_mean_over_the_fitted_points(drift_models):
    df, cl, _ = drift_models
    db = build_database([ts.Model.from_json(cl.to_json())], GRID)
    assert db.attrs["reference_T_balance"] == pytest.approx(df.T_balance.mean())
    assert db.attrs["reference_T_balance_source"] == "mean over the model's fitted points"
    fixed = build_database([cl], {**GRID, "fixed": {"T_balance": 295.0, "sweep": 1.0}})
    assert fixed.attrs["fixed_T_balance"] == 295.0 and "reference_T_balance" not in fixed.attrs


def test_a_factor_the_grid_lacks_is_still_an_error(drift_models):
    _, _, cm = drift_models
    with pytest.raises(BadInput, match="needs 'beta'"):
        build_database([cm], {"grid": {"alpha": {"values": [0.0, 4.0]}}})


def test_database_attrs_state_the_confirmation_and_its_points_are_no_support():
    """Fitted points fill the box but its corner alpha -4, beta 5; a confirmation point sits
    in that corner. The corner stays extrapolated: no model was fitted there."""
    rng = np.random.default_rng(3)
    a, b = rng.uniform(-4, 12, 200), rng.uniform(-5, 5, 200)
    keep = b < 0.5 * a + 1.0
    a = np.r_[a[keep][:40], [-4.0, 12.0, 12.0], [-4.0, 10.0, 6.0, 1.0, -2.0]]
    b = np.r_[b[keep][:40], [-5.0, -5.0, 5.0], [5.0, 4.0, -2.0, 0.0, 3.0]]
    df = pd.DataFrame({"alpha": a, "beta": b, "CL": 0.1 + 0.08 * a + rng.normal(0, 1e-3, a.size)})
    df["confirmation"] = (np.arange(a.size) >= 43).astype(int)
    model = ts.fit(df, "CL", terms=["1", "alpha", "beta"])
    db = build_database([model], GRID, support=df)
    attrs = db.CL.attrs
    c = model.confirmation
    assert attrs["confirmation_n"] == 5
    assert attrs["confirmation_rms"] == pytest.approx(c["rms"])
    assert attrs["confirmation_coverage_95"] == pytest.approx(c["coverage_95"])
    assert attrs["confirmation_fails_between_points"] == int(c["fails_between_points"])
    assert "held-out confirmation points" in attrs["confirmation"]
    assert db.CL_upper.attrs["confirmation_coverage_95"] == pytest.approx(c["coverage_95"])
    assert int(db.extrapolated.sel(alpha=-4.0, beta=5.0)) == 1
    as_fitted = build_database([model], GRID, support=df.drop(columns="confirmation"))
    assert int(as_fitted.extrapolated.sel(alpha=-4.0, beta=5.0)) == 0  # had they been fitted


def test_the_report_states_the_confirmation(tmp_path):
    from tunnelsid.report import model_section, write_report

    rng = np.random.default_rng(4)
    x = np.r_[np.repeat([-1.0, 1.0], 8), np.linspace(-0.8, 0.8, 6)]
    y = 1 + x - 0.5 * x**2 + rng.normal(0, 0.01, x.size)
    df = pd.DataFrame({"x": x, "y": y, "confirmation": (np.arange(x.size) >= 16).astype(int)})
    model = ts.fit(df, "y", terms=["1", "x"])
    path = write_report(tmp_path / "r.html", title="t", sections=[model_section(model, df)])
    html = path.read_text(encoding="utf-8")
    assert "Between the tested points: confirmation" in html
    assert "FAILS between the tested points" in html
    assert "confirmation points (never fitted) against the model" in html
