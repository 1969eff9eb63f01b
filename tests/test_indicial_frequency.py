"""Frequency-domain estimation of indicial models (issue 14): finite Fourier transforms
(offline high-accuracy and recursive), the real-time estimators against the truth and
against the post-run output-error values, the offline frequency-domain output error."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.integrate import quad
from test_indicial_support import LINEAR_INDICIAL, LV, TERMS, TRAIN, dataset

from tunnelsid.cli import main
from tunnelsid.errors import BadInput
from tunnelsid.model.indicial import dynamic_runs
from tunnelsid.model.indicial_frequency import (
    LagEstimator,
    RecursiveFourier,
    fourier_transform,
    oscillation_components,
    realtime_estimates,
    run_frequencies,
)
from tunnelsid.model.indicial_identify import (
    compare_models,
    frequency_domain_output_error,
    identify,
)

#: a Schroeder sweep about 8 deg, +-4 deg, harmonics of 0.2 Hz from 0.2 to 4 Hz, one period
SWEEP = ("sweep", (8.0, 4.0, 0.2, 4.0, 5.0))
SIGMA = 0.004
Z95 = 1.959964


def smooth(t):
    return np.exp(-t) * np.sin(3 * t) + t**2


def exact_transform(w: float) -> complex:
    re = quad(lambda s: smooth(s) * np.cos(w * s), 0, 2, limit=400)[0]
    im = quad(lambda s: smooth(s) * np.sin(w * s), 0, 2, limit=400)[0]
    return re - 1j * im


@pytest.mark.parametrize("w", [0.0, 1.0, 20.0, 300.0])
def test_high_accuracy_transform_is_fourth_order_and_beats_the_trapezoid(w):
    exact = exact_transform(w)
    errors = []
    for rate in (100.0, 200.0):
        t = np.arange(0.0, 2.0 + 1e-12, 1.0 / rate)
        errors.append(abs(fourier_transform(t, smooth(t), [w])[0] - exact) / abs(exact))
    assert errors[1] < 1e-8
    assert errors[0] / errors[1] > 10.0  # O(dt^4): 16 for a halved step
    t = np.arange(0.0, 2.0 + 1e-12, 1.0 / 200.0)
    trap = np.trapezoid(smooth(t) * np.exp(-1j * w * t), t)
    assert errors[1] < 0.01 * abs(trap - exact) / abs(exact)


def test_recursive_transform_is_the_trapezoid_rule_with_fixed_memory():
    rng = np.random.default_rng(0)
    dt, n = 1 / 200.0, 5000  # past several phasor renormalisations
    t = 0.3 + dt * np.arange(n)
    x = rng.standard_normal((2, n))
    w = np.linspace(0.5, 60.0, 50)
    rf = RecursiveFourier(w, dt, 2, t0=0.3)
    sizes = None
    for k in range(n):
        rf.update(x[:, k])
        if k == 10:
            sizes = sum(a.nbytes for a in vars(rf).values() if isinstance(a, np.ndarray))
    assert sum(a.nbytes for a in vars(rf).values() if isinstance(a, np.ndarray)) == sizes
    expected = np.trapezoid(x[:, None, :] * np.exp(-1j * np.outer(w, t))[None], t, axis=-1)
    np.testing.assert_allclose(rf.transform(), expected, rtol=1e-10, atol=1e-10)


def test_sweep_estimates_after_every_cycle_cover_the_truth_in_95_percent_of_seeds():
    """20 seeds of a sweep on the linear truth (exact transfer function): each parameter's
    95 % bounds hold the truth in 85-100 % of seeds (binomial(20, 0.95): 17 or more hits
    in 98 % of honest runs), and the estimates tighten cycle by cycle."""
    hits = {k: 0 for k in LINEAR_INDICIAL}
    for seed in range(20):
        (run,) = dynamic_runs(dataset((SWEEP,), sigma=SIGMA, seed=seed, truth="linear"), ["CL"])
        est = realtime_estimates(run, "CL")
        assert est["kind"] == "indicial" and est["frequencies_hz"][0] == pytest.approx(0.2)
        last = est["estimates"][-1]
        assert last["n_samples"] == run.n
        for k, truth in LINEAR_INDICIAL.items():
            hits[k] += abs(last["parameters"][k] - truth) < Z95 * last["std_errors"][k]
    assert all(17 <= h <= 20 for h in hits.values()), hits


def test_a_longer_record_gives_an_estimate_per_cycle_that_tightens():
    (run,) = dynamic_runs(
        dataset((("sweep", (8.0, 4.0, 0.8, 4.0, 5.0)),), seed=1, truth="linear"), ["CL"]
    )
    kind, w = run_frequencies(run)
    assert kind == "sweep" and w.min() == pytest.approx(2 * np.pi * 0.8)
    est = realtime_estimates(run, "CL")["estimates"]
    assert len(est) == 4  # cycles of 1.25 s in 5 s
    se_b = [e["std_errors"]["b"] for e in est]
    assert se_b[-1] < se_b[0]
    assert [e["time"] for e in est] == pytest.approx([1.25, 2.5, 3.75, 4.995], abs=1e-9)


def test_oscillation_estimates_equal_the_post_run_components_and_cover_the_truth():
    a, b, c_alpha, c_q = (LINEAR_INDICIAL[k] for k in ("a", "b", "C_alpha", "C_q"))
    hits, n = 0, 0
    for k_red in (0.05, 0.2):
        w = k_red / LV
        jw = 1j * w
        H = c_alpha + LV * c_q * jw - a * jw / (jw + b)  # the truth's frequency response
        for seed in range(10):
            ds = dataset((("osc", (8.0, 3.0, k_red, 4.0)),), sigma=SIGMA, seed=seed, truth="linear")
            (run,) = dynamic_runs(ds, ["CL"])
            est = realtime_estimates(run, "CL")
            assert est["kind"] == "oscillation"
            last = est["estimates"][-1]
            post = oscillation_components(ds, "CL").iloc[0]
            for part in ("in_phase", "out_of_phase"):
                assert last["parameters"][part] == pytest.approx(post[part], rel=1e-9)
                assert last["std_errors"][part] == pytest.approx(post[f"{part}_std"], rel=1e-9)
            # in-phase and out-of-phase errors independent with the same s.e.: |dH|^2 / se^2
            # is chi-square with 2 dof, whose 95 % point is -2 ln 0.05
            dH = complex(last["parameters"]["in_phase"], last["parameters"]["out_of_phase"]) - H
            hits += abs(dH) < np.sqrt(-2 * np.log(0.05)) * last["std_errors"]["in_phase"]
            n += 1
            assert len(est["estimates"]) >= 3  # one per cycle after the first
    assert 0.85 <= hits / n <= 1.0


def test_lag_estimator_refuses_too_few_frequencies():
    with pytest.raises(BadInput, match="four or more"):
        LagEstimator([1.0, 2.0, 3.0], 0.005, LV)


def test_frequency_domain_output_error_agrees_with_the_time_domain_model():
    ds = dataset(TRAIN, sigma=SIGMA, seed=3)
    given = {"a_terms": TERMS["a"], "b_terms": TERMS["b"], "cq_terms": TERMS["q"]}
    m = identify(ds, "CL", static=TERMS["static"], **given)
    fd = frequency_domain_output_error(m, ds)
    assert fd.info["converged"]
    rows = compare_models(m, fd)
    assert len(rows) == 8
    # the same data, two criteria: each parameter within 2 of its standard errors
    assert all(abs(r["z"]) < 2.0 for r in rows), rows


def test_indicial_cli_frequency_domain_cross_check(tmp_path, capsys):
    path = tmp_path / "runs.nc"
    dataset(TRAIN, sigma=SIGMA, seed=5).to_netcdf(path)
    terms = ["--a-terms", "1,alpha", "--b-terms", "1,alpha", "--q-terms", "1"]
    args = ["indicial", str(path), "-r", "CL", *terms, "--frequency-domain", "--json"]
    assert main(args) == 0
    out = json.loads(capsys.readouterr().out)
    fd = out["frequency_domain"]
    assert fd["info"]["method"].startswith("frequency-domain output error")
    assert {r["parameter"] for r in fd["comparison"]} >= {"a:1", "b:1", "q:1"}
    assert main(["indicial", str(path), "-r", "CL", *terms, "--frequency-domain"]) == 0
    assert "of its standard errors" in capsys.readouterr().out


@pytest.mark.slow
def test_real_time_estimates_on_the_simulated_tunnel_end_at_the_post_run_output_error(tmp_path):
    """Forced oscillation and Schroeder sweep on the simulated tunnel (rigs/sim.toml, CZ):
    the real-time estimates at the end of each run are within 2 of their standard errors of
    the post-run output-error values (the sinusoid fit for the oscillation, the time-domain
    output-error model of the same linear structure for the sweep), and realtime.json holds
    what the estimators gave."""
    from tunnelsid.campaign.dynamic import run_dynamic, trajectories_of
    from tunnelsid.design.dynamic import oscillation_schedule, schroeder_sweep
    from tunnelsid.rig import open_rig

    schedule = oscillation_schedule([7.5], [2.0], [0.05], l=0.115, V=40.0, cycles=4)
    sweep = schroeder_sweep(7.5, 2.0, 0.5, 5.0, 6.0)
    rig = open_rig(speed=0.0, seed=2)
    rig.connect()
    try:
        ds = run_dynamic(
            rig, [*trajectories_of(schedule), sweep], qbar=1000.0, out=tmp_path, realtime=["CZ"]
        )
    finally:
        rig.close()
    stored = json.loads((tmp_path / "realtime.json").read_text())["runs"]
    assert [r["kind"] for r in stored] == ["oscillation", "indicial"]

    osc, swp = (r["estimates"][-1] for r in stored)
    post = oscillation_components(ds.isel(run=[0]), "CZ").iloc[0]
    for part in ("in_phase", "out_of_phase"):
        assert abs(osc["parameters"][part] - post[part]) < 2 * osc["std_errors"][part]

    oe = identify(
        ds.isel(run=[1]), "CZ", static=["1", "alpha"], a_terms=["1"], b_terms=["1"], cq_terms=["1"]
    )
    post_run = {
        "a": oe.a.coefficients[0],
        "b": oe.b.coefficients[0],
        "C_alpha": oe.static.coefficients[1],
        "C_q": oe.q.coefficients[0],
    }
    for k, value in post_run.items():
        assert abs(swp["parameters"][k] - value) < 2 * swp["std_errors"][k], (k, swp, value)
    # the tunnel's truth at alpha 7.5: a = -0.012 - 0.0008 alpha, b = 60 - alpha
    assert abs(swp["parameters"]["b"] - 52.5) < 3 * swp["std_errors"]["b"]
    assert abs(swp["parameters"]["a"] - (-0.018)) < 3 * swp["std_errors"]["a"]


def test_the_live_page_shows_the_dynamic_runs_estimates(tmp_path):
    from tunnelsid.campaign.dynamic import realtime_run
    from tunnelsid.campaign.watch import CampaignView

    ds = dataset((SWEEP,), sigma=SIGMA, seed=2, truth="linear")
    one = ds.isel(run=[0])
    est = realtime_run(one, ["CL"])
    (tmp_path / "realtime.json").write_text(json.dumps({"runs": est}))
    snap = CampaignView(tmp_path).snapshot()
    assert snap["status"] == "running"
    assert snap["realtime"]["runs"][0]["estimates"][-1]["parameters"] == pytest.approx(
        est[0]["estimates"][-1]["parameters"]
    )


@pytest.mark.slow
def test_real_time_bounds_on_the_simulated_tunnel_hold_its_lag_truth_over_20_seeds():
    """20 seeds of the simulated tunnel (its balance noise, fan turbulence and servo): a
    Schroeder sweep about 7.5 deg; the real-time 95 % bounds at the end of the run hold the
    rig's lag truth at 7.5 deg (a = -0.012 - 0.0008 alpha, b = 60 - alpha) in 85-100 % of
    seeds (17 or more of 20)."""
    from tunnelsid.campaign.dynamic import run_dynamic
    from tunnelsid.design.dynamic import schroeder_sweep
    from tunnelsid.rig import open_rig

    truth = {"a": -0.012 - 0.0008 * 7.5, "b": 60.0 - 7.5}
    hits = {k: 0 for k in truth}
    for seed in range(20):
        rig = open_rig(speed=0.0, seed=seed)
        rig.connect()
        try:
            ds = run_dynamic(
                rig, [schroeder_sweep(7.5, 2.0, 0.5, 5.0, 6.0)], qbar=1000.0, tare_alphas=[5, 10]
            )
        finally:
            rig.close()
        (run,) = dynamic_runs(ds, ["CZ"])
        last = realtime_estimates(run, "CZ")["estimates"][-1]
        for k, v in truth.items():
            hits[k] += abs(last["parameters"][k] - v) < Z95 * last["std_errors"][k]
    assert all(17 <= h <= 20 for h in hits.values()), hits
