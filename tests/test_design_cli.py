"""`tunnelsid design SPEC.toml [-o MATRIX] [--json]`: exit codes and output."""

from __future__ import annotations

import json

import pandas as pd

from tunnelsid.cli import main

SPEC = """
[factors.alpha]
range = [-4.0, 20.0]
units = "deg"
[factors.beta]
range = [-10.0, 10.0]
units = "deg"
[design]
kind = "d-optimal"
model = "quadratic"
runs = 9
replicates = 1
seed = 1
"""


def test_json_prints_one_object_with_the_conventions_figures(tmp_path, capsys):
    path = tmp_path / "d.toml"
    path.write_text(SPEC)
    out = tmp_path / "m.csv"
    assert main(["design", str(path), "-o", str(out), "--json"]) == 0
    payload = json.loads(capsys.readouterr().out)
    for key in ("n_runs", "d_efficiency", "g_efficiency", "i_criterion", "max_vif"):
        assert key in payload
    assert payload["n_runs"] == 18
    m = pd.read_csv(out)
    assert list(m.columns[:5]) == ["alpha", "beta", "run_order", "block", "replicate"]
    assert len(m) == 18


def test_bad_spec_exits_2_with_one_line(tmp_path, capsys):
    path = tmp_path / "bad.toml"
    path.write_text(SPEC.replace("runs = 9", "runs = 3").replace("replicates = 1", ""))
    assert main(["design", str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "fewer runs" in err
    path.write_text(SPEC.replace("[-10.0, 10.0]", "[10.0, -10.0]"))
    assert main(["design", str(path)]) == 2
    assert "empty range" in capsys.readouterr().err
    path.write_text("[design\nkind=")
    assert main(["design", str(path)]) == 2
    assert "not valid TOML" in capsys.readouterr().err


def test_assess_reports_the_figures_of_an_existing_matrix(tmp_path, capsys):
    path = tmp_path / "d.toml"
    path.write_text(SPEC)
    legacy = tmp_path / "legacy.csv"
    pd.DataFrame(
        {"alpha": [-4.0, 8.0, 20.0] * 3, "beta": [-10.0] * 3 + [0.0] * 3 + [10.0] * 3}
    ).to_csv(legacy, index=False)
    assert main(["design", str(path), "--assess", str(legacy), "--json"]) == 0
    payload = json.loads(capsys.readouterr().out)
    # the 3^2 factorial for a quadratic in 2 factors: 9 distinct runs, 6 terms
    assert payload["n_runs"] == 9 and payload["df_lack_of_fit"] == 3
    assert 0.9 < payload["d_efficiency"] < 1.0
