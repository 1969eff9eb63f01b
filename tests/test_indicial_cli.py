"""``tunnelsid indicial`` and dynamic runs on the simulated tunnel."""

from __future__ import annotations

import json

import numpy as np
import pytest
import xarray as xr
from test_indicial_support import HELD_OUT, TERMS, TRAIN, dataset

import tunnelsid as ts
from tunnelsid.cli import main
from tunnelsid.model.indicial import IndicialModel, dynamic_runs, runs_frame


@pytest.fixture
def files(tmp_path):
    train, held = tmp_path / "train.nc", tmp_path / "held.csv"
    dataset(TRAIN, seed=21).to_netcdf(train)
    frame = runs_frame(dynamic_runs(dataset(HELD_OUT, seed=22)))
    frame.to_csv(held, index=False)  # the CSV form: a run column, l/V given on the line
    return train, held


def test_cli_json_prints_one_model_object_and_writes_the_file(files, tmp_path, capsys):
    train, _ = files
    out = tmp_path / "m.json"
    assert main(["indicial", str(train), "--response", "CL", "--json", "-o", str(out)]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["a"]["terms"] == TERMS["a"] and printed["b"]["terms"] == TERMS["b"]
    saved = IndicialModel.from_json(out)
    assert saved.to_json()["a"] == printed["a"]


def test_cli_validates_on_held_out_csv_and_reports_components(files, tmp_path, capsys):
    train, held = files
    fig = tmp_path / "loops.html"
    args = ["indicial", str(train), "-r", "CL", "--validate", str(held), "--components"]
    args += ["--figure", str(fig)]
    assert main([*args, "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    # the held-out CSV has no l/V attrs; its V column and the model's l are used
    assert out["validation"]["rms"] < 1.5 * 0.004
    assert len(out["components"]) == 5  # the five oscillation runs of TRAIN
    assert main(args) == 0
    text = capsys.readouterr().out
    assert "held-out runs" in text and "a         alpha" in text
    html = fig.read_text()
    assert "plotly" in html and html.count("quasi-steady") >= 1


def test_cli_given_terms_and_quasi_steady(files, capsys):
    train, _ = files
    assert (
        main(["indicial", str(train), "-r", "CL", "--a-terms", "1", "--b-terms", "1", "--json"])
        == 0
    )
    out = json.loads(capsys.readouterr().out)
    assert out["a"]["terms"] == ["1"] and out["b"]["terms"] == ["1"]
    assert main(["indicial", str(train), "-r", "CL", "--quasi-steady", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["a"]["terms"] == [] and out["b"]["terms"] == []


@pytest.mark.parametrize(
    "args, message",
    [
        (["--response", "Cm"], "no variable 'Cm'"),
        (["--response", "CL", "--a-terms", "alpha^"], "cannot read"),
        (["--response", "CL", "--static", "missing.json"], "no such file"),
    ],
)
def test_cli_bad_input_is_one_line_and_exit_2(files, capsys, args, message):
    train, _ = files
    assert main(["indicial", str(train), *args]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1


def test_cli_missing_l_and_v_is_bad_input(tmp_path, capsys):
    path = tmp_path / "d.csv"
    runs_frame(dynamic_runs(dataset(TRAIN[:2], seed=0))).to_csv(path, index=False)
    assert main(["indicial", str(path), "-r", "CL"]) == 2
    assert "no l (m)" in capsys.readouterr().err
    assert main(["indicial", str(path), "-r", "CL", "--l", "0.25", "--V", "10", "--json"]) == 0


def test_top_level_api_identifies_from_a_dataset():
    m = ts.indicial(dataset(TRAIN, seed=23), response="CL", a_terms="1,alpha", b_terms="1,alpha")
    assert [str(t) for t in m.a.terms] == ["1", "alpha"]


@pytest.mark.slow
def test_dynamic_runs_on_the_simulated_tunnel_recover_its_unsteady_truth(tmp_path):
    from tunnelsid.campaign.dynamic import run_dynamic, trajectories_of
    from tunnelsid.design.dynamic import oscillation_schedule, ramp, schroeder_sweep
    from tunnelsid.model.indicial import validate
    from tunnelsid.model.indicial_identify import identify, quasi_steady
    from tunnelsid.rig import open_rig

    # rigs/sim.toml's truth: CZ lag a = -0.012 - 0.0008 alpha (1/deg), b = 60 - alpha (1/s).
    # Six forced oscillations to fit; a pitch-up and a pitch-down ramp and a Schroeder sweep
    # held out.
    schedule = oscillation_schedule(
        [6.0, 12.0], [2.0], [0.02, 0.05, 0.09], l=0.115, V=40.0, cycles=3
    )
    held_out = [
        ramp(4, 14, 20, hold=0.3),
        ramp(14, 4, 20, hold=0.3),
        schroeder_sweep(9, 2.5, 0.5, 5, 3.0),
    ]
    rig = open_rig(speed=0.0, seed=2)
    try:
        ds = run_dynamic(rig, [*trajectories_of(schedule), *held_out], qbar=1000.0, out=tmp_path)
    finally:
        rig.close()
    assert ds.sizes["run"] == 9
    for name in ("alpha", "alpha_dot", "q", "CL", "CZ", "Cm", "qbar", "V"):
        assert ds[name].dims == ("run", "time")
    rho = 101325.0 / (287.05 * 293.15)
    assert ds.attrs["V"] == pytest.approx(np.sqrt(2 * 1000.0 / rho), rel=0.03)
    assert ds.attrs["l"] == pytest.approx(0.115)
    assert np.allclose(ds["k"].values[:6], schedule["k"].values)  # the schedule travels along
    assert list(ds["input"].values[6:]) == ["ramp", "ramp", "schroeder_sweep"]
    back = xr.open_dataset(tmp_path / "dynamic.nc").load()
    assert np.allclose(back["CZ"].values, ds["CZ"].values, equal_nan=True)

    train, held = ds.isel(run=range(6)), ds.isel(run=[6, 7, 8])
    m = identify(train, "CZ", a_terms=["1", "alpha"], b_terms=["1", "alpha"])
    at = m.to_xarray([9.0])
    # within 3 coloured standard errors of the rig's truth at alpha = 9 deg
    assert abs(at["CZ_a"].item() - (-0.012 - 0.0008 * 9)) < 3 * at["CZ_a_std"].item()
    assert abs(at["CZ_b"].item() - (60.0 - 9.0)) < 3 * at["CZ_b_std"].item()
    # held-out ramps and sweep at the fit's noise level (1.5x accepts), quasi-steady far off
    selected = identify(train, "CZ")
    val = validate(selected, held, reference=quasi_steady(train, "CZ"))
    assert all(r["rms"] < 1.5 * selected.noise_sigma for r in val["per_run"]), val
    assert val["rms_reference"] > 2 * val["rms"]
