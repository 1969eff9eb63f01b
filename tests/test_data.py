"""Point tables: load from every form, write atomically, group replicates, pure error."""

import numpy as np
import pandas as pd
import pytest
import xarray as xr

from tunnelsid import data as tsdata
from tunnelsid.errors import BadInput


def _table(n=12, seed=0):
    rng = np.random.default_rng(seed)
    alpha = np.repeat([0.0, 4.0, 8.0], n // 3)
    return pd.DataFrame(
        {
            "alpha": alpha,
            "CL": 0.1 * alpha + rng.normal(0, 0.01, alpha.size),
            "time": np.arange(alpha.size, dtype=float),
        }
    )


def test_csv_and_netcdf_round_trip_with_units(tmp_path):
    df = _table()
    csv = tsdata.write_table(df, tmp_path / "p.csv")
    nc = tsdata.write_table(df, tmp_path / "p.nc")
    a, b = tsdata.load(csv), tsdata.load(nc)
    for ds in (a, b):
        assert ds.sizes["point"] == len(df)
        np.testing.assert_allclose(ds["CL"].values, df["CL"].values)
        assert ds["alpha"].attrs["units"] == "degree"
        assert ds["time"].attrs["units"] == "s"
    assert not list(tmp_path.glob(".*")), "no temporary files are left behind"


def test_load_reads_a_campaign_folder(tmp_path):
    tsdata.write_table(_table(), tmp_path / "points.nc")
    assert tsdata.load(tmp_path).sizes["point"] == 12


@pytest.mark.parametrize(
    "content, message",
    [(None, "no such file"), ("", "no data rows|not a readable"), ("\x00\x01garbage", "")],
)
def test_bad_files_are_one_line_errors_naming_the_file(tmp_path, content, message):
    path = tmp_path / "bad.csv"
    if content is not None:
        path.write_text(content)
    try:
        ds = tsdata.load(path)
    except BadInput as exc:
        assert "bad.csv" in str(exc) and "\n" not in str(exc)
        if message:
            assert any(m in str(exc) for m in message.split("|"))
    else:  # a one-column CSV of garbage is still a table; it must load as such
        assert isinstance(ds, xr.Dataset)


def test_a_failed_write_leaves_the_old_file_untouched(tmp_path):
    path = tmp_path / "keep.txt"
    tsdata.write_text(path, "old")
    with pytest.raises(RuntimeError):
        with tsdata.atomic_path(path) as tmp:
            tmp.write_text("half")
            raise RuntimeError("crash mid-write")
    assert path.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["keep.txt"]


def test_replicates_grouped_by_commanded_setpoints_when_recorded():
    df = pd.DataFrame(
        {
            "alpha": [0.01, -0.02, 4.03, 3.98],
            "alpha_set": [0.0, 0.0, 4.0, 4.0],
            "time": [0.0, 1.0, 2.0, 3.0],
        }
    )
    assert tsdata.design_factors(df, ["alpha", "time"]) == ["alpha"]
    labels = tsdata.replicate_groups(df, ["alpha"])
    assert labels[0] == labels[1] != labels[2] == labels[3]


def test_pure_error_matches_the_definition():
    y = np.array([1.0, 3.0, 10.0, 12.0, 14.0, 7.0])
    groups = np.array([0, 0, 1, 1, 1, 2])
    ss, dof = tsdata.pure_error(y, groups)
    # group 0: mean 2 -> 1 + 1; group 1: mean 12 -> 4 + 0 + 4; group 2 single point
    assert ss == pytest.approx(10.0)
    assert dof == 6 - 3
    assert tsdata.noise_sigma(y, groups) == pytest.approx(np.sqrt(10.0 / 3))
    assert tsdata.noise_sigma(np.array([1.0, 2.0]), np.array([0, 1])) is None
