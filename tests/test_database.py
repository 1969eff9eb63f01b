"""Database build: grids, model evaluation, intervals, damping tables, support, streaming."""

from __future__ import annotations

import json
import tracemalloc

import numpy as np
import pandas as pd
import pytest
import xarray as xr
from scipy import stats

from tunnelsid.cli import main
from tunnelsid.database import build_database, load_grid, write_database
from tunnelsid.errors import BadInput
from tunnelsid.model import Model, fit_terms
from tunnelsid.terms import parse_terms


def tunnel_points(n: int = 240, seed: int = 3, noise: float = 0.002) -> pd.DataFrame:
    """A synthetic tunnel table with known CL, Cm (including pitch damping), Cn."""
    rng = np.random.default_rng(seed)
    df = pd.DataFrame(
        {
            "alpha": rng.uniform(-4, 20, n),
            "beta": rng.uniform(-10, 10, n),
            "de": rng.uniform(-10, 10, n),
            "q_hat": rng.uniform(-0.02, 0.02, n),
        }
    )
    a, b, de, q = df.alpha, df.beta, df.de, df.q_hat
    df["CL"] = 0.1 + 0.08 * a - 0.001 * a**2 + 0.01 * de + rng.normal(0, noise, n)
    df["Cm"] = 0.02 - 0.006 * a - 0.02 * de - 12 * q - 0.3 * a * q + rng.normal(0, noise, n)
    df["Cn"] = 0.002 * b - 0.0001 * a * b + rng.normal(0, noise, n)
    return df


@pytest.fixture(scope="module")
def points() -> pd.DataFrame:
    return tunnel_points()


@pytest.fixture(scope="module")
def models(points):
    return [
        fit_terms(points, "CL", ["1", "alpha", "alpha^2", "de"]),
        fit_terms(points, "Cm", ["1", "alpha", "de", "q_hat", "alpha*q_hat"]),
        fit_terms(points, "Cn", ["beta", "alpha*beta"]),
    ]


GRID = {
    "grid": {
        "alpha": {"start": -8.0, "stop": 24.0, "step": 4.0},
        "beta": {"values": [-10.0, 0.0, 10.0]},
        "de": {"start": -10.0, "stop": 10.0, "num": 5},
    },
    "reference": {"S": 0.5, "b": 1.5, "c": 0.35},
}


# -- grids ---------------------------------------------------------------------------
def test_grid_start_stop_step_includes_stop_and_keeps_dimension_order():
    g = load_grid(GRID)
    assert g.names == ("alpha", "beta", "de")
    assert g.shape == (9, 3, 5)
    np.testing.assert_array_equal(g.dim("alpha").values, np.arange(-8.0, 24.1, 4.0))
    assert g.dim("alpha").units == "degree"


def test_grid_toml_text_with_fixed_values_and_chunking(tmp_path):
    path = tmp_path / "GRID.toml"
    path.write_text(
        '[grid.alpha]\nvalues = [0, 5, 10]\nunits = "deg"\nchunk = 2\n'
        "[fixed]\nbeta = 2.5\n[evaluation]\nchunk_cells = 2\n"
    )
    g = load_grid(path)
    assert g.fixed == {"beta": 2.5} and g.chunk_cells == 2 and g.storage_chunks() == (2,)
    cells = g.cells(g.blocks()[0])
    np.testing.assert_array_equal(cells["beta"], [2.5, 2.5])


@pytest.mark.parametrize(
    "bad, field",
    [
        ({"grid": {"alpha": {"start": 0, "stop": 10, "step": 3}}}, "stop 10.0 is not start"),
        ({"grid": {"alpha": {"values": [0, 2, 1]}}}, "strictly increasing"),
        ({"grid": {"alpha": {"values": [0, 1], "units": "rad"}}}, "tunnelsid uses 'degree'"),
        ({"grid": {"alpha": {"values": [0, 1]}}, "fixed": {"alpha": 1}}, "both a grid"),
        ({"grid": {"alpha": {"value": [0, 1]}}}, "unknown key"),
        ({"grid": {}}, "at least one [grid"),
        ({"grid": {"alpha": {"values": [0, 1]}}, "reference": {"S": -1}}, "[reference].S"),
    ],
)
def test_bad_grid_raises_badinput_naming_the_field(bad, field):
    with pytest.raises(BadInput) as exc:
        load_grid(bad)
    assert field in str(exc.value)


def test_blocks_tile_the_grid_exactly_once():
    g = load_grid(
        {
            "grid": {
                "a": {"values": list(range(7))},
                "b": {"values": list(range(5))},
                "c": {"values": list(range(3))},
            }
        }
    )
    for max_cells in (1, 4, 15, 16, 50, 105, 1000):
        count = np.zeros(g.shape, dtype=int)
        for block in g.blocks(max_cells):
            assert int(np.prod([s.stop - s.start for s in block])) <= max(max_cells, 1)
            count[block] += 1
        assert np.all(count == 1), max_cells


# -- values and bounds ---------------------------------------------------------------------
def test_database_holds_model_predictions_and_prediction_intervals_at_every_cell(models):
    db = build_database(models, GRID, level=0.9)
    A, B, E = np.meshgrid(db.alpha, db.beta, db.de, indexing="ij")
    cells = pd.DataFrame({"alpha": A.ravel(), "beta": B.ravel(), "de": E.ravel(), "q_hat": 0.0})
    for m in models:
        lo, hi = m.interval(cells, 0.9, "prediction")
        np.testing.assert_allclose(db[m.response].values.ravel(), m.predict(cells), atol=1e-13)
        np.testing.assert_allclose(db[f"{m.response}_lower"].values.ravel(), lo, atol=1e-12)
        np.testing.assert_allclose(db[f"{m.response}_upper"].values.ravel(), hi, atol=1e-12)
        assert db[m.response].dims == ("alpha", "beta", "de")
        assert db[m.response].attrs["model_terms"] == ", ".join(str(t) for t in m.terms)
    assert db["CL"].attrs["units"] == "1" and "lift" in db["CL"].attrs["long_name"]
    assert db.alpha.attrs["units"] == "degree"
    assert db.attrs["tunnelsid_version"] and db.attrs["created"]
    assert db.attrs["reference_area_m2"] == 0.5


def test_rate_terms_become_a_damping_derivative_table_and_the_value_is_at_zero_rate(models):
    db = build_database(models, GRID)
    cm = models[1]
    c = dict(zip(map(str, cm.terms), cm.coefficients, strict=True))
    # Cm = c1 + ca alpha + cde de + (cq + caq alpha) q_hat  ->  dCm/dq_hat = cq + caq alpha
    expected = c["q_hat"] + c["alpha*q_hat"] * db.alpha
    np.testing.assert_allclose(db["Cm_q_hat"].isel(beta=0, de=0), expected, rtol=1e-13)
    np.testing.assert_allclose(
        db["Cm"].isel(beta=0), c["1"] + c["alpha"] * db.alpha + c["de"] * db.de, rtol=1e-12
    )
    # the true derivative -12 - 0.3 alpha lies within the confidence bounds at mid-range
    mid = db.sel(alpha=8.0, beta=0.0, de=0.0)
    assert float(mid["Cm_q_hat_lower"]) < -12 - 0.3 * 8 < float(mid["Cm_q_hat_upper"])
    assert db["Cm_q_hat_lower"].attrs["interval"] == "confidence"
    # the confidence half width of the derivative: t * sqrt(x' Cov_qq x), x = (1, alpha)
    idx = [list(map(str, cm.terms)).index(k) for k in ("q_hat", "alpha*q_hat")]
    cov = cm.covariance[np.ix_(idx, idx)]
    x = np.array([1.0, 8.0])
    t = stats.t.ppf(0.975, cm.dof)
    assert float(mid["Cm_q_hat_upper"] - mid["Cm_q_hat"]) == pytest.approx(
        t * np.sqrt(x @ cov @ x), rel=1e-10
    )


def test_static_and_dynamic_parts_of_one_response_sum_and_their_bounds_add_in_quadrature(points):
    static = fit_terms(points, "CL", ["1", "alpha", "alpha^2", "de"])
    rng = np.random.default_rng(0)
    dyn_data = pd.DataFrame({"q_hat": rng.uniform(-0.02, 0.02, 60), "alpha": 4.0})
    dyn_data["CL"] = 6.0 * dyn_data.q_hat + rng.normal(0, 0.001, 60)
    dynamic = fit_terms(dyn_data, "CL", ["q_hat"])
    grid = {"grid": {"alpha": {"values": [0.0, 8.0]}, "de": {"values": [0.0]}}}
    db = build_database([static, dynamic], grid)
    only = build_database([static], grid)
    np.testing.assert_allclose(db.CL, only.CL, rtol=1e-14)  # q_hat = 0 on the value table
    assert float(db.CL_q_hat.isel(alpha=0, de=0)) == pytest.approx(dynamic.coefficients[0])
    half_static = (only.CL_upper - only.CL).values
    assert np.allclose(db.CL_upper - db.CL, half_static)  # the dynamic part has no offset


def test_two_models_of_one_response_on_the_grid_add(points):
    base = fit_terms(points, "CL", ["1", "alpha"])
    points2 = points.assign(CL=0.01 * points.de + 0.0005 * np.sin(points.alpha))
    incr = fit_terms(points2, "CL", ["de"])
    grid = {"grid": {"alpha": {"values": [0.0, 10.0]}, "de": {"values": [-5.0, 5.0]}}}
    db = build_database([base, incr], grid)
    cells = {"alpha": np.array([0.0, 0, 10, 10]), "de": np.array([-5.0, 5, -5, 5])}
    np.testing.assert_allclose(db.CL.values.ravel(), base.predict(cells) + incr.predict(cells))
    # the first model brings the noise of a new point (prediction interval), the increment
    # only the uncertainty of its mean (confidence interval): half widths root-sum-square
    hb = np.diff(np.stack(base.interval(cells, 0.95, "prediction")), axis=0).ravel() / 2
    hi = np.diff(np.stack(incr.interval(cells, 0.95, "confidence")), axis=0).ravel() / 2
    np.testing.assert_allclose((db.CL_upper - db.CL).values.ravel(), np.hypot(hb, hi))


def test_model_needing_an_input_the_grid_lacks_is_refused(models):
    grid = {"grid": {"alpha": {"values": [0.0, 4.0]}}}
    with pytest.raises(BadInput, match="needs 'de'.*neither a \\[grid.de\\]"):
        build_database(models[:1], grid)


def test_term_nonlinear_in_a_rate_must_be_on_the_grid():
    m = Model(
        "Cm",
        parse_terms(["1", "q_hat^2"]),
        np.array([0.0, 1.0]),
        np.eye(2) * 1e-6,
        20,
        0.01,
        0.0,
        1.0,
        1.0,
        0.01,
    )
    with pytest.raises(BadInput, match="not linear in q_hat"):
        build_database([m], {"grid": {"alpha": {"values": [0.0, 1.0]}}})


# -- support -----------------------------------------------------------------------------
def test_extrapolated_flags_cells_outside_the_convex_hull_of_the_points():
    # tunnel points on the triangle (0,0) (10,0) (0,10) in (alpha, de), with replicates
    tri = pd.DataFrame({"alpha": [0.0, 10, 0, 0, 10, 0, 3], "de": [0.0, 0, 10, 0, 0, 10, 3]})
    tri["CL"] = 0.1 * tri.alpha + 0.02 * tri.de + np.array([1, -1, 1, -1, 1, -1, 0]) * 1e-3
    m = fit_terms(tri, "CL", ["1", "alpha", "de"])
    grid = {
        "grid": {
            "alpha": {"start": 0, "stop": 10, "step": 5},
            "de": {"start": 0, "stop": 10, "step": 5},
        }
    }
    hull = build_database([m], grid, support=tri)
    box = build_database([m], grid)
    inside = (hull.alpha + hull.de) <= 10  # the triangle, edge included
    np.testing.assert_array_equal(hull.extrapolated.values, (~inside).values.astype(np.int8))
    assert int(box.extrapolated.sum()) == 0  # every node lies in the box of the ranges
    assert "convex hull of the 7 tunnel points" in hull.extrapolated.attrs["extrapolation"]


def test_hull_of_points_on_a_line_keeps_only_the_segment():
    line = pd.DataFrame({"alpha": [0.0, 5, 10, 10], "de": [0.0, 5, 10, 10]})
    line["CL"] = 0.1 * line.alpha + np.array([0, 1e-3, -1e-3, 2e-3])
    m = fit_terms(line, "CL", ["1", "alpha"])
    grid = {"grid": {"alpha": {"values": [0.0, 5, 10, 12]}, "de": {"values": [0.0, 5, 10]}}}
    db = build_database([m], grid, support=line)
    # the model reads alpha only: support is the segment alpha in [0, 10]
    np.testing.assert_array_equal(db.extrapolated.isel(de=0).values, [0, 0, 0, 1])


@pytest.mark.parametrize("block", [1, 7, 1 << 21])
def test_hull_support_in_bounded_blocks_is_the_delaunay_answer(monkeypatch, block):
    # 3 inputs, 300 scattered points (dozens of facets), a 9 x 10 x 8 grid reaching beyond
    # them: the blocked facet test (a block of 1 or 7 (line, facet) pairs, or all at once)
    # marks exactly the cells outside scipy's Delaunay triangulation of the same points
    from scipy.spatial import Delaunay

    import tunnelsid.database.support as support

    monkeypatch.setattr(support, "HULL_BLOCK", block)
    rng = np.random.default_rng(5)
    pts = pd.DataFrame(
        {
            "alpha": rng.normal(8, 5, 300),
            "de": rng.normal(0, 6, 300),
            "beta": rng.uniform(-5, 5, 300),
        }
    )
    pts["CL"] = 0.1 * pts.alpha + 0.01 * pts.de + 0.001 * pts.beta + rng.normal(0, 1e-3, 300)
    m = fit_terms(pts, "CL", ["1", "alpha", "de", "beta"])
    grid = {
        "grid": {
            "alpha": {"start": -10, "stop": 26, "num": 9},
            "de": {"start": -18, "stop": 18, "num": 10},
            "beta": {"start": -7, "stop": 7, "num": 8},
        },
        "evaluation": {"chunk_cells": 160},  # several blocks
    }
    db = build_database([m], grid, support=pts)
    cells = np.stack(np.meshgrid(db.alpha, db.de, db.beta, indexing="ij"), axis=-1).reshape(-1, 3)
    outside = Delaunay(pts[["alpha", "de", "beta"]].to_numpy()).find_simplex(cells) < 0
    assert 0 < outside.sum() < outside.size
    np.testing.assert_array_equal(db.extrapolated.values.reshape(-1), outside.astype(np.int8))
    hull = support._Hull(pts[["alpha", "de", "beta"]].to_numpy(), ["alpha", "de", "beta"])
    scattered = {"alpha": cells[:, 0], "de": cells[:, 1], "beta": cells[:, 2]}
    np.testing.assert_array_equal(hull.contains(scattered, len(cells)), ~outside)


def test_box_support_uses_the_models_fitted_ranges(models, points):
    db = build_database(models, GRID)
    lo, hi = models[0].ranges["alpha"]
    outside = (db.alpha < lo) | (db.alpha > hi)
    assert bool(outside.any())
    np.testing.assert_array_equal(db.extrapolated.isel(beta=1, de=2).values > 0, outside.values)


# -- streaming ---------------------------------------------------------------------------
@pytest.mark.parametrize("suffix", [".nc", ".zarr"])
def test_streamed_database_equals_the_in_memory_build(tmp_path, models, points, suffix):
    grid = dict(GRID, evaluation={"chunk_cells": 7})  # 135 cells in 27 blocks
    path = write_database(models, grid, tmp_path / f"db{suffix}", support=points)
    mem = build_database(models, grid, support=points)
    disk = xr.open_zarr(path) if suffix == ".zarr" else xr.open_dataset(path)
    for name in mem.data_vars:
        np.testing.assert_array_equal(disk[name].values, mem[name].values, err_msg=name)
    assert disk.attrs["responses"] == "CL, Cm, Cn"
    assert json.loads(disk.CL.attrs["model_json"])[0]["terms"] == ["1", "alpha", "alpha^2", "de"]
    disk.close()


def test_large_grid_is_streamed_without_holding_it_in_memory(tmp_path, models):
    grid = {
        "grid": {
            "alpha": {"start": -4, "stop": 20, "num": 100},
            "beta": {"start": -10, "stop": 10, "num": 100},
            "de": {"start": -10, "stop": 10, "num": 200},
        },
        "evaluation": {"chunk_cells": 100_000},
    }
    n_cells = 2_000_000
    full_bytes = n_cells * 8 * 10  # 10 float variables if held in memory
    tracemalloc.start()
    path = write_database(models, grid, tmp_path / "big.nc")
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    # one block: ~100k cells x (design matrix + 10 outputs + inputs) ~ 30 arrays of 0.8 MB
    assert peak < full_bytes / 4, peak
    with xr.open_dataset(path) as db:
        assert db.CL.shape == (100, 100, 200)
        np.testing.assert_allclose(
            db.CL.isel(alpha=-1, beta=0, de=-1).item(),
            models[0].predict({"alpha": [20.0], "de": [10.0]})[0],
            rtol=1e-12,
        )


# -- command line --------------------------------------------------------------------------
def test_cli_database_writes_netcdf_and_prints_one_json_object(tmp_path, models, capsys):
    paths = []
    for m in models:
        paths.append(str(m.save(tmp_path / f"{m.response}.json")))
    grid = tmp_path / "GRID.toml"
    grid.write_text(
        "[grid.alpha]\nstart = -4\nstop = 20\nstep = 4\n[grid.beta]\nvalues = [-5, 5]\n"
        "[grid.de]\nvalues = [0]\n"
    )
    code = main(["database", *paths, "--grid", str(grid), "-o", str(tmp_path / "db.nc"), "--json"])
    out = json.loads(capsys.readouterr().out)
    assert code == 0
    assert out["dims"] == {"alpha": 7, "beta": 2, "de": 1} and out["n_cells"] == 14
    assert {"CL", "CL_lower", "Cm_q_hat", "extrapolated"} <= set(out["variables"])
    with xr.open_dataset(tmp_path / "db.nc") as db:
        np.testing.assert_allclose(
            db.CL.isel(beta=0, de=0),
            models[0].predict({"alpha": np.arange(-4.0, 21, 4), "de": np.zeros(7)}),
            rtol=1e-12,
        )


def test_cli_database_bad_grid_exits_2_with_one_line(tmp_path, models, capsys):
    model = str(models[0].save(tmp_path / "CL.json"))
    grid = tmp_path / "GRID.toml"
    grid.write_text("[grid.alpha]\nstart = 0\nstop = 10\nstep = 3\n")
    code = main(["database", model, "--grid", str(grid), "-o", str(tmp_path / "db.nc")])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and "GRID.toml" in err
    assert not (tmp_path / "db.nc").exists()


def test_support_in_many_inputs_falls_back_to_the_data_box():
    rng = np.random.default_rng(9)
    names = [f"d_{k}" for k in range(8)]
    df = pd.DataFrame(rng.uniform(-1, 1, (120, 8)), columns=names)
    df["CL"] = df.sum(axis=1) + rng.normal(0, 1e-3, 120)
    m = fit_terms(df, "CL", ["1", *names])
    lo = float(df.d_0.min())
    grid = {"grid": {"d_0": {"values": [lo - 0.01, 0.0]}}, "fixed": {n: 0.0 for n in names[1:]}}
    db = build_database([m], grid, support=df)
    assert db.extrapolated.values.tolist() == [1, 0]
    assert "no convex hull" in db.extrapolated.attrs["extrapolation"]
