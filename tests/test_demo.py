"""`tunnelsid demo`: the main job runs every stage for real and its outputs are right.

One demo run (the CLI, as a user types it) is shared by the tests of this module.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest
import xarray as xr

from tunnelsid.database import interpolate
from tunnelsid.model import Model, fit_terms
from tunnelsid.reduce.steps import wind_axes
from tunnelsid.rig.truth import load_truth
from tunnelsid.terms import parse_terms

pytestmark = [pytest.mark.slow, pytest.mark.network]

#: The responses whose database values are checked against the simulator's truth.
CHECKED = ("CL", "CD", "Cm")


@pytest.fixture(scope="module")
def demo(tmp_path_factory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("demo") / "out"
    proc = subprocess.run(
        [sys.executable, "-m", "tunnelsid.cli", "demo", "--out", str(out), "--json"],
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    lines = proc.stdout.strip().splitlines()
    assert len(lines) == 1, "--json prints exactly one JSON object on stdout"
    return out, json.loads(lines[0])


def test_demo_writes_every_output_it_names(demo):
    out, summary = demo
    for key in ("campaign", "database", "report"):
        assert Path(summary[key]).exists(), key
    for kind in ("csv", "daveml", "jsbsim"):
        assert Path(summary["exports"][kind]).stat().st_size > 0, kind
    campaign = Path(summary["campaign"])
    for name in ("journal.sqlite", "points.nc", "points.csv", "matrix.csv", "rig.toml"):
        assert (campaign / name).exists(), name
    assert set(CHECKED) <= set(summary["models"])


def test_demo_campaign_ran_every_point_over_modbus_tcp(demo):
    out, summary = demo
    campaign = Path(summary["campaign"])
    rig = tomllib.loads((campaign / "rig.toml").read_text())
    assert rig["transport"]["kind"] == "modbus-tcp"
    assert rig["transport"]["host"] == "127.0.0.1"
    points = xr.open_dataset(campaign / "points.nc")
    n_matrix = sum(1 for _ in open(campaign / "matrix.csv")) - 1
    assert points.sizes["point"] == summary["n_points"] == n_matrix
    assert np.isfinite(points["CL"].values).all()


def _truth_on(db: xr.Dataset) -> dict[str, np.ndarray]:
    """The simulator's F-16 truth at every database cell."""
    grids = np.meshgrid(*[db[d].values for d in ("alpha", "beta", "de")], indexing="ij")
    return _truth_at({"alpha": grids[0].ravel(), "beta": grids[1].ravel(), "de": grids[2].ravel()})


def _truth_at(state: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The simulator's F-16 truth at the given states, in the reduction's axes."""
    body = load_truth({"kind": "f16"})(state)
    force = np.stack([body["CX"], body["CY"], body["CZ"]], axis=-1)
    wind = wind_axes(force, state["alpha"], state["beta"])
    return {"CL": wind[:, 0], "CD": wind[:, 1], "CY": wind[:, 2], "Cm": body["Cm"]}


def test_reduced_coefficients_and_database_agree_with_the_simulator_truth(demo):
    """The tunnel measured the truth, and the database reproduces what was measured.

    1. Reduction: rms(measured - truth) <= 3 noise_sigma. The replicate noise sees only the
       random part; the reduction's systematic errors (weight-tare fit, zero drift between
       wind-off zeros) repeat at replicates and are allowed up to twice that again.
    2. Database: database - truth = (database - measured) + (measured - truth), so by the
       triangle inequality rms(database - truth) <= rms_fit + rms(measured - truth) at the
       tested points; 25 % slack covers the interpolation in the breakpoint grid. Covariates
       fixed in the database (a spurious sweep or qbar term) break this bound.
    A wrong sign, unit or axis anywhere fails both by orders of magnitude.
    """
    out, summary = demo
    db = xr.open_dataset(summary["database"]).load()
    points = xr.open_dataset(Path(summary["campaign"]) / "points.nc").load()
    state = {d: points[d].values for d in ("alpha", "beta", "de")}
    truth = _truth_at(state)
    values = interpolate(db, state, list(CHECKED))
    for r in CHECKED:
        model = Model.from_json(out / "models" / f"{r}.json")
        measured = float(np.sqrt(np.mean((points[r].values - truth[r]) ** 2)))
        assert measured < 3.0 * model.noise_sigma, f"{r}: reduction error {measured:.2e}"
        rms = float(np.sqrt(np.mean((values[r] - truth[r]) ** 2)))
        budget = 1.25 * (model.rms_fit + measured)
        assert rms < budget, f"{r}: rms error against the truth {rms:.2e} > {budget:.2e}"


def test_each_added_effect_brought_the_model_closer_to_the_truth(demo):
    """The diagnosis loop is judged against the truth, not only against the fit: the final
    model of each checked response is no farther from the truth than the first MOF model.
    (5 % slack: two estimates of one error from the same noisy points.)"""
    out, summary = demo
    db = xr.open_dataset(summary["database"]).load()
    points = xr.open_dataset(Path(summary["campaign"]) / "points.nc").load()
    truth = _truth_on(db)
    grids = np.meshgrid(*[db[d].values for d in ("alpha", "beta", "de")], indexing="ij")
    cells = {d: g.ravel() for d, g in zip(("alpha", "beta", "de"), grids, strict=True)}
    inside = db["extrapolated"].values.ravel() == 0
    for r in CHECKED:
        model = Model.from_json(out / "models" / f"{r}.json")
        if not model.history:
            continue  # the first model was already at the noise floor
        first = fit_terms(points, r, parse_terms(model.history[0]["terms"]))
        first_err = first.predict(cells)[inside] - truth[r][inside]
        final_err = db[r].values.ravel()[inside] - truth[r][inside]
        first_rms, final_rms = np.sqrt(np.mean(first_err**2)), np.sqrt(np.mean(final_err**2))
        assert final_rms <= 1.05 * first_rms, f"{r}: {first_rms:.2e} -> {final_rms:.2e}"


def test_report_names_every_model_term(demo):
    out, summary = demo
    html = Path(summary["report"]).read_text(encoding="utf-8")
    assert "plotly" in html.lower()
    for r, info in summary["models"].items():
        for term in info["terms"]:
            escaped = term.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")
            assert term in html or escaped in html, f"{r}: term {term} not in the report"


def test_unsteady_models_predict_held_out_motions_better_than_quasi_steady(demo):
    """Indicial models identified on forced oscillations predict the held-out ramps and
    Schroeder sweep within 1.5x the noise rms (issue 8's acceptance), and the quasi-steady
    model of the same data is worse on the same runs."""
    out, summary = demo
    assert summary["unsteady"], "the demo identifies unsteady models"
    for r, v in summary["unsteady"].items():
        assert Path(v["path"]).exists()
        assert v["validation_rms"] < 1.5 * v["noise_sigma"], r
        assert v["quasi_steady_rms"] > v["validation_rms"], r
    db = xr.open_dataset(summary["database"])
    assert "Cm_a" in db and "Cm_b" in db, "the indicial tables are part of the database"
