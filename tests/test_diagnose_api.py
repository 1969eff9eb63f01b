"""Diagnosis API and CLI: JSON shape, --add resolution, model history, bad input."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from tunnelsid.cli import main
from tunnelsid.diagnose import diagnose, expand_additions, worst_regions
from tunnelsid.errors import BadInput
from tunnelsid.model import fit_terms
from tunnelsid.terms import parse_terms

SIGMA = 2e-4


@pytest.fixture
def points() -> pd.DataFrame:
    """Cl over an alpha x beta grid with a replicated third, truth with alpha*beta."""
    rng = np.random.default_rng(7)
    A, B = np.meshgrid(np.arange(-4.0, 20.1, 2.0), [-10.0, -5.0, 0.0, 5.0, 10.0], indexing="ij")
    grid = pd.DataFrame({"alpha": A.ravel(), "beta": B.ravel()})
    df = pd.concat([grid, grid.iloc[::3], grid.iloc[::3]], ignore_index=True)
    df = df.sample(frac=1.0, random_state=3).reset_index(drop=True)
    df["time"] = 30.0 * np.arange(len(df))
    df["Cl"] = -1.2e-3 * df.beta - 5e-5 * df.alpha * df.beta + rng.normal(0, SIGMA, len(df))
    return df


@pytest.fixture
def start(points):
    return fit_terms(points, "Cl", ["1", "alpha", "beta"])


def test_json_has_the_conventions_shape_and_is_strict_json(points, start):
    d = diagnose(points, start)
    out = json.loads(json.dumps(d.to_json(), allow_nan=False))
    for key in ("response", "rms_residual", "noise_sigma", "lack_of_fit", "suggestions", "worst"):
        assert key in out
    assert out["response"] == "Cl"
    assert set(out["lack_of_fit"]) >= {"F", "p"}
    ids = [s["id"] for s in out["suggestions"]]
    assert ids == [f"s{i}" for i in range(1, len(ids) + 1)]
    for s in out["suggestions"]:
        assert set(s) >= {
            "id",
            "effect",
            "explanation",
            "variables",
            "terms",
            "rms_after",
            "pse_after",
            "p_value",
            "significant",
        }
        parse_terms(s["terms"])  # terms print in the CONVENTIONS syntax
    # significant ones first, then by PSE
    flags = [s["significant"] for s in out["suggestions"]]
    assert flags == sorted(flags, reverse=True)
    sig = [s["pse_after"] for s in out["suggestions"] if s["significant"]]
    assert sig == sorted(sig)
    for w in out["worst"]:
        assert all(len(v) == 2 and v[0] < v[1] for v in w["where"].values())


def test_add_items_resolve_ids_effect_names_and_terms(points, start):
    d = diagnose(points, start)
    assert [str(t) for t in expand_additions(points, start, ["s1"], diagnosis=d)] == ["alpha*beta"]
    by_name = expand_additions(points, start, ["Sideslip/alpha coupling"], diagnosis=d)
    assert [str(t) for t in by_name] == ["alpha*beta"]
    by_words = expand_additions(points, start, ["sideslip/alpha"], diagnosis=d)
    assert by_words == by_name
    # terms pass through; duplicates and terms already in the model are dropped
    terms = expand_additions(points, start, ["alpha*beta,beta", "s1", "alpha^2*beta"])
    assert [str(t) for t in terms] == ["alpha*beta", "alpha^2*beta"]
    with pytest.raises(BadInput, match="s9"):
        expand_additions(points, start, ["s9"], diagnosis=d)
    with pytest.raises(BadInput, match="no column 'gamma'"):
        expand_additions(points, start, ["gamma*beta"])


def test_each_added_version_extends_the_history(points, start):
    d1 = diagnose(points, start)
    m2 = d1.add("s1")
    assert m2.info["label"] == "+ s1: sideslip/alpha coupling"
    d2 = diagnose(points, m2)
    assert d2.at_noise_floor
    rows = d2.history
    assert [r["label"] for r in rows] == ["start", "+ s1: sideslip/alpha coupling"]
    assert rows[0]["terms"] == ["1", "alpha", "beta"]
    assert rows[1]["rms_fit"] == pytest.approx(m2.rms_fit)
    assert rows[1]["lack_of_fit_p"] > 0.01 > rows[0]["lack_of_fit_p"]
    with pytest.raises(BadInput, match="not found"):
        d2.add("s42")


def test_a_localised_error_is_reported_where_it_is():
    rng = np.random.default_rng(8)
    A, B = np.meshgrid(np.arange(-4.0, 20.1, 1.0), [-10.0, -5.0, 0.0, 5.0, 10.0], indexing="ij")
    df = pd.DataFrame({"alpha": A.ravel(), "beta": B.ravel()})
    bump = np.where((df.alpha >= 15) & (df.beta >= 0), 6 * SIGMA, 0.0)
    residuals = bump + rng.normal(0, SIGMA, len(df))
    worst = worst_regions(df, residuals, ["alpha", "beta"], SIGMA)
    assert worst
    top = worst[0]["where"]
    assert top["alpha"][0] >= 10 and top.get("beta", [0, 10])[1] > 0
    # noise alone: nothing
    assert worst_regions(df, rng.normal(0, SIGMA, len(df)), ["alpha", "beta"], SIGMA) == []


def test_bad_input_names_the_problem(points, start):
    with pytest.raises(BadInput, match="'Cl'"):
        diagnose(points.drop(columns="Cl"), start)
    with pytest.raises(BadInput, match="beta"):
        diagnose(points.drop(columns="beta"), start)
    bad = points.copy()
    bad.loc[3, "alpha"] = np.nan
    with pytest.raises(BadInput, match="NaN"):
        diagnose(bad, start)
    assert diagnose(bad, start, exclude_nonfinite=True).frame.shape[0] == len(points) - 1
    with pytest.raises(BadInput, match="level"):
        diagnose(points, start, level=1.5)
    with pytest.raises(BadInput, match="model"):
        diagnose(points, 42)
    with pytest.raises(BadInput, match="exclude: data has no column 'tempp'"):
        diagnose(points, start, exclude=["tempp"])


def test_cli_diagnose_json_html_and_fit_add(points, start, tmp_path, capsys):
    csv = tmp_path / "points.csv"
    points.to_csv(csv, index=False)
    model = tmp_path / "start.json"
    start.save(model)
    html = tmp_path / "report.html"
    assert main(["diagnose", str(csv), "--model", str(model), "--json", "--html", str(html)]) == 0
    out = capsys.readouterr().out
    payload = json.loads(out)  # exactly one JSON object on stdout
    assert payload["suggestions"][0]["terms"] == ["alpha*beta"]
    assert html.exists() and html.stat().st_size > 1_000_000
    # the modelling CLI resolves --add s1 through expand_additions
    m2 = tmp_path / "m2.json"
    rc = main(
        ["fit", str(csv), "--response", "Cl", "--terms", "1,alpha,beta", "--add", "s1"]
        + ["-o", str(m2), "--json"]
    )
    assert rc == 0
    fitted = json.loads(capsys.readouterr().out)
    assert "alpha*beta" in fitted["terms"]
    assert main(["diagnose", str(csv), "--model", str(m2)]) == 0
    assert "noise floor" in capsys.readouterr().out
    assert main(["diagnose", str(csv), "--model", str(tmp_path / "missing.json")]) == 2
    assert "missing.json" in capsys.readouterr().err


def test_cli_refits_a_lag_suggestion_on_the_derived_states(tmp_path, capsys):
    """Lag states are derived from the time histories: `diagnose --add` refits them, and
    the saved model is diagnosed again on the raw data (the state is derived by name)."""
    from test_diagnose import oscillation_runs

    df, _ = oscillation_runs(18, 2e-3)
    csv = tmp_path / "dyn.csv"
    df.to_csv(csv, index=False)
    start = tmp_path / "start.json"
    fit_terms(df, "CL", ["1", "alpha", "alpha^2"]).save(start)
    new = tmp_path / "new.json"
    args = ["diagnose", str(csv), "--model", str(start), "--add", "s1", "-o", str(new), "--json"]
    assert main(args) == 0
    payload = json.loads(capsys.readouterr().out)
    lag = payload["suggestions"][0]["terms"][0]
    assert lag.startswith("alpha_dot_lag") and lag in payload["refit"]["terms"]
    assert payload["refit"]["rms_fit"] < 1.2 * 2e-3
    assert main(["diagnose", str(csv), "--model", str(new), "--json"]) == 0
    again = json.loads(capsys.readouterr().out)
    assert again["at_noise_floor"]
    # the modelling CLI fits on the raw table, which lacks the state: a clear exit 2
    assert main(["fit", str(csv), "--response", "CL", "--terms", "1,alpha", "--add", lag]) == 2
