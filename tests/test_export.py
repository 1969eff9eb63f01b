"""Exports checked by real clients: JSBSim flies the exported aerodynamics, DAVE-ML passes its
own checkData, netCDF/zarr/CSV read back with the same numbers."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import xarray as xr

from tunnelsid.cli import main
from tunnelsid.database import (
    build_database,
    export,
    interpolate,
    read_jsbsim_aero,
    write_jsbsim_aircraft,
)
from tunnelsid.database.jsbsim import FT2_PER_M2, FT_PER_M
from tunnelsid.errors import BadInput
from tunnelsid.model import fit_terms

jsbsim = pytest.importorskip("jsbsim")

# JSBSim prints with %.17g? No: it reads our repr() numbers exactly, and its lookups are
# exact at nodes, so the only differences are float rounding of the product chain
# (~1e-15 relative); 1e-6 is the acceptance bound of the issue.
REL = 1e-6


def tunnel_points(n: int = 300, seed: int = 11) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    df = pd.DataFrame(
        {
            "alpha": rng.uniform(-4, 20, n),
            "beta": rng.uniform(-10, 10, n),
            "de": rng.uniform(-10, 10, n),
            "p_hat": rng.uniform(-0.05, 0.05, n),
            "q_hat": rng.uniform(-0.02, 0.02, n),
            "r_hat": rng.uniform(-0.05, 0.05, n),
        }
    )
    a, b, de, p, q, r = (df[c] for c in ("alpha", "beta", "de", "p_hat", "q_hat", "r_hat"))
    e = lambda s: rng.normal(0, s, n)  # noqa: E731
    df["CL"] = 0.1 + 0.08 * a - 0.0012 * a**2 + 0.01 * de + 5 * q + e(2e-3)
    df["CD"] = 0.03 + 0.0008 * a**2 + 0.0002 * de**2 + e(5e-4)
    df["CY"] = -0.012 * b + 0.2 * r + e(5e-4)
    df["Cl"] = -0.0015 * b - 0.4 * p + 0.00005 * a * b + e(2e-4)
    df["Cm"] = 0.02 - 0.006 * a - 0.02 * de - 12 * q - 0.3 * a * q + e(5e-4)
    df["Cn"] = 0.002 * b - 0.15 * r + e(2e-4)
    ca, sa = np.cos(np.radians(a)), np.sin(np.radians(a))
    df["CX"] = df.CL * sa - df.CD * ca
    df["CZ"] = -df.CL * ca - df.CD * sa
    return df


TERMS = {
    "CL": ["1", "alpha", "alpha^2", "de", "q_hat"],
    "CD": ["1", "alpha^2", "de^2"],
    "CY": ["beta", "r_hat"],
    "Cl": ["beta", "p_hat", "alpha*beta"],
    "Cm": ["1", "alpha", "de", "q_hat", "alpha*q_hat"],
    "Cn": ["beta", "r_hat"],
    "CX": ["1", "alpha", "alpha^2", "alpha^3", "de^2"],
    "CZ": ["1", "alpha", "alpha^2", "de", "q_hat"],
}
GRID = {
    "grid": {
        "alpha": {"start": -4.0, "stop": 20.0, "step": 4.0},
        "beta": {"values": [-10.0, -5.0, 0.0, 5.0, 10.0]},
        "de": {"values": [-10.0, 0.0, 10.0]},
    },
    "reference": {"S": 0.5, "b": 1.5, "c": 0.35},
}
REF = GRID["reference"]


@pytest.fixture(scope="module")
def points():
    return tunnel_points()


@pytest.fixture(scope="module")
def wind_models(points):
    return {r: fit_terms(points, r, TERMS[r]) for r in ("CL", "CD", "CY", "Cl", "Cm", "Cn")}


@pytest.fixture(scope="module")
def body_models(points):
    return {r: fit_terms(points, r, TERMS[r]) for r in ("CX", "CY", "CZ", "Cl", "Cm", "Cn")}


@pytest.fixture(scope="module")
def wind_db(wind_models):
    return build_database(list(wind_models.values()), GRID)


def _fly(root: Path, state: dict) -> jsbsim.FGFDMExec:
    """Load the exported aircraft in JSBSim and put it at ``state`` (deg, rad/s, ft/s)."""
    fdm = jsbsim.FGFDMExec(str(root))
    fdm.set_debug_level(0)
    assert fdm.load_model("tunnelsid_model")
    fdm["ic/h-sl-ft"] = 2000.0
    fdm["ic/vt-fps"] = state.get("vt", 150.0)
    fdm["ic/alpha-deg"] = state["alpha"]
    fdm["ic/beta-deg"] = state["beta"]
    for axis in "pqr":
        fdm[f"ic/{axis}-rad_sec"] = state.get(axis, 0.0)
    fdm["fcs/elevator-pos-deg"] = state["de"]
    assert fdm.run_ic()
    return fdm


def _jsbsim_state(fdm) -> dict:
    """tunnelsid inputs at the state JSBSim actually computed (angles deg, rates l/2V)."""
    return {
        "alpha": np.array([fdm["aero/alpha-deg"]]),
        "beta": np.array([fdm["aero/beta-deg"]]),
        "de": np.array([fdm["fcs/elevator-pos-deg"]]),
        "p_hat": np.array([fdm["aero/bi2vel"] * fdm["velocities/p-aero-rad_sec"]]),
        "q_hat": np.array([fdm["aero/ci2vel"] * fdm["velocities/q-aero-rad_sec"]]),
        "r_hat": np.array([fdm["aero/bi2vel"] * fdm["velocities/r-aero-rad_sec"]]),
    }


def _rel(a: float, b: float) -> float:
    return abs(a - b) / max(abs(b), 1e-300)


NODES = [
    {"alpha": 8.0, "beta": 5.0, "de": 0.0, "p": 0.3, "q": 0.2, "r": -0.25},
    {"alpha": -4.0, "beta": -10.0, "de": -10.0, "p": -0.2, "q": -0.3, "r": 0.1},
    {"alpha": 16.0, "beta": 0.0, "de": 10.0, "p": 0.0, "q": 0.5, "r": 0.0, "vt": 90.0},
]


def test_jsbsim_flies_the_exported_wind_axis_database_with_tunnelsid_forces_at_grid_nodes(
    tmp_path, wind_models, wind_db
):
    root = write_jsbsim_aircraft(wind_db, tmp_path)
    S = REF["S"] * FT2_PER_M2
    lengths = {"Cl": REF["b"] * FT_PER_M, "Cm": REF["c"] * FT_PER_M, "Cn": REF["b"] * FT_PER_M}
    for node in NODES:
        fdm = _fly(root, node)
        state = _jsbsim_state(fdm)
        qS = fdm["aero/qbar-psf"] * S
        assert fdm["metrics/Sw-sqft"] == pytest.approx(S, rel=1e-12)
        assert qS > 0
        # tunnelsid: the fitted models at this state, in lbf and lbf ft
        want = {r: m.predict(state)[0] * qS * lengths.get(r, 1.0) for r, m in wind_models.items()}
        got = {
            "CD": fdm["forces/fwx-aero-lbs"],  # JSBSim reports wind-axis D, Y, L magnitudes
            "CY": fdm["forces/fwy-aero-lbs"],
            "CL": fdm["forces/fwz-aero-lbs"],
            "Cl": fdm["moments/l-aero-lbsft"],  # AERORP = CG: moments about the MRC
            "Cm": fdm["moments/m-aero-lbsft"],
            "Cn": fdm["moments/n-aero-lbsft"],
        }
        for r in want:
            assert _rel(got[r], want[r]) < REL, (node, r, got[r], want[r])
        # every rate contribution is there by its own function
        q_part = fdm["aero/coefficient/Cm_q_hat"]
        m = wind_models["Cm"]
        c = dict(zip(map(str, m.terms), m.coefficients, strict=True))
        expect_q = (c["q_hat"] + c["alpha*q_hat"] * state["alpha"][0]) * state["q_hat"][0]
        assert _rel(q_part, expect_q * qS * lengths["Cm"]) < REL


def test_jsbsim_flies_a_body_axis_database_on_x_y_z(tmp_path, body_models):
    db = build_database(list(body_models.values()), GRID)
    root = write_jsbsim_aircraft(db, tmp_path)
    text = (root / "aircraft/tunnelsid_model/tunnelsid_model_aero.xml").read_text()
    assert '<axis name="X">' in text and '<axis name="LIFT">' not in text
    S = REF["S"] * FT2_PER_M2
    for node in NODES[:2]:
        fdm = _fly(root, node)
        state = _jsbsim_state(fdm)
        qS = fdm["aero/qbar-psf"] * S
        for r, prop in (("CX", "fbx"), ("CY", "fby"), ("CZ", "fbz")):
            want = body_models[r].predict(state)[0] * qS
            assert _rel(fdm[f"forces/{prop}-aero-lbs"], want) < REL, (node, r)


@pytest.mark.parametrize("angles", ["deg", "rad"])
def test_jsbsim_between_nodes_and_beyond_the_grid_interpolates_like_tunnelsid(
    tmp_path, wind_db, angles
):
    # linear interpolation commutes with the affine deg -> rad map of the breakpoints
    root = write_jsbsim_aircraft(wind_db, tmp_path, angles=angles)
    text = (root / "aircraft/tunnelsid_model/tunnelsid_model_aero.xml").read_text()
    assert f"aero/alpha-{angles}" in text and f"fcs/elevator-pos-{angles}" in text
    S = REF["S"] * FT2_PER_M2
    # off-node states, one beyond the grid in alpha and de (tables clamp at the ends)
    for node in ({"alpha": 5.3, "beta": 2.2, "de": -3.7}, {"alpha": 23.0, "beta": -7.5, "de": 14}):
        fdm = _fly(root, node)
        state = _jsbsim_state(fdm)
        table = interpolate(wind_db, state, ["CL", "CD", "Cm"])
        qS = fdm["aero/qbar-psf"] * S
        assert _rel(fdm["forces/fwz-aero-lbs"], float(table["CL"][0]) * qS) < REL
        assert _rel(fdm["forces/fwx-aero-lbs"], float(table["CD"][0]) * qS) < REL
        assert (
            _rel(fdm["moments/m-aero-lbsft"], float(table["Cm"][0]) * qS * REF["c"] * FT_PER_M)
            < REL
        )


def test_jsbsim_files_escape_names_and_descriptions(tmp_path, wind_db):
    import xml.etree.ElementTree as ET

    from tunnelsid.database import jsbsim_aerodynamics_xml

    db = wind_db.copy()
    db["CL"] = db["CL"].copy()
    db["CL"].attrs["long_name"] = 'lift <&"> -- coefficient'
    db.attrs["campaign"] = 'tunnel -- entry <&"1">'
    prefix = 'aero/c<&"x'  # lands in the function name attributes
    elevator = 'fcs/elev<&"-pos-deg'  # lands in independentVar text
    text = jsbsim_aerodynamics_xml(db, prefix=prefix, properties={"de": elevator})
    root = ET.fromstring(text)  # well-formed despite the names
    assert f"{prefix}/CL" in [f.get("name") for f in root.iter("function")]
    assert elevator in [v.text for v in root.iter("independentVar")]
    assert 'lift <&"> -- coefficient' in [d.text for d in root.iter("description")]
    # the aircraft file (a plain name: it is a folder) and its aerodynamics read back
    folder = write_jsbsim_aircraft(db, tmp_path, "model_1", properties={"de": elevator})
    aircraft = folder / "aircraft" / "model_1" / "model_1.xml"
    assert ET.parse(aircraft).getroot().find("aerodynamics").get("file") == "model_1_aero.xml"
    aero = read_jsbsim_aero(aircraft)
    state = {"alpha": np.array([3.0]), "beta": np.array([4.0]), "de": np.array([-2.5])}
    np.testing.assert_allclose(
        aero.coefficients(state, {"de": elevator})["CL"],
        interpolate(wind_db, state)["CL"],
        rtol=1e-12,
    )


JSBSIM_TABLE = """<aerodynamics><axis name="LIFT"><function name="aero/f"><product>
<property>aero/qbar-psf</property><table>
<independentVar lookup="row">aero/alpha-deg</independentVar>
<independentVar lookup="column">fcs/elevator-pos-deg</independentVar>{third}
{data}
</table></product></function></axis></aerodynamics>"""
BETA = '<independentVar lookup="table">aero/beta-deg</independentVar>'


@pytest.mark.parametrize(
    "third, data, needle",
    [
        ("", "<tableData>\n-10 10\n0 1 2\n5 3\n</tableData>", "a 2-D table is a row"),
        ("", "<tableData></tableData>", "a 2-D table is a row"),
        ("", "<tableData>\n-10 10\n0 1 x\n</tableData>", "not a list of numbers"),
        (BETA, '<tableData breakPoint="x">\n-10 10\n0 1 2\n</tableData>', "breakPoint"),
    ],
)
def test_a_jsbsim_table_that_is_no_table_is_bad_input(tmp_path, third, data, needle):
    """A JSBSim file read as a prior: a ragged or empty 2-D table, text among its numbers
    or a breakpoint that is no number is a one-line BadInput naming the file."""
    path = tmp_path / "aero.xml"
    path.write_text(JSBSIM_TABLE.format(third=third, data=data), encoding="utf-8")
    state = {"aero/qbar-psf": 1.0, "aero/alpha-deg": np.array([1.0])}
    state |= {"fcs/elevator-pos-deg": np.array([0.0]), "aero/beta-deg": np.array([0.0])}
    with pytest.raises(BadInput, match=needle) as info:
        read_jsbsim_aero(path).evaluate(state)
    assert "aero.xml" in str(info.value) and "\n" not in str(info.value)
    good = "<tableData>\n-10 10\n0 1 2\n5 3 4\n</tableData>"  # the same table, well formed
    path.write_text(JSBSIM_TABLE.format(third="", data=good), encoding="utf-8")
    np.testing.assert_allclose(read_jsbsim_aero(path).evaluate(state)["LIFT"], [1.9])


def test_reader_reads_the_exported_aerodynamics_back_as_the_database_coefficients(
    tmp_path, wind_db
):
    path = export(wind_db, "jsbsim", tmp_path / "aero.xml")
    aero = read_jsbsim_aero(path)
    state = {
        "alpha": np.array([-4.0, 3.0, 12.0, 25.0]),
        "beta": np.array([0.0, 4.0, -10, 2]),
        "de": np.array([0.0, -2.5, 10, 0]),
        "q_hat": np.array([0.0, 0.01, -0.01, 0.0]),
    }
    got = aero.coefficients(state)
    table = interpolate(wind_db, state)
    for r in ("CL", "CD", "CY", "Cl", "Cn"):
        np.testing.assert_allclose(
            got[r], table[r] + (table.get(f"{r}_q_hat", 0) * state["q_hat"]), rtol=1e-12, atol=1e-15
        )
    np.testing.assert_allclose(
        got["Cm"], table["Cm"] + table["Cm_q_hat"] * state["q_hat"], rtol=1e-12
    )


@pytest.mark.parametrize("aircraft", ["c172p", "f16", "737"])
def test_reader_evaluates_shipped_jsbsim_aircraft_as_jsbsim_does(aircraft):
    root = Path(jsbsim.get_default_root_dir())
    fdm = jsbsim.FGFDMExec(str(root))
    fdm.set_debug_level(0)
    assert fdm.load_model(aircraft)
    for k, v in {
        "ic/h-sl-ft": 5000,
        "ic/vt-fps": 300,
        "ic/alpha-deg": 7.0,
        "ic/beta-deg": 3.0,
        "ic/p-rad_sec": 0.1,
        "ic/q-rad_sec": 0.05,
        "ic/r-rad_sec": -0.05,
    }.items():
        fdm[k] = v
    fdm["fcs/elevator-cmd-norm"] = 0.3
    fdm["fcs/aileron-cmd-norm"] = -0.2
    fdm["fcs/rudder-cmd-norm"] = 0.1
    fdm.run_ic()
    fdm.run()
    aero = read_jsbsim_aero(root / "aircraft" / aircraft / f"{aircraft}.xml")
    values = aero.evaluate({p: fdm[p] for p in aero.inputs})
    compared = 0
    for name in aero.functions:
        want = fdm[name]
        assert float(values[name]) == pytest.approx(want, rel=1e-9, abs=1e-9), name
        compared += 1
    assert compared >= 10
    nonzero = [n for n in aero.functions if abs(fdm[n]) > 1e-6]
    assert len(nonzero) >= 8  # the state exercises most of the build-up


def test_jsbsim_export_refuses_four_dimensional_tables(tmp_path, wind_models):
    grid = {
        "grid": {
            "alpha": {"values": [0.0, 4]},
            "beta": {"values": [0.0, 4]},
            "de": {"values": [0.0, 4]},
            "mach": {"values": [0.1, 0.2]},
        }
    }
    db = build_database([wind_models["CL"]], grid)
    with pytest.raises(BadInput, match="at most 3"):
        export(db, "jsbsim", tmp_path / "aero.xml")
    assert not (tmp_path / "aero.xml").exists()


# -- netCDF, zarr, CSV, DAVE-ML ------------------------------------------------------------
@pytest.mark.parametrize("fmt, name", [("netcdf", "db.nc"), ("zarr", "db.zarr")])
def test_netcdf_and_zarr_exports_read_back_identical(tmp_path, wind_db, fmt, name):
    path = export(wind_db, fmt, tmp_path / name)
    back = xr.open_zarr(path) if fmt == "zarr" else xr.open_dataset(path)
    if fmt == "netcdf":  # the file's history says it was exported, one line more
        history = back.attrs.pop("history").splitlines()
        assert history[:-1] == wind_db.attrs["history"].splitlines()
        assert history[-1].endswith("exported as netCDF")
        back.attrs["history"] = wind_db.attrs["history"]
    xr.testing.assert_identical(back.load(), wind_db)
    back.close()
    export(wind_db.isel(alpha=slice(0, 2)), fmt, tmp_path / name)  # overwrite in place
    again = xr.open_zarr(path) if fmt == "zarr" else xr.open_dataset(path)
    assert again.sizes["alpha"] == 2
    again.close()


def test_csv_export_is_tidy_one_row_per_cell(tmp_path, wind_db):
    path = export(wind_db, None, tmp_path / "db.csv")
    df = pd.read_csv(path)
    assert len(df) == wind_db.extrapolated.size == 7 * 5 * 3
    assert list(df.columns[:3]) == ["alpha", "beta", "de"]
    row = df[(df.alpha == 8) & (df.beta == -5) & (df.de == 10)].iloc[0]
    cell = wind_db.sel(alpha=8.0, beta=-5.0, de=10.0)
    for v in ("CL", "CL_lower", "Cm_q_hat", "extrapolated"):
        assert row[v] == pytest.approx(float(cell[v]), rel=1e-15)


def test_daveml_export_read_back_passes_its_own_checkdata_at_tunnel_points(
    tmp_path, wind_db, points
):
    daveml = pytest.importorskip("tunnelsid.database.daveml")
    check = points.iloc[:6][["alpha", "beta", "de", "CL", "Cm"]]
    path = export(wind_db, "daveml", tmp_path / "db.dml", check_points=check)
    assert daveml.structure_problems(path) == []  # the S-119 content model (no DTD offline)
    model = daveml.read_daveml(path)
    results = model.check()
    assert len(results) >= 6 * 6  # six shots, each with every coefficient
    assert all(r.ok for r in results), [r for r in results if not r.ok][:3]
    got = model.evaluate(
        {"alpha": check.alpha.values, "beta": check.beta.values, "de": check.de.values}
    )
    table = interpolate(wind_db, {c: check[c].values for c in ("alpha", "beta", "de")})
    np.testing.assert_allclose(got[model.resolve("CL")], table["CL"], rtol=1e-12)


def test_cli_export_formats_and_bad_format_exit_2(tmp_path, wind_db, capsys):
    db = export(wind_db, "netcdf", tmp_path / "db.nc")
    assert (
        main(["export", str(db), "--format", "jsbsim", "-o", str(tmp_path / "a.xml"), "--json"])
        == 0
    )
    assert json.loads(capsys.readouterr().out) == {
        "path": str(tmp_path / "a.xml"),
        "format": "jsbsim",
    }
    assert "aero/alpha-deg" in (tmp_path / "a.xml").read_text()
    assert main(["export", str(db), "-o", str(tmp_path / "a.csv")]) == 0
    assert len(pd.read_csv(tmp_path / "a.csv")) == 105
    capsys.readouterr()
    assert main(["export", str(db), "-o", str(tmp_path / "a.bin")]) == 2
    assert "--format" in capsys.readouterr().err
    assert main(["export", str(tmp_path / "missing.nc"), "-o", str(tmp_path / "b.csv")]) == 2


def test_spline_terms_and_a_flap_effector_fly_in_jsbsim_at_grid_nodes(tmp_path):
    """A stall break (hinge term at 12 deg) and a flap effector d_flap: general terms, other
    effectors, another JSBSim property (fcs/flap-pos-deg)."""
    rng = np.random.default_rng(8)
    n = 200
    df = pd.DataFrame({"alpha": rng.uniform(-4, 24, n), "d_flap": rng.uniform(0, 30, n)})
    df["CL"] = (
        0.1
        + 0.09 * df.alpha
        - 0.012 * np.maximum(df.alpha - 12, 0) ** 2
        + 0.012 * df.d_flap
        + rng.normal(0, 2e-3, n)
    )
    df["Cm"] = -0.004 * df.alpha - 0.002 * df.d_flap + rng.normal(0, 5e-4, n)
    cl = fit_terms(df, "CL", ["1", "alpha", "max(alpha-12,0)^2", "d_flap"])
    cm = fit_terms(df, "Cm", ["1", "alpha", "d_flap", "alpha*d_flap"])
    grid = {
        "grid": {
            "alpha": {"start": -4, "stop": 24, "step": 2},
            "d_flap": {"values": [0.0, 10.0, 20.0, 30.0]},
        },
        "reference": {"S": 1.2, "b": 3.0, "c": 0.45},
    }
    db = build_database([cl, cm], grid)
    cells = {"alpha": np.repeat(db.alpha.values, 4), "d_flap": np.tile(db.d_flap.values, 15)}
    np.testing.assert_allclose(db.CL.values.ravel(), cl.predict(cells), rtol=1e-13)
    root = write_jsbsim_aircraft(db, tmp_path)
    S, c = 1.2 * FT2_PER_M2, 0.45 * FT_PER_M
    for alpha, flap in ((14.0, 20.0), (-2.0, 0.0), (24.0, 30.0)):
        fdm = jsbsim.FGFDMExec(str(root))
        fdm.set_debug_level(0)
        assert fdm.load_model("tunnelsid_model")
        fdm["ic/h-sl-ft"], fdm["ic/vt-fps"] = 1000.0, 120.0
        fdm["ic/alpha-deg"], fdm["ic/beta-deg"] = alpha, 0.0
        fdm["fcs/flap-pos-deg"] = flap
        assert fdm.run_ic()
        state = {
            "alpha": np.array([fdm["aero/alpha-deg"]]),
            "d_flap": np.array([fdm["fcs/flap-pos-deg"]]),
        }
        qS = fdm["aero/qbar-psf"] * S
        assert _rel(fdm["forces/fwz-aero-lbs"], cl.predict(state)[0] * qS) < REL
        assert _rel(fdm["moments/m-aero-lbsft"], cm.predict(state)[0] * qS * c) < REL


def test_cli_export_aircraft_folder_loads_in_jsbsim(tmp_path, wind_db, capsys):
    db = export(wind_db, "netcdf", tmp_path / "db.nc")
    code = main(
        [
            "export",
            str(db),
            "--format",
            "jsbsim",
            "--aircraft",
            "wt_model",
            "-o",
            str(tmp_path / "sim"),
            "--json",
        ]
    )
    out = json.loads(capsys.readouterr().out)
    assert code == 0 and out["root"] == str(tmp_path / "sim")
    fdm = jsbsim.FGFDMExec(out["root"])
    fdm.set_debug_level(0)
    assert fdm.load_model("wt_model")
    assert fdm["metrics/Sw-sqft"] == pytest.approx(REF["S"] * FT2_PER_M2, rel=1e-12)
    assert fdm["metrics/cbarw-ft"] == pytest.approx(REF["c"] * FT_PER_M, rel=1e-12)


def test_nasa_gtm_tables_fly_in_jsbsim_as_three_dimensional_tables(gtm_mat, tmp_path):
    """Real data: the NASA GTM T-2 static tables plus the rudder increments (alpha x beta x
    rudder, 32 x 27 x 4) as a body-axis database, exported to JSBSim 3-D tables."""
    from scipy.io import loadmat

    m = loadmat(gtm_mat, squeeze_me=True, struct_as_record=False)
    bas, rud = m["C6_bas"], m["dC6_rud"]
    np.testing.assert_array_equal(rud.alpha, bas.alpha)
    total = bas.data[:, :, None, :] + rud.data  # (alpha, beta, rudder, [CX CY CZ Cl Cm Cn])
    names = ["CX", "CY", "CZ", "Cl", "Cm", "Cn"]
    coords = {
        "alpha": np.asarray(bas.alpha, float),
        "beta": np.asarray(bas.beta, float),
        "dr": np.asarray(rud.rud, float),
    }
    db = xr.Dataset(
        {c: (("alpha", "beta", "dr"), total[..., k], {"units": "1"}) for k, c in enumerate(names)},
        coords=coords,
        attrs={"reference_area_m2": 0.5483, "reference_span_m": 2.088, "reference_chord_m": 0.279},
    )
    root = write_jsbsim_aircraft(db, tmp_path)
    S, b, c = 0.5483 * FT2_PER_M2, 2.088 * FT_PER_M, 0.279 * FT_PER_M
    lengths = {"Cl": b, "Cm": c, "Cn": b}
    props = {
        "CX": "forces/fbx-aero-lbs",
        "CY": "forces/fby-aero-lbs",
        "CZ": "forces/fbz-aero-lbs",
        "Cl": "moments/l-aero-lbsft",
        "Cm": "moments/m-aero-lbsft",
        "Cn": "moments/n-aero-lbsft",
    }
    nodes = [(6, 13, 3), (10, 16, 1), (14, 9, 0), (8, 20, 2)]  # through the stall region
    for ia, ib, ir in nodes:
        state = {"alpha": coords["alpha"][ia], "beta": coords["beta"][ib], "de": 0.0}
        fdm = _fly(root, state)
        fdm["fcs/rudder-pos-deg"] = coords["dr"][ir]
        assert fdm.run_ic()
        assert fdm["aero/alpha-deg"] == pytest.approx(state["alpha"], abs=1e-9)
        qS = fdm["aero/qbar-psf"] * S
        for k, name in enumerate(names):
            want = total[ia, ib, ir, k] * qS * lengths.get(name, 1.0)
            # relative 1e-6; side/roll/yaw near zero at beta ~ 0 compare at 1e-9 qS absolute
            assert abs(fdm[props[name]] - want) <= REL * max(abs(want), 1e-3 * qS), (name, ia)
    # between nodes, JSBSim's trilinear lookup is tunnelsid's interpolation of the database
    fdm = _fly(root, {"alpha": 11.3, "beta": -3.7, "de": 0.0})
    fdm["fcs/rudder-pos-deg"] = -17.0
    assert fdm.run_ic()
    got = interpolate(
        db, {"alpha": fdm["aero/alpha-deg"], "beta": fdm["aero/beta-deg"], "dr": -17.0}
    )
    qS = fdm["aero/qbar-psf"] * S
    assert _rel(fdm["forces/fbz-aero-lbs"], float(got["CZ"]) * qS) < REL
    assert _rel(fdm["moments/n-aero-lbsft"], float(got["Cn"]) * qS * b) < REL


def test_csv_of_a_database_on_disk_is_written_slab_by_slab(tmp_path, wind_db):
    from tunnelsid.database import open_database, write_tidy_csv

    nc = export(wind_db, "netcdf", tmp_path / "db.nc")
    lazy = open_database(nc)
    assert lazy.CL.chunks is not None  # dask-backed, not loaded
    write_tidy_csv(lazy, tmp_path / "slabs.csv", max_cells=16)  # 7 slabs of 15 cells
    whole = pd.read_csv(export(wind_db, "csv", tmp_path / "whole.csv"))
    pd.testing.assert_frame_equal(pd.read_csv(tmp_path / "slabs.csv"), whole)
    lazy.close()
