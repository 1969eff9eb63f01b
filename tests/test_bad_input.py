"""Validation at the boundary: bad input is exit 2 with one line naming the field and quoting
the bad value, found before any motion or allocation, with no traceback or warning.

Each case here is one a hostile but fair user tried and that used to end in an internal
error, a hang, exit 0 on nonsense, or exit 3 for bad input.
"""

from __future__ import annotations

import json
import time
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from conftest import SIM_RIG

from tunnelsid.cli import main
from tunnelsid.errors import BadInput
from tunnelsid.terms import MAX_CANDIDATES, polynomial_terms

REPO = Path(__file__).resolve().parents[1]


def run_cli(argv, capsys) -> tuple[int, str]:
    """Exit code and stderr of one command, which must not warn."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        code = main([str(a) for a in argv])
    err = capsys.readouterr().err
    assert not [w for w in caught if issubclass(w.category, RuntimeWarning)], caught
    return code, err


def assert_bad_input(code: int, err: str, *needles: str) -> None:
    """Exit 2 and one line on stderr that holds every needle (field and bad value)."""
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "Traceback" not in err and "Warning" not in err
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])


@pytest.fixture(scope="module")
def table(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("bad_input")
    rng = np.random.default_rng(5)
    df = pd.DataFrame({"alpha": rng.uniform(-4, 12, 40), "beta": rng.uniform(-5, 5, 40)})
    df["CL"] = 0.1 + 0.08 * df.alpha + rng.normal(0, 1e-3, 40)
    df.to_csv(tmp / "points.csv", index=False)
    return tmp / "points.csv"


@pytest.fixture(scope="module")
def model(table) -> dict:
    path = table.with_name("CL.json")
    assert main(["fit", str(table), "--response", "CL", "--terms", "1,alpha", "-o", str(path)]) == 0
    return json.loads(path.read_text())


# ------------------------------------------------------------------ point tables and models


def test_duplicate_csv_columns_are_refused_not_silently_dropped(table, tmp_path, capsys):
    text = table.read_text().splitlines()
    text[0] = text[0].replace("beta", "alpha")
    bad = tmp_path / "dup.csv"
    bad.write_text("\n".join(text) + "\n")
    code, err = run_cli(["fit", bad, "--response", "CL", "--terms", "1,alpha"], capsys)
    assert_bad_input(code, err, "'alpha'", "more than once", str(bad))


@pytest.mark.parametrize(
    "coefficients, quoted",
    [([float("nan"), 0.08], "nan"), (["x", 0.08], "'x'"), ([1e308 * 10, 0.1], "inf")],
)
@pytest.mark.parametrize("command", ["diagnose", "database"])
def test_nan_or_text_model_coefficients_are_bad_input(
    table, model, tmp_path, capsys, coefficients, quoted, command
):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps({**model, "coefficients": coefficients}))
    if command == "diagnose":
        argv = ["diagnose", table, "--model", path]
    else:
        grid = tmp_path / "grid.toml"
        grid.write_text("[grid.alpha]\nvalues = [0.0, 4.0]\n")
        argv = ["database", path, "--grid", grid, "-o", tmp_path / "db.nc"]
    code, err = run_cli(argv, capsys)
    assert_bad_input(code, err, "coefficients[0]", quoted, str(path))
    assert not (tmp_path / "db.nc").exists()


@pytest.mark.parametrize(
    "ranges, needles",
    [
        ({"alpha": [8.0]}, ("ranges.alpha", "expected 2 numbers")),
        ({"alpha": [8.0, -4.0]}, ("ranges.alpha", "low 8 is above high -4")),
        ({"alpha": ["x", 8.0]}, ("ranges.alpha[0]", "'x'")),
        ({"alpha": [float("nan"), 8.0]}, ("ranges.alpha[0]", "nan")),
        ([-4.0, 8.0], ("ranges", "[low, high] pairs")),
    ],
)
def test_model_ranges_that_are_no_low_high_pairs_are_bad_input(
    table, model, tmp_path, capsys, ranges, needles
):
    """The box of the fitted data a model file states is read as [low, high] per variable
    (the database's support and extrapolation flag use it)."""
    path = tmp_path / "bad.json"
    path.write_text(json.dumps({**model, "ranges": ranges}))
    grid = tmp_path / "grid.toml"
    grid.write_text("[grid.alpha]\nvalues = [0.0, 4.0]\n")
    code, err = run_cli(["database", path, "--grid", grid, "-o", tmp_path / "db.nc"], capsys)
    assert_bad_input(code, err, str(path), *needles)
    assert not (tmp_path / "db.nc").exists()


@pytest.mark.parametrize("response", [":", "C L", "1CL", "CL/2"])
def test_a_model_response_that_cannot_name_a_database_variable_is_bad_input(
    model, tmp_path, capsys, response
):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps({**model, "response": response}))
    grid = tmp_path / "grid.toml"
    grid.write_text("[grid.alpha]\nvalues = [0.0, 4.0]\n")
    code, err = run_cli(["database", path, "--grid", grid, "-o", tmp_path / "db.nc"], capsys)
    assert_bad_input(code, err, "response", repr(response), "expected a variable name")
    assert not (tmp_path / "db.nc").exists()


def test_a_point_the_fit_passes_through_is_fitted_without_a_warning(tmp_path, capsys):
    """One alpha a billion degrees out has leverage 1 (the line passes through it): its
    studentised residual and Cook's distance are undefined (null), not an overflow.
    (The table and value hypothesis found in test_bad_input_properties.)"""
    rng = np.random.default_rng(9)
    df = pd.DataFrame({"alpha": rng.uniform(-4, 12, 24), "beta": rng.uniform(-4, 4, 24)})
    df["CL"] = 0.1 + 0.08 * df.alpha + rng.normal(0, 1e-3, 24)
    df.loc[0, "alpha"] = 1252820736.0
    path = tmp_path / "far.csv"
    df.to_csv(path, index=False)
    code, err = run_cli(["fit", path, "--response", "CL", "--terms", "1,alpha", "--json"], capsys)
    assert code == 0, err


def test_a_directory_where_a_model_file_is_expected(table, tmp_path, capsys):
    code, err = run_cli(["diagnose", table, "--model", tmp_path], capsys)
    assert_bad_input(code, err, str(tmp_path), "is a directory")


def test_fit_with_an_absurd_order_is_refused_at_once(table, capsys):
    t0 = time.monotonic()
    argv = ["fit", table, "--response", "CL", "--factors", "alpha,beta", "--max-order", "1000"]
    code, err = run_cli(argv, capsys)
    assert_bad_input(code, err, "--max-order 1000")
    assert time.monotonic() - t0 < 30  # refused, not attempted (generous: shared machine)


def test_the_candidate_space_limit_is_checked_before_it_is_built():
    factors = [f"x{i}" for i in range(8)]
    with pytest.raises(BadInput, match=f"more than the limit of {MAX_CANDIDATES}"):
        polynomial_terms(factors, 8)  # C(16, 8) = 12870 terms
    capped = polynomial_terms(factors, 8, dict.fromkeys(factors, 1))  # 2^8 = 256 products
    assert len(capped) == 256


# ------------------------------------------------------------------ sizes beyond the limits


@pytest.mark.parametrize(
    "design, needle",
    [
        ("runs = 1000000000", "design.runs = 1000000000"),
        ("runs = 4000\nreplicates = 50", "100000 matrix rows"),
    ],
)
def test_oversized_designs_are_refused_before_they_are_built(tmp_path, capsys, design, needle):
    spec = tmp_path / "spec.toml"
    spec.write_text(
        "[factors.alpha]\nrange = [-4.0, 20.0]\n[factors.beta]\nrange = [-4.0, 4.0]\n"
        f'[design]\nkind = "lhs"\nmodel = "linear"\n{design}\n'
    )
    code, err = run_cli(["design", spec], capsys)
    assert_bad_input(code, err, needle)


def test_a_full_factorial_too_large_is_refused_before_it_is_built(tmp_path, capsys):
    factors = "".join(f"[factors.d_{i}]\nrange = [0.0, 1.0]\n" for i in range(12))
    spec = tmp_path / "spec.toml"
    spec.write_text(f'{factors}[design]\nkind = "full-factorial"\nmodel = "linear"\nlevels = 5\n')
    code, err = run_cli(["design", spec], capsys)
    assert_bad_input(code, err, "244140625 level combinations")


@pytest.mark.parametrize(
    "grid, needle",
    [
        ("[grid.alpha]\nstart = 0.0\nstop = 1.0\nnum = 1000000000\n", "num: 1000000000"),
        ("[grid.alpha]\nstart = 0.0\nstop = 1.0e9\nstep = 1.0e-3\n", "step: 0.001"),
        (
            "[grid.alpha]\nstart = 0.0\nstop = 1.0\nnum = 2000\n"
            "[grid.beta]\nstart = 0.0\nstop = 1.0\nnum = 1000\n"
            "[grid.de]\nstart = 0.0\nstop = 1.0\nnum = 1000\n",
            "2000 x 1000 x 1000 = 2000000000 cells",
        ),
    ],
)
def test_oversized_grids_are_refused_before_allocation(tmp_path, grid, needle):
    """Checked on the grid reader alone: were the limit missing, a build would run for
    minutes (the CLI's contract on a bad grid is pinned in test_validate)."""
    from tunnelsid.database.grid import load_grid

    (tmp_path / "g.toml").write_text(grid)
    with pytest.raises(BadInput) as info:
        load_grid(tmp_path / "g.toml")
    assert needle in str(info.value) and "\n" not in str(info.value)


# ------------------------------------------------------------------ campaigns and rigs


def _campaign(tmp_path: Path, **sections: str) -> Path:
    pd.DataFrame({"alpha": [0.0, 4.0], "run_order": [1, 2]}).to_csv(
        tmp_path / "matrix.csv", index=False
    )
    body = {
        "campaign": f'name = "bad"\nrig = "{SIM_RIG}"\nrig_overrides = {{ speed = 0 }}',
        "design": 'matrix = "matrix.csv"',
        "conditions": "qbar = 800.0",
        "acquisition": "samples = 50\nrate = 250.0\nhold = 0.2",
        **sections,
    }
    path = tmp_path / "campaign.toml"
    path.write_text("".join(f"[{k}]\n{v}\n" for k, v in body.items()))
    return path


@pytest.mark.parametrize(
    "sections, needles",
    [
        ({"live": "every = 2\nresponses = ['CL', 'CLL']"}, ("live.responses[1]", "'CLL'")),
        (
            {"live": "every = 2\nresponses = ['CL']", "stop": "pse_target = { CD = 1e-3 }"},
            ("stop.pse_target.CD", "live.responses"),
        ),
        ({"acquisition": "samples = 1000000000\nrate = 250.0"}, ("samples", "1000000000")),
        ({"acquisition": "samples = 50\nrate = 1e12"}, ("acquisition.rate", "<= 100000")),
        ({"acquisition": "samples = 50\nrate = nan"}, ("acquisition.rate", "nan")),
        (
            {"campaign": f'name = "x"\nrig = "{SIM_RIG}"\nrig_overrides = {{ port = "abc" }}'},
            ("port", "'abc'"),
        ),
    ],
)
def test_bad_campaign_settings_are_refused_before_the_folder_or_the_tunnel(
    tmp_path, capsys, sections, needles
):
    campaign = _campaign(tmp_path, **sections)
    out = tmp_path / "out"
    code, err = run_cli(["run", campaign, "--out", out], capsys)
    assert_bad_input(code, err, *needles)
    assert not out.exists()


def test_a_port_override_out_of_range_is_exit_2_not_a_rig_fault(tmp_path, capsys):
    campaign = _campaign(tmp_path)
    out = tmp_path / "out"
    code, err = run_cli(["run", campaign, "--out", out, "--port", "70000"], capsys)
    assert_bad_input(code, err, "port", "70000")
    assert not out.exists()


@pytest.mark.parametrize(
    "line, needles",
    [
        ("port = 70000", ("transport.port", "70000")),
        ('port = "5020"', ("transport.port", "'5020'")),
    ],
)
def test_a_bad_port_in_a_rig_file_is_bad_input(tmp_path, capsys, line, needles):
    rig = tmp_path / "rig.toml"
    rig.write_text(f'[transport]\nkind = "modbus-tcp"\n{line}\n')
    code, err = run_cli(["rig", "serve", rig], capsys)
    assert_bad_input(code, err, *needles)
