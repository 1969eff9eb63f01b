"""Aerodynamic truths: the packaged F-16 and GTM tables against their NASA sources, the
DAVE-ML, Python and database kinds, and bad specs."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.io
import xarray as xr

from tunnelsid.data import BODY_COEFFICIENTS
from tunnelsid.database.daveml import read_daveml
from tunnelsid.errors import BadInput
from tunnelsid.rig import f16, gtm
from tunnelsid.rig.truth import load_truth, wind_to_body

# --- F-16 --------------------------------------------------------------------------------


def test_packaged_f16_tables_reproduce_the_16_dml_check_cases(f16_dml):
    model = read_daveml(f16_dml)
    assert len(model.shots) == 16
    n = 0
    for shot in model.shots:
        got = f16.coefficients_from_dml_inputs({model.resolve(s.key): s.value for s in shot.inputs})
        for s in shot.outputs:
            name = f16.DML_OUTPUTS.get(model.resolve(s.key))
            if name:
                assert float(got[name]) == pytest.approx(s.value, abs=s.tol), (shot.name, name)
                n += 1
    assert n == 16 * 6


# Frozen from F16_aero.dml (NASA), so they hold without the shared folder: vt 300 ft/s.
SKEWED = dict(
    alpha=16.2,
    beta=-3.24,
    de=4.567,
    da=7.654,
    dr=-2.991,
    p_hat=0.56 * 30 / 600,
    q_hat=-0.76 * 11.32 / 600,
    r_hat=-0.94 * 30 / 600,
)
SKEWED_OUT = dict(
    CX=0.04794994533333,
    CY=0.02735386000000,
    CZ=-0.72934852554344,
    Cl=-0.02691784012800,
    Cm=0.05917625733333,
    Cn=0.01352664052800,
)
NOMINAL_OUT = dict(CX=-0.004, CY=0.0, CZ=-0.416, Cl=0.0, Cm=-0.005, Cn=0.0)  # alpha 5


def test_f16_truth_gives_frozen_nasa_values_without_the_shared_folder():
    truth = load_truth({"kind": "f16"})
    got = truth({k: np.array([0.0, v]) for k, v in SKEWED.items()} | {"alpha": [5.0, 16.2]})
    for name in BODY_COEFFICIENTS:
        assert got[name][1] == pytest.approx(SKEWED_OUT[name], abs=1e-6)  # the file's tol
        assert got[name][0] == pytest.approx(NOMINAL_OUT[name], abs=1e-6)
    # Table nodes come back exactly: CZ0(alpha=10) and Cm0(de=-12, alpha=25) of the file.
    node = f16.coefficients(alpha=[10.0, 25.0], de=[0.0, -12.0])
    assert node["CZ"][0] == -0.731 and node["Cm"][1] == 0.119


def test_truth_defaults_missing_inputs_to_zero_and_keeps_the_state_shape():
    truth = load_truth()  # f16 by default
    alpha = np.linspace(-4.0, 20.0, 12).reshape(3, 4)
    got = truth({"alpha": alpha, "time": 5.0})
    full = truth({"alpha": alpha, "beta": 0.0, "de": 0.0, "da": 0.0, "dr": 0.0})
    assert set(got) == set(BODY_COEFFICIENTS)
    for name in BODY_COEFFICIENTS:
        assert got[name].shape == (3, 4)
        np.testing.assert_array_equal(got[name], full[name])


def test_dimensional_rates_become_non_dimensional_with_the_reference_lengths():
    truth = load_truth({"kind": "f16"})
    V, q = 40.0, 20.0  # m/s, deg/s
    q_hat = np.radians(q) * truth.reference["c"] / (2 * V)
    a = truth({"alpha": 8.0, "q": q, "V": V})
    b = truth({"alpha": 8.0, "q_hat": q_hat})
    assert a["Cm"] == pytest.approx(b["Cm"], abs=1e-15) and a["Cm"] != truth({"alpha": 8.0})["Cm"]
    assert truth.reference["c"] == pytest.approx(11.32 * 0.3048)


def test_f16_describe_gives_the_valid_ranges():
    d = load_truth({"kind": "f16"}).describe()
    assert d["kind"] == "f16" and d["outputs"] == list(BODY_COEFFICIENTS)
    assert d["inputs"]["alpha"]["range"] == [-10.0, 45.0]
    assert d["inputs"]["beta"]["range"] == [-30.0, 30.0]
    assert d["inputs"]["de"] == {"units": "deg", "default": 0.0, "range": [-24.0, 24.0]}


# --- GTM ------------------------------------------------------------------------------------


def _mat(gtm_mat):
    return scipy.io.loadmat(gtm_mat, squeeze_me=True, struct_as_record=False)


F32 = 2.0**-24  # the packaged tables are float32: relative rounding


def test_gtm_static_surface_matches_the_mat_at_every_grid_node(gtm_mat):
    bas = _mat(gtm_mat)["C6_bas"]
    a, b = np.meshgrid(bas.alpha.astype(float), bas.beta.astype(float), indexing="ij")
    got = load_truth({"kind": "gtm"})({"alpha": a, "beta": b})
    for k, name in enumerate(BODY_COEFFICIENTS):
        np.testing.assert_allclose(got[name], bas.data[..., k], rtol=F32, atol=1e-12)


def test_gtm_control_and_rate_increments_match_the_mat_at_nodes(gtm_mat):
    m = _mat(gtm_mat)
    bas, ele, ail, rud, q = m["C6_bas"], m["dC3_ele"], m["dC6_ail"], m["dC6_rud"], m["dC3_q"]
    i, j = 9, 18  # alpha 12, beta 10
    alpha, beta = float(bas.alpha[i]), float(bas.beta[j])
    base = gtm.coefficients(alpha, beta)
    # Up to four float32-rounded table values of magnitude below 2 enter each difference.
    tol = dict(rel=0, abs=4 * 2.0 * F32)
    # Elevator at stabilizer 0: CX, CZ, Cm increments.
    d = gtm.coefficients(alpha, beta, de=-20.0)
    stab0 = list(ele.stab).index(0)
    for k, name in enumerate(("CX", "CZ", "Cm")):
        assert d[name] - base[name] == pytest.approx(ele.data[i, j, stab0, 1, k], **tol)
    # Rudder -30 (a node of the negative-only table).
    d = gtm.coefficients(alpha, beta, dr=-30.0)
    for k, name in enumerate(BODY_COEFFICIENTS):
        assert d[name] - base[name] == pytest.approx(rud.data[i, j, 1, k], **tol)
    # Ailerons: right at +20 plus the left one, the mirror image of the right at -20.
    d = gtm.coefficients(alpha, beta, da=20.0)
    jm = list(bas.beta).index(-beta)
    mirror = np.array([1, -1, 1, -1, 1, -1])
    expected = ail.data[i, j, 5] + mirror * ail.data[i, jm, 1]
    for k, name in enumerate(BODY_COEFFICIENTS):
        assert d[name] - base[name] == pytest.approx(expected[k], **tol)
    # Pitch rate at a node (alpha 12 is row 10 of dC3_q), relative to zero rate.
    iq = list(q.alpha).index(12)
    d = gtm.coefficients(alpha, beta, q_hat=float(q.qhat[13]))
    for k, name in enumerate(("CX", "CZ", "Cm")):
        assert d[name] - base[name] == pytest.approx(q.data[iq, 13, k] - q.data[iq, 7, k], **tol)


def test_gtm_rudder_is_antisymmetric_at_zero_sideslip():
    left, right = gtm.coefficients(6.0, 0.0, dr=-17.0), gtm.coefficients(6.0, 0.0, dr=17.0)
    for name in ("CY", "Cl", "Cn"):
        assert right[name] == pytest.approx(-left[name], abs=1e-12)
    assert right["Cn"] < 0  # trailing edge left, nose left, as the F-16
    assert right["CX"] == pytest.approx(left["CX"], abs=1e-12)


def test_gtm_interpolates_linearly_between_nodes_and_has_a_pitch_break():
    truth = load_truth({"kind": "gtm"})
    lo, hi, mid = (truth({"alpha": a, "beta": 2.0}) for a in (12.0, 13.0, 12.25))
    for name in BODY_COEFFICIENTS:
        assert mid[name] == pytest.approx(0.75 * lo[name] + 0.25 * hi[name], abs=1e-12)
    cm = truth({"alpha": np.array([4.0, 8.0, 14.0, 18.0])})["Cm"]
    slope_low = (cm[1] - cm[0]) / 4.0
    slope_break = (cm[3] - cm[2]) / 4.0
    assert slope_break < 2.0 * slope_low < 0  # the nose-down break past 14 deg
    assert truth.describe()["inputs"]["alpha"]["range"] == [-5.0, 85.0]


# --- DAVE-ML, Python, database -----------------------------------------------------------


def test_daveml_truth_of_the_f16_file_equals_the_packaged_f16(f16_dml):
    via_file = load_truth({"kind": "daveml", "path": str(f16_dml)})
    packaged = load_truth({"kind": "f16"})
    rng = np.random.default_rng(2)
    state = {
        "alpha": rng.uniform(-10, 45, 50),
        "beta": rng.uniform(-30, 30, 50),
        "de": rng.uniform(-24, 24, 50),
        "da": rng.uniform(-20, 20, 50),
        "dr": rng.uniform(-30, 30, 50),
        "p_hat": rng.uniform(-0.1, 0.1, 50),
        "q_hat": rng.uniform(-0.02, 0.02, 50),
        "r_hat": rng.uniform(-0.1, 0.1, 50),
        "V": 80.0,
    }
    a, b = via_file(state), packaged(state)
    for name in BODY_COEFFICIENTS:
        np.testing.assert_allclose(a[name], b[name], rtol=0, atol=1e-12)
    assert via_file.input_map["el"][0] == "de" and via_file.input_map["vt"][0] == "V"
    assert via_file.describe()["inputs"]["alpha"]["range"] == [-10.0, 45.0]


def test_daveml_truth_with_explicit_mapping_and_wind_axis_outputs(tmp_path):
    from tunnelsid.database.daveml import write_daveml

    a = np.array([0.0, 10.0, 20.0])
    path = write_daveml(
        tmp_path / "w.dml",
        header={"name": "wind"},
        inputs={"aoa_x": "deg"},
        outputs={"lift": "1", "drag": "1"},
        tables={
            "lift": {"breakpoints": {"aoa_x": a}, "values": 0.1 * a},
            "drag": {"breakpoints": {"aoa_x": a}, "values": 0.02 + 0.001 * a},
        },
    )
    truth = load_truth(
        {
            "kind": "daveml",
            "path": str(path),
            "inputs": {"aoa_x": "alpha"},
            "outputs": {"lift": "CL", "drag": "CD"},
        }
    )
    got = truth({"alpha": 10.0})
    CX, _, CZ = wind_to_body(1.0, 0.03, 0.0, 10.0, 0.0)
    assert got["CX"] == pytest.approx(CX) and got["CZ"] == pytest.approx(CZ)


def test_daveml_truth_tells_lift_CL_from_rolling_moment_Cl(tmp_path):
    from tunnelsid.database.daveml import write_daveml

    a = np.array([0.0, 10.0])
    tables = {
        k: {"breakpoints": {"alpha": a}, "values": v * a}
        for k, v in (("CL", 0.1), ("CD", 0.001), ("Cl", -0.002))
    }
    path = write_daveml(
        tmp_path / "c.dml",
        header={"name": "case"},
        inputs={"alpha": "deg"},
        outputs={k: "1" for k in tables},
        tables=tables,
    )
    truth = load_truth({"kind": "daveml", "path": str(path)})
    assert truth.output_map == {"CL": "CL", "CD": "CD", "Cl": "Cl"}
    got = truth({"alpha": 10.0})
    assert got["Cl"] == pytest.approx(-0.02)
    assert got["CZ"] == pytest.approx(wind_to_body(1.0, 0.01, 0.0, 10.0, 0.0)[2])


def test_wind_to_body_inverts_the_reduction_wind_axes():
    steps = pytest.importorskip("tunnelsid.reduce.steps")
    rng = np.random.default_rng(4)
    F = rng.normal(size=(20, 3))
    alpha, beta = rng.uniform(-10, 30, 20), rng.uniform(-15, 15, 20)
    LDY = steps.wind_axes(F, alpha, beta)
    back = np.stack(wind_to_body(LDY[:, 0], LDY[:, 1], LDY[:, 2], alpha, beta), axis=1)
    np.testing.assert_allclose(back, F, rtol=0, atol=1e-12)


FLAT_PLATE = """
import numpy as np

def flat_plate(state):
    # wind-axis CL, CD of a flat plate, plus a drift with time
    a = np.radians(state["alpha"])
    return {"CL": 2 * np.pi * a, "CD": 0.01 + 0.0 * a, "Cm": -0.1 * a + 0.001 * state["time"]}
"""


def test_python_truth_imports_the_function_and_passes_the_whole_state(tmp_path, monkeypatch):
    (tmp_path / "plate_truth_mod.py").write_text(FLAT_PLATE)
    monkeypatch.syspath_prepend(str(tmp_path))
    truth = load_truth({"kind": "python", "function": "plate_truth_mod:flat_plate"})
    got = truth({"alpha": np.array([0.0, 5.0]), "time": np.array([0.0, 100.0])})
    CX, _, CZ = wind_to_body(2 * np.pi * np.radians(5.0), 0.01, 0.0, 5.0, 0.0)
    assert got["CX"][1] == pytest.approx(CX) and got["CZ"][1] == pytest.approx(CZ)
    assert got["Cm"][1] == pytest.approx(-0.1 * np.radians(5.0) + 0.1)
    assert got["Cl"].tolist() == [0.0, 0.0]


def test_database_truth_round_trips_a_gridded_database(tmp_path):
    alpha = np.array([-4.0, 0.0, 4.0, 8.0, 12.0])
    beta = np.array([5.0, 0.0, -5.0])  # decreasing: handled
    de = np.array([-10.0, 0.0, 10.0])
    truth_f16 = load_truth({"kind": "f16"})
    A, B, D = np.meshgrid(alpha, beta, de, indexing="ij")
    C = truth_f16({"alpha": A, "beta": B, "de": D})
    db = xr.Dataset(
        {k: (("alpha", "beta", "de"), C[k], {"units": "1"}) for k in BODY_COEFFICIENTS},
        coords={"alpha": alpha, "beta": beta, "de": de},
    )
    db.to_netcdf(tmp_path / "db.nc")
    truth = load_truth({"kind": "database", "path": "db.nc"}, base_dir=tmp_path)
    assert truth.inputs == ("alpha", "beta", "de")
    at_nodes = truth({"alpha": A, "beta": B, "de": D})
    for k in BODY_COEFFICIENTS:
        np.testing.assert_allclose(at_nodes[k], C[k], rtol=0, atol=1e-12)
    between = truth({"alpha": 2.0, "beta": 2.5, "de": -5.0})
    corners = [
        truth_f16({"alpha": a, "beta": b, "de": d})["CZ"]
        for a in (0.0, 4.0)
        for b in (0.0, 5.0)
        for d in (-10.0, 0.0)
    ]
    assert float(between["CZ"]) == pytest.approx(np.mean(corners), abs=1e-12)
    assert truth.describe()["inputs"]["beta"]["range"] == [-5.0, 5.0]


def test_database_truth_converts_wind_axis_databases(tmp_path):
    alpha = np.array([0.0, 10.0])
    db = xr.Dataset(
        {"CL": ("alpha", [0.0, 1.0]), "CD": ("alpha", [0.02, 0.05]), "Cm": ("alpha", [0.0, -0.1])},
        coords={"alpha": alpha},
    )
    db.to_netcdf(tmp_path / "w.nc")
    got = load_truth({"kind": "database", "path": str(tmp_path / "w.nc")})({"alpha": 10.0})
    CX, CY, CZ = wind_to_body(1.0, 0.05, 0.0, 10.0, 0.0)
    assert (got["CX"], got["CY"], got["CZ"]) == pytest.approx((CX, CY, CZ))
    assert got["Cm"] == pytest.approx(-0.1)


def test_bad_states_are_one_line_errors():
    truth = load_truth()
    with pytest.raises(BadInput, match="'alpha' is not numeric"):
        truth({"alpha": "high"})
    with pytest.raises(BadInput, match="do not broadcast"):
        truth({"alpha": np.zeros(3), "beta": np.zeros(4)})


@pytest.mark.parametrize(
    "spec, field",
    [
        ({"kind": "x29"}, "truth.kind"),
        ({"kind": "daveml"}, "truth.path"),
        ({"kind": "daveml", "path": "/nonexistent/f.dml"}, "f.dml"),
        ({"kind": "python"}, "truth.function"),
        ({"kind": "python", "function": "os.path"}, "truth.function"),
        ({"kind": "python", "function": "nonexistent_module_xyz:f"}, "truth.function"),
        ({"kind": "database", "path": "/nonexistent/db.nc"}, "truth.path"),
        ({"kind": "f16", "colour": "red"}, "truth.colour"),
        ({"kind": "f16", "reference": {"b": -1.0}}, "truth.reference"),
    ],
)
def test_bad_specs_name_the_field(spec, field):
    with pytest.raises(BadInput, match=field.replace(".", r"\.")):
        load_truth(spec)
