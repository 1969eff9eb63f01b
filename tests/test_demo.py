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
from conftest import render_in_chromium

from tunnelsid.campaign import Journal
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
    with Journal(campaign / Journal.FILE) as journal:
        data = journal.steps("WHERE kind='data'")
    added = [s for s in data if s.origin.startswith("augment-")]
    assert all(s.state == "reduced" for s in data), "every planned point was taken"
    assert points.sizes["point"] == summary["n_points"] == n_matrix + len(added)
    assert np.isfinite(points["CL"].values).all()
    # the sequential strategy: rounds of at most `augment` points until the targets are met
    # or the budget is spent, never beyond it
    stop = tomllib.loads((campaign / "campaign.toml").read_text())["stop"]
    rounds = summary["strategy"]
    assert rounds and 0 < len(added) <= stop["augment"] * (len(rounds) - 1)
    assert summary["n_points"] <= stop["max_points"]
    assert summary["campaign_status"].startswith("complete: ")


def _noise_upper(model: Model) -> float:
    """Upper 99 % confidence limit of the replicate noise sigma: s sqrt(df / chi2_0.01(df))."""
    from scipy import stats

    df = (model.lack_of_fit or {}).get("df_pe") or 1
    return float(model.noise_sigma * np.sqrt(df / stats.chi2.ppf(0.01, df)))


def _repeatability_upper(points: xr.Dataset, response: str) -> float:
    """Upper 99 % confidence limit of the check standards' sigma (the same setting repeated
    through the run, so it sees the drift between wind-off zeros that replicates taken
    close together in time do not): s sqrt(df / chi2_0.01(df)), df = n - 1; 0 with < 2."""
    from scipy import stats

    if "check_standard" not in points:
        return 0.0
    values = points[response].values[points["check_standard"].values == 1]
    if values.size < 2:
        return 0.0
    df = values.size - 1
    return float(np.std(values, ddof=1) * np.sqrt(df / stats.chi2.ppf(0.01, df)))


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


def _conditions(db: xr.Dataset) -> dict[str, float]:
    """The values the database holds its non-tabulated variables at: covariates at their
    stated reference (``reference_<name>``), overridden by the grid's fixed values."""
    values = {
        k[len("reference_") :]: float(v)
        for k, v in db.attrs.items()
        if k.startswith("reference_") and not k.endswith("_source")
    }
    return values | {
        k[len("fixed_") :]: float(v) for k, v in db.attrs.items() if k.startswith("fixed_")
    }


def test_reduced_coefficients_and_database_agree_with_the_simulator_truth(demo):
    """The tunnel measured the truth, and the database holds what was measured.

    1. Reduction: rms(measured - truth) <= 3 noise_sigma, with noise_sigma the larger of the
       replicates' and the check standards' (repeated through the run: they see the drift
       between the zeros), each at the upper end of its 99 % confidence interval (a few
       groups give them a few degrees of freedom). The replicate noise sees only the
       random part; the reduction's systematic errors (weight-tare fit, zero drift between
       wind-off zeros) repeat at replicates and are allowed up to twice that again.
    2. Database: its model, with every covariate at the value the database holds it at
       (``reference_*`` attrs: sweep 0, the others at the mean of the campaign's points),
       evaluated at the tested points. database - truth = (database - measured) +
       (measured - truth), so by Minkowski's inequality rms(database - truth) <= rms_fit +
       rms(measured - truth), exactly when the model has no covariate terms; 5 % slack for
       those that do. A spurious covariate term (a sweep or qbar effect held in the
       database) breaks it.
    3. The database's grid holds that model at its nodes.
    A wrong sign, unit or axis anywhere fails these by orders of magnitude.
    """
    out, summary = demo
    db = xr.open_dataset(summary["database"]).load()
    points = xr.open_dataset(summary["points"]).load()
    if "confirmation" in points:  # the bound holds on the fitted points; see the next test
        points = points.isel(point=np.flatnonzero(points["confirmation"].values == 0))
    factors = ("alpha", "beta", "de")
    state = {d: points[d].values for d in factors}
    truth = _truth_at(state)
    fixed = _conditions(db)
    for r in CHECKED:
        model = Model.from_json(out / "models" / f"{r}.json")
        measured = float(np.sqrt(np.mean((points[r].values - truth[r]) ** 2)))
        sigma = max(_noise_upper(model), _repeatability_upper(points, r))
        assert measured < 3.0 * sigma, f"{r}: reduction error {measured:.2e}"
        at_points = {
            v: (state[v] if v in state else np.full(len(state["alpha"]), fixed[v]))
            for v in model.variables
        }
        rms = float(np.sqrt(np.mean((model.predict(at_points) - truth[r]) ** 2)))
        budget = 1.05 * (model.rms_fit + measured)
        assert rms < budget, f"{r}: rms error against the truth {rms:.2e} > {budget:.2e}"
        grids = np.meshgrid(*[db[d].values for d in factors], indexing="ij")
        nodes = {d: g.ravel() for d, g in zip(factors, grids, strict=True)}
        nodes.update({v: np.full(grids[0].size, fixed[v]) for v in model.variables if v in fixed})
        np.testing.assert_allclose(
            db[r].values.ravel(), model.predict(nodes), rtol=1e-9, atol=1e-12
        )


def test_database_bounds_hold_new_measurements_between_the_tested_points(demo):
    """The database's 95 % prediction bounds are honest between the tested points.

    A new measurement in this tunnel is the simulator's truth plus the tunnel's own error:
    its systematic offset and its scatter, both measured here against the truth at the
    campaign's points (the sim's thermal zero drift, sensor offsets and balance noise: what
    any new point would carry, and no statistic of the tunnel alone can remove an offset).
    At 400 random points of the tested region such a measurement falls inside the model's
    95 % prediction interval (what the database's ``_lower``/``_upper`` hold at its nodes,
    covariates at the database's reference values) as often as the issue's target allows:
    a true coverage between 90 % and 99 %, so the count inside is at least the 0.05 %
    quantile of Binomial(400, 0.90). Bounds as narrow as the I-optimal recipe's
    (28 % / 14 % / 52 %) fail it. At 400 points a 95 % count cannot tell 99 % from 100 %,
    so bounds too wide are caught by the 50 % intervals: with normal errors, a claimed
    sigma r times the true one (r between z_0.95 / z_0.975 and z_0.995 / z_0.975, the same
    90-99 % target) puts 2 Phi(z_0.75 r) - 1, i.e. 43-62 %, inside them, and the count must
    lie in that band's central 99.9 % binomial range. The summary's confirmation figures
    are the saved model's own.
    """
    from scipy import stats

    out, summary = demo
    db = xr.open_dataset(summary["database"]).load()
    points = xr.open_dataset(summary["points"]).load()
    measured_at = {d: points[d].values for d in ("alpha", "beta", "de")}
    truth_measured = _truth_at(measured_at)
    at_value = _conditions(db)
    rng = np.random.default_rng(12)
    n = 400
    ranges = {"alpha": (-4.0, 20.0), "beta": (-10.0, 10.0), "de": (-10.0, 10.0)}
    state = {d: rng.uniform(lo, hi, n) for d, (lo, hi) in ranges.items()}
    truth = _truth_at(state)
    lo_k = stats.binom.ppf(0.0005, n, 0.90)
    z = stats.norm.ppf
    ratio = np.array([z(0.95), z(0.995)]) / z(0.975)  # claimed / true sigma at 90 %, 99 %
    c50 = 2 * stats.norm.cdf(z(0.75) * ratio) - 1
    lo_50, hi_50 = stats.binom.ppf(0.0005, n, c50[0]), stats.binom.ppf(0.9995, n, c50[1])
    for r in CHECKED:
        error = points[r].values - truth_measured[r]
        offset, scatter = float(error.mean()), float(error.std(ddof=1))
        model = Model.from_json(out / "models" / f"{r}.json")
        at = {v: (state[v] if v in state else np.full(n, at_value[v])) for v in model.variables}
        lo, hi = model.interval(at, 0.95, "prediction")
        y = truth[r] + offset + rng.normal(0.0, scatter, n)
        inside = int(np.sum((y >= lo) & (y <= hi)))
        assert inside >= lo_k, f"{r}: {inside} of {n} inside the 95 % bounds"
        lo5, hi5 = model.interval(at, 0.5, "prediction")
        inside_50 = int(np.sum((y >= lo5) & (y <= hi5)))
        assert lo_50 <= inside_50 <= hi_50, f"{r}: {inside_50} of {n} inside the 50 % bounds"
        conf = summary["models"][r]["confirmation"]
        own = model.confirmation
        assert conf["n"] == own["n"] == 16
        assert conf["coverage_95"] == pytest.approx(own["n_inside_95"] / own["n"])


def test_each_added_effect_brought_the_model_closer_to_the_truth(demo):
    """The diagnosis loop is judged against the truth, not only against the fit: the final
    model of each checked response is no farther from the truth than the first MOF model.
    (5 % slack: two estimates of one error from the same noisy points.)"""
    out, summary = demo
    db = xr.open_dataset(summary["database"]).load()
    points = xr.open_dataset(summary["points"]).load()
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
    # the real-time frequency-domain estimates of every oscillation and the sweep (issue 14)
    realtime = json.loads((out / "dynamic" / "realtime.json").read_text())["runs"]
    kinds = {(r["response"], r["kind"]) for r in realtime}
    assert {(r, k) for r in summary["unsteady"] for k in ("oscillation", "indicial")} <= kinds
    assert all(r["estimates"] for r in realtime)


@pytest.mark.browser
def test_demo_report_renders_every_figure_in_headless_chromium(demo, tmp_path):
    out, summary = demo
    html = Path(summary["report"]).read_text(encoding="utf-8")
    n_figures = html.count('class="figure"')
    assert n_figures >= 3 * len(summary["models"]), "figures per model: slice, fit, history"
    page = render_in_chromium(Path(summary["report"]), tmp_path / "profile", n_figures)
    assert page.n_plots == page.n_rendered == n_figures
    assert page.errors == [], page.errors
