"""The one gridded-table lookup (tunnelsid.tables.lookup) and every table reader built on it.

The lookup is checked against scipy's RegularGridInterpolator (an independent multilinear
implementation); each reader (database interpolate, DAVE-ML, JSBSim, a database as the
simulator's truth, the packaged F-16 and GTM truths) is then checked against the lookup on
the same table, inside the breakpoints and beyond them (held at the end values).
"""

from __future__ import annotations

import numpy as np
import pytest
import xarray as xr
from scipy.interpolate import RegularGridInterpolator

from tunnelsid.tables import lookup

ALPHA = np.array([-4.0, 0.0, 4.0, 8.0, 12.0, 16.0])
BETA = np.array([-10.0, -3.0, 0.0, 10.0])
DE = np.array([-20.0, -5.0, 0.0, 15.0])
#: Float round-off of a weighted sum of 8 corners of O(1) values.
TOL = 1e-12


def _points(rng: np.random.Generator, n: int, margin: float) -> list[np.ndarray]:
    """n random states in (alpha, beta, de), ``margin`` beyond each axis's span."""
    return [
        rng.uniform(ax[0] - margin * np.ptp(ax), ax[-1] + margin * np.ptp(ax), n)
        for ax in (ALPHA, BETA, DE)
    ]


def _clamped(xs: list[np.ndarray]) -> list[np.ndarray]:
    return [np.clip(x, ax[0], ax[-1]) for x, ax in zip(xs, (ALPHA, BETA, DE), strict=True)]


@pytest.fixture(scope="module")
def table() -> np.ndarray:
    return np.random.default_rng(0).normal(size=(ALPHA.size, BETA.size, DE.size))


def test_lookup_is_multilinear_as_an_independent_implementation(table):
    xs = _points(np.random.default_rng(1), 500, 0.0)
    ref = RegularGridInterpolator((ALPHA, BETA, DE), table)(np.column_stack(xs))
    np.testing.assert_allclose(lookup([ALPHA, BETA, DE], table, xs), ref, rtol=0, atol=TOL)


def test_lookup_is_exact_at_nodes_and_holds_end_values_beyond_them(table):
    grid = np.meshgrid(ALPHA, BETA, DE, indexing="ij")
    np.testing.assert_array_equal(lookup([ALPHA, BETA, DE], table, grid), table)
    xs = _points(np.random.default_rng(2), 300, 0.5)
    np.testing.assert_allclose(
        lookup([ALPHA, BETA, DE], table, xs),
        lookup([ALPHA, BETA, DE], table, _clamped(xs)),
        rtol=0,
        atol=0,
    )


def test_lookup_extrapolates_linearly_only_where_asked():
    bp, data = np.array([0.0, 1.0, 3.0]), np.array([1.0, 2.0, 6.0])
    x = np.array([-1.0, 5.0])
    np.testing.assert_allclose(lookup([bp], data, [x]), [1.0, 6.0])
    both = lookup([bp], data, [x], extrapolate=["both"])
    np.testing.assert_allclose(both, [0.0, 10.0])  # slopes 1 and 2 continued
    steps = [
        lookup([bp], data, [np.array([0.4, 0.6])], interpolate=[k])[0]
        for k in ("discrete", "floor", "ceiling")
    ]
    assert steps == [1.0, 1.0, 2.0]


def test_lookup_carries_trailing_component_axes(table):
    data = np.stack([table, 2.0 * table, -table], axis=-1)
    xs = [np.array([[1.0, 9.5]]), np.array([[-7.0, 2.0]]), np.array([[-1.0, 30.0]])]
    got = lookup([ALPHA, BETA, DE], data, xs)
    assert got.shape == (1, 2, 3)
    for k in range(3):
        np.testing.assert_array_equal(got[..., k], lookup([ALPHA, BETA, DE], data[..., k], xs))


# -- every reader agrees with the one lookup -----------------------------------------------
@pytest.fixture(scope="module")
def db(table) -> xr.Dataset:
    """A body-axis database of the six coefficients, each a scaled copy of ``table``."""
    names = ("CX", "CY", "CZ", "Cl", "Cm", "Cn")
    return xr.Dataset(
        {
            n: (("alpha", "beta", "de"), (k + 1) * table, {"units": "1"})
            for k, n in enumerate(names)
        },
        coords={
            "alpha": ("alpha", ALPHA, {"units": "degree"}),
            "beta": ("beta", BETA, {"units": "degree"}),
            "de": ("de", DE, {"units": "degree"}),
        },
        attrs={"title": "table readers"},
    )


@pytest.fixture(scope="module")
def states() -> list[np.ndarray]:
    return _points(np.random.default_rng(3), 200, 0.3)


def _expected(db: xr.Dataset, name: str, xs: list[np.ndarray]) -> np.ndarray:
    return lookup([ALPHA, BETA, DE], db[name].values, xs)


def test_database_interpolate_is_the_lookup(db, states):
    from tunnelsid.database import interpolate

    got = interpolate(db, dict(zip(("alpha", "beta", "de"), states, strict=True)))
    for name in db.data_vars:
        np.testing.assert_allclose(got[name], _expected(db, name, states), rtol=0, atol=TOL)


def test_daveml_reader_is_the_lookup(db, states, tmp_path):
    from tunnelsid.database.daveml import read_daveml, write_database_daveml

    model = read_daveml(write_database_daveml(db, tmp_path / "db.dml"))
    got = model.evaluate(dict(zip(("alpha", "beta", "de"), states, strict=True)))
    for name in db.data_vars:
        np.testing.assert_allclose(got[name], _expected(db, name, states), rtol=0, atol=TOL)


def test_jsbsim_reader_is_the_lookup(db, states, tmp_path):
    from tunnelsid.database.jsbsim import read_jsbsim_aero, write_jsbsim_aero

    aero = read_jsbsim_aero(write_jsbsim_aero(db, tmp_path / "aero.xml"))
    got = aero.coefficients(dict(zip(("alpha", "beta", "de"), states, strict=True)))
    for name in db.data_vars:
        np.testing.assert_allclose(got[name], _expected(db, name, states), rtol=0, atol=TOL)


def test_a_database_truth_is_the_lookup(db, states, tmp_path):
    from tunnelsid.rig.truth import load_truth

    db.to_netcdf(tmp_path / "truth.nc")
    truth = load_truth({"kind": "database", "path": str(tmp_path / "truth.nc")})
    got = truth(dict(zip(("alpha", "beta", "de"), states, strict=True)))
    for name in db.data_vars:
        np.testing.assert_allclose(got[name], _expected(db, name, states), rtol=0, atol=TOL)


def test_the_f16_truth_tables_are_read_by_the_lookup():
    from tunnelsid.rig.f16 import load_tables

    tables = load_tables()
    rng = np.random.default_rng(4)
    spans: dict[str, tuple[float, float]] = {}
    for axes, bps, _ in tables.tables.values():
        for a, b in zip(axes, bps, strict=True):
            lo, hi = spans.get(a, (b[0], b[-1]))
            spans[a] = (min(lo, b[0]), max(hi, b[-1]))
    values = {a: rng.uniform(lo - 5.0, hi + 5.0, 50) for a, (lo, hi) in spans.items()}
    got = tables.lookup_all(values)
    assert set(got) == set(tables.tables)
    for key, (axes_k, bps, data) in tables.tables.items():
        np.testing.assert_allclose(
            got[key], lookup(bps, data, [values[a] for a in axes_k]), rtol=0, atol=TOL
        )


def test_the_gtm_truth_tables_are_read_by_the_lookup():
    from tunnelsid.rig.gtm import load_tables

    rng = np.random.default_rng(5)
    for name, t in load_tables().items():
        xs = [rng.uniform(b[0] - 1.0, b[-1] + 1.0, 40) for b in t.breakpoints]
        clamped = [np.clip(x, b[0], b[-1]) for x, b in zip(xs, t.breakpoints, strict=True)]
        np.testing.assert_array_equal(t(*xs), t(*clamped), err_msg=name)
        ref = RegularGridInterpolator(t.breakpoints, t.data)(np.column_stack(clamped))
        np.testing.assert_allclose(t(*xs), ref, rtol=0, atol=1e-9, err_msg=name)
