"""DAVE-ML reader and writer: the NASA F-16 file's own check cases, MathML build-ups,
interpolation rules, and write -> read round trips (tables exact, checkData passing)."""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import xarray as xr
from scipy.interpolate import RegularGridInterpolator

from tunnelsid.database.daveml import (
    parse_daveml,
    read_daveml,
    structure_problems,
    write_database_daveml,
    write_daveml,
)
from tunnelsid.errors import BadInput

F16_OUTPUTS = ["cx", "cy", "cz", "cl", "cm", "cn"]


# --- the NASA F-16 file ----------------------------------------------------------------


def test_f16_file_passes_all_16_check_cases(f16_dml):
    model = read_daveml(f16_dml)
    results = model.check()
    shots = {r.shot for r in results}
    assert len(shots) == 16
    assert len(results) == 16 * 9  # 6 coefficients + 3 reference lengths/areas per shot
    failed = [r for r in results if not r.ok]
    assert not failed, failed
    # The file's tolerance is 1e-6 absolute; the reader is far inside it.
    assert max(abs(r.got - r.expected) for r in results) < 1e-9


def test_f16_internal_values_match_too(f16_dml):
    results = read_daveml(f16_dml).check(internal=True)
    assert len(results) > 16 * 9
    assert all(r.ok for r in results), [r for r in results if not r.ok]


def test_f16_inputs_and_outputs_are_the_flagged_ones(f16_dml):
    model = read_daveml(f16_dml)
    assert model.inputs == ["vt", "alpha", "beta", "p", "q", "r", "el", "ail", "rdr"]
    assert set(F16_OUTPUTS) <= set(model.outputs)
    assert model.input_ranges()["alpha"] == (-10.0, 45.0)
    assert model.resolve("angleOfAttack") == "alpha"
    assert model.constants("cy0") == [-0.02, 0.021, 0.086]  # the CY build-up's numbers


def test_f16_evaluation_is_vectorised_over_the_shots(f16_dml):
    model = read_daveml(f16_dml)
    rows = [{model.resolve(s.key): s.value for s in shot.inputs} for shot in model.shots]
    batch = {k: np.array([r[k] for r in rows]) for k in rows[0]}
    out = model.evaluate(batch, outputs=F16_OUTPUTS)
    for i, shot in enumerate(model.shots):
        for s in shot.outputs:
            k = model.resolve(s.key)
            if k in out:
                assert out[k][i] == pytest.approx(s.value, abs=1e-9)
    # Broadcasting: a 2-D alpha grid against scalars keeps its shape.
    grid = model.evaluate(
        {**{k: 0.0 for k in model.inputs}, "vt": 300.0, "alpha": np.zeros((3, 4))}
    )
    assert grid["cx"].shape == (3, 4) and grid["cbar"].shape == (3, 4)


def test_missing_input_is_named(f16_dml):
    model = read_daveml(f16_dml)
    with pytest.raises(BadInput, match="'rdr'"):
        model.evaluate({k: 0.0 for k in model.inputs if k != "rdr"})


# --- MathML and tables on small files made here -----------------------------------------

HEAD = """<?xml version="1.0"?>
<DAVEfunc xmlns="http://daveml.org/2010/DAVEML">
<fileHeader><author name="t" org="t"/><creationDate date="2026-01-01"/></fileHeader>
"""
M = 'xmlns="http://www.w3.org/1998/Math/MathML"'


def _model(body: str):
    return parse_daveml(HEAD + body + "</DAVEfunc>")


def test_mathml_operators_evaluate_elementwise():
    calc = f"""
<variableDef name="x" varID="x" units="nd"><isInput/></variableDef>
<variableDef name="y" varID="y" units="nd">
 <calculation><math {M}><apply><plus/>
   <apply><power/><ci>x</ci><cn>2</cn></apply>
   <apply><minus/><apply><abs/><ci>x</ci></apply></apply>
   <apply><times/><cn>3</cn><apply><sin/><ci>x</ci></apply></apply>
   <apply><divide/><ci>x</ci><cn>4</cn></apply>
   <apply><minus/><cn>1</cn><apply><cos/><ci>x</ci></apply></apply>
 </apply></math></calculation><isOutput/></variableDef>
<variableDef name="s" varID="s" units="nd">
 <calculation><math {M}><piecewise>
   <piece><cn>-1</cn><apply><lt/><ci>x</ci><cn>0</cn></apply></piece>
   <piece><cn>0</cn><apply><eq/><ci>x</ci><cn>0</cn></apply></piece>
   <otherwise><cn>1</cn></otherwise></piecewise></math></calculation><isOutput/></variableDef>
<variableDef name="e" varID="e" units="nd">
 <calculation><math {M}><apply><max/><cn type="e-notation">2<sep/>-1</cn>
   <apply><root/><degree><cn>3</cn></degree><ci>x</ci></apply></apply></math></calculation>
 <isOutput/></variableDef>
"""
    x = np.array([-2.0, 0.0, 0.5, 8.0])
    out = _model(calc).evaluate({"x": x})
    expected = x**2 - np.abs(x) + 3 * np.sin(x) + x / 4 + (1 - np.cos(x))
    np.testing.assert_allclose(out["y"], expected, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(out["s"], [-1, 0, 1, 1])
    np.testing.assert_allclose(out["e"], np.maximum(0.2, np.cbrt(x)))


TABLE_1D = """
<variableDef name="x" varID="x" units="deg"><isInput/></variableDef>
<variableDef name="y" varID="y" units="nd"><isOutput/></variableDef>
<breakpointDef bpID="X"><bpVals>0, 1, 3</bpVals></breakpointDef>
<function name="f"><independentVarRef varID="x" {attrs}/><dependentVarRef varID="y"/>
 <functionDefn><griddedTableDef gtID="T"><breakpointRefs><bpRef bpID="X"/></breakpointRefs>
 <dataTable>10, 20, 60</dataTable></griddedTableDef></functionDefn></function>
"""


@pytest.mark.parametrize(
    "attrs, expected",
    [
        ('extrapolate="neither"', [10, 15, 40, 60]),
        ('extrapolate="both"', [0, 15, 40, 80]),
        ('extrapolate="min"', [0, 15, 40, 60]),
        ('extrapolate="max"', [10, 15, 40, 80]),
        ('extrapolate="both" min="-0.5" max="3.5"', [5, 15, 40, 70]),
        ('interpolate="discrete"', [10, 20, 60, 60]),
        ('interpolate="floor"', [10, 10, 20, 60]),
        ('interpolate="ceiling"', [10, 20, 60, 60]),
    ],
)
def test_interpolation_and_extrapolation_follow_the_independent_var_ref(attrs, expected):
    model = _model(TABLE_1D.format(attrs=attrs))
    got = model.evaluate({"x": np.array([-1.0, 0.5, 2.0, 4.0])})["y"]
    np.testing.assert_allclose(got, expected)


def test_gridded_tables_vary_the_last_breakpoint_fastest():
    body = """
<variableDef name="a" varID="a" units="nd"><isInput/></variableDef>
<variableDef name="b" varID="b" units="nd"><isInput/></variableDef>
<variableDef name="y" varID="y" units="nd"><isOutput/></variableDef>
<breakpointDef bpID="A"><bpVals>0, 1</bpVals></breakpointDef>
<breakpointDef bpID="B"><bpVals>0, 10, 20</bpVals></breakpointDef>
<griddedTableDef gtID="T"><breakpointRefs><bpRef bpID="A"/><bpRef bpID="B"/></breakpointRefs>
 <dataTable><!-- a=0 --> 1, 2, 3, <!-- a=1 --> 4, 5, 6</dataTable></griddedTableDef>
<function name="f"><independentVarRef varID="a"/><independentVarRef varID="b"/>
 <dependentVarRef varID="y"/><functionDefn><griddedTableRef gtID="T"/></functionDefn></function>
"""
    model = _model(body)
    out = model.evaluate({"a": [0, 1, 0.5, 1], "b": [20, 0, 5, 15]})["y"]
    np.testing.assert_allclose(out, [3, 4, (1.5 + 4.5) / 2, 5.5])


def test_simple_function_form_and_ungridded_table():
    body = """
<variableDef name="x" varID="x" units="nd"><isInput/></variableDef>
<variableDef name="z" varID="z" units="nd"><isInput/></variableDef>
<variableDef name="y" varID="y" units="nd"><isOutput/></variableDef>
<variableDef name="w" varID="w" units="nd"><isOutput/></variableDef>
<ungriddedTableDef utID="U">
 <dataPoint>0, 0, 0</dataPoint><dataPoint>1, 0, 1</dataPoint>
 <dataPoint>0, 1, 2</dataPoint><dataPoint>1, 1, 3</dataPoint></ungriddedTableDef>
<function name="f"><independentVarPts varID="x">0 2</independentVarPts>
 <dependentVarPts varID="y">1 5</dependentVarPts></function>
<function name="g"><independentVarRef varID="x"/><independentVarRef varID="z"/>
 <dependentVarRef varID="w"/><functionDefn><ungriddedTableRef utID="U"/></functionDefn></function>
"""
    out = _model(body).evaluate({"x": [0.5, 0.25], "z": [0.5, 0.0]})
    np.testing.assert_allclose(out["y"], [2.0, 1.5])
    np.testing.assert_allclose(out["w"], [1.5, 0.25])  # the plane w = x + 2 z


@pytest.mark.parametrize(
    "text, match",
    [
        ("<DAVEfunc><oops>", "not well-formed"),
        ('<?xml version="1.0"?><other/>', "expected <DAVEfunc>"),
        (
            HEAD
            + """<variableDef name="a" varID="a" units="nd"><calculation><math {M}>
         <ci>b</ci></math></calculation></variableDef><variableDef name="b" varID="b"
         units="nd"><calculation><math {M}><ci>a</ci></math></calculation></variableDef>
         </DAVEfunc>""".replace("{M}", M),
            "depend on each other",
        ),
        (HEAD + TABLE_1D.format(attrs='interpolate="cubicSpline"') + "</DAVEfunc>", "cubicSpline"),
        (
            HEAD + TABLE_1D.format(attrs="").replace("10, 20, 60", "10, 20") + "</DAVEfunc>",
            "has 2 values",
        ),
    ],
)
def test_bad_files_give_one_line_errors(text, match):
    with pytest.raises(BadInput, match=match):
        parse_daveml(text)


def test_reading_a_missing_file_names_it(tmp_path):
    with pytest.raises(BadInput, match="nope.dml"):
        read_daveml(tmp_path / "nope.dml")


# --- the writer ----------------------------------------------------------------------------

ALPHA = np.array([-4.0, 0.0, 4.0, 8.0, 12.0, 16.0])
BETA = np.array([-10.0, 0.0, 10.0])
DE = np.array([-20.0, -5.0, 0.0, 15.0])


def _tables(rng):
    cl = rng.normal(size=(ALPHA.size, BETA.size, DE.size)) / 3.0
    cm0 = rng.normal(size=(ALPHA.size, BETA.size)) / 7.0
    cm_de = rng.normal(size=(ALPHA.size, DE.size)) / 11.0
    return {
        "CL": {"breakpoints": {"alpha": ALPHA, "beta": BETA, "de": DE}, "values": cl},
        "Cm0": {"breakpoints": {"alpha": ALPHA, "beta": BETA}, "values": cm0},
        "Cm_de": {"breakpoints": {"alpha": ALPHA, "de": DE}, "values": cm_de},
    }


def _write(path, rng, **kw):
    tables = _tables(rng)
    return tables, write_daveml(
        path,
        header={
            "name": "test database",
            "author": {"name": "H", "org": "tunnelsid"},
            "campaign": "c-001",
            "terms": "1, alpha, alpha*beta",
        },
        inputs={"alpha": "deg", "beta": "deg", "de": "deg"},
        outputs={"CL": "1", "Cm": {"units": "1", "sum": ["Cm0", "Cm_de"]}},
        tables=tables,
        check_shots=[
            {"name": "inside", "inputs": {"alpha": 1.3, "beta": -2.0, "de": 3.0}},
            {"name": "on a node", "inputs": {"alpha": 8.0, "beta": 10.0, "de": -5.0}},
            {"name": "beyond the grid", "inputs": {"alpha": 30.0, "beta": 0.0, "de": 0.0}},
        ],
        **kw,
    )


def test_written_file_reads_back_with_equal_tables_and_passing_check_data(tmp_path):
    rng = np.random.default_rng(7)
    bounds = np.abs(rng.normal(size=(ALPHA.size, BETA.size, DE.size))) / 50
    tables, path = _write(
        tmp_path / "db.dml",
        rng,
        uncertainty={"CL": {"pdf": "normalPDF", "numSigmas": 2.0, "bounds": bounds}},
    )
    model = read_daveml(path)
    results = model.check()
    assert len(results) == 3 * 2 and all(r.ok for r in results)
    for name, t in tables.items():
        got = model.tables[f"{name}_table"].data
        np.testing.assert_allclose(got, t["values"], rtol=0, atol=1e-12)
    for bp, values in (("alpha_bp", ALPHA), ("beta_bp", BETA), ("de_bp", DE)):
        np.testing.assert_array_equal(model.breakpoints[bp], values)
    unc = model.tables["CL_table"].uncertainty
    assert unc.pdf == "normalPDF" and unc.num_sigmas == 2.0
    np.testing.assert_allclose(unc.bounds[0], bounds, rtol=0, atol=1e-12)
    assert model.variables["alpha"].units == "deg" and model.variables["CL"].units == "nd"
    assert "campaign: c-001" in model.header["description"]
    assert structure_problems(path) == []


def test_written_tables_interpolate_like_an_independent_implementation(tmp_path):
    rng = np.random.default_rng(3)
    tables, path = _write(tmp_path / "db.dml", rng)
    model = read_daveml(path)
    pts = np.column_stack(
        [rng.uniform(-4, 16, 200), rng.uniform(-10, 10, 200), rng.uniform(-20, 15, 200)]
    )
    out = model.evaluate({"alpha": pts[:, 0], "beta": pts[:, 1], "de": pts[:, 2]})
    ref_cl = RegularGridInterpolator((ALPHA, BETA, DE), tables["CL"]["values"])(pts)
    ref_cm = RegularGridInterpolator((ALPHA, BETA), tables["Cm0"]["values"])(pts[:, :2]) + (
        RegularGridInterpolator((ALPHA, DE), tables["Cm_de"]["values"])(pts[:, [0, 2]])
    )
    np.testing.assert_allclose(out["CL"], ref_cl, rtol=0, atol=1e-12)
    np.testing.assert_allclose(out["Cm"], ref_cm, rtol=0, atol=1e-12)
    # Beyond the grid the tables hold their end values ("neither").
    edge = model.evaluate({"alpha": [16.0, 40.0], "beta": 0.0, "de": 0.0})["CL"]
    assert edge[0] == edge[1]


def _dtd_path() -> Path | None:
    """The S-119 DTD where one is provided (it cannot be fetched here)."""
    for candidate in (
        os.environ.get("TUNNELSID_DAVEML_DTD"),
        str(Path(__file__).resolve().parents[2] / "shared/reference/DAVEfunc.dtd"),
    ):
        if candidate and Path(candidate).is_file():
            return Path(candidate)
    return None


MATHML2_LOCAL = Path("/usr/share/xml/w3c-sgml-lib/schema/dtd/XX-MathML2-20031104/mathml2.dtd")


def test_written_file_validates_against_the_daveml_dtd(tmp_path):
    lxml = pytest.importorskip("lxml.etree")
    dtd_file = _dtd_path()
    if dtd_file is None:
        pytest.skip("no DAVEfunc.dtd (set TUNNELSID_DAVEML_DTD); structure_problems() covers it")
    text = dtd_file.read_text()
    if MATHML2_LOCAL.exists():  # Debian's w3c-sgml-lib: the MathML 2 module offline
        text = re.sub(
            r'"http://www\.w3\.org/Math/DTD/mathml2/mathml2\.dtd"', f'"{MATHML2_LOCAL}"', text
        )
    local = tmp_path / "DAVEfunc.dtd"
    local.write_text(text)
    dtd = lxml.DTD(str(local))
    _, path = _write(
        tmp_path / "db.dml",
        np.random.default_rng(1),
        uncertainty={"CL": {"numSigmas": 3, "bounds": 0.01}},
    )
    doc = lxml.parse(str(path), lxml.XMLParser(load_dtd=False, no_network=True))
    assert dtd.validate(doc), dtd.error_log.filter_from_errors()


def test_structure_check_catches_misordered_and_dangling_elements(tmp_path):
    _, path = _write(tmp_path / "db.dml", np.random.default_rng(1))
    text = path.read_text()
    assert structure_problems(path) == []
    broken = text.replace('<griddedTableRef gtID="CL_table" />', '<griddedTableRef gtID="XX" />')
    assert any("undefined table 'XX'" in p for p in structure_problems(broken.encode()))
    header_end = text.index("</fileHeader>") + len("</fileHeader>")
    first_var = text.index("<variableDef")
    first_bp = text.index("<breakpointDef")
    bp_end = text.index("</breakpointDef>") + len("</breakpointDef>")
    moved = text[:header_end] + text[first_bp:bp_end] + text[header_end:first_bp] + text[bp_end:]
    assert first_var < first_bp
    assert any("out of order" in p for p in structure_problems(moved.encode()))


@pytest.mark.parametrize(
    "change, match",
    [
        (
            {"tables": {"CL": {"breakpoints": {"alpha": ALPHA}, "values": np.zeros(3)}}},
            "table 'CL': values of shape",
        ),
        (
            {"tables": {"CL": {"breakpoints": {"alpha": ALPHA[::-1]}, "values": ALPHA}}},
            "not increasing",
        ),
        ({"tables": {"CL": {"breakpoints": {"mach": ALPHA}, "values": ALPHA}}}, "not an input"),
        ({"outputs": {"CD": "1"}}, "output 'CD'"),
        ({"check_shots": [{"name": "x", "inputs": {"de": 1.0}}]}, "no value for input"),
    ],
)
def test_writer_rejects_bad_arguments_naming_them(tmp_path, change, match):
    args = {
        "header": {"name": "x"},
        "inputs": {"alpha": "deg"},
        "outputs": {"CL": "1"},
        "tables": {"CL": {"breakpoints": {"alpha": ALPHA}, "values": ALPHA * 0.1}},
    }
    args.update(change)
    with pytest.raises(BadInput, match=match):
        write_daveml(tmp_path / "x.dml", **args)
    assert not (tmp_path / "x.dml").exists()


# --- xarray databases ------------------------------------------------------------------------


def _database(rng):
    shape = (ALPHA.size, BETA.size)
    cl = rng.normal(size=shape)
    cm = rng.normal(size=shape) / 10
    half = np.abs(rng.normal(size=shape)) / 20 + 0.001
    db = xr.Dataset(
        {
            "CL": (("alpha", "beta"), cl, {"units": "1", "long_name": "lift coefficient"}),
            "CL_lower": (("alpha", "beta"), cl - half),
            "CL_upper": (("alpha", "beta"), cl + half),
            "Cm": (("beta", "alpha"), cm.T, {"units": "1"}),
            "extrapolated": (("alpha", "beta"), np.zeros(shape, dtype=bool)),
        },
        coords={
            "alpha": ("alpha", ALPHA, {"units": "deg"}),
            "beta": ("beta", BETA[::-1], {"units": "deg"}),
        },  # a decreasing coordinate
        attrs={"title": "demo database", "campaign": "c-007", "interval_level": 0.95},
    )
    return db, half


def test_database_export_round_trips_with_tunnel_points_as_check_cases(tmp_path):
    rng = np.random.default_rng(11)
    db, half = _database(rng)
    points = pd.DataFrame(
        {
            "point": [3, 4, 9],
            "alpha": [1.0, 8.0, 15.5],
            "beta": [-3.0, 10.0, 2.5],
            "CL": [0.1, 0.2, 0.3],
        }
    )
    path = write_database_daveml(db, tmp_path / "db.dml", check_points=points)
    model = read_daveml(path)
    results = model.check()
    assert {r.shot for r in results} == {"point 3", "point 4", "point 9"}
    assert all(r.ok for r in results)
    assert sorted(model.outputs) == ["CL", "Cm"] and model.inputs == ["alpha", "beta"]
    # The database's own interpolation at the tunnel points is what the shots hold.
    ref = db.interp(alpha=xr.DataArray(points.alpha), beta=xr.DataArray(points.beta))
    by = {(r.shot, r.signal): r.expected for r in results}
    for i, p in enumerate(points.point):
        assert by[(f"point {p}", "CL")] == pytest.approx(float(ref.CL[i]), abs=1e-12)
        assert by[(f"point {p}", "Cm")] == pytest.approx(float(ref.Cm[i]), abs=1e-12)
    # Tables equal the database, breakpoints ascending, bounds as a 95 % normalPDF.
    cl = model.tables["CL_table"]
    np.testing.assert_allclose(cl.data, db.CL.sortby("beta").values, rtol=0, atol=1e-12)
    np.testing.assert_allclose(
        model.tables["Cm_table"].data,
        db.Cm.sortby("beta").transpose("beta", "alpha").values,
        rtol=0,
        atol=1e-12,
    )
    assert cl.uncertainty.num_sigmas == pytest.approx(1.959964, abs=1e-6)
    np.testing.assert_allclose(cl.uncertainty.bounds[0], half[:, ::-1], rtol=0, atol=1e-12)
    assert "campaign: c-007" in model.header["description"]
    assert structure_problems(path) == []


def test_database_export_without_points_writes_grid_check_cases(tmp_path):
    db, _ = _database(np.random.default_rng(5))
    model = read_daveml(write_database_daveml(db, tmp_path / "db.dml"))
    results = model.check()
    assert len({r.shot for r in results}) == 4 and all(r.ok for r in results)
    first = {s.key: s.value for s in model.shots[0].inputs}
    assert model.shots[0].name == "first grid node"
    expected = {r.signal: r.expected for r in results if r.shot == "first grid node"}
    assert expected["CL"] == float(db.CL.sel(alpha=first["alpha"], beta=first["beta"]))


def test_database_export_rejects_a_database_without_coefficients(tmp_path):
    with pytest.raises(BadInput, match="no coefficient"):
        write_database_daveml(xr.Dataset({"x": ("point", [1.0])}), tmp_path / "x.dml")
