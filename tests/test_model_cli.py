"""``tunnelsid fit``: JSON shape, additions with history, bad input as one line and exit 2."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from tunnelsid.cli import main
from tunnelsid.model import Model


@pytest.fixture
def table(tmp_path):
    rng = np.random.default_rng(11)
    n = 90
    a = rng.uniform(-4, 20, n)
    b = rng.uniform(-10, 10, n)
    y = 0.1 + 0.08 * a + 0.002 * a * b - 0.001 * a**2 + rng.normal(0, 0.005, n)
    df = pd.DataFrame({"alpha": a, "beta": b, "CL": y})
    path = tmp_path / "points.csv"
    df.to_csv(path, index=False)
    return path, df


def _run(capsys, *argv):
    code = main([str(a) for a in argv])
    out = capsys.readouterr()
    return code, out.out, out.err


def test_fit_json_is_one_object_in_the_conventions_shape(table, capsys, tmp_path):
    path, _ = table
    out_file = tmp_path / "m.json"
    code, out, err = _run(
        capsys, "fit", path, "--response", "CL", "--factors", "alpha,beta", "--json", "-o", out_file
    )
    assert code == 0
    payload = json.loads(out)  # exactly one JSON object on stdout
    for key in ("response", "terms", "coefficients", "std_errors", "n_points", "rms_fit", "pse"):
        assert key in payload
    assert payload["noise_sigma"] is None  # no replicates in this table
    assert set(payload["terms"]) == {"1", "alpha", "alpha^2", "alpha*beta"}
    assert payload["info"]["selection"]["noise_bound"]["source"] == "full-model residual"
    again = Model.from_json(out_file)
    assert [str(t) for t in again.terms] == payload["terms"]


def test_fit_add_terms_refits_and_records_the_base_in_history(table, capsys):
    path, _ = table
    code, out, _ = _run(
        capsys, "fit", path, "-r", "CL", "--terms", "1,alpha", "--add", "alpha*beta", "--json"
    )
    assert code == 0
    payload = json.loads(out)
    assert payload["terms"][:2] == ["1", "alpha"] and len(payload["terms"]) == 3
    (base,) = payload["history"]
    assert base["terms"] == ["1", "alpha"]
    for key in ("label", "rms_fit", "pse", "press_rms", "lack_of_fit_p", "noise_sigma"):
        assert key in base
    assert payload["rms_fit"] < base["rms_fit"]


def test_fit_nan_rows_fail_in_one_line_unless_dropped(table, capsys, tmp_path):
    _, df = table
    df = df.copy()
    df.loc[[2, 7], "CL"] = np.nan
    bad = tmp_path / "bad.csv"
    df.to_csv(bad, index=False)
    code, out, err = _run(capsys, "fit", bad, "-r", "CL", "--factors", "alpha,beta")
    assert code == 2 and out == ""
    assert err.count("\n") == 1 and "2 rows have NaN or inf in CL" in err
    code, out, err = _run(
        capsys, "fit", bad, "-r", "CL", "--factors", "alpha,beta", "--drop-nonfinite", "--json"
    )
    assert code == 0 and "excluded 2 rows" in err
    assert json.loads(out)["n_points"] == len(df) - 2


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--terms", "1,alpha^"], "cannot read"),
        (["--terms", "1,gamma"], "no column 'gamma'"),
        (["--factors", "alpha", "--max-order", "0"], "--max-order 0"),
        (["--terms", "1,alpha,alpha"], "given twice"),
        (["--factors", "alpha", "--per-factor", "alpha:2"], "expected name=order"),
    ],
)
def test_fit_bad_arguments_exit_2_with_one_line(table, capsys, args, message):
    path, _ = table
    code, out, err = _run(capsys, "fit", path, "-r", "CL", *args)
    assert code == 2 and out == ""
    assert message in err and err.count("\n") == 1


def test_fit_fewer_points_than_terms_is_bad_input(tmp_path, capsys):
    path = tmp_path / "few.csv"
    pd.DataFrame({"alpha": [0.0, 1.0, 2.0], "CL": [0.0, 0.1, 0.3]}).to_csv(path, index=False)
    code, _, err = _run(capsys, "fit", path, "-r", "CL", "--terms", "1,alpha,alpha^2,alpha^3")
    assert code == 2 and "3 points cannot fit 4 terms" in err


def test_fit_with_knots_and_stepwise_finds_the_stall_kink(tmp_path, capsys):
    rng = np.random.default_rng(2)
    a = rng.uniform(-4, 30, 200)
    b = rng.uniform(-10, 10, 200)
    y = 0.1 + 0.08 * a - 0.06 * np.maximum(a - 12, 0) + 0.002 * a * b + rng.normal(0, 0.01, 200)
    path = tmp_path / "stall.csv"
    pd.DataFrame({"alpha": a, "beta": b, "CL": y}).to_csv(path, index=False)
    expected = {"1", "alpha", "alpha*beta", "max(alpha-12,0)"}
    for extra in ([], ["--method", "stepwise", "--f-in", "20", "--f-out", "20"]):
        code, out, _ = _run(
            capsys, "fit", path, "-r", "CL", "--factors", "alpha,beta", "--max-order", "2",
            "--knots", "alpha=8,12,16", "--json", *extra,
        )  # fmt: skip
        assert code == 0
        assert set(json.loads(out)["terms"]) == expected
