"""Every netCDF file tunnelsid writes follows CF-1.8, checked by the IOOS compliance checker
(the ``compliance-checker --test cf:1.8`` data centres run), and files written before still
load.

One small campaign with replicates and a check standard on the fast simulated rig, its
re-reduction, a few dynamic runs, a design matrix and a database (in memory and streamed)
are written once for the module; each file is then checked.
"""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import xarray as xr
from compliance_checker.base import BaseCheck
from compliance_checker.runner import CheckSuite
from conftest import SIM_RIG, fast_rig_text

import tunnelsid as ts
from tunnelsid import data as tsdata

pytestmark = pytest.mark.slow

MATRIX = pd.DataFrame(
    {
        "alpha": [0.0, 8.0, 16.0, 4.0, 8.0, 0.0, -2.0, 8.0],
        "beta": [0.0, 2.0, -4.0, 0.0, 2.0, 0.0, 4.0, 2.0],
        "run_order": [1, 2, 3, 4, 5, 6, 7, 8],
        "point": [1, 2, 3, 4, 2, 1, 5, 2],
        "replicate": [0, 0, 0, 0, 1, 1, 0, 2],
        "check_standard": [1, 0, 0, 0, 0, 1, 0, 0],
    }
)


def cf_problems(suite: CheckSuite, path: Path) -> tuple[list[str], list[str]]:
    """(errors, warnings) of ``cf:1.8`` on ``path``: the checker's high and medium
    priority failures, as its text report lists them."""
    ds = suite.load_dataset(str(path))
    try:
        results, failures = suite.run_all(ds, ["cf:1.8"], [], [])["cf:1.8"]
    finally:
        ds.close()
    assert not failures, failures  # the checker itself ran every check
    out: dict[int, list[str]] = {BaseCheck.HIGH: [], BaseCheck.MEDIUM: [], BaseCheck.LOW: []}

    def walk(items):
        for r in items:
            if r.children:
                walk(r.children)
                continue
            ok = r.value if isinstance(r.value, bool) else r.value[0] == r.value[1]
            if not ok:
                out[r.weight].extend(f"{r.name}: {m}" for m in r.msgs)

    walk(results)
    return out[BaseCheck.HIGH], out[BaseCheck.MEDIUM]


@pytest.fixture(scope="module")
def suite() -> CheckSuite:
    s = CheckSuite()
    s.load_all_available_checkers()
    return s


@pytest.fixture(scope="module")
def dynamic(tmp_path_factory) -> tuple[xr.Dataset, Path]:
    """A forced oscillation and a ramp on the fast simulated rig: (the (run, time) Dataset
    run_dynamic returns, the folder it wrote dynamic.nc to)."""
    from tunnelsid.campaign.dynamic import run_dynamic
    from tunnelsid.design.dynamic import forced_oscillation, ramp
    from tunnelsid.rig import open_rig

    out = tmp_path_factory.mktemp("cf-dynamic")
    rig = open_rig(tomllib.loads(fast_rig_text()))
    try:
        trajectories = [forced_oscillation(8.0, 2.0, 0.05, 0.115, 40.0, 2), ramp(4, 10, 20)]
        ds = run_dynamic(rig, trajectories, qbar=800.0, out=out, tare_alphas=[0.0, 10.0])
    finally:
        rig.close()
    return ds, out


@pytest.fixture(scope="module")
def written(tmp_path_factory, dynamic) -> dict[str, Path]:
    """name -> path of every kind of netCDF file tunnelsid writes."""
    from tunnelsid.campaign import reduce_campaign, run_campaign
    from tunnelsid.database import build_database, export
    from tunnelsid.database.build import write_database
    from tunnelsid.model import fit_terms
    from tunnelsid.rig import open_rig

    tmp = tmp_path_factory.mktemp("cf")
    MATRIX.to_csv(tmp / "matrix.csv", index=False)
    (tmp / "campaign.toml").write_text(
        f'[campaign]\nname = "cf"\nrig = "{SIM_RIG}"\n'
        '[design]\nmatrix = "matrix.csv"\n[conditions]\nqbar = 800.0\n'
        "[acquisition]\nsamples = 40\nrate = 250.0\nhold = 0.1\nsettle_timeout = 5.0\n"
        "[zeros]\nevery = 4\n[tares]\nalpha = [-4.0, 8.0, 20.0]\n",
        encoding="utf-8",
    )
    rig_cfg = tomllib.loads(fast_rig_text())
    run_campaign(tmp / "campaign.toml", tmp / "campaign", rig=open_rig(rig_cfg), progress=False)
    raw = sorted((tmp / "campaign" / "raw").glob("step_*.nc"))
    kinds = {}
    for p in raw:
        with xr.open_dataset(p) as one:
            kinds.setdefault(one.attrs["kind"], p)
    rereduced = reduce_campaign(tmp / "campaign", zeros="interpolate")
    tsdata.write_table(rereduced, tmp / "points.nc", history="re-reduced")

    design = ts.design(
        {
            "factors": {"alpha": {"range": [-4.0, 16.0], "units": "deg"}},
            "design": {"kind": "ccd", "model": "quadratic", "center_points": 3, "seed": 1},
        }
    )
    design.save(tmp / "design.nc")

    from tunnelsid.rig.config import load_rig_file
    from tunnelsid.rig.stand import SimStand

    with SimStand(load_rig_file(SIM_RIG), seed=1, hold=0.1) as stand:
        # what tunnelsid.calibrate.run writes per loading, through the same writer
        tsdata.write_netcdf(stand.acquire(0.1, 200.0), tmp / "stand.nc", title="t", history="h")

    points = ts.load(tmp / "campaign")
    models = [fit_terms(points, r, ["1", "alpha", "beta", "alpha^2"]) for r in ("CL", "Cl")]
    grid = {"grid": {"alpha": {"values": [0.0, 4.0, 8.0, 16.0]}, "beta": {"values": [-4.0, 4.0]}}}
    export(build_database(models, grid, support=points), "netcdf", tmp / "database.nc")
    write_database(models, grid, tmp / "streamed.nc", support=points)
    return {
        "campaign points.nc": tmp / "campaign" / "points.nc",
        **{f"raw {k} step": p for k, p in kinds.items()},
        "re-reduced points": tmp / "points.nc",
        "design matrix": tmp / "design.nc",
        "calibration stand samples": tmp / "stand.nc",
        "dynamic.nc": dynamic[1] / "dynamic.nc",
        "exported database": tmp / "database.nc",
        "streamed database (regeneration)": tmp / "streamed.nc",
    }


def test_written_files_cover_every_kind(written):
    assert {"raw data step", "raw zero step", "raw tare step"} <= set(written)
    for name, path in written.items():
        assert path.exists(), name


@pytest.mark.parametrize(
    "name",
    [
        "campaign points.nc",
        "raw data step",
        "raw zero step",
        "raw tare step",
        "re-reduced points",
        "design matrix",
        "calibration stand samples",
        "dynamic.nc",
        "exported database",
        "streamed database (regeneration)",
    ],
)
def test_file_passes_cf_1_8_without_errors(suite, written, name):
    errors, warnings = cf_problems(suite, written[name])
    assert errors == [], "\n".join(errors)
    # the warnings that remain: names differing only in case (CL/Cl, CL_std/Cl_std, ...),
    # which the point-table and database conventions need
    for w in warnings:
        assert "Variables are not case sensitive" in w, w


def test_cf_attributes_and_coordinates(written):
    for name, path in written.items():
        with xr.open_dataset(path, decode_cf=False) as ds:
            assert ds.attrs["Conventions"] == "CF-1.8", name
            assert ds.attrs["title"] and ds.attrs["history"], name
            for v in ds.variables.values():
                assert v.attrs.get("long_name"), (name, v.name)
                assert v.dtype != np.int64, (name, v.name)
            for c in ds.dims:
                if c in ds.variables:
                    assert "_FillValue" not in ds[c].attrs, (name, c)


def test_point_index_is_the_acquisition_step_and_the_matrix_point_a_variable(written):
    ds = ts.load(written["campaign points.nc"])
    step = ds["point"].values
    assert np.all(np.diff(step) > 0)
    # every matrix row taken once, in run order; replicates share their matrix point id
    assert ds["matrix_point"].values.tolist() == MATRIX["point"].tolist()
    one = ds.sel(point=step[4])
    assert one["matrix_point"].item() == 2 and one["replicate"].item() == 1
    assert ds["alpha"].attrs["units"] == "degree"
    frame = tsdata.to_frame(ds)
    assert frame["point"].tolist() == step.tolist()
    assert (written["campaign points.nc"].parent / "points.csv").exists()
    back = ts.load(written["campaign points.nc"].parent / "points.csv")
    assert back["point"].values.tolist() == step.tolist()
    assert back["matrix_point"].values.tolist() == MATRIX["point"].tolist()


def test_database_units_read_back_in_udunits_spelling(written):
    with xr.open_dataset(written["exported database"]) as db:
        assert db["alpha"].attrs["units"] == "degree"
        assert db["CL"].attrs["units"] == "1"


def test_dynamic_runs_on_disk_are_samples_of_elapsed_time_with_each_run_s_start_date(dynamic):
    ds, folder = dynamic
    path = folder / "dynamic.nc"
    with xr.open_dataset(path) as raw:  # what CF tools see
        assert raw["alpha"].dims == ("run", "sample") and "time" not in raw.variables
        assert raw["elapsed_time"].dims == ("sample",)
        assert raw["elapsed_time"].attrs["units"] == "s"
        np.testing.assert_array_equal(raw["elapsed_time"].values, ds["time"].values)
        start = raw["run_start"]  # decoded by xarray as the runs' dates
        assert start.attrs["standard_name"] == "time" and start.dtype.kind == "M"
        np.testing.assert_array_equal(start.values, ds["run_start"].values)
        assert np.all(np.diff(start.values) > np.timedelta64(0))
        age = np.datetime64(pd.Timestamp.now(tz="UTC").tz_localize(None)) - start.values[0]
        assert np.timedelta64(0) < age < np.timedelta64(1, "h")  # UTC, not local time
    with xr.open_dataset(path, decode_times=False) as enc:
        units = enc["run_start"].attrs["units"]
        assert units.startswith("microseconds since ") and enc["run_start"].values[0] < 1e6
    back = ts.load(path)  # and tunnelsid reads it as it wrote it: (run, time)
    assert back["alpha"].dims == ("run", "time") and back["time"].attrs["units"] == "s"
    for name in ("alpha", "q", "CZ", "Cm", "k", "input", "run_start"):
        np.testing.assert_array_equal(back[name].values, ds[name].values)
    np.testing.assert_array_equal(back["time"].values, ds["time"].values)
    # the file as a CF tool opens it fits as well (the layout is read, not assumed)
    with xr.open_dataset(path) as raw:
        opened = ts.indicial(raw, response="CZ", a_terms="1", b_terms="1")
    direct = ts.indicial(ds, response="CZ", a_terms="1", b_terms="1")
    np.testing.assert_allclose(opened.a.coefficients, direct.a.coefficients, rtol=1e-9)


# -- files written before this change ------------------------------------------------------
def _old_points_file(path: Path) -> pd.DataFrame:
    """A points.nc as tunnelsid wrote it before CF-1.8: the matrix point id as the index
    (repeated by replicates), the step a variable, units 'deg', int64 labels, _FillValue on
    the index."""
    rng = np.random.default_rng(3)
    alpha = np.array([0.0, 4.0, 8.0, 4.0, 12.0, 0.0, 8.0, 16.0])
    df = pd.DataFrame(
        {
            "point": np.array([1, 2, 3, 2, 4, 1, 3, 5], dtype=np.int64),
            "step": np.array([2, 3, 4, 6, 7, 8, 10, 11], dtype=np.int64),
            "alpha": alpha,
            "alpha_set": alpha,
            "CL": 0.1 + 0.07 * alpha + rng.normal(0.0, 1e-3, alpha.size),
        }
    )
    ds = xr.Dataset({c: ("point", df[c].to_numpy()) for c in df.columns})
    ds["alpha"].attrs["units"] = "deg"
    ds["alpha_set"].attrs["units"] = "deg"
    ds["q"] = ("point", np.zeros(alpha.size), {"units": "deg/s"})
    ds.to_netcdf(path, engine="netcdf4", encoding={"point": {"_FillValue": -1}})
    return df


def test_files_written_before_cf_load_with_the_new_layout(tmp_path):
    df = _old_points_file(tmp_path / "points.nc")
    ds = ts.load(tmp_path / "points.nc")
    assert ds["point"].values.tolist() == df["step"].tolist()
    assert ds["matrix_point"].values.tolist() == df["point"].tolist()
    assert "step" not in ds
    assert ds["alpha"].attrs["units"] == "degree"
    assert ds["q"].attrs["units"] == "degree/s"
    model = ts.fit(ds, response="CL", terms=["1", "alpha"])
    assert model.coefficients[1] == pytest.approx(0.07, abs=1e-3)
    # and re-written, the same table passes as a CF file of the new layout
    tsdata.write_table(ds, tmp_path / "new.nc")
    again = ts.load(tmp_path / "new.nc")
    assert again["point"].values.tolist() == df["step"].tolist()


def test_a_table_indexed_by_repeating_matrix_points_is_written_with_a_unique_index(tmp_path):
    # as reduce_points gives for raw steps stacked along point (their scalar point labels)
    ds = xr.Dataset(
        {"CL": ("point", [0.1, 0.2, 0.1]), "step": ("point", [3, 4, 6])},
        coords={"point": [1, 2, 1]},
    )
    back = ts.load(tsdata.write_table(ds, tmp_path / "p.nc"))
    assert back["point"].values.tolist() == [3, 4, 6]
    assert back["matrix_point"].values.tolist() == [1, 2, 1]


def test_regeneration_reads_a_folder_of_an_old_points_file(tmp_path):
    from tunnelsid.workflows.regeneration import regenerate_campaign

    folder = tmp_path / "old"
    folder.mkdir()
    _old_points_file(folder / "points.nc")
    grid = {"grid": {"alpha": {"values": [0.0, 8.0, 16.0]}}}
    result = regenerate_campaign(folder, tmp_path / "out", {"CL": ["1", "alpha"]}, grid)
    assert result["n_points"] == 8
    with xr.open_dataset(result["database"]) as db:
        np.testing.assert_allclose(db["CL"].values, 0.1 + 0.07 * db["alpha"].values, atol=5e-3)


def _old_dynamic_files(ds: xr.Dataset, folder: Path) -> dict[str, Path]:
    """dynamic.nc as tunnelsid wrote it before this change (dimensions (run, time), no
    run_start: what ``write_netcdf`` of the (run, time) Dataset gives), and as it wrote it
    before CF-1.8 (plain xarray: units 'deg' and 'deg/s', int64 run ids)."""
    old = ds.drop_vars("run_start")
    cf = folder / "cf" / "dynamic.nc"
    cf.parent.mkdir()
    tsdata.write_netcdf(old, cf, title="tunnelsid dynamic runs", history="dynamic runs")
    plain = old.assign_coords(run=old["run"].values.astype(np.int64))
    for name in ("alpha", "alpha_dot", "q"):
        plain[name].attrs["units"] = "deg" if name == "alpha" else "deg/s"
    before = folder / "before-cf" / "dynamic.nc"
    before.parent.mkdir()
    plain.to_netcdf(before, engine="netcdf4")
    return {"cf": cf, "before-cf": before}


def test_dynamic_files_written_before_load_and_give_the_same_indicial_model(dynamic, tmp_path):
    from tunnelsid.model.indicial import dynamic_runs

    ds, folder = dynamic
    terms = {"a_terms": "1", "b_terms": "1"}
    now = ts.indicial(folder, response="CZ", **terms)  # the folder, as the CLI reads it
    for kind, path in _old_dynamic_files(ds, tmp_path).items():
        back = ts.load(path)
        assert back["alpha"].dims == ("run", "time"), kind
        assert back["alpha"].attrs["units"] == "degree", kind
        assert back["q"].attrs["units"] == "degree/s", kind
        np.testing.assert_array_equal(back["CZ"].values, ds["CZ"].values)
        runs = dynamic_runs(back, ["CZ"])
        assert [r.n for r in runs] == [r.n for r in dynamic_runs(ds, ["CZ"])], kind
        old = ts.indicial(path.parent, response="CZ", **terms)
        np.testing.assert_allclose(old.a.coefficients, now.a.coefficients, rtol=1e-9)
        np.testing.assert_allclose(old.b.coefficients, now.b.coefficients, rtol=1e-9)
        # re-written by today's writer, an old file becomes one of the new layout
        from tunnelsid.campaign.dynamic import write_dynamic

        again = write_dynamic(back, tmp_path / f"{kind}-again.nc")
        with xr.open_dataset(again) as new:
            assert new["CZ"].dims == ("run", "sample"), kind


# -- units ---------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "old, new",
    [
        ("deg", "degree"),
        ("degrees", "degree"),
        ("1/deg", "degree-1"),
        ("deg/s", "degree/s"),
        ("deg_s", "degree/s"),
        ("deg/s^2", "degree/s2"),
        ("-", "1"),
        ("N*m", "N*m"),
        ("mV/V", "mV/V"),
        ("degree", "degree"),
    ],
)
def test_old_unit_spellings_read_back_in_udunits_spelling(old, new):
    assert tsdata.normalise_units(old) == new


def test_every_conventional_unit_is_one_udunits_parses():
    import cf_units

    units = {u for u, _ in tsdata.VARIABLES.values()}
    units |= {tsdata.normalise_units(u) for u in ("deg", "1/deg", "deg/s", "deg_s", "-")}
    for u in sorted(units):
        cf_units.Unit(u)  # raises ValueError on a spelling UDUNITS does not know
